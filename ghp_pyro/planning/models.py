"""The models a :class:`~ghp_pyro.planning.CEMPlanner` plans with, and how they are rolled out.

Row layout
    ``P`` must be a multiple of the ensemble size ``E``. Particle ``p`` of every candidate uses
    member ``p // (P // E)``. A model sees ``R = population * P / E`` rows per member, laid out
    ``[E, population, P / E]`` and flattened to ``[E, R]``: row ``(e, c, k)`` is particle
    ``e * P / E + k`` of candidate ``c``. Rows never change member, so no gather or scatter is
    needed between steps.

Model interface (:class:`PlanningModel`)
    - ``dynamics(obs [E, R, ds], act [E, R, da], z [E, R, dz]) -> next_obs [E, R, ds]``: a
      sample of the next observation (deterministic models return their prediction);
    - ``reward(obs, act, next_obs, z) -> r [E, R]``;
    - ``ensemble_size``, ``dynamics_latent_dim``, ``reward_latent_dim``;
    - ``start_rollout(...) -> Rollout``: a :class:`Rollout` that advances all rows by one step
      per call; the default calls ``dynamics`` and ``reward``, a model may override it with a
      faster rollout of the same model.

    A known model is the case ``E = 1``, deterministic, ``dz = 0``; the cartpole's torch
    functions plug in through :class:`FunctionModel`, e.g.
    ``FunctionModel(lambda o, a, z: cartpole_dynamics(o, a, eta),
    lambda o, a, o2, z: cartpole_reward(o, a, o2, eta))``. The generalist is the case
    ``dz = 0``. :class:`LearnedModel` adapts two :class:`~ghp_pyro.nets.GaussianEnsemble` and
    overrides :meth:`PlanningModel.start_rollout` with a fused, preallocated rollout on their
    :class:`~ghp_pyro.nets.FoldedEnsemble` views.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Protocol

import torch

from ghp_pyro.nets import FoldedEnsemble, GaussianEnsemble

Tensor = torch.Tensor
DynamicsFn = Callable[[Tensor, Tensor, Tensor], Tensor]
RewardFn = Callable[[Tensor, Tensor, Tensor, Tensor], Tensor]

__all__ = ["FunctionModel", "LearnedModel", "PlanningModel", "Rollout"]


class Rollout(Protocol):
    """One rollout of fixed action sequences and latents, advanced step by step."""

    def step(self, t: int, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Advance rows ``obs [E, R, ds]`` by step ``t``: return ``(next_obs, reward [E, R])``.

        The returned tensors may be buffers that a later call overwrites; clone to keep them.
        """
        ...


def _rows_per_candidate(x: Tensor, population: int) -> Tensor:
    """``[E, k, d] -> [E, population * k, d]``: the same ``k`` rows for every candidate."""
    e, k, d = x.shape
    return x.unsqueeze(1).expand(e, population, k, d).reshape(e, population * k, d)


class PlanningModel:
    """Base of the models a :class:`~ghp_pyro.planning.CEMPlanner` plans with (see the module
    docstring).

    Subclasses implement :meth:`dynamics` and :meth:`reward` on rows ``[E, R, ...]`` and set
    :attr:`ensemble_size`, :attr:`dynamics_latent_dim`, :attr:`reward_latent_dim`. They may
    override :meth:`start_rollout` with a faster rollout of the same model.
    """

    ensemble_size: int = 1
    dynamics_latent_dim: int = 0
    reward_latent_dim: int = 0

    def dynamics(self, obs: Tensor, act: Tensor, z: Tensor) -> Tensor:
        """A sample of the next observation, ``[E, R, ds]``, from ``obs, act [E, R, da], z``."""
        raise NotImplementedError

    def reward(self, obs: Tensor, act: Tensor, next_obs: Tensor, z: Tensor) -> Tensor:
        """Reward of transitions: ``-> [E, R]``."""
        raise NotImplementedError

    def start_rollout(
        self,
        actions: Tensor,
        z_dynamics: Tensor,
        z_reward: Tensor,
        sample_reward: bool,
        generator: torch.Generator | None = None,
    ) -> Rollout:
        """Prepare a rollout of ``actions [population, H, da]``.

        :param z_dynamics: latent of each particle slot, ``[E, P / E, dz]`` (shared by all
            candidates).
        :param z_reward: likewise ``[E, P / E, dz_reward]``.
        :param sample_reward: draw rewards instead of using the mean (where the model can).
        :param generator: random number generator for the model's noise.
        """
        return _FunctionRollout(self, actions, z_dynamics, z_reward)


class _FunctionRollout:
    """The generic rollout: calls :meth:`PlanningModel.dynamics` and ``reward`` each step."""

    def __init__(
        self, model: PlanningModel, actions: Tensor, z_dynamics: Tensor, z_reward: Tensor
    ) -> None:
        self.model = model
        self.population = actions.shape[0]
        self.per_member = z_dynamics.shape[1]
        self.actions = actions
        # Latents are constant over the horizon: expand them to rows once.
        self.z_dynamics = _rows_per_candidate(z_dynamics, self.population)
        self.z_reward = _rows_per_candidate(z_reward, self.population)

    def step(self, t: int, obs: Tensor) -> tuple[Tensor, Tensor]:
        e, pop, k = obs.shape[0], self.population, self.per_member
        act_t = self.actions[:, t]
        act = act_t[None, :, None].expand(e, pop, k, act_t.shape[-1]).reshape(e, pop * k, -1)
        next_obs = self.model.dynamics(obs, act, self.z_dynamics)
        return next_obs, self.model.reward(obs, act, next_obs, self.z_reward)


class FunctionModel(PlanningModel):
    """A model given by two functions on rows, e.g. a family's known dynamics and reward.

    :param dynamics_fn: ``(obs [E, R, ds], act [E, R, da], z [E, R, dz]) -> [E, R, ds]``.
    :param reward_fn: ``(obs, act, next_obs, z) -> [E, R]``.
    :param ensemble_size: ``E`` (1 for a known model); the functions may use the member index
        of the leading dimension.
    :param dynamics_latent_dim: ``dz`` the dynamics function expects (0 for a known model).
    :param reward_latent_dim: likewise for the reward function.
    """

    def __init__(
        self,
        dynamics_fn: DynamicsFn,
        reward_fn: RewardFn,
        ensemble_size: int = 1,
        dynamics_latent_dim: int = 0,
        reward_latent_dim: int = 0,
    ) -> None:
        self.dynamics_fn = dynamics_fn
        self.reward_fn = reward_fn
        self.ensemble_size = int(ensemble_size)
        self.dynamics_latent_dim = int(dynamics_latent_dim)
        self.reward_latent_dim = int(reward_latent_dim)

    def dynamics(self, obs: Tensor, act: Tensor, z: Tensor) -> Tensor:
        return self.dynamics_fn(obs, act, z)

    def reward(self, obs: Tensor, act: Tensor, next_obs: Tensor, z: Tensor) -> Tensor:
        return self.reward_fn(obs, act, next_obs, z)


# --------------------------------------------------------------------------------------------
# Learned models: the fast path


class LearnedModel(PlanningModel):
    """Two learned :class:`~ghp_pyro.nets.GaussianEnsemble` as a planning model.

    :param dynamics_net: inputs ``(obs, act)`` plus the dynamics latent; predicts the state
        delta ``s' - s``.
    :param reward_net: inputs ``(obs, act, next_obs)`` plus the reward latent; predicts
        ``r [..., 1]``. One member or as many as ``dynamics_net``.
    :param sample_dynamics: next observations are draws from the predicted Gaussian (PETS'
        TS-infinity); ``False`` uses the mean.
    :param block_rows: rows per member processed together in a rollout, so that each block's
        activations stay in cache across layers; ``None`` picks about 700k activations per
        block on CPU (measured best on 2 cores) and all rows on CUDA.
    :param row_groups: split each member's rows of a block into this many matrices of one
        batched matmul, so that the batch divides evenly among CPU threads; ``None`` picks
        ``threads / gcd(E, threads)`` on CPU (2 for 5 members on 2 threads: 10% faster,
        measured) and 1 on CUDA.
    """

    def __init__(
        self,
        dynamics_net: GaussianEnsemble,
        reward_net: GaussianEnsemble,
        sample_dynamics: bool = True,
        block_rows: int | None = None,
        row_groups: int | None = None,
    ) -> None:
        if len(dynamics_net.input_dims) != 2:
            raise ValueError("the dynamics net takes (obs, act)")
        obs_dim, act_dim = dynamics_net.input_dims
        if dynamics_net.output_dim != obs_dim:
            raise ValueError("the dynamics net must predict a state delta of size obs_dim")
        if reward_net.input_dims != (obs_dim, act_dim, obs_dim) or reward_net.output_dim != 1:
            raise ValueError("the reward net takes (obs, act, next_obs) and predicts r [..., 1]")
        self.dynamics_net = dynamics_net
        self.reward_net = reward_net
        self.ensemble_size = dynamics_net.ensemble_size
        self.dynamics_latent_dim = dynamics_net.latent_dim
        self.reward_latent_dim = reward_net.latent_dim
        self.sample_dynamics = sample_dynamics
        self.block_rows = block_rows
        self.row_groups = row_groups

    def _folded(self) -> tuple[FoldedEnsemble, FoldedEnsemble]:
        # Re-folded per rollout: cheap, and the nets may have trained since the last one.
        e = self.ensemble_size
        return self.dynamics_net.folded(e), self.reward_net.folded(e)

    def dynamics_distribution(
        self, obs: Tensor, act: Tensor, z: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """``(mean, log-variance)`` of the state delta on rows, by the folded fast kernels."""
        net, _ = self._folded()
        return net.gaussian(net.trunk_and_head(net.first_layer((obs, act), z)))

    def reward_distribution(
        self, obs: Tensor, act: Tensor, next_obs: Tensor, z: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """``(mean, log-variance)`` of the reward ``[E, R, 1]``, by the folded fast kernels."""
        _, net = self._folded()
        return net.gaussian(net.trunk_and_head(net.first_layer((obs, act, next_obs), z)))

    def dynamics(self, obs: Tensor, act: Tensor, z: Tensor) -> Tensor:
        mean, logvar = self.dynamics_distribution(obs, act, z)
        if self.sample_dynamics:
            mean = mean + torch.randn_like(mean) * torch.exp(0.5 * logvar)
        return obs + mean

    def reward(self, obs: Tensor, act: Tensor, next_obs: Tensor, z: Tensor) -> Tensor:
        return self.reward_distribution(obs, act, next_obs, z)[0][..., 0]

    def start_rollout(
        self,
        actions: Tensor,
        z_dynamics: Tensor,
        z_reward: Tensor,
        sample_reward: bool,
        generator: torch.Generator | None = None,
    ) -> Rollout:
        return _LearnedRollout(self, actions, z_dynamics, z_reward, sample_reward, generator)


class _LearnedRollout:
    """The fast rollout of a :class:`LearnedModel`.

    Per CEM iteration: weights folded, latent pre-activations ``bias + z W_z`` computed once per
    particle slot, the whole horizon's noise drawn in one call, all buffers allocated. Per step
    and block of candidates: the action's first-layer part is computed once per candidate and
    member (not per particle) and broadcast over particles, the observation's part added by an
    in-place ``baddbmm``, then bias-fused ``baddbmm`` and in-place SiLU layer by layer.
    """

    def __init__(
        self,
        model: LearnedModel,
        actions: Tensor,
        z_dynamics: Tensor,
        z_reward: Tensor,
        sample_reward: bool,
        generator: torch.Generator | None,
    ) -> None:
        self.dyn, self.rew = model._folded()
        e, k = z_dynamics.shape[:2]
        pop, horizon, _ = actions.shape
        ds = self.dyn.output_dim
        rows = pop * k
        device, dtype = actions.device, actions.dtype
        self.e, self.k, self.pop = e, k, pop
        self.actions = actions.transpose(0, 1).contiguous()  # [H, pop, da]
        self.dyn_latent = self.dyn.latent_preactivation(z_dynamics)  # [E, k, H0]
        self.rew_latent = self.rew.latent_preactivation(z_reward)
        randn_kw = dict(device=device, dtype=dtype, generator=generator)
        self.dyn_noise = (
            torch.randn(horizon, e, rows, ds, **randn_kw) if model.sample_dynamics else None
        )
        self.rew_noise = torch.randn(horizon, e, rows, 1, **randn_kw) if sample_reward else None
        width = max(*self.dyn.widths, *self.rew.widths)
        groups = model.row_groups
        if groups is None:
            threads = torch.get_num_threads()
            groups = 1 if device.type == "cuda" else threads // math.gcd(e, threads)
        if groups > 1:
            self.dyn.split_rows(groups)
            self.rew.split_rows(groups)
        block_rows = model.block_rows
        if block_rows is None:
            block_rows = rows if device.type == "cuda" else max(1, 700_000 // (e * width))
        # Blocks hold whole candidates, so action and latent parts broadcast within a block.
        self.block = max(1, min(pop, block_rows // k))
        n = self.block * k
        new = dict(device=device, dtype=dtype)
        self.buffers = (torch.empty(e * n * width, **new), torch.empty(e * n * width, **new))
        self.pre = torch.empty(e * n * width, **new)
        self.action_pre = torch.empty(e * self.block * width, **new)
        self.head_out = torch.empty(e * n * 2 * ds, **new)
        self.next_obs = (torch.empty(e, rows, ds, **new), torch.empty(e, rows, ds, **new))
        self.rewards = torch.empty(e, rows, 1, **new)

    def _first_layer(
        self, net: FoldedEnsemble, latent_pre: Tensor, act: Tensor, parts: Sequence[Tensor]
    ) -> Tensor:
        """Pre-activation of one block: ``latent part + action part + observed parts``."""
        e, k, c = self.e, self.k, act.shape[0]
        w_obs, w_act = net.parts[0], net.parts[1]
        width = w_obs.shape[-1]
        act_pre = self.action_pre[: e * c * width].view(e, c, width)
        torch.matmul(act.expand(e, c, act.shape[-1]), w_act, out=act_pre)
        pre = self.pre[: e * c * k * width].view(e, c, k, width)
        torch.add(act_pre.unsqueeze(2), latent_pre.unsqueeze(1), out=pre)
        pre = pre.view(e, c * k, width)
        pre.baddbmm_(parts[0], w_obs)
        for x, w in zip(parts[1:], net.parts[2:]):
            pre.baddbmm_(x, w)
        return pre

    def step(self, t: int, obs: Tensor) -> tuple[Tensor, Tensor]:
        e, k, ds = self.e, self.k, self.dyn.output_dim
        next_obs = self.next_obs[t % 2]  # ping-pong: obs may be the other buffer
        act_t = self.actions[t]
        for c0 in range(0, self.pop, self.block):
            c1 = min(c0 + self.block, self.pop)
            r0, r1 = c0 * k, c1 * k
            o, a, o2 = obs[:, r0:r1], act_t[c0:c1], next_obs[:, r0:r1]
            n = r1 - r0
            out = self.head_out[: e * n * 2 * ds].view(e, n, 2 * ds)
            pre = self._first_layer(self.dyn, self.dyn_latent, a, (o,))
            self.dyn.trunk_and_head(pre, self.buffers, out)
            torch.add(o, out[..., :ds], out=o2)
            if self.dyn_noise is not None:
                o2.addcmul_(self.dyn.std(out), self.dyn_noise[t, :, r0:r1])
            r_out = self.head_out[: e * n * 2].view(e, n, 2)
            pre = self._first_layer(self.rew, self.rew_latent, a, (o, o2))
            self.rew.trunk_and_head(pre, self.buffers, r_out)
            r = self.rewards[:, r0:r1]
            r.copy_(r_out[..., :1])
            if self.rew_noise is not None:
                r.addcmul_(self.rew.std(r_out), self.rew_noise[t, :, r0:r1])
        return next_obs, self.rewards[..., 0]
