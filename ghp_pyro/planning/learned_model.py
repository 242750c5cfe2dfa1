"""Learned :class:`~ghp_pyro.nets.GaussianEnsemble` as a planning model, and its fast rollout.

:class:`LearnedModel` adapts one dynamics and one reward net (or one pair per task) to the
:class:`~ghp_pyro.planning.PlanningModel` interface and overrides
:meth:`~ghp_pyro.planning.PlanningModel.start_rollout` with a fused, preallocated rollout on
their :class:`~ghp_pyro.nets.FoldedEnsemble` views, rows laid out as
:mod:`ghp_pyro.planning.rows` describes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ghp_pyro.likelihoods import log_scale_median
from ghp_pyro.nets import FoldedEnsemble, GaussianEnsemble
from ghp_pyro.planning.planning_model import PlanningModel, RewardFn, Rollout
from ghp_pyro.planning.rows import RowLayout, rows_by_task, rows_from_task

Tensor = torch.Tensor

__all__ = ["LearnedModel"]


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
        tasks' indices last, as :class:`~ghp_pyro.planning.FunctionModel`'s), e.g. the second
        function of :meth:`~ghp_pyro.envs.families.TaskFamily.known_models`; a diagnostic of
        how much of the gap to the oracle is reward learning (``Config.true_reward``).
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
        """``(mean, log-variance)`` of the reward net's Gaussian ``[M, R, 1]`` (of ``log(r +
        c)`` for a net with a ``log_offset``), by the folded fast kernels."""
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
        mean = self.reward_distribution(obs, act, next_obs, z, tasks)[0]
        net = self.folded(tasks)[1]
        if net.log_offset is not None:  # a log-scale reward: its median, capped
            mean = log_scale_median(mean, net.log_offset, net.target_max)
        return mean[..., 0]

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
            if self.rew.log_offset is not None:  # a log-scale reward: its median, or a draw,
                torch.minimum(r, self.rew.target_max, out=r)  # capped at the largest seen
                r.exp_().sub_(self.rew.log_offset)
        if self.true_reward is not None:
            by_task = self.layout.by_task
            r = self.true_reward(by_task(self.dyn_in[..., :ds]),
                                 by_task(self.dyn_in[..., ds:ds + da]), by_task(next_obs), None,
                                 self.tasks)
            self.rewards[..., 0] = self.layout.from_task(r)
        return next_obs, self.rewards[..., 0]
