"""Trajectory sampling of candidate action sequences, and the early-termination rule.

:func:`evaluate_action_sequences` propagates the particles of every candidate through a
:class:`~ghp_pyro.planning.PlanningModel` by TS-infinity (Chua, Calandra, McAllister, Levine,
"Deep Reinforcement Learning in a Handful of Trials using Probabilistic Dynamics Models",
NeurIPS 2018): each of the ``P`` particles of a candidate keeps one ensemble member for the
whole horizon and, as in GHP-MDPs, its own sample of the task latents. Several tasks are rolled
out together, each from its own observation with its own candidates and latents; rows are laid
out as described in :mod:`ghp_pyro.planning.rows`. The result, a :class:`RolloutResult`,
holds each candidate's predicted return.

Early termination
    ``termination_fn(next_obs [M, R, ds]) -> bool [M, R]`` is applied to predicted observations.
    With ``termination_rule="particle"`` (the paper's text, default) a particle that terminates
    at any step of the horizon has return ``done_penalty`` (its rewards are discarded) and a
    candidate's return is the mean over its particles. With ``termination_rule="candidate"``
    (Algorithm 1's rule) a candidate any of whose particles terminates has return
    ``done_penalty``. ``done_penalty`` is 0 while training and -100 at test time in the paper;
    with 0, rewards must be non-negative or terminating scores better than staying alive.
    A candidate whose return is NaN gets ``-inf``, so that it is never chosen.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch

from ghp_pyro.planning.planning_model import PlanningModel
from ghp_pyro.planning.rows import RowLayout

Tensor = torch.Tensor
TerminationFn = Callable[[Tensor], Tensor]

__all__ = ["RolloutResult", "TerminationFn", "evaluate_action_sequences"]


@dataclass
class RolloutResult:
    """Predicted outcome of a batch of candidate action sequences of ``T`` tasks.

    Particle ``p`` uses ensemble member ``member[p]`` and latent sample ``p``.

    :ivar returns: candidate returns ``[T, population]`` (after the termination rule).
    :ivar particle_returns: ``[T, population, P]``: summed rewards, or ``done_penalty`` where
        terminated.
    :ivar terminated: ``[T, population, P]`` bool: terminated at some step of the horizon.
    :ivar member: ``[P]`` ensemble member of each particle.
    :ivar observations: ``[H + 1, T, population, P, ds]`` predicted trajectories (with
        ``record=True``), the start included.
    :ivar rewards: ``[H, T, population, P]`` predicted rewards (with ``record=True``).
    """

    returns: Tensor
    particle_returns: Tensor
    terminated: Tensor
    member: Tensor
    observations: Tensor | None = None
    rewards: Tensor | None = None

    def task(self, index: int) -> RolloutResult:
        """The result of one task, without the task dimension."""
        return RolloutResult(
            returns=self.returns[index],
            particle_returns=self.particle_returns[index],
            terminated=self.terminated[index],
            member=self.member,
            observations=None if self.observations is None else self.observations[:, index],
            rewards=None if self.rewards is None else self.rewards[:, index],
        )


def evaluate_action_sequences(
    model: PlanningModel,
    obs: Tensor,
    actions: Tensor,
    z_dynamics: Tensor,
    z_reward: Tensor,
    *,
    tasks: Tensor | None = None,
    termination_fn: TerminationFn | None = None,
    termination_rule: Literal["particle", "candidate"] = "particle",
    done_penalty: float = 0.0,
    sample_reward: bool = False,
    generator: torch.Generator | None = None,
    record: bool = False,
) -> RolloutResult:
    """Roll ``P = E * P / E`` particles of each candidate of each task out from the task's
    observation and score them.

    :param model: the model to roll out; it lives on ``actions``' device.
    :param obs: the start observation of each task ``[T, ds]``, shared by its particles.
    :param actions: candidate action sequences ``[T, population, H, da]``.
    :param z_dynamics: latent of each particle slot ``[T, E, P / E, dz]``, shared by a task's
        candidates (common random numbers, so candidates are ranked on the same draws).
    :param z_reward: likewise ``[T, E, P / E, dz_reward]``.
    :param tasks: ``[T]`` indices of the tasks (a per-task model's ensembles); default
        ``0 ... T - 1``.
    :param termination_fn: ``next_obs [M, R, ds] -> bool [M, R]``, or ``None`` for none.
    :param termination_rule: ``"particle"`` or ``"candidate"`` (see the module docstring).
    :param done_penalty: return of a terminated particle or candidate.
    :param sample_reward: draw rewards instead of using the model's mean (where it can).
    :param generator: random number generator for the model's noise.
    :param record: keep the trajectories and rewards in the result.
    """
    num_tasks, pop, horizon = actions.shape[:3]
    e, k = model.ensemble_size, z_dynamics.shape[2]
    device = actions.device
    if tasks is None:
        tasks = torch.arange(num_tasks, device=device)
    layout = RowLayout(num_tasks, e, pop, k, model.per_task)
    obs = torch.as_tensor(obs, dtype=actions.dtype, device=device).reshape(num_tasks, -1)
    rows = layout.start(obs)
    rollout = model.start_rollout(layout, actions, z_dynamics, z_reward, tasks, sample_reward,
                                  generator)
    total = torch.zeros(layout.members, layout.rows, dtype=actions.dtype, device=device)
    done = torch.zeros(layout.members, layout.rows, dtype=torch.bool, device=device)
    trajectory, rewards = [rows.clone()] if record else None, [] if record else None
    for t in range(horizon):
        rows, r = rollout.step(t, rows)
        total += r
        if termination_fn is not None:
            done |= termination_fn(rows)
        if record:
            trajectory.append(rows.clone())
            rewards.append(r.clone())

    per_candidate = layout.per_candidate  # [M, C * k, ...] -> [T, pop, P, ...]
    penalty = done_penalty  # a Python scalar: no host-to-device copy per iteration
    # torch.where, not arithmetic: a terminated particle's rewards may be inf or NaN.
    particle_returns = per_candidate(torch.where(done, penalty, total))
    terminated = per_candidate(done)
    if termination_rule == "particle":
        returns = particle_returns.mean(2)
    else:
        returns = torch.where(terminated.any(2), penalty, per_candidate(total).mean(2))
    # A rollout that blew up (NaN, or an infinite return either way) ranks last, never an elite
    # while any candidate's return is finite.
    returns = torch.where(returns.isfinite(), returns, -math.inf)
    result = RolloutResult(
        returns=returns,
        particle_returns=particle_returns,
        terminated=terminated,
        member=torch.arange(e, device=device).repeat_interleave(k),
    )
    if record:
        result.observations = torch.stack([per_candidate(x) for x in trajectory])
        result.rewards = torch.stack([per_candidate(x) for x in rewards])
    return result
