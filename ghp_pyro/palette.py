"""How every figure looks: each colour, a method's name and a figure's frame, chosen here once.

Every figure the package or a script draws takes its colours from this module (a test scans
the sources for any other): a method, a latent factor or a reference line has one colour in
all of them. The colours are Okabe and Ito's colour-blind-safe qualitative palette ("Color
Universal Design", 2008), a user's own structures and extra latent sites then taking Paul
Tol's muted ones, which stay apart from them in lightness or hue.

============  ==========  =====================================================
name          colour      where
============  ==========  =====================================================
structured    vermillion  every method's curve, bar or line (:data:`METHODS`)
joint         blue
generalist    green
specialist    purple
PEARL         orange
PEARL-N       sky blue    PEARL trained on the wide split (runs ``pearl-wide``)
oracle        black       the oracle's level (an oracle fraction of 1)
============  ==========  =====================================================

Latent factors have their own colours (:data:`FACTORS`, :func:`site_colours`), and a latent's
dimensions their own line styles (:func:`dim_style`); :data:`SWITCH`, :data:`DETECTION`,
:data:`RANDOM` and :data:`REFERENCE` mark a task's switch, a detected change, the random
policy's level and any other reference line. Matplotlib is imported only when a figure is made.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

BLACK = "#000000"
ORANGE = "#E69F00"
SKY_BLUE = "#56B4E9"
GREEN = "#009E73"  # Okabe-Ito's bluish green
YELLOW = "#F0E442"
BLUE = "#0072B2"
VERMILLION = "#D55E00"
PURPLE = "#CC79A7"  # Okabe-Ito's reddish purple
GREY = "#999999"
LIGHT_GREY = "#BBBBBB"
#: Paul Tol's muted colours, for what the table above has no colour for.
TOL_MUTED = ("#332288", "#44AA99", "#999933", "#CC6677", "#DDCC77", "#117733", "#AA4499")
WINE = "#882255"

#: Each method's colour, by its :func:`label`.
METHODS = {"structured": VERMILLION, "joint": BLUE, "generalist": GREEN,
           "specialist": PURPLE, "PEARL": ORANGE, "PEARL-N": SKY_BLUE, "oracle": BLACK}
#: How a run's structure is named in a legend, title or table a figure draws (run folders
#: keep their own names: ``pearl-wide``).
LABELS = {"pearl": "PEARL", "pearl-wide": "PEARL-N"}

#: The built-in families' latent factors (a site ``z_<factor>``; ``task``: a task's own).
FACTORS = {"pole_length": BLUE, "action_scale": ORANGE, "goal_x": GREEN,
           "direction": PURPLE, "leg": SKY_BLUE, "task": "#332288"}
#: The toy's hidden parameters, as the factors they are.
TOY_FACTORS = {"eta_a": "action_scale", "eta_l": "pole_length", "eta_x": "goal_x"}
_FREE_SITE_COLOURS = (BLUE, ORANGE, GREEN, PURPLE, SKY_BLUE, *TOL_MUTED)

#: Series that are no method, factor or reference: a study's variants (one method's
#: encoders, seeds, step sizes), in this order.
SERIES = (BLUE, ORANGE, GREEN, PURPLE, SKY_BLUE, VERMILLION, *TOL_MUTED)

ORACLE_LINE = METHODS["oracle"]  #: the oracle's level (an oracle fraction or score of 1)
SWITCH = BLACK  #: a task's switch (solid)
DETECTION = VERMILLION  #: a detected change (dotted, drawn over the switch)
RANDOM = GREY  #: the random policy's level
REFERENCE = GREY  #: a target, a threshold or zero
#: The claims' verdicts over seeds (the interval's colour).
VERDICTS = {"holds": BLACK, "inconclusive": LIGHT_GREY, "reversed": WINE}

#: A latent's dimensions, one line style each; beyond them a marker too.
DIM_STYLES = ("-", "--", ":", "-.", (0, (5, 1, 1, 1, 1, 1)), (0, (8, 2)), (0, (1, 3)),
              (0, (3, 1, 1, 1)))
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")

#: The intervals, named alike in every figure.
PAIRS_CI = "mean, 95% bootstrap CI over (seed, task) pairs"
SEEDS_CI = "mean, 95% t-interval over seeds"


def label(structure: str) -> str:
    """A structure's name in a figure: ``pearl-wide`` is ``PEARL-N``, ``pearl`` ``PEARL``."""
    return LABELS.get(structure, structure)


def method_colour(structure: str) -> str:
    """A method's colour (a run's structure or its :func:`label`); a user's structure gets
    one of Tol's muted colours by its name, the same in every figure."""
    name = label(structure)
    if name in METHODS:
        return METHODS[name]
    return TOL_MUTED[zlib.crc32(name.encode()) % len(TOL_MUTED)]


def method_order(structures: Iterable[str]) -> list[str]:
    """Structures in the order of :data:`METHODS` (a legend's), a user's after them by name."""
    order = list(METHODS)
    return sorted(structures, key=lambda s: (order.index(label(s)) if label(s) in order
                                             else len(order), label(s)))


def factor_of(site: str) -> str:
    """The factor a latent site stands for: ``z_goal_x`` -> ``goal_x``, ``eta_x`` ->
    ``goal_x``; any other name is its own."""
    return TOY_FACTORS.get(site, site.removeprefix("z_"))


def site_colours(sites: Iterable[str]) -> dict[str, str]:
    """A colour per latent site: a built-in factor's own, the others the free colours in
    order (all different while there are no more than 12 sites)."""
    sites = list(sites)
    out = {s: FACTORS[factor_of(s)] for s in sites if factor_of(s) in FACTORS}
    free = [c for c in _FREE_SITE_COLOURS if c not in out.values()]
    for k, site in enumerate(s for s in sites if s not in out):
        out[site] = free[k % len(free)]
    return out


def dim_style(d: int) -> dict[str, Any]:
    """The line style of a latent's dimension ``d`` (``ls`` and, past the styles, a marker)."""
    style = {"ls": DIM_STYLES[d % len(DIM_STYLES)]}
    if d >= len(DIM_STYLES):
        style.update(marker=MARKERS[(d // len(DIM_STYLES) - 1) % len(MARKERS)], ms=3)
    return style


def shades(colour: str, n: int) -> list[str]:
    """``n`` shades of ``colour``, light to dark (a plated site's values in its colour)."""
    rgb = [int(colour[i: i + 2], 16) / 255 for i in (1, 3, 5)]
    out = []
    for k in range(n):
        t = k / (n - 1) if n > 1 else 0.5
        light, dark = [c + 0.55 * (1 - c) for c in rgb], [0.6 * c for c in rgb]
        mix = [a + t * (b - a) for a, b in zip(light, dark)]
        out.append("#" + "".join(f"{round(255 * c):02X}" for c in mix))
    return out


def describe(env: str | None, presets: Iterable[str | None] = (), seeds: Iterable[int] = (),
             budget: str | None = None) -> str:
    """What a title says of the runs it draws: ``cartpole-swingup, cpu preset, 4 seeds
    (0-3)``; a part the runs do not record is left out."""
    parts = [env] if env else []
    named = sorted({p for p in presets if p})
    if named:
        parts.append("/".join(named) + (" presets" if len(named) > 1 else " preset"))
    if budget:
        parts.append(budget)
    seeds = sorted(set(seeds))
    if seeds:
        listed = (f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 2 and seeds == list(
            range(seeds[0], seeds[-1] + 1)) else ", ".join(map(str, seeds)))
        parts.append(f"{len(seeds)} seed{'s' if len(seeds) > 1 else ''} ({listed})")
    return ", ".join(parts)


def figure(rows: int = 1, cols: int = 1, figsize: tuple[float, float] = (6, 4), **kwargs):
    """A figure and its axes (a ``rows x cols`` array), laid out by matplotlib's constrained
    layout so that a legend put outside the axes (:func:`legend`) gets its own room. No pyplot:
    nothing global, and a figure nobody keeps is freed."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False, **kwargs)
    return fig, axes


def legend(fig, handles: list | None = None, where: str = "right", **kwargs):
    """One legend for the whole figure, outside every axes (``where``: ``right`` or
    ``below``), so that it covers no data; by default of every labelled artist, each label
    once."""
    if handles is None:
        seen = {}
        for ax in fig.axes:
            for h, text in zip(*ax.get_legend_handles_labels()):
                seen.setdefault(text, h)
        handles = [h for h in seen.values()]
        kwargs.setdefault("labels", list(seen))
    loc = {"right": "outside right center", "below": "outside lower center"}[where]
    if where == "below":
        kwargs.setdefault("ncols", min(4, max(1, len(handles))))
    kwargs.setdefault("fontsize", 8)
    return fig.legend(handles=handles, loc=loc, **kwargs)


def compact(value: float) -> str:
    """A number of steps as a tick says it: ``500``, ``20k``, ``1.5M``."""
    for scale, suffix in ((1e6, "M"), (1e3, "k")):
        if abs(value) >= scale:
            return f"{value / scale:g}{suffix}"
    return f"{value:g}"


def steps_axis(ax, log: bool = True) -> None:
    """An x axis of environment steps: on a log scale ticks at 1, 2 and 5 of each power of
    ten, labelled compactly (``2k``) so that neighbouring labels never run together."""
    from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter

    if log:
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_minor_formatter(NullFormatter())
    else:
        ax.xaxis.set_major_locator(MaxNLocator(6))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: compact(v)))


def save(fig, path: Path | str, dpi: int = 120) -> Path:
    """Write a figure (its folder created); its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
