"""The table of the adaptation step-size check in docs/RESULTS.md, from the run directories here.

Each ``<structure>_seed<N>_m<M>`` directory is one fitted run (checkpoint left out), evaluated
for one episode per test task with ``adapt.lr_multiplier: M`` in its config.yaml. Prints, per
structure, split and multiplier, the first-episode oracle fraction (mean [95% bootstrap
interval] over (seed, task) pairs) and its paired difference from the default multiplier, 5;
then each latent model's paired difference from the Generalist (which has no latents, so the
multiplier does not change it), with the claims' verdict; last, the first-episode claims at
each multiplier with both intervals of ``ghp-pyro sweep`` (over (seed, task) pairs, and over
whole seeds: :func:`ghp_pyro.claims.seed_interval`).

    python docs/results/adapt_lr/table.py               # every seed here (0-9)
    python docs/results/adapt_lr/table.py --seeds 0-4   # the first five seeds
    python docs/results/adapt_lr/table.py --plot docs/results/adapt_lr/claims_lr.png
"""

import argparse
import json
import re
from pathlib import Path

from ghp_pyro import palette
from ghp_pyro.claims import bootstrap_interval, seed_interval, verdict
from ghp_pyro.files import load_yaml

DEFAULT = 5.0
# the claims tested on first test episodes: (a, b) is "a - b holds"
COMPARISONS = (("structured", "generalist"), ("joint", "generalist"), ("structured", "joint"))


def first_episodes(root: Path, seeds: set[int] | None = None
                   ) -> dict[tuple[str, str, float], dict[tuple[int, str], float]]:
    out: dict = {}
    for d in sorted(root.glob("*_seed*_m*")):
        structure, seed, mult = re.fullmatch(r"(\w+)_seed(\d+)_m([\d.]+)", d.name).groups()
        if seeds is not None and int(seed) not in seeds:
            continue
        for split in ("weak", "holdout"):
            for line in (d / "adapt" / f"eval_{split}" / "metrics.jsonl").read_text().splitlines():
                m = json.loads(line)
                if m["episode"] == 0 and m.get("oracle_fraction") is not None:
                    key = (structure, split, float(mult))
                    out.setdefault(key, {})[int(seed), m["task"]] = m["oracle_fraction"]
    return out


def main(root: Path, seeds: set[int] | None = None, plot: Path | None = None) -> None:
    values = first_episodes(root, seeds)
    print("| structure | split | lr multiplier | first episode | minus x5 [95% CI] | pairs |")
    print("|---|---|---|---|---|---|")
    for (structure, split, mult), v in sorted(values.items()):
        mean, lo, hi = bootstrap_interval(list(v.values()))
        diff = "-"
        if mult != DEFAULT:
            base = values[structure, split, DEFAULT]
            d_mean, d_lo, d_hi = bootstrap_interval([v[k] - base[k] for k in sorted(v)])
            diff = f"{d_mean:+.3f} [{d_lo:+.3f}, {d_hi:+.3f}]"
        print(f"| {structure} | {split} | {mult:g} | {mean:.3f} [{lo:.3f}, {hi:.3f}] | {diff} "
              f"| {len(v)} |")
    if not all(values.get(("generalist", split, DEFAULT)) for split in ("weak", "holdout")):
        return
    rows = claim_rows(values)
    print()
    print("| structure | split | lr multiplier | minus Generalist [95% CI] | pairs | verdict |")
    print("|---|---|---|---|---|---|")
    against_generalist = [r for r in rows if r["b"] == "generalist"]
    for r in sorted(against_generalist, key=lambda r: (r["a"], r["split"], r["mult"])):
        print(f"| {r['a']} | {r['split']} | {r['mult']:g} | {r['mean']:+.3f} [{r['lo']:+.3f}, "
              f"{r['hi']:+.3f}] | {r['pairs']} | {verdict(r['lo'], r['hi'])} |")
    print()
    print("| comparison | split | lr multiplier | difference [95% CI over pairs] | over seeds "
          "| pairs / seeds |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['a']} - {r['b']} | {r['split']} | {r['mult']:g} "
              f"| {r['mean']:+.3f} [{r['lo']:+.3f}, {r['hi']:+.3f}] {verdict(r['lo'], r['hi'])} "
              f"| [{r['seed_lo']:+.3f}, {r['seed_hi']:+.3f}] {r['seed_verdict']} "
              f"| {r['pairs']} / {r['seeds']} |")
    if plot is not None:
        plot_claim_rows(rows, plot, about_runs(root, seeds))
        print(f"\nwrote {plot}")


def claim_rows(values: dict) -> list[dict]:
    """Each comparison of :data:`COMPARISONS` per split and multiplier, paired by (seed, task)."""
    rows = []
    for a, b in COMPARISONS:
        for split in ("weak", "holdout"):
            for mult in sorted({m for s, sp, m in values if s == a and sp == split}):
                # the Generalist has no latents: its first episode is the same at every multiplier
                first = values[a, split, mult]
                second = values.get((b, split, DEFAULT if b == "generalist" else mult))
                if second is None:
                    continue
                diff = {k: first[k] - second[k] for k in sorted(set(first) & set(second))}
                mean, lo, hi = bootstrap_interval(list(diff.values()))
                seed_lo, seed_hi, seeds = seed_interval(diff)
                rows.append({"a": a, "b": b, "split": split, "mult": mult, "mean": mean,
                             "lo": lo, "hi": hi, "seed_lo": seed_lo, "seed_hi": seed_hi,
                             "seeds": seeds, "pairs": len(diff),
                             "seed_verdict": verdict(seed_lo, seed_hi, seeds)})
    return rows


def plot_claim_rows(rows: list[dict], path: Path, about: str = "") -> None:
    """One panel per split: each comparison's paired difference at each multiplier, its
    interval over pairs (thick) and over seeds (thin), coloured by the verdict over seeds
    (the same drawing and key as ``claims.png``)."""
    from matplotlib.lines import Line2D

    splits = ("weak", "holdout")
    height = max(sum(r["split"] == s for r in rows) for s in splits)
    fig, axes = palette.figure(1, 2, figsize=(11, 0.32 * height + 2.6))
    for ax, split in zip(axes[0], splits):
        mine = [r for r in rows if r["split"] == split]
        for y, r in enumerate(mine):
            col = palette.VERDICTS.get(r["seed_verdict"], palette.VERDICTS["inconclusive"])
            ax.plot([r["seed_lo"], r["seed_hi"]], [y, y], color=col, lw=1.2, zorder=3)
            ax.plot([r["lo"], r["hi"]], [y, y], color=col, lw=5, alpha=0.75,
                    solid_capstyle="butt")
            ax.plot(r["mean"], y, "o", color=palette.BLACK, ms=4, zorder=4)
        ax.axvline(0.0, color=palette.REFERENCE, lw=0.8)
        ax.set_yticks(range(len(mine)), [f"{r['a']} - {r['b']}, x{r['mult']:g} "
                                         f"({r['seeds']} seeds)" for r in mine], fontsize=8)
        ax.set_ylim(-0.6, len(mine) - 0.4)
        ax.invert_yaxis()
        ax.set_xlabel("paired difference a - b, first-episode oracle fraction", fontsize=8)
        ax.set_ylabel("comparison a - b, lr multiplier", fontsize=8)
        ax.set_title(f"{split} split", fontsize=9)
    key = [Line2D([], [], color=c, lw=5, alpha=0.75, label=f"verdict over seeds: {v}")
           for v, c in palette.VERDICTS.items()]
    key += [Line2D([], [], color=palette.GREY, lw=5, alpha=0.75,
                   label="thick: 95% bootstrap CI over (seed, task) pairs"),
            Line2D([], [], color=palette.GREY, lw=1.2, label="thin: 95% t-interval over seeds"),
            Line2D([], [], color=palette.BLACK, ls="none", marker="o", ms=4,
                   label="mean paired difference")]
    palette.legend(fig, key, where="below", ncols=3)
    fig.suptitle("First test episode at each adaptation step size (lr multiplier)"
                 + (f": {about}" if about else ""), fontsize=9)
    palette.save(fig, path, dpi=120)


def about_runs(root: Path, seeds: set[int] | None) -> str:
    """The title's words for the runs under ``root``: family, preset, seeds."""
    configs = [load_yaml((d / "config.yaml").read_text()) for d in sorted(root.glob("*_seed*_m*"))]
    configs = [c for c in configs if seeds is None or c["seed"] in seeds]
    return palette.describe(", ".join(sorted({c["env"] for c in configs})),
                            [c.get("preset") for c in configs], [c["seed"] for c in configs])


def _seed_range(text: str) -> set[int]:
    first, _, last = text.partition("-")
    return set(range(int(first), int(last or first) + 1))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", nargs="?", type=Path, default=Path(__file__).parent)
    parser.add_argument("--seeds", type=_seed_range, default=None,
                        help="a seed or a range like 0-4 (default: every seed in ROOT)")
    parser.add_argument("--plot", type=Path, default=None,
                        help="also draw the claims' table into this PNG")
    args = parser.parse_args()
    main(args.root, args.seeds, args.plot)
