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

The planner knows nothing about Pyro: latent samples arrive as plain tensors.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import torch

from ghp_pyro import validation
from ghp_pyro.planning.models import PlanningModel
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
    """MPC by CEM over action sequences with TS-infinity particles (Algorithm 1).

    :param model: the model to plan with (see :mod:`ghp_pyro.planning.models`).
    :param action_low: lower action bounds ``[da]``.
    :param action_high: upper action bounds ``[da]``.
    :param config: CEM settings.
    :param termination_fn: ``next_obs [E, R, ds] -> bool [E, R]``, or ``None`` for none (see
        :mod:`ghp_pyro.planning.rollout` for the termination rule).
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
    def _rollout(
        self, obs: Tensor, actions: Tensor, z_dyn: Tensor, z_rew: Tensor, record: bool
    ) -> RolloutResult:
        cfg = self.config
        return evaluate_action_sequences(
            self.model,
            obs,
            actions,
            z_dyn,
            z_rew,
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
        """Predict the outcome of given action sequences (for inspection and tests).

        :param obs: current observation ``[ds]``.
        :param actions: ``[population, H, da]`` (any population and horizon).
        :param latents: as for :meth:`plan` with ``N = P`` (the first ``P`` rows are used).
        :param record: keep the trajectories and rewards.
        """
        z_dyn, z_rew = self._latent_slots(latents)
        actions = torch.as_tensor(actions, dtype=torch.float32, device=self.device)
        return self._rollout(obs, actions, z_dyn[0], z_rew[0], record)

    # CEM ----------------------------------------------------------------------------------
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
        return mean[0].clone()
