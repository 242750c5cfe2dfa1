"""Where each (task, candidate, particle) of a rollout sits in the rows a model evaluates.

Tasks in lockstep
    The planner plans ``T`` tasks at once (the training tasks of a round, the test tasks of an
    evaluation): each task has its own observation, candidates and latents. A model is either
    *shared* by the tasks (one ensemble of ``E`` members;
    :attr:`~ghp_pyro.planning.PlanningModel.per_task` is ``False``) or holds one ensemble per
    task (the Specialist's models, the oracle's true models; ``per_task=True``), stacked so that
    the ``E`` members of every task form one batch.

Row layout
    ``P`` must be a multiple of ``E``. Particle ``p`` of every candidate uses member
    ``p // (P / E)``. Rows are ``[M, C * k]`` with ``k = P / E`` particles per member and
    candidate: a shared model has ``M = E`` members over ``C = T * population`` candidates
    (row ``(e, t, c, j)``), a per-task model ``M = T * E`` members (``(t, e)``) over ``C =
    population`` candidates. Rows never change member, so no gather or scatter is needed
    between steps, and one batched matmul per layer covers every task. :class:`RowLayout`
    converts between the layouts.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

Tensor = torch.Tensor

__all__ = ["RowLayout", "rows_by_task", "rows_from_task"]


@dataclass(frozen=True)
class RowLayout:
    """Where each (task, candidate, particle) of a rollout sits in the rows ``[M, C * k]``.

    :param tasks: tasks ``T`` planned together.
    :param ensemble_size: members ``E`` per task.
    :param population: candidates per task.
    :param per_member: particles per member and candidate, ``k = P / E``.
    :param per_task: the model holds one ensemble per task (``M = T * E``), else one shared
        (``M = E``).
    """

    tasks: int
    ensemble_size: int
    population: int
    per_member: int
    per_task: bool

    @property
    def members(self) -> int:
        """``M``: the leading dimension of the rows."""
        return self.tasks * self.ensemble_size if self.per_task else self.ensemble_size

    @property
    def candidates(self) -> int:
        """``C``: candidates per member."""
        return self.population if self.per_task else self.tasks * self.population

    @property
    def rows(self) -> int:
        """``C * k``: rows per member."""
        return self.candidates * self.per_member

    def start(self, obs: Tensor) -> Tensor:
        """Every particle at its task's observation: ``obs [T, ds] -> [M, C * k, ds]``."""
        t, e, ds = self.tasks, self.ensemble_size, obs.shape[-1]
        per_task_rows = self.population * self.per_member
        if self.per_task:
            return obs[:, None, None].expand(t, e, per_task_rows, ds).reshape(t * e, -1, ds)
        return obs[None, :, None].expand(e, t, per_task_rows, ds).reshape(e, -1, ds)

    def actions(self, actions: Tensor) -> Tensor:
        """Each member's candidates: ``[T, population, H, da] -> [H, M, C, da]`` (a view
        for a shared model)."""
        t, pop, h, da = actions.shape
        by_step = actions.permute(2, 0, 1, 3)  # [H, T, pop, da]
        if self.per_task:
            e = self.ensemble_size
            return by_step[:, :, None].expand(h, t, e, pop, da).reshape(h, t * e, pop, da)
        return by_step.reshape(h, 1, t * pop, da).expand(h, self.ensemble_size, t * pop, da)

    def slot_latents(self, z: Tensor) -> Tensor:
        """Latents of the particle slots ``[T, E, k, d]`` per member: ``[E, T * k, d]`` for a
        shared model, ``[T * E, k, d]`` for a per-task one."""
        t, e, k, d = z.shape
        if self.per_task:
            return z.reshape(t * e, k, d)
        return z.transpose(0, 1).reshape(e, t * k, d)

    def row_latents(self, slots: Tensor) -> Tensor:
        """Per-slot values (:meth:`slot_latents`' layout, ``[..., d]``) for every row:
        ``[M, C * k, d]``."""
        m, d = slots.shape[0], slots.shape[-1]
        k, pop = self.per_member, self.population
        t = 1 if self.per_task else self.tasks
        grid = slots.reshape(m, t, 1, k, d).expand(m, t, pop, k, d)
        return grid.reshape(m, self.rows, d)

    def by_task(self, x: Tensor) -> Tensor:
        """Rows grouped by task (:func:`rows_by_task`)."""
        return rows_by_task(x, self.tasks, self.per_task)

    def from_task(self, y: Tensor) -> Tensor:
        """The inverse of :meth:`by_task` for values per row (:func:`rows_from_task`)."""
        return rows_from_task(y, self.members, self.per_task)

    def per_candidate(self, x: Tensor) -> Tensor:
        """Rows back to candidates: ``[M, C * k, ...] -> [T, population, P, ...]``."""
        t, e, pop, k = self.tasks, self.ensemble_size, self.population, self.per_member
        rest = x.shape[2:]
        if self.per_task:
            grid = x.reshape(t, e, pop, k, *rest)
        else:
            grid = x.reshape(e, t, pop, k, *rest).transpose(0, 1)
        return grid.transpose(1, 2).reshape(t, pop, e * k, *rest)


def rows_by_task(x: Tensor, tasks: int, per_task: bool) -> Tensor:
    """Rows ``[M, R, ...]`` of ``tasks`` tasks grouped by task, in no particular order within
    one: ``[T, M * R / T, ...]`` (what a known model's functions take). A shared model's rows
    are task-major within each member; a per-task model's members are ``(task, member)``."""
    rest = x.shape[2:]
    if per_task:
        return x.reshape(tasks, -1, *rest)
    return x.reshape(x.shape[0], tasks, -1, *rest).transpose(0, 1).reshape(tasks, -1, *rest)


def rows_from_task(y: Tensor, members: int, per_task: bool) -> Tensor:
    """The inverse of :func:`rows_by_task` for one value per row: ``[T, M * R / T] ->
    [M, R]``."""
    if per_task:
        return y.reshape(members, -1)
    return y.reshape(y.shape[0], members, -1).transpose(0, 1).reshape(members, -1)
