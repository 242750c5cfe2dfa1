"""The `cpu` default over 16 and 30 rounds: the training curve, its blocks, the stuck
episodes, the model's diagnostics and the first validation episode.

    python docs/results/long_fits/report.py RUNS_DIR [--settings SETTINGS_DIR]

``RUNS_DIR`` holds fits named ``sSEED_rROUNDS`` (``docs/results/long_fits/run.sh``), each with
``adapt/validation`` (one episode per task), or, with ``--settings``, the copies of each fit
that ``docs/results/adapt_settings/sweep.sh`` adapted there (``sSEED_rROUNDS_VARIANT``), one
column per variant. Per fit:

- the mean oracle fraction of each round's planned episodes (training tasks), its mean over
  rounds 1-16 and over rounds 14-16 (the last 3 of 16); for fits of more rounds, rounds 11-16
  against 25-30 (no decline with data: the later block at least the earlier minus 0.05);
- per block of rounds (1-8, 9-16, 17-24, 25-30): the mean, the share of planned episodes
  below 0.05 of the oracle ("stuck"), and the mean over the others; the median over the
  block's rounds of the reward net's NLL on the episodes a round is about to train on, and of
  the planner's optimism (promised H-step return minus the one the environment gave), from
  each round's diagnostics in ``summary.json`` (medians: the first rounds' NLL is in the tens);
- the first validation episode: the mean over tasks of its oracle fraction.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
from pathlib import Path

from ghp_pyro.claims import t_interval

BLOCKS = ((1, 8), (9, 16), (17, 24), (25, 30))
STUCK = 0.05


def planned_episodes(run: Path, max_fraction: float | None = None) -> dict[int, list[dict]]:
    """Round (from 1) -> that round's planned training episodes; with ``max_fraction``, an
    oracle fraction above it counts as none (its paired oracle taken as failed)."""
    out: dict[int, list[dict]] = {}
    for line in (run / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        if row["phase"] == "train" and row.get("round") is not None:
            fraction = row["oracle_fraction"]
            if max_fraction is not None and fraction is not None and fraction > max_fraction:
                row["oracle_fraction"] = None
            out.setdefault(row["round"] + 1, []).append(row)
    return out


def first_validation_episode(run: Path) -> float | None:
    path = run / "adapt" / "validation" / "metrics.jsonl"
    if not (path.parent / "summary.json").exists():  # none, or an adaptation not finished
        return None
    first: dict[str, dict] = {}
    for line in path.read_text().splitlines():
        row = json.loads(line)
        first.setdefault(row["task"], row)
    fractions = [r["oracle_fraction"] for r in first.values() if r["oracle_fraction"] is not None]
    return statistics.mean(fractions)


def mean_of(values: list[float]) -> float:
    return statistics.mean(values) if values else float("nan")


def describe(run: Path, max_fraction: float | None = None) -> dict:
    rounds = planned_episodes(run, max_fraction)
    per_round = {k: mean_of([r["oracle_fraction"] for r in v if r["oracle_fraction"] is not None])
                 for k, v in sorted(rounds.items())}
    diagnostics = {r["round"] + 1: r for r in json.loads((run / "summary.json").read_text())
                   .get("rounds", [])}
    blocks = {}
    for lo, hi in BLOCKS:
        if hi > max(per_round):
            continue
        episodes = [r["oracle_fraction"] for k in range(lo, hi + 1) for r in rounds[k]
                    if r["oracle_fraction"] is not None]
        moving = [f for f in episodes if f >= STUCK]
        blocks[f"{lo}-{hi}"] = {
            "mean": mean_of([per_round[k] for k in range(lo, hi + 1)]),
            "stuck": sum(f < STUCK for f in episodes) / len(episodes),
            "not_stuck": mean_of(moving),
            "reward_nll": statistics.median([diagnostics[k]["heldout_reward_nll"]
                                             for k in range(lo, hi + 1)]),
            "optimism": statistics.median([diagnostics[k]["optimism"]
                                           for k in range(lo, hi + 1)])}
    out = {"rounds": per_round, "blocks": blocks,
           "mean16": mean_of([per_round[k] for k in range(1, 17) if k in per_round]),
           "last3_of16": mean_of([per_round[k] for k in (14, 15, 16) if k in per_round]),
           "validation_first": first_validation_episode(run)}
    if max(per_round) >= 30:
        out["r11_16"] = mean_of([per_round[k] for k in range(11, 17)])
        out["r25_30"] = mean_of([per_round[k] for k in range(25, 31)])
    return out


def fmt(x: float | None, spec: str = ".3f") -> str:
    return "-" if x is None else format(x, spec)


def validation_by_variant(settings: Path, run: str) -> dict[str, float | None]:
    """Variant -> the first validation episode of ``run``'s copy adapted under it."""
    return {copy.name[len(run) + 1:]: first_validation_episode(copy)
            for copy in sorted(settings.glob(f"{run}_*"))}


def main(root: Path, settings: Path | None = None, max_fraction: float | None = None) -> None:
    fits = {}
    for run in sorted(root.iterdir()):
        match = re.fullmatch(r"s(\d+)_r(\d+)", run.name)
        if match and (run / "summary.json").exists():
            fits[int(match[1]), int(match[2])] = describe(run, max_fraction)
            if settings is not None:
                for variant, value in validation_by_variant(settings, run.name).items():
                    fits[int(match[1]), int(match[2])][f"validation_first_{variant}"] = value
    columns = sorted({k for f in fits.values() for k in f if k.startswith("validation_first_")})
    columns = columns if settings is not None else ["validation_first"]
    names = [c.removeprefix("validation_first").lstrip("_") for c in columns]
    print("| seed | rounds | oracle fraction by round | mean 1-16 | 14-16 | "
          + " | ".join(f"first validation ep. {n}".rstrip() for n in names) + " |")
    print("|---:|---:|---|---:|---:|" + "---:|" * len(columns))
    for (seed, n), f in sorted(fits.items()):
        curve = " ".join(f"{x:.2f}" for x in f["rounds"].values())
        print(f"| {seed} | {n} | {curve} | {fmt(f['mean16'])} | {fmt(f['last3_of16'])} | "
              + " | ".join(fmt(f.get(c)) for c in columns) + " |")
    print()
    print("| seed | rounds | block | mean | stuck | the others | reward NLL | optimism |")
    print("|---:|---:|---|---:|---:|---:|---:|---:|")
    for (seed, n), f in sorted(fits.items()):
        for name, b in f["blocks"].items():
            print(f"| {seed} | {n} | {name} | {b['mean']:.3f} | {b['stuck']:.2f} | "
                  f"{b['not_stuck']:.3f} | {b['reward_nll']:.2f} | {b['optimism']:+.2f} |")
    print()
    sixteen = {s: f for (s, n), f in fits.items() if n == 16}
    if len(sixteen) > 1:
        for key, label in (("mean16", "mean over rounds 1-16"),
                           ("last3_of16", "mean over rounds 14-16"),
                           *((c, f"first validation episode {n}".rstrip())
                             for c, n in zip(columns, names))):
            values = [f[key] for f in sixteen.values() if f.get(key) is not None]
            if len(values) > 1:
                mean, lo, hi = t_interval(values)
                print(f"16 rounds, {label}, seeds {sorted(sixteen)}: "
                      + ", ".join(f"{v:.3f}" for v in values)
                      + f" (mean {mean:.3f}, 95% t over seeds [{lo:.3f}, {hi:.3f}])")
    for (seed, n), f in sorted(fits.items()):
        if "r25_30" in f:
            drop = f["r25_30"] - f["r11_16"]
            print(f"seed {seed}, {n} rounds: rounds 11-16 {f['r11_16']:.3f}, rounds 25-30 "
                  f"{f['r25_30']:.3f} ({drop:+.3f}; the bar: at least -0.05)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, help="the fits, sSEED_rROUNDS")
    parser.add_argument("--settings", type=Path, default=None,
                        help="sweep.sh's copies of the fits, sSEED_rROUNDS_VARIANT")
    parser.add_argument("--max-fraction", type=float, default=None,
                        help="a sensitivity check, not the measure: a training episode's "
                             "oracle fraction above this counts as none, as if its paired "
                             "oracle had failed (one that swings up from few starts)")
    args = parser.parse_args()
    main(args.runs, args.settings, args.max_fraction)
