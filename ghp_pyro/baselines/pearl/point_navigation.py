"""PEARL on 2-D point navigation with goals on a half circle: a task family PEARL is known to
solve, for checking the port before it is compared with anything.

The family is oyster's ``point-robot`` env with the goals of its ``sparse-point-robot``
(katerakelly/oyster, ``rlkit/envs/point_robot.py``), with the dense reward: a point starts at
the origin, each action moves it by at most 0.1 along each axis (actions in ``[-1, 1]``,
scaled by 0.1), and the reward is minus its distance to the goal. The 100 goals lie on the
unit half circle (angles ``linspace(0, pi, 100)``, shuffled with seed 1337 as oyster does);
the first 80 are trained on, the last 20 are held out. Episodes have 20 steps.

Goals are continuous, so this is not a :class:`~ghp_pyro.envs.families.TaskFamily` (whose
factors are discrete) and it runs its own short loop around the port's parts: the learner
(:class:`~ghp_pyro.baselines.pearl.learner.PearlLearner`), the buffers, and the collection
plan of a PEARL run (:func:`~ghp_pyro.baselines.pearl.pearl_run.collection_plan`). Its test
protocol is the run's: one exploration episode with ``z`` from the prior, then ``z`` from the
posterior of every transition seen in the task so far, with the policy's mean.

The score of an episode is ``(R - R_stay) / (R_oracle - R_stay)``: 0 for staying at the
origin, 1 for the best possible episode (:func:`oracle_return`: each axis moved as far toward
the goal as the action bound allows, which minimises every step's distance at once).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch

from ghp_pyro.baselines.pearl.buffers import TaskBuffers, context_of
from ghp_pyro.baselines.pearl.config import PearlConfig
from ghp_pyro.baselines.pearl.learner import PearlLearner
from ghp_pyro.baselines.pearl.pearl_run import buffer_posterior, collection_plan
from ghp_pyro.episodes import Episode, adapt_episode_index, play, reseed, seed_for

#: oyster's point robot: the largest move along an axis per step, and the episode length.
MAX_STEP = 0.1
EPISODE_STEPS = 20
NUM_GOALS, NUM_TRAIN = 100, 80


class PointNavigation(gym.Env):
    """A point on the plane moved toward a goal given in ``reset(options={"goal": (x, y)})``.

    :param observe_goal: append the goal to the observation (a diagnostic: the task is then
        in the state, and the policy needs no inference).
    """

    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def __init__(self, observe_goal: bool = False) -> None:
        self.observe_goal = observe_goal
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (4 if observe_goal else 2,),
                                                np.float32)
        self.goal = np.zeros(2, np.float32)
        self.position = np.zeros(2, np.float32)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.position, self.goal]) if self.observe_goal \
            else self.position.copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options and "goal" in options:
            self.goal = np.asarray(options["goal"], np.float32)
        self.position = np.zeros(2, np.float32)
        return self._obs(), {}

    def step(self, action):
        self.position = self.position + MAX_STEP * np.clip(action, -1.0, 1.0).astype(np.float32)
        reward = -float(np.linalg.norm(self.position - self.goal))
        return self._obs(), reward, False, False, {}


def goals() -> np.ndarray:
    """The 100 goals ``[100, 2]`` in oyster's order: the first 80 train, the last 20 test."""
    angles = np.linspace(0, np.pi, num=NUM_GOALS)
    out = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    np.random.RandomState(1337).shuffle(out)
    return out.astype(np.float32)


def oracle_return(goal: np.ndarray, steps: int = EPISODE_STEPS) -> float:
    """The best return on ``goal``: each axis moved as far toward it as the bound allows."""
    position, total = np.zeros(2), 0.0
    for _ in range(steps):
        position = position + np.clip(goal - position, -MAX_STEP, MAX_STEP)
        total -= float(np.linalg.norm(position - goal))
    return total


def score(episode_return: float, goal: np.ndarray, steps: int = EPISODE_STEPS) -> float:
    """``(R - R_stay) / (R_oracle - R_stay)``: 0 staying at the origin, 1 the best episode."""
    stay = -steps * float(np.linalg.norm(goal))
    return (episode_return - stay) / (oracle_return(goal, steps) - stay)


def point_config(**values) -> PearlConfig:
    """oyster's ``point-robot`` settings (``configs/point-robot.json`` over its defaults),
    in this port's terms, with ``values`` set over them.

    Collection in episodes of 20 steps: 200 initial steps per training task, then 5 tasks
    an iteration with 200 prior and 200 RL-only posterior steps; 1,000 gradient steps an
    iteration on meta-batches of 16 tasks x 256 transitions with 64 context transitions;
    reward scale 100, KL weight 0.1, discount 0.99, no ``s'`` in the context; 3 test
    episodes, the first exploring. The nets are oyster's 300 x 3 unless ``values`` say.
    """
    cfg = dataclasses.replace(
        PearlConfig(), preset="paper", oracle_preset=None, latent_dim=5,
        use_next_obs_in_context=False, reward_scale=100.0, kl_weight=0.1, discount=0.99,
        meta_batch=16, batch_size=256, context_batch=64, train_steps=1000,
        episode_steps=EPISODE_STEPS, initial_episodes=10, tasks_per_iteration=5,
        prior_episodes=10, posterior_episodes=0, extra_posterior_episodes=10,
        buffer_size=1_000_000, eval_episodes=3, exploration_episodes=1)
    cfg = dataclasses.replace(cfg, **values)
    cfg.__post_init__()
    return cfg


class PointNavigationPearl:
    """PEARL trained on the 80 training goals and tested on any goals.

    :param cfg: the settings (:func:`point_config`).
    :param observe_goal: let the nets see the goal (:class:`PointNavigation`): SAC on a
        goal-conditioned task, which separates the RL from the inference.
    """

    def __init__(self, cfg: PearlConfig, observe_goal: bool = False) -> None:
        self.cfg, self.env, self.goals = cfg, PointNavigation(observe_goal), goals()
        self.train_goals = self.goals[:NUM_TRAIN]
        obs_dim = self.env.observation_space.shape[0]
        reseed(seed_for(cfg, "init", 0))
        self.learner = PearlLearner(cfg, obs_dim, 2)
        self.replay = TaskBuffers(NUM_TRAIN, obs_dim, 2, cfg.buffer_size)
        self.context = TaskBuffers(NUM_TRAIN, obs_dim, 2, cfg.buffer_size)
        self.total_steps, self.episodes_done = 0, 0

    def state_dict(self) -> dict:
        """The learner, both buffers and the counters (to go on later)."""
        return {"learner": self.learner.state_dict(), "replay": self.replay.state_dict(),
                "context": self.context.state_dict(), "total_steps": self.total_steps,
                "episodes_done": self.episodes_done}

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` of the same settings."""
        self.learner.load_state_dict(state["learner"])
        self.replay.load_state_dict(state["replay"])
        self.context.load_state_dict(state["context"])
        self.total_steps, self.episodes_done = state["total_steps"], state["episodes_done"]

    def _episode(self, goal: np.ndarray, policy: Callable[[np.ndarray], np.ndarray],
                 seed: int) -> Episode:
        return play(self.env, policy, self.cfg.episode_steps, seed, {"goal": goal})

    def iteration(self, it: int) -> dict[str, float]:
        """One iteration: collect by the run's collection plan, then the gradient steps."""
        cfg, learner = self.cfg, self.learner
        returns = []
        for ti, phases, clear in collection_plan(cfg, it, NUM_TRAIN):
            if clear:
                self.context.clear(ti)
            for phase in phases:
                seed = seed_for(cfg, "episode", self.episodes_done)
                reseed(seed)
                if phase in ("initial", "prior"):
                    loc, var = learner.prior()
                else:
                    loc, var = buffer_posterior(learner, self.context, ti, cfg)
                z = learner.sample_z(loc, var)
                episode = self._episode(self.train_goals[ti],
                                        lambda o, z=z: learner.act(o, z), seed)
                self.replay.add_episode(ti, episode)
                if phase != "posterior_rl":
                    self.context.add_episode(ti, episode)
                self.total_steps += len(episode)
                self.episodes_done += 1
                returns.append(sum(episode.reward))
        reseed(seed_for(cfg, "train", it))
        losses = learner.train(self.replay, self.context, cfg.train_steps)
        return {"train_return": float(np.mean(returns)), **losses}

    @torch.no_grad()
    def test(self, goal: np.ndarray, seed: int) -> list[dict[str, float]]:
        """PEARL's test protocol on ``goal``: per episode its return, score and final distance."""
        cfg, learner = self.cfg, self.learner
        seen: list[torch.Tensor] = []
        out = []
        for ep in range(cfg.eval_episodes):
            reseed(seed + ep)
            if ep >= cfg.exploration_episodes and seen:
                loc, var = learner.posterior(torch.cat(seen))
            else:
                loc, var = learner.prior()
            z = learner.sample_z(loc, var)
            episode = self._episode(
                goal, lambda o, z=z: learner.act(o, z, deterministic=cfg.eval_deterministic),
                seed + ep)
            seen.append(context_of(episode.tensors(), cfg.use_next_obs_in_context))
            ret = float(sum(episode.reward))
            out.append({"return": ret, "score": score(ret, goal, cfg.episode_steps),
                        "final_distance": -episode.reward[-1]})
        return out

    def test_goals(self, goal_set: np.ndarray, seed_offset: int = 0) -> dict[str, list[float]]:
        """Means over ``goal_set`` per test episode: ``score``, ``return``, ``final_distance``."""
        rows = [self.test(g, seed_for(self.cfg, "adapt", adapt_episode_index(seed_offset + i, 0)))
                for i, g in enumerate(goal_set)]
        return {k: [float(np.mean([r[ep][k] for r in rows])) for ep in range(len(rows[0]))]
                for k in ("score", "return", "final_distance")}

