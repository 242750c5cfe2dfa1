"""The protocol's budget rule (docs/PROTOCOL.md) applied to the pilot fits.

    python docs/results/protocol/budget.py PILOT_RUN_DIR [PILOT_RUN_DIR ...]

Per round: the mean over the pilot seeds of the round's training oracle fraction (mean over
the training tasks); smoothed by a centred moving average of 5 rounds; the curve is flat at
the first round r from which the smoothed curve gains less than 0.03 over the next 4 rounds;
the budget is R = r + 4 rounds (the pilot's length if no round qualifies).
"""

import json
import sys
from pathlib import Path

import numpy as np

WINDOW, AHEAD, GAIN = 5, 4, 0.03


def round_means(run: Path) -> list[float]:
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    planned = [m for m in lines if m["phase"] == "train"]
    tasks = len({m["task"] for m in planned})
    return [float(np.mean([m["oracle_fraction"] or 0.0 for m in planned[i:i + tasks]]))
            for i in range(0, len(planned) - len(planned) % tasks, tasks)]


def main(runs: list[Path]) -> None:
    curves = [round_means(r) for r in runs]
    n = min(map(len, curves))
    mean = np.mean([c[:n] for c in curves], axis=0)
    half = WINDOW // 2
    smooth = {r: float(mean[r - 1 - half: r + half].mean()) for r in range(1 + half, n - half + 1)}
    print("| round | " + " | ".join(f"seed {json.loads((r / 'summary.json').read_text())['seed']}"
                                     if (r / "summary.json").exists() else r.name for r in runs)
          + " | mean | smoothed |")
    print("|---:|" + "---:|" * (len(runs) + 2))
    for r in range(1, n + 1):
        cells = " | ".join(f"{c[r - 1]:.3f}" for c in curves)
        s = f"{smooth[r]:.3f}" if r in smooth else ""
        print(f"| {r} | {cells} | {mean[r - 1]:.3f} | {s} |")
    flat = next((r for r in sorted(smooth) if r + AHEAD in smooth
                 and smooth[r + AHEAD] - smooth[r] < GAIN), None)
    if flat is None:
        print(f"\nno round qualifies within {n}: R = {n}")
    else:
        print(f"\nflat at round {flat} (smoothed {smooth[flat]:.3f} -> {smooth[flat + AHEAD]:.3f} "
              f"at round {flat + AHEAD}): R = {flat + AHEAD}")


if __name__ == "__main__":
    main([Path(a) for a in sys.argv[1:]])
