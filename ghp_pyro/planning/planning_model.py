"""The interface of the models a :class:`~ghp_pyro.planning.CEMPlanner` plans with, and
:class:`FunctionModel`, a model given by two functions.

Rows are laid out as :mod:`ghp_pyro.planning.rows` describes (``M`` members, ``R`` rows each).

Model interface (:class:`PlanningModel`)
    - ``dynamics(obs [M, R, ds], act [M, R, da], z [M, R, dz]) -> next_obs [M, R, ds]``: a
      sample of the next observation (deterministic models return their prediction);
    - ``reward(obs, act, next_obs, z) -> r [M, R]``;
    - ``ensemble_size``, ``dynamics_latent_dim``, ``reward_latent_dim``, ``per_task``;
    - ``start_rollout(...) -> Rollout``: a :class:`Rollout` that advances all rows by one step
      per call; the default calls ``dynamics`` and ``reward``, a model may override it with a
      faster rollout of the same model.

    A known model is the case ``E = 1``, deterministic, ``dz = 0``; the cartpole's torch
    functions plug in through :class:`FunctionModel`, e.g.
    ``FunctionModel(lambda o, a, z: cartpole_dynamics(o, a, eta),
    lambda o, a, o2, z: cartpole_reward(o, a, o2, eta))``. The generalist is the case
    ``dz = 0``. :class:`~ghp_pyro.planning.LearnedModel` (in
    :mod:`ghp_pyro.planning.learned_model`) adapts :class:`~ghp_pyro.nets.GaussianEnsemble`
    and overrides :meth:`PlanningModel.start_rollout` with a fused, preallocated rollout.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import torch

from ghp_pyro.planning.rows import RowLayout

Tensor = torch.Tensor
DynamicsFn = Callable[..., Tensor]
RewardFn = Callable[..., Tensor]

__all__ = ["FunctionModel", "PlanningModel", "Rollout"]


class Rollout(Protocol):
    """One rollout of fixed action sequences and latents, advanced step by step."""

    def step(self, t: int, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Advance rows ``obs [M, R, ds]`` by step ``t``: return ``(next_obs, reward [M, R])``.

        The returned tensors may be buffers that a later call overwrites; clone to keep them.
        """
        ...


class PlanningModel:
    """Base of the models a :class:`~ghp_pyro.planning.CEMPlanner` plans with (see the module
    docstring).

    Subclasses implement :meth:`dynamics` and :meth:`reward` on rows ``[M, R, ...]`` and set
    :attr:`ensemble_size`, :attr:`dynamics_latent_dim`, :attr:`reward_latent_dim` and, for one
    ensemble per task, :attr:`per_task` and :attr:`num_tasks`. They may override
    :meth:`start_rollout` with a faster rollout of the same model.
    """

    ensemble_size: int = 1
    dynamics_latent_dim: int = 0
    reward_latent_dim: int = 0
    #: one ensemble per task (rows of task ``t`` go to members ``t * E ... (t + 1) * E - 1``)
    per_task: bool = False
    #: tasks of a per-task model (``None`` for a shared one)
    num_tasks: int | None = None

    def dynamics(self, obs: Tensor, act: Tensor, z: Tensor, tasks: Tensor) -> Tensor:
        """A sample of the next observation, ``[M, R, ds]``, from ``obs, act [M, R, da], z``;
        ``tasks`` are the indices of the tasks planned (a per-task model's members)."""
        raise NotImplementedError

    def reward(self, obs: Tensor, act: Tensor, next_obs: Tensor, z: Tensor,
               tasks: Tensor) -> Tensor:
        """Reward of transitions: ``-> [M, R]``."""
        raise NotImplementedError

    def start_rollout(
        self,
        layout: RowLayout,
        actions: Tensor,
        z_dynamics: Tensor,
        z_reward: Tensor,
        tasks: Tensor,
        sample_reward: bool,
        generator: torch.Generator | None = None,
    ) -> Rollout:
        """Prepare a rollout of ``actions [T, population, H, da]``.

        :param layout: the rows' layout.
        :param z_dynamics: latent of each particle slot, ``[T, E, P / E, dz]`` (shared by all
            candidates of a task).
        :param z_reward: likewise ``[T, E, P / E, dz_reward]``.
        :param tasks: ``[T]`` indices of the planned tasks (a per-task model's ensembles).
        :param sample_reward: draw rewards instead of using the mean (where the model can).
        :param generator: random number generator for the model's noise.
        """
        return _FunctionRollout(self, layout, actions, z_dynamics, z_reward, tasks)


class _FunctionRollout:
    """The generic rollout: calls :meth:`PlanningModel.dynamics` and ``reward`` each step."""

    def __init__(self, model: PlanningModel, layout: RowLayout, actions: Tensor,
                 z_dynamics: Tensor, z_reward: Tensor, tasks: Tensor) -> None:
        self.model, self.layout, self.tasks = model, layout, tasks
        self.actions = layout.actions(actions)  # [H, M, C, da]
        # Latents are constant over the horizon: expand them to rows once.
        self.z_dynamics = layout.row_latents(layout.slot_latents(z_dynamics))
        self.z_reward = layout.row_latents(layout.slot_latents(z_reward))

    def step(self, t: int, obs: Tensor) -> tuple[Tensor, Tensor]:
        m, c, da = self.actions.shape[1:]
        k = self.layout.per_member
        act = self.actions[t][:, :, None].expand(m, c, k, da).reshape(m, c * k, da)
        next_obs = self.model.dynamics(obs, act, self.z_dynamics, self.tasks)
        return next_obs, self.model.reward(obs, act, next_obs, self.z_reward, self.tasks)


class FunctionModel(PlanningModel):
    """A model given by two functions on rows, e.g. a family's known dynamics and reward.

    :param dynamics_fn: ``(obs [M, R, ds], act [M, R, da], z [M, R, dz]) -> [M, R, ds]``; with
        ``num_tasks`` it also takes the planned tasks' indices ``[T]`` (rows of task ``tasks[i]``
        lead with ``i``).
    :param reward_fn: ``(obs, act, next_obs, z) -> [M, R]`` (likewise ``tasks`` last).
    :param ensemble_size: ``E`` (1 for a known model); the functions may use the member index
        of the leading dimension.
    :param dynamics_latent_dim: ``dz`` the dynamics function expects (0 for a known model).
    :param reward_latent_dim: likewise for the reward function.
    :param num_tasks: one model per task (e.g. every task's true dynamics), else ``None``.
    """

    def __init__(
        self,
        dynamics_fn: DynamicsFn,
        reward_fn: RewardFn,
        ensemble_size: int = 1,
        dynamics_latent_dim: int = 0,
        reward_latent_dim: int = 0,
        num_tasks: int | None = None,
    ) -> None:
        self.dynamics_fn = dynamics_fn
        self.reward_fn = reward_fn
        self.ensemble_size = int(ensemble_size)
        self.dynamics_latent_dim = int(dynamics_latent_dim)
        self.reward_latent_dim = int(reward_latent_dim)
        self.per_task = num_tasks is not None
        self.num_tasks = num_tasks

    def dynamics(self, obs: Tensor, act: Tensor, z: Tensor, tasks: Tensor) -> Tensor:
        if self.per_task:
            return self.dynamics_fn(obs, act, z, tasks)
        return self.dynamics_fn(obs, act, z)

    def reward(self, obs: Tensor, act: Tensor, next_obs: Tensor, z: Tensor,
               tasks: Tensor) -> Tensor:
        if self.per_task:
            return self.reward_fn(obs, act, next_obs, z, tasks)
        return self.reward_fn(obs, act, next_obs, z)
