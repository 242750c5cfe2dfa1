"""Check that a change to the code's layout leaves its behaviour byte-identical.

Runs a fixed set of commands with the installed ``ghp-pyro`` (fits of the four built-in
structures at the ``smoke`` preset and for one ``cpu`` round, their ``adapt`` (plain and with a
switch) and ``evaluate``, a PEARL smoke run with its ``evaluate``), one thread each, with a
private oracle cache, and writes a digest of every file they wrote: each JSON value but the
wall times, versions and provenance, and a SHA-256 of every tensor of every checkpoint. Two
digests, one written at each commit on the same CPU, are then compared::

    python scripts/same_behaviour.py run /tmp/before     # at the old commit
    python scripts/same_behaviour.py run /tmp/after      # at the new one
    python scripts/same_behaviour.py compare /tmp/before /tmp/after

``reports OUT`` rebuilds the committed reports in place (the protocol's, the Ant walking
tables, the adaptation learning-rate tables) and keeps what each printed and ``git status`` of
``docs/`` after them in ``OUT/reports/``, which ``compare`` then compares too (a rebuilt report
that differs from its committed file shows as a changed file in ``git status``).

``readapt BEFORE OUT`` is the check for a change that is meant to alter fits but not what a
fitted run does at test time: it copies BEFORE's fitted runs into OUT, adapts and evaluates
each again, as ``run`` did, with the installed code, and compares the first episode's return
of every task of every plain adaptation with BEFORE's (``oracle_fraction`` may differ: the
oracle is not part of what the agent does)::

    python scripts/same_behaviour.py readapt /tmp/before /tmp/readapted

``compare`` prints the first differences and exits 1 where there are any. About 25 minutes
on a 2-core AMD EPYC.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import torch

STRUCTURES = ("joint", "structured", "generalist", "specialist")
#: keys whose values are clocks, versions or where a run ran, not what it computed.
UNCOMPARED = {"wall_s", "versions", "commit", "cpu", "threads", "fit_s", "train_s",
              "plan_s", "adapt_s", "seconds"}
ONE_CPU_ROUND = "loop:\n  rounds: 1\n"
#: what each structure's switched adaptation does about a change (each its own option)
ON_CHANGE = {"joint": "reset", "structured": "factor", "generalist": "reset",
             "specialist": "continue"}


def _ghp(*args: str) -> None:
    command = [str(Path(sys.executable).with_name("ghp-pyro")), *args]
    print("$", " ".join(command[1:]), flush=True)
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)


def _fit_adapt_evaluate(run_dir: Path, fit_args: list[str], adapt_episodes: list[str],
                        on_change: str | None) -> None:
    _ghp("fit", *fit_args, "--run-dir", str(run_dir), "--threads", "1", "--quiet")
    _ghp("adapt", "--run-dir", str(run_dir), "--task", "holdout", *adapt_episodes,
         "--threads", "1", "--quiet")
    if on_change:
        _ghp("adapt", "--run-dir", str(run_dir), "--task", "holdout", *adapt_episodes,
             "--switch", "5:goal_x=1.0", "--on-change", on_change, "--threads", "1",
             "--quiet")
    _ghp("evaluate", "--run-dir", str(run_dir), *adapt_episodes, "--threads", "1", "--quiet")


def run(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=False)
    os.environ["GHP_PYRO_CACHE"] = str(out / "cache")
    one_round = out / "one_cpu_round.yaml"
    one_round.write_text(ONE_CPU_ROUND)
    for structure in STRUCTURES:
        _fit_adapt_evaluate(out / f"smoke_{structure}",
                            ["--structure", structure, "--preset", "smoke"], [],
                            on_change=ON_CHANGE[structure])
    for structure in STRUCTURES:
        _fit_adapt_evaluate(out / f"cpu_{structure}",
                            ["--structure", structure, "--preset", "cpu",
                             "--config", str(one_round)], ["--episodes", "1"], on_change=None)
    _ghp("pearl", "--preset", "smoke", "--run-dir", str(out / "smoke_pearl"), "--threads", "1",
         "--quiet")
    _ghp("evaluate", "--run-dir", str(out / "smoke_pearl"), "--threads", "1", "--quiet")
    (out / "digest.json").write_text(json.dumps(digest(out), indent=1, sort_keys=True))


REPORTS = {
    "protocol": ["scripts/protocol_report.py"],
    "direction_ant": ["scripts/reward_parts.py", "docs/results/ant_walk/direction_ant", "--plot"],
    "crippled_leg": ["scripts/reward_parts.py", "docs/results/ant_walk/crippled_leg", "--plot"],
    "crippled_leg_30": ["scripts/reward_parts.py", "docs/results/ant_walk/crippled_leg_30",
                        "--plot"],
    "adapt_lr": ["docs/results/adapt_lr/table.py"],
    "adapt_lr_full": ["docs/results/adapt_lr_full/table.py"],
}


def reports(out: Path) -> None:
    root = Path(__file__).resolve().parents[1]
    (out / "reports").mkdir(parents=True, exist_ok=True)
    for name, args in REPORTS.items():
        print("$ python", " ".join(args), flush=True)
        done = subprocess.run([sys.executable, *args], cwd=root, check=True,
                              capture_output=True, text=True)
        (out / "reports" / f"{name}.txt").write_text(done.stdout)
    status = subprocess.run(["git", "status", "--porcelain", "--", "docs"], cwd=root,
                            check=True, capture_output=True, text=True).stdout
    (out / "reports" / "git_status.txt").write_text(status)
    diff = subprocess.run(["git", "diff", "--", "docs"], cwd=root, check=True,
                          capture_output=True, text=True).stdout
    (out / "reports" / "git_diff.txt").write_text(diff)  # (an ulp of a p-value differs by CPU)
    digest_path = out / "digest.json"
    files = json.loads(digest_path.read_text()) if digest_path.exists() else {}
    files.update({f"reports/{p.name}": p.read_text()
                  for p in sorted((out / "reports").iterdir())})
    digest_path.write_text(json.dumps(files, indent=1, sort_keys=True))


def readapt(before: Path, out: Path) -> int:
    out.mkdir(parents=True, exist_ok=False)
    os.environ["GHP_PYRO_CACHE"] = str(out / "cache")
    same, differ = 0, []
    for run in sorted(p for p in before.iterdir() if (p / "config.yaml").exists()):
        copy = out / run.name
        shutil.copytree(run, copy, ignore=shutil.ignore_patterns("adapt", "evaluation.json"))
        episodes = ["--episodes", "1"] if run.name.startswith("cpu_") else []
        _ghp("adapt", "--run-dir", str(copy), "--task", "holdout", *episodes, "--threads", "1",
             "--quiet")
        _ghp("evaluate", "--run-dir", str(copy), *episodes, "--threads", "1", "--quiet")
        for old in sorted((run / "adapt").glob("*/metrics.jsonl")):
            if "switch" in old.parent.name:
                continue
            new = copy / old.relative_to(run)
            firsts = [{m["task"]: m["return"] for m in (json.loads(x) for x in
                                                          p.read_text().splitlines())
                       if m["episode"] == 0} for p in (old, new)]
            for task, ret in firsts[0].items():
                if firsts[1].get(task) == ret:
                    same += 1
                else:
                    differ.append(f"{new.relative_to(out)} {task}: {ret} -> {firsts[1].get(task)}")
    for line in differ:
        print(line)
    print(f"first episodes: {same} the same, {len(differ)} different")
    return 1 if differ else 0


def _stripped(value):
    if isinstance(value, dict):
        return {k: _stripped(v) for k, v in value.items() if k not in UNCOMPARED}
    if isinstance(value, list):
        return [_stripped(v) for v in value]
    return value


def _tensors(value, prefix: str = ""):
    """Every tensor of a nested checkpoint, by its path, as a SHA-256 of its bytes."""
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        yield prefix, f"{t.dtype} {tuple(t.shape)} " + hashlib.sha256(
            t.reshape(-1).view(torch.uint8).numpy().tobytes()).hexdigest()
    elif isinstance(value, dict):
        for k, v in value.items():
            if k not in UNCOMPARED:
                yield from _tensors(v, f"{prefix}/{k}")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            yield from _tensors(v, f"{prefix}/{i}")
    else:
        yield prefix, repr(value)


def digest(out: Path) -> dict[str, object]:
    """Each file the runs wrote -> what it holds, less clocks and provenance."""
    files = {}
    for path in sorted(out.rglob("*")):
        name = str(path.relative_to(out))
        if (not path.is_file() or name.startswith(("cache/", "reports/"))
                or name == "digest.json"):
            continue
        if path.suffix == ".json":
            files[name] = _stripped(json.loads(path.read_text()))
        elif path.suffix == ".jsonl":
            files[name] = [_stripped(json.loads(line)) for line in path.read_text().splitlines()]
        elif path.suffix == ".pt":
            files[name] = dict(_tensors(torch.load(path, weights_only=True)))
        elif path.suffix in (".yaml", ".py"):
            files[name] = path.read_text().replace(str(out), "<OUT>")
        elif path.suffix == ".png":
            files[name] = "png"  # drawn, not compared: matplotlib's bytes are not the point
        else:
            files[name] = hashlib.sha256(path.read_bytes()).hexdigest()
    return files


def compare(before: Path, after: Path) -> int:
    a = json.loads((before / "digest.json").read_text())
    b = json.loads((after / "digest.json").read_text())
    differences = [f"only in {before}: {n}" for n in sorted(set(a) - set(b))]
    differences += [f"only in {after}: {n}" for n in sorted(set(b) - set(a))]
    differences += [f"differs: {n}" for n in sorted(set(a) & set(b)) if a[n] != b[n]]
    for line in differences[:40]:
        print(line)
    print(f"{len(a)} files compared: "
          + (f"{len(differences)} differences" if differences else "identical"))
    return 1 if differences else 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "run":
        run(Path(sys.argv[2]))
    elif len(sys.argv) == 4 and sys.argv[1] == "readapt":
        sys.exit(readapt(Path(sys.argv[2]), Path(sys.argv[3])))
    elif len(sys.argv) == 3 and sys.argv[1] == "reports":
        reports(Path(sys.argv[2]))
    elif len(sys.argv) == 4 and sys.argv[1] == "compare":
        sys.exit(compare(Path(sys.argv[2]), Path(sys.argv[3])))
    else:
        print("usage: same_behaviour.py run OUT | reports OUT | readapt BEFORE OUT | "
              "compare BEFORE AFTER", file=sys.stderr)
        sys.exit(2)
