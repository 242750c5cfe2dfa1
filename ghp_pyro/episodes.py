"""Episodes and seeds: what every experiment of ghp-pyro shares.

An :class:`Episode` holds one episode's transitions; :func:`play` runs one on any Gymnasium env
with any policy (the fit, adaptation, the oracle, PEARL and the toy all act through it). Every
random draw of a run derives from ``(run seed, purpose, index)`` (:func:`seed_for`), never from
history, so a run resumed after episode k draws exactly what an uninterrupted run draws.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import pyro
import torch

if TYPE_CHECKING:
    from ghp_pyro.buffer import ReplayBuffer
    from ghp_pyro.envs.families import Task, TaskFamily

# One table for every kind of run, so that runs of different kinds share the seeds of the
# purposes they share (PEARL's oracle episodes are the fit's).
# (train: a round's ELBO noise and guide draws; bootstrap: its minibatches, a stream apart;
# detector: the change detector's latent draws, apart from the agent's)
_PURPOSES = {"episode": 0, "train": 1, "adapt": 2, "oracle": 3, "init": 4, "tasks": 5,
             "bootstrap": 6, "detector": 7}
#: The ``adapt`` index of a Specialist's fresh weights at test time.
FRESH_WEIGHTS_INDEX = 999
#: ``adapt`` indices per test task: task ``i``'s episodes start at ``i * TEST_TASK_STRIDE``.
TEST_TASK_STRIDE = 1000


def adapt_episode_index(task_index: int, episode: int) -> int:
    """The ``adapt`` index of the seed a test task's env is reset with in ``episode`` (the
    global stream of a test episode is ``adapt`` at the episode's own number)."""
    return task_index * TEST_TASK_STRIDE + episode


def seed_for(cfg: Any, purpose: str, index: int) -> int:
    """The seed of draw ``index`` for ``purpose`` (a key of the table above) in the run
    seeded ``cfg.seed``."""
    return (cfg.seed * 1_000_003 + _PURPOSES[purpose] * 100_003 + index) % (2**31)


def reseed(seed: int) -> None:
    pyro.set_rng_seed(seed)  # python, numpy and torch


@dataclass
class Progress:
    """Progress reporting hooks (the CLI passes tqdm bars; tests pass nothing)."""

    start: Callable[[int, int, str], None] = lambda total, done, desc: None
    advance: Callable[[dict], None] = lambda line: None
    close: Callable[[], None] = lambda: None


@dataclass
class Episode:
    """The transitions of one episode, and the env's ``info`` of each step."""

    obs: list[np.ndarray] = field(default_factory=list)
    act: list[np.ndarray] = field(default_factory=list)
    next_obs: list[np.ndarray] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)
    info: list[dict] = field(default_factory=list)
    terminated: bool = False

    @property
    def ret(self) -> float:
        return float(sum(self.reward))

    def __len__(self) -> int:
        return len(self.reward)

    def reward_parts(self) -> dict[str, float]:
        """The return split into the parts the env reports in ``info`` as ``reward_<part>``
        (the Ant envs: ``forward``, the velocity along the task's direction; ``ctrl``;
        ``survive``), summed over the episode; empty for an env that reports none."""
        names = [k for k in (self.info[0] if self.info else {}) if k.startswith("reward_")]
        return {k.removeprefix("reward_"): round(float(sum(i[k] for i in self.info)), 4)
                for k in names}

    def add_to(self, buffer: ReplayBuffer, task: Task) -> None:
        if len(self):
            buffer.add(task, np.stack(self.obs), np.stack(self.act), np.stack(self.next_obs),
                       np.asarray(self.reward))

    def tensors(self) -> dict[str, torch.Tensor]:
        """``obs``, ``act``, ``next_obs`` and ``reward`` as float32 tensors."""
        def f32(rows) -> torch.Tensor:
            return torch.as_tensor(np.asarray(rows), dtype=torch.float32)

        return {"obs": f32(np.stack(self.obs)), "act": f32(np.stack(self.act)),
                "next_obs": f32(np.stack(self.next_obs)), "reward": f32(self.reward)}


#: A policy for tasks in lockstep: ``(obs [A, ds], active [A]) -> actions [A, da]``, where
#: ``active`` are the indices (into the envs) of the tasks still running.
TaskPolicy = Callable[[np.ndarray, list[int]], np.ndarray]


def play_tasks(
    envs: Sequence[gym.Env],
    policy: TaskPolicy | None,
    steps: int,
    seeds: Sequence[int],
    reset_options: Sequence[dict | None] | None = None,
    on_step: Callable[[list[Episode], list[int]], None] | None = None,
) -> list[Episode]:
    """One episode of at most ``steps`` steps on each of ``envs``, stepped together: every step
    the policy acts on all tasks still running, and a task whose episode ends (terminated or
    truncated) drops out. ``policy=None`` acts uniformly at random (each env's own draws).

    :param seeds: each env's reset (and action-space) seed.
    :param reset_options: passed to each ``env.reset`` (a family's task settings).
    :param on_step: called after every step with all episodes so far and the indices of the
        tasks that stepped.
    """
    options = list(reset_options) if reset_options is not None else [None] * len(envs)
    obs = []
    for env, seed, opts in zip(envs, seeds, options, strict=True):
        first, _ = env.reset(seed=seed, options=opts)
        env.action_space.seed(seed)
        obs.append(first)
    episodes = [Episode() for _ in envs]
    active = list(range(len(envs)))
    for _ in range(steps):
        if not active:
            break
        if policy is None:
            actions = [envs[i].action_space.sample() for i in active]
        else:
            actions = list(policy(np.stack([obs[i] for i in active]), active))
        running = []
        for i, action in zip(active, actions, strict=True):
            env, episode = envs[i], episodes[i]
            action = np.asarray(action, dtype=np.float32).reshape(env.action_space.shape)
            next_obs, reward, terminated, truncated, info = env.step(action)
            episode.obs.append(obs[i])
            episode.act.append(action)
            episode.next_obs.append(next_obs)
            episode.reward.append(float(reward))
            episode.info.append(info)
            obs[i] = next_obs
            if terminated or truncated:
                episode.terminated = bool(terminated)
            else:
                running.append(i)
        if on_step is not None:
            on_step(episodes, active)
        active = running
    return episodes


def play(
    env: gym.Env,
    policy: Callable[[np.ndarray], np.ndarray] | None,
    steps: int,
    seed: int,
    reset_options: dict | None = None,
    on_step: Callable[[Episode], None] | None = None,
) -> Episode:
    """One episode of at most ``steps`` steps on one env (:func:`play_tasks` of one task);
    ``policy=None`` acts uniformly at random.

    :param reset_options: passed to ``env.reset`` (a family's task settings).
    :param on_step: called after every step with the episode so far.
    """
    task_policy = None if policy is None else (lambda obs, active: [policy(obs[0])])
    step_hook = None if on_step is None else (lambda episodes, active: on_step(episodes[0]))
    return play_tasks([env], task_policy, steps, [seed], [reset_options], step_hook)[0]


def run_tasks(
    envs: Sequence[gym.Env],
    family: TaskFamily,
    tasks: Sequence[Task],
    policy: TaskPolicy | None,
    steps: int,
    seeds: Sequence[int],
    on_step: Callable[[list[Episode], list[int]], None] | None = None,
) -> list[Episode]:
    """One episode on each of ``tasks`` of ``family``, in lockstep (see :func:`play_tasks`)."""
    return play_tasks(envs, policy, steps, seeds, [family.reset_options(t) for t in tasks],
                      on_step)


def run_episode(
    env: gym.Env,
    family: TaskFamily,
    task: Task,
    policy: Callable[[np.ndarray], np.ndarray] | None,
    steps: int,
    seed: int,
    on_step: Callable[[Episode], None] | None = None,
) -> Episode:
    """One episode on ``task`` of ``family`` (see :func:`play`)."""
    return play(env, policy, steps, seed, family.reset_options(task), on_step)


def env_dims(env: gym.Env) -> tuple[int, int]:
    """The sizes of ``env``'s observations and actions."""
    return int(env.observation_space.shape[0]), int(env.action_space.shape[0])
