"""Acting by model-predictive control: an :class:`Agent` plans every step with a structure's
nets, each particle of the CEM planner with its own sample of the task's latents (TS-infinity,
Chua et al. 2018, as the GHP-MDP paper does), for all the tasks of a round in lockstep.

The planner's settings of a phase are chosen here and nowhere else: ``train`` plans with
``planner.done_penalty`` (0 in the paper's training episodes), ``test`` with
``adapt.done_penalty`` (-100 at test time).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch

from ghp_pyro.buffer import Context
from ghp_pyro.config import Config, ConfigError
from ghp_pyro.envs.families import Task, TaskFamily
from ghp_pyro.planning import CEMConfig, CEMPlanner, LearnedModel
from ghp_pyro.structure import Structure

PHASES = ("train", "test")


def done_penalty(cfg: Config, phase: str) -> float:
    """The done penalty a ``phase`` (``train`` or ``test``) plans with."""
    if phase not in PHASES:
        raise ValueError(f"unknown phase {phase!r}; valid: {', '.join(PHASES)}")
    return cfg.planner.done_penalty if phase == "train" else cfg.adapt.done_penalty


def planner_config(cfg: Config, phase: str, **overrides: object) -> CEMConfig:
    """The planner's settings in ``phase``: ``cfg.planner`` with the phase's done penalty."""
    return dataclasses.replace(cfg.planner, done_penalty=done_penalty(cfg, phase), **overrides)


class Agent:
    """Models acting by MPC on one task or several in lockstep: per step, fresh guide latents
    for every particle of every task, and one planning step for all.

    :param structures: the trained structure shared by the tasks, or one per task (the
        Specialist's models, which have no latents).
    :param planner: the planner, planning with the structures' nets.
    :param contexts: each task's context (a training task's, or ``Context.test(...)`` when
        adapting).
    :param latents: values of latent sites every particle plans with instead of the guide's
        draws (``{site: value}``, see :meth:`~ghp_pyro.structure.Structure.latents_of`).
    """

    def __init__(self, structures: Structure | Sequence[Structure], planner: CEMPlanner,
                 contexts: Context | Sequence[Context],
                 latents: dict[str, torch.Tensor] | None = None) -> None:
        self.structure = structures if isinstance(structures, Structure) else structures[0]
        self.planner = planner
        self.contexts = [contexts] if isinstance(contexts, Context) else list(contexts)
        self.fixed_latents = dict(latents) if latents else None
        #: Per task (index into the contexts), the return over the planning horizon that each
        #: step's plan was expected to earn since :meth:`reset`, one value per step acted.
        self.predicted_returns: list[list[float]] = [[] for _ in self.contexts]

    def reset(self) -> None:
        self.planner.reset(len(self.contexts))
        self.predicted_returns = [[] for _ in self.contexts]

    def act_tasks(self, obs: np.ndarray, active: list[int]) -> np.ndarray:
        """Actions ``[A, da]`` of the tasks ``active`` (indices into the contexts) from their
        observations ``[A, ds]``."""
        latents = None
        if self.structure.has_latents:
            latents = self.structure.latents_of([self.contexts[i] for i in active],
                                                self.planner.num_latent_samples,
                                                self.fixed_latents)
        obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=self.planner.device)
        actions = self.planner.plan_tasks(obs_t, latents, active).cpu().numpy()
        expected = self.planner.predicted_returns[active].tolist()
        for i, value in zip(active, expected, strict=True):
            self.predicted_returns[i].append(value)
        return actions

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action of the first (or only) task."""
        return self.act_tasks(np.asarray(obs)[None], [0])[0]


def check_true_reward(cfg: Config, family: TaskFamily) -> None:
    """``cfg.true_reward`` needs a family that knows its reward: else a one-line error."""
    if cfg.true_reward and not family.has_known_model:
        raise ConfigError(f"true_reward: {cfg.env} has no known reward; valid: families with "
                          "a known model (cartpole-swingup)")


def make_planner(structures: Structure | Sequence[Structure], env: gym.Env, cfg: Config,
                 family: TaskFamily, phase: str, tasks: Sequence[Task] | None = None
                 ) -> CEMPlanner:
    """A CEM planner on the nets of a structure (or of one structure per task) of ``family``
    with the settings of ``phase``; with ``cfg.true_reward``, on the true reward of each of
    ``tasks`` (the tasks the planner's slots stand for) instead of the reward net's."""
    true_reward = None
    if cfg.true_reward:
        check_true_reward(cfg, family)
        if tasks is None:
            raise ValueError("planning with the true reward needs the tasks planned")
        true_reward = family.known_models(list(tasks), env)[1]
    if isinstance(structures, Structure):
        model = LearnedModel(structures.dynamics, structures.reward, true_reward=true_reward)
    else:
        model = LearnedModel([s.dynamics for s in structures], [s.reward for s in structures],
                             true_reward=true_reward)
    return CEMPlanner(
        model,
        torch.as_tensor(env.action_space.low, dtype=torch.float32),
        torch.as_tensor(env.action_space.high, dtype=torch.float32),
        planner_config(cfg, phase),
        termination_fn=family.termination,
        device=cfg.device,
    )


def make_agent(structures: Structure | Sequence[Structure], env: gym.Env, cfg: Config,
               family: TaskFamily, phase: str, contexts: Context | Sequence[Context],
               latents: dict[str, torch.Tensor] | None = None,
               tasks: Sequence[Task] | None = None) -> Agent:
    """An :class:`Agent` planning with the settings of ``phase`` on the tasks of
    ``contexts`` (with ``latents``: those sites fixed, see :class:`Agent`; ``tasks``: the
    tasks themselves, for ``cfg.true_reward``)."""
    planner = make_planner(structures, env, cfg, family, phase, tasks)
    return Agent(structures, planner, contexts, latents)
