"""Tables of the switch study (issue #26) from the adaptation directories of the seed runs.

    python docs/results/switching/table.py [--split holdout|weak] RUN_DIR [RUN_DIR ...]

Per switch (goal or pole length, second episode, step 50) and handling (continue, factor):
steps to recover after the switch (an episode that never recovers counts its remaining
steps: a lower bound), the return after the switch, detections (after the switch, false),
and how far each latent's posterior mean moved from the round before the switch to the end
of the episode, and the return after the switch as a fraction of the oracle's on the same
switched schedule (the oracle is told of the change at the switch: ``oracle_episodes``; runs
adapted before it existed get it here, from the run's config, through the machine's oracle
cache). Means over (seed, task) episodes; the paired difference factor - continue is given per
seed (mean over the seed's episodes) and over seeds.
"""

import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from ghp_pyro.config import resolve
from ghp_pyro.envs.families import get_family
from ghp_pyro.oracle import oracle_episodes
from ghp_pyro.switching import parse_switch

SWITCHES = {"goal": ("goal_x", "z_goal_x"), "pole": ("pole_length", "z_pole_length")}


def episodes(run: Path, switched: bool = True):
    """(split, switch kind, handling, line) of the episodes with a switch (or all of them)."""
    for d in sorted((run / "adapt").glob("*_switch-*")):
        if not (d / "summary.json").exists():
            continue  # unfinished
        split, rest = d.name.split("_switch-", 1)
        mode = rest.rsplit("_", 1)[1]
        kind = "goal" if "goal_x" in rest else "pole"
        for line in (d / "metrics.jsonl").read_text().splitlines():
            m = json.loads(line)
            if m.get("switch") or not switched:
                yield split, kind, mode, m


def moved(m: dict, every: int = 10) -> dict[str, float]:
    """Per site: distance of the posterior mean from the round before the switch to the last."""
    step = int(m["switch"].split("@")[-1].split(":")[0])
    trace = m["posterior_trace"]
    before = trace[step // every - 1]
    return {s: float(np.linalg.norm(np.subtract(trace[-1][s], before[s]))) for s in before}


def oracle_after_switch(run: Path, lines: list[dict]) -> None:
    """Fill in ``oracle_fraction_after_switch`` where an older adaptation did not record it."""
    todo = [m for m in lines if "oracle_fraction_after_switch" not in m]
    if not todo:
        return
    cfg = resolve(config_file=run / "config.yaml")
    family = get_family(cfg.env)
    for text in sorted({m["switch"] for m in todo}):
        mine = [m for m in todo if m["switch"] == text]
        tasks = [family.parse_task(m["task"]) for m in mine]
        switch = parse_switch(text, family, cfg.loop.episode_steps)
        found = oracle_episodes(cfg, family, family.make_env(tasks[0]), tasks, "test", None, switch)
        for m, o in zip(mine, found, strict=True):
            m["oracle_fraction_after_switch"] = m["return_after_switch"] / o["return_after_switch"]


def main(runs: list[str], split_wanted: str | None = None) -> None:
    rows = defaultdict(list)  # (kind, mode) -> [(seed, split, m)]
    false_alarms = defaultdict(lambda: [0, 0])  # (kind, mode) -> [false detections, episodes]
    for run in map(Path, runs):
        seed = json.loads((run / "summary.json").read_text())["seed"]
        mine = [(split, kind, mode, m) for split, kind, mode, m in episodes(run)
                if split_wanted in (None, split)]
        oracle_after_switch(run, [m for *_, m in mine])
        for split, kind, mode, m in mine:
            rows[kind, mode].append((seed, split, m))
        for split, kind, mode, m in episodes(run, switched=False):
            if split_wanted not in (None, split):
                continue
            count = false_alarms[kind, mode]
            count[0] += sum(not d.get("after_switch", False) for d in m["detections"])
            count[1] += 1
    print("| switch | handling | episodes | recovery steps | recovered | return after | "
          "oracle fraction after | detections after | false, per episode (all episodes) | "
          "moved: goal, pole, motor |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---|")
    per_seed = defaultdict(dict)
    for (kind, mode), items in sorted(rows.items()):
        def remaining(m):
            step = int(m["switch"].split("@")[-1].split(":")[0])
            return m["recovery_steps"] if m["recovery_steps"] is not None else m["steps"] - step

        rec = [remaining(m) for _, _, m in items]
        after = [m["return_after_switch"] for _, _, m in items]
        true = sum(d["after_switch"] for _, _, m in items for d in m["detections"])
        false, seen = false_alarms[kind, mode]
        mv = defaultdict(list)
        for _, _, m in items:
            for s, v in moved(m).items():
                mv[s].append(v)
        fraction_after = np.mean([m["oracle_fraction_after_switch"] for _, _, m in items])
        print(f"| {kind} | {mode} | {len(items)} | {np.mean(rec):.1f} | "
              f"{sum(m['recovery_steps'] is not None for _, _, m in items)} | "
              f"{np.mean(after):.2f} | {fraction_after:.3f} | {true} | {false / seen:.2f} | "
              f"{np.mean(mv['z_goal_x']):.2f}, {np.mean(mv['z_pole_length']):.2f}, "
              f"{np.mean(mv['z_action_scale']):.2f} |")
        by_seed = defaultdict(list)
        for seed, _, m in items:
            by_seed[seed].append((remaining(m), m["oracle_fraction_after_switch"]))
        for seed, v in by_seed.items():
            per_seed[kind, seed][mode] = np.mean(v, axis=0)
    print()
    print("| switch | seed | recovery steps: continue | factor | factor - continue | "
          "oracle fraction after: continue | factor | factor - continue |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    diffs = defaultdict(list)
    for (kind, seed), v in sorted(per_seed.items()):
        if {"continue", "factor"} <= set(v):
            d = v["factor"] - v["continue"]
            diffs[kind].append(d)
            print(f"| {kind} | {seed} | {v['continue'][0]:.1f} | {v['factor'][0]:.1f} | "
                  f"{d[0]:+.1f} | {v['continue'][1]:.3f} | {v['factor'][1]:.3f} | {d[1]:+.3f} |")
    report_intervals("factor - continue", diffs)
    for other in ("reset",):  # where those runs exist: every latent back to the prior
        more = defaultdict(list)
        for (kind, _), v in sorted(per_seed.items()):
            if {"continue", other} <= set(v):
                more[kind].append(v[other] - v["continue"])
        if more:
            report_intervals(f"{other} - continue", more)
            means = {(k, m): float(np.mean([per_seed[k2, s][m][0] for k2, s in per_seed
                                            if k2 == k and m in per_seed[k2, s]]))
                     for k in more for m in ("continue", "factor", other)}
            print("\nmean recovery steps over seeds: " + "; ".join(
                f"{k}: continue {means[k, 'continue']:.1f}, factor {means[k, 'factor']:.1f}, "
                f"{other} {means[k, other]:.1f}" for k in more))


def report_intervals(label: str, diffs: dict) -> None:
    """The mean per-seed paired difference and its 95% t-interval over seeds, per switch."""
    t975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365}
    for kind, d in diffs.items():
        d = np.array(d)
        n = len(d)
        for col, what, fmt in ((0, "recovery steps", "+.2f"), (1, "oracle fraction after", "+.3f")):
            if n < 2:
                print(f"\n{kind}: {label}, one seed: {d[0, col]:{fmt}} ({what})")
                continue
            mean, sd = float(d[:, col].mean()), float(d[:, col].std(ddof=1))
            half = t975[n - 1] * sd / math.sqrt(n)
            print(f"\n{kind}: {label} over {n} seeds, {what}: mean {mean:{fmt}}, "
                  f"sd {sd:.3f}, 95% t-interval [{mean - half:{fmt}}, {mean + half:{fmt}}]")

if __name__ == "__main__":
    args = sys.argv[1:]
    if args[:1] == ["--split"]:
        main(args[2:], args[1])
    else:
        main(args)
