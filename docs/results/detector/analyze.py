"""The ``cusum`` change detector: its threshold, false alarms and goal switches on cartpole.

    python docs/results/detector/analyze.py RUNS --calibration 300 301 --evaluation 0 302 1 2 3
    python docs/results/detector/analyze.py RUNS --calibration 300 301 --threshold-only

``RUNS/seed<N>`` are structured fits at the ``cpu`` preset (``run.sh`` makes them and every
adaptation read here, each found by the schedule its ``summary.json`` records). The rule,
fixed before the runs:

- **Calibration** (the training tasks of the ``--calibration`` seeds, fresh test latents,
  alarms off, so that every look's sum is recorded): 3 episodes without a change, and 2 with
  the goal moved to x = 0 at step 50 of the second. The detector looks from the second
  episode (:data:`FROM_EPISODE`: in the first, the posterior is still leaving the prior and
  every window is evidence against it, hundreds of nats a look). For each drift of
  :data:`DRIFTS` and threshold of :data:`GRID` the CUSUM with resets is recomputed exactly
  from the recorded sums (:func:`simulate`); the pair chosen is, among those alarming in at
  most 5% of the episodes without a change (half the rate the detector must meet, for the
  margin new tasks and seeds need), the one detecting most switches within 20 steps with
  the goal suspected.
- **False alarms** (the validation tasks of the ``--evaluation`` seeds, 5 episodes each,
  nothing changed, ``--on-change factor`` with the chosen drift and threshold, or those of
  ``--threshold`` and ``--drift``): the fraction of episodes
  with at least one alarm, its 95% Wilson interval over episodes, and the per-seed rates (the
  ``nll`` detector at its default beside it, where it was run).
- **Goal switches** (the weak and holdout splits of the ``--evaluation`` seeds, the goal
  switched at step 50 of the second episode, ``--on-change factor``): per detector, the
  switched episodes in which the first alarm after the switch comes within 20 steps, and in
  which it suspects the goal; steps to recover (an episode that never recovers counts its
  remaining steps) and the return after the switch as a fraction of the oracle's on the same
  switched schedule, as means over seeds with 95% t-intervals over seeds, and ``cusum - nll``
  paired per seed.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from ghp_pyro.claims import t_interval
from ghp_pyro.envs.families import get_family
from ghp_pyro.switching import (
    DEFAULT_FROM_EPISODE,
    DEFAULT_THRESHOLDS,
    suspects,
)

GRID = (5, 10, 20, 30, 50, 75, 100, 150, 200, 300, 500, 750, 1000, 2000, 5000)
SHOWN = (20, 50, 100, 200, 500, 1000)  # the thresholds the table shows
SHOWN_DRIFTS = (0, 5, 20, 50)
DRIFTS = (0, 1, 2, 5, 10, 20, 50)
FROM_EPISODE = 2
CALIBRATION_RATE = 0.05
WITHIN = 20  # steps from the switch to the alarm
SWITCHED_FACTOR = "goal_x"
FAMILY = get_family("cartpole-swingup")


def lines(directory: Path) -> list[dict]:
    """An adaptation directory's episodes (only a finished one's: it has a summary.json)."""
    if not (directory / "summary.json").exists():
        raise SystemExit(f"{directory}: no summary.json (an adaptation not finished)")
    return [json.loads(t) for t in (directory / "metrics.jsonl").read_text().splitlines()]


def looks_of(task_lines: list[dict]) -> list[list[tuple[int, int, dict]]]:
    """Per episode of one task (alarms off, no drift), each look's (step, transitions scored,
    factor -> log Bayes factor, or ``None`` where the sum was clipped at 0): a sum above 0 is
    the last one plus the look's factor; a look scores the transitions since the last look,
    and a first look also what the episode before left after its last (at any
    ``adapt.every``)."""
    out, last, left = [], None, 0
    for m in sorted(task_lines, key=lambda m: m["episode"]):
        episode, seen = [], 0
        for look in m["change_scores"]:
            sums = {k: v for k, v in look.items() if k != "step"}
            last = last or dict.fromkeys(sums, 0.0)
            factors = {k: sums[k] - last[k] if sums[k] > 0 else None for k in sums}
            episode.append((look["step"], look["step"] - seen + (left if not episode else 0),
                            factors))
            last, seen = sums, look["step"]
        left = m["steps"] - seen + (left if not episode else 0)
        out.append(episode)
    return out


def simulate(episodes: list[list[tuple[int, int, dict]]], drift: float, threshold: float,
             from_episode: int) -> list[list[tuple[int, str]]]:
    """The alarms (step, suspect) of each episode of the CUSUM with ``drift`` and
    ``threshold`` looking from ``from_episode`` (from 1), its sums back at 0 after an alarm:
    exact from the looks of :func:`looks_of` (a sum that was clipped is clipped here too:
    this sum is never above that one)."""
    sums, out = None, []
    for e, episode in enumerate(episodes, start=1):
        alarms = []
        for step, n, factors in episode:
            if e < from_episode:
                continue
            sums = sums or dict.fromkeys(factors, 0.0)
            for k, f in factors.items():
                sums[k] = 0.0 if f is None else max(0.0, sums[k] + f - drift * n)
            suspect = max(sums, key=sums.get)
            if sums[suspect] > threshold:
                alarms.append((step, suspect))
                sums = dict.fromkeys(sums, 0.0)
        out.append(alarms)
    return out


def per_task(directory: Path) -> list[list[dict]]:
    by_task = defaultdict(list)
    for m in lines(directory):
        by_task[m["task"]].append(m)
    return list(by_task.values())


def wilson(hits: int, n: int) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion."""
    z = 1.959964
    p = hits / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def adaptation(run: Path, split: str, **schedule) -> Path | None:
    """The finished adaptation of ``run`` on ``split`` whose summary records this schedule
    (``switches``, ``on_change``, ``detector``, ``threshold``, ...; a setting a summary does
    not record, from before the option existed, matches any value)."""
    for summary in sorted((run / "adapt").glob("*/summary.json")):
        s = json.loads(summary.read_text())
        recorded = s.get("schedule")  # none: a plain adaptation
        if s["split"] == split and recorded and all(recorded.get(k) in (None, v)
                                                    for k, v in schedule.items()):
            return summary.parent
    return None


def alarms_off(run: Path, switches: list[str], on_change: str) -> Path:
    """The calibration's adaptation on the training tasks with alarms off (threshold 1e9,
    looking from the first episode)."""
    found = adaptation(run, "train", switches=switches, on_change=on_change,
                       detector="cusum", threshold=1e9, from_episode=1)
    if found is None:
        raise SystemExit(f"{run}: no training-task adaptation with switches {switches}, "
                         f"--on-change {on_change} and alarms off (see run.sh)")
    return found


def calibrate(runs: Path, seeds: list[int]) -> tuple[tuple[float, float], list[str]]:
    """The drift and threshold: among the pairs of the grids whose alarms come in at most
    :data:`CALIBRATION_RATE` of the episodes without a change (from the second on), the one
    that detects most goal switches within 20 steps with the goal suspected (ties: the smaller
    drift, then the smaller threshold)."""
    null = [looks_of(t) for s in seeds for t in per_task(
        alarms_off(runs / f"seed{s}", [], "factor"))]
    switched = [(looks_of(t), t) for s in seeds for t in per_task(alarms_off(
        runs / f"seed{s}", ["2@50:goal_x=0.0"], "continue"))
                if t[-1]["switch"]]  # not those whose goal already was 0
    rows, best = [], None
    for drift in DRIFTS:
        for threshold in GRID:
            alarmed = [bool(a) for task in null
                       for a in simulate(task, drift, threshold, FROM_EPISODE)[FROM_EPISODE - 1:]]
            hits = 0
            for episodes, _ in switched:
                late = [a for a in simulate(episodes, drift, threshold, FROM_EPISODE)[-1]
                        if a[0] > 50]
                hits += bool(late) and late[0][0] <= 50 + WITHIN and late[0][1] == SWITCHED_FACTOR
            rate, power = float(np.mean(alarmed)), hits / max(1, len(switched))
            rows.append((drift, threshold, rate, power, len(alarmed)))
            if rate <= CALIBRATION_RATE and (best is None or power > best[3]):
                best = rows[-1]
    out = [f"Calibration on the training tasks of seeds {', '.join(map(str, seeds))}: "
           f"{rows[0][4]} episodes without a change (episodes {FROM_EPISODE}-3 of each task; the "
           f"detector looks from episode {FROM_EPISODE}), and {len(switched)} episodes whose goal "
           "moves to x = 0 at step 50 of the second episode; alarms off in the runs, the CUSUM "
           "recomputed exactly for each drift and threshold.", "",
           "| drift (nats per transition) | threshold (nats) | episodes without a change "
           "that alarm | goal switches detected within 20 steps, goal suspected |",
           "|---:|---:|---:|---:|"]
    out += [f"| {d:g} | {h:g} | {r:.3f} | {pw:.2f} |" for d, h, r, pw, _ in rows
            if (d in SHOWN_DRIFTS and h in SHOWN) or (d, h) == best[:2]]
    first = [max((v for look in m["change_scores"] for k, v in look.items() if k != "step"),
                 default=0.0) for s in seeds
             for m in lines(alarms_off(runs / f"seed{s}", [], "factor"))
             if m["episode"] == 0]
    out += ["", f"The first episodes, which the detector does not look at: an episode's largest "
            f"CUSUM (no drift) has median {np.median(first):.0f} nats and ranges from "
            f"{min(first):.0f} to {max(first):.0f}; {np.mean(np.array(first) > best[1]):.0%} "
            f"of them pass the chosen threshold."]
    out += ["", f"**Chosen: drift {best[0]:g} nats per transition, threshold {best[1]:g} nats** "
            f"(at most {CALIBRATION_RATE:.0%} of the episodes without a change alarm; of those "
            "pairs, the one that detects most switches)."]
    return best[:2], out


def false_alarms(dirs: dict[str, dict[int, Path]]) -> list[str]:
    """Per detector (``dirs``: detector -> seed -> its validation adaptation), the episodes it
    looked at (``cusum``: from its first episode on) and those with an alarm, pooled and per
    seed."""
    out = ["| detector | episodes looked at | with an alarm | fraction [95% Wilson, episodes] | "
           "per seed |", "|---|---:|---:|---|---|"]
    for name, by_seed in dirs.items():
        per_seed = {}
        for s, directory in by_seed.items():
            first = DEFAULT_FROM_EPISODE if name == "cusum" else 1
            episodes = [m for m in lines(directory) if m["episode"] + 1 >= first]
            per_seed[s] = (sum(bool(m["detections"]) for m in episodes), len(episodes))
        hits = sum(h for h, _ in per_seed.values())
        n = sum(k for _, k in per_seed.values())
        lo, hi = wilson(hits, n)
        seeds_mean = t_interval([h / k for h, k in per_seed.values()])
        out.append(f"| {name} | {n} | {hits} | {hits / n:.3f} [{lo:.3f}, {hi:.3f}] | "
                   + ", ".join(f"{h}/{k}" for h, k in per_seed.values())
                   + f"; mean {seeds_mean[0]:.3f} [{seeds_mean[1]:.3f}, {seeds_mean[2]:.3f}] "
                   "(95% t, seeds) |")
    return out


def first_alarm(line: dict, step: int) -> dict | None:
    after = [d for d in line["detections"] if d["step"] > step]
    return after[0] if after else None


def suspected(detection: dict) -> list[str]:
    if "factor" in detection:
        return [detection["factor"]]
    return suspects(FAMILY, set(detection["nets"]))


def remaining(line: dict, step: int) -> int:
    return line["recovery_steps"] if line["recovery_steps"] is not None else line["steps"] - step


def switches(dirs: dict[str, dict[int, list[Path]]]) -> list[str]:
    """One split's goal switches under each detector (``dirs``: detector -> seed -> its
    adaptations, one per switch)."""
    out = ["| detector | switched episodes | alarm within 20 steps | goal suspected | "
           "alarms before the switch (episodes) | recovery steps [95% t, seeds] | "
           "oracle fraction after the switch [95% t, seeds] |",
           "|---|---:|---:|---:|---:|---|---|"]
    per_seed = defaultdict(dict)
    for name, by_seed_dirs in dirs.items():
        switched, within, right, early = 0, 0, 0, 0
        by_seed = defaultdict(list)
        for s, directories in by_seed_dirs.items():
            for directory in directories:
                for m in lines(directory):
                    if not m["switch"]:
                        continue  # the first episode, or a switch to the task's own goal
                    step = int(m["switch"].split("@")[-1].split(":")[0])
                    switched += 1
                    early += any(d["step"] <= step for d in m["detections"])
                    alarm = first_alarm(m, step)
                    if alarm is not None and alarm["step"] - step <= WITHIN:
                        within += 1
                        right += suspected(alarm) == [SWITCHED_FACTOR]
                    by_seed[s].append((remaining(m, step), m["oracle_fraction_after_switch"]))
        means = {s: np.mean(v, axis=0) for s, v in by_seed.items()}
        for s, v in means.items():
            per_seed[s][name] = v
        rec = t_interval([v[0] for v in means.values()])
        frac = t_interval([v[1] for v in means.values()])
        out.append(f"| {name} | {switched} | {within / switched:.2f} | {right / switched:.2f} | "
                   f"{early} | {rec[0]:.1f} [{rec[1]:.1f}, {rec[2]:.1f}] | "
                   f"{frac[0]:.3f} [{frac[1]:.3f}, {frac[2]:.3f}] |")
    paired = [v["cusum"] - v["nll"] for v in per_seed.values() if {"cusum", "nll"} <= set(v)]
    if paired:
        rec = t_interval([d[0] for d in paired])
        frac = t_interval([d[1] for d in paired])
        out.append("")
        out.append(f"cusum - nll, paired over {len(paired)} seeds: recovery steps "
                   f"{rec[0]:+.1f} [{rec[1]:+.1f}, {rec[2]:+.1f}], oracle fraction after the "
                   f"switch {frac[0]:+.3f} [{frac[1]:+.3f}, {frac[2]:+.3f}] (95% t).")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path)
    parser.add_argument("--calibration", type=int, nargs="+", required=True)
    parser.add_argument("--evaluation", type=int, nargs="+", default=[])
    parser.add_argument("--threshold", type=float, default=None,
                        help="evaluate the cusum at this threshold (nats) instead of the "
                             "calibrated one")
    parser.add_argument("--drift", type=float, default=0.0,
                        help="with --threshold: the cusum's drift (nats per transition)")
    parser.add_argument("--threshold-only", action="store_true",
                        help="print the calibrated threshold alone (for run.sh)")
    args = parser.parse_args()
    (drift, threshold), text = calibrate(args.runs, args.calibration)
    fits = {s: json.loads((args.runs / f"seed{s}" / "summary.json").read_text())
            for s in args.calibration + args.evaluation}
    text = ["The fits (structured, `cpu` preset): the training tasks' mean oracle fraction in "
            "the last round, per seed: " + ", ".join(
                f"{s}: {f['train']['oracle_fraction']:.3f}" for s, f in fits.items())
            + f" (commits {', '.join(sorted({f['commit'][:7] for f in fits.values()}))}).",
            ""] + text
    main_job = args.runs / "seed0" / "adapt" / "holdout" / "summary.json"
    if 0 in fits and main_job.exists():  # seed 0, `adapt --task holdout`: the main job
        s = json.loads(main_job.read_text())
        text[2:2] = [f"The main job (seed 0, then `adapt --task holdout`): last round "
                     f"{fits[0]['train']['oracle_fraction']:.3f} of the oracle (return "
                     f"{fits[0]['train']['return']}); holdout return {s['return']}, first "
                     f"episode {s['first_episode_return']}, oracle fraction "
                     f"{s['oracle_fraction']:.3f}.", ""]
    if args.threshold_only:
        print(f"{drift:g} {threshold:g}")
        return
    if args.threshold is not None:
        drift, threshold = args.drift, args.threshold

    def evaluated(s: int, split: str, detector: str, switch: str | None = None) -> Path | None:
        """Seed ``s``'s evaluation run: cusum at the chosen drift and threshold, nll at its
        default, with ``--on-change factor``."""
        settings = ({"threshold": threshold, "drift": drift, "from_episode": FROM_EPISODE}
                    if detector == "cusum" else {"threshold": DEFAULT_THRESHOLDS["nll"]})
        return adaptation(args.runs / f"seed{s}", split, switches=[switch] if switch else [],
                          on_change="factor", detector=detector, **settings)

    validated = [s for s in args.evaluation if evaluated(s, "validation", "cusum")]
    if validated:
        text += ["", f"False alarms on the validation tasks (seeds "
                 f"{', '.join(map(str, validated))}, 5 episodes per task, nothing changed):", ""]
        text += false_alarms({  # nll where it was run for those seeds
            d: {s: evaluated(s, "validation", d) for s in validated} for d in ("cusum", "nll")
            if d == "cusum" or all(evaluated(s, "validation", d) for s in validated)})
    goals = {"weak": ("0.0", "-1.0"), "holdout": ("-1.0",)}
    for split, values in goals.items():
        def done(s: int, v: str, detector: str, split: str = split) -> bool:
            return evaluated(s, split, detector, f"2@50:goal_x={v}") is not None

        values = tuple(v for v in values if any(done(s, v, "cusum") for s in args.evaluation))
        seeds = {d: [s for s in args.evaluation if all(done(s, v, d) for v in values)]
                 for d in ("cusum", "nll")}
        if not values or not seeds["cusum"]:
            continue
        text += ["", f"Goal switches on the {split} split (step 50 of the second episode, to "
                 f"goal_x {' and '.join(values)}; seeds {', '.join(map(str, seeds['cusum']))}"
                 + ("" if seeds["nll"] == seeds["cusum"] else
                    f", nll on {', '.join(map(str, seeds['nll'])) or 'none'}") + "):", ""]
        text += switches({d: {s: [evaluated(s, split, d, f"2@50:goal_x={v}") for v in values]
                              for s in seeds[d]} for d in ("cusum", "nll") if seeds[d]})
    print("\n".join(text))


if __name__ == "__main__":
    main()
