"""The change detector's threshold, chosen on the training tasks (issue #26).

    python docs/results/switching/calibration.py RUN_DIR [RUN_DIR ...]

Reads the adaptation directories ``train_switch-*_continue_threshold-1e+09`` that
``calibrate.sh`` writes: adaptation on the training tasks with fresh test latents, a switch in
the second episode, detection off, so every round's score (the standardized increase of a
net's negative log-likelihood on the latest window over all data so far) is logged. A round
is *null* where nothing had changed (the first episode, the second before its switch, and
episodes whose switch names the task's own value); the rounds of the 20 steps after a switch
are *changed*. The rule, fixed before these runs: the threshold is the smallest of the grid
at which at most one null episode in ten raises an alarm (either net, any round).
"""

import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

GRID = (3, 4, 5, 6, 7, 8, 10, 12, 15, 20, 25, 30)
SITES = ("dynamics", "reward")
EXPECTED = {"goal_x": {"reward"}, "pole_length": {"dynamics", "reward"}}  # nets a switch hits


def episodes(runs: list[Path]):
    """(seed, factor switched or None, switch step, [round scores]) per episode."""
    for run in runs:
        seed = json.loads((run / "summary.json").read_text())["seed"]
        for d in sorted((run / "adapt").glob("train_switch-*_continue_threshold-1e+09")):
            factor = "goal_x" if "goal_x" in d.name else "pole_length"
            for line in (d / "metrics.jsonl").read_text().splitlines():
                m = json.loads(line)
                step = int(m["switch"].split("@")[-1].split(":")[0]) if m["switch"] else None
                yield seed, factor if step else None, step, m["change_scores"]


def main(runs: list[Path]) -> None:
    null, changed = [], defaultdict(list)  # null: per episode its null rounds' max score
    for _, factor, step, scores in episodes(runs):
        before = [s for s in scores if step is None or s["step"] <= step]
        if before:
            null.append(max(max(s[n] for n in SITES) for s in before))
        if step is not None:
            after = [s for s in scores if step < s["step"] <= step + 20]
            changed[factor].append({n: max(s[n] for s in after) for n in SITES})
    null = np.array(null)
    print(f"{len(null)} episodes with null rounds; switched episodes: "
          + ", ".join(f"{f} {len(v)}" for f, v in changed.items()))
    print()
    print("| threshold | null episodes with an alarm | " + " | ".join(
        f"{f}: detected within 20 steps (right nets)" for f in changed) + " |")
    print("|---:|---:|" + "---:|" * len(changed))
    chosen = None
    for t in GRID:
        false = float((null > t).mean())
        cells = []
        for f, v in changed.items():
            hit = np.mean([any(e[n] > t for n in SITES) for e in v])
            right = np.mean([{n for n in SITES if e[n] > t} == EXPECTED[f] for e in v])
            cells.append(f"{hit:.2f} ({right:.2f})")
        print(f"| {t} | {false:.2f} | " + " | ".join(cells) + " |")
        if chosen is None and false <= 0.1:
            chosen = t
    print(f"\nchosen threshold (smallest with at most 0.1 of null episodes alarmed): {chosen}")
    print("null episodes' max score: percentiles 50/90/99: "
          + ", ".join(f"{np.percentile(null, q):.1f}" for q in (50, 90, 99)))


if __name__ == "__main__":
    main([Path(a) for a in sys.argv[1:]])
