"""The crippled-leg ant's nets, side by side: fits of one seed that differ only in their reward
net (or, with ``--net dynamics``, their dynamics net), round by round, from their
``metrics.jsonl`` alone (a fit still running reads as far as it has gone):

    python docs/results/ant_walk/reward_net.py RUN_DIR... [--net reward|dynamics] [--plot PNG]

Prints one markdown table: per training round and run, the speed along the direction (m/s,
as ``scripts/reward_parts.py`` defines it: the round's ``forward`` parts over its steps), the
mean return, and two diagnostics of the model that planned the round, on its episodes before
any training saw them (``ghp_pyro.diagnostics``): the compared net's error (the reward's MSE,
or the state change's MSE averaged over the state's dimensions) and the planner's optimism
(the return its plans promised over the horizon minus what the env gave). ``--plot`` draws the
speed and that error per round, one line per run (named by its directory). Seconds.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ghp_pyro import palette
from ghp_pyro.diagnostics import planned_rounds, round_diagnostics


def read_rounds(run: Path) -> list[dict]:
    """Per planned round of ``run``: round (from 1), speed, return and the diagnostics."""
    lines = [json.loads(text) for text in (run / "metrics.jsonl").read_text().splitlines()
             if text.strip()]
    episodes = planned_rounds(lines)
    rows = []
    for diagnostics in round_diagnostics(lines):
        got = episodes[diagnostics["round"]]
        rows.append({**diagnostics, "round": diagnostics["round"] + 1,
                     "speed": sum(m["reward_parts"]["forward"] for m in got)
                     / sum(m["steps"] for m in got),
                     "return": sum(m["return"] for m in got) / len(got)})
        per_dimension = diagnostics.get("heldout_dynamics_mse")
        if per_dimension:
            rows[-1]["dynamics_mse"] = sum(per_dimension) / len(per_dimension)
    return rows


#: Per ``--net``: the diagnostic of the compared net, its name in the table and figure, and the
#: format of its cells.
NET_ERRORS = {
    "reward": ("heldout_reward_mse", "reward MSE", "{:.4f}"),
    "dynamics": ("dynamics_mse", "dynamics MSE", "{:.3f}"),
}


def table(runs: dict[str, list[dict]], net: str = "reward") -> list[str]:
    key, label, fmt = NET_ERRORS[net]
    names = list(runs)
    head = " | ".join(f"{n}: speed, return, {label}, optimism" for n in names)
    lines = [f"| round | {head} |", "|---:|" + "---|" * len(names)]
    for r in range(max(len(rows) for rows in runs.values())):
        cells = []
        for name in names:
            row = runs[name][r] if r < len(runs[name]) else None
            cells.append("" if row is None else
                         f"{row['speed']:+.3f}, {row['return']:.1f}, "
                         f"{fmt.format(row.get(key, float('nan')))}, "
                         f"{row.get('optimism', float('nan')):+.2f}")
        lines.append(f"| {r + 1} | " + " | ".join(cells) + " |")
    return lines


def plot(runs: dict[str, list[dict]], out: Path, net: str = "reward") -> None:
    key, label, _ = NET_ERRORS[net]
    fig, axes = palette.figure(1, 2, figsize=(10, 3.8))
    ax_speed, ax_mse = axes[0]
    for i, (name, rows) in enumerate(runs.items()):
        color = palette.SERIES[i % len(palette.SERIES)]
        rounds = [row["round"] for row in rows]
        ax_speed.plot(rounds, [row["speed"] for row in rows], "o-", color=color, label=name)
        ax_mse.plot(rounds, [row.get(key) for row in rows], "o-", color=color)
    ax_speed.axhline(0.25, color=palette.REFERENCE, ls="--", lw=1, label="walking (0.25 m/s)")
    ax_speed.set(xlabel="training round", ylabel="speed along the direction (m/s)")
    ax_mse.set(xlabel="training round", ylabel=f"{label} on unseen episodes", yscale="log")
    palette.legend(fig)
    fig.suptitle(f"crippled-leg-direction-ant: the {net} net, round by round")
    palette.save(fig, out)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="fit directories (metrics.jsonl)")
    p.add_argument("--net", choices=list(NET_ERRORS), default="reward",
                   help="the net the fits differ in: its error goes in the table and figure")
    p.add_argument("--plot", type=Path, help="where to write the figure (PNG)")
    args = p.parse_args(argv)
    missing = [str(r) for r in args.runs if not (r / "metrics.jsonl").is_file()]
    if missing:
        p.exit(2, f"reward_net.py: no metrics.jsonl in {', '.join(missing)}\n")
    runs = {run.name: read_rounds(run) for run in args.runs}
    print("\n".join(table(runs, args.net)))
    if args.plot:
        plot(runs, args.plot, args.net)


if __name__ == "__main__":
    main()
