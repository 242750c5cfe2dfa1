"""The latents' figures: a run's trained posteriors (``posteriors.png``) and the test latents
through the episodes with a switch (``posterior_trace.png``).

Every latent dimension is drawn: a site has its colour (:func:`ghp_pyro.palette.site_colours`,
a factor's own in every figure), a dimension its line style, a plated site's values the
shades of its colour. Each ``*_figure`` function returns the matplotlib figure unsaved;
``plot_switch_traces`` writes it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.lines import Line2D
from matplotlib.ticker import MaxNLocator

from ghp_pyro import palette
from ghp_pyro.run_dir import RunError, env_label, structure_label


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
        return [f"task {i}" for i in range(rows)], list(range(rows))
    if factor in {f.name for f in run.family.factors}:
        values = run.family.factor(factor).all_values
        if rows == len(values):
            return [f"{factor}={v}" for v in values], _seen_contexts(run, factor)
    return [f"row {i}" for i in range(rows)], list(range(rows))


def _seen_contexts(run, factor: str) -> list[int]:
    tasks = run.learner.structures[0].tasks
    if factor == "task":
        return list(range(len(tasks)))
    f = run.family.factor(factor)
    return sorted({f.index(t[factor]) for t in tasks})


def about_run(run) -> str:
    """The title's words for one loaded run: family, preset, seed."""
    cfg = run.cfg
    return palette.describe(env_label(cfg.env), [getattr(cfg, "preset", None)], [cfg.seed])


def posteriors_figure(run, posterior: dict):
    """The first latent model's trained latents (``posterior``, from :func:`posterior_sites`),
    one panel per site with every dimension, and its test latents over adaptation (``run``:
    the loaded run); ``None`` without latents.

    A site's panel shows, per dimension, each value the training tasks saw (a shade of the
    site's colour, a marker each) as its posterior mean +- one std; a global site (outside
    every plate) one point per dimension.
    """
    if run is None or not posterior:
        return None
    traces = [m for metrics in _finished_adapt_metrics(run.rd) for m in metrics
              if m.get("posterior_trace")]
    cols = len(posterior) + (1 if traces else 0)
    fig, axes = palette.figure(1, cols, figsize=(4.4 * cols, 4.6))
    colours = palette.site_colours(posterior)
    for ax, (site, (loc, scale)) in zip(axes[0], posterior.items()):
        _site_panel(ax, run, site, loc, scale, colours[site])
    if traces:
        _trace_panel(axes[0][-1], traces[0])
    structure = palette.label(structure_label(run.cfg.structure))
    fig.suptitle(f"Latent posteriors of {structure}: {about_run(run)}", fontsize=10)
    return fig


def _finished_adapt_metrics(rd) -> list[list[dict]]:
    return [rd.read_metrics(sub / "metrics.jsonl") for sub in rd.adaptations().values()]


def _site_panel(ax, run, site: str, loc, scale, colour: str) -> None:
    if loc.dim() <= 1:  # a global site
        loc, scale = loc.reshape(1, -1), scale.reshape(1, -1)
        labels, seen = ["global"], [0]
    else:
        loc, scale = loc.reshape(-1, loc.shape[-1]), scale.reshape(-1, scale.shape[-1])
        labels, seen = _site_rows(run, site, len(loc))
    dims = loc.shape[-1]
    shades = palette.shades(colour, len(seen))
    width = 0.7 / max(len(seen), 1)
    for k, i in enumerate(seen):  # side by side within each dimension
        x = np.arange(dims) + width * (k - (len(seen) - 1) / 2)
        ax.errorbar(x, loc[i].numpy(), yerr=scale[i].numpy(), capsize=2, ls="none", ms=4,
                    marker=palette.MARKERS[k % len(palette.MARKERS)], color=shades[k],
                    label=labels[i])
    ax.set_xticks(range(dims))
    ax.set_xlim(-0.6, dims - 0.4)
    ax.set_title(f"{site}: posterior mean +- std\n{dims} dimensions"
                 + (", global" if labels == ["global"] else ", the training tasks' values"),
                 fontsize=9)
    ax.set_xlabel("latent dimension")
    ax.set_ylabel("z (posterior mean +- std)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncols=min(4, len(seen)),
              fontsize=7, frameon=False)


def _trace_lines(ax, trace: list[dict], x) -> list:
    """Each site's dimensions over the trace (a colour per site, a style per dimension);
    the legend's handles: one per site, then one per dimension."""
    colours = palette.site_colours(trace[0])
    dims = 0
    for site, colour in colours.items():
        values = np.array([t[site] for t in trace]).reshape(len(trace), -1)
        dims = max(dims, values.shape[1])
        for d in range(values.shape[1]):
            ax.plot(x, values[:, d], color=colour, lw=1.2, label=f"{site}[{d}]",
                    **palette.dim_style(d))
    return ([Line2D([], [], color=c, lw=2, label=site) for site, c in colours.items()]
            + [Line2D([], [], color=palette.BLACK, lw=1, label=f"dimension {d}",
                      **palette.dim_style(d)) for d in range(dims)])


def _trace_panel(ax, line: dict) -> None:
    trace = line["posterior_trace"]
    handles = _trace_lines(ax, trace, np.arange(1, len(trace) + 1))
    ax.set_title(f"a test latent over adaptation\n{line['task']}", fontsize=8)
    ax.set_xlabel("adaptation round")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("posterior mean")
    ax.grid(alpha=0.3)
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncols=3,
              fontsize=7, frameon=False)


def switch_traces_figure(lines: list[dict], every: int, about: str | None = None):
    """The test latents' posterior means over the steps of each episode with a switch, one
    panel per task (at most six), ``None`` where none has a switch: the switch a wide grey
    line, each detected change a dotted vermillion one over it with a triangle at the top (a
    reset shows as a jump back to the prior); one legend for the figure.

    :param about: what the title says of the run (:func:`about_run`), e.g. its family.
    """
    from ghp_pyro.switching import switch_step

    switched = [m for m in lines if m.get("switch") and m.get("posterior_trace")][:6]
    if not switched:
        return None
    fig, axes = palette.figure(1, len(switched), figsize=(4.2 * len(switched) + 2.2, 3.9),
                               sharey=False)
    handles = []
    for ax, m in zip(axes[0], switched):
        trace = m["posterior_trace"]
        handles = _trace_lines(ax, trace, np.arange(1, len(trace) + 1) * every)
        ax.axvline(switch_step(m), color=palette.SWITCH, lw=4, alpha=0.35, zorder=1)
        for det in m.get("detections", []):
            ax.axvline(det["step"], color=palette.DETECTION, ls=":", lw=2, zorder=4)
            ax.plot(det["step"], 1.0, "v", color=palette.DETECTION, ms=7, zorder=5,
                    transform=ax.get_xaxis_transform(), clip_on=False)
        ax.set_title(f"{m['task']}\nepisode {m['episode'] + 1}, on_change {m['on_change']}, "
                     f"{len(m.get('detections', []))} detected", fontsize=8)
        ax.set_xlabel("step of the episode")
        ax.set_ylabel("posterior mean")
        ax.grid(alpha=0.3)
    handles.append(Line2D([], [], color=palette.SWITCH, lw=4, alpha=0.35,
                          label=f"switch: {switched[0]['switch']}"))
    if any(m.get("detections") for m in switched):
        handles.append(Line2D([], [], color=palette.DETECTION, ls=":", lw=2, marker="v",
                              label="change detected"))
    palette.legend(fig, handles)
    fig.suptitle("Test latents around a switch" + (f": {about}" if about else ""), fontsize=10)
    return fig


def plot_switch_traces(lines: list[dict], every: int, path: Path, about: str | None = None
                       ) -> Path | None:
    """Write :func:`switch_traces_figure` to ``path``; ``None`` (nothing written) where no
    episode has a switch."""
    fig = switch_traces_figure(lines, every, about)
    return None if fig is None else palette.save(fig, path)
