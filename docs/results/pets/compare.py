"""The Specialist beside PETS on the same tasks, start states and schedule.

    python docs/results/pets/compare.py PETS_DIR...

Each ``PETS_DIR`` is an output of ``docs/results/pets/pets.py``; its ``summary.json`` names the
fit it played (``pets_of``, a Specialist's usually; absolute or relative to ``PETS_DIR``),
whose planned episodes on the same tasks are the other side. Per pair: the oracle fraction
per round (mean over the tasks), and the mean over the last 3 planned episodes of each task;
then, per reward (true, learned), the fit minus PETS over the seeds with Student's t interval
(whole seeds as the units).
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

from ghp_pyro.claims import t_interval


def fit_rounds(run: Path, tasks: set[str]) -> list[float]:
    """The fit's mean oracle fraction per round over ``tasks``."""
    rounds: dict[int, list[float]] = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if row["phase"] == "train" and row["task"] in tasks and row["oracle_fraction"] is not None:
            rounds.setdefault(row["round"], []).append(row["oracle_fraction"])
    return [statistics.mean(rounds[k]) for k in sorted(rounds)]


def main(dirs: list[Path]) -> None:
    rows = []
    for out in dirs:
        summary = json.loads((out / "summary.json").read_text())
        fit = out / summary["pets_of"]  # absolute, or relative to the PETS run
        mine = fit_rounds(fit, set(summary["tasks"]))[:len(summary["rounds"])]
        structure = next(line.split(":", 1)[1].strip() for line in
                         (fit / "config.yaml").read_text().splitlines()
                         if line.startswith("structure:"))
        rows.append({"seed": summary["seed"], "true_reward": summary["true_reward"],
                     "tasks": len(summary["tasks"]), "pets": summary["rounds"],
                     "fit": mine, "structure": structure})
    print("| reward | seed | tasks | learner | oracle fraction by round | last 3 |")
    print("|---|---:|---:|---|---|---:|")
    for r in sorted(rows, key=lambda r: (not r["true_reward"], r["seed"])):
        for name, curve in ((r["structure"], r["fit"]), ("PETS", r["pets"])):
            print(f"| {'true' if r['true_reward'] else 'learned'} | {r['seed']} | {r['tasks']} | "
                  f"{name} | {' '.join(f'{x:.2f}' for x in curve)} | "
                  f"{statistics.mean(curve[-3:]):.3f} |")
    print()
    for true_reward in (True, False):
        pairs = [r for r in rows if r["true_reward"] == true_reward]
        diffs = [statistics.mean(r["fit"][-3:]) - statistics.mean(r["pets"][-3:])
                 for r in pairs]
        if not diffs:
            continue
        text = ", ".join(f"{d:+.3f}" for d in diffs)
        if len(diffs) > 1:
            mean, lo, hi = t_interval(diffs)
            text += f" (mean {mean:+.3f}, 95% t over seeds [{lo:+.3f}, {hi:+.3f}])"
        names = sorted({r["structure"] for r in pairs})
        print(f"{'true' if true_reward else 'learned'} reward, {'/'.join(names)} - PETS, last 3 "
              f"planned episodes, seeds {[r['seed'] for r in pairs]}: {text}")


if __name__ == "__main__":
    main([Path(d) for d in sys.argv[1:]])
