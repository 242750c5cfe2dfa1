"""Outputs of the didactic example: ``toy.json`` and the Figure 2 plot ``toy.png``.

Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs: Transferable Model-based RL in a
Handful of Trials", AAAI 2020, Figure 2: per task, the distance to the goal per episode and
the posterior of each hidden parameter against its true value. Matplotlib is imported only
when a plot is drawn.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ghp_pyro import palette
from ghp_pyro.toy.inference import FACTORS

__all__ = ["plot_toy", "toy_figure", "write_outputs"]

_LABELS = {"eta_a": r"$\eta_a$ action scale", "eta_l": r"$\eta_l$ pole length (m)",
           "eta_x": r"$\eta_x$ goal x (m)"}


def write_outputs(result: dict, out: Path) -> tuple[Path, Path]:
    """Write ``toy.json`` and ``toy.png`` under ``out`` (created).

    :param result: what :func:`~ghp_pyro.toy.control.run_toy` returns.
    :returns: the paths of ``toy.json`` and ``toy.png``.
    """
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "toy.json"
    json_path.write_text(json.dumps(result, indent=1) + "\n")
    png_path = plot_toy(result, out / "toy.png")
    return json_path, png_path


def plot_toy(result: dict, path: Path) -> Path:
    """Write :func:`toy_figure` to ``path``."""
    return palette.save(toy_figure(result), path, dpi=100)


def toy_figure(result: dict):
    """Figure 2's layout: a column per task; top, distance to the goal per episode; bottom,
    each hidden parameter's posterior mean +- one std (a line and band in the factor's
    colour) and its true value over it (a dashed step line with open diamonds, so that the
    goal's jump shows where the mean follows it), episode 0 the prior."""
    tasks = result["tasks"]
    cfg = result["config"]
    move = cfg.get("move_episode", 0)
    fig, axes = palette.figure(2, len(tasks), figsize=(5.0 * len(tasks), 7.2))
    d_max = max(r["distance"] for t in tasks for r in t["episodes"] if r["distance"] is not None)
    colours = palette.site_colours(FACTORS)
    for col, task in enumerate(tasks):
        rows = task["episodes"]
        top, bottom = axes[0, col], axes[1, col]
        _distances(top, rows, d_max)
        top.set_title(f"pole length {task['pole_length']} m", fontsize=10)
        episodes = [r["episode"] for r in rows]
        for name in FACTORS:
            mean = np.array([r[name]["mean"] for r in rows])
            std = np.array([r[name]["std"] for r in rows])
            true = np.array([r[name]["true"] for r in rows])
            c = colours[name]
            bottom.plot(episodes, mean, "o-", color=c, label=f"{_LABELS[name]}: mean", ms=4,
                        zorder=2)
            bottom.fill_between(episodes, mean - std, mean + std, color=c, alpha=0.2, lw=0)
            bottom.plot(episodes, true, "--", drawstyle="steps-mid", color=c, lw=1.6,
                        marker="D", ms=7, mfc="none", mew=1.4, zorder=3,
                        label=f"{_LABELS[name]}: true value")
        bottom.set_xlabel("episode (0: prior)")
        bottom.set_ylabel("hidden parameter's value")
        moved = 0 < move <= max(episodes)
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
            if moved:
                ax.axvline(move - 0.5, color=palette.SWITCH, lw=0.8, ls=":")
        if moved:
            top.text(move - 0.55, 0.98, "goal moves", fontsize=8, color=palette.SWITCH,
                     rotation=90, ha="right", va="top", transform=top.get_xaxis_transform())
        for ax in (top, bottom):
            ax.set_xticks(episodes)
            ax.set_xlim(min(episodes) - 0.3, max(episodes) + 0.3)
        top.set_xlabel("episode")
    palette.legend(fig, where="below", ncols=3)
    budget = (f"{cfg.get('episodes', len(tasks[0]['episodes']) - 1)} episodes of "
              f"{cfg.get('steps', '?')} steps, {cfg.get('svi_steps', '?')} SVI steps")
    fig.suptitle("Didactic example (cartpole swing-up, known model): inferring the hidden "
                 "parameters\n" + palette.describe(None, (), [cfg.get("seed", 0)], budget)
                 + "; posterior mean +- one std, the true values dashed with open diamonds",
                 fontsize=10)
    return fig


def _distances(ax, rows: list[dict], d_max: float) -> None:
    """A task's mean tip-to-goal distance per episode, each point labelled."""
    eps = [r["episode"] for r in rows if r["distance"] is not None]
    dist_ = [r["distance"] for r in rows if r["distance"] is not None]
    ax.plot(eps, dist_, "o-", color=palette.BLACK)
    for e, d in zip(eps, dist_):
        ax.annotate(f"{d:.2f}", (e, d), textcoords="offset points", xytext=(0, 6),
                    ha="center", fontsize=8)
    ax.set_ylim(0, 1.1 * d_max)
    ax.set_ylabel("mean tip-to-goal distance (m)")
    ax.annotate("random", (eps[0], dist_[0]), textcoords="offset points", xytext=(8, -4),
                fontsize=8)
