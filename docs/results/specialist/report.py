"""The Specialist's training variants on pilot seeds (``run.sh``).

    python docs/results/specialist/report.py RUNS_DIR

``RUNS_DIR/VARIANT/sSEED`` are Specialist fits. Per variant: the mean oracle fraction per
round (mean over seeds), the mean of the last 3 rounds (6-8 of the cpu preset's 8) per seed
and over seeds (95% t over seeds), the SVI steps a task model took a round (the mean of
``stopped_at`` where a held-out part stops it early) and the fit's wall time; then the
variant the rule of ``run.sh`` picks.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
from pathlib import Path

from ghp_pyro.claims import t_interval
from ghp_pyro.files import load_yaml
from ghp_pyro.run_dir import RunDir

WITHIN = 0.02


def describe(run: Path) -> dict:
    rounds: dict[int, list[float]] = {}
    stops: dict[int, float] = {}  # a round's mean over the task models, on its every episode
    for m in RunDir(run).read_metrics():  # as the fit scored each episode (paired oracle)
        if m["phase"] == "train":
            if m["oracle_fraction"] is not None:
                rounds.setdefault(m["round"] + 1, []).append(m["oracle_fraction"])
            if "stopped_at" in m:
                stops[m["round"]] = m["stopped_at"]
    summary = json.loads((run / "summary.json").read_text())
    train = load_yaml((run / "config.yaml").read_text())["train"]
    steps = train["specialist_steps"] or train["steps"]
    return {"curve": {k: statistics.mean(v) for k, v in sorted(rounds.items())},
            "last": (statistics.mean(statistics.mean(rounds[k]) for k in sorted(rounds)[-3:])
                     if rounds else float("nan")),  # no oracle: nothing to score
            "steps": statistics.mean(stops.values()) if stops else steps,
            "wall_s": summary.get("wall_s")}


def main(root: Path) -> None:
    variants = {v.name: {int(r.name[1:]): describe(r) for r in sorted(v.glob("s[0-9]*"))
                         if (r / "summary.json").exists()}
                for v in sorted(root.iterdir()) if v.is_dir()}
    print("| variant | seeds | oracle fraction by round (mean over seeds) | last 3 rounds per seed "
          "| last 3 rounds | SVI steps a round per task | wall time per fit |")
    print("|---|---:|---|---|---:|---:|---:|")
    scores = {}
    for name, fits in variants.items():
        if not fits:
            continue
        rounds = sorted({k for f in fits.values() for k in f["curve"]})
        curve = " ".join(f"{statistics.mean(f['curve'][k] for f in fits.values()):.2f}"
                         for k in rounds)
        last = [f["last"] for f in fits.values()]
        mean, lo, hi = t_interval(last) if len(last) > 1 else (last[0], last[0], last[0])
        scores[name] = (mean, statistics.mean(f["steps"] for f in fits.values()))
        print(f"| {name} | {len(fits)} | {curve} | "
              + ", ".join(f"{s}: {f['last']:.3f}" for s, f in fits.items())
              + f" | {mean:.3f} [{lo:.3f}, {hi:.3f}] | {scores[name][1]:.0f} | "
              f"{statistics.mean(f['wall_s'] for f in fits.values()):.0f} s |")
    if scores and not any(math.isnan(v[0]) for v in scores.values()):
        best = max(scores, key=lambda n: scores[n][0])
        close = [n for n in scores if scores[n][0] >= scores[best][0] - WITHIN]
        pick = min(close, key=lambda n: (scores[n][1], -scores[n][0]))
        print(f"\nThe rule picks {pick} (best on the last 3 rounds: {best}, {scores[best][0]:.3f}; "
              f"within {WITHIN} of it: {', '.join(close)}; the fewest steps among those)")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
