"""Model-predictive control by the cross-entropy method with trajectory sampling.

The controller of Algorithm 1 of Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs:
Transferable Model-based RL in a Handful of Trials" (AAAI 2020). At every environment step the
cross-entropy method (CEM) searches over action sequences of horizon ``H``; each candidate is
scored by the return predicted by an ensemble of dynamics and reward models, propagated by
trajectory sampling TS-infinity (Chua, Calandra, McAllister, Levine, "Deep Reinforcement Learning
in a Handful of Trials using Probabilistic Dynamics Models", NeurIPS 2018): each of the ``P``
particles of a candidate keeps one ensemble member for the whole horizon and, as in GHP-MDPs,
its own sample of the task latents. The first action of the final CEM mean is executed.

The planner knows nothing about Pyro: latent samples arrive as plain tensors (see *Latents*).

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
    - ``ensemble_size``, ``dynamics_latent_dim``, ``reward_latent_dim``.

    A known model is the case ``E = 1``, deterministic, ``dz = 0``; the cartpole's torch
    functions plug in through :class:`FunctionModel`, e.g.
    ``FunctionModel(lambda o, a, z: cartpole_dynamics(o, a, eta),
    lambda o, a, o2, z: cartpole_reward(o, a, o2, eta))``. The generalist is the case
    ``dz = 0``. :class:`LearnedModel` adapts two :class:`~ghp_pyro.nets.GaussianEnsemble` and
    overrides :meth:`PlanningModel.start_rollout` with a fused, preallocated fast path.

Latents
    ``plan(obs, latents)`` takes ``latents = {"dynamics": Tensor[N, d_dyn], "reward":
    Tensor[N, d_rew]}``: independent guide samples (e.g. ``structure.latents(context, n)``), with
    either ``N = iterations * P`` (fresh latents in every CEM iteration, as in Algorithm 1:
    iteration ``i`` uses rows ``i * P ... (i + 1) * P - 1``) or ``N = P`` (drawn once per
    planning step and reused by every iteration). Within one iteration sample ``p`` goes to
    particle ``p`` of every candidate (common random numbers across candidates, so candidates
    are ranked on the same draws). :attr:`CEMPlanner.num_latent_samples` says how many to
    supply for the configured ``CEMConfig.latents``. A key may be absent (or ``latents`` be
    ``None``) when the model's latent dimension is 0.

Early termination
    ``termination_fn(next_obs [E, R, ds]) -> bool [E, R]`` is applied to predicted observations.
    With ``termination_rule="particle"`` (the paper's text, default) a particle that terminates
    at any step of the horizon has return ``done_penalty`` (its rewards are discarded) and a
    candidate's return is the mean over its particles. With ``termination_rule="candidate"``
    (Algorithm 1's rule) a candidate any of whose particles terminates has return
    ``done_penalty``. ``done_penalty`` is 0 while training and -100 at test time in the paper;
    with 0, rewards must be non-negative or terminating scores better than staying alive.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import torch
import torch.nn.functional as F

from ghp_pyro import validation
from ghp_pyro.nets import GaussianEnsemble

Tensor = torch.Tensor
DynamicsFn = Callable[[Tensor, Tensor, Tensor], Tensor]
RewardFn = Callable[[Tensor, Tensor, Tensor, Tensor], Tensor]
TerminationFn = Callable[[Tensor], Tensor]
LatentSamples = Mapping[str, Tensor]

__all__ = [
    "CEMConfig",
    "CEMPlanner",
    "FunctionModel",
    "LearnedModel",
    "PlanningModel",
    "Rollout",
    "RolloutResult",
]


# --------------------------------------------------------------------------------------------
# Configuration


@dataclass
class CEMConfig:
    """Settings of the CEM / TS-infinity planner.

    Defaults are the CPU sizing measured for this project (population 100, horizon 15,
    3 iterations, 10 particles); :meth:`paper` gives the paper's sizes.

    :param horizon: planning horizon ``H`` (steps).
    :param population: candidate action sequences per CEM iteration.
    :param elite_fraction: fraction of the population that refits the sampling distribution.
    :param iterations: CEM iterations per planning step.
    :param alpha: smoothing: new = alpha * old + (1 - alpha) * elite statistic (PETS' 0.1).
    :param smoothing: which spread statistic ``alpha`` smooths: ``"std"`` (the default, with
        which every committed result was made) or ``"variance"`` (PETS). The std rule narrows
        the search a little faster (a mean of stds is at most the root of the mean of
        variances); on the cartpole's true model the two give the same returns
        (docs/RESULTS.md, ``docs/results/cem_smoothing``).
    :param particles: particles ``P`` per candidate, a multiple of the ensemble size.
    :param done_penalty: return of a terminated particle (or candidate, see
        ``termination_rule``): 0 while training, -100 at test time in the paper.
    :param termination_rule: ``"particle"`` (a terminated particle's return is
        ``done_penalty``) or ``"candidate"`` (Algorithm 1: any terminated particle gives its
        candidate ``done_penalty``).
    :param reward: ``"mean"`` (the reward model's mean) or ``"sample"`` (a draw from it).
    :param latents: ``"iteration"`` (fresh latents per CEM iteration, Algorithm 1) or
        ``"step"`` (drawn once per planning step); sets :attr:`CEMPlanner.num_latent_samples`.
    :param init_std: initial sampling std per action dimension, as a fraction of the half-range
        of the action bounds (0.5 gives PETS' variance ``(high - low)^2 / 16``).
    :param sampling: ``"clip"`` (Gaussian samples clipped to the bounds) or ``"truncated"``
        (PETS: standard normal truncated to +-2, std shrunk so that mean +- 2 std stays inside
        the bounds).
    :param warm_start: start each planning step from the previous plan shifted by one step.
    """

    horizon: int = 15
    population: int = 100
    elite_fraction: float = 0.1
    iterations: int = 3
    alpha: float = 0.1
    smoothing: Literal["std", "variance"] = "std"
    particles: int = 10
    done_penalty: float = 0.0
    termination_rule: Literal["particle", "candidate"] = "particle"
    reward: Literal["mean", "sample"] = "mean"
    latents: Literal["iteration", "step"] = "iteration"
    init_std: float = 0.5
    sampling: Literal["clip", "truncated"] = "clip"
    warm_start: bool = True

    def __post_init__(self) -> None:
        validation.at_least(self, 1, "horizon", "population", "iterations", "particles")
        validation.within(self, "elite_fraction", 0.0, 1.0, "(0, 1]")
        validation.within(self, "alpha", 0.0, 1.0, "[0, 1)")
        validation.number(self, "done_penalty")
        validation.positive(self, "init_std")
        validation.flag(self, "warm_start")
        validation.one_of(self, "termination_rule", ("particle", "candidate"))
        validation.one_of(self, "reward", ("mean", "sample"))
        validation.one_of(self, "latents", ("iteration", "step"))
        validation.one_of(self, "sampling", ("clip", "truncated"))
        validation.one_of(self, "smoothing", ("std", "variance"))

    @property
    def num_elites(self) -> int:
        """Number of elites: ``elite_fraction * population``, at least 1."""
        return max(1, int(round(self.elite_fraction * self.population)))

    @classmethod
    def paper(cls, **overrides: object) -> CEMConfig:
        """The paper's sizes: 512 candidates, 5 iterations, 20 particles, horizon 30."""
        settings: dict[str, object] = dict(horizon=30, population=512, iterations=5, particles=20)
        settings.update(overrides)
        return cls(**settings)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# Model interface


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
    """Base of the models a :class:`CEMPlanner` plans with (see the module docstring).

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


def _column_major(w: Tensor) -> Tensor:
    """The same ``[E, in, out]`` values with the ``in`` dimension contiguous."""
    return w.transpose(1, 2).contiguous().transpose(1, 2)


class _FoldedEnsemble:
    """A :class:`GaussianEnsemble`'s weights rearranged for inference.

    Input standardization is folded into the first layer (``((x - m) / s) W = x (W / s) -
    (m / s) W``) and the target's de-standardization into the mean columns of the head, so
    neither costs a pass over the rows. The first layer is kept as one block per input part
    and one for the latent: parts are applied by separate matmuls instead of concatenating
    them, and the latent's block is applied once per particle, not once per row and step.
    """

    def __init__(self, net: GaussianEnsemble, ensemble_size: int) -> None:
        e = ensemble_size
        if net.ensemble_size not in (1, e):
            raise ValueError(f"ensemble of {net.ensemble_size} members, expected 1 or {e}")
        w_x, w_z, b = (t.detach() for t in net.first_layer())
        inv_scale = 1.0 / net.input_scale
        folded = w_x * inv_scale[:, None]
        self.bias = (b - torch.matmul((net.input_loc * inv_scale), w_x)[:, None]).expand(e, 1, -1)
        self.parts: list[Tensor] = [
            p.expand(e, -1, -1) for p in folded.split(list(net.input_dims), dim=1)
        ]
        self.latent_weight = w_z.expand(e, -1, -1) if net.latent_dim else None
        self.hidden = [
            (layer.weight.detach().expand(e, -1, -1), layer.bias.detach().expand(e, 1, -1))
            for layer in net.layers[1:]
        ]
        d = net.output_dim
        scale = net.target_scale
        w_head, b_head = net.head.weight.detach(), net.head.bias.detach()
        if not net.heteroscedastic:  # a constant log-variance: the head's bias alone
            w_head = torch.cat((w_head[..., :d], torch.zeros_like(w_head[..., d:])), -1)
        # Stored transposed (a column-major view): MKL's skinny-output GEMM runs about twice
        # as fast this way for the head's few output columns (measured, 2 cores).
        self.head_weight = _column_major(
            torch.cat((w_head[..., :d] * scale, w_head[..., d:]), -1)
        ).expand(e, -1, -1)
        self.head_bias = torch.cat(
            (b_head[..., :d] * scale + net.target_loc, b_head[..., d:]), -1
        ).expand(e, 1, -1)
        self.max_logvar = net.max_logvar.detach()
        self.min_logvar = net.min_logvar.detach()
        self.log_target_scale = torch.log(scale)
        self.output_dim = d
        self.widths = net.hidden
        self.groups = 1
        self._grouped: list[tuple[Tensor, Tensor]] = []

    def first_layer(self, parts: Sequence[Tensor], latent: Tensor | None) -> Tensor:
        """First-layer pre-activation of whole rows (the general, unblocked path)."""
        pre = torch.baddbmm(self.bias, parts[0], self.parts[0])
        for x, w in zip(parts[1:], self.parts[1:]):
            pre.baddbmm_(x, w)
        if self.latent_weight is not None:
            pre.baddbmm_(latent, self.latent_weight)
        return pre

    def latent_preactivation(self, latent: Tensor) -> Tensor:
        """``bias + z W_z`` for each particle slot: ``[E, k, dz] -> [E, k, H]``."""
        e, k = latent.shape[:2]
        if self.latent_weight is None:
            return self.bias.expand(e, k, -1).contiguous()
        return torch.baddbmm(self.bias, latent, self.latent_weight)

    def split_rows(self, groups: int) -> None:
        """Evaluate each member's rows as ``groups`` matmuls of one batch (see ``groups``).

        With 5 members on 2 threads a batched matmul of 5 splits unevenly; 10 half-size
        matrices split evenly. The weights are repeated per group once, here.
        """
        self.groups = groups
        self._grouped = [
            (w.repeat_interleave(groups, 0), b.repeat_interleave(groups, 0))
            for w, b in (*self.hidden, (self.head_weight, self.head_bias))
        ]

    def trunk_and_head(
        self, pre: Tensor, buffers: tuple[Tensor, Tensor] | None = None, out: Tensor | None = None
    ) -> Tensor:
        """Hidden layers and head from the first-layer pre-activation ``pre [E, n, H0]``.

        ``pre`` is overwritten. With ``buffers`` (two flat tensors of at least ``E * n *
        max(hidden)`` elements) and ``out`` no memory is allocated: layers ping-pong between the
        two buffers, which therefore stay in cache.
        """
        e, n, _ = pre.shape
        layers = [*self.hidden, (self.head_weight, self.head_bias)]
        g = self.groups
        if buffers is not None and out is not None and g > 1 and n % g == 0:
            layers, e, n = self._grouped, e * g, n // g
            pre = pre.view(e, n, pre.shape[-1])
        h = F.silu(pre, inplace=True)
        for i, (w, b) in enumerate(layers[:-1]):
            if buffers is None:
                h = torch.baddbmm(b, h, w)
            else:
                dst = buffers[i % 2][: e * n * w.shape[-1]].view(e, n, w.shape[-1])
                h = torch.baddbmm(b, h, w, out=dst)
            F.silu(h, inplace=True)
        w, b = layers[-1]
        if out is None:
            return torch.baddbmm(b, h, w)
        torch.baddbmm(b, h, w, out=out.view(e, n, out.shape[-1]))
        return out

    def bounded_logvar(self, raw: Tensor) -> Tensor:
        """PETS' soft log-variance bounds, in standardized target units."""
        logvar = self.max_logvar - F.softplus(self.max_logvar - raw)
        return self.min_logvar + F.softplus(logvar - self.min_logvar)

    def gaussian(self, out: Tensor) -> tuple[Tensor, Tensor]:
        """``(mean, log-variance)`` in target units, as :meth:`GaussianEnsemble.forward`."""
        d = self.output_dim
        return out[..., :d], self.bounded_logvar(out[..., d:]) + 2.0 * self.log_target_scale

    def std(self, out: Tensor) -> Tensor:
        """Standard deviation in target units from the head's output."""
        raw = out[..., self.output_dim :]
        return torch.exp(0.5 * self.bounded_logvar(raw) + self.log_target_scale)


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

    def _folded(self) -> tuple[_FoldedEnsemble, _FoldedEnsemble]:
        # Re-folded per rollout: cheap, and the nets may have trained since the last one.
        e = self.ensemble_size
        return _FoldedEnsemble(self.dynamics_net, e), _FoldedEnsemble(self.reward_net, e)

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
        self, net: _FoldedEnsemble, latent_pre: Tensor, act: Tensor, parts: Sequence[Tensor]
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


# --------------------------------------------------------------------------------------------
# The planner


@dataclass
class RolloutResult:
    """Predicted outcome of a batch of candidate action sequences.

    Particle ``p`` uses ensemble member ``member[p]`` and latent sample ``p``.

    :ivar returns: candidate returns ``[population]`` (after the termination rule).
    :ivar particle_returns: ``[population, P]``: summed rewards, or ``done_penalty`` where
        terminated.
    :ivar terminated: ``[population, P]`` bool: terminated at some step of the horizon.
    :ivar member: ``[P]`` ensemble member of each particle.
    :ivar observations: ``[H + 1, population, P, ds]`` predicted trajectories (with
        ``record=True``), the start included.
    :ivar rewards: ``[H, population, P]`` predicted rewards (with ``record=True``).
    """

    returns: Tensor
    particle_returns: Tensor
    terminated: Tensor
    member: Tensor
    observations: Tensor | None = None
    rewards: Tensor | None = None


class CEMPlanner:
    """MPC by CEM over action sequences with TS-infinity particles (Algorithm 1).

    :param model: the model to plan with (see the module docstring).
    :param action_low: lower action bounds ``[da]``.
    :param action_high: upper action bounds ``[da]``.
    :param config: CEM settings.
    :param termination_fn: ``next_obs [E, R, ds] -> bool [E, R]``, or ``None`` for none.
    :param device: where planning runs; the model must live there too.
    :param generator: random number generator (on ``device``) for CEM and model noise.
    """

    def __init__(
        self,
        model: PlanningModel,
        action_low: Sequence[float] | Tensor,
        action_high: Sequence[float] | Tensor,
        config: CEMConfig | None = None,
        termination_fn: TerminationFn | None = None,
        device: str | torch.device = "cpu",
        generator: torch.Generator | None = None,
    ) -> None:
        self.model = model
        self.config = config if config is not None else CEMConfig()
        self.termination_fn = termination_fn
        self.device = torch.device(device)
        self.generator = generator
        kw = dict(dtype=torch.float32, device=self.device)
        self.action_low = torch.as_tensor(action_low, **kw).reshape(-1)
        self.action_high = torch.as_tensor(action_high, **kw).reshape(-1)
        if self.action_low.shape != self.action_high.shape or not bool(
            (self.action_low < self.action_high).all()
        ):
            raise ValueError("action bounds must have one shape and low < high")
        e, p = model.ensemble_size, self.config.particles
        if p % e:
            raise ValueError(f"particles ({p}) must be a multiple of the ensemble size ({e})")
        self._previous_plan: Tensor | None = None
        self.last_plan: Tensor | None = None

    @property
    def action_dim(self) -> int:
        return self.action_low.numel()

    @property
    def num_latent_samples(self) -> int:
        """Latent samples :meth:`plan` expects per key: ``iterations * P`` or ``P``."""
        cfg = self.config
        return cfg.iterations * cfg.particles if cfg.latents == "iteration" else cfg.particles

    def reset(self) -> None:
        """Forget the warm start (call at the start of an episode)."""
        self._previous_plan = None
        self.last_plan = None

    def initial_mean(self) -> Tensor:
        """The CEM mean the next :meth:`plan` starts from, ``[H, da]``: the previous plan
        shifted by one step, padded with the middle of the action range."""
        middle = 0.5 * (self.action_low + self.action_high)
        horizon = self.config.horizon
        if self._previous_plan is None or not self.config.warm_start:
            return middle.expand(horizon, -1).clone()
        return torch.cat((self._previous_plan[1:], middle[None]), dim=0)

    # Latents ------------------------------------------------------------------------------
    def _latent_slots(self, latents: LatentSamples | None) -> tuple[list[Tensor], list[Tensor]]:
        """Per CEM iteration, the ``[E, P / E, d]`` latents of the particle slots."""
        cfg, e = self.config, self.model.ensemble_size
        p = cfg.particles
        draws: dict[str, list[Tensor]] = {}
        for key, dim in (
            ("dynamics", self.model.dynamics_latent_dim),
            ("reward", self.model.reward_latent_dim),
        ):
            z = None if latents is None else latents.get(key)
            if dim == 0 and (z is None or z.shape[-1] == 0):
                empty = torch.zeros(e, p // e, 0, device=self.device)
                draws[key] = [empty]
                continue
            if z is None:
                raise ValueError(f"the model needs {key!r} latents of dimension {dim}")
            z = torch.as_tensor(z, dtype=torch.float32, device=self.device)
            n = z.shape[0]
            if z.dim() != 2 or z.shape[1] != dim or n not in (p, cfg.iterations * p):
                raise ValueError(
                    f"latents[{key!r}] must be [N, {dim}] with N = {p} or "
                    f"{cfg.iterations * p}, got {tuple(z.shape)}"
                )
            draws[key] = list(z.view(n // p, e, p // e, dim).unbind(0))
        return draws["dynamics"], draws["reward"]

    # Rollouts -----------------------------------------------------------------------------
    def _start_rows(self, obs: Tensor, population: int) -> Tensor:
        e, p = self.model.ensemble_size, self.config.particles
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self.device).reshape(-1)
        return obs.expand(e, population * (p // e), obs.numel()).contiguous()

    def _rollout(
        self, obs: Tensor, actions: Tensor, z_dyn: Tensor, z_rew: Tensor, record: bool
    ) -> RolloutResult:
        cfg, e = self.config, self.model.ensemble_size
        pop, horizon = actions.shape[:2]
        k = cfg.particles // e
        rows = self._start_rows(obs, pop)
        rollout = self.model.start_rollout(
            actions, z_dyn, z_rew, cfg.reward == "sample", self.generator
        )
        total = torch.zeros(e, pop * k, device=self.device)
        done = torch.zeros(e, pop * k, dtype=torch.bool, device=self.device)
        trajectory, rewards = [rows.clone()] if record else None, [] if record else None
        for t in range(horizon):
            rows, r = rollout.step(t, rows)
            total += r
            if self.termination_fn is not None:
                done |= self.termination_fn(rows)
            if record:
                trajectory.append(rows.clone())
                rewards.append(r.clone())

        def per_candidate(x: Tensor) -> Tensor:  # [E, pop * k, ...] -> [pop, P, ...]
            x = x.reshape(e, pop, k, *x.shape[2:]).transpose(0, 1)
            return x.reshape(pop, e * k, *x.shape[3:])

        penalty = cfg.done_penalty  # a Python scalar: no host-to-device copy per iteration
        # torch.where, not arithmetic: a terminated particle's rewards may be inf or NaN.
        particle_returns = per_candidate(torch.where(done, penalty, total))
        terminated = per_candidate(done)
        if cfg.termination_rule == "particle":
            returns = particle_returns.mean(1)
        else:
            returns = torch.where(terminated.any(1), penalty, per_candidate(total).mean(1))
        returns = torch.nan_to_num(returns, nan=-math.inf)
        result = RolloutResult(
            returns=returns,
            particle_returns=particle_returns,
            terminated=terminated,
            member=torch.arange(e, device=self.device).repeat_interleave(k),
        )
        if record:
            result.observations = torch.stack([per_candidate(x) for x in trajectory])
            result.rewards = torch.stack([per_candidate(x) for x in rewards])
        return result

    @torch.inference_mode()
    def rollout(
        self,
        obs: Tensor,
        actions: Tensor,
        latents: LatentSamples | None = None,
        record: bool = True,
    ) -> RolloutResult:
        """Predict the outcome of given action sequences (for inspection and tests).

        :param obs: current observation ``[ds]``.
        :param actions: ``[population, H, da]`` (any population and horizon).
        :param latents: as for :meth:`plan` with ``N = P`` (the first ``P`` rows are used).
        :param record: keep the trajectories and rewards.
        """
        z_dyn, z_rew = self._latent_slots(latents)
        actions = torch.as_tensor(actions, dtype=torch.float32, device=self.device)
        return self._rollout(obs, actions, z_dyn[0], z_rew[0], record)

    def _sample(self, mean: Tensor, std: Tensor) -> Tensor:
        cfg = self.config
        shape = (cfg.population, *mean.shape)
        low, high = self.action_low, self.action_high
        if cfg.sampling == "truncated":
            eps = torch.empty(shape, device=self.device)
            torch.nn.init.trunc_normal_(eps, a=-2.0, b=2.0, generator=self.generator)
            std = torch.minimum(std, torch.minimum(mean - low, high - mean).clamp_min(0) / 2)
        else:
            eps = torch.randn(shape, device=self.device, generator=self.generator)
        return torch.clamp(mean + std * eps, low, high)

    def refit(self, mean: Tensor, std: Tensor, elites: Tensor) -> tuple[Tensor, Tensor]:
        """One CEM update of the sampling distribution ``(mean, std) [H, da]`` towards the
        ``elites [num_elites, H, da]``, smoothed by ``alpha`` (see :class:`CEMConfig`)."""
        a = self.config.alpha
        mean = a * mean + (1 - a) * elites.mean(0)
        if self.config.smoothing == "variance":
            std = (a * std.square() + (1 - a) * elites.var(0, unbiased=False)).sqrt()
        else:
            std = a * std + (1 - a) * elites.std(0, unbiased=False)
        return mean, std

    @torch.inference_mode()
    def plan(self, obs: Tensor, latents: LatentSamples | None = None) -> Tensor:
        """Plan from ``obs [ds]`` and return the first action ``[da]`` (on ``device``).

        :param latents: ``{"dynamics": [N, d_dyn], "reward": [N, d_rew]}`` guide samples with
            ``N = iterations * P`` (fresh per CEM iteration) or ``N = P`` (reused by every
            iteration); see :attr:`num_latent_samples`. ``None`` or absent keys for
            latent-free models.
        """
        cfg = self.config
        z_dyn, z_rew = self._latent_slots(latents)
        mean = self.initial_mean()
        half_range = 0.5 * (self.action_high - self.action_low)
        std = (cfg.init_std * half_range).expand_as(mean).clone()
        for i in range(cfg.iterations):
            candidates = self._sample(mean, std)
            returns = self._rollout(
                obs, candidates, z_dyn[i % len(z_dyn)], z_rew[i % len(z_rew)], record=False
            ).returns
            elites = candidates[torch.topk(returns, cfg.num_elites).indices]
            mean, std = self.refit(mean, std, elites)
        self._previous_plan = mean
        self.last_plan = mean
        return mean[0].clone()
