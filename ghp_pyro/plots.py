"""Plots of runs: learning curves, adaptation curves and latent posteriors (PNG).

Curves follow the paper's figures: return against total environment steps on a log axis,
the mean over seeds and tasks with a 95% bootstrap interval, one line per structure.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ghp_pyro import claims  # noqa: E402
from ghp_pyro.claims import bootstrap_interval  # noqa: E402
from ghp_pyro.config import read_yaml  # noqa: E402
from ghp_pyro.envs.families import DEFAULT_ENV  # noqa: E402
from ghp_pyro.run_dir import RunDir, RunError, structure_of  # noqa: E402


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
    several = tested is not None
    posterior = posterior_run
    chosen = posterior_sites(posterior, sites)  # an unknown site, before anything is written
    out.mkdir(parents=True, exist_ok=True)
    written = [_plot_learning(runs, out / "learning_curves.png")]
    adapt_png = _plot_adaptation(runs, out / "adaptation.png")
    if adapt_png:
        written.append(adapt_png)
    post_png = _plot_posteriors(posterior, chosen, out / "posteriors.png")
    if post_png:
        written.append(post_png)
    if several:
        (out / "claims.json").write_text(json.dumps(tested, indent=2))
        (out / "claims.md").write_text(claims.markdown(tested))
        written += [plot_claims(tested, out / "claims.png"), out / "claims.json",
                    out / "claims.md"]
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


def _plot_learning(runs: list[RunDir], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6, 4))
    for structure, points in sorted(learning_curves(runs).items()):
        x, m, lo, hi = map(np.array, zip(*points))
        ax.plot(x, m, marker="o", ms=3, label=structure)
        ax.fill_between(x, lo, hi, alpha=0.25)
    ax.set_xscale("log")
    ax.set_xlabel("total environment steps")
    ax.set_ylabel("episode return (training tasks)")
    ax.set_title("Learning curves (mean, 95% bootstrap CI over (seed, task) pairs)", fontsize=10)
    ax.legend()
    return _save(fig, path)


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


def _plot_adaptation(runs: list[RunDir], path: Path) -> Path | None:
    by_split: dict[str, dict[str, dict[int, list]]] = defaultdict(
        lambda: defaultdict(lambda: defaultdict(list)))
    for rd in runs:
        structure = structure_of(rd)
        for split, metrics in _adapt_metrics(rd).items():
            for m in metrics:
                by_split[split][structure][m["episode"]].append(m["return"])
    if not by_split:
        return None
    fig, axes = plt.subplots(1, len(by_split), figsize=(5 * len(by_split), 3.6), squeeze=False)
    for ax, (split, per_structure) in zip(axes[0], sorted(by_split.items())):
        for i, (structure, episodes) in enumerate(sorted(per_structure.items())):
            xs = sorted(episodes)
            stats = np.array([bootstrap_interval(episodes[e]) for e in xs])
            x = np.array(xs) + 1 + 0.06 * (i - (len(per_structure) - 1) / 2)  # side by side
            # Error bars as well as a band: one test episode per task gives no band.
            ax.errorbar(x, stats[:, 0], yerr=[stats[:, 0] - stats[:, 1], stats[:, 2] - stats[:, 0]],
                        marker="o", capsize=3, label=structure)
            ax.fill_between(x, stats[:, 1], stats[:, 2], alpha=0.15)
        ax.set_xticks(range(1, 1 + max(len(e) for e in per_structure.values())))
        # evaluate writes adapt/eval_<split>, adapt writes adapt/<split>: say which panel is which
        source = "evaluate" if split.startswith("eval_") else "adapt"
        ax.set_title(f"test episodes, {split.removeprefix('eval_')} split ({source})\n(mean, "
                     "95% bootstrap CI over (seed, task) pairs)", fontsize=9)
        ax.set_xlabel("test episode")
        ax.set_ylabel("return")
        ax.legend()
    return _save(fig, path)


def posterior_sites(run, sites: list[str] | None = None) -> dict:
    """The trained posterior of the first latent model's sites to plot (``sites``: those,
    by name; default: all), ``{site: (loc, scale)}``; an unknown name is a :class:`RunError`
    naming the valid ones."""
    if run is None:
        if sites:
            raise RunError("--sites: none of the runs has a latent model")
        return {}
    structure = run.learner.structures[0]
    posterior = structure.posterior() if structure.has_latents else {}
    if sites:
        unknown = [s for s in sites if s not in posterior]
        if unknown:
            raise RunError(f"--sites: no latent site {', '.join(map(repr, unknown))} in "
                           f"{run.rd.path}; valid: {', '.join(posterior) or '(none)'}")
        posterior = {s: posterior[s] for s in sites}
    return posterior


def _site_rows(run, site: str, rows: int) -> tuple[list[str], list[int]]:
    """Labels of a plated site's rows, and the rows the training tasks saw: a built-in
    ``z_<factor>`` or ``z_task`` site is labelled by its factor's values or task indices,
    any other by row index."""
    structure = run.learner.structures[0]
    factor = site.removeprefix("z_")
    if factor == "task" and rows == len(structure.tasks):
        return [str(i) for i in range(rows)], list(range(rows))
    if factor in {f.name for f in run.family.factors}:
        values = run.family.factor(factor).all_values
        if rows == len(values):
            return [str(v) for v in values], _seen_contexts(run, factor)
    return [str(i) for i in range(rows)], list(range(rows))


def _save(fig, path: Path) -> Path:
    """Lay out, write and close a figure; its path."""
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


LINE_STYLES = ("-", "--", ":", "-.")


def site_colour(k: int) -> tuple:
    """The colour of latent site ``k``: the 10-colour cycle, then 20 more distinct ones."""
    return plt.get_cmap("tab10")(k) if k < 10 else plt.get_cmap("tab20b")((k - 10) % 20)


def _plot_posteriors(run, posterior: dict, path: Path) -> Path | None:
    """The first latent model's trained latents (``posterior``, from :func:`posterior_sites`),
    one panel per site, and its test latents over adaptation (``run``: the loaded run).

    A plated site shows one point per value (mean +- std, dims 0 and 1, or dim 0 against the
    row for a 1-dim latent); a global site (outside every plate) one point.
    """
    if run is None or not posterior:
        return None
    rd = run.rd
    traces = [m for metrics in _adapt_metrics(rd).values() for m in metrics
              if m.get("posterior_trace")]
    cols = len(posterior) + (1 if traces else 0)
    fig, axes = plt.subplots(1, cols, figsize=(4.2 * cols, 4), squeeze=False)
    for ax, (site, (loc, scale)) in zip(axes[0], posterior.items()):
        if loc.dim() <= 1:  # a global site
            loc, scale = loc.reshape(1, -1), scale.reshape(1, -1)
            labels, seen = ["global"], [0]
        else:
            loc, scale = loc.reshape(-1, loc.shape[-1]), scale.reshape(-1, scale.shape[-1])
            labels, seen = _site_rows(run, site, len(loc))
        two = loc.shape[-1] >= 2
        for i in seen:
            x, y = loc[i, 0], loc[i, 1] if two else float(i)
            ax.errorbar(x, y, xerr=scale[i, 0], yerr=scale[i, 1] if two else None, fmt="o",
                        capsize=2)
            ax.annotate(labels[i], (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
        kind = "global, " if labels == ["global"] else ""
        ax.set_title(f"{site}: mean +- std, {kind}" + ("dims 0-1" if two else "dim 0"),
                     fontsize=9)
        ax.set_xlabel("z[0]")
        ax.set_ylabel("z[1]" if two else "value")
    if traces:
        ax = axes[0][-1]
        trace = traces[0]
        # a colour per site and a line style per dimension: sites x dims lines would
        # outrun a 10-colour cycle, and two sites would share a colour
        for k, site in enumerate(trace["posterior_trace"][0]):
            values = np.array([step[site] for step in trace["posterior_trace"]])
            values = values.reshape(len(values), -1)
            for d in range(values.shape[1]):
                ax.plot(np.arange(1, len(values) + 1), values[:, d], color=site_colour(k),
                        ls=LINE_STYLES[d % len(LINE_STYLES)], label=f"{site}[{d}]")
        ax.set_title(f"test latent over adaptation\n{trace['task']}", fontsize=9)
        ax.set_xlabel("adaptation round")
        ax.set_ylabel("posterior mean")
        ax.legend(fontsize=6)
    return _save(fig, path)


def _seen_contexts(run, factor: str) -> list[int]:
    tasks = run.learner.structures[0].tasks
    if factor == "task":
        return list(range(len(tasks)))
    f = run.family.factor(factor)
    return sorted({f.index(t[factor]) for t in tasks})


def plot_claims(claims: dict, path: Path) -> Path:
    """The claims at a glance, in oracle fractions where there are any (``claims`` from
    :func:`ghp_pyro.claims.report`).

    Top row, one panel per claim's metric: each structure's mean and 95% interval over
    (seed, task) pairs. Bottom row, one panel per claim: each comparison's paired difference
    ``a - b`` with its interval over pairs (thick) and over whole seeds (thin), coloured by
    the verdict over seeds (green holds, grey inconclusive, red reversed).
    """
    key = "oracle_fraction" if "oracle_fraction" in claims else "return"
    part = claims[key]
    table = part["table"]
    panels = [("train_mean", "transfer", "transfer: training tasks,\nmean over rounds"),
              ("weak_first", "weak", "weak generalization:\nfirst episode, unseen combinations"),
              ("holdout_first", "strong", "strong generalization:\nfirst episode, held-out value")]
    everyone = sorted({s for per in table.values() for s, v in per.items() if v["n"]})
    fig, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels), 6.6), squeeze=False,
                             gridspec_kw={"height_ratios": [1.1, 1]})
    for ax, (metric, _, title) in zip(axes[0], panels):
        per = {s: v for s, v in table[metric].items() if v["n"]}
        names = list(per)
        means = np.array([per[s]["mean"] for s in names])
        err = np.array([[per[s]["mean"] - per[s]["lo"] for s in names],
                        [per[s]["hi"] - per[s]["mean"] for s in names]])
        ax.bar(range(len(names)), means, yerr=err if names else None, capsize=4,
               color=[f"C{everyone.index(s)}" for s in names])  # one colour per structure
        ax.set_xticks(range(len(names)), names, rotation=20)
        ax.set_title(title, fontsize=9)
        ax.set_ylabel(key.replace("_", " "))
    colour = {"holds": "tab:green", "reversed": "tab:red"}
    for ax, (_, claim, _) in zip(axes[1], panels):
        rows = [c for c in part["comparisons"] if c["claim"] == claim and c["n"]]
        for y, c in enumerate(rows):
            col = colour.get(c["seed_verdict"], "tab:gray")
            if c["seeds"] >= 2:
                ax.plot([c["seed_lo"], c["seed_hi"]], [y, y], color=col, lw=1.2)
            ax.plot([c["lo"], c["hi"]], [y, y], color=col, lw=5, alpha=0.6,
                    solid_capstyle="butt")
            ax.plot(c["mean"], y, "o", color="black", ms=4)
        ax.axvline(0.0, color="black", lw=0.8)
        ax.set_yticks(range(len(rows)), [f"{c['a']} - {c['b']}" for c in rows], fontsize=8)
        ax.set_ylim(-0.6, max(len(rows), 1) - 0.4)
        ax.invert_yaxis()
        ax.set_xlabel(f"paired difference ({key.replace('_', ' ')})", fontsize=8)
        ax.set_title(f"{claim}: thick over pairs, thin over seeds", fontsize=9)
    fig.suptitle("Top: mean and 95% bootstrap interval over (seed, task) pairs. Bottom: the "
                 "claims' paired differences, coloured by the verdict over seeds", fontsize=9)
    return _save(fig, path)


def plot_switch_traces(lines: list[dict], every: int, path: Path) -> Path | None:
    """The test latents' posterior means over the steps of each episode with a switch, one
    panel per task (at most six): the switch as a vertical line, detected changes as dotted
    ones (a reset shows as a jump back to the prior)."""
    from ghp_pyro.switching import switch_step

    switched = [m for m in lines if m.get("switch") and m.get("posterior_trace")][:6]
    if not switched:
        return None
    fig, axes = plt.subplots(1, len(switched), figsize=(4.6 * len(switched), 3.8),
                             squeeze=False)
    for ax, m in zip(axes[0], switched):
        trace = m["posterior_trace"]
        steps = np.arange(1, len(trace) + 1) * every
        for k, site in enumerate(trace[0]):  # a colour per site, a line per dimension
            values = np.array([t[site] for t in trace]).reshape(len(trace), -1)
            for d in range(values.shape[1]):
                ax.plot(steps, values[:, d], color=site_colour(k), lw=1.2,
                        label=site if d == 0 else None)
        ax.axvline(switch_step(m), color="k", lw=1.5, label=f"switch: {m['switch']}")
        for det in m.get("detections", []):
            ax.axvline(det["step"], color="r", ls=":", lw=1.2)
        ax.set_title(f"{m['task']}\nepisode {m['episode'] + 1}, on_change {m['on_change']}",
                     fontsize=8)
        ax.set_xlabel("step (red dotted: change detected)")
        ax.set_ylabel("posterior mean")
        ax.legend(fontsize=6)
    return _save(fig, path)
