"""``ghp-pyro sweep`` on a local Ray instance, at the smoke preset: runs, resumption, errors."""

import importlib.util
import json
import re
import shutil
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from ghp_pyro import loop
from ghp_pyro.adaptation import FittedRun
from ghp_pyro.cli.main import main
from ghp_pyro.config import resolve
from ghp_pyro.envs.families import get_family
from ghp_pyro.episodes import Progress
from ghp_pyro.run_dir import default_run_dir
from ghp_pyro.sweep import SweepError, episodes_planned, episodes_played, parse_seeds

ROOT = Path(__file__).resolve().parents[1]
needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                               reason="needs ray: pip install 'ghp-pyro[sweep]'")

ENV = "cartpole-swingup"
ARGS = ["--env", ENV, "--preset", "smoke", "--structures", "joint,generalist", "--seeds", "0-1",
        "--num-cpus", "2", "--quiet"]


def invoke(*args, catch=False):
    return CliRunner().invoke(main, ["sweep", *map(str, args)], catch_exceptions=catch)


def run_dir(root, structure, seed):
    return default_run_dir(resolve(ENV, "smoke", structure=structure, seed=seed), root)


def read_jsonl(path):
    return [json.loads(x) for x in path.read_text().splitlines()]


def no_timing(x):
    if isinstance(x, list):
        return [no_timing(v) for v in x]
    if isinstance(x, dict):
        return {k: no_timing(v) for k, v in x.items() if k != "wall_s"}
    return x


def mtimes(path):
    return {p: p.stat().st_mtime_ns for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """A sweep on a local Ray instance of its own, which it shuts down."""
    import ray

    root = tmp_path_factory.mktemp("sweep")
    r = invoke(*ARGS, "--root", root)
    assert r.exit_code == 0, r.output
    # checked here, not in a test: shared_ray keeps an instance up once a later test uses it
    assert not ray.is_initialized(), "the sweep left up the Ray instance it started"
    return root, r.output


@pytest.fixture(scope="module")
def shared_ray(swept):
    """One Ray instance for the later sweeps (a sweep uses one already running)."""
    import ray

    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR")
    yield
    ray.shutdown()


@needs_ray
def test_smoke_sweep_writes_runs_table_and_plots(swept):
    root, output = swept
    dirs = sorted(p for p in root.iterdir() if p.is_dir() and not p.is_symlink())
    assert dirs == sorted(run_dir(root, s, seed) for s in ("joint", "generalist")
                          for seed in (0, 1))
    for d in dirs:
        assert (d / "summary.json").exists() and (d / "evaluation.json").exists()
        summary = json.loads((d / "summary.json").read_text())
        assert {"train", "weak", "holdout"} <= set(summary)
    # what the progress bar counts: every episode of the fit and of both test splits
    cfg = resolve(ENV, "smoke", structure="joint", seed=0)
    family = get_family(ENV)
    tests = len(family.split("weak")) + len(family.split("holdout"))
    planned = len(loop.schedule(cfg, family.split("train"))) + tests * cfg.adapt.eval_episodes
    assert episodes_planned(cfg, family) == planned
    assert episodes_played(run_dir(root, "joint", 0)) == planned
    assert episodes_played(root / "not_a_run") == 0
    for name in ("sweep.json", "sweep.md", "learning_curves.png", "adaptation.png",
                 "posteriors.png", "claims.png"):
        assert (root / name).exists(), name
    report = json.loads((root / "sweep.json").read_text())
    assert report["failed"] == [] and report["seeds"] == [0, 1]
    assert {x["action"] for x in report["runs"]} == {"fit"}
    for structure in ("joint", "generalist"):
        row = report["table"][structure]
        assert row["n"] == 2 and row["seeds"] == [0, 1]
        summaries = [json.loads((run_dir(root, structure, seed) / "summary.json").read_text())
                     for seed in (0, 1)]
        for key in ("train.return", "train.oracle_fraction", "weak.first_episode_return",
                    "weak.return", "holdout.first_episode_return", "holdout.return"):
            split, value = key.split(".")
            stat = row[key]  # the mean over seeds of what each run's summary says, where known
            known = [sm[split][value] for sm in summaries if sm[split][value] is not None]
            assert stat["n"] == len(known), key
            if key != "train.oracle_fraction":  # (12-step oracles never score: no fraction)
                assert stat["n"] == 2 and stat["mean"] == pytest.approx(sum(known) / 2), key
                assert stat["lo"] <= stat["mean"] <= stat["hi"], key
    assert "| joint | 2 |" in output and "| joint | 2 |" in (root / "sweep.md").read_text()
    claims = report["claims"]["return"]  # smoke episodes are too short for oracle fractions
    train_tasks = len(get_family(ENV).split("train"))
    assert claims["table"]["train_mean"]["joint"]["n"] == 2 * train_tasks  # seeds x tasks
    weak = next(c for c in claims["comparisons"]
                if c["metric"] == "weak_first" and c["a"] == "joint")
    assert weak["n"] == 2 * len(get_family(ENV).split("weak")) and weak["verdict"] in (
        "holds", "reversed", "inconclusive")
    assert weak["seeds"] == 2 and weak["seed_verdict"] != "too few"  # both seeds counted
    md = (root / "sweep.md").read_text()
    assert "## The paper's claims" in md
    assert "![claims](claims.png)" in md and "[claims.json](claims.json)" in md
    assert "![claims](claims.json)" not in md  # only images are embedded


class Stop(Exception):
    pass


@needs_ray
def test_rerun_redoes_only_unfinished_runs_and_matches_a_direct_fit(swept, shared_ray, tmp_path):
    root, _ = swept
    torch.set_num_threads(1)  # as in a sweep's workers
    evaluated = run_dir(root, "joint", 0)  # fit done, evaluation missing
    (evaluated / "evaluation.json").unlink()
    summarized = run_dir(root, "joint", 1)  # fit done, summary missing
    (summarized / "summary.json").unlink()
    killed = run_dir(root, "generalist", 1)  # stopped mid-fit: a checkpoint, no summary
    shutil.rmtree(killed)
    cfg = resolve(ENV, "smoke", structure="generalist", seed=1)
    stop_at = len(loop.schedule(cfg, get_family(ENV).split("train"))) // 2 + 3

    def advance(line):
        if line["episode"] + 1 == stop_at:
            raise Stop

    with pytest.raises(Stop):
        loop.fit(cfg, get_family(ENV), killed, progress=Progress(advance=advance))
    assert not (killed / "summary.json").exists() and len(read_jsonl(killed / "metrics.jsonl"))
    checkpointed = torch.load(killed / "checkpoint.pt", weights_only=True)["episode"]
    finished = (killed / "metrics.jsonl").read_text().splitlines()[:checkpointed]
    assert 0 < checkpointed == len(finished)
    untouched = run_dir(root, "generalist", 0)
    before = mtimes(untouched)
    fit_files = {p: p.stat().st_mtime_ns
                 for p in (evaluated / "checkpoint.pt", evaluated / "metrics.jsonl")}

    r = invoke(*ARGS, "--root", root)
    assert r.exit_code == 0, r.output
    actions = {(x["structure"], x["seed"]): x["action"]
               for x in json.loads((root / "sweep.json").read_text())["runs"]}
    assert actions == {("joint", 0): "evaluate", ("joint", 1): "resume",
                       ("generalist", 0): "skip", ("generalist", 1): "resume"}
    assert mtimes(untouched) == before
    assert {p: p.stat().st_mtime_ns for p in fit_files} == fit_files
    # resumed, not fitted again: the finished episodes' lines are kept, wall_s included
    assert (killed / "metrics.jsonl").read_text().splitlines()[:checkpointed] == finished
    import ray

    assert ray.is_initialized()  # a sweep leaves up an instance it did not start
    for d in (evaluated, summarized, killed):
        assert (d / "summary.json").exists() and (d / "evaluation.json").exists()

    direct = tmp_path / "direct"
    loop.fit(cfg, get_family(ENV), direct)
    FittedRun.load(direct).evaluate()
    assert read_jsonl(killed / "metrics.jsonl") != []
    assert no_timing(read_jsonl(killed / "metrics.jsonl")) == no_timing(
        read_jsonl(direct / "metrics.jsonl"))
    for name in ("summary.json", "evaluation.json"):
        assert no_timing(json.loads((killed / name).read_text())) == no_timing(
            json.loads((direct / name).read_text())), name
    for split in ("eval_weak", "eval_holdout"):
        path = f"adapt/{split}/metrics.jsonl"
        assert no_timing(read_jsonl(killed / path)) == no_timing(read_jsonl(direct / path))


@needs_ray
def test_a_failed_run_stops_no_other_and_exits_1(swept, shared_ray, tmp_path):
    root = tmp_path / "sweep"
    good = run_dir(root, "joint", 0)  # fitted: only its evaluation is left
    shutil.copytree(run_dir(swept[0], "joint", 0), good)
    (good / "evaluation.json").unlink()
    bad = run_dir(root, "generalist", 0)  # a checkpoint cut short
    shutil.copytree(run_dir(swept[0], "generalist", 0), bad)
    (bad / "summary.json").unlink()
    data = (bad / "checkpoint.pt").read_bytes()
    (bad / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    r = invoke("--preset", "smoke", "--structures", "joint,generalist", "--seeds", "0",
               "--root", root, catch=True)
    assert r.exit_code == 1, r.output
    assert "1 of 2 runs failed" in r.output and "CheckpointError" in r.output
    report = json.loads((root / "sweep.json").read_text())
    assert report["failed"] == [str(bad)]
    failed = [x for x in report["runs"] if x["status"] == "failed"][0]
    assert "not a readable ghp-pyro checkpoint" in failed["error"] and failed["traceback"]
    assert report["table"]["joint"]["n"] == 1 and report["table"]["generalist"]["n"] == 0
    assert (good / "evaluation.json").exists() and "Failed runs" in (root / "sweep.md").read_text()
    # not --quiet: the progress bar, its last state what both runs' files hold (the broken
    # checkpoint's run was copied whole), and a line per run above it
    bar = [x for x in r.output.replace("\r", "\n").splitlines() if x.startswith("sweep:")]
    total = 2 * episodes_planned(resolve(ENV, "smoke", structure="joint", seed=0),
                                 get_family(ENV))
    assert bar and all(f"/{total} [" in x for x in bar), r.output
    played = int(re.search(rf"(\d+)/{total} \[", bar[-1]).group(1))
    assert played == episodes_played(good) + episodes_played(bad) > 0
    assert "[1/2] FAILED generalist seed 0" in r.output


@needs_ray
def test_bad_inputs_are_one_line_exit_2(swept, tmp_path):
    root, _ = swept
    fresh = tmp_path / "fresh"
    args_of_builtin = tmp_path / "args.yaml"  # a structure that cannot be built: before Ray
    args_of_builtin.write_text("structure_args:\n  spread: 0.5\n")
    for args, message in [
        (("--structures", "joint", "--config", args_of_builtin, "--root", fresh),
         "structure_args (spread) are settings of"),
        (("--structures", "joint,hierarchical", "--root", fresh),
         "unknown structure 'hierarchical'; valid: joint, structured, generalist, specialist"),
        (("--seeds", "4-0", "--root", fresh), "bad seeds '4-0'"),
        (("--seeds", "0-x", "--root", fresh), "bad seeds '0-x'"),
        (("--seeds", "1,1", "--root", fresh), "name a seed twice"),
        (("--env", "hopper", "--root", fresh), "unknown env 'hopper'"),
        (("--num-cpus", "0", "--root", fresh), "'--num-cpus': 0 is not in the range x>=1"),
        (("--preset", "cpu", "--structures", "joint", "--seeds", "0", "--root", root),
         "holds a run of another config (preset is 'smoke' there, 'cpu' here)"),
    ]:
        r = invoke(*args, catch=True)
        assert r.exit_code == 2, (args, r.output)
        assert message in r.output, (args, r.output)
        assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output
    assert not fresh.exists()
    assert parse_seeds("0-2,7") == [0, 1, 2, 7] and parse_seeds("0,2,5") == [0, 2, 5]
    with pytest.raises(SweepError, match=r"bad seeds '-1'.*valid: a range like 0-4"):
        parse_seeds("-1")


def test_without_ray_exits_2_naming_the_extra(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    r = invoke(*ARGS, "--root", tmp_path / "r", catch=True)
    assert r.exit_code == 2, r.output
    assert "pip install 'ghp-pyro[sweep]'" in r.output
    assert len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


@needs_ray
def test_committed_run_files_without_checkpoints_are_kept_and_reported(swept, tmp_path,
                                                                       monkeypatch):
    root = tmp_path / "committed"
    for d in (p for p in swept[0].iterdir() if p.is_dir() and not p.is_symlink()):
        shutil.copytree(d, root / d.name, ignore=shutil.ignore_patterns("checkpoint.pt"))
    with monkeypatch.context() as m:  # nothing to run: the report is rebuilt without Ray
        m.setitem(sys.modules, "ray", None)
        r = invoke(*ARGS, "--root", root)
    assert r.exit_code == 0, r.output
    report = json.loads((root / "sweep.json").read_text())
    assert {x["action"] for x in report["runs"]} == {"skip"}
    original = json.loads((swept[0] / "sweep.json").read_text())
    assert report["table"] == original["table"] and report["claims"] == original["claims"]
    assert not list(root.rglob("checkpoint.pt"))  # nothing was refitted
    other = tmp_path / "other.yaml"
    other.write_text("train: {steps: 7}\n")
    r = invoke(*ARGS, "--root", root, "--config", other, catch=True)
    assert r.exit_code == 2 and "train.steps is 20 there, 7 here" in r.output, r.output


def test_overrides_name_what_a_config_file_changes_in_the_preset(tmp_path):
    from ghp_pyro.sweep_report import overrides

    path = tmp_path / "budget.yaml"
    path.write_text("loop: {rounds: 2}\ntrain: {specialist_steps: 5}\n")
    cfg = resolve(ENV, "smoke", path, structure="joint", seed=3)
    assert overrides(cfg) == {"loop.rounds": 2, "train.specialist_steps": 5}
    assert overrides(resolve(ENV, "smoke", structure="specialist")) == {}


@needs_ray
def test_a_sweep_of_a_family_file_runs_in_ray_workers_that_import_it(swept, shared_ray,
                                                                      tmp_path):
    family_file = tmp_path / "pendulum.py"
    shutil.copy(ROOT / "docs" / "families" / "pendulum.py", family_file)
    root = tmp_path / "sweep"
    r = invoke("--env", family_file, "--preset", "smoke", "--structures", "generalist",
               "--seeds", "0", "--root", root, "--quiet", catch=True)
    assert r.exit_code == 0, r.output
    run = root / "pendulum_generalist_seed0"
    assert (run / "family" / "pendulum.py").exists() and (run / "evaluation.json").exists()
    report = json.loads((root / "sweep.json").read_text())
    assert report["failed"] == [] and report["table"]["generalist"]["n"] == 1
