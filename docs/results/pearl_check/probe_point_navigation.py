"""What the point-navigation PEARL's encoder knows: how much of the goal its
posterior means carry, from a state the check script saved.

    python docs/results/pearl_check/probe_point_navigation.py RESULT.json

For the 80 training goals, ``q(z | c)`` of 64 transitions of each goal's encoder buffer; for
the training and the 20 held-out goals, ``q(z | c)`` of the exploration episode of the test
protocol (one episode with ``z`` from the prior, the policy's mean acting). Prints
the R^2 of a least-squares linear map from the posterior means (with a constant) to the
goal's (x, y), fitted on the training goals and applied to both, and the mean posterior
standard deviation. R^2 near 1: the latent locates the goal; near 0 or below: it does not.
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch

from ghp_pyro.baselines.pearl.buffers import context_of
from ghp_pyro.baselines.pearl.point_navigation import (
    NUM_TRAIN,
    PointNavigationPearl,
    point_config,
)
from ghp_pyro.checkpoint import load_checkpoint
from ghp_pyro.episodes import reseed


def linear_map(z: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Least-squares coefficients from ``[z, 1]`` to ``target``."""
    return np.linalg.lstsq(np.hstack([z, np.ones((len(z), 1))]), target, rcond=None)[0]


def r_squared(z: np.ndarray, target: np.ndarray, coef: np.ndarray) -> float:
    predicted = np.hstack([z, np.ones((len(z), 1))]) @ coef
    residual = ((target - predicted) ** 2).sum()
    return float(1.0 - residual / ((target - target.mean(0)) ** 2).sum())


def main(path: str) -> None:
    result = json.load(open(path))
    state = load_checkpoint(Path(path).with_suffix(".pt"))
    keep = {"kind", "env", "tasks", "structure", "oracle_preset", "preset"}
    cfg = point_config(**{k: v for k, v in result["config"].items() if k not in keep})
    pearl = PointNavigationPearl(cfg, result.get("observe_goal", False))
    pearl.load_state_dict(state["pearl"])
    learner = pearl.learner
    reseed(0)
    train_means, train_sd = [], []
    for ti in range(NUM_TRAIN):
        batch = pearl.context.sample(torch.tensor([ti]), cfg.context_batch)
        loc, var = learner.posterior(context_of(batch, cfg.use_next_obs_in_context)[0])
        train_means.append(loc.numpy())
        train_sd.append(var.sqrt().mean().item())
    def after_exploration(goal_set: np.ndarray) -> tuple[np.ndarray, float]:
        means, sds = [], []
        for goal in goal_set:
            z = learner.sample_z(*learner.prior())
            episode = pearl._episode(goal, lambda o, z=z: learner.act(o, z, deterministic=True),
                                     0)
            loc, var = learner.posterior(context_of(episode.tensors(),
                                                    cfg.use_next_obs_in_context))
            means.append(loc.numpy())
            sds.append(var.sqrt().mean().item())
        return np.array(means), float(np.mean(sds))

    coef = linear_map(np.array(train_means), pearl.train_goals)
    explored_train, sd_train = after_exploration(pearl.train_goals)
    explored_test, sd_test = after_exploration(pearl.goals[NUM_TRAIN:])
    fitted = r_squared(np.array(train_means), pearl.train_goals, coef)
    print(f"iteration {state['iteration']}, R^2 of the map fitted on the training goals' "
          f"encoder buffers: on them {fitted:.3f}"
          f" (posterior sd {np.mean(train_sd):.3f}); after the exploration episode, training "
          f"goals {r_squared(explored_train, pearl.train_goals, coef):.3f} (sd {sd_train:.3f}), "
          f"held-out goals {r_squared(explored_test, pearl.goals[NUM_TRAIN:], coef):.3f} "
          f"(sd {sd_test:.3f})")


if __name__ == "__main__":
    main(sys.argv[1])
