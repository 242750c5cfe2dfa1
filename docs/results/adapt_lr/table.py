"""The table of the adaptation step-size check in docs/RESULTS.md, from the run directories here.

Each ``<structure>_seed<N>_m<M>`` directory is one fitted run (checkpoint left out), evaluated
for one episode per test task with ``adapt.lr_multiplier: M`` in its config.yaml. Prints, per
structure, split and multiplier, the first-episode oracle fraction (mean [95% bootstrap
interval] over (seed, task) pairs) and its paired difference from the default multiplier, 5;
then each latent model's paired difference from the Generalist (which has no latents, so the
multiplier does not change it), with the claims' verdict.

    python docs/results/adapt_lr/table.py
"""

import json
import re
import sys
from pathlib import Path

from ghp_pyro.claims import verdict
from ghp_pyro.plots import bootstrap_interval

DEFAULT = 5.0


def first_episodes(root: Path) -> dict[tuple[str, str, float], dict[tuple[int, str], float]]:
    out: dict = {}
    for d in sorted(root.glob("*_seed*_m*")):
        structure, seed, mult = re.fullmatch(r"(\w+)_seed(\d+)_m([\d.]+)", d.name).groups()
        for split in ("weak", "holdout"):
            for line in (d / "adapt" / f"eval_{split}" / "metrics.jsonl").read_text().splitlines():
                m = json.loads(line)
                if m["episode"] == 0 and m.get("oracle_fraction") is not None:
                    key = (structure, split, float(mult))
                    out.setdefault(key, {})[int(seed), m["task"]] = m["oracle_fraction"]
    return out


def main(root: Path) -> None:
    values = first_episodes(root)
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
    generalist = {split: values.get(("generalist", split, DEFAULT))
                  for split in ("weak", "holdout")}
    if not all(generalist.values()):
        return
    print()
    print("| structure | split | lr multiplier | minus Generalist [95% CI] | pairs | verdict |")
    print("|---|---|---|---|---|---|")
    for (structure, split, mult), v in sorted(values.items()):
        if structure == "generalist":
            continue
        shared = sorted(set(v) & set(generalist[split]))
        d_mean, d_lo, d_hi = bootstrap_interval([v[k] - generalist[split][k] for k in shared])
        print(f"| {structure} | {split} | {mult:g} | {d_mean:+.3f} [{d_lo:+.3f}, {d_hi:+.3f}] "
              f"| {len(shared)} | {verdict(d_lo, d_hi)} |")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent)
