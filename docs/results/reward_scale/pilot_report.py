"""The reward likelihood's pilot fits: oracle fraction per round, and the paired differences.

    python docs/results/reward_scale/pilot_report.py RUNS_DIR

``RUNS_DIR`` holds fits named ``VARIANT_sSEED`` (``docs/results/reward_scale/pilot.sh``).
Per fit: the mean oracle fraction of each round's planned episodes (training tasks), its
mean over all rounds and over the last 3; the share of planned episodes below 0.05 of the
oracle; then each variant against ``base`` on the seeds both have, paired by seed (the mean
difference and its 95% Student-t interval, whole seeds as the units).
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

from ghp_pyro.claims import t_interval


def rounds_of(run: Path) -> dict[int, list[dict]]:
    out: dict[int, list[dict]] = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if row["phase"] == "train":
            out.setdefault(row["round"], []).append(row)
    return out


def main(root: Path) -> None:
    fits = {}
    for run in sorted(root.iterdir()):
        if not (run / "summary.json").exists() or "_s" not in run.name:
            continue
        variant, seed = run.name.rsplit("_s", 1)
        rounds = rounds_of(run)
        per_round = [statistics.mean(r["oracle_fraction"] for r in rounds[k])
                     for k in sorted(rounds)]
        episodes = [r for k in rounds for r in rounds[k]]
        fits[variant, int(seed)] = {
            "rounds": per_round, "mean": statistics.mean(per_round),
            "last3": statistics.mean(per_round[-3:]),
            "stuck": sum(r["oracle_fraction"] < 0.05 for r in episodes) / len(episodes)}
    print("| variant | seed | oracle fraction by round | mean | last 3 | episodes < 0.05 |")
    print("|---|---:|---|---:|---:|---:|")
    for (variant, seed), f in sorted(fits.items()):
        print(f"| {variant} | {seed} | {' '.join(f'{x:.2f}' for x in f['rounds'])} | "
              f"{f['mean']:.3f} | {f['last3']:.3f} | {f['stuck']:.2f} |")
    print()
    for variant in sorted({v for v, _ in fits} - {"base"}):
        seeds = sorted(s for v, s in fits if v == variant and ("base", s) in fits)
        for key in ("mean", "last3"):
            diffs = [fits[variant, s][key] - fits["base", s][key] for s in seeds]
            if not diffs:
                continue
            mean, lo, hi = t_interval(diffs)
            print(f"{variant} - base, {key}, seeds {seeds}: "
                  + ", ".join(f"{d:+.3f}" for d in diffs)
                  + f" (mean {mean:+.3f}"
                  + (f" [{lo:+.3f}, {hi:+.3f}])" if len(diffs) > 1 else ")"))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
