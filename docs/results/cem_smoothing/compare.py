"""CEM's two smoothing rules on the cartpole's true model (docs/RESULTS.md).

``planner.smoothing`` "std" (the default) smooths the sampling std, "variance" smooths the
variance (PETS). This runs the oracle (the cpu preset's planner on each task's true dynamics
and reward, one particle) on 5 training tasks and 1 holdout task for seeds 0-2 with each rule
and writes ``compare.json``:

    python docs/results/cem_smoothing/compare.py      # about 2 minutes on one core
"""

from __future__ import annotations

import dataclasses
import json
import statistics
from pathlib import Path

import torch

from ghp_pyro.config import preset
from ghp_pyro.envs.families import get_family
from ghp_pyro.oracle import oracle_return

OUT = Path(__file__).with_name("compare.json")


def main() -> None:
    torch.set_num_threads(1)
    family = get_family("cartpole-swingup")
    tasks = family.split("train", 0)[:5] + family.split("holdout", 0)[:1]
    returns: dict[str, list[float]] = {}
    for rule in ("std", "variance"):
        returns[rule] = []
        for seed in (0, 1, 2):
            cfg = preset("cartpole-swingup", "cpu", seed=seed)
            cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, smoothing=rule))
            for task in tasks:
                # the training phase: done penalty 0
                ret = oracle_return(cfg, family, family.make_env(task), task, "train", None)
                returns[rule].append(round(ret, 3))
        print(f"{rule:>8}: mean {statistics.mean(returns[rule]):.2f} over {len(returns[rule])} "
              f"episodes (min {min(returns[rule]):.2f})")
    diffs = [v - s for s, v in zip(returns["std"], returns["variance"])]
    print(f"variance - std: mean {statistics.mean(diffs):+.2f}, "
          f"sd {statistics.stdev(diffs):.2f} over {len(diffs)} (seed, task) pairs")
    OUT.write_text(json.dumps({"tasks": [str(t) for t in tasks], "seeds": [0, 1, 2],
                               "returns": returns}, indent=1) + "\n")


if __name__ == "__main__":
    main()
