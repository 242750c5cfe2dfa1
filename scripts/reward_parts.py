"""How much of an Ant study's returns is walking: each return split into the parts the env
reports (``reward_parts`` in every metrics line): velocity along the task's direction
(``forward``), control cost (``ctrl``) and healthy bonus (``survive``), mean over (seed, task)
pairs, per structure; then whether the ant walks, with seeds as the units.

    python scripts/reward_parts.py [ROOT] [--rounds N] [--plot] [--out PNG]

Prints two markdown tables and, with ``--plot``, writes ``ROOT/reward_parts.png`` (the return
and the speed along the direction per training round, each seed thin, their mean thick), or
``PNG`` with ``--out``. Reads only the committed per-run files (ROOT: a folder of evaluated
``*_seed*`` run directories, by default ``docs/results/ant_sweep`` from the working
directory); seconds. Exits with a one-line message where ROOT has no evaluated run (with
``--rounds``, no run with N complete rounds) or a run has no ``reward_parts``. ``main(argv)``
is the same command, for a caller in Python.

``--rounds N`` judges a budget of N rounds on longer fits, finished or still running: each
run's first N training rounds (a fit of N rounds plays exactly those), every run with N
complete rounds, evaluated or not, and no test episodes (they come after a fit's last round);
its figure is ``ROOT/reward_parts_rounds<N>.png``, so that it never overwrites the whole fits'.

*Speed* is the episodes' ``forward`` parts divided by their steps: the torso's mean velocity
along the task's direction in m/s, per step, so that an episode that ends in a fall after a few
steps counts for those steps only. The ant **walks** when the mean speed of a structure's last
:data:`LAST_ROUNDS` training rounds is at least :data:`WALKING_SPEED` with the lower end of its
95% t-interval over seeds above the random episodes' speed (what flailing gives). The *trend*
is each seed's least-squares slope of the round speeds over the second half of its rounds; where
the slope's interval is above 0, the rounds still needed to reach :data:`WALKING_SPEED` at that
rate are an extrapolation.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from ghp_pyro import palette
from ghp_pyro.claims import seed_of, t_interval
from ghp_pyro.files import load_yaml
from ghp_pyro.run_dir import RunDir, structure_of

PARTS = ("forward", "ctrl", "survive")
#: m/s along the direction: 2.5 m in a 200-step (10 s) episode, a few body lengths.
WALKING_SPEED = 0.25
LAST_ROUNDS = 3


def speed(episodes: list[dict]) -> float:
    """Mean velocity along the direction over the episodes' steps (m/s)."""
    return (sum(m["reward_parts"]["forward"] for m in episodes)
            / sum(m["steps"] for m in episodes))


def read_runs(root: Path, budget: int | None = None) -> list[tuple[str, int, RunDir]]:
    """(structure, seed, run) of each evaluated run under ``root`` or, with a ``budget``, of
    each run with that many complete training rounds; any other is named on stderr and
    skipped."""
    runs = []
    for run in sorted(p for p in root.glob("*_seed*") if p.is_dir()):
        rd = RunDir(run)
        if budget is None:
            if not (run / "evaluation.json").exists():
                print(f"skipped {run.name}: not evaluated yet", file=sys.stderr)
                continue
        elif (played := len(training_rounds(rd))) < budget:
            print(f"skipped {run.name}: {played} of the {budget} rounds played", file=sys.stderr)
            continue
        for m in rd.read_metrics():
            if "reward_parts" not in m:
                raise SystemExit(f"{run}: no reward_parts in its metrics (a run from before "
                                 "they were recorded)")
        runs.append((structure_of(rd), seed_of(rd), rd))
    if not runs:
        raise SystemExit(f"{root}: no evaluated runs (*_seed*/evaluation.json)" if budget is None
                         else f"{root}: no run with {budget} complete training rounds")
    return runs


def training_rounds(rd: RunDir, budget: int | None = None) -> list[list[dict]]:
    """The planned training episodes, grouped into complete rounds (one episode per task
    each), the first ``budget`` of them if given."""
    metrics = rd.read_metrics()
    train = [m for m in metrics if m["phase"] == "train"]
    # Every training task has played its random episodes before round 1.
    tasks = len({m["task"] for m in metrics if m["phase"] in ("random", "train")})
    rounds = [train[i:i + tasks] for i in range(0, len(train), tasks)]
    if rounds and len(rounds[-1]) < tasks:  # a round still being played
        rounds.pop()
    return rounds[:budget]


def first_test_episodes(rd: RunDir, split: str) -> list[dict]:
    """Each task's first test episode of ``split`` (none where the run has no such split)."""
    path = rd.path / "adapt" / f"eval_{split}" / "metrics.jsonl"
    first: dict[str, dict] = {}
    for m in rd.read_metrics(path) if path.exists() else []:
        first.setdefault(m["task"], m)
    return list(first.values())


def parts_table(runs, budget: int | None = None) -> list[str]:
    """The markdown lines of the first table: each return split into its parts, per round
    (the first ``budget`` rounds and no test episodes, with a budget)."""
    # (structure, row label) -> part -> values over (seed, task) pairs
    values: dict[tuple[str, str], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for structure, _, rd in runs:
        rows = [(f"training round {i + 1}", m)
                for i, episodes in enumerate(training_rounds(rd, budget)) for m in episodes]
        rows += [(f"{split}, first episode", m) for split in splits_shown(budget)
                 for m in first_test_episodes(rd, split)]
        for label, m in rows:
            for part in PARTS:
                values[(structure, label)][part].append(m["reward_parts"][part])
            values[(structure, label)]["return"].append(m["return"])
    structures = sorted({s for s, _, _ in runs})
    labels = list(dict.fromkeys(label for _, label in values))
    lines = ["| | " + " | ".join(structures) + " |", "|---|" + "---|" * len(structures)]
    for label in labels:
        cells = []
        for s in structures:
            mean = {k: float(np.mean(x)) for k, x in values[(s, label)].items()}
            cells.append(f"{mean['return']:.1f} = {mean['forward']:+.1f} {mean['ctrl']:+.1f} "
                         f"{mean['survive']:+.1f}" if mean else "")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("\nEach cell: return = forward (velocity along the direction) + ctrl (control "
                 "cost) + survive (healthy bonus), summed over an episode; means over "
                 "(seed, task) pairs.")
    return lines


def splits_shown(budget: int | None) -> tuple[str, ...]:
    """The test splits a report shows: none at a budget shorter than the fits' own."""
    return ("weak", "holdout") if budget is None else ()


def seed_speeds(runs, budget: int | None = None) -> dict[str, dict[int, np.ndarray]]:
    """structure -> seed -> the speed of each training round (over its tasks' steps)."""
    out: dict[str, dict[int, np.ndarray]] = defaultdict(dict)
    for structure, seed, rd in runs:
        out[structure][seed] = np.array([speed(r) for r in training_rounds(rd, budget)])
    return out


def _slope(y: np.ndarray) -> float:
    half = y[len(y) // 2:]
    return float(np.polyfit(np.arange(len(half)), half, 1)[0]) if len(half) > 1 else math.nan


def _seed_interval(values: list[float]) -> tuple[float, float, float]:
    """Mean and 95% t-interval over seeds; one seed has no interval (-inf, inf)."""
    return t_interval(values) if len(values) > 1 else (values[0], -math.inf, math.inf)


def _interval(values: list[float]) -> str:
    mean, lo, hi = _seed_interval(values)
    return f"{mean:+.3f} [{lo:+.3f}, {hi:+.3f}]" if len(values) > 1 else f"{mean:+.3f}"


def random_speed(runs) -> float:
    """The mean speed of the runs' random episodes: what flailing gives."""
    return speed([m for _, _, rd in runs for m in rd.read_metrics() if m["phase"] == "random"])


def walking_table(runs, budget: int | None = None) -> list[str]:
    """The markdown lines of the second table: speeds, trend and verdict per structure."""
    flailing = random_speed(runs)
    # A family with a weak split (crippled-leg-direction-ant) gets a column for it too.
    splits = [split for split in splits_shown(budget)
              if any(first_test_episodes(rd, split) for _, _, rd in runs)]
    lines = [f"| structure | seeds | rounds | speed, last {LAST_ROUNDS} rounds (m/s) | "
             "slope, 2nd half (m/s per round) | "
             + "".join(f"{split} speed, first episode | " for split in splits)
             + f"walks? | rounds to {WALKING_SPEED} m/s at the slope |",
             "|---|---:|---:|---|---|" + "---|" * len(splits) + "---|---|"]
    for structure, by_seed in sorted(seed_speeds(runs, budget).items()):
        levels = [float(np.mean(y[-LAST_ROUNDS:])) for y in by_seed.values()]
        slopes = [_slope(y) for y in by_seed.values()]
        tests = []
        for split in splits:
            firsts = [first_test_episodes(rd, split) for s, _, rd in runs if s == structure]
            tests.append(_interval([speed(f) for f in firsts]) if all(firsts) else "-")
        level, level_lo, _ = _seed_interval(levels)
        walks = level >= WALKING_SPEED and level_lo > flailing
        slope, slope_lo, _ = _seed_interval(slopes)
        if walks:
            needed = "walks"
        elif level >= WALKING_SPEED:  # fast enough on average; too few or too unlike seeds
            needed = ("at the line on average; the interval over seeds reaches below the "
                      "random speed")
        elif slope_lo > 0:
            needed = f"{(WALKING_SPEED - level) / slope:.0f} more (extrapolated)"
        else:
            needed = "no rising trend to extrapolate"
        rounds = sorted({len(y) for y in by_seed.values()})
        lines.append(f"| {structure} | {len(by_seed)} | {'/'.join(map(str, rounds))} | "
                     f"{_interval(levels)} | {_interval(slopes)} | "
                     + "".join(f"{cell} | " for cell in tests)
                     + f"{'yes' if walks else 'no'} | {needed} |")
    lines.append(f"\nSpeed = forward parts / steps (mean torso velocity along the direction); "
                 f"intervals are 95% t over seeds. The random episodes' speed is "
                 f"{flailing:+.3f} m/s. Walks = last-rounds speed >= {WALKING_SPEED} m/s "
                 "with its interval's lower end above the random speed.")
    return lines


def plot(runs, path: Path, budget: int | None = None) -> Path:
    """The return and the speed along the direction per training round: each seed thin, their
    mean thick, a structure's colour its own in every figure (:mod:`ghp_pyro.palette`)."""
    returns: dict[str, dict[int, np.ndarray]] = defaultdict(dict)
    for structure, seed, rd in runs:
        returns[structure][seed] = np.array([np.mean([m["return"] for m in r])
                                             for r in training_rounds(rd, budget)])
    speeds = seed_speeds(runs, budget)
    fig, axes = palette.figure(1, 2, figsize=(12, 4.4))
    for structure in palette.method_order(speeds):
        colour = palette.method_colour(structure)
        for ax, series in ((axes[0, 0], returns[structure]), (axes[0, 1], speeds[structure])):
            for y in series.values():
                ax.plot(np.arange(1, len(y) + 1), y, color=colour, alpha=0.3, lw=0.8)
            length = min(len(y) for y in series.values())
            mean = np.mean([y[:length] for y in series.values()], axis=0)
            ax.plot(np.arange(1, length + 1), mean, color=colour, lw=2,
                    label=f"{palette.label(structure)} ({len(series)} "
                          f"seed{'s' if len(series) > 1 else ''})")
    speed_ax = axes[0, 1]
    speed_ax.axhline(WALKING_SPEED, color=palette.REFERENCE, ls="--", lw=1,
                     label=f"walking, {WALKING_SPEED} m/s")
    speed_ax.axhline(random_speed(runs), color=palette.RANDOM, ls=":", lw=1.5,
                     label="random episodes")
    speed_ax.axhline(0, color=palette.REFERENCE, lw=0.5)
    axes[0, 0].set(xlabel="training round", ylabel="return per episode (mean over tasks)",
                   title="return")
    speed_ax.set(xlabel="training round", ylabel="speed along the direction (m/s)",
                 title="forward progress (forward part / steps)")
    for ax in axes[0]:
        ax.grid(alpha=0.3)
    palette.legend(fig)
    configs = [load_yaml(rd.config.read_text()) for _, _, rd in runs]
    about = palette.describe(", ".join(sorted({c.get("env", "?") for c in configs})),
                             [c.get("preset") for c in configs], [seed for _, seed, _ in runs])
    if budget is not None:
        about += f", their first {budget} rounds"
    fig.suptitle(f"Reward parts per training round: {about}\n(each seed thin, the mean over "
                 "seeds thick)", fontsize=10)
    return palette.save(fig, path, dpi=110)


def _positive(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a count of rounds, at least 1, not {text!r}")
    return int(text)


def main(argv: list[str] | None = None) -> None:
    """The command line: ``argv`` as after ``python scripts/reward_parts.py`` (default: the
    process's arguments)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", nargs="?", type=Path, default=Path("docs/results/ant_sweep"),
                        metavar="ROOT", help="a folder of evaluated *_seed* run directories "
                        "(default: docs/results/ant_sweep)")
    parser.add_argument("--rounds", type=_positive, metavar="N",
                        help="judge a budget of N rounds: each run's first N training rounds, "
                        "every run with N complete rounds, finished or not, no test episodes")
    parser.add_argument("--plot", action="store_true", help="also write ROOT/reward_parts.png")
    parser.add_argument("--out", type=Path, metavar="PNG",
                        help="where --plot writes (default: ROOT/reward_parts.png, "
                        "ROOT/reward_parts_rounds<N>.png with --rounds)")
    args = parser.parse_args(argv)
    runs = read_runs(args.root, args.rounds)
    print("\n".join(parts_table(runs, args.rounds)) + "\n")
    print("\n".join(walking_table(runs, args.rounds)))
    if args.plot:
        name = ("reward_parts.png" if args.rounds is None
                else f"reward_parts_rounds{args.rounds}.png")
        path = plot(runs, args.out or args.root / name, args.rounds)
        print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
