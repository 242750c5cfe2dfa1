"""The structure interface: trace shapes, checkpoints, frozen adaptation, user files."""

import re
import textwrap

import pyro
import pyro.distributions as dist
import pytest
import torch
from pyro import poutine

from ghp_pyro.buffer import Context, ReplayBuffer, task_context
from ghp_pyro.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from ghp_pyro.envs.families import get_family
from ghp_pyro.inference import Adapter, Trainer
from ghp_pyro.likelihoods import ShiftedLogNormal
from ghp_pyro.models import STRUCTURES, load_structure
from ghp_pyro.structure import ModelConfig, StructureError

FAMILY = get_family("crippled-leg-direction-ant")
TASKS = FAMILY.splits()["train"]
CONFIG = ModelConfig(ensemble_size=3, dynamics_hidden=(16, 16), reward_hidden=(8,))


def random_buffer(n=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    buf = ReplayBuffer(FAMILY, TASKS)
    for t in TASKS:
        buf.add(t, torch.randn(n, 27, generator=g), torch.rand(n, 8, generator=g),
                torch.randn(n, 27, generator=g), torch.randn(n, generator=g))
    return buf


def test_a_moved_buffer_gathers_and_adds_on_its_device():
    """Training gathers minibatches where the nets are. PyTorch's ``meta`` device stands in
    for a GPU: any CPU tensor left in the gathering would be a device mismatch there."""
    moved = random_buffer(n=5).to("meta")
    moved.add(TASKS[1], torch.randn(2, 27), torch.rand(2, 8), torch.randn(2, 27), torch.randn(2))
    assert len(moved) == 5 * len(TASKS) + 2
    boot = moved.bootstrap(3)  # drawn on the CPU, from a CPU generator
    for context in (None, Context.test(FAMILY)):
        batch = moved.batch(boot, torch.arange(4), context=context)
        tensors = [batch.obs, batch.act, batch.next_obs, batch.reward, batch.positions,
                   *batch.contexts.values()]
        assert {t.device.type for t in tensors} == {"meta"}
        assert batch.obs.shape == (3, 4, 27)


@pytest.mark.parametrize("name", ["joint", "structured"])
def test_trace_shapes_with_vectorized_particles(name):
    structure = STRUCTURES[name](FAMILY, TASKS, 27, 8, CONFIG)
    buf = random_buffer()
    boot = buf.bootstrap(3)
    batch = buf.batch(boot, torch.arange(16))
    particles = 2
    with pyro.plate("particles", particles, dim=-3):
        guide_tr = poutine.trace(structure.guide).get_trace(batch)
        model_tr = poutine.trace(poutine.replay(structure.model, guide_tr)).get_trace(batch)
    sizes = structure.context_sizes()
    expected = (
        {"z_task": (particles, 1, sizes["task"], 8)} if name == "joint"
        else {"z_leg": (particles, 1, 4, 4), "z_direction": (particles, 1, sizes["direction"], 4)}
    )
    for site, shape in expected.items():
        assert guide_tr.nodes[site]["value"].shape == shape
        assert model_tr.nodes[site]["value"].shape == shape
    model_tr.compute_log_prob()
    assert model_tr.nodes["delta"]["log_prob"].shape == (particles, 3, 16)
    assert model_tr.nodes["reward"]["log_prob"].shape == (particles, 3, 16)
    # the members plate counts the data once: 1/E, times num_data/B for the subsample
    assert model_tr.nodes["delta"]["scale"] == pytest.approx(len(buf) / 16 / 3)


def test_latents_are_independent_per_particle_and_follow_the_guide():
    structure = STRUCTURES["structured"](FAMILY, TASKS, 27, 8, CONFIG)
    with torch.no_grad():  # every context its own guide mean, so a wrong index shows
        for site in ("z_leg", "z_direction"):
            loc = getattr(structure.guide.locs, site)
            loc.copy_(torch.arange(loc.numel(), dtype=loc.dtype).reshape(loc.shape) * 0.3)
    # A task whose leg and direction indices are distinct and not 0.
    task = next(t for t in TASKS if 0 < FAMILY.indices(t)[0] != FAMILY.indices(t)[1] > 0)
    leg, direction = FAMILY.indices(task)
    z = structure.latents(task_context(FAMILY, TASKS, task), 4000)
    assert z["dynamics"].shape == (4000, 4) and z["reward"].shape == (4000, 4)
    post = structure.posterior()
    for part, site, index in (("dynamics", "z_leg", leg), ("reward", "z_direction", direction)):
        loc, scale = post[site]
        assert torch.allclose(z[part].mean(0), loc[index], atol=0.02), (part, site)
        assert torch.allclose(z[part].std(0), scale[index], rtol=0.1), (part, site)
        # Independent per particle: no correlation between coordinates of one sample.
        corr = torch.corrcoef(z[part].T) - torch.eye(4)
        assert corr.abs().max() < 0.1, (part, corr)
    test = structure.latents(Context.test(FAMILY), 4000)
    assert torch.allclose(test["reward"].mean(0), torch.zeros(4), atol=0.1)  # the prior
    assert torch.allclose(test["reward"].std(0), torch.ones(4), rtol=0.1)


def test_checkpoint_round_trip_reproduces_predictions(tmp_path):
    structure = STRUCTURES["structured"](FAMILY, TASKS, 27, 8, CONFIG)
    buf = random_buffer()
    Trainer(structure).fit(buf, steps=5, batch_size=32)
    save_checkpoint(tmp_path / "ckpt.pt", {"structure": structure.state_dict()})
    batch = buf.batch(buf.bootstrap(3), torch.arange(10))
    ctx = task_context(FAMILY, TASKS, TASKS[0])
    expected = structure.dynamics((batch.obs, batch.act), torch.ones(3, 10, 4))
    expected_post = structure.posterior()

    pyro.clear_param_store()
    loaded = STRUCTURES["structured"](FAMILY, TASKS, 27, 8, CONFIG)
    loaded.load_state_dict(load_checkpoint(tmp_path / "ckpt.pt")["structure"])
    got = loaded.dynamics((batch.obs, batch.act), torch.ones(3, 10, 4))
    for a, b in zip(expected, got):
        assert torch.equal(a, b)
    for site, (loc, scale) in loaded.posterior().items():
        assert torch.equal(loc, expected_post[site][0])
        assert torch.equal(scale, expected_post[site][1])
    assert loaded.latents(ctx, 3)["dynamics"].shape == (3, 4)


def test_corrupt_checkpoint_raises_clear_error(tmp_path):
    bad = tmp_path / "ckpt.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable ghp-pyro checkpoint"):
        load_checkpoint(bad)
    torch.save({"weights": torch.ones(1)}, bad)
    with pytest.raises(CheckpointError, match="not a ghp-pyro checkpoint"):
        load_checkpoint(bad)


def test_adaptation_leaves_nets_bit_identical_and_gradients_untouched():
    structure = STRUCTURES["structured"](FAMILY, TASKS, 27, 8, CONFIG)
    buf = random_buffer()
    Trainer(structure).fit(buf, steps=3, batch_size=32)
    for p in structure.parameters():
        p.grad = None
    nets = {k: v.clone() for k, v in structure.state_dict().items()
            if k.startswith(("dynamics.", "reward."))}
    trained_latents = {k: v.clone() for k, v in structure.state_dict().items()
                       if k.startswith("guide.")}
    adapter = Adapter(structure)
    before = structure.posterior(test=True)
    losses = adapter.step(buf.of_task(TASKS[0]), iterations=20)
    assert len(losses) == 20
    after = structure.posterior(test=True)
    assert not torch.equal(before["z_leg"][0], after["z_leg"][0])  # the test latent moved
    state = structure.state_dict()
    for k, v in nets.items():
        assert torch.equal(state[k], v), k
    for k, v in trained_latents.items():
        assert torch.equal(state[k], v), k
    for net in (structure.dynamics, structure.reward):
        assert all(p.grad is None for p in net.parameters())
        assert all(p.requires_grad for p in net.parameters())  # unfrozen afterwards


def test_reset_test_latents_returns_to_prior():
    structure = STRUCTURES["joint"](FAMILY, TASKS, 27, 8, CONFIG)
    adapter = Adapter(structure)
    adapter.step(random_buffer(10).of_task(TASKS[1]), iterations=10)
    loc, scale = structure.posterior(test=True)["z_task"]
    assert not torch.allclose(loc, torch.zeros_like(loc))  # adaptation moved it
    assert not torch.allclose(scale, torch.ones_like(scale))
    structure.reset_test_latents()
    loc, scale = structure.posterior(test=True)["z_task"]
    assert torch.equal(loc, torch.zeros_like(loc))
    assert torch.allclose(scale, torch.ones_like(scale))


def test_user_structure_file_plugs_in(tmp_path):
    path = tmp_path / "leg_only.py"
    path.write_text(textwrap.dedent('''
        import pyro
        from ghp_pyro.structure import Structure

        class LegOnly(Structure):
            """A latent per leg for the dynamics; the reward is shared."""

            def latent_dims(self):
                return 3, 0

            def model(self, batch):
                with pyro.plate("legs", batch.num_contexts["leg"], dim=-1):
                    z = pyro.sample("z_leg", self.standard_normal(3))
                self.likelihood(batch, z_dynamics=batch.select(z, "leg"))

        STRUCTURE = LegOnly
    '''))
    cls = load_structure(str(path))
    structure = cls(FAMILY, TASKS, 27, 8, CONFIG)
    losses = Trainer(structure).fit(random_buffer(), steps=3, batch_size=32)
    assert len(losses) == 3
    z = structure.latents(task_context(FAMILY, TASKS, TASKS[0]), 5)
    assert z["dynamics"].shape == (5, 3) and z["reward"].shape == (5, 0)


def test_bad_structure_files_say_what_is_wrong(tmp_path):
    with pytest.raises(StructureError, match="valid: joint, structured, generalist"):
        load_structure("hierarchical")
    missing = tmp_path / "nothing.py"
    missing.write_text("x = 1\n")
    with pytest.raises(StructureError, match="defines no STRUCTURE"):
        load_structure(str(missing))
    broken = tmp_path / "broken.py"
    broken.write_text("import nonexistent_module_xyz\n")
    with pytest.raises(StructureError, match="ModuleNotFoundError"):
        load_structure(str(broken))
    incomplete = tmp_path / "incomplete.py"
    incomplete.write_text(
        "from ghp_pyro.structure import Structure\n"
        "class Half(Structure):\n    def latent_dims(self):\n        return 0, 0\n"
        "STRUCTURE = Half\n"
    )
    with pytest.raises(StructureError, match="lacks model"):
        load_structure(str(incomplete))
    instance = tmp_path / "instance.py"
    instance.write_text(
        "from ghp_pyro.models import Generalist\nSTRUCTURE = Generalist()\n")
    with pytest.raises(StructureError, match="must be the class, `STRUCTURE = YourStructure`"):
        load_structure(str(instance))


LEG_MODEL = """
import pyro
from ghp_pyro.structure import Structure

class Slip(Structure):
    def latent_dims(self):
        return {dims}

    def model(self, batch):
        with pyro.plate("legs", batch.num_contexts["{plate}"], dim={dim}):
            z = pyro.sample("z_leg", self.standard_normal(3))
        {likelihood}

STRUCTURE = Slip
"""


@pytest.mark.parametrize(("slip", "message"), [
    # a latent the net has no inputs for: it would be dropped, training a Generalist
    (dict(dims="0, 0"), "passes the dynamics net a latent of size 3, but latent_dims() "
                        "gives it 0 latent inputs"),
    (dict(dims="6, 0"), "latent of size 3, but latent_dims() gives it 6"),
    (dict(plate="legs"), "no plate 'legs' in the batch; valid: task, leg, direction"),
    (dict(dim="-2"), "z holds 1 latents at dim -2, the 'leg' plate has 4 contexts"),
    (dict(likelihood="pass"), "Slip.model never calls self.likelihood"),
])
def test_a_model_that_breaks_the_interface_fails_at_construction_saying_how(
        tmp_path, slip, message):
    fields = dict(dims="3, 0", plate="leg", dim="-1",
                  likelihood='self.likelihood(batch, batch.select(z, "leg"))') | slip
    path = tmp_path / "slip.py"
    path.write_text(LEG_MODEL.format(**fields))
    cls = load_structure(str(path))
    with pytest.raises(StructureError, match=re.escape(message)):
        cls(FAMILY, TASKS, 27, 8, CONFIG)


def _bump_data(rows: int, centre: float, width: float):
    """Random transitions of one cartpole task whose reward is a bump ``exp(-d^2 / (2 w^2))``
    in the distance ``d`` of the next state's first two coordinates from ``(centre, centre)``:
    the family, the task, ``(obs, act, next_obs)``, ``d`` and the buffer."""
    family = get_family("cartpole-swingup")
    task = family.split("train", 0)[0]
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(rows, 5, generator=g), torch.rand(rows, 1, generator=g) * 2 - 1
    nxt = obs + 0.1 * torch.randn(rows, 5, generator=g)
    squared = ((nxt[:, :2] - centre) ** 2).sum(-1)
    buf = ReplayBuffer(family, [task])
    buf.add(task, obs, act, nxt, torch.exp(-squared / (2 * width**2)))
    return family, task, (obs, act, nxt), squared.sqrt(), buf


def test_homoscedastic_reward_fits_rare_rewards_a_heteroscedastic_net_explains_away():
    # A reward that is zero almost everywhere (a sharp bump, as the swing-up's): a net that
    # predicts its own variance calls the rare bump rows noise; a constant variance fits them.
    family, task, (obs, act, nxt), _, buf = _bump_data(600, centre=1.0, width=0.3)
    reward = buf.reward
    bump = reward > 0.1
    assert 10 < int(bump.sum()) < 60
    error = {}
    for heteroscedastic in (True, False):
        pyro.clear_param_store()
        pyro.set_rng_seed(0)
        config = ModelConfig(ensemble_size=3, dynamics_hidden=(16,), reward_hidden=(32,),
                             heteroscedastic_reward=heteroscedastic)
        structure = STRUCTURES["generalist"](family, [task], 5, 1, config)
        Trainer(structure, lr=1e-2).fit(buf, 300, 600, torch.Generator().manual_seed(0))
        with torch.no_grad():
            mean = structure.reward((obs, act, nxt))[0].squeeze(-1).mean(0)
        error[heteroscedastic] = float(((mean - reward)[bump] ** 2).mean().sqrt())
    assert error[False] < 0.6 * error[True], error


def _rank_correlation(a: torch.Tensor, b: torch.Tensor) -> float:
    ra, rb = a.argsort().argsort().double(), b.argsort().argsort().double()
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / (ra.norm() * rb.norm()))


def test_a_log_scale_reward_ranks_the_small_rewards_far_from_a_bump_a_gaussian_cannot():
    # The swing-up's reward far from the goal is tiny but falls with the distance: the planner's
    # only signal there. A Gaussian fits those rows as zero plus noise; log(r + c) keeps them
    # apart. The same data, nets and training; the far rows ranked against their true order.
    family, task, (obs, act, nxt), distance, buf = _bump_data(800, centre=0.5, width=0.25)
    reward = buf.reward
    far = (distance > 0.75) & (distance < 1.25)  # rewards between 1e-2 and 1e-5
    assert int(far.sum()) > 100
    ranks = {}
    for offset in (None, 1e-6):
        pyro.clear_param_store()
        pyro.set_rng_seed(0)
        config = ModelConfig(ensemble_size=1, dynamics_hidden=(16,), reward_hidden=(64, 64),
                             heteroscedastic_reward=False, reward_log_offset=offset)
        structure = STRUCTURES["generalist"](family, [task], 5, 1, config)
        Trainer(structure, lr=3e-3).fit(buf, 300, 400, torch.Generator().manual_seed(0))
        with torch.no_grad():
            mean = structure.reward((obs, act, nxt))[0].squeeze(-1).mean(0)
        trace = poutine.trace(structure.model).get_trace(
            buf.batch(torch.arange(800)[None], torch.arange(800)))
        likelihood = trace.nodes["reward"]["fn"]
        if offset is None:
            assert isinstance(likelihood, dist.Normal)
        else:  # log(r + c) ~ Normal(mean, sd): r's density carries the Jacobian 1 / (r + c)
            assert isinstance(likelihood, ShiftedLogNormal)
            log_r = torch.log(reward + offset)
            expected = dist.Normal(likelihood.loc, likelihood.scale).log_prob(log_r) - log_r
            torch.testing.assert_close(likelihood.log_prob(reward), expected)
        ranks[offset] = _rank_correlation(mean[far], reward[far])
    assert ranks[1e-6] > 0.9 and ranks[1e-6] > ranks[None] + 0.2, ranks


def test_same_named_structures_side_by_side_keep_their_own_parameters():
    first = STRUCTURES["structured"](FAMILY, TASKS, 27, 8, CONFIG)
    Trainer(first).fit(random_buffer(), steps=5, batch_size=32)
    before = first.posterior()
    pyro.clear_param_store()  # as Run.load does before building its structure
    second = STRUCTURES["structured"](FAMILY, TASKS, 27, 8, CONFIG)
    Trainer(second).fit(random_buffer(seed=1), steps=5, batch_size=32)
    assert (first._pyro_name, second._pyro_name) == ("structured", "structured_2")
    for site, (loc, _) in first.posterior().items():
        assert torch.equal(loc, before[site][0])
        assert not torch.equal(second.posterior()[site][0], loc)
