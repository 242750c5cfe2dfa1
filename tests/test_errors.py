"""Every failure is one line: bad input exits 2, a full disk exits 1, checked
before the expensive work, with nothing good overwritten and no temporary file left.

The OS errors a test cannot cause as root (a read-only file system, a full disk) are injected
at the OS's own calls: :func:`read_only` refuses every write under a directory with
``EROFS``, as a read-only mount does; :func:`disk_full` points the descriptor of one atomic
write's temporary file at ``/dev/full``, so that the kernel itself answers ``ENOSPC``."""

import builtins
import errno
import io
import json
import os
import tempfile
from pathlib import Path

import pytest
from click.testing import CliRunner

from ghp_pyro.checkpoint import load_checkpoint, save_checkpoint
from ghp_pyro.cli.main import main
from ghp_pyro.envs.families import get_family

#: The files of a run that no failure may change.
GOOD = ("config.yaml", "metrics.jsonl", "checkpoint.pt", "summary.json")
HOLDOUT_TASK = str(get_family("cartpole-swingup").split("holdout")[0])


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def good_files(run: Path, names=GOOD) -> dict[str, bytes]:
    return {n: (run / n).read_bytes() for n in names if (run / n).exists()}


def assert_one_line(r, code: int, *words: str, banner: bool = False) -> str:
    """The command exited ``code`` with one line naming the problem (no traceback); with
    ``banner``, after the line a command prints when its work starts (``... -> RUN_DIR``)."""
    assert r.exit_code == code, r.output
    assert isinstance(r.exception, SystemExit), r.exception  # click's exit, no traceback
    lines = r.output.strip().splitlines()
    if banner:
        assert len(lines) == 2 and " -> " in lines[0], r.output
        lines = lines[1:]
    assert len(lines) == 1 and lines[0].startswith("Error: "), r.output
    for word in words:
        assert word in lines[0], (word, r.output)
    return lines[0]


def assert_untouched(run: Path, before: dict[str, bytes]) -> None:
    assert good_files(run, before) == before  # byte-identical
    assert not list(run.rglob("*.tmp"))


def read_only(monkeypatch, root: Path) -> None:
    """Every write under ``root`` (creating, opening for writing, renaming, removing a file
    or directory) fails with ``EROFS``, as on a read-only mount; reading works."""
    root = root.resolve()

    def inside(path) -> bool:
        if isinstance(path, int):
            return False
        p = Path(os.fsdecode(path)).resolve()
        return p == root or root in p.parents

    def refuse(path):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fsdecode(path))

    real_open, real_os_open = builtins.open, os.open
    writing = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND

    def fake_open(file, mode="r", *args, **kwargs):
        if any(c in mode for c in "wax+") and inside(file):
            refuse(file)
        return real_open(file, mode, *args, **kwargs)

    def fake_os_open(path, flags, *args, **kwargs):
        if flags & writing and inside(path):
            refuse(path)
        return real_os_open(path, flags, *args, **kwargs)

    def guarded(real, *checked):
        def fake(*args, **kwargs):
            for i in checked:
                if inside(args[i]):
                    refuse(args[i])
            return real(*args, **kwargs)
        return fake

    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(io, "open", fake_open)
    monkeypatch.setattr(os, "open", fake_os_open)
    for name, checked in (("mkdir", (0,)), ("rmdir", (0,)), ("unlink", (0,)), ("remove", (0,)),
                          ("replace", (0, 1)), ("rename", (0, 1)), ("symlink", (1,))):
        monkeypatch.setattr(os, name, guarded(getattr(os, name), *checked))


def disk_full(monkeypatch, target: Path, after: int = 0) -> dict[str, dict[str, bytes]]:
    """The atomic writes of ``target`` (their temporary file beside it) after the first
    ``after`` fail with the kernel's ``ENOSPC``: the temporary file's descriptor is pointed at
    ``/dev/full``. Returns ``{"at_failure": the run's good files}``, taken as the disk fills."""
    if not Path("/dev/full").exists():
        pytest.skip("needs /dev/full")
    real = tempfile.mkstemp
    seen = {"writes": 0}
    state: dict[str, dict[str, bytes]] = {}

    def mkstemp(suffix=None, prefix=None, dir=None, text=False):
        fd, name = real(suffix, prefix, dir, text)
        tmp = Path(name)
        if tmp.parent.resolve() == target.parent.resolve() and tmp.name.startswith(
                target.name + "."):
            seen["writes"] += 1
            if seen["writes"] > after:
                state["at_failure"] = good_files(target.parent, (*GOOD, "oracle.json"))
                full = os.open("/dev/full", os.O_WRONLY)
                os.dup2(full, fd)
                os.close(full)
        return fd, name

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    return state


@pytest.fixture(scope="module")
def _pearl_fit(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("pearl") / "run"
    r = CliRunner().invoke(main, ["pearl", "--preset", "smoke", "--run-dir", str(run),
                                  "--quiet"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return run


@pytest.fixture
def pearl_run(_pearl_fit, tmp_path) -> Path:
    """A copy of a finished ``pearl --preset smoke`` run."""
    import shutil

    run = tmp_path / "pearl"
    shutil.copytree(_pearl_fit, run)
    return run


# ---------------------------------------------------------------------------------------------
# 1. A run directory that is a file, lies under a file, or is on a read-only file system


@pytest.mark.parametrize("under", [False, True])
def test_fit_into_a_file_or_under_one_is_one_line(tmp_path, under):
    a_file = tmp_path / "a_file"
    a_file.write_text("mine\n")
    run = a_file / "sub" if under else a_file
    r = invoke("fit", "--preset", "smoke", "--run-dir", run, "--quiet")
    assert_one_line(r, 2, "--run-dir", str(a_file), "is a file, not a directory")
    assert a_file.read_text() == "mine\n" and sorted(tmp_path.iterdir()) == [a_file]


@pytest.mark.parametrize("command", ["adapt", "evaluate", "fit --resume"])
@pytest.mark.parametrize("under", [False, True])
def test_a_run_directory_that_is_a_file_holds_no_run(tmp_path, command, under):
    a_file = tmp_path / "a_file"
    a_file.write_text("mine\n")
    run = a_file / "sub" if under else a_file
    r = invoke(*command.split(), "--run-dir", run, "--quiet")
    words = ("holds no run to resume",) if command == "fit --resume" else ("not a run directory",)
    assert_one_line(r, 2, str(run), *words)
    assert a_file.read_text() == "mine\n" and sorted(tmp_path.iterdir()) == [a_file]


def test_fit_on_a_read_only_file_system_is_one_line(tmp_path, monkeypatch):
    mount = tmp_path / "ro"
    mount.mkdir()
    read_only(monkeypatch, mount)
    r = invoke("fit", "--preset", "smoke", "--run-dir", mount / "run", "--quiet")
    assert_one_line(r, 2, "cannot write", str(mount / "run"), "Read-only file system")
    monkeypatch.undo()
    assert list(mount.iterdir()) == []


@pytest.mark.parametrize("command", ["fit --resume", "adapt", "evaluate"])
def test_a_run_on_a_read_only_file_system_is_one_line_and_kept(smoke_run, monkeypatch, command):
    before = good_files(smoke_run)
    files = sorted(smoke_run.rglob("*"))
    read_only(monkeypatch, smoke_run)
    r = invoke(*command.split(), "--run-dir", smoke_run, "--quiet")
    assert_one_line(r, 2, "cannot write", str(smoke_run), "Read-only file system")
    monkeypatch.undo()
    assert_untouched(smoke_run, before)
    assert sorted(smoke_run.rglob("*")) == files


# ---------------------------------------------------------------------------------------------
# 2. The disk fills up: one line, exit code 1, the last good checkpoint kept


def test_a_full_disk_during_fit_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    run = tmp_path / "run"
    state = disk_full(monkeypatch, run / "checkpoint.pt", after=1)  # the second round's
    r = invoke("fit", "--preset", "smoke", "--run-dir", run, "--quiet")
    assert_one_line(r, 1, "disk full", "No space left on device", "--resume", banner=True)
    monkeypatch.undo()
    assert_untouched(run, state["at_failure"])
    # checkpoints come after each round: the random episodes of all training tasks
    tasks = len(get_family("cartpole-swingup").split("train"))
    assert load_checkpoint(run / "checkpoint.pt")["episode"] == tasks


def test_a_full_disk_during_adapt_is_one_line(smoke_run, monkeypatch):
    before = good_files(smoke_run)
    out = smoke_run / "adapt" / HOLDOUT_TASK.replace("=", "-").replace(",", "_")
    disk_full(monkeypatch, out / "summary.json")  # its last write
    r = invoke("adapt", "--run-dir", smoke_run, "--task", HOLDOUT_TASK, "--episodes", 1,
               "--quiet")
    assert_one_line(r, 1, "disk full", "No space left on device")
    monkeypatch.undo()
    assert_untouched(smoke_run, before)
    assert (out / "metrics.jsonl").read_text() and not (out / "summary.json").exists()


def test_a_full_disk_during_evaluate_keeps_every_file(smoke_run, monkeypatch):
    before = good_files(smoke_run, (*GOOD, "oracle.json"))
    state = disk_full(monkeypatch, smoke_run / "oracle.json")  # rewritten in the first episode
    r = invoke("evaluate", "--run-dir", smoke_run, "--quiet")
    assert_one_line(r, 1, "disk full", "No space left on device")
    monkeypatch.undo()
    assert state["at_failure"] == before
    assert_untouched(smoke_run, before)
    assert not (smoke_run / "evaluation.json").exists()


# ---------------------------------------------------------------------------------------------
# 3. A --config file that is not UTF-8


@pytest.mark.parametrize("command", ["fit", "config"])
def test_a_config_file_that_is_not_utf8_is_one_line(tmp_path, command):
    config = tmp_path / "latin1.yaml"
    config.write_bytes("# réglages\nseed: 1\n".encode("latin-1"))
    extra = ("--preset", "smoke", "--run-dir", tmp_path / "run") if command == "fit" else ()
    r = invoke(command, "--config", config, *extra)
    assert_one_line(r, 2, "cannot read config", str(config), "not UTF-8")
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------------------------------------
# 4. A checkpoint with the format marker but not a fit's (keys missing, or PEARL's)


@pytest.mark.parametrize("command", ["adapt", "evaluate"])
def test_a_checkpoint_missing_keys_is_named(smoke_run, command):
    save_checkpoint(smoke_run / "checkpoint.pt", {"env": "cartpole-swingup"})
    before = good_files(smoke_run)
    r = invoke(command, "--run-dir", smoke_run, "--quiet")
    assert_one_line(r, 2, str(smoke_run / "checkpoint.pt"), "not a complete checkpoint",
                    "lacks", "learner", "buffer")
    assert_untouched(smoke_run, before)
    assert not (smoke_run / "adapt").exists()


def test_a_checkpoint_of_another_structure_is_named(smoke_run, tmp_path):
    state = load_checkpoint(smoke_run / "checkpoint.pt")
    state["learner"]["structures"] *= 2  # two models' weights, for a structure of one
    save_checkpoint(smoke_run / "checkpoint.pt", state)
    before = good_files(smoke_run)
    r = invoke("adapt", "--run-dir", smoke_run, "--quiet")
    assert_one_line(r, 2, str(smoke_run / "checkpoint.pt"), "holds 2 structures, not the 1")
    assert_untouched(smoke_run, before)


@pytest.mark.parametrize("command", ["adapt", "evaluate"])
def test_a_pearl_checkpoint_in_a_fits_directory_is_named(smoke_run, pearl_run, command):
    (smoke_run / "checkpoint.pt").write_bytes((pearl_run / "checkpoint.pt").read_bytes())
    before = good_files(smoke_run)
    r = invoke(command, "--run-dir", smoke_run, "--quiet")
    assert_one_line(r, 2, str(smoke_run / "checkpoint.pt"), "is a PEARL checkpoint",
                    "not a GHP-MDP fit's")
    assert_untouched(smoke_run, before)


@pytest.mark.parametrize("command", ["evaluate", "pearl --resume"])
def test_a_pearl_runs_foreign_or_incomplete_checkpoint_is_named(smoke_run, pearl_run, command):
    path = pearl_run / "checkpoint.pt"
    path.write_bytes((smoke_run / "checkpoint.pt").read_bytes())  # a fit's
    before = good_files(pearl_run)
    r = invoke(*command.split(), "--run-dir", pearl_run, "--quiet")
    assert_one_line(r, 2, str(path), "not a PEARL checkpoint (a GHP-MDP fit's)")
    assert_untouched(pearl_run, before)
    save_checkpoint(path, {"algorithm": "pearl", "env": "cartpole-swingup", "tasks": "train"})
    before = good_files(pearl_run)
    r = invoke(*command.split(), "--run-dir", pearl_run, "--quiet")
    assert_one_line(r, 2, str(path), "not a complete PEARL checkpoint", "lacks",
                    "learner", "replay")
    assert_untouched(pearl_run, before)


@pytest.mark.parametrize("pearls", [False, True])
def test_fit_resume_names_a_checkpoint_missing_keys_or_pearls(smoke_run, pearl_run, pearls):
    path = smoke_run / "checkpoint.pt"
    if pearls:
        path.write_bytes((pearl_run / "checkpoint.pt").read_bytes())
    else:
        save_checkpoint(path, {"env": "cartpole-swingup"})
    before = good_files(smoke_run)
    r = invoke("fit", "--resume", "--run-dir", smoke_run, "--quiet")
    assert_one_line(r, 2, str(path), "is a PEARL checkpoint" if pearls else "lacks")
    assert_untouched(smoke_run, before)


# ---------------------------------------------------------------------------------------------
# 5. plot with a malformed config.yaml (or metrics.jsonl): before any PNG


@pytest.mark.parametrize(("text", "words"), [
    ("env: [cartpole-swingup\n", ("cannot read config", "line 2, column 1")),
    ("- structured\n- joint\n", ("must be a mapping",)),
    ("env: cartpole-swingup\n", ("names no structure and no seed",)),
])
def test_plot_of_a_malformed_config_is_one_line_before_any_png(smoke_run, tmp_path, text, words):
    (smoke_run / "config.yaml").write_text(text)
    before = good_files(smoke_run)
    r = invoke("plot", smoke_run, "--out", tmp_path / "plots")
    assert_one_line(r, 2, str(smoke_run / "config.yaml"), *words)
    assert_untouched(smoke_run, before)
    assert not list(tmp_path.rglob("*.png")) and not (tmp_path / "plots").exists()


def test_plot_of_malformed_metrics_is_one_line_before_any_png(smoke_run, tmp_path):
    lines = (smoke_run / "metrics.jsonl").read_text().splitlines()
    (smoke_run / "metrics.jsonl").write_text("\n".join([lines[0], '{"episode": 1}', *lines[2:]]))
    before = good_files(smoke_run)
    r = invoke("plot", smoke_run)
    assert_one_line(r, 2, str(smoke_run / "metrics.jsonl"), "line 2", "no phase, task, return")
    assert_untouched(smoke_run, before)
    assert not list(tmp_path.rglob("*.png"))


# ---------------------------------------------------------------------------------------------
# 6. toy --out and plot --out under a file: before the computation


def test_toy_out_under_a_file_fails_before_the_computation(tmp_path, monkeypatch):
    import ghp_pyro.toy.control as toy_run

    def never(*args, **kwargs):
        raise AssertionError("the toy computed before checking --out")

    monkeypatch.setattr(toy_run, "_run_task", never)
    a_file = tmp_path / "a_file"
    a_file.write_text("mine\n")
    r = invoke("toy", "--out", a_file / "sub", "--episodes", 2, "--quiet")
    assert_one_line(r, 2, "--out", str(a_file), "is a file, not a directory")
    assert a_file.read_text() == "mine\n" and sorted(tmp_path.iterdir()) == [a_file]

    from ghp_pyro.config import ConfigError
    from ghp_pyro.toy import run_toy

    with pytest.raises(ConfigError, match="is a file, not a directory"):  # the library too
        run_toy(out=a_file / "sub")


def test_plot_out_under_a_file_is_one_line_before_any_png(smoke_run, tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("mine\n")
    before = good_files(smoke_run)
    r = invoke("plot", smoke_run, "--out", a_file / "sub")
    assert_one_line(r, 2, "--out", str(a_file), "is a file, not a directory")
    assert a_file.read_text() == "mine\n" and not list(tmp_path.rglob("*.png"))
    assert_untouched(smoke_run, before)


@pytest.mark.parametrize("command", ["pearl --preset smoke --run-dir", "sweep --root"])
def test_pearl_and_sweep_directories_under_a_file_are_one_line(tmp_path, command):
    a_file = tmp_path / "a_file"
    a_file.write_text("mine\n")
    r = invoke(*command.split(), a_file / "sub")
    assert_one_line(r, 2, str(a_file), "is a file, not a directory")
    assert a_file.read_text() == "mine\n" and sorted(tmp_path.iterdir()) == [a_file]


# ---------------------------------------------------------------------------------------------
# 7. tasks --split-seed must not be negative


def test_a_negative_split_seed_is_one_line():
    r = invoke("tasks", "--split-seed", -1)
    assert_one_line(r, 2, "--split-seed", "-1 is not in the range x>=0")


# ---------------------------------------------------------------------------------------------
# 8. A truncated or non-JSON summary.json: one line before any episode, saying how to recover


@pytest.mark.parametrize("text", ['{"env": "cartpole-sw', "[]", "\xff"])
def test_evaluate_refuses_an_unreadable_summary_before_any_episode(smoke_run, text):
    (smoke_run / "summary.json").write_bytes(text.encode("latin-1"))
    before = good_files(smoke_run)
    r = invoke("evaluate", "--run-dir", smoke_run, "--quiet")
    problem = "is not a JSON object" if text == "[]" else "is not valid JSON (truncated?)"
    assert_one_line(r, 2, str(smoke_run / "summary.json"), problem, "delete it and run",
                    f"ghp-pyro fit --resume --run-dir {smoke_run}")
    assert_untouched(smoke_run, before)
    assert not (smoke_run / "adapt").exists() and not (smoke_run / "evaluation.json").exists()


def test_the_advice_for_an_unreadable_summary_rewrites_it(smoke_run):
    (smoke_run / "summary.json").write_text('{"env": "cartpole-sw')
    line = assert_one_line(invoke("adapt", "--run-dir", smoke_run, "--quiet"), 2, "delete it")
    assert line.endswith(f"`ghp-pyro fit --resume --run-dir {smoke_run}` to rewrite it")
    (smoke_run / "summary.json").unlink()
    r = invoke("fit", "--resume", "--run-dir", smoke_run, "--quiet")
    assert r.exit_code == 0, r.output
    assert json.loads((smoke_run / "summary.json").read_text())["env"] == "cartpole-swingup"


@pytest.mark.parametrize("command", ["evaluate", "pearl --resume"])
def test_a_pearl_run_refuses_an_unreadable_summary_before_any_episode(pearl_run, command):
    (pearl_run / "summary.json").write_text('{"env": "cartpole-sw')
    before = good_files(pearl_run)
    r = invoke(*command.split(), "--run-dir", pearl_run, "--quiet")
    assert_one_line(r, 2, "is not valid JSON (truncated?)",
                    f"ghp-pyro pearl --resume --run-dir {pearl_run}")
    assert_untouched(pearl_run, before)
    assert not (pearl_run / "adapt").exists()


def test_fit_resume_refuses_an_unreadable_summary_before_any_work(smoke_run):
    (smoke_run / "summary.json").write_text('{"env": "cartpole-sw')
    before = good_files(smoke_run)
    r = invoke("fit", "--resume", "--run-dir", smoke_run, "--quiet")
    assert_one_line(r, 2, "is not valid JSON (truncated?)", "delete it and run",
                    f"ghp-pyro fit --resume --run-dir {smoke_run}")
    assert_untouched(smoke_run, before)


# ---------------------------------------------------------------------------------------------
# More bad inputs found by trying


@pytest.mark.parametrize("command", ["adapt", "evaluate", "fit --resume"])
def test_a_run_config_that_is_not_utf8_is_one_line(smoke_run, command):
    (smoke_run / "config.yaml").write_bytes(b"\xff\xfe")
    before = good_files(smoke_run)
    r = invoke(*command.split(), "--run-dir", smoke_run, "--quiet")
    assert_one_line(r, 2, str(smoke_run / "config.yaml"), "not UTF-8")
    assert_untouched(smoke_run, before)


def test_fit_or_pearl_on_cuda_without_it_is_one_line_before_anything_is_built(tmp_path,
                                                                             monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    r = invoke("fit", "--preset", "smoke", "--device", "cuda", "--run-dir", tmp_path / "run")
    assert_one_line(r, 2, "device cuda: CUDA is not available here; valid: cpu")
    assert not (tmp_path / "run").exists()
    (tmp_path / "cuda.yaml").write_text("device: cuda\n")  # and PEARL's, set in its config
    r = invoke("pearl", "--preset", "smoke", "--config", tmp_path / "cuda.yaml", "--run-dir",
               tmp_path / "pearl")
    assert_one_line(r, 2, "device cuda: CUDA is not available here; valid: cpu")
    assert not (tmp_path / "pearl").exists()


def test_fit_tensorboard_without_the_package_is_one_line_before_any_file(smoke_run, tmp_path,
                                                                          monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import -> ImportError
    r = invoke("fit", "--preset", "smoke", "--tensorboard", "--run-dir", tmp_path / "new",
               "--quiet")
    assert_one_line(r, 2, "--tensorboard needs the tensorboard package", "ghp-pyro[tensorboard]")
    assert not (tmp_path / "new").exists()
    before = good_files(smoke_run)  # a resume's metrics are not cut back either
    r = invoke("fit", "--resume", "--tensorboard", "--run-dir", smoke_run, "--quiet")
    assert_one_line(r, 2, "--tensorboard needs the tensorboard package")
    assert_untouched(smoke_run, before)


def test_bench_storage_in_a_read_only_directory_is_one_line(tmp_path, monkeypatch):
    mount = tmp_path / "ro"
    mount.mkdir()
    read_only(monkeypatch, mount)
    r = invoke("bench", "storage", "--episodes", 2, "--steps", 10, "--dir", mount)
    assert_one_line(r, 2, "cannot write", "Read-only file system")


def test_a_log_scale_reward_below_its_offset_stops_the_fit_in_one_line(tmp_path):
    family_file = Path(__file__).parents[1] / "docs" / "families" / "pendulum.py"  # r < 0
    r = invoke("fit", "--env", family_file, "--preset", "smoke", "--set",
               "model.reward_log_offset=0.001", "--run-dir", tmp_path / "run", "--quiet")
    line = assert_one_line(r, 2, "model.reward_log_offset: 0.001 models log(y + 0.001)",
                           "give an offset above", banner=True)
    assert "data has a target of -" in line
