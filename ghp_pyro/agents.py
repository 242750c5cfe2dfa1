"""Acting by model-predictive control: an :class:`Agent` plans every step with a structure's
nets, each particle of the CEM planner with its own sample of the task's latents (TS-infinity,
Chua et al. 2018, as the GHP-MDP paper does).

The planner's settings of a phase are chosen here and nowhere else: ``train`` plans with
``planner.done_penalty`` (0 in the paper's training episodes), ``test`` with
``adapt.done_penalty`` (-100 at test time).
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import torch

from ghp_pyro.buffer import Context
from ghp_pyro.config import Config
from ghp_pyro.envs.families import get_family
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
    """A model acting on one task by MPC: per step, fresh guide latents for every particle.

    :param structure: the trained structure.
    :param planner: the planner, planning with ``structure``'s nets.
    :param context: the task's context (a training task's, or ``Context.test`` when adapting).
    """

    def __init__(self, structure: Structure, planner: CEMPlanner, context: Context) -> None:
        self.structure = structure
        self.planner = planner
        self.context = context

    def reset(self) -> None:
        self.planner.reset()

    def act(self, obs: np.ndarray) -> np.ndarray:
        latents = None
        if self.structure.has_latents:
            latents = self.structure.latents(self.context, self.planner.num_latent_samples)
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.planner.device)
        return self.planner.plan(obs_t, latents).cpu().numpy()


def make_planner(structure: Structure, env: gym.Env, cfg: Config, phase: str) -> CEMPlanner:
    """A CEM planner on ``structure``'s nets with the settings of ``phase``."""
    return CEMPlanner(
        LearnedModel(structure.dynamics, structure.reward),
        torch.as_tensor(env.action_space.low, dtype=torch.float32),
        torch.as_tensor(env.action_space.high, dtype=torch.float32),
        planner_config(cfg, phase),
        termination_fn=get_family(cfg.env).termination,
        device=cfg.device,
    )


def make_agent(structure: Structure, env: gym.Env, cfg: Config, phase: str, context: Context
               ) -> Agent:
    """An :class:`Agent` planning with the settings of ``phase`` on the task of ``context``."""
    return Agent(structure, make_planner(structure, env, cfg, phase), context)
