"""The test-time settings' sweep on the validation split: the first episode per fit and
variant, and each variant against ``m5`` (the `cpu` preset's 5x, every 10 steps), paired by fit.

    python docs/results/adapt_settings/table.py OUT_DIR

``OUT_DIR`` holds ``<run>_<variant>/adapt/validation`` (``docs/results/adapt_settings/sweep.sh``).
The first episode's oracle fraction is the mean over the validation tasks whose oracle did not
fail; the interval is Student's t over the fits (whole seeds as the units). A variant with
another ``adapt.done_penalty`` has another oracle (the oracle plans with the test's penalty),
so its returns, the env's own reward, are the comparison; the fractions are printed too.

The rule, fixed before the sweep ran: the variant with the largest mean over the fits becomes
the `cpu` preset's test-time setting if it beats ``m5`` in every fit; else ``m5`` stays.
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

from ghp_pyro.claims import t_interval

BASE = "m5"


def first_episode(adaptation: Path) -> tuple[float, float]:
    """(mean oracle fraction, mean return) of each task's first episode."""
    first: dict[str, dict] = {}
    for line in (adaptation / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        first.setdefault(row["task"], row)
    fractions = [r["oracle_fraction"] for r in first.values() if r["oracle_fraction"] is not None]
    return statistics.mean(fractions), statistics.mean(r["return"] for r in first.values())


def main(out: Path) -> None:
    results: dict[tuple[str, str], tuple[float, float]] = {}
    variants: list[str] = []
    for copy in sorted(out.iterdir()):
        adaptation = copy / "adapt" / "validation"
        if not (adaptation / "summary.json").exists():
            continue
        run, variant = copy.name[:copy.name.index("_m")], copy.name[copy.name.index("_m") + 1:]
        results[run, variant] = first_episode(adaptation)
        if variant not in variants:
            variants.append(variant)
    runs = sorted({r for r, _ in results})
    variants.sort(key=lambda v: (v != BASE, v))
    for which, label in ((0, "oracle fraction"), (1, "return")):
        print(f"First validation episode, {label}:\n")
        print("| fit | " + " | ".join(variants) + " |")
        print("|---|" + "---:|" * len(variants))
        for run in runs:
            print(f"| {run} | " + " | ".join(
                f"{results[run, v][which]:.3f}" if (run, v) in results else "-"
                for v in variants) + " |")
        print()
        for variant in variants:
            both = [r for r in runs if (r, variant) in results and (r, BASE) in results]
            diffs = [results[r, variant][which] - results[r, BASE][which] for r in both]
            if variant == BASE or len(diffs) < 2:
                continue
            mean, lo, hi = t_interval(diffs)
            print(f"{variant} - {BASE}, {label}, {len(both)} fits: "
                  + ", ".join(f"{d:+.3f}" for d in diffs)
                  + f" (mean {mean:+.3f}, 95% t over fits [{lo:+.3f}, {hi:+.3f}])")
        print()

if __name__ == "__main__":
    main(Path(sys.argv[1]))
