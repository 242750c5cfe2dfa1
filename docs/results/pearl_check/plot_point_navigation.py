"""Plot the point-navigation check's curves.

    python docs/results/pearl_check/plot_point_navigation.py RESULT.json [...] --out PNG

One panel per goal set (held-out, training): the mean score per test episode (the first with
``z`` from the prior, the others from the posterior) against the environment steps, one line
style per episode and one colour per run (its encoder and seed); and the mean final distance
to the goal. One legend for the figure, beside the panels.
"""

import argparse
import json

from matplotlib.lines import Line2D

from ghp_pyro import palette

STYLES = ("-", "--", ":")


def _run_name(result: dict) -> str:
    run = ("goal observed" if result.get("observe_goal") else
           "encoder " + "x".join(map(str, result["encoder_hidden"])))
    return run + f", seed {result['seed']}"


def main(paths: list[str], out: str) -> None:
    fig, axes = palette.figure(1, 3, figsize=(16, 4.8))
    axes = axes[0]
    results = [json.load(open(path)) for path in paths]
    handles = []
    for k, result in enumerate(results):
        colour = palette.SERIES[k % len(palette.SERIES)]
        steps = [row["total_steps"] for row in result["curve"]]
        for ax, goal_set in zip(axes[:2], ("test", "train_goals")):
            for ep in range(len(result["curve"][0][goal_set]["score"])):
                ax.plot(steps, [row[goal_set]["score"][ep] for row in result["curve"]],
                        STYLES[ep % 3], color=colour)
        axes[2].plot(steps, [row["test"]["final_distance"][-1] for row in result["curve"]],
                     color=colour)
        handles.append(Line2D([], [], color=colour, lw=2, label=_run_name(result)))
    episodes = len(results[0]["curve"][0]["test"]["score"])
    handles += [Line2D([], [], color=palette.BLACK, ls=STYLES[ep % 3], label=(
        "episode 1: prior z" if ep == 0 else f"episode {ep + 1}: posterior z"))
        for ep in range(episodes)]
    handles += [Line2D([], [], color=palette.ORACLE_LINE, lw=0.8, label="optimal (score 1)"),
                Line2D([], [], color=palette.REFERENCE, lw=0.8, ls="--",
                       label="goal radius (0.2)")]
    axes[0].set_title("20 held-out goals: score", fontsize=10)
    axes[1].set_title("20 training goals: score", fontsize=10)
    axes[2].set_title("held-out goals: final distance, last episode", fontsize=10)
    for ax in axes[:2]:
        ax.set_ylabel("score (0 stay, 1 optimal)")
        ax.axhline(1.0, color=palette.ORACLE_LINE, lw=0.8)
    axes[2].axhline(0.2, color=palette.REFERENCE, lw=0.8, ls="--")  # sparse-point-robot's radius
    axes[2].set_ylabel("distance to the goal")
    for ax in axes:
        ax.set_xlabel("environment steps")
        palette.steps_axis(ax, log=False)
        ax.grid(alpha=0.3)
    palette.legend(fig, handles, title="run / test episode")
    seeds = [r["seed"] for r in results]
    presets = [r["config"].get("preset") for r in results]
    about = palette.describe("point robot, goals on the half circle", presets, seeds,
                             f"{len(results)} runs, up to "
                             f"{max(r['iterations'] for r in results)} iterations")
    fig.suptitle(f"PEARL on point navigation: {about}\n(each curve the mean over the goal set's "
                 "20 goals)", fontsize=10)
    palette.save(fig, out, dpi=110)


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("results", nargs="+")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    main(a.results, a.out)
