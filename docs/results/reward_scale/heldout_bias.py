"""The reward net's error on transitions it never trained on, by the size of the true reward.

    python docs/results/reward_scale/heldout_bias.py RUN_DIR...

For each finished fit: its final nets and guide (the latents at the guide's medians), scored
on the run's last 10 episodes, which the final round planned and no training saw. The
transitions are binned by their true reward; per bin, the mean error (predicted minus true,
the members' mean prediction) and its root mean square. Training tasks only.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from ghp_pyro.adaptation import FittedRun
from ghp_pyro.buffer import EpisodeStore, ReplayBuffer
from ghp_pyro.checkpoint import load_checkpoint
from ghp_pyro.inference import transition_trace

BINS = ((0.0, 0.01), (0.01, 0.1), (0.1, 0.5), (0.5, 1.01))


@torch.no_grad()
def main(run_dirs: list[str]) -> None:
    torch.set_num_threads(1)
    print("| run | r in | transitions | mean error | rms error |")
    print("|---|---|---:|---:|---:|")
    for rd in run_dirs:
        run = FittedRun.load(rd, rewrites_summary=False)
        state = load_checkpoint(run.rd.checkpoint)
        files = state["buffer"]["episode_files"]
        tasks = [run.family.parse_task(s) for s in state["buffer"]["tasks"]]
        held = ReplayBuffer(run.family, tasks)
        for entry in files[-10:]:
            held.extend(load_checkpoint(EpisodeStore(run.rd.transitions).path(entry["episode"])))
        structure = run.learner.structure_for(tasks[0])
        node = transition_trace(structure, held, None, "posterior").nodes["reward"]
        predicted = node["fn"].mean.reshape(-1, len(held)).mean(0)
        true = held.reward.reshape(-1)
        for lo, hi in BINS:
            rows = (true >= lo) & (true < hi)
            if rows.any():
                err = predicted[rows] - true[rows]
                print(f"| {Path(rd).name} | [{lo}, {min(hi, 1.0)}) | {int(rows.sum())} | "
                      f"{float(err.mean()):+.4f} | {float(err.pow(2).mean().sqrt()):.4f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
