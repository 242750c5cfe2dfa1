"""The tables of the full-evaluation step-size check in docs/RESULTS.md, from the run
directories here.

Each ``<structure>_seed<N>_m<M>`` directory is one fitted run (checkpoint left out), evaluated
with ``evaluate --episodes 5`` and ``adapt.lr_multiplier: M`` in its config.yaml. Prints the
oracle fraction per test episode (mean over (seed, task) pairs) of each (structure,
multiplier, split); then, per episode and for the mean of the five, the paired difference of
the structured model at 50x from 5x and of each structured run from the Generalist (whose
multiplier changes nothing: it has no latents), with 95% bootstrap intervals over pairs and
over whole seeds.

    python docs/results/adapt_lr_full/table.py   # also writes adaptation_lr.png here
"""

import json
import re
import sys
from pathlib import Path

import numpy as np

from ghp_pyro import palette
from ghp_pyro.claims import bootstrap_interval, seed_interval, verdict
from ghp_pyro.files import load_yaml

Values = dict[tuple[int, str], float]


def episodes(root: Path) -> dict[tuple[str, str, float, int], Values]:
    """``(structure, split, multiplier, episode) -> {(seed, task): oracle fraction}``."""
    out: dict = {}
    for d in sorted(p for p in root.glob("*_seed*_m*") if p.is_dir()):
        structure, seed, mult = re.fullmatch(r"(\w+)_seed(\d+)_m([\d.]+)", d.name).groups()
        for split in ("weak", "holdout"):
            path = d / "adapt" / f"eval_{split}" / "metrics.jsonl"
            if not (d / "evaluation.json").exists():
                continue  # still running
            for line in path.read_text().splitlines():
                m = json.loads(line)
                if m.get("oracle_fraction") is not None:
                    key = (structure, split, float(mult), int(m["episode"]))
                    out.setdefault(key, {})[int(seed), m["task"]] = m["oracle_fraction"]
    return out


def episode_mean(values: dict, structure: str, split: str, mult: float, n_ep: int) -> Values:
    """Per (seed, task), the mean over the ``n_ep`` test episodes (pairs with all of them)."""
    cells = [values.get((structure, split, mult, e), {}) for e in range(n_ep)]
    keys = set.intersection(*(set(c) for c in cells)) if cells else set()
    return {k: float(np.mean([c[k] for c in cells])) for k in keys}


def difference(a: Values, b: Values) -> str:
    diff = {k: a[k] - b[k] for k in sorted(set(a) & set(b))}
    if not diff:
        return "- | - | -"
    mean, lo, hi = bootstrap_interval(list(diff.values()))
    s_lo, s_hi, seeds = seed_interval(diff)
    return (f"{mean:+.3f} [{lo:+.3f}, {hi:+.3f}] {verdict(lo, hi, len(diff))} | "
            f"[{s_lo:+.3f}, {s_hi:+.3f}] {verdict(s_lo, s_hi, seeds)} | {len(diff)} / {seeds}")


def main(root: Path) -> None:
    values = episodes(root)
    n_ep = 1 + max((k[3] for k in values), default=-1)
    print("| structure | split | lr multiplier | " + " | ".join(f"ep. {e + 1}" for e in range(n_ep))
          + " | mean | seeds |")
    print("|---|---|---|" + "---|" * (n_ep + 2))
    for structure, split, mult in sorted({k[:3] for k in values}):
        cells = [values.get((structure, split, mult, e), {}) for e in range(n_ep)]
        means = [np.mean(list(c.values())) if c else np.nan for c in cells]
        seeds = len({s for s, _ in cells[0]})
        print(f"| {structure} | {split} | {mult:g} | " + " | ".join(f"{m:.3f}" for m in means)
              + f" | {np.nanmean(means):.3f} | {seeds} |")
    print()
    print("| comparison | split | episode | difference [95% CI over pairs] | over seeds | "
          "pairs / seeds |")
    print("|---|---|---|---|---|---|")
    rows = [("structured 50x - 5x", ("structured", 50.0), ("structured", 5.0)),
            ("structured 5x - Generalist", ("structured", 5.0), ("generalist", 5.0)),
            ("structured 50x - Generalist", ("structured", 50.0), ("generalist", 5.0))]
    for split in ("weak", "holdout"):
        for name, (sa, ma), (sb, mb) in rows:
            for e in range(n_ep):
                a = values.get((sa, split, ma, e), {})
                b = values.get((sb, split, mb, e), {})
                print(f"| {name} | {split} | {e + 1} | {difference(a, b)} |")
            a, b = (episode_mean(values, s, split, m, n_ep) for s, m in ((sa, ma), (sb, mb)))
            print(f"| {name} | {split} | mean of {n_ep} | {difference(a, b)} |")


def plot(root: Path, out: Path) -> None:
    """Mean oracle fraction per test episode with 95% bootstrap intervals over pairs: a
    structure's colour, a line style per multiplier."""
    values = episodes(root)
    runs = sorted({k[:3] for k in values})
    mults = sorted({m for _, _, m in runs})
    fig, axes = palette.figure(1, 2, figsize=(11.5, 4.0), sharey=True)
    for ax, split in zip(axes[0], ("weak", "holdout")):
        for structure, s, mult in runs:
            if s != split:
                continue
            cells = [values[k] for k in sorted(values) if k[:3] == (structure, s, mult)]
            stats = np.array([bootstrap_interval(list(c.values())) for c in cells])
            x = np.arange(1, len(cells) + 1)
            label = "generalist" if structure == "generalist" else f"{structure} {mult:g}x"
            colour = palette.method_colour(structure)
            style = palette.DIM_STYLES[mults.index(mult) % len(palette.DIM_STYLES)]
            ax.plot(x, stats[:, 0], marker="o", color=colour, ls=style, label=label)
            ax.fill_between(x, stats[:, 1], stats[:, 2], color=colour, alpha=0.12, lw=0)
        ax.set_title(f"{split} split")
        ax.set_xlabel("test episode")
        ax.set_xticks(range(1, 6))
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("oracle fraction")
    axes[0, 1].set_ylabel("oracle fraction")
    palette.legend(fig, title="structure, lr multiplier")
    configs = [load_yaml((d / "config.yaml").read_text()) for d in sorted(root.glob("*_seed*_m*"))
               if d.is_dir()]
    about = palette.describe(", ".join(sorted({c["env"] for c in configs})),
                             [c.get("preset") for c in configs], [c["seed"] for c in configs])
    fig.suptitle(f"Adaptation step size over five test episodes: {about}\n"
                 f"({palette.PAIRS_CI})", fontsize=10)
    palette.save(fig, out, dpi=110)


if __name__ == "__main__":
    here = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent
    main(here)
    plot(here, here / "adaptation_lr.png")
