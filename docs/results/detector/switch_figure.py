"""The posterior traces of one adaptation's switched episodes, from its committed files.

    python docs/results/detector/switch_figure.py ADAPTATION_DIR OUT.png

e.g. the README's ``docs/switch.png`` from ``docs/results/detector/log_reward_runs/seed3/adapt/``
``weak_switch-2@50-goal_x-0.0_factor_cusum_threshold-750``.

The same figure ``ghp-pyro adapt --switch ...`` draws as ``posterior_trace.png`` beside its
``metrics.jsonl``: the run's ``config.yaml`` (two folders up) gives the steps between looks and
the title's family, preset and seed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ghp_pyro.config import Config
from ghp_pyro.latent_plots import plot_switch_traces
from ghp_pyro.palette import describe


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("adaptation", type=Path, help="an adapt/<split>_<schedule>/ folder")
    parser.add_argument("out", type=Path, help="the PNG to write")
    args = parser.parse_args()
    cfg = Config.load(args.adaptation.parent.parent / "config.yaml")
    lines = [json.loads(line) for line in
             (args.adaptation / "metrics.jsonl").read_text().splitlines() if line.strip()]
    split = args.adaptation.name.split("_")[0]
    about = f"{describe(cfg.env, [cfg.preset], [cfg.seed])}, {split}"
    if plot_switch_traces(lines, cfg.adapt.every, args.out, about=about) is None:
        raise SystemExit(f"{args.adaptation}: no episode with a switch")
    print(args.out)


if __name__ == "__main__":
    main()
