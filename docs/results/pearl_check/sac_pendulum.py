"""PEARL's SAC core on a task with published behaviour: Gymnasium's ``Pendulum-v1``.

    python docs/results/pearl_check/sac_pendulum.py [--steps 20000] [--reward-scale 5] [--seed 0]

The learner is ghp-pyro's PEARL learner itself (``PearlLearner``: SAC in its first form, twin
Q nets, V with a Polyak target, a tanh-Gaussian policy, the entropy set by the reward scale)
on one task, the encoder fed that task's own transitions as context, so that the task latent
carries nothing and what is tested is the SAC update. One gradient step per environment step
after 1,000 uniformly random steps, as common SAC benchmarks do; actions in [-1, 1] scaled to
the pendulum's [-2, 2]; 200-step episodes. SAC is reported to reach about -150 to -200 within
20,000 steps here. Prints the return of every episode and the mean of the last ten.
"""

import argparse
import dataclasses
import json
import time

import gymnasium as gym
import numpy as np
import torch

from ghp_pyro.baselines.pearl.buffers import TaskBuffers, context_of
from ghp_pyro.baselines.pearl.config import PearlConfig
from ghp_pyro.baselines.pearl.learner import PearlLearner


def main(steps: int, reward_scale: float, seed: int, hidden: tuple[int, ...]) -> dict:
    torch.manual_seed(seed)
    np.random.seed(seed)
    cfg = dataclasses.replace(PearlConfig(), reward_scale=reward_scale, hidden=hidden,
                              encoder_hidden=(64, 64), meta_batch=1, batch_size=256,
                              context_batch=64)
    env = gym.make("Pendulum-v1")
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    scale = float(env.action_space.high[0])
    learner = PearlLearner(cfg, obs_dim, act_dim)
    replay = TaskBuffers(1, obs_dim, act_dim, steps)
    obs, _ = env.reset(seed=seed)
    returns, ret, start = [], 0.0, time.perf_counter()
    task = torch.zeros(1, dtype=torch.long)
    z = learner.prior()[0]
    for t in range(steps):
        if t < 1000:
            act = np.random.uniform(-1, 1, act_dim).astype(np.float32)
        else:
            act = learner.act(obs, z)
        next_obs, reward, terminated, truncated, _ = env.step(act * scale)
        replay.add(0, obs[None], act[None], np.array([reward]), next_obs[None],
                   np.array([float(terminated)]))
        ret += float(reward)
        obs = next_obs
        if t >= 1000:
            batch = replay.sample(task, cfg.batch_size)
            ctx = context_of(replay.sample(task, cfg.context_batch), cfg.use_next_obs_in_context)
            learner.update(batch, ctx)
        if terminated or truncated:
            returns.append(ret)
            print(f"step {t + 1}: episode {len(returns)} return {ret:.1f}", flush=True)
            obs, ret = env.reset()[0], 0.0
            if t >= 1000:  # a fresh draw of the (uninformative) task latent per episode
                context = context_of(replay.sample(task, cfg.context_batch),
                                     cfg.use_next_obs_in_context)[0]
                z = learner.sample_z(*learner.posterior(context))
    out = {"steps": steps, "reward_scale": reward_scale, "seed": seed, "hidden": list(hidden),
           "returns": [round(r, 1) for r in returns],
           "last_10_mean": round(float(np.mean(returns[-10:])), 1),
           "wall_s": round(time.perf_counter() - start, 1), "threads": torch.get_num_threads()}
    print(json.dumps({k: v for k, v in out.items() if k != "returns"}))
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--reward-scale", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hidden", default="256,256")
    p.add_argument("--json", default=None, help="write the result here")
    a = p.parse_args()
    result = main(a.steps, a.reward_scale, a.seed, tuple(int(x) for x in a.hidden.split(",")))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=1)
