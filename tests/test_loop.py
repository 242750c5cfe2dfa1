"""Algorithm 1 end to end through the command line, at the smoke preset."""

import ast
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from click.testing import CliRunner

from ghp_pyro.cli.main import main
from ghp_pyro.config import resolve
from ghp_pyro.envs.families import get_family
from ghp_pyro.loop import batches, schedule

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_structure(name: str = "three_factor.py") -> str:
    """One of the README's walk-through structures, verbatim: the docs must run."""
    text = README.read_text()
    start = text.index(f"# {name}")
    return text[start: text.index("```", start)]


def invoke(*args):
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    return result


def strip_timing(lines):
    return [{k: v for k, v in m.items() if k != "wall_s"} for m in lines]


def read_jsonl(path):
    return [json.loads(x) for x in Path(path).read_text().splitlines()]


CASES = [(env, s) for env in ("cartpole-swingup", "crippled-leg-direction-ant")
         for s in ("joint", "structured", "generalist", "specialist")]
# the README's structures are for the cartpole family
CASES += [("cartpole-swingup", "three_factor.py"), ("cartpole-swingup", "hierarchical.py")]


@pytest.mark.parametrize(("env", "structure"), CASES)
def test_smoke_fit_adapt_evaluate_plot(tmp_path, env, structure):
    if structure.endswith(".py"):
        path = tmp_path / structure
        path.write_text(readme_structure(structure))
        structure = str(path)
    run = tmp_path / "run"
    torch.set_num_threads(2)  # what --threads 1 must change
    r = invoke("fit", "--env", env, "--structure", structure, "--preset", "smoke",
               "--run-dir", run, "--threads", 1, "--quiet")
    assert r.exit_code == 0, r.output
    assert torch.get_num_threads() == 1
    cfg = resolve(env, "smoke")
    tasks = get_family(env).split("train")
    metrics = read_jsonl(run / "metrics.jsonl")
    assert len(metrics) == len(schedule(cfg, tasks))
    assert {m["phase"] for m in metrics} == {"random", "train"}
    assert metrics[-1]["total_steps"] == sum(m["steps"] for m in metrics)
    train_lines = [m for m in metrics if m["phase"] == "train"]
    assert all(len(m["member_nll"]) == cfg.model.ensemble_size for m in train_lines)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env"] == env and summary["total_steps"] == metrics[-1]["total_steps"]
    assert summary["threads"] == 1
    # where it ran: the CPU (fits are deterministic per seed and CPU) and the source's commit
    from ghp_pyro.machine import cpu_model
    assert summary["cpu"] == cpu_model() and summary["cpu"]
    git = subprocess.run(["git", "-C", str(Path(__file__).parent), "rev-parse", "HEAD"],
                         capture_output=True, text=True)
    if git.returncode == 0:  # a checkout: its commit, marked where the tree was edited
        assert summary["commit"].split("+")[0] == git.stdout.strip()
    assert torch.load(run / "checkpoint.pt", weights_only=True)["episode"] == len(metrics)

    r = invoke("adapt", "--run-dir", run, "--task", "holdout", "--quiet")
    assert r.exit_code == 0, r.output
    adapt_lines = read_jsonl(run / "adapt" / "holdout" / "metrics.jsonl")
    assert len(adapt_lines) == len(get_family(env).split("holdout"))
    assert all(m["phase"] == "adapt" and m["adapt_rounds"] >= 1 for m in adapt_lines)

    r = invoke("evaluate", "--run-dir", run, "--episodes", 1, "--quiet")
    assert r.exit_code == 0, r.output
    evaluation = json.loads((run / "evaluation.json").read_text())
    assert set(evaluation["splits"]) == {"weak", "holdout"}
    assert "holdout" in r.output and "weak" in r.output

    r = invoke("plot", run)
    assert r.exit_code == 0, r.output
    assert (run / "learning_curves.png").stat().st_size > 1000
    assert (run / "adaptation.png").exists()
    if env == "cartpole-swingup":
        assert all("oracle_fraction" in m for m in metrics)
        assert not any("reward_parts" in m for m in metrics + adapt_lines)
    else:  # the return, split into the parts the Ant env reports
        for m in metrics + adapt_lines:
            assert set(m["reward_parts"]) == {"forward", "ctrl", "survive"}, m
            assert sum(m["reward_parts"].values()) == pytest.approx(m["return"], abs=1e-3)
            # 1 per healthy step: all of them, or all but a last one that fell
            assert m["steps"] - 1 <= m["reward_parts"]["survive"] <= m["steps"], m


def test_same_seed_same_metrics(tmp_path):
    for name in ("a", "b"):
        r = invoke("fit", "--preset", "smoke", "--structure", "joint", "--run-dir",
                   tmp_path / name, "--quiet")
        assert r.exit_code == 0, r.output
    a = strip_timing(read_jsonl(tmp_path / "a" / "metrics.jsonl"))
    b = strip_timing(read_jsonl(tmp_path / "b" / "metrics.jsonl"))
    assert a == b


def fit_buffer(run_dir):
    """The replay buffer a fit's checkpoint holds (its episode files)."""
    from ghp_pyro.buffer import EpisodeStore
    from ghp_pyro.config import Config

    state = torch.load(Path(run_dir) / "checkpoint.pt", weights_only=True)
    family = get_family(Config.load(Path(run_dir) / "config.yaml").env)
    return EpisodeStore(Path(run_dir) / "transitions").load(family, state["buffer"])[0]


def kill_and_resume(tmp_path, at_line=None, env_args=()):
    """SIGKILL a fit once ``at_line`` metric lines are written (default: inside the planned
    episodes), resume it, and check it ends exactly as an uninterrupted fit (``env_args``:
    e.g. ``("--env", family_file)``)."""
    config = tmp_path / "slow.yaml"
    config.write_text("loop:\n  rounds: 2\n  episode_steps: 20\n")
    common = ["fit", "--preset", "smoke", "--structure", "structured", "--config", str(config),
              "--quiet", *map(str, env_args)]
    reference = tmp_path / "reference"
    assert invoke(*common, "--run-dir", reference).exit_code == 0
    expected = read_jsonl(reference / "metrics.jsonl")

    killed = tmp_path / "killed"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "ghp_pyro.cli.main", *common, "--run-dir", str(killed)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    target = len(expected) // 2 + 3 if at_line is None else at_line
    deadline = time.time() + 240
    metrics = killed / "metrics.jsonl"
    while time.time() < deadline:
        if metrics.exists() and len(metrics.read_text().splitlines()) >= target:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = torch.load(killed / "checkpoint.pt", weights_only=True)
    assert 0 < done["episode"] < len(expected)
    finished = metrics.read_text().splitlines()[: done["episode"]]

    r = invoke("fit", "--resume", "--run-dir", killed, "--quiet")
    assert r.exit_code == 0, r.output
    assert strip_timing(read_jsonl(metrics)) == strip_timing(expected)
    # a fit rerun from scratch would give the same lines but new timings: the finished ones
    # must be kept as they were, wall_s included
    assert metrics.read_text().splitlines()[: done["episode"]] == finished
    a, b = fit_buffer(reference), fit_buffer(killed)
    for key in ("obs", "act", "next_obs", "reward", "task_index"):
        assert torch.equal(getattr(a, key), getattr(b, key)), key


def test_sigkill_then_resume_continues_exactly(tmp_path):
    kill_and_resume(tmp_path)


@pytest.mark.soak
@pytest.mark.parametrize("at_line", [2, 6, 10, 14, 19, 24, 28])
def test_sigkill_at_any_episode_then_resume_continues_exactly(tmp_path, at_line):
    # The 10 random and 20 planned episodes of the smoke fit at 2 rounds: kills across both.
    kill_and_resume(tmp_path, at_line)


EXTEND = Path(__file__).resolve().parents[1] / "scripts" / "extend_fit.sh"


def test_extend_fit_sh_continues_a_finished_fit_as_the_longer_fit_would(tmp_path, smoke_run):
    # The ant-walk study's extended crippled-leg runs rest on this: rounds added to a finished
    # fit are the rounds a longer fit of the same seed plays.
    longer = tmp_path / "longer.yaml"
    longer.write_text("loop:\n  rounds: 2\n")
    r = invoke("fit", "--preset", "smoke", "--config", longer, "--run-dir", tmp_path / "two",
               "--quiet")
    assert r.exit_code == 0, r.output
    one_before = (smoke_run / "metrics.jsonl").read_text()

    env = {**os.environ, "GHP_PYRO": str(Path(sys.executable).with_name("ghp-pyro"))}
    extended = tmp_path / "extended"
    subprocess.run(["bash", str(EXTEND), str(smoke_run), str(extended), "2"], env=env,
                   check=True, stdout=subprocess.DEVNULL)
    assert strip_timing(read_jsonl(extended / "metrics.jsonl")) == strip_timing(
        read_jsonl(tmp_path / "two" / "metrics.jsonl"))
    assert json.loads((extended / "evaluation.json").read_text())
    assert (smoke_run / "metrics.jsonl").read_text() == one_before  # untouched
    # a second extension into the same directory is refused, nothing overwritten
    extended_before = (extended / "metrics.jsonl").read_text()
    again = subprocess.run(["bash", str(EXTEND), str(smoke_run), str(extended), "3"], env=env,
                           capture_output=True, text=True)
    assert again.returncode == 2 and "exists" in again.stderr
    assert (extended / "metrics.jsonl").read_text() == extended_before


COPY_RUN_FILES = Path(__file__).resolve().parents[1] / "scripts" / "copy_run_files.sh"


def test_copy_run_files_sh_copies_the_files_a_report_reads_and_nothing_else(tmp_path, smoke_run):
    runs = tmp_path / "runs"
    runs.mkdir()
    fit = smoke_run.rename(runs / "seed0")
    finished, unfinished = fit / "adapt" / "holdout", fit / "adapt" / "weak"
    for adaptation in (finished, unfinished):
        adaptation.mkdir(parents=True)
        (adaptation / "metrics.jsonl").write_text('{"episode": 0}\n')
        (adaptation / "posterior_trace.png").write_bytes(b"png")
    (finished / "summary.json").write_text("{}")
    (runs / "seed1").mkdir()  # a fit that did not finish
    (runs / "seed1" / "metrics.jsonl").write_text("")
    (runs / "latest").symlink_to(fit)
    out = tmp_path / "out"
    subprocess.run(["bash", str(COPY_RUN_FILES), str(runs), str(out), "*"], check=True)
    copied = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert copied == ["seed0/adapt/holdout/metrics.jsonl", "seed0/adapt/holdout/summary.json",
                      "seed0/config.yaml", "seed0/metrics.jsonl", "seed0/oracle.json",
                      "seed0/summary.json"]
    assert (out / "seed0" / "metrics.jsonl").read_bytes() == (fit / "metrics.jsonl").read_bytes()
    usage = subprocess.run(["bash", str(COPY_RUN_FILES), str(runs)], capture_output=True,
                           text=True)
    assert usage.returncode == 2 and usage.stderr.startswith("usage:")


def test_bad_inputs_are_one_line_exit_2_and_overwrite_nothing(tmp_path, smoke_run):
    run = smoke_run
    before = (run / "metrics.jsonl").read_text()
    particles = tmp_path / "particles.yaml"
    particles.write_text("planner:\n  particles: 3\n")
    evaluated = tmp_path / "evaluated"  # a committed run: results, no checkpoint
    evaluated.mkdir()
    (evaluated / "summary.json").write_text("{}")
    for args, message in [
        (("fit", "--preset", "smoke", "--run-dir", run), "already holds a run"),
        (("fit", "--structure", "hierarchical"), "valid: joint, structured"),
        (("fit", "--env", "hopper"), "unknown env 'hopper'"),
        (("fit", "--resume", "--run-dir", run, "--env", "direction-ant"), "holds a run of"),
        (("adapt", "--run-dir", run, "--task", "pole_length=3.0,action_scale=1.0,goal_x=0.0"),
         "valid: 0.5, 0.7, 0.9"),
        (("adapt", "--run-dir", run, "--task", "hold"), "unknown split or task 'hold'; valid: "
         "train, weak, holdout, wide, validation or one task as factor=value,... such as "),
        (("adapt", "--run-dir", tmp_path / "nowhere"), "not a run directory"),
        (("adapt", "--run-dir", run, "--threads", 0), "'--threads': 0 is not in the range x>=1"),
        (("adapt", "--run-dir", run, "--episodes", 0), "0 is not in the range x>=1"),
        (("fit", "--resume", "--run-dir", run, "--seed", 3), "with seed 0, not 3"),
        (("fit", "--preset", "smoke", "--config", particles, "--run-dir", tmp_path / "p"),
         "planner.particles (3) must be a multiple of model.ensemble_size (2)"),
        (("fit", "--preset", "smoke", "--run-dir", evaluated), "already holds a run (summary"),
    ]:
        r = CliRunner().invoke(main, [str(a) for a in args])
        assert r.exit_code == 2, (args, r.output)
        assert message in r.output, (args, r.output)
        assert len(r.output.strip().splitlines()) == 1, (args, r.output)
    assert (run / "metrics.jsonl").read_text() == before
    assert not (tmp_path / "p").exists()
    assert sorted(p.name for p in evaluated.iterdir()) == ["summary.json"]

    broken = tmp_path / "broken.py"
    broken.write_text("import pyro\nSTRUCTURE = 3\n")
    r = CliRunner().invoke(main, ["fit", "--structure", str(broken), "--run-dir",
                                  str(tmp_path / "b")])
    assert r.exit_code == 2 and "must be a subclass" in r.output
    assert not (tmp_path / "b").exists()


def test_corrupted_checkpoint_exits_2(smoke_run):
    run = smoke_run
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    for args in (("adapt", "--run-dir", run), ("fit", "--resume", "--run-dir", run)):
        r = CliRunner().invoke(main, [str(a) for a in args])
        assert r.exit_code == 2, r.output
        assert "not a readable ghp-pyro checkpoint" in r.output


def test_nan_loss_stops_naming_the_step_and_keeps_the_checkpoint(tmp_path):
    config = tmp_path / "nan.yaml"
    config.write_text("train:\n  lr: 1.0e+30\n")
    run = tmp_path / "run"
    r = CliRunner().invoke(main, ["fit", "--preset", "smoke", "--config", str(config),
                                  "--run-dir", str(run), "--quiet"])
    assert r.exit_code == 1, r.output
    assert "at SVI step" in r.output
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["episode"] == len(get_family("cartpole-swingup").split("train"))


@pytest.mark.parametrize(("override", "message"), [
    ("device: gpu", "device must be one of cpu, cuda, got 'gpu'"),
    ("structure: nope", "structure must be one of joint, structured, generalist, specialist or "
                        "a .py file, got 'nope'"),
    ("seed: 1.5", "seed must be an integer >= 0, got 1.5"),
    ("adapt:\n  every: 0", "every must be an integer >= 1, got 0"),
    ("loop:\n  rounds: -2", "rounds must be an integer >= 0, got -2"),
    ("train:\n  lr: fast", "config.train.lr must be a number, got 'fast'"),
    ("model:\n  ensemble_size: 0", "ensemble_size must be an integer >= 1, got 0"),
    # sizes that are not integers failed deep inside torch before
    ("model:\n  ensemble_size: 2.5", "ensemble_size must be an integer >= 1, got 2.5"),
    ("model:\n  reward_hidden: [32, 0]", "reward_hidden must be a list of integers >= 1"),
    ("planner:\n  horizon: 10.5", "horizon must be an integer >= 1, got 10.5"),
    ("planner:\n  population: '100'", "population must be an integer >= 1, got '100'"),
    ("planner:\n  init_std: 0", "init_std must be a number > 0, got 0"),
    ("planner:\n  alpha: 1", "alpha must be a number in [0, 1), got 1"),
    ("planner:\n  sampling: gauss", "sampling must be one of clip, truncated, got 'gauss'"),
])
def test_bad_config_values_are_one_line_exit_2(tmp_path, override, message):
    bad = tmp_path / "bad.yaml"
    bad.write_text(override + "\n")
    r = CliRunner().invoke(main, ["config", "--config", str(bad)])
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output


def test_malformed_yaml_names_the_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  dynamics_hidden: [64, 64\nseed: 3\n")
    r = CliRunner().invoke(main, ["config", "--config", str(bad)])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1
    assert "at line 3, column 5: expected ',' or ']'" in r.output, r.output


def test_yaml_exponent_without_a_dot_is_a_number(tmp_path):
    config = tmp_path / "lr.yaml"
    config.write_text("train:\n  lr: 3e-3\n")  # YAML 1.1 reads this as a string
    r = invoke("config", "--config", config)
    assert r.exit_code == 0 and "  lr: 0.003\n" in r.output


def test_config_prints_resolved_yaml(tmp_path):
    r = invoke("config", "--env", "crippled-leg-direction-ant", "--preset", "paper")
    assert r.exit_code == 0
    assert "dynamics_hidden:\n  - 256\n  - 256\n  - 256" in r.output
    assert "population: 512" in r.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("planner:\n  populaton: 3\n")
    r = CliRunner().invoke(main, ["config", "--config", str(bad)])
    assert r.exit_code == 2 and "unknown key(s) populaton" in r.output


def test_config_file_names_the_family_and_preset_and_flags_may_not_contradict_it(tmp_path):
    # The preset's values are those of the family and preset the file names (not the flags'
    # defaults relabelled), and a flag that says otherwise stops the command.
    ant = tmp_path / "ant.yaml"
    ant.write_text("env: direction-ant\npreset: smoke\nseed: 3\n")
    cfg = resolve(config_file=ant)
    assert (cfg.env, cfg.preset, cfg.seed) == ("direction-ant", "smoke", 3)
    assert cfg.to_dict() == resolve("direction-ant", "smoke", seed=3).to_dict()
    assert resolve("direction-ant", "smoke", ant, seed=4).seed == 4  # agreeing flags are fine
    for flag, message in ((["--env", "cartpole-swingup"], "--env cartpole-swingup, but"),
                          (["--preset", "cpu"], "--preset cpu, but")):
        r = CliRunner().invoke(main, ["config", "--config", str(ant), *flag])
        assert r.exit_code == 2 and message in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1
        r = CliRunner().invoke(main, ["fit", "--config", str(ant), *flag,
                                      "--run-dir", str(tmp_path / "run")])
        assert r.exit_code == 2 and message in r.output and not (tmp_path / "run").exists()
    ant.write_text("preset: fast\n")
    r = CliRunner().invoke(main, ["config", "--config", str(ant)])
    assert r.exit_code == 2 and "unknown preset 'fast'; valid: smoke, cpu, paper" in r.output


def test_readmes_python_example_runs_verbatim(tmp_path, monkeypatch, capsys):
    text = README.read_text()
    start = text.index("```python\nfrom ghp_pyro.buffer import ReplayBuffer")
    code = text[start + len("```python\n"): text.index("```", start + 10)]
    monkeypatch.chdir(tmp_path)
    assert invoke("fit", "--preset", "smoke", "--quiet").exit_code == 0  # makes runs/latest
    capsys.readouterr()
    exec(compile(code, "README.md", "exec"), {})
    posterior = ast.literal_eval(capsys.readouterr().out.strip())
    assert set(posterior) == {"z_pole_length", "z_action_scale", "z_goal_x"}
    mean, std = posterior["z_goal_x"]
    assert any(abs(m) > 1e-3 for m in mean) and any(abs(s - 1) > 1e-3 for s in std)  # adapted


def test_python_api_loads_acts_adapts_and_reads_the_posterior(smoke_run):
    from ghp_pyro.adaptation import FittedRun, TestTimeLearner
    from ghp_pyro.buffer import ReplayBuffer

    run = FittedRun.load(smoke_run)
    task = run.family.split("holdout")[0]
    learner = TestTimeLearner(run, task)
    prior = learner.posterior()
    obs, _ = run.env.reset(seed=0, options=run.family.env_task_kwargs(task))
    data = ReplayBuffer(run.family, [task])
    for _ in range(10):
        action = learner.agent.act(obs)
        assert action.shape == run.env.action_space.shape
        assert run.env.action_space.contains(action)
        next_obs, reward, *_ = run.env.step(action)
        data.add(task, obs[None], action[None], next_obs[None], [reward])
        obs = next_obs
    learner.update(data)
    after = learner.posterior()
    assert set(after) == {"z_pole_length", "z_action_scale", "z_goal_x"}
    assert after["z_goal_x"] != prior["z_goal_x"]
    # a training task's agent plans with that task's trained latents
    agent = run.agent(run.family.split("train")[0])
    assert agent.act(obs).shape == (1,)


def test_specialist_steps_set_each_per_task_models_training():
    from ghp_pyro.buffer import ReplayBuffer
    from ghp_pyro.episodes import env_dims, run_episode
    from ghp_pyro.learners import make_learner

    cfg = resolve("cartpole-swingup", "smoke", structure="specialist")
    family = get_family(cfg.env)
    tasks = family.split("train")
    env = family.make_env(tasks[0])
    buffer = ReplayBuffer(family, tasks)
    for i, task in enumerate(tasks):
        run_episode(env, family, task, None, cfg.loop.episode_steps, i).add_to(buffer, task)

    def adam_steps(trainer):
        states = trainer.optim.get_state().values()
        return {int(s["state"][0]["step"]) for s in states}

    for specialist_steps, expected in ((None, cfg.train.steps), (3, 3)):
        cfg.train.specialist_steps = specialist_steps
        learner = make_learner(cfg, family, tasks, *env_dims(env))
        learner.train(buffer, round_index=0)
        assert [adam_steps(t) for t in learner.trainers] == [{expected}] * len(tasks)


def test_two_runs_loaded_side_by_side_keep_their_own_weights(tmp_path, smoke_run):
    from ghp_pyro.adaptation import FittedRun

    r = invoke("fit", "--preset", "smoke", "--seed", 1, "--run-dir", tmp_path / "1", "--quiet")
    assert r.exit_code == 0, r.output
    first = FittedRun.load(smoke_run)  # seed 0
    before = first.learner.structures[0].posterior()
    second = FittedRun.load(tmp_path / "1")  # clears the store; a same-named structure
    a, b = first.learner.structures[0], second.learner.structures[0]
    assert a._pyro_name != b._pyro_name
    after = a.posterior()
    for site, (loc, scale) in before.items():
        assert torch.equal(after[site][0], loc) and torch.equal(after[site][1], scale)
        assert not torch.equal(b.posterior()[site][0], loc)

    # The optimizer's state follows the structure's name into a renamed twin, and a loaded
    # state is saved again before any step has consumed it (a resumed fit's next checkpoint).
    state = first.learner.state_dict()
    second.learner.load_state_dict(state)
    saved, loaded = state["optimizers"][0], second.learner.state_dict()["optimizers"][0]
    assert len(loaded) == len(saved) > 0
    assert all(k.startswith(b._pyro_name + ".") for k in loaded)
    for key, value in saved.items():
        twin = loaded[b._pyro_name + key[len(a._pyro_name):]]
        assert torch.equal(twin["state"][0]["exp_avg"], value["state"][0]["exp_avg"])


def test_resume_takes_the_structure_file_by_any_path_to_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("three_factor.py").write_text(readme_structure())
    common = ("--preset", "smoke", "--run-dir", "run", "--quiet")
    assert invoke("fit", "--structure", "three_factor.py", *common).exit_code == 0
    same = invoke("fit", "--resume", "--structure", str(tmp_path / "three_factor.py"), *common)
    assert same.exit_code == 0, same.output
    Path("other.py").write_text(readme_structure())
    r = CliRunner().invoke(main, ["fit", "--resume", "--structure", "other.py", *common])
    assert r.exit_code == 2 and "three_factor.py, not other.py" in r.output

    # The run records the file's absolute path, so it loads from any working directory ...
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    # (one task, written with spaces and out of order: its directory has the canonical name)
    r = invoke("adapt", "--run-dir", tmp_path / "run", "--task",
               "goal_x=0.5, pole_length=0.7, action_scale=1.0", "--episodes", "1", "--quiet")
    assert r.exit_code == 0, r.output
    assert [p.name for p in (tmp_path / "run" / "adapt").iterdir()] == [
        "pole_length-0.7_action_scale-1.0_goal_x-0.5"]
    # ... and a file edited since the fit: the run loads the copy it keeps, and says so.
    source = tmp_path / "three_factor.py"
    kept = tmp_path / "run" / "structure" / "three_factor.py"
    assert kept.read_text() == source.read_text()
    source.write_text(source.read_text().replace("DIM = 2", "DIM = 3"))
    r = CliRunner().invoke(main, ["adapt", "--run-dir", str(tmp_path / "run"), "--quiet"])
    assert r.exit_code == 0, r.output
    assert f"loading the run's own copy of three_factor.py ({kept})" in r.output
    assert "has changed since the fit" in r.output
    # A run written before runs kept their copy loads the original: edited, it no longer fits
    # its checkpoint (one line, exit 2).
    shutil.rmtree(kept.parent)
    r = CliRunner().invoke(main, ["adapt", "--run-dir", str(tmp_path / "run"), "--quiet"])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "does not fit structure" in r.output and "size mismatch" in r.output


def test_saving_a_run_after_another_cleared_the_store_is_a_clear_error(smoke_run):
    import pyro

    from ghp_pyro.adaptation import FittedRun
    from ghp_pyro.run_dir import RunError

    run = FittedRun.load(smoke_run)
    buffer = fit_buffer(smoke_run)
    run.learner.train(buffer, round_index=0)
    assert None not in run.learner.state_dict()["optimizers"][0]
    pyro.clear_param_store()  # what loading another run does
    with pytest.raises(RunError, match="save a run before loading another"):
        run.learner.state_dict()


def test_latest_points_at_the_last_run_and_leaves_a_users_file_alone(tmp_path):
    from ghp_pyro.run_dir import point_latest

    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        point_latest(tmp_path / name)
        assert (tmp_path / "latest").is_symlink()
        assert (tmp_path / "latest").resolve() == (tmp_path / name).resolve()
    (tmp_path / "latest").unlink()
    (tmp_path / "latest").write_text("mine\n")
    with pytest.warns(UserWarning, match="not a symlink; left as it is"):
        point_latest(tmp_path / "a")
    assert (tmp_path / "latest").read_text() == "mine\n"


@pytest.mark.skipif(torch.cuda.is_available(), reason="tests the machine without CUDA")
def test_a_run_trained_on_cuda_is_evaluated_and_plotted_on_the_cpu(smoke_run):
    run = smoke_run
    config = run / "config.yaml"
    config.write_text(config.read_text().replace("device: cpu", "device: cuda"))
    r = CliRunner().invoke(main, ["evaluate", "--run-dir", str(run), "--episodes", "1"])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "runs on cuda, which is not available here; valid: cpu (--device cpu)" in r.output
    assert not (run / "evaluation.json").exists()
    r = invoke("evaluate", "--run-dir", run, "--episodes", 1, "--device", "cpu", "--quiet")
    assert r.exit_code == 0, r.output
    assert json.loads((run / "evaluation.json").read_text())["splits"]
    assert invoke("plot", run).exit_code == 0
    assert (run / "posteriors.png").exists()


def test_a_structure_file_named_by_a_config_is_recorded_absolute(tmp_path, monkeypatch):
    from ghp_pyro.config import Config

    monkeypatch.chdir(tmp_path)
    Path("three_factor.py").write_text(readme_structure())
    Path("c.yaml").write_text("structure: three_factor.py\n")
    r = invoke("fit", "--config", "c.yaml", "--preset", "smoke", "--run-dir", "run", "--quiet")
    assert r.exit_code == 0, r.output
    saved = Config.load(tmp_path / "run" / "config.yaml").structure
    assert Path(saved).is_absolute() and Path(saved) == (tmp_path / "three_factor.py").resolve()
    # and --resume refuses a preset other than the run's, as it refuses another seed
    r = CliRunner().invoke(main, ["fit", "--resume", "--run-dir", "run", "--preset", "paper"])
    assert r.exit_code == 2 and "holds a run with preset smoke, not paper" in r.output, r.output


def test_a_fit_plays_each_round_in_lockstep_batches_from_where_it_resumes():
    cfg = resolve("cartpole-swingup", "smoke")
    tasks = get_family("cartpole-swingup").split("train")
    plan = schedule(cfg, tasks)
    assert [(b.episodes.start, b.episodes.stop) for b in batches(plan, 0)] == [(0, 10), (10, 20)]
    # a checkpoint an older version wrote mid-round: the round's remaining episodes first
    assert [(b.episodes.start, b.episodes.stop) for b in batches(plan, 14)] == [(14, 20)]
    assert batches(plan, 20) == []


def test_one_and_two_threads_give_identical_metrics_and_the_count_is_recorded(tmp_path,
                                                                             monkeypatch):
    import yaml

    runs = {n: tmp_path / f"threads{n}" for n in (1, 2)}
    for n, run in runs.items():
        r = invoke("fit", "--preset", "smoke", "--threads", n, "--run-dir", run, "--quiet")
        assert r.exit_code == 0, r.output
        assert yaml.safe_load((run / "config.yaml").read_text())["threads"] == n
        assert json.loads((run / "summary.json").read_text())["threads"] == n
    one, two = (strip_timing(read_jsonl(run / "metrics.jsonl")) for run in runs.values())
    assert one == two and len(one) == 20
    # --resume reuses the recorded count (here: 2), not the machine's default (here: 1)
    monkeypatch.setattr("ghp_pyro.machine.free_cores", lambda window_s=0.3: 1)
    torch.set_num_threads(1)
    (runs[2] / "summary.json").unlink()
    r = invoke("fit", "--resume", "--run-dir", runs[2], "--quiet")
    assert r.exit_code == 0 and "2 threads" in r.output, r.output
    assert json.loads((runs[2] / "summary.json").read_text())["threads"] == 2


def test_the_posterior_trace_gives_each_site_its_own_colour(smoke_run, monkeypatch):
    """Sites x dims lines outrun a 10-colour cycle: a colour per site, a style per dim."""
    from matplotlib.figure import Figure

    drawn = {}
    save = Figure.savefig

    def keep(fig, path, *args, **kwargs):
        drawn[Path(path).name] = fig
        return save(fig, path, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    assert invoke("adapt", "--run-dir", smoke_run, "--quiet").exit_code == 0
    assert invoke("plot", smoke_run).exit_code == 0
    lines = drawn["posteriors.png"].axes[-1].get_lines()
    colours = {}
    for line in lines:  # labels site[d]
        site, dim = line.get_label().rsplit("[", 1)
        colours.setdefault(site, set()).add(line.get_color() if isinstance(line.get_color(), str)
                                            else tuple(line.get_color()))
    assert len(lines) > 10 and len(colours) == 3
    assert all(len(c) == 1 for c in colours.values())
    assert len({next(iter(c)) for c in colours.values()}) == 3


def test_a_fit_plans_with_the_true_reward_where_the_family_knows_it(tmp_path, monkeypatch):
    """``true_reward: true`` (the reward-learning diagnostic): the cartpole plans every phase
    on its true reward; a family without a known model is refused before anything is
    written."""
    from ghp_pyro import agents

    planners = []  # (phase, plans on a true reward) of every planner made

    def recording(*args, **kwargs):
        planner = make_planner(*args, **kwargs)
        planners.append((args[4], planner.model.true_reward is not None))
        return planner

    make_planner = agents.make_planner
    monkeypatch.setattr(agents, "make_planner", recording)
    config = tmp_path / "c.yaml"
    config.write_text("true_reward: true\n")
    run = tmp_path / "run"
    r = invoke("fit", "--preset", "smoke", "--config", config, "--run-dir", run, "--quiet")
    assert r.exit_code == 0, r.output
    assert yaml.safe_load((run / "config.yaml").read_text())["true_reward"] is True
    assert invoke("evaluate", "--run-dir", run, "--episodes", 1, "--quiet").exit_code == 0
    assert {phase for phase, _ in planners} == {"train", "test"}
    assert all(on_true_reward for _, on_true_reward in planners), planners
    planners.clear()  # and a plain fit plans on its reward net
    assert invoke("fit", "--preset", "smoke", "--run-dir", tmp_path / "plain",
                  "--quiet").exit_code == 0
    assert planners and not any(on_true_reward for _, on_true_reward in planners)
    ant = tmp_path / "ant"
    r = invoke("fit", "--env", "crippled-leg-direction-ant", "--preset", "smoke", "--config",
               config, "--run-dir", ant, "--quiet")
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "has no known reward" in r.output and not ant.exists()


@pytest.mark.parametrize("structure", ["structured", "specialist"])
def test_a_training_rounds_minibatches_and_its_elbo_noise_are_separate_streams(monkeypatch,
                                                                                structure):
    """The bootstrap indices come from a generator of their own purpose, the ELBO's latent
    and guide draws from the global stream of another: never the same numbers."""
    from ghp_pyro.buffer import ReplayBuffer
    from ghp_pyro.episodes import env_dims, seed_for
    from ghp_pyro.inference import Trainer
    from ghp_pyro.learners import make_learner

    cfg = resolve("cartpole-swingup", "smoke", structure=structure)
    family = get_family(cfg.env)
    tasks = family.split("train")
    learner = make_learner(cfg, family, tasks, *env_dims(family.make_env(tasks[0])))
    seen = []

    def fit(self, data, steps, batch_size, generator=None):
        seen.append((generator.initial_seed(), torch.initial_seed()))
        return [0.0]

    monkeypatch.setattr(Trainer, "fit", fit)
    learner.train(ReplayBuffer(family, tasks), 3)
    bootstrap, noise = seed_for(cfg, "bootstrap", 3), seed_for(cfg, "train", 3)
    assert bootstrap != noise and seen[0] == (bootstrap, noise)


def test_train_tasks_fits_the_first_training_tasks_alone(tmp_path):
    from ghp_pyro.adaptation import FittedRun

    run = tmp_path / "run"
    r = invoke("fit", "--preset", "smoke", "--structure", "specialist", "--set",
               "loop.train_tasks=2", "--run-dir", run, "--threads", 1, "--quiet")
    assert r.exit_code == 0, r.output
    first_two = [str(t) for t in get_family("cartpole-swingup").split("train")[:2]]
    metrics = read_jsonl(run / "metrics.jsonl")
    assert [m["task"] for m in metrics] == first_two * 2  # a random episode, one round
    assert len(FittedRun.load(run).learner.trainers) == 2  # its checkpoint: two task models
    too_many = invoke("fit", "--preset", "smoke", "--set", "loop.train_tasks=11",
                      "--run-dir", tmp_path / "none", "--quiet")
    assert too_many.exit_code == 2, too_many.output
    assert too_many.output.strip().splitlines()[-1] == (
        "Error: loop.train_tasks is 11, but cartpole-swingup has 10 training tasks; "
        "valid: 1 to 10")
    assert not (tmp_path / "none").exists()
