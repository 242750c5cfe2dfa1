"""Inference of the didactic example: the cartpole's hidden parameters from one episode.

Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs: Transferable Model-based RL in a
Handful of Trials", AAAI 2020, Section "Didactic example with multiple factors" (Figure 2).
The dynamics and reward of the swing-up cartpole are known up to their hidden parameters
``eta = (eta_a, eta_l, eta_x)`` (action scale, pole length, goal x of the pole tip); the
parameters are replaced by latent variables and inferred by mean-field variational inference.

Model (one per task, :func:`episode_model`)
    Latents ``z_a, z_l, z_x`` (one dimension each) with Normal priors; the parameters in
    natural units are ``eta_a = softplus(z_a)``, ``eta_l = softplus(z_l)``, ``eta_x = z_x``
    (:func:`to_eta`). Under the initial prior ``N(0, 1)`` the true values (``eta_a = 1``:
    ``z = 0.54``; ``eta_l = 0.5, 0.7``: ``z = -0.43, 0.01``; goals 0 and 1 m: ``z = 0, 1``)
    all lie within one prior std. Likelihood of an episode's transitions, under
    ``pyro.plate("transitions", N, dim=-1)``::

        next_obs ~ Normal(cartpole_dynamics(obs, act, eta), obs_noise)          (5 dims)
        reward   ~ Normal(cartpole_reward(obs, act, next_obs, eta, "squared"), reward_noise)

    the paper's squared tip-to-goal distance reward (``-d^2``) and no track limit. The env is
    deterministic: the noise scales (``1e-2`` both by default) only set how sharp the
    posterior is.

Beliefs (:class:`Belief`)
    A prior or posterior is a mean-field Gaussian over the three latents; between episodes it
    is widened by a diffusion ``d`` per latent (:meth:`Belief.widened`, a Gaussian random walk
    of the latents): ``N(loc_k, sqrt(scale_k^2 + d^2))``.

Guide and inference (:func:`infer_episode`)
    A mean-field diagonal Gaussian, one ``Normal(loc, scale)`` per latent site: the guide
    :class:`~ghp_pyro.structure.Structure` derives with ``AutoNormal``, written out because
    it starts at the episode's prior loc (per site, which ``AutoNormal``'s init functions do
    not take from a previous posterior) with a small scale. SVI with ``TraceMeanField_ELBO``
    (vectorized particles, ``max_plate_nesting=2``: the restarts and the transitions) and
    ``ClippedAdam`` at constant learning rates (locs 0.05, scales 0.1) for 30 % of the steps,
    then decaying geometrically by ``2e-5``: the posterior std is ``5e-5`` to ``1e-3`` in
    latent units, so the last steps must be far smaller than that for the posterior mean to
    settle. Checked against a Laplace approximation on a random episode
    (:func:`laplace_approximation`; see ``docs/RESULTS.md``).

Natural units (:func:`natural_posterior`)
    The posterior mean and std of ``eta`` are Monte-Carlo estimates over ``mc_samples``
    guide samples pushed through :func:`to_eta` (the prior's too: episode 0).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import pyro
import pyro.distributions as dist
import torch
import torch.nn.functional as F
from pyro import poutine
from pyro.infer import SVI, TraceMeanField_ELBO
from pyro.optim import LambdaLR
from pyro.optim.clipped_adam import ClippedAdam as TorchClippedAdam
from pyro.poutine.util import site_is_subsample

from ghp_pyro.config import ConfigError
from ghp_pyro.envs.cartpole import cartpole_dynamics, cartpole_reward
from ghp_pyro.toy.config import ToyConfig

__all__ = [
    "FACTORS",
    "SITES",
    "Belief",
    "episode_model",
    "infer_episode",
    "laplace_approximation",
    "natural_posterior",
    "restart_elbos",
    "restart_offsets",
    "to_eta",
]

#: hidden parameters, in the order of the cartpole's torch functions
FACTORS = ("eta_a", "eta_l", "eta_x")
#: their latent sites
SITES = ("z_a", "z_l", "z_x")
_POSITIVE = (True, True, False)

Tensor = torch.Tensor


# --------------------------------------------------------------------------------------------
# Parameterization


def to_eta(z: Tensor) -> Tensor:
    """Latents ``[..., 3]`` to natural units: softplus for the positive ``eta_a``, ``eta_l``."""
    return torch.stack(
        [F.softplus(z[..., i]) if pos else z[..., i] for i, pos in enumerate(_POSITIVE)], -1
    )


@dataclass
class Belief:
    """A mean-field Gaussian over the three latents (a prior or a posterior), latent units."""

    loc: Tensor  # [3]
    scale: Tensor  # [3]

    @classmethod
    def standard_normal(cls) -> Belief:
        return cls(torch.zeros(3), torch.ones(3))

    def widened(self, diffusion: float) -> Belief:
        """The random-walk step between episodes: variance plus ``diffusion^2``."""
        return Belief(self.loc.clone(), torch.sqrt(self.scale**2 + diffusion**2))

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        eps = torch.randn(n, 3, generator=generator)
        return self.loc + self.scale * eps


# --------------------------------------------------------------------------------------------
# Model, guide, inference


def episode_model(
    data: dict[str, Tensor], prior: Belief, obs_noise: float, reward_noise: float,
    restarts: int = 1,
) -> None:
    """Pyro model of one episode's transitions given the prior ``prior`` of the latents.

    :param data: ``obs [N, 5]``, ``act [N, 1]``, ``next_obs [N, 5]``, ``reward [N]``.
    :param restarts: independent copies of the model (a ``restarts`` plate), one per SVI
        restart.
    """
    restart_plate = pyro.plate("restarts", restarts, dim=-2)
    with restart_plate:
        z = [pyro.sample(s, dist.Normal(prior.loc[i], prior.scale[i]))
             for i, s in enumerate(SITES)]
    # Sites are [R, 1] (R restarts at dim -2), [P, R, 1] under vectorized ELBO particles
    # (dim -3): eta [..., R, 1, 3] broadcasts against the N transitions at dim -1. One more
    # dim would count every transition once per particle.
    eta = to_eta(torch.stack(torch.broadcast_tensors(*z), -1))
    obs, act, next_obs = data["obs"], data["act"], data["next_obs"]
    with restart_plate, pyro.plate("transitions", obs.shape[0], dim=-1):
        pred = cartpole_dynamics(obs, act, eta)
        pyro.sample("next_obs", dist.Normal(pred, obs_noise).to_event(1), obs=next_obs)
        r = cartpole_reward(obs, act, next_obs, eta, mode="squared")
        pyro.sample("reward", dist.Normal(r, reward_noise), obs=data["reward"])


def restart_offsets(restarts: int, offset: float) -> Tensor:
    """``[R]`` offsets of the restarts' starting locs: 0, +offset, -offset, +2 offset, ..."""
    k = torch.arange(restarts)
    return offset * ((k + 1) // 2) * torch.where(k % 2 == 1, 1.0, -1.0)


def _guide(prefix: str, prior: Belief, init_scale: float, offsets: Tensor) -> Callable[..., None]:
    """Mean-field Normal guide, one per restart; parameters ``{prefix}.{site}.loc`` / ``.scale``
    of shape ``[R, 1]``.

    Restart ``r`` starts at the prior's loc plus ``offsets[r]`` with scale ``min(prior scale,
    init_scale)``: a small initial scale gives low-variance gradients while the loc travels,
    as ``AutoNormal``'s ``init_scale`` does for the structures.
    """
    starts = offsets[:, None]

    def guide(*args, **kwargs) -> None:
        with pyro.plate("restarts", len(offsets), dim=-2):
            for i, s in enumerate(SITES):
                loc = pyro.param(f"{prefix}.{s}.loc", prior.loc[i] + starts)
                scale = pyro.param(
                    f"{prefix}.{s}.scale",
                    prior.scale[i].clamp(max=init_scale).expand_as(starts).clone(),
                    constraint=dist.constraints.positive,
                )
                pyro.sample(s, dist.Normal(loc, scale))

    return guide


@torch.no_grad()
def restart_elbos(model: Callable, guide: Callable, args: tuple, restarts: int,
                  particles: int) -> Tensor:
    """``[R]`` Monte-Carlo ELBO of each restart's guide (``particles`` samples)."""
    with pyro.plate("elbo_particles", particles, dim=-3):
        guide_tr = poutine.trace(guide).get_trace(*args)
        model_tr = poutine.trace(poutine.replay(model, trace=guide_tr)).get_trace(*args)
    elbo = torch.zeros(particles, restarts)
    for tr, sign in ((model_tr, 1.0), (guide_tr, -1.0)):
        for site in tr.nodes.values():
            if site["type"] == "sample" and not site_is_subsample(site):
                lp = site["fn"].log_prob(site["value"])
                elbo = elbo + sign * lp.expand(particles, restarts, lp.shape[-1]).sum(-1)
    return elbo.mean(0)


def infer_episode(
    data: dict[str, Tensor], prior: Belief, config: ToyConfig, prefix: str
) -> tuple[Belief, float]:
    """Fit the guide to one episode's data under ``prior``: ``(posterior, final loss)``.

    SVI with ``TraceMeanField_ELBO`` (the Normal-Normal KL in closed form) and
    ``ClippedAdam`` under a ``LambdaLR`` schedule: constant for ``warm_fraction`` of the
    steps, then a geometric decay by ``lr_decay``; locs and scales have their own base
    learning rates. ``config.restarts`` guides start from different locs in one vectorized
    SVI (elementwise Adam keeps them independent); the posterior is the one with the best
    ELBO, and the loss its negative ELBO. One start is not enough: while the tip waits at the
    old goal, ``-d^2`` is nearly as well explained by the goal mirrored through the tip, and
    SVI from the prior's loc falls into either.

    The guide's parameters live in the global param store under ``prefix``; any left from an
    earlier call with the same prefix are replaced.

    :raises ~ghp_pyro.config.ConfigError: if SVI diverges (the settings to change are named).
    """
    store = pyro.get_param_store()
    for name in [n for n in store.keys() if n.startswith(prefix + ".")]:
        del store[name]
    restarts = config.restarts
    guide = _guide(prefix, prior, config.guide_init_scale,
                   restart_offsets(restarts, config.restart_offset))
    n = config.svi_steps
    warm = int(config.warm_fraction * n)

    def optim_args(module_name: str, param_name: str) -> dict[str, float]:
        return {"lr": config.lr if param_name.endswith(".loc") else config.scale_lr}

    def schedule(step: int) -> float:
        # Constant while the locs travel (a moved goal: 1 in latent units), then geometric
        # decay: the locs must settle far below the posterior std (5e-5 to 1e-3).
        if step < warm:
            return 1.0
        return config.lr_decay ** ((step - warm) / max(1, n - 1 - warm))

    # ClippedAdam clamps each gradient element to 10: the first, huge gradients would
    # otherwise inflate Adam's second moment for hundreds of steps and stall the scales.
    scheduler = LambdaLR(
        {"optimizer": TorchClippedAdam, "optim_args": optim_args, "lr_lambda": schedule}
    )
    elbo = TraceMeanField_ELBO(
        num_particles=config.elbo_particles, vectorize_particles=True, max_plate_nesting=2
    )
    svi = SVI(episode_model, guide, scheduler, elbo)
    args = (data, prior, config.obs_noise, config.reward_noise, restarts)
    try:
        for _ in range(n):
            svi.step(*args)
            scheduler.step()
    except ValueError as e:  # a NaN loc or scale fails the guide's argument checks
        raise ConfigError(f"SVI diverged ({str(e).splitlines()[0]}); lower lr or raise the "
                          "noise scales") from e
    elbos = restart_elbos(episode_model, guide, args, restarts, particles=64)
    best = int(torch.argmax(torch.nan_to_num(elbos, nan=-math.inf)))
    loss = -float(elbos[best])
    if not math.isfinite(loss):
        raise ConfigError(f"SVI diverged (loss {loss}); lower lr or raise the noise scales")
    loc = torch.stack([store[f"{prefix}.{s}.loc"].detach()[best, 0] for s in SITES])
    scale = torch.stack([store[f"{prefix}.{s}.scale"].detach()[best, 0] for s in SITES])
    return Belief(loc.clone(), scale.clone()), loss


def laplace_approximation(data: dict[str, Tensor], prior: Belief, config: ToyConfig,
                          start: Tensor) -> Belief:
    """The mean-field Laplace approximation of one episode's posterior, in latent units.

    An independent check of :func:`infer_episode`: the log joint is written out here in plain
    torch (not traced from :func:`episode_model`), its mode found by L-BFGS in float64 from
    ``start``, and the stds are ``1 / sqrt(diag H)`` with ``H`` the Hessian of the negative
    log joint there: the optimum of a mean-field Gaussian guide's ELBO on a Gaussian
    posterior.

    :param start: where L-BFGS starts (e.g. SVI's loc: the mode SVI should have found).
    """
    data = {k: v.double() for k, v in data.items()}
    loc, scale = prior.loc.double(), prior.scale.double()
    obs, act, next_obs = data["obs"], data["act"], data["next_obs"]

    def neg_log_joint(z: Tensor) -> Tensor:
        eta = to_eta(z)
        pred = cartpole_dynamics(obs, act, eta)
        r = cartpole_reward(obs, act, next_obs, eta, mode="squared")
        return -(dist.Normal(pred, config.obs_noise).log_prob(next_obs).sum()
                 + dist.Normal(r, config.reward_noise).log_prob(data["reward"]).sum()
                 + dist.Normal(loc, scale).log_prob(z).sum())

    z = start.detach().double().clone().requires_grad_(True)
    opt = torch.optim.LBFGS([z], max_iter=500, tolerance_grad=1e-12, tolerance_change=1e-15,
                            line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        loss = neg_log_joint(z)
        loss.backward()
        return loss

    for _ in range(5):
        opt.step(closure)
    hessian = torch.autograd.functional.hessian(neg_log_joint, z.detach())
    return Belief(z.detach(), hessian.diagonal().rsqrt())


def natural_posterior(
    belief: Belief, truth: tuple[float, float, float], samples: int, seed: int
) -> dict[str, dict[str, float]]:
    """``{factor: {"mean", "std", "true"}}`` in natural units, by Monte Carlo through
    :func:`to_eta`; the latent ``loc`` / ``scale`` ride along."""
    g = torch.Generator().manual_seed(seed)
    # float64: a posterior std of 1e-5 around 0.5 is near float32's resolution of the mean
    eps = torch.randn(samples, 3, generator=g, dtype=torch.float64)
    eta = to_eta(belief.loc.double() + belief.scale.double() * eps)
    out = {}
    for i, name in enumerate(FACTORS):
        out[name] = {
            "mean": float(eta[:, i].mean()),
            "std": float(eta[:, i].std()),
            "true": float(truth[i]),
            "z_loc": float(belief.loc[i]),
            "z_scale": float(belief.scale[i]),
        }
    return out
