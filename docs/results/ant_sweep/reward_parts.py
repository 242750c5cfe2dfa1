"""How much of the Ant sweep's returns is walking: each return split into the parts the env
reports (``reward_parts`` in every metrics line): velocity along the task's direction
(``forward``), control cost (``ctrl``) and healthy bonus (``survive``), mean over (seed, task)
pairs, per structure.

    python docs/results/ant_sweep/reward_parts.py [ROOT]     # default: docs/results/ant_sweep

Prints a markdown table (seconds; reads only the committed per-run files).
"""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

from ghp_pyro.runs import RunDir, structure_of

PARTS = ("forward", "ctrl", "survive")


def main(root: Path) -> None:
    # (structure, row label) -> part -> values over (seed, task) pairs
    values: dict[tuple[str, str], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    structures = set()
    for run in sorted(p for p in root.glob("*_seed*") if p.is_dir()):
        if not (run / "evaluation.json").exists():
            print(f"skipped {run.name}: not evaluated yet", file=sys.stderr)
            continue
        rd = RunDir(run)
        structure = structure_of(rd)
        structures.add(structure)
        train = [m for m in rd.read_metrics() if m["phase"] == "train"]
        tasks = len({m["task"] for m in train})
        rows = [(f"training round {i // tasks + 1}", m) for i, m in enumerate(train)]
        for split in ("weak", "holdout"):
            seen = set()
            for m in rd.read_metrics(run / "adapt" / f"eval_{split}" / "metrics.jsonl"):
                if m["task"] not in seen:  # each task's first test episode
                    seen.add(m["task"])
                    rows.append((f"{split}, first episode", m))
        for label, m in rows:
            if "reward_parts" not in m:
                raise SystemExit(f"{run}: no reward_parts in its metrics (a run from before "
                                 "they were recorded)")
            for part in PARTS:
                values[(structure, label)][part].append(m["reward_parts"][part])
            values[(structure, label)]["return"].append(m["return"])
    labels = list(dict.fromkeys(label for _, label in values))
    print("| | " + " | ".join(sorted(structures)) + " |")
    print("|---|" + "---|" * len(structures))
    for label in labels:
        cells = []
        for s in sorted(structures):
            v = values[(s, label)]
            mean = {k: sum(x) / len(x) for k, x in v.items()}
            cells.append(f"{mean['return']:.1f} = {mean['forward']:+.1f} {mean['ctrl']:+.1f} "
                         f"{mean['survive']:+.1f}")
        print(f"| {label} | " + " | ".join(cells) + " |")
    print("\nEach cell: return = forward (velocity along the direction) + ctrl (control cost) "
          "+ survive (healthy bonus), means over (seed, task) pairs.")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/results/ant_sweep"))
