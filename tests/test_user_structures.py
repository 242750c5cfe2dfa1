"""Structures as a Pyro user writes them: global sites, learned priors, settings, early errors."""

import math
from pathlib import Path

import pyro
import pytest
import torch
from click.testing import CliRunner

from ghp_pyro.buffer import Context, ReplayBuffer
from ghp_pyro.cli.main import main
from ghp_pyro.envs.families import get_family
from ghp_pyro.inference import Adapter
from ghp_pyro.models import load_structure
from ghp_pyro.structure import ModelConfig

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
    from ghp_pyro.adaptation import Run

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
    loaded = Run.load(run).learner.structures[0]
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
                         "z_goal_x"),
    "a reserved plate": (GOOD.replace('"goal_x_values"', '"transitions"'),
                         "plate name 'transitions' is reserved"),
    "a reserved site": (GOOD.replace('"z_goal_x"', '"reward"'), "site name 'reward' is reserved"),
    "a pyro.param in the model": (
        GOOD.replace("        self.likelihood", '        pyro.param("scale", torch.ones(1))\n'
                     "        self.likelihood"),
        "calls pyro.param('scale')"),
    "an unknown factor": (GOOD.replace('"z_goal_x", self', '"z_goal_x", self')
                          .replace("def model", "def latent_dims(self):\n"
                                   '        return 0, 2 * len(self.family.factors_affecting('
                                   '"rewards"))\n\n    def model'),
                          "raises"),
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
