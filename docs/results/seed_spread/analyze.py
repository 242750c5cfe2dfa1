"""Where the seed spread comes from: the first protocol's fits, read from their committed files.

    python docs/results/seed_spread/analyze.py [--runs docs/results/protocol/runs]
        [--true-reward docs/results/protocol/true_reward_runs]

Training tasks only (the ``train`` phase of ``metrics.jsonl``: one planned episode per task
and round, scored as the protocol scores them: an episode on a task whose oracle failed,
below ``scores.MIN_ORACLE_RETURN``, is left out). Per structure, over its seeds:

- **which rounds**: the mean over seeds of each round's mean oracle fraction, and its standard
  deviation over seeds;
- **which tasks**: the last 3 rounds' (seed, task) cell means split into a seed effect, a task
  effect and what is left (a two-way decomposition of the sum of squares, one cell per pair);
- **which episodes**: per seed, over the last 3 rounds, the share of episodes stuck below 0.05
  of the oracle and the mean of the others; how much of the seeds' spread the stuck share
  explains (the squared correlation over seeds);
- **which net**: the same fits' seeds with the planner on the true reward (the learned
  dynamics alone), beside the learned reward on the same seeds;
- **after round 16**: the 24-round pilot fits, per block of 8 rounds, the same split of the
  mean into stuck episodes and the others, and the episodes that ended early.
"""

from __future__ import annotations

import argparse
import statistics
from collections import defaultdict
from pathlib import Path

import numpy as np

from ghp_pyro.run_dir import RunDir

STUCK = 0.05


def train_episodes(run: Path) -> list[dict]:
    """The planned episodes on training tasks, each with its ``round`` (0 for the first planned
    one; older files lack the key: a round is one episode per training task, in order)."""
    rows = RunDir(run).read_scored_metrics()
    train = [r for r in rows if r.get("phase") == "train"]
    tasks = len({r["task"] for r in train})
    for i, r in enumerate(train):
        r.setdefault("round", i // tasks)
    return [r for r in train if r["oracle_fraction"] is not None]


def fits(root: Path) -> dict[str, dict[int, list[dict]]]:
    """``structure -> seed -> train episodes`` of the finished runs named ``ENV_STRUCT_seedN``."""
    out: dict[str, dict[int, list[dict]]] = defaultdict(dict)
    for run in sorted(root.iterdir()):
        if not (run / "summary.json").exists():
            continue
        _, structure, seed = run.name.rsplit("_", 2)
        out[structure][int(seed.removeprefix("seed"))] = train_episodes(run)
    return out


def per_round(episodes: list[dict]) -> list[float]:
    rounds: dict[int, list[float]] = defaultdict(list)
    for e in episodes:
        rounds[e["round"]].append(e["oracle_fraction"])
    return [statistics.mean(rounds[k]) for k in sorted(rounds)]


def last_rounds(episodes: list[dict], n: int = 3) -> list[dict]:
    final = max(e["round"] for e in episodes)
    return [e for e in episodes if e["round"] > final - n]


def rounds_table(structure: str, seeds: dict[int, list[dict]]) -> None:
    curves = np.array([per_round(seeds[s]) for s in sorted(seeds)])  # [seeds, rounds]
    print(f"\n### {structure}: which rounds ({len(seeds)} seeds)\n")
    print("| round | " + " | ".join(str(k + 1) for k in range(curves.shape[1])) + " |")
    print("|---|" + "---:|" * curves.shape[1])
    print("| mean over seeds | " + " | ".join(f"{x:.2f}" for x in curves.mean(0)) + " |")
    print("| sd over seeds | " + " | ".join(f"{x:.2f}" for x in curves.std(0, ddof=1)) + " |")


def task_decomposition(structure: str, seeds: dict[int, list[dict]]) -> None:
    cells: dict[tuple[int, str], list[float]] = defaultdict(list)
    for s, episodes in seeds.items():
        for e in last_rounds(episodes):
            cells[s, e["task"]].append(e["oracle_fraction"])
    seed_ids = sorted(seeds)
    every = sorted({t for _, t in cells})
    tasks = [t for t in every if all((s, t) in cells for s in seed_ids)]  # a full table
    y = np.array([[statistics.mean(cells[s, t]) for t in tasks] for s in seed_ids])
    grand = y.mean()
    ss_seed = len(tasks) * ((y.mean(1) - grand) ** 2).sum()
    ss_task = len(seed_ids) * ((y.mean(0) - grand) ** 2).sum()
    ss_total = ((y - grand) ** 2).sum()
    ss_rest = ss_total - ss_seed - ss_task
    print(f"\n### {structure}: which tasks (last 3 rounds, {len(seed_ids)} seeds x "
          f"{len(tasks)} tasks; {len(every) - len(tasks)} with a failed oracle in some seed "
          "left out)\n")
    print("| part | share of the sum of squares | degrees of freedom | mean square |")
    print("|---|---:|---:|---:|")
    for name, ss, df in (("seed", ss_seed, len(seed_ids) - 1), ("task", ss_task, len(tasks) - 1),
                         ("seed x task (and episode noise)", ss_rest,
                          (len(seed_ids) - 1) * (len(tasks) - 1))):
        print(f"| {name} | {ss / ss_total:.2f} | {df} | {ss / df:.4f} |")
    print("\n| task | mean over seeds | sd over seeds | worst seed | best seed |")
    print("|---|---:|---:|---:|---:|")
    for j in np.argsort(y.mean(0)):
        col = y[:, j]
        print(f"| {tasks[j]} | {col.mean():.2f} | {col.std(ddof=1):.2f} | {col.min():.2f} | "
              f"{col.max():.2f} |")


def episode_table(structure: str, seeds: dict[int, list[dict]]) -> None:
    print(f"\n### {structure}: which episodes (last 3 rounds)\n")
    print("| seed | mean | stuck (< 0.05) | mean of the others |")
    print("|---:|---:|---:|---:|")
    means, stuck = [], []
    for s in sorted(seeds):
        x = [e["oracle_fraction"] for e in last_rounds(seeds[s])]
        rest = [v for v in x if v >= STUCK]
        means.append(statistics.mean(x))
        stuck.append(sum(v < STUCK for v in x) / len(x))
        print(f"| {s} | {means[-1]:.3f} | {stuck[-1]:.2f} | "
              f"{statistics.mean(rest) if rest else float('nan'):.3f} |")
    r = float(np.corrcoef(means, stuck)[0, 1]) if len(means) > 2 else float("nan")
    print(f"\nOver seeds: the last 3 rounds' mean {statistics.mean(means):.3f} "
          f"(sd {statistics.stdev(means):.3f}), the stuck share {statistics.mean(stuck):.2f} "
          f"(sd {statistics.stdev(stuck):.2f}); the stuck share explains r^2 = {r * r:.2f} of "
          "the seeds' variance.")


def net_table(learned: dict[str, dict[int, list[dict]]],
              true: dict[str, dict[int, list[dict]]]) -> None:
    print("\n### which net: the same seeds with the true reward in the planner\n")
    print("| structure | seed | reward | last 3 rounds | stuck (< 0.05) |")
    print("|---|---:|---|---:|---:|")
    for structure in sorted(true):
        for s in sorted(true[structure]):
            for name, runs in (("learned", learned), ("true", true)):
                if s not in runs.get(structure, {}):
                    continue
                x = [e["oracle_fraction"] for e in last_rounds(runs[structure][s])]
                print(f"| {structure} | {s} | {name} | {statistics.mean(x):.3f} | "
                      f"{sum(v < STUCK for v in x) / len(x):.2f} |")


def long_fit_table(root: Path) -> None:
    print("\n### after round 16: the 24-round fits, per 8 rounds\n")
    print("| run | rounds | mean | stuck (< 0.05) | mean of the others | ended early | "
          "stuck and ended early |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for run in sorted(p for p in root.iterdir() if (p / "summary.json").exists()):
        episodes = train_episodes(run)
        limit = RunDir(run).read_config()["loop"]["episode_steps"]
        for lo in range(0, max(e["round"] for e in episodes) + 1, 8):
            block = [e for e in episodes if lo <= e["round"] < lo + 8]
            x = [e["oracle_fraction"] for e in block]
            stuck = [e for e in block if e["oracle_fraction"] < STUCK]
            rest = [v for v in x if v >= STUCK]
            early = [e for e in block if e["steps"] < limit]
            print(f"| {run.name} | {lo + 1}-{lo + 8} | {statistics.mean(x):.3f} | "
                  f"{len(stuck) / len(x):.2f} | {statistics.mean(rest):.3f} | "
                  f"{len(early) / len(block):.2f} | "
                  f"{sum(e in early for e in stuck) / max(1, len(stuck)):.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=Path, default=Path("docs/results/protocol/runs"))
    parser.add_argument("--true-reward", type=Path,
                        default=Path("docs/results/protocol/true_reward_runs"))
    parser.add_argument("--long", type=Path, default=Path("docs/results/protocol/pilot"))
    parser.add_argument("--structures", nargs="+", default=["structured", "joint"])
    args = parser.parse_args()
    learned = fits(args.runs)
    for structure in args.structures:
        rounds_table(structure, learned[structure])
        task_decomposition(structure, learned[structure])
        episode_table(structure, learned[structure])
    net_table(learned, fits(args.true_reward))
    long_fit_table(args.long)


if __name__ == "__main__":
    main()
