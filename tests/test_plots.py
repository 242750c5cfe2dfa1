"""Every figure the package draws, rendered from a smoke run: a title, labelled axes, a legend
that covers no plotted point and stays on the canvas; PEARL-N named so; the switch traces,
posteriors and toy figure as a reader needs them. And colours are chosen in
:mod:`ghp_pyro.palette` alone."""

from __future__ import annotations

import ast
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from matplotlib.collections import PathCollection
from matplotlib.container import ErrorbarContainer
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle
from matplotlib.text import Text

from ghp_pyro import palette
from ghp_pyro.cli.main import main
from ghp_pyro.latent_plots import posterior_sites, switch_traces_figure
from ghp_pyro.plots import check_plot_inputs, run_figures
from ghp_pyro.saved_runs import load_posterior_run

ROOT = Path(__file__).resolve().parents[1]
HOLDOUT_TASK = "pole_length=0.7,action_scale=1.0,goal_x=0.5"
SWITCH = "6:goal_x=-1.0"


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def saved(_smoke_fit, tmp_path_factory) -> tuple[Path, dict]:
    """The smoke fit (a copy), adapted on the holdout split and, on one task, with a switch;
    and the figures the commands saved, by file name."""
    from matplotlib.figure import Figure

    run = tmp_path_factory.mktemp("plots") / "run"
    shutil.copytree(_smoke_fit, run)
    figures, save = {}, Figure.savefig

    def keep(fig, path, *args, **kwargs):
        figures[Path(path).name] = fig
        return save(fig, path, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Figure, "savefig", keep)
        assert invoke("adapt", "--run-dir", run, "--quiet").exit_code == 0
        r = invoke("adapt", "--run-dir", run, "--task", HOLDOUT_TASK, "--switch", SWITCH,
                   "--on-change", "reset", "--quiet")
    assert r.exit_code == 0, r.output
    return run, figures


@pytest.fixture(scope="module")
def adapted(saved) -> Path:
    return saved[0]


def _as(run: Path, root: Path, structure: str, seed: int, offset: float) -> Path:
    """A copy of ``run`` filed as another structure and seed, its returns moved by
    ``offset``, with an evaluation's two splits (the holdout adaptation's lines)."""
    copy = root / f"{structure}_seed{seed}"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("checkpoint.pt", "transitions"))
    config = yaml.safe_load((copy / "config.yaml").read_text())
    config.update(structure=structure, seed=seed)
    (copy / "config.yaml").write_text(yaml.safe_dump(config))
    for metrics in copy.rglob("metrics.jsonl"):
        lines = [json.loads(x) for x in metrics.read_text().splitlines()]
        for i, m in enumerate(lines):
            m["return"] += offset + 0.1 * i
        metrics.write_text("".join(json.dumps(m) + "\n" for m in lines))
    for split in ("eval_weak", "eval_holdout"):
        shutil.copytree(copy / "adapt" / "holdout", copy / "adapt" / split)
    return copy


@pytest.fixture(scope="module")
def figures(adapted, tmp_path_factory) -> dict:
    """What ``ghp-pyro plot`` draws of the run beside a joint and a PEARL-N copy of it."""
    root = tmp_path_factory.mktemp("several")
    dirs = [_as(adapted, root, "structured", 0, 0.0), _as(adapted, root, "joint", 0, 1.0),
            _as(adapted, root, "pearl-wide", 0, 2.0), _as(adapted, root, "structured", 1, 0.5)]
    run = load_posterior_run([adapted])
    drawn = run_figures(check_plot_inputs(dirs), run, posterior_sites(run))
    assert set(drawn) == {"learning_curves.png", "model_diagnostics.png", "adaptation.png",
                          "posteriors.png", "claims.png"}
    return drawn


def _points(ax) -> np.ndarray:
    """Display coordinates of every line vertex, scatter point and bar top the axes shows."""
    found = []
    for line in ax.get_lines():
        if line.get_visible() and len(line.get_xydata()):
            found.append(line.get_transform().transform(line.get_xydata()))
    for c in ax.collections:
        if isinstance(c, PathCollection) and len(c.get_offsets()):
            found.append(c.get_offset_transform().transform(c.get_offsets()))
    for p in ax.patches:
        if isinstance(p, Rectangle) and p.get_height():
            found.append(ax.transData.transform([(p.get_x() + p.get_width() / 2,
                                                  p.get_y() + p.get_height())]))
    points = np.concatenate(found) if found else np.zeros((0, 2))
    points = points[np.isfinite(points).all(axis=1)]
    box = ax.get_window_extent()  # a point outside the axes is not drawn
    inside = ((points[:, 0] >= box.x0) & (points[:, 0] <= box.x1)
              & (points[:, 1] >= box.y0) & (points[:, 1] <= box.y1))
    return points[inside]


def _labelled(ax) -> list[tuple[str, Line2D]]:
    """``(label, line)`` of each labelled line of an axes, an error bar's by its data line."""
    out = [(line.get_label(), line) for line in ax.get_lines()
           if not line.get_label().startswith("_")]
    return out + [(c.get_label(), c.lines[0]) for c in ax.containers
                  if isinstance(c, ErrorbarContainer) and not c.get_label().startswith("_")]


def check_figure(fig) -> None:
    """A title; every axes with data labelled on both axes; each legend on the canvas,
    covering no plotted point; no ``pearl-wide`` anywhere."""
    fig.canvas.draw()
    titles = [fig._suptitle.get_text() if fig._suptitle else ""]
    titles += [ax.get_title() for ax in fig.axes]
    assert any(t.strip() for t in titles), "no title"
    drawn = [ax for ax in fig.axes if ax.has_data()]
    assert drawn
    for ax in drawn:
        assert ax.get_xlabel().strip() and ax.get_ylabel().strip(), ax.get_title()
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
    assert legends, "no legend"
    canvas = fig.bbox
    for legend in legends:
        box = legend.get_window_extent()
        assert (box.x0 >= canvas.x0 - 1 and box.y0 >= canvas.y0 - 1 and box.x1 <= canvas.x1 + 1
                and box.y1 <= canvas.y1 + 1), "a legend runs off the figure"
        for ax in drawn:
            points = _points(ax)
            covered = ((points[:, 0] > box.x0) & (points[:, 0] < box.x1)
                       & (points[:, 1] > box.y0) & (points[:, 1] < box.y1))
            assert not covered.any(), (f"the legend covers {covered.sum()} points of "
                                       f"{ax.get_title()!r}")
    words = " ".join(t.get_text() for t in fig.findobj(Text))
    assert "pearl-wide" not in words.lower() and "pearl" not in words.replace("PEARL", "")


def test_the_check_finds_a_legend_over_the_data():
    fig, axes = palette.figure(1, 1)
    ax = axes[0, 0]
    ax.plot([0, 1, 2], [0, 1, 2], color=palette.BLUE, label="a line through the middle")
    ax.set(xlabel="x", ylabel="y", title="t")
    ax.legend(loc="center")
    with pytest.raises(AssertionError, match="the legend covers 1 points"):
        check_figure(fig)


@pytest.mark.parametrize("name", ["learning_curves.png", "model_diagnostics.png",
                                  "adaptation.png", "posteriors.png", "claims.png"])
def test_the_plot_commands_figures_are_readable(figures, name):
    fig = figures[name]
    check_figure(fig)
    assert "cartpole-swingup, smoke preset" in fig._suptitle.get_text()
    if name != "posteriors.png":  # the runs' seeds (two), and the PEARL-N copy by its name
        assert "2 seeds (0, 1)" in fig._suptitle.get_text()
        assert "PEARL-N" in " ".join(t.get_text() for t in fig.findobj(Text))
    if name in ("learning_curves.png", "model_diagnostics.png", "adaptation.png"):
        assert "95% bootstrap CI" in fig._suptitle.get_text()
        colours = {label: line.get_color() for ax in fig.axes
                   for label, line in _labelled(ax)}
        assert colours == {"structured (2)": palette.METHODS["structured"],
                           "joint (1)": palette.METHODS["joint"],
                           "PEARL-N (1)": palette.METHODS["PEARL-N"]}


def test_the_claims_figure_explains_its_colours(figures):
    fig = figures["claims.png"]
    (key,) = fig.legends
    labels = [t.get_text() for t in key.get_texts()]
    assert [x for x in labels if x.startswith("verdict")] == [
        f"verdict over seeds: {v}" for v in ("holds", "inconclusive", "reversed")]
    bars = [p.get_facecolor()[:3] for p in fig.axes[0].patches]
    ticks = [t.get_text() for t in fig.axes[0].get_xticklabels()]
    assert ticks == ["structured", "joint", "PEARL-N"]
    expected = [palette.method_colour(s) for s in ("structured", "joint", "pearl-wide")]
    assert [tuple(round(c * 255) for c in b) for b in bars] == [
        tuple(int(h[i: i + 2], 16) for i in (1, 3, 5)) for h in expected]


def test_the_posteriors_show_every_dimension_of_every_site(figures, adapted):
    fig = figures["posteriors.png"]
    run = load_posterior_run([adapted])
    posterior = posterior_sites(run)
    site_axes = fig.axes[:len(posterior)]
    colours = palette.site_colours(posterior)
    for ax, (site, (loc, _)) in zip(site_axes, posterior.items()):
        dims = loc.shape[-1]
        assert site in ax.get_title() and len(ax.get_xticks()) == dims
        rows = [line for _, line in _labelled(ax)]
        assert rows and all(len(line.get_xdata()) == dims for line in rows)
        # a value each: shades of the site's colour, no two alike, a marker each
        shades = [line.get_color() for line in rows]
        assert len(set(shades)) == len(rows) and shades == palette.shades(colours[site],
                                                                          len(rows))
    assert len(set(colours.values())) == len(colours)


def _switched_lines(adapted: Path) -> list[dict]:
    (out,) = [p for p in (adapted / "adapt").iterdir() if "switch" in p.name]
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert all(m["switch"] == SWITCH for m in lines)
    # the detector finds nothing at the smoke budget; a detection at the switch's own step
    # is the case that hid under the switch line
    lines[0]["detections"] = [{"step": 6, "factor": "goal_x"}]
    return lines


def test_the_switch_traces_tell_dimensions_switch_and_detection_apart(adapted):
    lines = _switched_lines(adapted)
    fig = switch_traces_figure(lines, 5, "cartpole-swingup, smoke preset, 1 seed (0)")
    check_figure(fig)
    assert len(fig.legends) == 1 and not any(ax.get_legend() for ax in fig.axes)
    ax = fig.axes[0]
    verticals = [line for line in ax.get_lines() if len(set(line.get_xdata())) == 1]
    switch = next(v for v in verticals if v.get_color() == palette.SWITCH)
    detection = next(v for v in verticals if v.get_color() == palette.DETECTION
                     and v.get_linestyle() == ":")
    assert switch.get_xdata()[0] == detection.get_xdata()[0] == 6
    assert detection.get_zorder() > switch.get_zorder()  # drawn on top of it
    assert detection.get_linestyle() != switch.get_linestyle()
    traces = [line for line in ax.get_lines() if "[" in line.get_label()]
    by_site: dict[str, set] = {}
    for line in traces:
        site, _ = line.get_label().rsplit("[", 1)
        by_site.setdefault(site, set()).add((line.get_color(), str(line.get_linestyle())))
    dims = len(traces) // len(by_site)
    assert dims > 1 and all(len(styles) == dims for styles in by_site.values())
    assert len({c for styles in by_site.values() for c, _ in styles}) == len(by_site)
    legend_labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert f"switch: {SWITCH}" in legend_labels and "change detected" in legend_labels


def test_adapt_with_a_switch_writes_the_traces_with_the_runs_family(saved):
    fig = saved[1]["posterior_trace.png"]
    check_figure(fig)
    assert "cartpole-swingup, smoke preset, 1 seed (0)" in fig._suptitle.get_text()


def test_the_toy_figure_shows_the_true_values_above_the_means(tmp_path):
    import torch

    from ghp_pyro.toy import ToyConfig, run_toy
    from ghp_pyro.toy.plot import toy_figure

    torch.set_num_threads(1)
    result = run_toy(ToyConfig(episodes=3, move_episode=2, steps=3, random_steps=20,
                               population=10, particles=1, horizon=3, svi_steps=5),
                     progress=False)
    fig = toy_figure(result)
    check_figure(fig)
    bottom = fig.axes[len(result["tasks"])]
    lines = {line.get_label(): line for line in bottom.get_lines()}
    for name in ("action scale", "pole length", "goal x"):
        (mean,) = [v for k, v in lines.items() if name in k and k.endswith("mean")]
        (true,) = [v for k, v in lines.items() if name in k and k.endswith("true value")]
        assert true.get_zorder() > mean.get_zorder() and true.get_marker() not in ("", "None")
        assert true.get_drawstyle() == "steps-mid" and true.get_color() == mean.get_color()
    goal = [v for k, v in lines.items() if "goal x" in k and k.endswith("true value")][0]
    assert goal.get_ydata()[2] != goal.get_ydata()[1]  # the goal's jump, drawn


# Colours: the palette alone chooses them.
SCANNED = [p for top in ("ghp_pyro", "cli", "scripts", "docs/results")
           for p in sorted((ROOT / top).rglob("*.py"))
           if p != ROOT / "ghp_pyro" / "palette.py"]
COLOUR_KEYWORDS = {"color", "colour", "colors", "colours", "c", "facecolor", "edgecolor",
                   "facecolors", "edgecolors", "ecolor", "mfc", "mec", "markerfacecolor",
                   "markeredgecolor", "cmap", "colormap"}
COLOUR_TEXT = re.compile(r"^(#[0-9a-fA-F]{3,8}|tab:\w+|C\d|xkcd:.*)$")
#: matplotlib's colour names (a dict of them is a palette of its own)
NAMED_COLOURS = {"black", "white", "grey", "gray", "red", "green", "blue", "orange", "purple",
                 "brown", "pink", "olive", "cyan", "magenta", "yellow", "k", "r", "g", "b"}
PLOT_CALLS = {"plot", "semilogx", "semilogy", "loglog", "errorbar"}
#: a format string naming a colour, e.g. "k-", "ro", "--r"
FORMAT_COLOUR = re.compile(r"^[-.:,ov^<>1-4spP*hH+xXDd|_]*[bgrcmykw][-.:,ov^<>1-4spP*hH+xXDd|_]*$")


def _literal(value: ast.expr) -> bool:
    """A colour written out: a string (but ``"none"``), a number, an f-string, or a list,
    tuple, comprehension or conditional of them (a variable or a palette name is none)."""
    if isinstance(value, ast.Constant):
        return value.value != "none" and isinstance(value.value, (str, int, float))
    if isinstance(value, ast.JoinedStr):
        return True
    if isinstance(value, (ast.List, ast.Tuple, ast.Set)):
        return any(_literal(e) for e in value.elts)
    if isinstance(value, (ast.ListComp, ast.GeneratorExp)):
        return _literal(value.elt)
    if isinstance(value, ast.IfExp):
        return _literal(value.body) or _literal(value.orelse)
    return False


def _colour_choices(path: Path, root: Path = ROOT) -> list[str]:
    """Each colour ``path`` picks itself, ``file:line: what``, in line order."""
    found = []
    for node in sorted(ast.walk(ast.parse(path.read_text())),
                       key=lambda n: getattr(n, "lineno", 0)):
        where = f"{path.relative_to(root)}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.keyword) and node.arg in COLOUR_KEYWORDS:
            if _literal(node.value) or node.arg in ("cmap", "colormap"):
                found.append(f"{where}: {node.arg}={ast.unparse(node.value)}")
        elif isinstance(node, ast.Dict) and any(
                isinstance(v, ast.Constant) and isinstance(v.value, str)
                and v.value.lower() in NAMED_COLOURS for v in node.values):
            found.append(f"{where}: a dict of colour names")
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if COLOUR_TEXT.match(node.value):
                found.append(f"{where}: {node.value!r}")
        elif isinstance(node, ast.Attribute) and node.attr in ("get_cmap", "colormaps"):
            found.append(f"{where}: {node.attr}")
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr in PLOT_CALLS):
            found += [f"{where}: format {a.value!r}" for a in node.args
                      if isinstance(a, ast.Constant) and isinstance(a.value, str)
                      and FORMAT_COLOUR.match(a.value)]
    return found


def test_no_module_but_the_palette_picks_a_colour():
    assert len(SCANNED) > 10 and ROOT / "ghp_pyro" / "plots.py" in SCANNED
    found = [f for path in SCANNED for f in _colour_choices(path)]
    assert not found, "colours chosen outside ghp_pyro/palette.py:\n" + "\n".join(found)


def test_the_colour_scan_sees_each_way_of_picking_one(tmp_path):
    source = tmp_path / "bad.py"
    source.write_text('ax.plot(x, y, color="red")\nax.plot(x, y, "k--")\n'
                      'ax.bar(x, y, color=[f"C{i}" for i in r])\nc = "#1f77b4"\n'
                      'plt.get_cmap("tab10")\nax.plot(x, y, "o-", color=palette.BLUE)\n'
                      'ax.plot(x, y, mfc="none", color=colour)\n'
                      'C = {"holds": "green"}\n'
                      'ax.plot(x, y, color=palette.VERDICTS.get(c["v"], palette.GREY))\n')
    found = _colour_choices(source, tmp_path)
    assert [f.split(":")[1] for f in found] == ["1", "2", "3", "4", "5", "8"]
