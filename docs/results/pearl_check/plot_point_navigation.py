"""Plot the point-navigation check's curves (issue #28).

    python docs/results/pearl_check/plot_point_navigation.py RESULT.json [...] --out PNG

One panel per goal set (held-out, training): the mean score per test episode (the first with
``z`` from the prior, the others from the posterior) against the environment steps, one line
style per episode and one colour per seed; and the mean final distance to the goal.
"""

import argparse
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

STYLES = ("-", "--", ":")


def main(paths: list[str], out: str) -> None:
    fig, axes = plt.subplots(1, 3, figsize=(15, 5))
    for k, path in enumerate(paths):
        result = json.load(open(path))
        colour = f"C{k}"
        run = ("goal observed" if result.get("observe_goal") else
               "encoder " + "x".join(map(str, result["encoder_hidden"])))
        run += f", seed {result['seed']}"
        steps = [row["total_steps"] for row in result["curve"]]
        for ax, goal_set in zip(axes[:2], ("test", "train_goals")):
            for ep in range(len(result["curve"][0][goal_set]["score"])):
                name = "prior z" if ep == 0 else f"posterior z, episode {ep + 1}"
                ax.plot(steps, [row[goal_set]["score"][ep] for row in result["curve"]],
                        STYLES[ep % 3], color=colour, label=f"{run}: {name}")
        axes[2].plot(steps, [row["test"]["final_distance"][-1] for row in result["curve"]],
                     color=colour, label=run)
    axes[0].set_title("20 held-out goals: score", fontsize=10)
    axes[1].set_title("20 training goals: score", fontsize=10)
    axes[2].set_title("held-out goals: final distance, last episode", fontsize=10)
    for ax in axes[:2]:
        ax.set_ylabel("score (0 stay, 1 optimal)")
        ax.axhline(1.0, color="grey", lw=0.8)
    axes[2].axhline(0.2, color="grey", lw=0.8, ls="--")  # sparse-point-robot's goal radius
    axes[2].set_ylabel("distance")
    for ax in axes:
        ax.set_xlabel("environment steps")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=6)
    axes[2].legend(fontsize=7)
    fig.suptitle("PEARL on point navigation, goals on the half circle (mean over goals)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("results", nargs="+")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    main(a.results, a.out)
