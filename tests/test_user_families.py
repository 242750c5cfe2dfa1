"""A user's task family, from a file or an installed package, through the command line: the
Pendulum example of docs/families/ at the smoke preset, real Gymnasium envs, real files."""

import ast
import hashlib
import json
import shlex
import shutil
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
from click.testing import CliRunner
from test_loop import kill_and_resume, read_jsonl

from ghp_pyro.cli.main import main
from ghp_pyro.envs import user_families
from ghp_pyro.envs.families import FAMILIES, get_family

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "docs" / "families" / "pendulum.py"


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture
def family_file(tmp_path) -> Path:
    """The example, copied where the test may move or delete it."""
    path = tmp_path / "pendulum.py"
    shutil.copy(EXAMPLE, path)
    return path


def test_the_example_family_runs_from_the_run_directory_alone(tmp_path, family_file):
    r = invoke("tasks", "--env", family_file)
    assert r.exit_code == 0, r.output
    assert r.output.startswith(f"pendulum-gravity-mass  ({family_file})")
    assert "holdout (3): gravity=11.0,mass=0.8" in r.output
    run = tmp_path / "run"
    r = invoke("fit", "--env", family_file, "--preset", "smoke", "--run-dir", run, "--quiet")
    assert r.exit_code == 0, r.output
    source = json.loads((run / "family" / "source.json").read_text())
    assert source == {"original": str(family_file), "sha256": hashlib.sha256(
        family_file.read_bytes()).hexdigest()}
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env"] == str(family_file) and summary["train"]["oracle_fraction"] is None
    family_file.unlink()  # from now on the run's own copy
    r = CliRunner().invoke(main, ["adapt", "--run-dir", str(run), "--task", "holdout",
                                  "--quiet"])
    assert r.exit_code == 0, r.output
    assert "the original" in r.output and "is gone" in r.output
    holdout = read_jsonl(run / "adapt" / "holdout" / "metrics.jsonl")
    assert [m["task"] for m in holdout] == [f"gravity=11.0,mass={m}" for m in (0.8, 1.0, 1.2)]
    assert all(m["oracle_fraction"] is None and m["return"] < 0 for m in holdout)
    assert invoke("evaluate", "--run-dir", run, "--quiet").exit_code == 0
    assert set(json.loads((run / "evaluation.json").read_text())["splits"]) == {"weak",
                                                                                "holdout"}
    r = invoke("plot", run)
    assert r.exit_code == 0 and (run / "learning_curves.png").exists(), r.output
    # a switch of the mass mid-episode goes through the family's retask
    r = invoke("adapt", "--run-dir", run, "--task", "weak", "--switch", "1@6:mass=0.8",
               "--quiet")
    assert r.exit_code == 0, r.output
    (switched,) = [p for p in (run / "adapt").iterdir() if "switch" in p.name]
    lines = read_jsonl(switched / "metrics.jsonl")
    for m in lines:  # a task of mass 0.8 already meets no change
        if m["task"].endswith("mass=0.8"):
            assert m["switch"] is None and "switched_to" not in m, m
        else:
            assert m["switch"] == "1@6:mass=0.8", m
            assert m["switched_to"] == m["task"].rsplit("mass=", 1)[0] + "mass=0.8", m
    assert any(m["switch"] for m in lines)


def readme_family_commands() -> list[list[str]]:
    """The README's commands for the example family, verbatim, each as its arguments."""
    text = (ROOT / "README.md").read_text()
    start = text.index("```bash", text.index("## Bringing your own task family"))
    block = text[start + len("```bash"): text.index("```", start + 1)]
    commands = [shlex.split(part) for line in block.strip().splitlines()
                for part in line.split("&&")]
    assert all(c[0] == "ghp-pyro" for c in commands), commands
    return [c[1:] for c in commands]


def test_the_readmes_family_commands_run_verbatim(tmp_path, monkeypatch):
    (tmp_path / "docs" / "families").mkdir(parents=True)
    shutil.copy(EXAMPLE, tmp_path / "docs" / "families" / "pendulum.py")
    monkeypatch.chdir(tmp_path)
    commands = readme_family_commands()
    assert [c[0] for c in commands] == ["tasks", "fit", "adapt", "evaluate", "plot"]
    for args in commands:
        r = CliRunner().invoke(main, args, catch_exceptions=False)
        assert r.exit_code == 0, (args, r.output)
    run = (tmp_path / "runs" / "latest").resolve()
    assert run.name == "pendulum_structured_seed0"
    assert (run / "family" / "pendulum.py").read_text() == EXAMPLE.read_text()
    assert (run / "evaluation.json").exists() and (run / "adaptation.png").exists()


def test_a_fit_of_a_family_file_killed_then_resumed_ends_as_an_uninterrupted_one(
        tmp_path, family_file):
    kill_and_resume(tmp_path, env_args=("--env", family_file))


def test_a_gym_id_and_a_task_env_function_make_different_tasks_differently(family_file):
    family = get_family(str(family_file))
    light, heavy = (family.task(gravity=10.0, mass=m) for m in (0.8, 1.2))
    envs = [family.make_env(t) for t in (light, heavy)]
    assert [e.unwrapped.m for e in envs] == [0.8, 1.2]
    assert [e.unwrapped.g for e in envs] == [10.0, 10.0]
    assert family.reset_options(light) is None  # Pendulum's reset takes no task
    family.set_task(envs[0], heavy)
    assert envs[0].unwrapped.m == 1.2
    assert get_family(str(family_file)) is family  # imported once per content


@pytest.mark.parametrize("structure", ["joint", "structured", "generalist", "specialist",
                                       "file"])
def test_every_structure_fits_a_user_family(tmp_path, family_file, structure):
    if structure == "file":  # a user's structure file beside the user's family file
        structure = tmp_path / "my_joint.py"
        structure.write_text("from ghp_pyro.models.joint import Joint\n\n\n"
                             "class MyJoint(Joint):\n    pass\n\n\nSTRUCTURE = MyJoint\n")
    run = tmp_path / "run"
    r = invoke("fit", "--env", family_file, "--structure", structure, "--preset", "smoke",
               "--run-dir", run, "--quiet")
    assert r.exit_code == 0, r.output
    r = invoke("adapt", "--run-dir", run, "--task", "holdout", "--quiet")
    assert r.exit_code == 0 and "holdout: return -" in r.output, r.output


TINY_PACKAGE = '''
import gymnasium as gym

from ghp_pyro.envs.families import Factor, TaskFamily


def make(task):
    return gym.make("Pendulum-v1", g=task["gravity"])


FAMILY = TaskFamily(name="tiny-pendulum", gym_id=None, termination=None,
                    factors=(Factor("gravity", (9.0, 10.0, 11.0), ("dynamics",)),),
                    num_train=3, num_weak=0, make_task_env=make)
'''


def test_a_family_installed_through_the_entry_point_group_is_listed_and_fits(
        tmp_path, monkeypatch):
    (tmp_path / "tiny_families.py").write_text(TINY_PACKAGE)
    monkeypatch.syspath_prepend(str(tmp_path))
    point = EntryPoint("tiny-pendulum", "tiny_families:FAMILY", user_families.ENTRY_POINT_GROUP)
    monkeypatch.setattr(user_families, "entry_points",
                        lambda group: [point] if group == user_families.ENTRY_POINT_GROUP
                        else [])
    user_families.load_installed.cache_clear()
    r = invoke("tasks")
    assert r.exit_code == 0 and "tiny-pendulum  (made by its make_task_env)" in r.output
    r = invoke("fit", "--env", "tiny-pendulum", "--preset", "smoke", "--run-dir",
               tmp_path / "run", "--quiet")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["env"] == "tiny-pendulum"
    user_families.load_installed.cache_clear()
    sys.modules.pop("tiny_families", None)


BAD_FAMILIES = {
    "does not import": ("FAMILY = (\n", "does not import: SyntaxError"),
    "has no family": ("X = 1\n", "has no TaskFamily named FAMILY"),
    "a factor the env does not take": (
        "from ghp_pyro.envs.families import Factor, TaskFamily\n"
        "FAMILY = TaskFamily(name='p', gym_id='Pendulum-v1', termination=None, num_train=2,\n"
        "    num_weak=0, factors=(Factor('length', (1.0, 2.0), ('dynamics',)),))\n",
        "its env does not take the task length=1.0: TypeError"),
    "splits it cannot fill": (
        "from ghp_pyro.envs.families import Factor, TaskFamily\n"
        "FAMILY = TaskFamily(name='p', gym_id='Pendulum-v1', termination=None, num_train=2,\n"
        "    num_weak=3, factors=(Factor('g', (9.0, 10.0), ('dynamics',)),))\n",
        "cannot fill the weak split: 3 tasks asked, 0 unseen combinations"),
    "spaces that are not Box": (
        "import gymnasium as gym\n"
        "from ghp_pyro.envs.families import Factor, TaskFamily\n"
        "def make(task):\n"
        "    env = gym.make('CartPole-v1')\n"
        "    env.unwrapped.length = task['length']\n"
        "    return env\n"
        "FAMILY = TaskFamily(name='c', gym_id=None, termination=None, num_train=2,\n"
        "    num_weak=0, factors=(Factor('length', (0.5, 1.0), ('dynamics',)),),\n"
        "    make_task_env=make)\n",
        "its env's action space is Discrete, not Box"),
}


@pytest.mark.parametrize("problem", list(BAD_FAMILIES))
def test_a_bad_family_file_is_one_line_exit_2_and_nothing_written(tmp_path, problem):
    text, message = BAD_FAMILIES[problem]
    path = tmp_path / "family.py"
    path.write_text(text)
    run = tmp_path / "run"
    r = CliRunner().invoke(main, ["fit", "--env", str(path), "--preset", "smoke",
                                  "--run-dir", str(run), "--quiet"])
    assert r.exit_code == 2 and message in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output
    assert not run.exists()


def _family_name_comparisons(paths: list[Path]) -> list[str]:
    """``file:line`` of each comparison with a built-in family's name or gym id."""
    names = {*FAMILIES, *(f.gym_id for f in FAMILIES.values())}
    found = []
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare):
                constants = [c.value for c in (node.left, *node.comparators)
                             if isinstance(c, ast.Constant)]
                if set(constants) & names:
                    where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path.name
                    found.append(f"{where}:{node.lineno}")
    return found


def test_nothing_outside_the_envs_compares_a_familys_name(tmp_path):
    """The built-in families are declared as a user's is: no code but envs/ asks which one
    it has (and the scan finds such a question where one is asked)."""
    paths = [p for top in ("ghp_pyro", "models", "cli") for p in (ROOT / top).rglob("*.py")
             if "envs" not in p.parts]
    assert len(paths) > 40
    found = _family_name_comparisons(paths)
    assert not found, found
    asks = tmp_path / "asks.py"
    asks.write_text("def f(family):\n    x = 1\n    return family.name == 'cartpole-swingup'\n")
    assert _family_name_comparisons([asks]) == ["asks.py:3"]
