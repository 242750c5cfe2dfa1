"""The example family from a file (docs/families/pendulum.py): the structured model and the
Generalist, returns (the family has no known model, hence no oracle).

    python docs/results/pendulum/report.py docs/results/pendulum/runs

``RUNS/<structure>_seed<N>`` are ``ghp-pyro fit --env docs/families/pendulum.py --structure
<structure> --preset cpu --seed <N>`` then ``ghp-pyro adapt --task holdout`` (``run.sh``).
Printed: per structure, the mean over seeds (95% t-interval over seeds) of the training tasks'
mean return over the first 3 and the last 3 rounds (a failed swing-up costs about 1,000 more
than a caught one, so one round's mean is one episode's luck) and of the holdout's first
episode, then the paired difference structured - Generalist per seed.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

from ghp_pyro.claims import t_interval

STRUCTURES = ("structured", "generalist")


def run_numbers(run: Path) -> dict[str, float]:
    """A run's mean training return over its first and last 3 rounds, and its first holdout
    episode's."""
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    rounds: dict[int, list[float]] = defaultdict(list)
    for m in lines:
        if m["phase"] == "train":
            rounds[m["round"]].append(m["return"])
    holdout = json.loads((run / "adapt" / "holdout" / "summary.json").read_text())
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    order = sorted(rounds)
    return {"rounds 1-3": mean([r for i in order[:3] for r in rounds[i]]),
            "last 3 rounds": mean([r for i in order[-3:] for r in rounds[i]]),
            "holdout, first episode": holdout["first_episode_return"]}


def interval(values: list[float]) -> str:
    m, lo, hi = t_interval(values)
    return f"{m:.1f} [{lo:.1f}, {hi:.1f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path)
    args = parser.parse_args()
    numbers = {s: {int(p.name.rsplit("seed", 1)[1]): run_numbers(p)
                   for p in sorted(args.runs.glob(f"{s}_seed*"))
                   if (p / "adapt" / "holdout" / "summary.json").exists()}
               for s in STRUCTURES}
    measures = ("rounds 1-3", "last 3 rounds", "holdout, first episode")
    print("| structure | seeds | " + " | ".join(measures) + " |")
    print("|---|---|" + "---|" * len(measures))
    for s, per_seed in numbers.items():
        if per_seed:
            print(f"| {s} | {', '.join(map(str, per_seed))} | "
                  + " | ".join(interval([n[k] for n in per_seed.values()]) for k in measures)
                  + " |")
    paired = sorted(set(numbers["structured"]) & set(numbers["generalist"]))
    if paired:
        print()
        print(f"structured - Generalist, paired over seeds {', '.join(map(str, paired))} "
              "(return; 95% t over seeds):")
        for k in measures:
            diffs = [numbers["structured"][s][k] - numbers["generalist"][s][k] for s in paired]
            m, lo, hi = t_interval(diffs)
            print(f"- {k}: {m:+.1f} [{lo:+.1f}, {hi:+.1f}]")


if __name__ == "__main__":
    main()
