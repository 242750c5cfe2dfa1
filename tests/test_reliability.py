"""A run directory survives a kill at any moment: kills at the dangerous moments (crash points,
:mod:`ghp_pyro.faults`) in a real fit or evaluation, each then resumed or rerun and compared
with the uninterrupted run; and a directory with nothing to resume has a way out."""

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from ghp_pyro.cli.main import main
from ghp_pyro.faults import ENV

SMOKE = ["--preset", "smoke", "--quiet"]


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def killed_at(point, *args):
    """Run ``ghp-pyro ARGS`` in a subprocess that SIGKILLs itself at crash point ``point``."""
    proc = subprocess.run([sys.executable, "-m", "ghp_pyro.cli.main", *map(str, args)],
                          env={**os.environ, ENV: point}, capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, (proc.returncode, proc.stderr[-2000:])


def lines(path):
    return [{k: v for k, v in json.loads(x).items() if k != "wall_s"}
            for x in Path(path).read_text().splitlines()]


def assert_same_fit(run, reference):
    assert lines(run / "metrics.jsonl") == lines(reference / "metrics.jsonl")
    a = torch.load(run / "checkpoint.pt", weights_only=True)
    b = torch.load(reference / "checkpoint.pt", weights_only=True)
    assert a["episode"] == b["episode"] and a["buffer"] == b["buffer"]  # same files, same hashes
    for x, y in zip(a["learner"]["structures"], b["learner"]["structures"], strict=True):
        assert x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)
    assert not list(run.rglob("*.tmp"))


def test_a_fit_killed_before_its_first_checkpoint_starts_over(tmp_path, smoke_run):
    run = tmp_path / "killed"
    killed_at("episode-logged@1", "fit", *SMOKE, "--run-dir", run)
    assert (run / "metrics.jsonl").read_text() and not (run / "checkpoint.pt").exists()
    r = invoke("fit", "--resume", "--run-dir", run, "--quiet")  # nothing to resume: starts over
    assert r.exit_code == 0, r.output
    assert "starting it over" in r.output
    assert_same_fit(run, smoke_run)

    again = tmp_path / "again"
    killed_at("episode-logged@1", "fit", *SMOKE, "--run-dir", again)
    r = invoke("fit", *SMOKE, "--run-dir", again)  # and a plain fit may take the directory
    assert r.exit_code == 0, r.output
    assert_same_fit(again, smoke_run)


def test_a_kill_between_a_checkpoints_temp_file_and_its_rename_resumes_exactly(tmp_path,
                                                                               smoke_run):
    run = tmp_path / "killed"
    # a checkpoint after each round (random episodes, then round 0): killed in the second
    killed_at("replace:checkpoint.pt@2", "fit", *SMOKE, "--run-dir", run)
    assert torch.load(run / "checkpoint.pt", weights_only=True)["episode"] == 10
    assert list(run.glob("checkpoint.pt.*.tmp"))  # the second, complete but not in place
    r = invoke("fit", "--resume", "--run-dir", run, "--quiet")
    assert r.exit_code == 0, r.output
    assert_same_fit(run, smoke_run)


def test_a_kill_inside_a_summary_rewrite_loses_nothing(tmp_path, smoke_run):
    reference = tmp_path / "reference"
    shutil.copytree(smoke_run, reference)
    assert invoke("evaluate", "--run-dir", reference, "--quiet").exit_code == 0
    before = json.loads((smoke_run / "summary.json").read_text())
    # evaluate writes adapt/eval_weak/summary.json, adapt/eval_holdout/summary.json, then the
    # run's summary.json: killed inside the third rewrite, and inside the first
    for nth in (3, 1):
        run = tmp_path / f"killed{nth}"
        shutil.copytree(smoke_run, run)
        killed_at(f"replace:summary.json@{nth}", "evaluate", "--run-dir", run, "--quiet")
        assert json.loads((run / "summary.json").read_text()) == before  # the old one, whole
        assert (run / "adapt" / "eval_weak" / "summary.json").exists() == (nth == 3)
        r = invoke("evaluate", "--run-dir", run, "--quiet")
        assert r.exit_code == 0, r.output
        for name in ("summary.json", "evaluation.json"):
            ours, theirs = (json.loads((d / name).read_text()) for d in (run, reference))
            ours.pop("wall_s", None), theirs.pop("wall_s", None)
            assert ours == theirs, name
        assert not list(run.rglob("*.tmp"))


def test_a_killed_adaptation_is_left_out_of_the_plots(tmp_path, smoke_run):
    killed_at("replace:summary.json@1", "adapt", "--run-dir", smoke_run, "--quiet")
    partial = smoke_run / "adapt" / "holdout"
    assert (partial / "metrics.jsonl").read_text() and not (partial / "summary.json").exists()
    r = invoke("plot", smoke_run, "--out", tmp_path / "plots")
    assert r.exit_code == 0, r.output
    assert "adapt/holdout did not finish" in r.output
    assert not (tmp_path / "plots" / "adaptation.png").exists()  # nothing else to draw


def test_resume_refuses_metrics_that_lost_the_checkpoints_episodes(smoke_run):
    (smoke_run / "metrics.jsonl").write_text("")
    summary = (smoke_run / "summary.json").read_bytes()
    r = invoke("fit", "--resume", "--run-dir", smoke_run, "--quiet")
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "holds 0 of the 20 episodes the checkpoint has done" in r.output
    assert (smoke_run / "summary.json").read_bytes() == summary


def test_a_checkpoint_of_before_episode_files_still_resumes(tmp_path, smoke_run):
    """A checkpoint holding the whole buffer (as written before episode files) resumes."""
    from ghp_pyro.buffer import EpisodeStore
    from ghp_pyro.checkpoint import save_checkpoint
    from ghp_pyro.envs.families import get_family

    run = tmp_path / "old"
    killed_at("episode-logged@15", "fit", *SMOKE, "--run-dir", run)  # inside the round
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["episode"] == 10
    buffer, _ = EpisodeStore(run / "transitions").load(get_family("cartpole-swingup"),
                                                       state["buffer"])
    state["buffer"] = buffer.state_dict()  # the old layout: every column inside
    del state["format"], state["version"]
    save_checkpoint(run / "checkpoint.pt", state)
    shutil.rmtree(run / "transitions")
    r = invoke("fit", "--resume", "--run-dir", run, "--quiet")
    assert r.exit_code == 0, r.output
    assert lines(run / "metrics.jsonl") == lines(smoke_run / "metrics.jsonl")


@pytest.mark.soak
@pytest.mark.parametrize("seed", range(20))
def test_sigkill_at_a_random_moment_then_resume_continues_exactly(tmp_path, smoke_run, seed):
    """20 kills at random moments of a smoke fit (``pytest -m soak``): each directory resumes
    (or, killed before its first checkpoint, starts over) to the uninterrupted fit."""
    run = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "ghp_pyro.cli.main", "fit", *SMOKE,
                             "--run-dir", str(run)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    time.sleep(random.Random(seed).uniform(2.0, 12.0))  # start-up to the end of a smoke fit
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if not (run / "config.yaml").exists():
        pytest.skip("killed before the fit began")
    r = invoke("fit", "--resume", "--run-dir", run, "--quiet")
    assert r.exit_code == 0, r.output
    assert_same_fit(run, smoke_run)


def test_saving_the_buffer_grows_linearly_with_the_data():
    """``ghp-pyro bench storage``: twice the episodes write twice the bytes as episode files,
    and about (2n + 1) / (n + 1) times that (quadratic) as whole-buffer checkpoints."""
    def run(episodes):
        r = CliRunner().invoke(main, ["bench", "storage", "--episodes", str(episodes),
                                      "--steps", "200", "--json"])
        assert r.exit_code == 0, r.output
        return json.loads(r.output)

    small, large = run(6), run(12)
    files = large["episode_files"]["bytes"] / small["episode_files"]["bytes"]
    whole = large["whole_buffer"]["bytes"] / small["whole_buffer"]["bytes"]
    assert 1.9 < files < 2.2 and 3.4 < whole < 4.0, (files, whole)
    # a transition is stored once, with little overhead: 4 bytes a float, 8 the task index
    assert large["episode_files"]["bytes_per_transition"] < 1.3 * ((27 + 8 + 27 + 1) * 4 + 8)
