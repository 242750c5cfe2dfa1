"""Held-out NLL with the regularizers at their weight now, and divided by the ensemble size.

In the training loss each member's data weigh ``1/E`` (so that they count once against the
KL of the latents), while the weight decay and the log-variance bound penalty act on each
member at full weight: against a member's data they weigh ``E`` times what they would in a
PETS member's loss. This retrains the structured model from scratch on a finished fit's data,
once as the code does it and once with both regularizers divided by ``E``, holding out each
training task's last 100 transitions (its last episode), and prints the per-member NLL per
transition (``ghp_pyro.inference.member_nll``, posterior means of the latents).

Usage, from the repository root, on a finished ``cpu``-preset fit of the structured model::

    python docs/results/regularizers/heldout_nll.py runs/cartpole-swingup_structured_seed0 6000
"""

from __future__ import annotations

import sys
import time

import pyro
import torch

from ghp_pyro import nets
from ghp_pyro.buffer import EpisodeStore, ReplayBuffer
from ghp_pyro.config import Config
from ghp_pyro.envs.families import get_family
from ghp_pyro.inference import Trainer, member_nll
from ghp_pyro.models import load_structure

HELD_OUT_PER_TASK = 100


def split(buf: ReplayBuffer) -> tuple[ReplayBuffer, ReplayBuffer]:
    held = torch.zeros(len(buf), dtype=torch.bool)
    for i in range(len(buf.tasks)):
        rows = (buf.task_index == i).nonzero().squeeze(-1)
        held[rows[-HELD_OUT_PER_TASK:]] = True

    def part(mask: torch.Tensor) -> ReplayBuffer:
        return ReplayBuffer(buf.family, buf.tasks, buf.obs[mask], buf.act[mask],
                            buf.next_obs[mask], buf.reward[mask], buf.task_index[mask])

    return part(~held), part(held)


def main(run_dir: str, steps: int) -> None:
    torch.set_num_threads(1)
    cfg = Config.load(f"{run_dir}/config.yaml")
    state = torch.load(f"{run_dir}/checkpoint.pt", weights_only=True)
    family = get_family(cfg.env)
    train, held = split(EpisodeStore(f"{run_dir}/transitions").load(family, state["buffer"])[0])
    members = cfg.model.ensemble_size
    penalty = nets.GaussianEnsemble.logvar_bound_penalty
    obs_dim, act_dim = train.obs.shape[1], train.act.shape[1]
    print(f"{len(train)} training and {len(held)} held-out transitions, {steps} SVI steps")
    print("| regularizers | seed | held-out NLL | training NLL | mean max_logvar (dynamics) |")
    print("|---|---|---|---|---|")
    for divided in (False, True):
        for seed in (0, 1):
            pyro.clear_param_store()
            torch.manual_seed(seed)
            nets.GaussianEnsemble.logvar_bound_penalty = (
                (lambda net: penalty(net) / net.ensemble_size) if divided else penalty)
            try:
                structure = load_structure(cfg.structure)(
                    family, train.tasks, obs_dim, act_dim, cfg.model, name=f"s{int(divided)}{seed}")
                decay = cfg.train.weight_decay / (members if divided else 1)
                trainer = Trainer(structure, cfg.train.lr, decay, cfg.train.num_particles)
                start = time.perf_counter()
                trainer.fit(train, steps, cfg.train.batch_size,
                            torch.Generator().manual_seed(seed))
                wall = time.perf_counter() - start
            finally:
                nets.GaussianEnsemble.logvar_bound_penalty = penalty
            label = "divided by E" if divided else "as in the code"
            print(f"| {label} | {seed} | {member_nll(structure, held).mean():.3f} | "
                  f"{member_nll(structure, train).mean():.3f} | "
                  f"{structure.dynamics.max_logvar.mean():.2f} |  <!-- {wall:.0f} s -->",
                  flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
