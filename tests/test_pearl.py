"""The PEARL baseline: encoder, SAC, task inference, resume, the command line (tiny budgets)."""

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from ghp_pyro.baselines.pearl import (
    ContextEncoder,
    PearlConfig,
    PearlLearner,
    PearlRun,
    TaskBuffers,
    context_of,
    default_run_dir,
    fit_pearl,
    is_pearl_run,
    pearl_preset,
    training_tasks,
)
from ghp_pyro.checkpoint import CheckpointError, save_checkpoint
from ghp_pyro.cli.main import main
from ghp_pyro.cli.pearl import ENV_NAMES, PRESETS, TASK_SETS, pearl
from ghp_pyro.config import ConfigError
from ghp_pyro.envs.families import get_family
from ghp_pyro.episodes import Progress, reseed
from ghp_pyro.scores import fraction


@pytest.fixture(autouse=True)
def single_thread(fresh_pyro):
    """After conftest's fixture: one thread, as the shared CPU asks."""
    torch.set_num_threads(1)


def read_jsonl(path):
    return [json.loads(x) for x in Path(path).read_text().splitlines()]


def strip_timing(lines):
    return [{k: v for k, v in m.items() if k != "wall_s"} for m in lines]


def tiny(**overrides):
    """A smoke config for a synthetic task: 1-D observations and actions."""
    return pearl_preset("cartpole-swingup", "smoke", **overrides)


# ---------------------------------------------------------------------------------------------
# 1. The encoder


def test_encoder_is_permutation_invariant_product_of_gaussians():
    torch.manual_seed(0)
    encoder = ContextEncoder(context_dim=7, latent_dim=5, hidden=(32, 32))
    context = torch.randn(3, 60, 7)
    loc, var = encoder(context)
    perm = torch.randperm(60)
    loc_p, var_p = encoder(context[:, perm])
    assert loc.shape == var.shape == (3, 5)
    torch.testing.assert_close(loc_p, loc, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(var_p, var, atol=1e-5, rtol=1e-5)
    # A product: the same context twice is twice the evidence (half the variance, same mean).
    loc2, var2 = encoder(torch.cat([context, context], 1))
    torch.testing.assert_close(var2, var / 2, atol=1e-6, rtol=1e-4)
    torch.testing.assert_close(loc2, loc, atol=1e-5, rtol=1e-4)
    # Different tasks' contexts give different posteriors (the rows are not mixed).
    assert not torch.allclose(loc[0], loc[1])


# ---------------------------------------------------------------------------------------------
# 2. Task inference: two tasks whose reward differs in sign


def test_posteriors_of_two_reward_tasks_separate_after_training():
    reseed(0)
    cfg = tiny(latent_dim=2, hidden=(32, 32), encoder_hidden=(32,), meta_batch=4,
               batch_size=32, context_batch=16, lr=3e-3, discount=0.5)
    learner = PearlLearner(cfg, obs_dim=1, act_dim=1)
    buffers = TaskBuffers(2, 1, 1, capacity=1000)
    rng = np.random.default_rng(0)
    for task, sign in enumerate((1.0, -1.0)):  # r = a on task 0, r = -a on task 1
        x, a = rng.uniform(-1, 1, (500, 1)), rng.uniform(-1, 1, (500, 1))
        buffers.add(task, x, a, sign * a[:, 0], x, np.zeros(500))

    def posteriors():
        out = []
        for task in (0, 1):
            ctx = context_of(buffers.sample(torch.tensor([task]), 32), True)[0]
            loc, var = learner.posterior(ctx)
            out.append((loc, var.sqrt()))
        return out

    (m0, s0), (m1, s1) = posteriors()
    assert (m0 - m1).norm() < 2 * max(s0.max(), s1.max())  # untrained: not separated
    losses = learner.train(buffers, buffers, 400)  # the Bellman loss trains the encoder
    assert all(np.isfinite(v) for v in losses.values())
    (m0, s0), (m1, s1) = posteriors()
    assert (m0 - m1).norm() > 2 * max(s0.max(), s1.max()), (m0, s0, m1, s1)


# ---------------------------------------------------------------------------------------------
# 3. SAC on one easy task


def point_episode(policy, seed, steps=15):
    """A 1-D point from x ~ 0 to the goal x = 1; reward -|x - 1|; x' = x + 0.25 a."""
    rng = np.random.default_rng(seed)
    x = float(rng.normal(0.0, 0.05))
    obs, act, rew, nxt = [], [], [], []
    for _ in range(steps):
        o = np.array([x], np.float32)
        a = np.asarray(policy(o), np.float32).reshape(1)
        x = float(np.clip(x + 0.25 * a[0], -3.0, 3.0))
        obs.append(o), act.append(a), nxt.append(np.array([x], np.float32))
        rew.append(-abs(x - 1.0))
    return np.stack(obs), np.stack(act), np.array(rew), np.stack(nxt), np.zeros(steps)


def test_sac_beats_a_random_policy_on_an_easy_task():
    reseed(0)
    cfg = tiny(latent_dim=1, hidden=(32, 32), meta_batch=1, batch_size=64, context_batch=8,
               discount=0.9, lr=3e-3)
    learner = PearlLearner(cfg, obs_dim=1, act_dim=1)
    replay, context = TaskBuffers(1, 1, 1, 10_000), TaskBuffers(1, 1, 1, 10_000)
    z = torch.zeros(1)  # one task: z carries nothing
    for it in range(15):
        data = point_episode(lambda o: learner.act(o, z), 1000 + it)
        replay.add(0, *data)
        context.add(0, *data)
        learner.train(replay, context, 40)
    rng = np.random.default_rng(0)
    trained = np.mean([point_episode(lambda o: learner.act(o, z, deterministic=True), s)[2].sum()
                       for s in range(5)])
    random = np.mean([point_episode(lambda o: rng.uniform(-1, 1, 1), s)[2].sum()
                      for s in range(5)])
    # Random: about -16; straight to the goal: about -1.5.
    assert trained > random + 8.0, (trained, random)


# ---------------------------------------------------------------------------------------------
# 4. Checkpoints and resume


class Stop(Exception):
    pass


def stop_after(iterations: int) -> Progress:
    count = {"n": 0}

    def advance(line: dict) -> None:
        count["n"] += 1
        if count["n"] == iterations:
            raise Stop

    return Progress(advance=advance)


def test_resume_continues_exactly_and_a_bad_checkpoint_is_named(tmp_path):
    cfg = pearl_preset("cartpole-swingup", "smoke", iterations=3, oracle_preset=None,
                       posterior_episodes=1)
    reference = tmp_path / "reference"
    summary = fit_pearl(cfg, get_family(cfg.env), reference)
    expected = read_jsonl(reference / "metrics.jsonl")
    assert summary["total_steps"] == expected[-1]["total_steps"]
    assert {m["iteration"] for m in expected} == {0, 1, 2}
    assert {m["phase"] for m in expected} == {"initial", "prior", "posterior", "posterior_rl"}
    assert all(m["oracle_fraction"] is None for m in expected)

    run = tmp_path / "run"
    with pytest.raises(Stop):
        fit_pearl(cfg, get_family(cfg.env), run, progress=stop_after(1))
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == 1 and 0 < state["episode"] < len(expected)
    # A kill inside the next iteration: lines past the checkpoint, the last one cut short.
    partial = json.dumps({**expected[state["episode"]], "return": 123.0}) + "\n"
    metrics = run / "metrics.jsonl"
    finished = metrics.read_text().splitlines()[: state["episode"]]
    metrics.write_text(metrics.read_text() + partial + '{"episode": 9')
    seen: dict = {"iterations": []}
    fit_pearl(cfg, get_family(cfg.env), run, resume=True, progress=Progress(
        start=lambda total, done, desc: seen.update(done=done),
        advance=lambda line: seen["iterations"].append(line["iteration"])))
    assert seen == {"done": 1, "iterations": [1, 2]}  # it went on, it did not start over
    assert strip_timing(read_jsonl(metrics)) == strip_timing(expected)
    assert metrics.read_text().splitlines()[: state["episode"]] == finished
    a = torch.load(reference / "checkpoint.pt", weights_only=True)
    b = torch.load(run / "checkpoint.pt", weights_only=True)
    for net, params in a["learner"]["nets"].items():
        for name, value in params.items():
            assert torch.equal(value, b["learner"]["nets"][net][name]), (net, name)
    for key in ("obs", "act", "reward", "size"):
        assert torch.equal(a["replay"][key], b["replay"][key]), key

    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a readable ghp-pyro checkpoint"):
        fit_pearl(cfg, get_family(cfg.env), run, resume=True)
    with pytest.raises(CheckpointError, match="not a readable ghp-pyro checkpoint"):
        PearlRun.load(run).evaluate()
    r = CliRunner().invoke(pearl, ["--resume", "--run-dir", str(run), "--quiet"])
    assert r.exit_code == 2 and "not a readable ghp-pyro checkpoint" in r.output, r.output
    save_checkpoint(run / "checkpoint.pt", {"env": "cartpole-swingup", "episode": 3})
    with pytest.raises(CheckpointError, match="not a PEARL checkpoint"):
        fit_pearl(cfg, get_family(cfg.env), run, resume=True)


# ---------------------------------------------------------------------------------------------
# 5. The command line and the evaluation


def test_each_episode_is_scored_against_the_oracle_return_of_its_own_task(tmp_path,
                                                                          monkeypatch):
    """At the smoke budget no oracle swings the pole up (the test below sees every line
    unscored); here the oracle returns a known amount per task, so every training line must
    carry its return over its own task's oracle return, and every test line too."""
    from ghp_pyro import oracle

    train = get_family("cartpole-swingup").split("train")

    def known_return(cfg, family, env, task, phase, cache_path, start_seed=None):
        return 10.0 + 10.0 * train.index(task) if task in train else 50.0

    monkeypatch.setattr(oracle, "oracle_return", known_return)
    run = tmp_path / "cartpole-swingup_pearl_seed0"
    r = CliRunner().invoke(pearl, ["--preset", "smoke", "--run-dir", str(run), "--quiet"],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    metrics = read_jsonl(run / "metrics.jsonl")
    assert metrics
    for m in metrics:
        task = next(t for t in train if str(t) == m["task"])
        want = m["return"] / (10.0 + 10.0 * train.index(task))
        assert m["oracle_fraction"] == pytest.approx(want, abs=1e-3), m
    PearlRun.load(run).evaluate(episodes=1)
    holdout = read_jsonl(run / "adapt" / "eval_holdout" / "metrics.jsonl")
    assert holdout and all(m["oracle_fraction"] == pytest.approx(m["return"] / 50.0, abs=1e-3)
                           for m in holdout), holdout


def test_cli_smoke_run_then_evaluate_then_the_protocol_report(tmp_path):
    run = tmp_path / "pearl_runs" / "cartpole-swingup_pearl_seed0"
    r = CliRunner().invoke(pearl, ["--preset", "smoke", "--run-dir", str(run), "--quiet",
                                   "--reward-scale", "20"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    for name in ("config.yaml", "metrics.jsonl", "summary.json", "checkpoint.pt"):
        assert (run / name).exists(), name
    assert is_pearl_run(run)
    assert PearlConfig.load(run / "config.yaml").reward_scale == 20.0
    r = CliRunner().invoke(pearl, ["--resume", "--run-dir", str(run), "--reward-scale", "5"])
    assert r.exit_code == 2 and "holds a run of reward scale 20.0, not 5.0" in r.output, r.output
    cfg = pearl_preset("cartpole-swingup", "smoke")
    tasks = get_family("cartpole-swingup").split("train")
    metrics = read_jsonl(run / "metrics.jsonl")
    per_iteration = cfg.tasks_per_iteration * (cfg.prior_episodes + cfg.extra_posterior_episodes)
    assert len(metrics) == len(tasks) * cfg.initial_episodes + cfg.iterations * per_iteration
    assert [m["episode"] for m in metrics] == list(range(len(metrics)))
    assert {m["phase"] for m in metrics} == {"initial", "prior", "posterior_rl"}
    assert metrics[-1]["total_steps"] == sum(m["steps"] for m in metrics)
    oracle = {key.split("|")[0]: ret
              for key, ret in json.loads((run / "oracle.json").read_text()).items()}
    assert set(oracle) == {str(t) for t in tasks}  # each training task's, kept in the run
    for m in metrics:  # each line scored against its task's oracle, where that did the task
        expected = fraction(m["return"], oracle[m["task"]])
        if expected is None:
            assert m["oracle_fraction"] is None, m
        else:
            assert m["oracle_fraction"] == pytest.approx(expected, abs=1e-3), m
    assert "q_loss" in metrics[-1] and "q_loss" not in metrics[0]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["structure"] == "pearl" and summary["env"] == "cartpole-swingup"
    assert summary["total_steps"] == metrics[-1]["total_steps"]
    assert summary["train"]["return"] is not None
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == cfg.iterations and state["episode"] == len(metrics)

    # Resuming a finished run does nothing more.
    r = CliRunner().invoke(pearl, ["--resume", "--run-dir", str(run), "--quiet"])
    assert r.exit_code == 0, r.output
    assert len(read_jsonl(run / "metrics.jsonl")) == len(metrics)

    result = PearlRun.load(run).evaluate(episodes=2)
    assert set(result["splits"]) == {"weak", "holdout"}
    assert json.loads((run / "evaluation.json").read_text()) == result
    family = get_family("cartpole-swingup")
    for split in ("weak", "holdout"):
        lines = read_jsonl(run / "adapt" / f"eval_{split}" / "metrics.jsonl")
        assert len(lines) == 2 * len(family.split(split))
        assert [m["z_source"] for m in lines[:2]] == ["prior", "posterior"]
        assert lines[1]["context_transitions"] == lines[0]["steps"]
        s = json.loads((run / "adapt" / f"eval_{split}" / "summary.json").read_text())
        assert s["episodes_per_task"] == 2 and len(s["tasks"]) == len(family.split(split))
        firsts = [m["return"] for m in lines if m["episode"] == 0]
        assert s["first_episode_return"] == pytest.approx(np.mean(firsts), abs=1e-4)
    summary = json.loads((run / "summary.json").read_text())
    assert {"weak", "holdout"} <= set(summary)

    # The protocol's report puts the run beside the committed protocol runs.
    out = tmp_path / "report"
    out.mkdir()
    script = Path(__file__).parents[1] / "scripts" / "protocol_report.py"

    spec = importlib.util.spec_from_file_location("protocol_report", script)
    protocol_report = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(protocol_report)
    # 12-step episodes: the oracle never swings up, so the run has no fraction to compare
    protocol_report.pearl_report([], [run], out)
    assert json.loads((out / "pearl.json").read_text()) == {"runs": {}, "unscored": [run.name]}
    assert f"no oracle fraction (its oracle did none of its tasks): {run.name}" in (
        out / "pearl.md").read_text()
    # Scored as against an oracle that did every task, the run has a curve and ratios.
    cache = run / "oracle.json"
    cache.write_text(json.dumps({k: 100.0 for k in json.loads(cache.read_text())}))
    (run / "metrics.jsonl").write_text("".join(
        json.dumps(dict(m, oracle_fraction=m["return"] / 100.0)) + "\n" for m in metrics))
    done = subprocess.run([sys.executable, str(script), "--pearl-runs", str(run.parent),
                           "--true-reward-runs", str(tmp_path / "none"), "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    # Each comparison's seed-by-seed differences are the ones its verdict rests on.
    verdicts = json.loads((out / "verdicts.json").read_text())
    table = (out / "verdicts.md").read_text()
    for t in verdicts["comparisons"]:
        row = f"| {t['a']} - {t['b']} ({t['metric']}) | "
        cells = " | ".join(f"{v:+.3f}" for v in t["per_seed"])
        assert row + cells + " |" in table and len(t["per_seed"]) == len(verdicts["seeds"])
    eff = json.loads((out / "pearl.json").read_text())
    (row,) = eff["runs"]["pearl"]
    assert 0 < eff["target_oracle_fraction"] < 1 and eff["window"] == 10
    if not row["reached"]:  # a lower bound: the whole budget over the model's steps
        assert row["steps"] == metrics[-1]["total_steps"]
    assert row["ratio"] == pytest.approx(row["steps"] / eff["model_steps"])
    assert 0 < row["level_steps"] <= row["total_steps"] and row["level_ratio"] > 0
    assert "| pearl | 0 |" in (out / "pearl.md").read_text()
    assert (out / "pearl.png").stat().st_size > 10_000


def test_cli_bad_inputs_are_one_line_exit_2(tmp_path):
    run = tmp_path / "run"
    assert ENV_NAMES == ("cartpole-swingup", "direction-ant", "crippled-leg-direction-ant")
    assert PRESETS == ("smoke", "cpu", "paper") and TASK_SETS == ("train", "wide")
    r = CliRunner().invoke(pearl, ["--help"])
    assert r.exit_code == 0 and "Rakelly" in r.output and "--tasks" in r.output
    for args, message in [
        (["--env", "hopper"], "unknown env 'hopper'; valid: cartpole-swingup"),
        (["--tasks", "weak"], "'weak' is not one of 'train', 'wide'"),
        (["--preset", "huge"], "'huge' is not one of 'smoke', 'cpu', 'paper'"),
        (["--resume", "--run-dir", str(tmp_path / "nowhere")], "holds no run to resume"),
        (["--seed", "-1", "--run-dir", str(tmp_path / "neg")], "-1 is not in the range x>=0"),
        (["--run-dir", __file__], "is a file"),
        (["--reward-scale", "0", "--run-dir", str(tmp_path / "neg")], "reward_scale must be"),
    ]:
        r = CliRunner().invoke(main, ["pearl", *args])  # as the command line runs it
        assert r.exit_code == 2, (args, r.output)
        assert message in r.output, (args, r.output)
        assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output
    assert not (tmp_path / "neg").exists()  # nothing written for a bad input
    evaluated = tmp_path / "evaluated"  # a committed run: its results, no checkpoint
    evaluated.mkdir()
    (evaluated / "summary.json").write_text("{}")
    r = CliRunner().invoke(pearl, ["--preset", "smoke", "--run-dir", str(evaluated)])
    assert r.exit_code == 2 and "already holds a run (summary.json)" in r.output, r.output
    assert sorted(p.name for p in evaluated.iterdir()) == ["summary.json"]
    save_checkpoint(run / "checkpoint.pt", {"env": "cartpole-swingup"})
    r = CliRunner().invoke(pearl, ["--preset", "smoke", "--run-dir", str(run)])
    assert r.exit_code == 2 and "already holds a run" in r.output, r.output
    (run / "config.yaml").write_text("env: cartpole-swingup\nstructure: structured\n")
    assert not is_pearl_run(run)
    r = CliRunner().invoke(pearl, ["--resume", "--run-dir", str(run)])
    assert r.exit_code == 2 and "not a PEARL run" in r.output, r.output
    (run / "config.yaml").write_text("kind: pearl\nenv: cartpole-swingup\nstructure: pearl\n")
    r = CliRunner().invoke(main, ["fit", "--resume", "--run-dir", str(run)])
    assert r.exit_code == 2 and "holds a PEARL run, not a GHP-MDP run" in r.output, r.output


def test_cli_config_file_sets_values_over_the_preset_and_flags_win(tmp_path):
    file = tmp_path / "pearl.yaml"
    file.write_text("preset: smoke\nencoder_hidden: [8, 8]\niterations: 1\nseed: 4\n"
                    "lr: 1e-3\n")
    run = tmp_path / "run"
    r = CliRunner().invoke(pearl, ["--config", str(file), "--seed", "2", "--run-dir", str(run),
                                   "--quiet"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    cfg = PearlConfig.load(run / "config.yaml")
    smoke = pearl_preset("cartpole-swingup", "smoke")
    assert (cfg.preset, cfg.encoder_hidden, cfg.iterations, cfg.lr) == ("smoke", (8, 8), 1, 1e-3)
    assert cfg.seed == 2  # the flag over the file
    assert (cfg.hidden, cfg.train_steps) == (smoke.hidden, smoke.train_steps)  # the preset's
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == 1
    encoder = state["learner"]["nets"]["encoder"]
    widths = [w.shape[0] for k, w in encoder.items() if k.endswith("weight")]
    assert widths == [8, 8, 2 * cfg.latent_dim]  # the file's layers, then the mean and scale

    for text, message in [("encoder_hiden: [8]\n", "unknown key(s) encoder_hiden in config; "
                                                    "valid: kind, env"),
                          ("preset: huge\n", "unknown preset 'huge' in"),
                          ("iterations: -1\n", "iterations must be")]:
        file.write_text(text)
        r = CliRunner().invoke(pearl, ["--config", str(file), "--run-dir", str(tmp_path / "bad")])
        assert r.exit_code == 2 and message in r.output, (text, r.output)
        assert len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()
    r = CliRunner().invoke(pearl, ["--resume", "--run-dir", str(run), "--config", str(file)])
    assert r.exit_code == 2 and "drop --config" in r.output, r.output


def test_wide_task_set_never_trains_on_test_tasks():
    family = get_family("cartpole-swingup")
    cfg = pearl_preset("cartpole-swingup", "cpu", tasks="wide", seed=3)
    wide = training_tasks(cfg, family)
    assert wide == family.split("wide")
    assert len(wide) > len(family.split("train"))
    assert not set(wide) & (set(family.split("weak")) | set(family.split("holdout")))
    assert cfg.structure == "pearl-wide"
    assert default_run_dir(cfg) == Path("runs/cartpole-swingup_pearl-wide_seed3")
    assert pearl_preset("cartpole-swingup", "paper").hidden == (300, 300, 300)


def test_main_cli_treats_a_pearl_run_like_a_fit(tmp_path):
    from ghp_pyro.cli.main import main

    def ghp(*args):
        r = CliRunner().invoke(main, [str(a) for a in args])
        assert r.exit_code == 0, r.output
        return r.output

    pearl_run, fit_run = tmp_path / "pearl", tmp_path / "fit"
    ghp("pearl", "--preset", "smoke", "--run-dir", pearl_run, "--quiet")
    ghp("fit", "--preset", "smoke", "--run-dir", fit_run, "--quiet")
    out = ghp("evaluate", "--run-dir", pearl_run, "--episodes", "1", "--quiet")
    assert "weak" in out and "holdout" in out
    assert (pearl_run / "evaluation.json").exists()
    out = ghp("adapt", "--run-dir", pearl_run, "--task", "holdout", "--quiet")
    assert out.startswith("holdout: return")
    assert (pearl_run / "adapt" / "holdout" / "summary.json").exists()
    before = sorted(p.name for p in (pearl_run / "adapt").iterdir())
    r = CliRunner().invoke(main, ["adapt", "--run-dir", str(pearl_run), "--switch",
                                  "6:goal_x=1.0"])
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "a pearl run takes no --switch or --on-change" in r.output
    assert sorted(p.name for p in (pearl_run / "adapt").iterdir()) == before  # nothing written
    out = ghp("plot", pearl_run, fit_run, "--out", tmp_path / "plots").splitlines()
    written = [line for line in out if not line.startswith(" ")]
    assert any(p.endswith("learning_curves.png") for p in written), written
    assert all(Path(p).stat().st_size > 0 for p in written)
    ratios = json.loads((tmp_path / "plots" / "sample_efficiency.json").read_text())
    assert [r["pearl"] for r in ratios] == [str(pearl_run)]
    assert any("PEARL needs" in line for line in out)
    from ghp_pyro.envs.families import get_family

    tested = json.loads((tmp_path / "plots" / "claims.json").read_text())["return"]["table"]
    family = get_family("cartpole-swingup")
    assert tested["train_mean"]["structured"]["n"] == len(family.split("train"))
    assert tested["weak_first"]["pearl"]["n"] == len(family.split("weak"))


def test_sample_efficiency_ratio_from_real_metric_files(tmp_path):
    from ghp_pyro.plots import sample_efficiency
    from ghp_pyro.run_dir import RunDir

    def write_run(path, structure, lines):
        path.mkdir()
        (path / "config.yaml").write_text(f"structure: {structure}\n")
        (path / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in lines))
        return RunDir(path)

    def line(i, phase, task, ret, total):
        return {"episode": i, "phase": phase, "task": task, "return": ret, "total_steps": total}

    # The model: 2 tasks, last round returns 60 and 80 (target 70) after 400 steps.
    model = write_run(tmp_path / "m", "structured", [
        line(0, "random", "a", 0, 100), line(1, "random", "b", 0, 200),
        line(2, "train", "a", 60, 300), line(3, "train", "b", 80, 400)])
    # PEARL: prior-z episodes (ignored) score high; learned ones reach a mean of 70 at 2000.
    pearl_lines = [line(0, "prior", "a", 99, 500), line(1, "posterior_rl", "a", 50, 1000),
                   line(2, "posterior_rl", "b", 60, 1500), line(3, "posterior_rl", "a", 80, 2000),
                   line(4, "posterior_rl", "b", 90, 2500)]
    pearl = write_run(tmp_path / "p", "pearl", pearl_lines)
    (result,) = sample_efficiency([model, pearl])
    assert result["model_final_return"] == 70 and result["model_steps"] == 400
    assert result["reached"] and result["pearl_steps"] == 2000 and result["ratio"] == 5.0
    # Never reached: the ratio is a lower bound from all of PEARL's steps.
    low = write_run(tmp_path / "q", "pearl", [dict(m, **{"return": 10}) for m in pearl_lines])
    (result,) = sample_efficiency([model, low])
    assert not result["reached"] and result["ratio"] == 2500 / 400


@pytest.mark.parametrize(("override", "message"), [
    ({"hidden": (300, 0)}, "hidden must be a list of integers >= 1"),
    ({"meta_batch": 2.5}, "meta_batch must be an integer >= 1, got 2.5"),
    ({"tau": 1.5}, "tau must be a number in [0, 1], got 1.5"),
    ({"lr": 0}, "lr must be a number > 0, got 0"),
    ({"device": "tpu"}, "device must be one of cpu, cuda, got 'tpu'"),
    # training would sample from an emptied encoder buffer
    ({"prior_episodes": 0, "posterior_episodes": 0},
     "prior_episodes + posterior_episodes must be at least 1"),
])
def test_bad_pearl_settings_name_the_field(override, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        tiny(**override)

