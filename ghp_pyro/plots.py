"""Plots of runs: learning curves, adaptation curves, latent posteriors and the claims (PNG).

Curves follow the paper's figures: return against total environment steps on a log axis,
the mean over seeds and tasks with a 95% bootstrap interval, one line per structure, in its
colour (:mod:`ghp_pyro.palette`). Each ``*_figure`` function returns its matplotlib figure
unsaved (a title naming the family, preset and seeds; labelled axes; the legend outside the
axes); :func:`plot_runs` and ``plot_*`` write them.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.lines import Line2D
from matplotlib.ticker import MaxNLocator

from ghp_pyro import claims, palette
from ghp_pyro.claims import bootstrap_interval
from ghp_pyro.config import read_yaml
from ghp_pyro.envs.families import DEFAULT_ENV
from ghp_pyro.latent_plots import (  # noqa: F401  (plot_switch_traces: the README's import)
    plot_switch_traces,
    posterior_sites,
    posteriors_figure,
    switch_traces_figure,
)
from ghp_pyro.run_dir import RunDir, RunError, env_label, structure_of


def learning_curves(runs: list[RunDir]) -> dict[str, list[tuple[float, float, float, float]]]:
    """Per structure: ``(total_steps, mean, lo, hi)`` per round, over seeds and tasks."""
    grouped: dict[str, list[list[dict]]] = defaultdict(list)
    for rd in runs:
        grouped[structure_of(rd)].append(rd.read_metrics())
    curves = {}
    for structure, per_run in grouped.items():
        rounds: dict[int, list] = defaultdict(list)
        steps: dict[int, list] = defaultdict(list)
        for metrics in per_run:
            tasks = len({m["task"] for m in metrics}) or 1
            for i in range(0, len(metrics), tasks):
                chunk = metrics[i: i + tasks]
                rounds[i // tasks] += [m["return"] for m in chunk]
                steps[i // tasks].append(chunk[-1]["total_steps"])
        curves[structure] = [(float(np.mean(steps[r])), *bootstrap_interval(rounds[r]))
                             for r in sorted(rounds)]
    return curves


@dataclass
class PlotInputs:
    """Runs checked for :func:`plot_runs`: their directories, where the plots go, and the
    claims' tests where there are runs of several structures."""

    runs: list[RunDir]
    out: Path
    tested: dict | None  # None: runs of one structure, no claims to test


def check_plot_inputs(run_dirs: list[Path], out: Path | None = None, tested: dict | None = None,
                      notify: Callable[[str], None] = lambda message: None) -> PlotInputs:
    """Every run readable and of one family, ``out`` a directory (default: the first run),
    and, with runs of more than one structure, the claims' tests (:mod:`ghp_pyro.claims`,
    from ``tested`` when the caller has already computed them): all before anything is drawn.

    :param notify: told, in one line each, what is left out (an adaptation that did not
        finish).
    :raises RunError: naming the first run that cannot be plotted.
    """
    runs = [RunDir(d) for d in run_dirs]
    envs = {}
    for i, rd in enumerate(runs):
        if not rd.config.exists():
            raise RunError(f"{rd.path} is not a run directory (no config.yaml)")
        if any(rd.path.resolve() == other.path.resolve() for other in runs[:i]):
            raise RunError(f"{rd.path} is given twice")
        config = _read_run_config(rd)
        if not _checked_metrics(rd.metrics, rd.read_metrics(), METRIC_KEYS):
            raise RunError(f"{rd.path} holds no episodes yet (no lines in metrics.jsonl)")
        for sub in _adapt_metrics_paths(rd):
            _checked_metrics(sub, rd.read_metrics(sub), ADAPT_METRIC_KEYS)
        for sub in rd.incomplete_adaptations():
            notify(f"{rd.path}: adapt/{sub.name} did not finish (no summary.json: "
                   "interrupted?); left out")
        env = config.get("env", DEFAULT_ENV)
        envs.setdefault(env, rd.path)  # (a config without env is of the default family)
    if len(envs) > 1:
        raise RunError("runs of different families cannot share a plot: " + ", ".join(
            f"{env} ({path})" for env, path in envs.items()))
    out = out or runs[0].path
    if out.exists() and not out.is_dir():
        raise RunError(f"--out {out} is a file, not a directory")
    if len({structure_of(rd) for rd in runs}) == 1:
        return PlotInputs(runs, out, None)
    # first: it refuses two runs of one structure and seed before anything is written
    return PlotInputs(runs, out, tested or claims.report([rd.path for rd in runs]))


def plot_runs(inputs: PlotInputs, posterior_run: Any = None, sites: list[str] | None = None
              ) -> list[Path]:
    """Write ``learning_curves.png``, ``adaptation.png`` and ``posteriors.png`` of the runs of
    :func:`check_plot_inputs`; with runs of more than one structure also the claims' tests
    (``claims.png``, ``.json``, ``.md``).

    :param posterior_run: the run whose posteriors are drawn, loaded (a
        :class:`~ghp_pyro.adaptation.FittedRun`:
        :func:`ghp_pyro.saved_runs.load_posterior_run`); ``None``: no ``posteriors.png``.
    :param sites: the latent sites drawn in ``posteriors.png`` (default: all).
    """
    runs, out, tested = inputs.runs, inputs.out, inputs.tested
    chosen = posterior_sites(posterior_run, sites)  # an unknown site, before anything is written
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, fig in run_figures(inputs, posterior_run, chosen).items():
        written.append(palette.save(fig, out / name))
        if name == "claims.png":
            (out / "claims.json").write_text(json.dumps(tested, indent=2))
            (out / "claims.md").write_text(claims.markdown(tested))
            written += [out / "claims.json", out / "claims.md"]
    ratios = sample_efficiency(runs)
    if ratios:
        path = out / "sample_efficiency.json"
        path.write_text(json.dumps(ratios, indent=2))
        written.append(path)
    return written


def _read_run_config(rd: RunDir) -> dict:
    """A run's ``config.yaml``, checked before anything is drawn: a YAML mapping that names
    the run's structure and seed (else a one-line :class:`~ghp_pyro.config.ConfigError` or
    :class:`~ghp_pyro.run_dir.RunError`)."""
    config = read_yaml(rd.config)
    missing = [k for k in ("structure", "seed") if k not in config]
    if missing:
        raise RunError(f"{rd.config} names no {' and no '.join(missing)}: not a run's config")
    return config


#: What the plots and claims read of each line of a run's ``metrics.jsonl``, and of an
#: adaptation's (``adapt/*/metrics.jsonl``).
METRIC_KEYS = ("phase", "task", "return", "total_steps")
ADAPT_METRIC_KEYS = ("episode", "task", "return")


def _checked_metrics(path: Path, lines: list, keys: tuple[str, ...]) -> list[dict]:
    """``lines`` (of ``path``), each an episode's line with ``keys``, else a one-line
    :class:`~ghp_pyro.run_dir.RunError` before anything is drawn."""
    for number, line in enumerate(lines, 1):
        missing = ([k for k in keys if k not in line] if isinstance(line, dict)
                   else list(keys))
        if missing:
            raise RunError(f"{path} line {number} is not an episode's line (no "
                           f"{', '.join(missing)})")
    return lines


#: Episodes that show what a method has learned: planned ones for a model, PEARL's with z
#: from the posterior (its prior-z episodes explore).
LEARNED_PHASES = ("train", "posterior", "posterior_rl")


def final_return(rd: RunDir) -> tuple[float, int]:
    """Mean return of a run's last round (one episode per training task), and its steps."""
    metrics = rd.read_metrics()
    tasks = len({m["task"] for m in metrics})
    learned = [m for m in metrics if m["phase"] in LEARNED_PHASES]
    return float(np.mean([m["return"] for m in learned[-tasks:]])), metrics[-1]["total_steps"]


def steps_to_reach(rd: RunDir, target: float, window: int) -> int | None:
    """Total steps at the first point where the mean of the last ``window`` learned episodes
    reaches ``target``; ``None`` if it never does."""
    returns = []
    for m in rd.read_metrics():
        if m["phase"] in LEARNED_PHASES:
            returns.append(m["return"])
            if len(returns) >= window and np.mean(returns[-window:]) >= target:
                return int(m["total_steps"])
    return None


def sample_efficiency(runs: list[RunDir]) -> list[dict]:
    """PEARL's data over a latent model's: for each (PEARL run, structured or joint run) pair
    of one seed, the steps PEARL needs until its learned episodes (mean over as many as the
    model has training tasks) reach the model's final training return, over the steps the
    model took. A lower bound (``reached: false``) when PEARL never reaches it."""
    by_kind: dict[str, list[RunDir]] = defaultdict(list)
    for rd in runs:
        by_kind[structure_of(rd)].append(rd)
    out = []
    for model in ("structured", "joint"):
        for ref in by_kind.get(model, []):
            target, ref_steps = final_return(ref)
            window = len({m["task"] for m in ref.read_metrics()})
            for pearl in by_kind.get("pearl", []) + by_kind.get("pearl-wide", []):
                steps = steps_to_reach(pearl, target, window)
                total = pearl.read_metrics()[-1]["total_steps"]
                out.append({
                    "model": str(ref.path), "pearl": str(pearl.path),
                    "model_final_return": round(target, 3), "model_steps": ref_steps,
                    "pearl_steps": steps if steps is not None else total,
                    "reached": steps is not None,
                    "ratio": round((steps if steps is not None else total) / ref_steps, 3),
                })
    return out


def about_runs(runs: list[RunDir]) -> str:
    """The title's words for the runs: their family, preset(s) and seeds."""
    configs = [read_yaml(rd.config) for rd in runs]
    envs = sorted({env_label(c.get("env", DEFAULT_ENV)) for c in configs})
    return palette.describe(", ".join(envs), [c.get("preset") for c in configs],
                            [c["seed"] for c in configs])


def _seeds_label(runs: list[RunDir]) -> Callable[[str], str]:
    """A structure's legend entry: its name and its number of seeds."""
    counts: dict[str, int] = defaultdict(int)
    for rd in runs:
        counts[structure_of(rd)] += 1
    return lambda structure: f"{palette.label(structure)} ({counts[structure]})"


def run_figures(inputs: PlotInputs, posterior_run: Any = None, posterior: dict | None = None
                ) -> dict[str, Any]:
    """The figures :func:`plot_runs` writes, unsaved, by their file names: the learning
    curves, the models' diagnostics per round (where the runs recorded them), the adaptation
    curves (where a run has adapted), the posteriors (of
    ``posterior_run``'s sites ``posterior``, from :func:`posterior_sites`) and, with runs
    of several structures, the claims."""
    runs, about = inputs.runs, about_runs(inputs.runs)
    figures = {"learning_curves.png": learning_figure(runs, about),
               "model_diagnostics.png": diagnostics_figure(runs, about),
               "adaptation.png": adaptation_figure(runs, about),
               "posteriors.png": posteriors_figure(posterior_run, posterior or {})}
    if inputs.tested is not None:
        figures["claims.png"] = claims_figure(inputs.tested, about)
    return {name: fig for name, fig in figures.items() if fig is not None}


def learning_figure(runs: list[RunDir], about: str | None = None):
    """Return against total environment steps (log axis), a line and band per structure."""
    name = _seeds_label(runs)
    fig, axes = palette.figure(1, 1, figsize=(7.6, 4.4))
    ax = axes[0, 0]
    curves = learning_curves(runs)
    for structure in palette.method_order(curves):
        x, m, lo, hi = map(np.array, zip(*curves[structure]))
        colour = palette.method_colour(structure)
        ax.plot(x, m, marker="o", ms=3, color=colour, label=name(structure))
        ax.fill_between(x, lo, hi, color=colour, alpha=0.2, lw=0)
    palette.steps_axis(ax)
    ax.set_xlabel("total environment steps (all training tasks)")
    ax.set_ylabel("episode return (training tasks)")
    ax.grid(alpha=0.3)
    fig.suptitle(f"Learning curves: {about or about_runs(runs)}\n({palette.PAIRS_CI})",
                 fontsize=10)
    palette.legend(fig, title="structure (seeds)")
    return fig


#: The model diagnostics figure's panels: (metrics key, y label, y scale), after the oracle
#: fraction; an MSE per state dimension is drawn as its mean over the dimensions.
DIAGNOSTIC_PANELS = (
    ("heldout_dynamics_nll", "dynamics NLL, unseen data (nats)", "symlog"),
    ("heldout_reward_nll", "reward NLL, unseen data (nats)", "symlog"),
    ("heldout_dynamics_mse", "dynamics MSE, unseen data (mean over dims)", "log"),
    ("heldout_reward_mse", "reward MSE, unseen data", "log"),
    ("optimism", "optimism: predicted - realized H-step return", "linear"),
)


def diagnostics_per_round(runs: list[RunDir]) -> dict[str, dict[str, dict[int, list[float]]]]:
    """Per structure and diagnostic (``oracle_fraction`` and the keys of
    :data:`DIAGNOSTIC_PANELS`), each round's values over seeds and tasks."""
    out: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    for rd in runs:
        structure = structure_of(rd)
        for m in rd.read_metrics():
            if m.get("phase") != "train" or "round" not in m:
                continue
            for key in ("oracle_fraction", *(k for k, _, _ in DIAGNOSTIC_PANELS)):
                value = m.get(key)
                if value is not None:
                    out[structure][key][m["round"]].append(float(np.mean(value)))
    return out


def diagnostics_figure(runs: list[RunDir], about: str | None = None):
    """What the models learn, per training round (:mod:`ghp_pyro.diagnostics`): the oracle
    fraction beside the one-step errors on data no training had seen and the planner's
    optimism, a line and band per structure; ``None`` where no run recorded them."""
    per = diagnostics_per_round(runs)
    if not any("optimism" in d or "heldout_dynamics_nll" in d for d in per.values()):
        return None
    name = _seeds_label(runs)
    panels = [("oracle_fraction", "oracle fraction (training tasks)", "linear"),
              *DIAGNOSTIC_PANELS]
    fig, axes = palette.figure(2, 3, figsize=(13.5, 7.2))
    for ax, (key, ylabel, scale) in zip(axes.flat, panels):
        if not any(key in d for d in per.values()):
            ax.text(0.5, 0.5, "not recorded (no oracle)" if key == "oracle_fraction"
                    else "not recorded", ha="center", va="center", transform=ax.transAxes,
                    fontsize=9, color=palette.REFERENCE)
        for structure in palette.method_order(per):
            rounds = per[structure].get(key)
            if not rounds:
                continue
            xs = sorted(rounds)
            stats = np.array([bootstrap_interval(rounds[r]) for r in xs])
            x = np.array(xs) + 1
            colour = palette.method_colour(structure)
            ax.plot(x, stats[:, 0], marker="o", ms=3, color=colour, label=name(structure))
            ax.fill_between(x, stats[:, 1], stats[:, 2], color=colour, alpha=0.2, lw=0)
        if scale == "symlog":
            ax.set_yscale("symlog", linthresh=1.0)
        elif scale == "log" and all(v > 0 for d in per.values() for r in d.get(key, {}).values()
                                    for v in r):
            ax.set_yscale("log")
        if key == "optimism":
            ax.axhline(0.0, color=palette.REFERENCE, lw=1, ls="--", zorder=1)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("training round")
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(f"What the models learn: {about or about_runs(runs)}\n(each round's planned "
                 f"episodes scored by the model that planned them; {palette.PAIRS_CI})",
                 fontsize=10)
    palette.legend(fig, title="structure (seeds)")
    return fig


def _adapt_metrics_paths(rd: RunDir) -> list[Path]:
    """The metrics of the run's adaptations that finished."""
    return [sub / "metrics.jsonl" for sub in rd.adaptations().values()]


def _adapt_metrics(rd: RunDir) -> dict[str, list[dict]]:
    out = {}
    for path in _adapt_metrics_paths(rd):
        metrics = rd.read_metrics(path)
        if metrics:
            out[path.parent.name] = metrics
    return out


def adaptation_figure(runs: list[RunDir], about: str | None = None):
    """Return per test episode, a panel per adaptation (split); ``None`` where no run has
    adapted."""
    by_split: dict[str, dict[str, dict[int, list]]] = defaultdict(
        lambda: defaultdict(lambda: defaultdict(list)))
    for rd in runs:
        structure = structure_of(rd)
        for split, metrics in _adapt_metrics(rd).items():
            for m in metrics:
                by_split[split][structure][m["episode"]].append(m["return"])
    if not by_split:
        return None
    name = _seeds_label(runs)
    fig, axes = palette.figure(1, len(by_split), figsize=(4.6 * len(by_split) + 2, 3.9))
    for ax, (split, per_structure) in zip(axes[0], sorted(by_split.items())):
        order = palette.method_order(per_structure)
        for i, structure in enumerate(order):
            episodes = per_structure[structure]
            xs = sorted(episodes)
            stats = np.array([bootstrap_interval(episodes[e]) for e in xs])
            x = np.array(xs) + 1 + 0.06 * (i - (len(order) - 1) / 2)  # side by side
            colour = palette.method_colour(structure)
            # Error bars as well as a band: one test episode per task gives no band.
            ax.errorbar(x, stats[:, 0], yerr=[stats[:, 0] - stats[:, 1], stats[:, 2] - stats[:, 0]],
                        marker="o", capsize=3, color=colour, label=name(structure))
            ax.fill_between(x, stats[:, 1], stats[:, 2], color=colour, alpha=0.15, lw=0)
        episodes_drawn = max(len(e) for e in per_structure.values())
        ax.set_xticks(range(1, 1 + episodes_drawn))
        ax.set_xlim(0.5, episodes_drawn + 0.5)
        # evaluate writes adapt/eval_<split>, adapt writes adapt/<split>: say which panel is which
        source = "evaluate" if split.startswith("eval_") else "adapt"
        ax.set_title(f"{split.removeprefix('eval_')} split ({source})", fontsize=9)
        ax.set_xlabel("test episode")
        ax.set_ylabel("episode return")
        ax.grid(alpha=0.3)
    fig.suptitle(f"Test episodes: {about or about_runs(runs)}\n({palette.PAIRS_CI})",
                 fontsize=10)
    palette.legend(fig, title="structure (seeds)")
    return fig


#: The claims figure's columns: (metric, claim, title).
CLAIM_PANELS = (
    ("train_mean", "transfer", "transfer: training tasks,\nmean over rounds"),
    ("weak_first", "weak", "weak generalization:\nfirst episode, unseen combinations"),
    ("holdout_first", "strong", "strong generalization:\nfirst episode, held-out value"))


def claims_figure(claims: dict, about: str = ""):
    """The claims at a glance, in oracle fractions where there are any (``claims`` from
    :func:`ghp_pyro.claims.report`).

    Top row, one panel per claim's metric: each structure's mean and 95% interval over
    (seed, task) pairs, in its colour. Bottom row, one panel per claim: each comparison's
    paired difference ``a - b`` with its interval over pairs (thick) and over whole seeds
    (thin), coloured by the verdict over seeds (the key below the panels).
    """
    key = "oracle_fraction" if "oracle_fraction" in claims else "return"
    part = claims[key]
    table, metric_name = part["table"], key.replace("_", " ")
    fig, axes = palette.figure(2, len(CLAIM_PANELS), figsize=(4.4 * len(CLAIM_PANELS), 7.4),
                               gridspec_kw={"height_ratios": [1.1, 1]})
    for ax, (metric, _, title) in zip(axes[0], CLAIM_PANELS):
        per = {s: v for s, v in table[metric].items() if v["n"]}
        names = palette.method_order(per)
        means = np.array([per[s]["mean"] for s in names])
        err = np.array([[per[s]["mean"] - per[s]["lo"] for s in names],
                        [per[s]["hi"] - per[s]["mean"] for s in names]])
        ax.bar(range(len(names)), means, yerr=err if names else None, capsize=4,
               color=[palette.method_colour(s) for s in names])
        ax.set_xticks(range(len(names)), [palette.label(s) for s in names], rotation=20)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("structure", fontsize=8)
        ax.set_ylabel(f"{metric_name} ({palette.PAIRS_CI.split(',')[0]})", fontsize=8)
    for ax, (_, claim, _) in zip(axes[1], CLAIM_PANELS):
        _comparison_panel(ax, [c for c in part["comparisons"] if c["claim"] == claim and c["n"]],
                          claim, metric_name)
    fig.suptitle(f"The paper's claims: {about}\ntop: mean and 95% bootstrap CI over (seed, "
                 "task) pairs; bottom: paired differences, coloured by the verdict over seeds"
                 if about else "The paper's claims", fontsize=10)
    palette.legend(fig, _verdict_key(), where="below", ncols=3)
    return fig


def _comparison_panel(ax, rows: list[dict], claim: str, metric_name: str) -> None:
    for y, c in enumerate(rows):
        col = palette.VERDICTS.get(c["seed_verdict"], palette.VERDICTS["inconclusive"])
        if c["seeds"] >= 2:
            ax.plot([c["seed_lo"], c["seed_hi"]], [y, y], color=col, lw=1.2, zorder=3)
        ax.plot([c["lo"], c["hi"]], [y, y], color=col, lw=5, alpha=0.75, solid_capstyle="butt")
        ax.plot(c["mean"], y, "o", color=palette.BLACK, ms=4, zorder=4)
    ax.axvline(0.0, color=palette.REFERENCE, lw=0.8)
    ax.set_yticks(range(len(rows)), [f"{palette.label(c['a'])} - {palette.label(c['b'])}"
                                     for c in rows], fontsize=8)
    ax.set_ylim(-0.6, max(len(rows), 1) - 0.4)
    ax.invert_yaxis()
    ax.set_xlabel(f"paired difference a - b ({metric_name})", fontsize=8)
    ax.set_ylabel("comparison a - b", fontsize=8)
    ax.set_title(f"{claim}: thick over pairs, thin over seeds", fontsize=9)


def _verdict_key() -> list:
    """The claims figure's key: the verdicts' colours, the two intervals and the mean."""
    verdicts = [Line2D([], [], color=c, lw=5, alpha=0.75, label=f"verdict over seeds: {v}")
                for v, c in palette.VERDICTS.items()]
    return verdicts + [
        Line2D([], [], color=palette.GREY, lw=5, alpha=0.75,
               label="thick: 95% bootstrap CI over (seed, task) pairs"),
        Line2D([], [], color=palette.GREY, lw=1.2, label="thin: 95% t-interval over seeds"),
        Line2D([], [], color=palette.BLACK, ls="none", marker="o", ms=4,
               label="mean paired difference")]


def plot_claims(claims: dict, path: Path, about: str = "") -> Path:
    """Write :func:`claims_figure` to ``path``."""
    return palette.save(claims_figure(claims, about), path)
