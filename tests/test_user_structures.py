"""Structures as a Pyro user writes them: global sites, learned priors, settings, early errors."""

import math
from pathlib import Path

import numpy as np
import pyro
import pytest
import torch
from click.testing import CliRunner

from ghp_pyro.buffer import Context, ReplayBuffer
from ghp_pyro.cli.main import main
from ghp_pyro.envs.families import get_family
from ghp_pyro.inference import Adapter
from ghp_pyro.models import load_structure
from ghp_pyro.structure import ModelConfig, StructureError

README = Path(__file__).resolve().parents[1] / "README.md"
FAMILY = get_family("cartpole-swingup")
SMALL = ModelConfig(ensemble_size=2, dynamics_hidden=(16,), reward_hidden=(8,), latent_dim=2)


def readme_file(tmp_path, name="hierarchical.py"):
    text = README.read_text()
    start = text.index(f"# {name}")
    path = tmp_path / name
    path.write_text(text[start: text.index("```", start)])
    return path


def hierarchical(tmp_path, **settings):
    pyro.clear_param_store()
    cls = load_structure(str(readme_file(tmp_path)))
    return cls(FAMILY, FAMILY.split("train"), 5, 1, SMALL, **settings)


def storages(module):
    return [p.untyped_storage().data_ptr() for p in module.parameters()]


def test_guide_locs_never_share_storage(tmp_path):
    structure = hierarchical(tmp_path)
    for guide in (structure.guide, structure.test_guide):
        assert len(set(storages(guide))) == len(storages(guide))
    assert not set(storages(structure.guide)) & set(storages(structure.test_guide))
    structure.reset_test_latents(3)
    assert not set(storages(structure.guide)) & set(storages(structure.test_guide))


def test_global_sites_keep_their_trained_posterior_and_new_values_start_at_prior_predictive(
        tmp_path):
    structure = hierarchical(tmp_path)
    assert structure.global_sites == ("mu_action_scale", "mu_pole_length", "mu_goal_x")
    with torch.no_grad():  # a trained population posterior, and a learned spread
        structure.guide.locs.mu_goal_x.copy_(torch.tensor([1.0, -1.0]))
        softplus = torch.distributions.transform_to(structure.guide.scale_constraint)
        structure.guide.scales.mu_goal_x_unconstrained.fill_(softplus.inv(torch.tensor(0.3)))
        structure.spread_unconstrained.copy_(torch.tensor([0.4, 0.4, 0.4]).log())
    structure.reset_test_latents()
    fresh = structure.posterior(test=True)
    assert set(fresh) == {"z_action_scale", "z_pole_length", "z_goal_x"}  # no global site
    loc, scale = fresh["z_goal_x"]
    assert loc[0].tolist() == pytest.approx([1.0, -1.0], abs=0.05)
    assert scale[0].tolist() == pytest.approx([math.hypot(0.3, 0.4)] * 2, abs=0.03)
    # adaptation fits the new value's latent, never the population posterior nor the spread
    before = {k: v.detach().clone() for k, v in structure.guide.named_parameters()}
    spread = structure.spread.detach().clone()
    adapter = Adapter(structure, lr=0.05)
    data = ReplayBuffer(FAMILY, [FAMILY.split("holdout")[0]])
    data.add(FAMILY.split("holdout")[0], torch.randn(64, 5), torch.rand(64, 1) * 2 - 1,
             torch.randn(64, 5), torch.randn(64))
    adapter.step(data, iterations=5, batch_size=32)
    for k, v in structure.guide.named_parameters():
        assert torch.equal(v, before[k]), k
    assert torch.equal(structure.spread, spread)
    assert not torch.equal(structure.posterior(test=True)["z_goal_x"][0], loc)
    # the planner's test latents: each particle its own draw of mu and of the new value
    latents = structure.latents(Context.test(FAMILY), 200)
    assert latents["reward"].shape == (200, 4) and latents["reward"].std(0).min() > 0.2


def test_builtin_fresh_latents_start_exactly_at_the_standard_normal():
    from ghp_pyro.models import Structured

    pyro.clear_param_store()
    structure = Structured(FAMILY, FAMILY.split("train"), 5, 1, SMALL)
    assert structure.global_sites == ()
    for loc, scale in structure.posterior(test=True).values():
        assert torch.equal(loc, torch.zeros_like(loc))
        assert torch.equal(scale, torch.ones_like(scale))


def test_a_learned_prior_scale_and_settings_survive_save_and_load(tmp_path):
    from ghp_pyro.adaptation import FittedRun

    structure_file = readme_file(tmp_path)
    config = tmp_path / "settings.yaml"
    config.write_text("structure_args:\n  spread: 0.3\n")
    run = tmp_path / "run"
    r = CliRunner().invoke(main, ["fit", "--structure", str(structure_file), "--preset", "smoke",
                                  "--config", str(config), "--run-dir", str(run), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "spread: 0.3" in (run / "config.yaml").read_text()
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    (saved,) = [v for k, v in state["learner"]["structures"][0].items()
                if k.endswith("spread_unconstrained")]
    assert not torch.allclose(saved.exp(), torch.full((3,), 0.3))  # trained
    loaded = FittedRun.load(run).learner.structures[0]
    assert torch.equal(loaded.spread_unconstrained, saved)  # bit for bit
    r = CliRunner().invoke(main, ["adapt", "--run-dir", str(run), "--quiet"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["plot", str(run), "--sites", "mu_goal_x,z_goal_x"])
    assert r.exit_code == 0, r.output
    assert (run / "posteriors.png").stat().st_size > 1000


GOOD = '''
    def model(self, batch):
        with pyro.plate("goal_x_values", batch.num_contexts["goal_x"], dim=-1):
            z = pyro.sample("z_goal_x", self.standard_normal(2))
        self.likelihood(batch, None, batch.select(z, "goal_x"))
'''
BROKEN = {
    "a latent that does not fit the net": (
        GOOD.replace('batch.select(z, "goal_x"))',
                     'torch.cat([batch.select(z, "goal_x")] * 2, -1))'),
        "latent of size 4"),
    "a model that raises": (
        GOOD.replace("        self.likelihood", "        1 / 0\n        self.likelihood"),
        "raises ZeroDivisionError: division by zero"),
    "an attribute typo": (GOOD.replace("self.standard_normal", "self.standard_nromal"),
                          "raises AttributeError"),
    "a duplicate site": (GOOD.replace('        self.likelihood', '        pyro.sample("z_goal_x", '
                                      'self.standard_normal(2))\n        self.likelihood'),
                         "Multiple sample sites named 'z_goal_x'"),
    "a reserved plate": (GOOD.replace('"goal_x_values"', '"transitions"'),
                         "plate name 'transitions' is reserved"),
    "a reserved site": (GOOD.replace('"z_goal_x"', '"reward"'), "site name 'reward' is reserved"),
    "a pyro.param in the model": (
        GOOD.replace("        self.likelihood", '        pyro.param("scale", torch.ones(1))\n'
                     "        self.likelihood"),
        "calls pyro.param('scale')"),
    "an unknown factor": (GOOD.replace("def model", "def latent_dims(self):\n"
                                       '        return 0, 2 * len(self.family.factors_affecting('
                                       '"rewards"))\n\n    def model'),
                          "raises KeyError: 'rewards'"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_a_broken_structure_is_one_line_before_anything_is_written(tmp_path, case):
    body, expected = BROKEN[case]
    lines = ["import pyro", "import torch", "from ghp_pyro.structure import Structure", "",
             "", "class Broken(Structure):"]
    if "def latent_dims" not in body:
        lines += ["    def latent_dims(self):", "        return 0, 2", ""]
    source = "\n".join(lines) + body + "\n\nSTRUCTURE = Broken\n"
    path = tmp_path / "broken.py"
    path.write_text(source)
    run = tmp_path / "run"
    r = CliRunner().invoke(main, ["fit", "--structure", str(path), "--preset", "smoke",
                                  "--run-dir", str(run), "--quiet"])
    assert r.exit_code == 2, r.output
    assert len(r.output.strip().splitlines()) == 1, r.output
    assert expected in r.output, r.output
    assert not run.exists() and not (tmp_path / "latest").exists()


def test_structure_args_must_fit_the_structure(tmp_path):
    config = tmp_path / "settings.yaml"
    config.write_text("structure_args:\n  spred: 0.3\n")
    path = readme_file(tmp_path)
    r = CliRunner().invoke(main, ["fit", "--structure", str(path), "--preset", "smoke",
                                  "--config", str(config), "--run-dir", str(tmp_path / "run")])
    assert r.exit_code == 2 and "structure_args spred" in r.output, r.output
    assert not (tmp_path / "run").exists()
    r = CliRunner().invoke(main, ["fit", "--structure", "structured", "--preset", "smoke",
                                  "--config", str(config), "--run-dir", str(tmp_path / "run")])
    assert r.exit_code == 2 and "the built-in structured takes none" in r.output, r.output


def test_an_agent_plans_with_fixed_latents_and_posteriors_are_read_by_factor_value(smoke_run):
    from ghp_pyro.adaptation import FittedRun
    from ghp_pyro.run_dir import RunError

    run = FittedRun.load(smoke_run)
    structure = run.learner.structures[0]
    loc, scale = run.posterior("goal_x", 1.0)
    i = FAMILY.factor("goal_x").index(1.0)
    assert torch.equal(loc, structure.posterior()["z_goal_x"][0][i])
    assert torch.equal(scale, structure.posterior()["z_goal_x"][1][i])
    for bad, message in ((("goal_x", 0.25), "goal_x has no value 0.25"),
                         (("goal", 1.0), "unknown factor 'goal'")):
        with pytest.raises(RunError, match=message):
            run.posterior(*bad)

    task = FAMILY.split("train")[0]
    agent = run.agent(task, latents={"z_goal_x": loc})
    drawn = structure.latents_of(agent.contexts, 6, agent.fixed_latents)
    # the reward net takes [z_pole_length, z_goal_x]: the goal's part is fixed, the pole's drawn
    d = structure.factor_latent_dim("goal_x")
    assert torch.equal(drawn["reward"][0, :, -d:], loc.expand(6, d))
    assert drawn["reward"][0, :, :-d].std(0).min() > 0
    assert agent.act(np.zeros(5)).shape == (1,)
    with pytest.raises(RunError, match="no latent site 'z_goal' in this run; valid: z_pole_length"):
        run.agent(task, latents={"z_goal": loc})


def test_builtin_latent_sizes_per_factor(tmp_path):
    config = tmp_path / "sizes.yaml"
    config.write_text("model:\n  latent_dim: {pole_length: 1, action_scale: 2, goal_x: 3}\n")
    run = tmp_path / "run"
    r = CliRunner().invoke(main, ["fit", "--preset", "smoke", "--config", str(config),
                                  "--run-dir", str(run), "--quiet"])
    assert r.exit_code == 0, r.output
    from ghp_pyro.adaptation import FittedRun

    posterior = FittedRun.load(run).learner.structures[0].posterior()
    assert {k: v[0].shape[-1] for k, v in posterior.items()} == {
        "z_pole_length": 1, "z_action_scale": 2, "z_goal_x": 3}
    config.write_text("model:\n  latent_dim: {pole_length: 1}\n")
    r = CliRunner().invoke(main, ["fit", "--preset", "smoke", "--config", str(config),
                                  "--run-dir", str(tmp_path / "other"), "--quiet"])
    assert r.exit_code == 2, r.output
    assert "model.latent_dim lacks action_scale, goal_x" in r.output
    assert not (tmp_path / "other").exists()


def test_a_learned_prior_scale_resumes_bit_for_bit_after_a_kill(tmp_path):
    import os
    import subprocess
    import sys

    structure_file = readme_file(tmp_path)
    config = tmp_path / "two_rounds.yaml"
    config.write_text("loop:\n  rounds: 2\n")
    common = ["fit", "--structure", str(structure_file), "--preset", "smoke", "--config",
              str(config), "--quiet", "--threads", "1"]
    reference = tmp_path / "reference"
    assert CliRunner().invoke(main, [*common, "--run-dir", str(reference)]).exit_code == 0
    killed = tmp_path / "killed"
    # killed while writing its second checkpoint (the first round's is on disk)
    env = {**os.environ, "GHP_PYRO_CRASH_AT": "replace:checkpoint.pt@2"}
    proc = subprocess.run([sys.executable, "-m", "ghp_pyro.cli.main", *common, "--run-dir",
                           str(killed)], env=env, capture_output=True, timeout=300)
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]
    r = CliRunner().invoke(main, ["fit", "--resume", "--run-dir", str(killed), "--quiet"])
    assert r.exit_code == 0, r.output

    def spread(run):
        state = torch.load(run / "checkpoint.pt", weights_only=True)
        (value,) = [v for k, v in state["learner"]["structures"][0].items()
                    if k.endswith("spread_unconstrained")]
        return value

    assert torch.equal(spread(killed), spread(reference))


def test_a_global_site_marked_for_refitting_gets_a_fresh_guide_at_test_time(tmp_path):
    cls = load_structure(str(readme_file(tmp_path)))
    marked = type("Refitted", (cls,), {"refit_at_test": ("mu_goal_x",)})
    pyro.clear_param_store()
    structure = marked(FAMILY, FAMILY.split("train"), 5, 1, SMALL)
    assert "mu_goal_x" not in structure.global_sites
    fresh = structure.posterior(test=True)
    assert fresh["mu_goal_x"][0].shape == (2,)  # its own fresh guide, at its prior N(0, I)
    assert fresh["mu_goal_x"][1].tolist() == pytest.approx([1.0, 1.0], abs=0.05)
    assert fresh["z_goal_x"][1][0].tolist() == pytest.approx([math.hypot(1.0, 0.5)] * 2,
                                                             abs=0.05)
    wrong = type("Wrong", (cls,), {"refit_at_test": ("z_goal_x",)})
    with pytest.raises(StructureError, match="refit_at_test names 'z_goal_x', not a global"):
        wrong(FAMILY, FAMILY.split("train"), 5, 1, SMALL)


def test_a_reset_of_a_refitted_global_site_starts_it_over_whole(tmp_path):
    """A global site that ``refit_at_test`` names is shared by the test tasks: resetting it
    for one task puts all of it back at its prior, with a fresh optimizer, and leaves the
    tasks' own latents alone."""

    cls = load_structure(str(readme_file(tmp_path)))
    marked = type("Refitted", (cls,), {"refit_at_test": ("mu_goal_x",)})
    pyro.clear_param_store()
    pyro.set_rng_seed(0)
    structure = marked(FAMILY, FAMILY.split("train"), 5, 1, SMALL)
    tasks = FAMILY.split("holdout")[:1] + FAMILY.split("weak")[:1]
    data = {}
    for i, task in enumerate(tasks):
        g = torch.Generator().manual_seed(i)
        data[i] = ReplayBuffer(FAMILY, [task])
        data[i].add(task, torch.randn(40, 5, generator=g), torch.rand(40, 1, generator=g),
                    torch.randn(40, 5, generator=g), torch.rand(40, generator=g))
    adapter = Adapter(structure, lr=5e-2, num_tasks=2)
    start = structure.posterior(test=True)
    adapter.step_tasks(data, iterations=30, batch_size=16)
    moved = structure.posterior(test=True)
    assert (moved["mu_goal_x"][0] - start["mu_goal_x"][0]).abs().min() > 1e-3
    adapter.reset_sites(["mu_goal_x"], 1)
    after = structure.posterior(test=True)
    for part in (0, 1):  # loc and scale, every coordinate
        torch.testing.assert_close(after["mu_goal_x"][part], start["mu_goal_x"][part])
        torch.testing.assert_close(after["z_goal_x"][part], moved["z_goal_x"][part])
    guide = structure.test_guide
    for part in ("locs", "scales"):
        param = getattr(guide, part).mu_goal_x_unconstrained
        state = adapter.optim.row_state(param, 1)
        assert state["step"] == 0 and all(not v.any() for k, v in state.items() if k != "step")
