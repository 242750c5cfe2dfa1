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


# ---------------------------------------------------------------------------------------------
# Test-time inference of several tasks together is each task's alone (float64, same noise)


@pytest.fixture
def float64_structure(monkeypatch):
    """An untrained structured model in float64, whose guide draws are fixed per (particle,
    task, dim): the same noise for a task whether it is adapted alone or beside others."""
    ids: list[int] = []  # the task of each test context in the next draws

    def same_draws(shape, dtype, device):
        *lead, n, d = shape
        p = int(torch.tensor(lead).prod()) if lead else 1
        tasks = torch.tensor(ids) if n == len(ids) else torch.arange(n)
        grid = torch.stack(torch.meshgrid(torch.arange(p), tasks, torch.arange(d),
                                          indexing="ij")).to(dtype)
        return torch.sin(1.3 + 0.7 * grid[0] + 2.1 * grid[1] + 0.37 * grid[2]).reshape(
            shape).to(device)

    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        pyro.clear_param_store()
        pyro.set_rng_seed(0)
        structure = STRUCTURES["structured"](SYNTHETIC, SYNTHETIC.splits()["train"], 2, 1,
                                             CONFIG)
    finally:
        torch.set_default_dtype(default)
    monkeypatch.setattr(torch.distributions.normal, "_standard_normal", same_draws)
    return structure, ids


def _row(adapter: Adapter, index: int) -> dict:
    """Test task ``index``'s posterior and optimizer state, row by row, by parameter name
    (``locs.z_goal``: the structure's own prefix left out)."""
    out = {}
    for param, dim in adapter.structure.test_guide.task_rows().items():
        name = pyro.get_param_store().param_name(param).split(".test_guide.")[1]
        out[name] = {"value": param.detach().select(dim, index).clone(),
                     **adapter.optim.row_state(param, index)}
    return out


def _assert_same_rows(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for name in a:
        assert set(a[name]) == set(b[name]), name
        for key, value in a[name].items():
            if key == "step":
                assert value == b[name][key], (name, value, b[name][key])
            else:
                torch.testing.assert_close(value, b[name][key], rtol=1e-12, atol=1e-12)


def test_a_task_whose_episode_ends_early_keeps_its_state_as_if_adapted_alone(float64_structure):
    structure, ids = float64_structure
    a, b = SYNTHETIC.splits()["weak"][:2]
    data = {0: buffer_of([a], 60, seed=400), 1: buffer_of([b], 90, seed=500)}

    def adapt(tasks: list[int], rounds: list[set[int]]) -> list[dict]:
        """Task 1's rows after every round; each task's minibatches drawn by its own round."""
        ids[:] = tasks
        adapter = Adapter(structure, lr=2e-2, num_tasks=len(tasks))
        own_rounds = dict.fromkeys(range(len(tasks)), 0)
        history = []
        for active in rounds:
            gens = {i: torch.Generator().manual_seed(1000 * tasks[i] + own_rounds[i])
                    for i in active}
            adapter.step_tasks({i: data[tasks[i]] for i in sorted(active)}, iterations=4,
                               batch_size=32, generators=gens)
            for i in active:
                own_rounds[i] += 1
            history.append(_row(adapter, tasks.index(1)))
        return history

    # task 1 ends its episode after 3 rounds; task 0 goes on for 4 more; both in the next
    together = adapt([0, 1], [{0, 1}] * 3 + [{0}] * 4 + [{0, 1}] * 2)
    alone = adapt([1], [{0}] * 5)
    for k, expected in enumerate([alone[0], alone[1], alone[2], *[alone[2]] * 4, alone[3],
                                  alone[4]]):
        _assert_same_rows(together[k], expected)
    assert together[-1]["locs.z_goal"]["step"] == 20  # 5 rounds of 4


def test_a_reset_row_steps_as_under_a_fresh_optimizer(float64_structure):
    structure, ids = float64_structure
    a, b = SYNTHETIC.splits()["weak"][:2]
    data = {0: buffer_of([a], 60, seed=400), 1: buffer_of([b], 90, seed=500)}
    ids[:] = [0, 1]
    adapter = Adapter(structure, lr=2e-2, num_tasks=2)
    for r in range(5):  # 100 steps of both tasks: moments and step counts built up
        adapter.step_tasks(data, iterations=20, batch_size=32,
                           generators={i: torch.Generator().manual_seed(r + 10 * i) for i in data})
    sites = [name for name, _ in structure.test_guide.prototype_trace.iter_stochastic_nodes()]
    adapter.reset_sites(sites, 1)
    reset = {name: p.detach().clone() for name, p in pyro.get_param_store().named_parameters()
             if ".test_guide." in name}

    def ten_updates(adapter: Adapter) -> list[dict]:
        rows = []
        for step in range(10):
            adapter.step_tasks(data, iterations=1, batch_size=32, generators={
                i: torch.Generator().manual_seed(100 + step + 10 * i) for i in data})
            rows.append(_row(adapter, 1))
        return rows

    after_reset = ten_updates(adapter)
    fresh = Adapter(structure, lr=2e-2, num_tasks=2)  # a fresh guide and optimizer...
    with torch.no_grad():
        for name, p in pyro.get_param_store().named_parameters():
            if name in reset:
                p.copy_(reset[name])  # ...in the reset guide's state
    for ours, theirs in zip(after_reset, ten_updates(fresh)):
        _assert_same_rows(ours, theirs)
    first = after_reset[0]["locs.z_goal"]
    (start,) = [value for name, value in reset.items() if name.endswith(".test_guide.locs.z_goal")]
    moved = (first["value"] - start[1]).abs()
    assert moved.max() <= 2e-2 * (1 + 1e-6)  # Adam's first step moves by at most lr


def test_the_cusum_detector_stays_quiet_without_a_change_and_names_the_changed_factor(trained):
    """On a trained structured model: looks at a task's own transitions, adapted on as they
    come, raise no alarm; when the goal changes, the first look at the new transitions alarms,
    suspects the reward's factor and dates the change to where its sum last left zero, at
    most two looks before the change. (The threshold
    here is this model's; the default is chosen on the cartpole's training tasks.)"""
    from ghp_pyro.switching import BayesFactorDetector, factor_sites

    structure = use(trained, "structured")
    task = SYNTHETIC.splits()["weak"][0]
    changed = SYNTHETIC.task(gain=task["gain"], goal=0.6 if task["goal"] != 0.6 else -0.6)
    adapter = Adapter(structure, lr=2e-2)
    detector = BayesFactorDetector(structure, adapter.context, factor_sites(structure), 20.0,
                                   seed=0)
    before, after = transitions(task, 60, seed=600), transitions(changed, 60, seed=700)
    data = ReplayBuffer(SYNTHETIC, [task])
    alarms = []
    for look in range(8):  # 10 transitions a look: 6 of the task, then 2 of the changed one
        source, start = (before, 10 * look) if look < 6 else (after, 10 * (look - 6))
        data.add(task, *(column[start: start + 10] for column in source))
        alarm = detector.look(data)
        if alarm is not None:
            alarms.append((look, *alarm))
        adapter.step(data, iterations=200)
    assert max(max(s[f] for f in ("gain", "goal")) for s in detector.scores[:6]) < 20.0
    look, suspect, began = alarms[0]
    assert (look, suspect) == (6, "goal") and 40 <= began <= 60, (alarms, detector.scores)


@pytest.mark.parametrize("fused", [True, False])
def test_task_rows_adam_steps_each_row_as_its_own_adam(monkeypatch, fused):
    """Rows of different histories (one task absent for a step, another reset) in one
    parameter, beside a parameter shared by the tasks: each row moves exactly as a torch Adam
    of its own row alone, once per step."""
    from ghp_pyro import optim
    from ghp_pyro.optim import TaskRowsAdam

    monkeypatch.setattr(optim, "_has_fused_adam", lambda p: fused)
    pyro.clear_param_store()
    rows = pyro.param("rows", torch.arange(6.0).reshape(3, 2).double())
    shared = pyro.param("shared", torch.ones(2).double())
    adam = TaskRowsAdam({"lr": 0.1}, {rows.unconstrained(): 0})
    alone = [torch.nn.Parameter(rows.detach()[i].clone()) for i in range(3)]
    adams = [torch.optim.Adam([p], lr=0.1) for p in alone]
    shared_alone = torch.nn.Parameter(shared.detach().clone())
    shared_adam = torch.optim.Adam([shared_alone], lr=0.1)  # steps whatever tasks are active
    shared_grad = torch.tensor([1.0, -2.0]).double()  # scaled by the step: Adam's count shows
    grad = torch.tensor([[1.0, -2.0], [0.5, 3.0], [-1.0, 0.25]]).double()
    # task 0 alone, then all, then 0 and 1 (counts 3, 2, 1), then row 1 reset, then all
    for step, active in enumerate([{0}, {0, 1, 2}, {0, 1}, "reset 1", {0, 1, 2}, {0, 1, 2}]):
        if active == "reset 1":
            adam.reset_rows([rows.unconstrained()], 1)
            adams[1] = torch.optim.Adam([alone[1]], lr=0.1)
            continue
        adam.active = active
        for p in (rows.unconstrained(), shared.unconstrained()):
            p.grad = grad * (step + 1) if p is rows.unconstrained() else shared_grad * (step + 1)
        adam([rows.unconstrained(), shared.unconstrained()])
        for i in active:
            alone[i].grad = grad[i] * (step + 1)
            adams[i].step()
        shared_alone.grad = shared_grad * (step + 1)
        shared_adam.step()
        for i in range(3):
            torch.testing.assert_close(rows.detach()[i], alone[i].detach(), rtol=1e-12,
                                       atol=1e-12)
        torch.testing.assert_close(shared.detach(), shared_alone.detach(), rtol=1e-12,
                                   atol=1e-12)
    assert [adam.row_state(rows.unconstrained(), i)["step"] for i in range(3)] == [5, 2, 3]
    assert adam.row_state(shared.unconstrained(), 0)["step"] == 5
