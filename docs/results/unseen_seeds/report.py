"""The joint model and the Generalist at the `cpu` defaults beside the first protocol's.

    python docs/results/unseen_seeds/report.py RUNS_DIR [--protocol PROTOCOL_RUNS]

``RUNS_DIR/STRUCTURE/sSEED_r16`` are this study's 16-round fits (``run.sh``);
``PROTOCOL_RUNS`` (default ``docs/results/protocol/runs``) the first protocol's, named
``cartpole-swingup_STRUCTURE_seedN``. Per structure, both training measures: the mean oracle
fraction over the 16 rounds' planned episodes and over the last 3 rounds', each a mean over
seeds with its 95% t-interval over seeds; and the bar: each at most 0.05 below the first
protocol's mean.
"""

from __future__ import annotations

import argparse
import re
import statistics
from pathlib import Path

from ghp_pyro.claims import t_interval
from ghp_pyro.run_dir import RunDir

STRUCTURES = ("structured", "joint", "generalist")
MARGIN = 0.05


def rounds_of(run: Path, as_protocol: bool) -> dict[int, list[float]]:
    """Round (from 1) -> the oracle fractions of its planned episodes; a run that records no
    ``round`` (the first protocol's) plays its tasks in order, one episode each a round.

    ``as_protocol``: a task whose oracle failed has no fractions at all
    (``RunDir.read_scored_metrics``, as the protocol's verdicts read its runs, whose oracle
    was one per task). Otherwise each episode's fraction as the fit scored it against its
    paired oracle (``None`` where that one failed), as ``long_fits/report.py`` reads it:
    ``read_scored_metrics`` would drop a whole task for one paired oracle that failed."""
    rd = RunDir(run)
    rows = rd.read_scored_metrics() if as_protocol else rd.read_metrics()
    tasks = len({r["task"] for r in rows if r["phase"] == "random"})
    planned = [r for r in rows if r["phase"] == "train"]
    out: dict[int, list[float]] = {}
    for i, r in enumerate(planned):
        k = r["round"] + 1 if r.get("round") is not None else i // tasks + 1
        if r["oracle_fraction"] is not None:
            out.setdefault(k, []).append(r["oracle_fraction"])
    return out


def measures(run: Path, as_protocol: bool) -> tuple[float, float]:
    """The mean over rounds 1-16 and over rounds 14-16 of the round's mean oracle fraction."""
    per_round = {k: statistics.mean(v) for k, v in rounds_of(run, as_protocol).items()
                 if k <= 16}
    return (statistics.mean(per_round.values()),
            statistics.mean(per_round[k] for k in (14, 15, 16)))


def seeds_of(runs: dict[int, Path], as_protocol: bool) -> dict[int, tuple[float, float]]:
    return {seed: measures(run, as_protocol) for seed, run in sorted(runs.items())
            if (run / "summary.json").exists()}


def describe(values: list[float]) -> str:
    if len(values) < 2:
        return " ".join(f"{v:.3f}" for v in values)
    mean, lo, hi = t_interval(values)
    return f"{mean:.3f} [{lo:.3f}, {hi:.3f}]"


def main(root: Path, protocol: Path) -> None:
    print("| structure | runs | seeds | mean 1-16 | mean 14-16 | per seed (1-16 / 14-16) |")
    print("|---|---|---:|---:|---:|---|")
    means = {}
    for structure in STRUCTURES:
        ours = seeds_of({int(m[1]): run for run in sorted((root / structure).glob("s*_r16"))
                         if (m := re.fullmatch(r"s(\d+)_r16", run.name))}, False)
        theirs = seeds_of({int(m[1]): run for run in sorted(protocol.glob(
            f"cartpole-swingup_{structure}_seed*"))
            if (m := re.fullmatch(rf"cartpole-swingup_{structure}_seed(\d+)", run.name))}, True)
        for label, fits in (("first protocol", theirs), ("cpu defaults", ours)):
            if not fits:
                continue
            a, b = ([v[i] for v in fits.values()] for i in (0, 1))
            means[structure, label] = (statistics.mean(a), statistics.mean(b))
            per_seed = ", ".join(f"{s}: {x:.2f} / {y:.2f}" for s, (x, y) in fits.items())
            print(f"| {structure} | {label} | {len(fits)} | {describe(a)} | {describe(b)} | "
                  f"{per_seed} |")
    print()
    for structure in STRUCTURES:
        if (structure, "cpu defaults") in means and (structure, "first protocol") in means:
            now, then = means[structure, "cpu defaults"], means[structure, "first protocol"]
            verdicts = [f"{name} {n:.3f} against {t:.3f} ({n - t:+.3f}; "
                        f"{'met' if n >= t - MARGIN else 'NOT met'})"
                        for name, n, t in zip(("mean 1-16", "mean 14-16"), now, then)]
            print(f"{structure}: " + "; ".join(verdicts)
                  + f" (the bar: no more than {MARGIN} below the first protocol's mean)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path)
    parser.add_argument("--protocol", type=Path, default=Path("docs/results/protocol/runs"))
    args = parser.parse_args()
    main(args.runs, args.protocol)
