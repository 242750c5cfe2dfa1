"""Model-predictive control by the cross-entropy method (CEM) over action sequences.

The controller of Algorithm 1 of Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs:
Transferable Model-based RL in a Handful of Trials" (AAAI 2020), as in PETS (Chua et al.,
NeurIPS 2018). At every environment step :class:`CEMPlanner` searches over action sequences
of horizon ``H``: it samples candidates from a Gaussian, scores them by the return that
:func:`~ghp_pyro.planning.rollout.evaluate_action_sequences` predicts with the model, refits
the Gaussian to the elites (:meth:`CEMPlanner.refit`), and after the last iteration executes
the first action of the final mean. The next step starts from that mean shifted by one step.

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

Tasks in lockstep
    :meth:`CEMPlanner.plan_tasks` plans ``T`` tasks in one step: observations ``[T, ds]``,
    latents ``[T, N, d]``, one sampling distribution and warm start per task, every task's
    candidates rolled out by the same batched matmuls (see :mod:`ghp_pyro.planning.rows`),
    one elite selection for all. Its ``tasks`` argument names the task slots planned, so that
    a task whose episode has ended drops out of the batch and the others keep their own warm
    starts. :meth:`CEMPlanner.plan` is the case of one task.

The planner knows nothing about Pyro: latent samples arrive as plain tensors.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import torch

from ghp_pyro import validation
from ghp_pyro.planning.planning_model import PlanningModel
from ghp_pyro.planning.rollout import RolloutResult, TerminationFn, evaluate_action_sequences

Tensor = torch.Tensor
LatentSamples = Mapping[str, Tensor]

__all__ = ["CEMConfig", "CEMPlanner", "LatentSamples"]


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


class CEMPlanner:
    """MPC by CEM over action sequences with TS-infinity particles (Algorithm 1), for one task
    or several in lockstep.

    :param model: the model to plan with (see :mod:`ghp_pyro.planning.planning_model`).
    :param action_low: lower action bounds ``[da]``.
    :param action_high: upper action bounds ``[da]``.
    :param config: CEM settings.
    :param termination_fn: ``next_obs [M, R, ds] -> bool [M, R]``, or ``None`` for none (see
        :mod:`ghp_pyro.planning.rollout` for the termination rule).
    :param device: where planning runs; the model must live there too.
    :param generator: random number generator (on ``device``) for CEM and model noise.
    :param dtype: floating type of the planning (the model's; float64 in exactness tests).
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
        dtype: torch.dtype = torch.float32,
    ) -> None:
        self.model = model
        self.config = config if config is not None else CEMConfig()
        self.termination_fn = termination_fn
        self.device = torch.device(device)
        self.generator = generator
        self.dtype = dtype
        kw = dict(dtype=dtype, device=self.device)
        self.action_low = torch.as_tensor(action_low, **kw).reshape(-1)
        self.action_high = torch.as_tensor(action_high, **kw).reshape(-1)
        if self.action_low.shape != self.action_high.shape or not bool(
            (self.action_low < self.action_high).all()
        ):
            raise ValueError("action bounds must have one shape and low < high")
        e, p = model.ensemble_size, self.config.particles
        if p % e:
            raise ValueError(f"particles ({p}) must be a multiple of the ensemble size ({e})")
        self._previous_plans: Tensor | None = None  # [task slots, H, da] or None
        self._planned = torch.zeros(0, dtype=torch.bool)  # slots that have a previous plan
        #: Per task slot, the return over the horizon that the last planning step expected
        #: of its plan: the mean of the last CEM iteration's elites' returns (what the model
        #: promises; :func:`ghp_pyro.diagnostics.model_optimism` sets it against the env's).
        self.predicted_returns = torch.zeros(0, dtype=dtype)

    @property
    def action_dim(self) -> int:
        return self.action_low.numel()

    @property
    def num_latent_samples(self) -> int:
        """Latent samples :meth:`plan` expects per key (and task): ``iterations * P`` or ``P``."""
        cfg = self.config
        return cfg.iterations * cfg.particles if cfg.latents == "iteration" else cfg.particles

    def reset(self, num_tasks: int = 1) -> None:
        """Forget the warm starts (call at the start of an episode) of ``num_tasks`` task
        slots (the tasks :meth:`plan_tasks` will plan)."""
        self._previous_plans = torch.zeros(num_tasks, self.config.horizon, self.action_dim,
                                           dtype=self.dtype, device=self.device)
        self._planned = torch.zeros(num_tasks, dtype=torch.bool, device=self.device)
        self.predicted_returns = torch.full((num_tasks,), math.nan, dtype=self.dtype,
                                            device=self.device)

    def copy_warm_starts(self, source: Sequence[int], target: Sequence[int]) -> None:
        """Give task slots ``target`` the warm starts of ``source`` (a task that changes
        mid-episode and is planned in another slot from then on keeps its plan)."""
        self._slots(target)
        src = torch.as_tensor(list(source), dtype=torch.long, device=self.device)
        dst = torch.as_tensor(list(target), dtype=torch.long, device=self.device)
        self._previous_plans[dst] = self._previous_plans[src]
        self._planned[dst] = self._planned[src]

    def last_plan(self, slot: int = 0) -> Tensor | None:
        """The CEM mean the last planning step of task slot ``slot`` ended on, ``[H, da]``
        (what the warm start shifts), ``None`` before that slot's first plan."""
        if self._previous_plans is None or slot >= len(self._planned) or not bool(
            self._planned[slot]
        ):
            return None
        return self._previous_plans[slot]

    def initial_mean(self, tasks: Tensor | None = None) -> Tensor:
        """The CEM means the next planning step starts from: each task's previous plan shifted
        by one step, padded with the middle of the action range (the middle throughout before
        a task's first plan); ``[H, da]`` for one task (``tasks=None``), else ``[T, H, da]``."""
        single = tasks is None
        tasks = self._slots(tasks)
        middle = 0.5 * (self.action_low + self.action_high)
        horizon = self.config.horizon
        mean = middle.expand(len(tasks), horizon, -1).clone()
        if self.config.warm_start and self._previous_plans is not None:
            warm = self._planned[tasks]
            shifted = self._previous_plans[tasks, 1:]
            mean[:, :-1] = torch.where(warm[:, None, None], shifted, mean[:, :-1])
        return mean[0] if single else mean

    def _slots(self, tasks: Tensor | Sequence[int] | None) -> Tensor:
        if tasks is None:
            tasks = [0]
        tasks = torch.as_tensor(tasks, dtype=torch.long, device=self.device).reshape(-1)
        slots = 0 if self._previous_plans is None else len(self._previous_plans)
        if self._previous_plans is None or (len(tasks) and int(tasks.max()) >= slots):
            size = max(slots, int(tasks.max()) + 1 if len(tasks) else 1)
            plans = torch.zeros(size, self.config.horizon, self.action_dim, dtype=self.dtype,
                                device=self.device)
            planned = torch.zeros(size, dtype=torch.bool, device=self.device)
            predicted = torch.full((size,), math.nan, dtype=self.dtype, device=self.device)
            if self._previous_plans is not None:
                plans[:slots], planned[:slots] = self._previous_plans, self._planned
                predicted[:slots] = self.predicted_returns
            self._previous_plans, self._planned = plans, planned
            self.predicted_returns = predicted
        return tasks

    # Latents ------------------------------------------------------------------------------
    def _latent_slots(self, latents: LatentSamples | None, num_tasks: int,
                      batched: bool) -> tuple[list[Tensor], list[Tensor]]:
        """Per CEM iteration, the ``[T, E, P / E, d]`` latents of the particle slots."""
        cfg, e = self.config, self.model.ensemble_size
        p = cfg.particles
        draws: dict[str, list[Tensor]] = {}
        for key, dim in (
            ("dynamics", self.model.dynamics_latent_dim),
            ("reward", self.model.reward_latent_dim),
        ):
            z = None if latents is None else latents.get(key)
            if dim == 0 and (z is None or z.shape[-1] == 0):
                empty = torch.zeros(num_tasks, e, p // e, 0, dtype=self.dtype, device=self.device)
                draws[key] = [empty]
                continue
            if z is None:
                raise ValueError(f"the model needs {key!r} latents of dimension {dim}")
            z = torch.as_tensor(z, dtype=self.dtype, device=self.device)
            if not batched:
                z = z[None]
            n = z.shape[1] if z.dim() == 3 else -1
            if (z.dim() != 3 or z.shape[0] != num_tasks or z.shape[2] != dim
                    or n not in (p, cfg.iterations * p)):
                want = f"[{num_tasks}, N, {dim}]" if batched else f"[N, {dim}]"
                got = tuple(z.shape[1:]) if not batched else tuple(z.shape)
                raise ValueError(
                    f"latents[{key!r}] must be {want} with N = {p} or "
                    f"{cfg.iterations * p}, got {got}"
                )
            draws[key] = list(z.view(num_tasks, n // p, e, p // e, dim).unbind(1))
        return draws["dynamics"], draws["reward"]

    # Rollouts -----------------------------------------------------------------------------
    def _rollout(
        self, obs: Tensor, actions: Tensor, z_dyn: Tensor, z_rew: Tensor, tasks: Tensor,
        record: bool
    ) -> RolloutResult:
        cfg = self.config
        return evaluate_action_sequences(
            self.model,
            obs,
            actions,
            z_dyn,
            z_rew,
            tasks=tasks,
            termination_fn=self.termination_fn,
            termination_rule=cfg.termination_rule,
            done_penalty=cfg.done_penalty,
            sample_reward=cfg.reward == "sample",
            generator=self.generator,
            record=record,
        )

    @torch.inference_mode()
    def rollout(
        self,
        obs: Tensor,
        actions: Tensor,
        latents: LatentSamples | None = None,
        record: bool = True,
    ) -> RolloutResult:
        """Predict the outcome of given action sequences of one task (for inspection and
        tests).

        :param obs: current observation ``[ds]``.
        :param actions: ``[population, H, da]`` (any population and horizon).
        :param latents: as for :meth:`plan` with ``N = P`` (the first ``P`` rows are used).
        :param record: keep the trajectories and rewards.
        """
        z_dyn, z_rew = self._latent_slots(latents, 1, batched=False)
        actions = torch.as_tensor(actions, dtype=self.dtype, device=self.device)
        obs = torch.as_tensor(obs, dtype=self.dtype, device=self.device).reshape(1, -1)
        tasks = torch.zeros(1, dtype=torch.long, device=self.device)
        return self._rollout(obs, actions[None], z_dyn[0], z_rew[0], tasks, record).task(0)

    # CEM ----------------------------------------------------------------------------------
    def _sample(self, mean: Tensor, std: Tensor, noise: Tensor | None) -> Tensor:
        """Candidates ``[T, population, H, da]`` around ``mean, std [T, H, da]``; ``noise``
        (standard normal, same shape) replaces the draws where given (exactness tests)."""
        cfg = self.config
        shape = (mean.shape[0], cfg.population, *mean.shape[1:])
        low, high = self.action_low, self.action_high
        mean, std = mean[:, None], std[:, None]
        if cfg.sampling == "truncated":
            if noise is None:
                eps = torch.empty(shape, dtype=self.dtype, device=self.device)
                torch.nn.init.trunc_normal_(eps, a=-2.0, b=2.0, generator=self.generator)
            else:
                eps = noise
            std = torch.minimum(std, torch.minimum(mean - low, high - mean).clamp_min(0) / 2)
        elif noise is None:
            eps = torch.randn(shape, dtype=self.dtype, device=self.device,
                              generator=self.generator)
        else:
            eps = noise
        return torch.clamp(mean + std * eps, low, high)

    def refit(self, mean: Tensor, std: Tensor, elites: Tensor) -> tuple[Tensor, Tensor]:
        """One CEM update of the sampling distributions ``(mean, std) [..., H, da]`` towards
        the ``elites [..., num_elites, H, da]``, smoothed by ``alpha`` (see :class:`CEMConfig`)."""
        a = self.config.alpha
        mean = a * mean + (1 - a) * elites.mean(-3)
        if self.config.smoothing == "variance":
            std = (a * std.square() + (1 - a) * elites.var(-3, unbiased=False)).sqrt()
        else:
            std = a * std + (1 - a) * elites.std(-3, unbiased=False)
        return mean, std

    @torch.inference_mode()
    def plan(self, obs: Tensor, latents: LatentSamples | None = None) -> Tensor:
        """Plan one task from ``obs [ds]`` and return the first action ``[da]`` (on
        ``device``); the task's warm start is slot 0.

        :param latents: ``{"dynamics": [N, d_dyn], "reward": [N, d_rew]}`` guide samples with
            ``N = iterations * P`` (fresh per CEM iteration) or ``N = P`` (reused by every
            iteration); see :attr:`num_latent_samples`. ``None`` or absent keys for
            latent-free models.
        """
        obs = torch.as_tensor(obs, dtype=self.dtype, device=self.device).reshape(1, -1)
        z_dyn, z_rew = self._latent_slots(latents, 1, batched=False)
        return self._plan(obs, z_dyn, z_rew, self._slots(None), None)[0].clone()

    @torch.inference_mode()
    def plan_tasks(
        self,
        obs: Tensor,
        latents: LatentSamples | None = None,
        tasks: Tensor | Sequence[int] | None = None,
        noise: Sequence[Tensor] | None = None,
    ) -> Tensor:
        """Plan ``T`` tasks at once from ``obs [T, ds]``; returns their first actions
        ``[T, da]``.

        :param latents: ``{"dynamics": [T, N, d_dyn], "reward": [T, N, d_rew]}``: each task's
            guide samples, as for :meth:`plan`.
        :param tasks: the task slot of each row (default ``0 ... T - 1``): its warm start, and
            a per-task model's ensemble. Slots not named keep their warm starts untouched.
        :param noise: per CEM iteration, the standard normal draws ``[T, population, H, da]``
            of the candidates (default: drawn from ``generator``): exactness tests give them,
            and the oracle, which draws each task's from its own stream.
        """
        obs = torch.as_tensor(obs, dtype=self.dtype, device=self.device)
        num = obs.shape[0]
        slots = self._slots(range(num) if tasks is None else tasks)
        if len(slots) != num:
            raise ValueError(f"tasks names {len(slots)} slots for {num} observations")
        z_dyn, z_rew = self._latent_slots(latents, num, batched=True)
        return self._plan(obs, z_dyn, z_rew, slots, noise).clone()

    def _plan(self, obs: Tensor, z_dyn: list[Tensor], z_rew: list[Tensor], slots: Tensor,
              noise: Sequence[Tensor] | None) -> Tensor:
        cfg = self.config
        mean = self.initial_mean(slots)
        half_range = 0.5 * (self.action_high - self.action_low)
        std = (cfg.init_std * half_range).expand_as(mean).clone()
        for i in range(cfg.iterations):
            candidates = self._sample(mean, std, None if noise is None else noise[i])
            returns = self._rollout(
                obs, candidates, z_dyn[i % len(z_dyn)], z_rew[i % len(z_rew)], slots,
                record=False,
            ).returns  # [T, population]
            best = torch.topk(returns, cfg.num_elites, dim=1).indices  # [T, elites]
            elites = candidates.gather(
                1, best[:, :, None, None].expand(-1, -1, *candidates.shape[2:]))
            mean, std = self.refit(mean, std, elites)
        self.predicted_returns[slots] = returns.gather(1, best).mean(1)
        self._previous_plans[slots] = mean
        self._planned[slots] = True
        return mean[:, 0]
