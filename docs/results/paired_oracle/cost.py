"""The cost of the paired oracle: one oracle episode per test episode.

    python docs/results/paired_oracle/cost.py RUN_DIR [SPLIT]

An episode's ``oracle_fraction`` is its return over the oracle's from the same start state, so
the oracle plans one episode (all of a split's tasks in lockstep) per test episode, where it
once planned one per task and run. On a fitted run (``cpu`` preset), in one process and on
one thread: the oracle's lockstep episode of the split's tasks from the first test episode's
start states (a private, empty cache), then the run's own first test episode on the split
(adaptation included; the oracle then comes from the cache), each per environment step.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

from ghp_pyro.adaptation import FittedRun
from ghp_pyro.episodes import adapt_episode_index, seed_for
from ghp_pyro.machine import cpu_model
from ghp_pyro.oracle import oracle_episodes


def main(run_dir: Path, split: str) -> None:
    torch.set_num_threads(1)
    os.environ["GHP_PYRO_CACHE"] = tempfile.mkdtemp()
    run = FittedRun.load(run_dir)
    cfg, family = run.cfg, run.family
    tasks = family.split(split, cfg.split_seed)
    starts = [seed_for(cfg, "adapt", adapt_episode_index(ti, 0)) for ti in range(len(tasks))]
    t0 = time.perf_counter()
    oracle = oracle_episodes(cfg, family, run.env, tasks, "test", None, start_seeds=starts)
    oracle_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    summary = run.adapt(split, episodes=1, out_name="paired_oracle_cost")
    agent_s = time.perf_counter() - t0
    shutil.rmtree(run.rd.adapt_dir("paired_oracle_cost"))
    shutil.rmtree(os.environ["GHP_PYRO_CACHE"])
    steps = cfg.loop.episode_steps
    print(f"{cpu_model()}, 1 thread, {cfg.preset} preset, {split} split ({len(tasks)} tasks)")
    print(f"oracle: one lockstep episode {oracle_s:.1f} s ({oracle_s / steps * 1000:.0f} ms per "
          f"step of {steps}); returns {[round(o['return'], 1) for o in oracle]}")
    print(f"agent: its first test episode {agent_s:.1f} s, adaptation included "
          f"(return {summary['return']}); the paired oracle adds "
          f"{oracle_s / agent_s:.0%} of it")


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        print(__doc__.splitlines()[2].strip(), file=sys.stderr)
        sys.exit(2)
    main(Path(sys.argv[1]), sys.argv[2] if len(sys.argv) == 3 else "weak")
