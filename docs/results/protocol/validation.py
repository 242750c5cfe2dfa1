"""The adaptation step size chosen on the validation split (docs/PROTOCOL.md).

    python docs/results/protocol/validation.py /work/measure/s16/validation

Per pilot seed and setting: the mean first-episode oracle fraction over the validation tasks
(``adapt/validation/metrics.jsonl`` of each ``seed<N>_m<multiplier>`` copy); the setting with
the higher mean over seeds wins, 5 (the paper's) on a tie within 0.02.
"""

import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

TIE = 0.02


def main(root: Path) -> None:
    per = defaultdict(dict)  # multiplier -> seed -> mean
    for d in sorted(root.glob("seed*_m*")):
        f = d / "adapt" / "validation" / "metrics.jsonl"
        if not (d / "adapt" / "validation" / "summary.json").exists():
            continue
        seed, m = d.name.removeprefix("seed").split("_m")
        lines = [json.loads(x) for x in f.read_text().splitlines()]
        first = [x["oracle_fraction"] for x in lines if x["episode"] == 0]
        per[int(m)][int(seed)] = float(np.mean([x or 0.0 for x in first]))
    print("| lr_multiplier | " + " | ".join(f"seed {s}" for s in sorted(per[5])) + " | mean |")
    print("|---:|" + "---:|" * (len(per[5]) + 1))
    means = {}
    for m, seeds in sorted(per.items()):
        means[m] = float(np.mean(list(seeds.values())))
        print(f"| {m} | " + " | ".join(f"{v:.3f}" for _, v in sorted(seeds.items()))
              + f" | {means[m]:.3f} |")
    chosen = 50 if means.get(50, -1) > means.get(5, -1) + TIE else 5
    print(f"\nchosen: lr_multiplier {chosen}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
