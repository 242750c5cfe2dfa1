"""The models a :class:`~ghp_pyro.planning.CEMPlanner` plans with, and how they are rolled out.

Tasks in lockstep
    The planner plans ``T`` tasks at once (the training tasks of a round, the test tasks of an
    evaluation): each task has its own observation, candidates and latents. A model is either
    *shared* by the tasks (one ensemble of ``E`` members; :attr:`PlanningModel.per_task` is
    ``False``) or holds one ensemble per task (the Specialist's models, the oracle's true models;
    ``per_task=True``), stacked so that the ``E`` members of every task form one batch.

Row layout
    ``P`` must be a multiple of ``E``. Particle ``p`` of every candidate uses member
    ``p // (P / E)``. Rows are ``[M, C * k]`` with ``k = P / E`` particles per member and
    candidate: a shared model has ``M = E`` members over ``C = T * population`` candidates
    (row ``(e, t, c, j)``), a per-task model ``M = T * E`` members (``(t, e)``) over ``C =
    population`` candidates. Rows never change member, so no gather or scatter is needed
    between steps, and one batched matmul per layer covers every task. :class:`RowLayout`
    converts between the layouts.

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
    ``dz = 0``. :class:`LearnedModel` adapts :class:`~ghp_pyro.nets.GaussianEnsemble` (one
    pair, or one pair per task) and overrides :meth:`PlanningModel.start_rollout` with a fused,
    preallocated rollout on their :class:`~ghp_pyro.nets.FoldedEnsemble` views.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import torch

from ghp_pyro.nets import FoldedEnsemble, GaussianEnsemble

Tensor = torch.Tensor
DynamicsFn = Callable[..., Tensor]
RewardFn = Callable[..., Tensor]

__all__ = ["FunctionModel", "LearnedModel", "PlanningModel", "Rollout", "RowLayout"]


class Rollout(Protocol):
    """One rollout of fixed action sequences and latents, advanced step by step."""

    def step(self, t: int, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Advance rows ``obs [M, R, ds]`` by step ``t``: return ``(next_obs, reward [M, R])``.

        The returned tensors may be buffers that a later call overwrites; clone to keep them.
        """
        ...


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


# --------------------------------------------------------------------------------------------
# Learned models: the fast path


def _versions(nets: Sequence[GaussianEnsemble]) -> tuple[int, ...]:
    """A key that changes whenever any weight or statistic of ``nets`` is written in place
    (an optimizer step, a normalizer fit, a state_dict load)."""
    return tuple(t._version for net in nets for t in (*net.parameters(), *net.buffers()))


class LearnedModel(PlanningModel):
    """Learned :class:`~ghp_pyro.nets.GaussianEnsemble` as a planning model: one dynamics and
    one reward net shared by all tasks, or one pair per task (the Specialist's models).

    :param dynamics_net: inputs ``(obs, act)`` plus the dynamics latent; predicts the state
        delta ``s' - s``. A sequence of nets: one per task.
    :param reward_net: inputs ``(obs, act, next_obs)`` plus the reward latent; predicts
        ``r [..., 1]``. One member or as many as the dynamics net; a sequence with one per task
        when ``dynamics_net`` is one.
    :param sample_dynamics: next observations are draws from the predicted Gaussian (PETS'
        TS-infinity); ``False`` uses the mean.
    :param block_rows: rows per member processed together in a rollout, so that each block's
        activations stay in cache across layers; ``None`` picks about 700k activations per
        block on CPU (measured best on 2 cores) and all rows on CUDA.
    :param row_groups: split each member's rows of a block into this many matrices of one
        batched matmul, so that the batch divides evenly among CPU threads; ``None`` picks
        ``threads / gcd(M, threads)`` on CPU (2 for 5 members on 2 threads: 10% faster,
        measured) and 1 on CUDA.
    :param true_reward: plan with this reward instead of the reward net's: a known model's
        ``(obs, act, next_obs, z, tasks) -> [T, R]`` on rows grouped by task (the planned
        tasks' indices last, as :class:`FunctionModel`'s), e.g. the second function of
        :meth:`~ghp_pyro.envs.families.TaskFamily.known_models`; a diagnostic of how much of
        the gap to the oracle is reward learning (``Config.true_reward``).
    """

    def __init__(
        self,
        dynamics_net: GaussianEnsemble | Sequence[GaussianEnsemble],
        reward_net: GaussianEnsemble | Sequence[GaussianEnsemble],
        sample_dynamics: bool = True,
        block_rows: int | None = None,
        row_groups: int | None = None,
        true_reward: RewardFn | None = None,
    ) -> None:
        self.per_task = not isinstance(dynamics_net, GaussianEnsemble)
        self.true_reward = true_reward
        dyn = list(dynamics_net) if self.per_task else [dynamics_net]
        rew = list(reward_net) if self.per_task else [reward_net]
        if not dyn or len(dyn) != len(rew):
            raise ValueError("give one reward net per dynamics net")
        for d, r in zip(dyn, rew):
            _check_pair(d, r)
            if (d.input_dims, d.latent_dim, r.latent_dim, d.ensemble_size) != (
                    dyn[0].input_dims, dyn[0].latent_dim, r.latent_dim, dyn[0].ensemble_size):
                raise ValueError("every task's nets must have the same sizes")
        self.dynamics_nets, self.reward_nets = dyn, rew
        self.num_tasks = len(dyn) if self.per_task else None
        self.ensemble_size = dyn[0].ensemble_size
        self.dynamics_latent_dim = dyn[0].latent_dim
        self.reward_latent_dim = rew[0].latent_dim
        self.sample_dynamics = sample_dynamics
        self.block_rows = block_rows
        self.row_groups = row_groups
        self._fold_cache: dict[tuple, tuple[FoldedEnsemble, FoldedEnsemble]] = {}

    @property
    def dynamics_net(self) -> GaussianEnsemble:
        """The shared dynamics net (the first task's of a per-task model)."""
        return self.dynamics_nets[0]

    @property
    def reward_net(self) -> GaussianEnsemble:
        return self.reward_nets[0]

    def folded(self, tasks: Tensor | None = None) -> tuple[FoldedEnsemble, FoldedEnsemble]:
        """The nets' :class:`~ghp_pyro.nets.FoldedEnsemble` views, of the ``tasks`` planned
        (a per-task model's, stacked), refolded only after the weights change."""
        e = self.ensemble_size
        chosen = list(range(len(self.dynamics_nets))) if tasks is None else tasks.tolist()
        if not self.per_task:
            chosen = [0]
        key = (tuple(chosen), _versions(self.dynamics_nets + self.reward_nets))
        if key not in self._fold_cache:
            if len(self._fold_cache) > 64:  # old versions and task sets
                self._fold_cache.clear()
            dyn = [self.dynamics_nets[i].folded(e) for i in chosen]
            rew = [self.reward_nets[i].folded(e) for i in chosen]
            self._fold_cache[key] = (FoldedEnsemble.concat(dyn), FoldedEnsemble.concat(rew))
        return self._fold_cache[key]

    def dynamics_distribution(
        self, obs: Tensor, act: Tensor, z: Tensor | None = None, tasks: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """``(mean, log-variance)`` of the state delta on rows, by the folded fast kernels."""
        net, _ = self.folded(tasks)
        return net.gaussian(net.trunk_and_head(net.first_layer((obs, act), z)))

    def reward_distribution(
        self, obs: Tensor, act: Tensor, next_obs: Tensor, z: Tensor | None = None,
        tasks: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """``(mean, log-variance)`` of the reward ``[M, R, 1]``, by the folded fast kernels."""
        _, net = self.folded(tasks)
        return net.gaussian(net.trunk_and_head(net.first_layer((obs, act, next_obs), z)))

    def dynamics(self, obs: Tensor, act: Tensor, z: Tensor, tasks: Tensor) -> Tensor:
        mean, logvar = self.dynamics_distribution(obs, act, z, tasks)
        if self.sample_dynamics:
            mean = mean + torch.randn_like(mean) * torch.exp(0.5 * logvar)
        return obs + mean

    def reward(self, obs: Tensor, act: Tensor, next_obs: Tensor, z: Tensor,
               tasks: Tensor) -> Tensor:
        if self.true_reward is not None:
            t = len(tasks)
            r = self.true_reward(*(rows_by_task(x, t, self.per_task) for x in (obs, act, next_obs)),
                                 None, tasks)
            return rows_from_task(r, obs.shape[0], self.per_task)
        return self.reward_distribution(obs, act, next_obs, z, tasks)[0][..., 0]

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
        return _LearnedRollout(self, layout, actions, z_dynamics, z_reward, tasks,
                               sample_reward, generator)


def _check_pair(dynamics_net: GaussianEnsemble, reward_net: GaussianEnsemble) -> None:
    if len(dynamics_net.input_dims) != 2:
        raise ValueError("the dynamics net takes (obs, act)")
    obs_dim, act_dim = dynamics_net.input_dims
    if dynamics_net.output_dim != obs_dim:
        raise ValueError("the dynamics net must predict a state delta of size obs_dim")
    if reward_net.input_dims != (obs_dim, act_dim, obs_dim) or reward_net.output_dim != 1:
        raise ValueError("the reward net takes (obs, act, next_obs) and predicts r [..., 1]")


class _LearnedRollout:
    """The fast rollout of a :class:`LearnedModel`.

    Per CEM iteration: weights folded (cached until they change), each net's inputs laid out
    in one buffer ``[obs, act, (next_obs,) z]`` with the latents written once, the whole
    horizon's noise drawn in one call, all buffers allocated. Per step: the observations and
    actions copied into the input buffers (a few columns), then per block of candidates one
    bias-fused ``baddbmm`` for the whole first layer, bias-fused ``baddbmm`` and in-place SiLU
    layer by layer, and the head (feature-major where that is faster); the next observation
    goes straight into the reward net's input buffer.
    """

    def __init__(
        self,
        model: LearnedModel,
        layout: RowLayout,
        actions: Tensor,
        z_dynamics: Tensor,
        z_reward: Tensor,
        tasks: Tensor,
        sample_reward: bool,
        generator: torch.Generator | None,
    ) -> None:
        self.dyn, self.rew = model.folded(tasks)
        m, k, cands = layout.members, layout.per_member, layout.candidates
        horizon, da = actions.shape[2], actions.shape[3]
        ds = self.dyn.output_dim
        rows = layout.rows
        device, dtype = actions.device, actions.dtype
        self.m, self.k, self.candidates, self.ds, self.da = m, k, cands, ds, da
        self.actions = layout.actions(actions)  # [H, M, C, da]
        new = dict(device=device, dtype=dtype)
        # Inputs [obs, act, z] and [obs, act, next_obs, z]: the latents' columns written once.
        self.dyn_in = torch.empty(m, rows, ds + da + z_dynamics.shape[-1], **new)
        self.rew_in = torch.empty(m, rows, 2 * ds + da + z_reward.shape[-1], **new)
        self.dyn_in[..., ds + da:] = layout.row_latents(layout.slot_latents(z_dynamics))
        self.rew_in[..., 2 * ds + da:] = layout.row_latents(layout.slot_latents(z_reward))
        randn_kw = dict(device=device, dtype=dtype, generator=generator)
        self.dyn_noise = (
            torch.randn(horizon, m, rows, ds, **randn_kw) if model.sample_dynamics else None
        )
        self.rew_noise = torch.randn(horizon, m, rows, 1, **randn_kw) if sample_reward else None
        width = max(*self.dyn.widths, *self.rew.widths)
        groups = model.row_groups
        if groups is None:
            threads = torch.get_num_threads()
            groups = 1 if device.type == "cuda" else threads // math.gcd(m, threads)
        self.dyn.split_rows(groups)
        self.rew.split_rows(groups)
        block_rows = model.block_rows
        if block_rows is None:
            block_rows = rows if device.type == "cuda" else max(1, 700_000 // (m * width))
        # Blocks hold whole candidates (a candidate's particles stay together).
        self.block = max(1, min(cands, block_rows // k))
        n = self.block * k
        self.buffers = (torch.empty(m * n * width, **new), torch.empty(m * n * width, **new))
        self.pre = torch.empty(m * n * width, **new)
        self.head_out = torch.empty(m * n * 2 * ds, **new)
        self.rewards = torch.empty(m, rows, 1, **new)
        self.sample_reward = sample_reward
        self.true_reward, self.layout, self.tasks = model.true_reward, layout, tasks

    def _pre(self, net: FoldedEnsemble, inputs: Tensor) -> Tensor:
        n = inputs.shape[1]
        width = net.bias.shape[-1]
        out = self.pre[: self.m * n * width].view(self.m, n, width)
        return torch.baddbmm(net.bias, inputs, net.input_weight, out=out)

    def step(self, t: int, obs: Tensor) -> tuple[Tensor, Tensor]:
        m, k, ds, da = self.m, self.k, self.ds, self.da
        act = self.actions[t][:, :, None]  # [M, C, 1, da]: the same for a candidate's particles
        self.dyn_in[..., :ds] = obs  # obs may be a view of rew_in's next_obs: copied first
        self.rew_in[..., :ds] = obs
        self.dyn_in[..., ds:ds + da].view(m, self.candidates, k, da).copy_(act)
        self.rew_in[..., ds:ds + da].view(m, self.candidates, k, da).copy_(act)
        next_obs = self.rew_in[..., ds + da:2 * ds + da]
        for c0 in range(0, self.candidates, self.block):
            r0, r1 = c0 * k, min(c0 + self.block, self.candidates) * k
            h = self.dyn.trunk(self._pre(self.dyn, self.dyn_in[:, r0:r1]), self.buffers)
            mean, raw = self.dyn.head(h, self.head_out)
            o2 = next_obs[:, r0:r1]
            torch.add(self.dyn_in[:, r0:r1, :ds], mean, out=o2)
            if self.dyn_noise is not None:
                o2.addcmul_(self.dyn.std_of_raw(raw), self.dyn_noise[t, :, r0:r1])
            if self.true_reward is not None:
                continue  # after every block, below
            h = self.rew.trunk(self._pre(self.rew, self.rew_in[:, r0:r1]), self.buffers)
            r = self.rewards[:, r0:r1]
            if self.rew_noise is None:
                r.copy_(self.rew.head(h, self.head_out, columns=1)[0])
            else:
                mean, raw = self.rew.head(h, self.head_out)
                torch.addcmul(mean, self.rew.std_of_raw(raw), self.rew_noise[t, :, r0:r1],
                              out=r)
        if self.true_reward is not None:
            by_task = self.layout.by_task
            r = self.true_reward(by_task(self.dyn_in[..., :ds]),
                                 by_task(self.dyn_in[..., ds:ds + da]), by_task(next_obs), None,
                                 self.tasks)
            self.rewards[..., 0] = self.layout.from_task(r)
        return next_obs, self.rewards[..., 0]
