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

from ghp_pyro.toy.inference import FACTORS

__all__ = ["plot_toy", "write_outputs"]

_COLORS = {"eta_a": "tab:blue", "eta_l": "tab:orange", "eta_x": "tab:green"}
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
    """Figure 2's layout: a column per task; top, distance to the goal per episode; bottom,
    posterior mean +- one std (solid, band) and the true value (dashed), episode 0 the prior."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = result["tasks"]
    move = result["config"].get("move_episode", 0)
    fig, axes = plt.subplots(2, len(tasks), figsize=(5.0 * len(tasks), 6.4), sharex=True,
                             squeeze=False)
    d_max = max(r["distance"] for t in tasks for r in t["episodes"] if r["distance"] is not None)
    for col, task in enumerate(tasks):
        rows = task["episodes"]
        top, bottom = axes[0, col], axes[1, col]
        eps = [r["episode"] for r in rows if r["distance"] is not None]
        dist_ = [r["distance"] for r in rows if r["distance"] is not None]
        top.plot(eps, dist_, "o-", color="k")
        for e, d in zip(eps, dist_):
            top.annotate(f"{d:.2f}", (e, d), textcoords="offset points", xytext=(0, 6),
                         ha="center", fontsize=8)
        top.set_ylim(0, 1.1 * d_max)
        top.set_title(f"pole length {task['pole_length']} m")
        top.set_ylabel("mean tip-to-goal distance (m)" if col == 0 else "")
        top.annotate("random", (eps[0], dist_[0]), textcoords="offset points", xytext=(8, -4),
                     fontsize=8)
        episodes = [r["episode"] for r in rows]
        for name in FACTORS:
            mean = np.array([r[name]["mean"] for r in rows])
            std = np.array([r[name]["std"] for r in rows])
            true = np.array([r[name]["true"] for r in rows])
            c = _COLORS[name]
            bottom.plot(episodes, mean, "o-", color=c, label=_LABELS[name], ms=4)
            bottom.fill_between(episodes, mean - std, mean + std, color=c, alpha=0.25, lw=0)
            bottom.plot(episodes, true, "--", color=c, lw=1.2)
        bottom.set_xlabel("episode (0: prior)")
        bottom.set_ylabel("posterior mean $\\pm$ std" if col == 0 else "")
        moved = 0 < move <= max(episodes)
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
            if moved:
                ax.axvline(move - 0.5, color="grey", lw=0.8, ls=":")
        if moved:
            top.text(move - 0.45, 1.02 * d_max, "goal moves", fontsize=8, color="grey")
        bottom.set_xticks(episodes)
    axes[1, 0].legend(fontsize=8, loc="lower right")
    fig.suptitle("Didactic example: inferring the hidden parameters (dashed: true values)",
                 fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
