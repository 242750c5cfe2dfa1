"""The GHP-MDP structures on a synthetic family with known hidden parameters."""

import pyro
import pytest
import torch

from ghp_pyro.buffer import Context, ReplayBuffer
from ghp_pyro.envs.families import Factor, TaskFamily
from ghp_pyro.inference import Adapter, Trainer, member_nll
from ghp_pyro.models import STRUCTURES
from ghp_pyro.structure import ModelConfig

# gain scales the action's effect on s[0] (dynamics); goal sets the reward's optimum (reward)
SYNTHETIC = TaskFamily(
    name="synthetic",
    gym_id="none",
    factors=(
        Factor("gain", (-1.0, 0.0, 1.0), ("dynamics",)),
        Factor("goal", (-0.6, 0.0, 0.6), ("reward",)),
    ),
    termination=None,
    num_train=5,
    num_weak=2,
)
CONFIG = ModelConfig(ensemble_size=3, dynamics_hidden=(32, 32), reward_hidden=(32,),
                     latent_dim=2)


def transitions(task, n, seed):
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, 2, generator=g) * 2 - 1
    act = torch.rand(n, 1, generator=g) * 2 - 1
    noise = 0.02 * torch.randn(n, 2, generator=g)
    next_obs = obs + torch.cat([task["gain"] * act, 0.3 * obs[:, :1]], -1) + noise
    reward = -((next_obs[:, 0] - task["goal"]) ** 2) + 0.02 * torch.randn(n, generator=g)
    return obs, act, next_obs, reward


def buffer_of(tasks, n, seed):
    buf = ReplayBuffer(SYNTHETIC, list(tasks))
    for i, t in enumerate(tasks):
        buf.add(t, *transitions(t, n, seed + i))
    return buf


@pytest.fixture(scope="module")
def trained():
    """Each structure trained once on the synthetic train split (a few seconds each)."""
    train = SYNTHETIC.splits()["train"]
    data = buffer_of(train, 150, seed=0)
    out = {}
    for name, cls in STRUCTURES.items():
        pyro.clear_param_store()
        pyro.set_rng_seed(0)
        structure = cls(SYNTHETIC, train, 2, 1, CONFIG)
        Trainer(structure, lr=3e-3).fit(data, steps=1000, batch_size=128,
                                        generator=torch.Generator().manual_seed(0))
        out[name] = structure
    return out


def use(trained, name):
    """A trained structure; the cleared store is refilled from its own modules on use."""
    return trained[name]


def test_structured_posterior_separates_factor_values(trained):
    structure = use(trained, "structured")
    assert set(structure.posterior()) == {"z_gain", "z_goal"}  # one latent per factor
    for site, (loc, scale) in structure.posterior().items():
        factor = SYNTHETIC.factor(site.removeprefix("z_"))
        for i in range(len(factor.values)):
            for j in range(i + 1, len(factor.values)):
                gap = (loc[i] - loc[j]).norm()
                spread = 2 * torch.maximum(scale[i].norm(), scale[j].norm())
                assert gap > spread, (site, i, j, gap.item(), spread.item())


def test_heldout_nll_orders_latent_models_below_generalist(trained):
    train = SYNTHETIC.splits()["train"]
    heldout = buffer_of(train, 100, seed=100)
    # Dynamics and reward apart, so a latent that one of the nets ignores shows. Measured
    # gaps below the Generalist: 2.1-2.5 nats (dynamics), 2.5 (reward).
    for sites in (("delta",), ("reward",)):
        nll = {name: member_nll(use(trained, name), heldout, sites=sites).mean().item()
               for name in trained}
        assert nll["joint"] < nll["generalist"] - 1.0, (sites, nll)
        assert nll["structured"] < nll["generalist"] - 1.0, (sites, nll)
    parts = [member_nll(use(trained, "joint"), heldout, sites=(site,)) for site in ("delta",
                                                                                 "reward")]
    assert torch.allclose(parts[0] + parts[1], member_nll(use(trained, "joint"), heldout))
    assert not torch.allclose(parts[0], parts[1])


def test_adaptation_closes_most_of_the_gap_on_an_unseen_combination(trained):
    structure = use(trained, "structured")
    task = SYNTHETIC.splits()["weak"][0]
    seen = buffer_of([task], 60, seed=200)
    heldout = buffer_of([task], 200, seed=300)
    combo = Context(
        {"task": 0, **dict(zip(("gain", "goal"), SYNTHETIC.indices(task)))},
        structure.context_sizes(),
    )
    trained_nll = member_nll(structure, heldout, combo).mean().item()
    adapter = Adapter(structure, lr=2e-2)
    test = Context.test(SYNTHETIC)
    prior_nll = member_nll(structure, heldout, test, latents="prior").mean().item()
    for _ in range(3):
        adapter.step(seen, iterations=100)
    adapted_nll = member_nll(structure, heldout, test).mean().item()
    closed = (prior_nll - adapted_nll) / (prior_nll - trained_nll)
    assert prior_nll > trained_nll
    assert closed >= 0.7, (prior_nll, trained_nll, adapted_nll)


def test_test_tasks_adapted_together_each_follow_their_path_alone(trained, monkeypatch):
    # Two unseen tasks in one SVI (one guide each, one batch of both tasks' minibatches)
    # against the second alone: given the same minibatches and the same guide draws, the
    # second task's posterior is the same after several steps.
    structure = use(trained, "structured")
    a, b = SYNTHETIC.splits()["weak"][:2]
    data = {0: buffer_of([a], 60, seed=400), 1: buffer_of([b], 90, seed=500)}
    ids: list[int] = []  # the task of each context in the next draws

    def same_draws(shape, dtype, device):  # each (particle, task, dim) its own fixed value
        *lead, n, d = shape
        p = int(torch.tensor(lead).prod()) if lead else 1
        tasks = torch.tensor(ids) if n == len(ids) else torch.arange(n)  # (the guide's setup)
        grid = torch.stack(torch.meshgrid(torch.arange(p), tasks, torch.arange(d),
                                          indexing="ij")).to(dtype)
        eps = torch.sin(1.3 + 0.7 * grid[0] + 2.1 * grid[1] + 0.37 * grid[2])
        return eps.reshape(shape).to(device)

    monkeypatch.setattr(torch.distributions.normal, "_standard_normal", same_draws)

    def adapted(tasks: list[int]) -> dict[str, torch.Tensor]:
        ids[:] = tasks
        adapter = Adapter(structure, lr=2e-2, num_tasks=len(tasks))
        gens = {i: torch.Generator().manual_seed(10 + t) for i, t in enumerate(tasks)}
        adapter.step_tasks({i: data[t] for i, t in enumerate(tasks)}, iterations=6,
                           batch_size=32, generators=gens)
        return structure.posterior(test=True)

    together, alone = adapted([0, 1]), adapted([1])
    for site in together:
        loc2, scale2 = together[site]
        loc1, scale1 = alone[site]
        torch.testing.assert_close(loc2[1], loc1[0], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(scale2[1], scale1[0], rtol=1e-5, atol=1e-6)
        assert not torch.allclose(loc2[0], loc2[1])  # the first task went its own way


def test_a_non_finite_loss_stops_training_naming_the_step():
    from ghp_pyro.inference import NonFiniteLossError

    train = SYNTHETIC.splits()["train"]
    data = buffer_of(train, 20, seed=0)
    data.reward[3] = float("nan")  # one bad transition: the loss of any batch holding it
    structure = STRUCTURES["structured"](SYNTHETIC, train, 2, 1, CONFIG)
    with pytest.raises(NonFiniteLossError, match="training loss is nan at SVI step 0"):
        Trainer(structure).fit(data, steps=3, batch_size=256)


def _svi_losses(structure, data, optim, steps, seed=0):
    from ghp_pyro.inference import CheckedOnceSVI, make_elbo

    svi = CheckedOnceSVI(structure.model, structure.guide, optim, make_elbo(structure))
    boot = data.bootstrap(CONFIG.ensemble_size, torch.Generator().manual_seed(seed))
    gen = torch.Generator().manual_seed(seed)
    losses = []
    for _ in range(steps):
        pyro.set_rng_seed(len(losses))
        losses.append(svi.step(data.batch(boot, torch.randint(0, len(data), (64,),
                                                              generator=gen))))
    return losses


def test_latent_guide_gives_autonormals_draws_and_loss_at_half_the_sites():
    """The guide samples each real latent at its own site: the same ELBO, step by step, as
    AutoNormal's auxiliary-plus-Delta pair, from the same initial parameters."""
    from pyro import poutine
    from pyro.infer.autoguide import AutoNormal
    from pyro.optim import Adam

    train = SYNTHETIC.splits()["train"]
    data = buffer_of(train, 100, seed=3)
    runs = {}
    for kind in ("latent_guide", "autonormal"):
        pyro.clear_param_store()
        pyro.set_rng_seed(0)
        structure = STRUCTURES["structured"](SYNTHETIC, train, 2, 1, CONFIG, name=kind)
        if kind == "autonormal":
            structure.guide = AutoNormal(structure.model, init_scale=CONFIG.guide_init_scale)
            structure._setup_guides()
        batch = data.batch(data.bootstrap(CONFIG.ensemble_size), torch.arange(8))
        trace = poutine.trace(structure.guide).get_trace(batch)
        sites = [n for n in trace.stochastic_nodes if n.startswith("z_")]  # (not the plates)
        runs[kind] = (sites, _svi_losses(structure, data, Adam({"lr": 1e-2}), 20))
    (ours, ours_losses), (auto, auto_losses) = runs["latent_guide"], runs["autonormal"]
    assert sorted(ours) == ["z_gain", "z_goal"]
    assert sorted(auto) == ["z_gain", "z_gain_unconstrained", "z_goal", "z_goal_unconstrained"]
    assert ours_losses == pytest.approx(auto_losses, rel=1e-5)


def test_multi_tensor_adam_steps_as_pyro_adam_and_shares_its_checkpoint_format():
    from pyro.optim import Adam

    from ghp_pyro.optim import MultiTensorAdam

    train = SYNTHETIC.splits()["train"]
    data = buffer_of(train, 100, seed=4)
    finals, optims = {}, {}
    for kind, optim in (("ours", MultiTensorAdam({"lr": 1e-2, "weight_decay": 1e-3})),
                        ("pyro", Adam({"lr": 1e-2, "weight_decay": 1e-3}))):
        pyro.clear_param_store()
        pyro.set_rng_seed(0)
        structure = STRUCTURES["structured"](SYNTHETIC, train, 2, 1, CONFIG, name="adam")
        losses = _svi_losses(structure, data, optim, 30)
        finals[kind] = (losses, [p.detach().clone() for p in structure.parameters()])
        optims[kind] = optim.get_state()  # (names from the store, before it is cleared)
        del structure
    (ours, ours_params), (theirs, their_params) = finals["ours"], finals["pyro"]
    assert ours == pytest.approx(theirs, rel=1e-4)
    for a, b in zip(ours_params, their_params):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5)
    # Each one's state, saved per parameter name, is the other's format.
    state = optims["ours"]
    assert set(state) == set(optims["pyro"])
    for name, saved in optims["pyro"].items():
        (ours_state,), (their_state,) = state[name]["state"].values(), saved["state"].values()
        assert float(ours_state["step"]) == float(their_state["step"]) == 30
        assert torch.allclose(ours_state["exp_avg_sq"], their_state["exp_avg_sq"],
                              rtol=1e-3, atol=1e-9)
