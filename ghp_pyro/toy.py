"""The didactic example: inferring the cartpole's hidden parameters, nothing else learned.

Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs: Transferable Model-based RL in a
Handful of Trials", AAAI 2020, Section "Didactic example with multiple factors" (Figure 2).
The dynamics and reward of the swing-up cartpole are known up to their hidden parameters
``eta = (eta_a, eta_l, eta_x)`` (action scale, pole length, goal x of the pole tip); the
parameters are replaced by latent variables and inferred by mean-field variational inference,
and the cart is controlled by random search (CEM) on the latent-conditioned known model.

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

Episodes and the random-walk prior
    Episode 1 acts uniformly at random for ``random_steps`` (200) steps; inference follows
    every episode, on that episode's data only; episodes 2+ are planned. So that a changed
    parameter can be followed without forgetting the others, the posterior after episode
    ``k`` becomes the prior of episode ``k + 1`` widened by a diffusion ``d`` per latent (a
    Gaussian random walk of the latents between episodes): ``N(loc_k, sqrt(scale_k^2 + d^2))``
    (default ``d = 0.1`` in latent units). At the start of episode ``move_episode`` (4) the goal
    moves from ``goal_x`` (0 m) to ``moved_goal_x`` (1 m); that episode is planned with the
    old belief, and inference after it must move ``z_x`` only.

Guide and inference (:func:`infer_episode`)
    A mean-field diagonal Gaussian, one ``Normal(loc, scale)`` per latent site: the guide
    :class:`~ghp_pyro.structure.Structure` derives with ``AutoNormal``, written out because
    it starts at the episode's prior loc (per site, which ``AutoNormal``'s init functions do
    not take from a previous posterior) with a small scale. SVI with ``TraceMeanField_ELBO``
    (vectorized particles, ``max_plate_nesting=1``) and ``ClippedAdam`` at constant learning
    rates (locs 0.05, scales 0.1) for 30 % of the steps, then decaying geometrically by
    ``2e-5``: the posterior std is ``5e-5`` to ``1e-3`` in latent units, so the last steps
    must be far smaller than that for the posterior mean to settle. Checked against a Laplace
    approximation on a random episode (see ``docs/RESULTS.md``).

Natural units
    The posterior mean and std of ``eta`` are Monte-Carlo estimates over ``mc_samples``
    guide samples pushed through :func:`to_eta` (the prior's too: episode 0).

Control
    :class:`~ghp_pyro.planner.CEMPlanner` on a :class:`~ghp_pyro.planner.FunctionModel` of
    the known dynamics and squared reward conditioned on each particle's latent ``z`` (both
    functions get the whole 3-vector); every planning step draws ``planner.num_latent_samples``
    fresh guide samples, so each candidate is scored under posterior samples.

Distance
    An episode's ``distance`` is the mean over its steps of the tip-to-goal distance of the
    next observation, with the goal in force during that episode.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyro
import pyro.distributions as dist
import torch
import torch.nn.functional as F
from pyro import poutine
from pyro.infer import SVI, TraceMeanField_ELBO
from pyro.optim import LambdaLR
from pyro.optim.clipped_adam import ClippedAdam as TorchClippedAdam
from pyro.poutine.util import site_is_subsample

from ghp_pyro import validation
from ghp_pyro.envs.cartpole import (
    CartPoleSwingUpEnv,
    cartpole_dynamics,
    cartpole_reward,
)
from ghp_pyro.loop import Episode, play
from ghp_pyro.planner import CEMConfig, CEMPlanner, FunctionModel

__all__ = [
    "FACTORS",
    "SITES",
    "ToyConfig",
    "ToyError",
    "episode_model",
    "infer_episode",
    "laplace_approximation",
    "natural_posterior",
    "plot_toy",
    "run_toy",
    "to_eta",
]

#: hidden parameters, in the order of the cartpole's torch functions
FACTORS = ("eta_a", "eta_l", "eta_x")
#: their latent sites
SITES = ("z_a", "z_l", "z_x")
_POSITIVE = (True, True, False)

Tensor = torch.Tensor
ProgressFn = Callable[[int, str], None]


class ToyError(ValueError):
    """A bad setting of the didactic example."""


@dataclass
class ToyConfig:
    """Settings of the didactic example (defaults: the documented run, a few CPU minutes).

    :param episodes: episodes per task (episode 1 random); at least ``move_episode + 1``
        to see control after the goal moved.
    :param steps: steps of each planned episode.
    :param random_steps: steps of the random episode 1 (the paper's 200).
    :param pole_lengths: the tasks.
    :param action_scale: true ``eta_a`` of both tasks.
    :param goal_x: true goal ``eta_x`` before the move (m).
    :param moved_goal_x: the goal from episode ``move_episode`` on (m).
    :param move_episode: the episode at whose start the goal moves (0: never).
    :param diffusion: std ``d`` of the random walk of each latent between episodes.
    :param obs_noise: std of the next-observation likelihood.
    :param reward_noise: std of the reward likelihood.
    :param svi_steps: SVI steps after each episode.
    :param lr: initial Adam learning rate of the guide's locs.
    :param scale_lr: initial learning rate of the guide's scales (in log space).
    :param lr_decay: factor of both learning rates at the last SVI step.
    :param warm_fraction: fraction of the SVI steps at the initial learning rates; the rest
        decays geometrically.
    :param guide_init_scale: largest initial guide scale (the guide starts at the prior).
    :param restarts: SVI runs from different starting locs, side by side in one vectorized
        SVI; the one with the best ELBO is the posterior. They start at the prior's loc, then
        at ``+offset``, ``-offset``, ``+2 offset``, ... from it in every latent.
    :param restart_offset: spacing of the starting locs (latent units; a goal move of 1 m is
        1).
    :param elbo_particles: vectorized ELBO particles.
    :param mc_samples: guide samples for the natural-unit mean and std.
    :param population: CEM candidates per iteration.
    :param horizon: planning horizon.
    :param iterations: CEM iterations per step.
    :param particles: particles (posterior samples) per candidate.
    :param seed: seed of every random draw (env resets, random actions, SVI, CEM).
    """

    episodes: int = 5
    steps: int = 200
    random_steps: int = 200
    pole_lengths: tuple[float, ...] = (0.5, 0.7)
    action_scale: float = 1.0
    goal_x: float = 0.0
    moved_goal_x: float = 1.0
    move_episode: int = 4
    diffusion: float = 0.1
    obs_noise: float = 1e-2
    reward_noise: float = 1e-2
    svi_steps: int = 400
    lr: float = 0.05
    scale_lr: float = 0.1
    lr_decay: float = 2e-5
    warm_fraction: float = 0.3
    guide_init_scale: float = 1e-2
    restarts: int = 3
    restart_offset: float = 1.0
    elbo_particles: int = 4
    mc_samples: int = 4000
    population: int = 100
    horizon: int = 15
    iterations: int = 3
    particles: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        try:
            validation.at_least(self, 1, "episodes", "steps", "random_steps", "svi_steps",
                                "restarts", "elbo_particles", "mc_samples", "population",
                                "horizon", "iterations", "particles")
            validation.at_least(self, 0, "move_episode", "seed")  # move_episode 0: never
            validation.positive(self, "obs_noise", "reward_noise", "lr", "scale_lr", "lr_decay",
                                "guide_init_scale", "action_scale")
            validation.within(self, "warm_fraction", 0.0, 1.0, "[0, 1)")
            validation.within(self, "restart_offset", 0.0, math.inf, "[0, inf)")
            validation.within(self, "diffusion", 0.0, math.inf, "[0, inf)")
            validation.number(self, "goal_x", "moved_goal_x")
        except ValueError as e:
            raise ToyError(str(e)) from None
        if not self.pole_lengths or min(self.pole_lengths) <= 0:
            raise ToyError("pole_lengths must be one or more positive lengths")

    def goal_in(self, episode: int) -> float:
        """The true goal during ``episode`` (1-based; 0 is the prior)."""
        moved = self.move_episode > 0 and episode >= self.move_episode
        return self.moved_goal_x if moved else self.goal_x


# --------------------------------------------------------------------------------------------
# Parameterization


def to_eta(z: Tensor) -> Tensor:
    """Latents ``[..., 3]`` to natural units: softplus for the positive ``eta_a``, ``eta_l``."""
    return torch.stack(
        [F.softplus(z[..., i]) if pos else z[..., i] for i, pos in enumerate(_POSITIVE)], -1
    )


# --------------------------------------------------------------------------------------------
# Model, guide, inference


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
        raise ToyError(f"SVI diverged ({str(e).splitlines()[0]}); lower lr or raise the "
                       "noise scales") from e
    elbos = restart_elbos(episode_model, guide, args, restarts, particles=64)
    best = int(torch.argmax(torch.nan_to_num(elbos, nan=-math.inf)))
    loss = -float(elbos[best])
    if not math.isfinite(loss):
        raise ToyError(f"SVI diverged (loss {loss}); lower lr or raise the noise scales")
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


# --------------------------------------------------------------------------------------------
# Episodes


def _planner(config: ToyConfig, generator: torch.Generator) -> CEMPlanner:
    def dynamics(obs: Tensor, act: Tensor, z: Tensor) -> Tensor:
        return cartpole_dynamics(obs, act, to_eta(z))

    def reward(obs: Tensor, act: Tensor, next_obs: Tensor, z: Tensor) -> Tensor:
        return cartpole_reward(obs, act, next_obs, to_eta(z), mode="squared")

    model = FunctionModel(dynamics, reward, dynamics_latent_dim=3, reward_latent_dim=3)
    cfg = CEMConfig(
        horizon=config.horizon,
        population=config.population,
        iterations=config.iterations,
        particles=config.particles,
    )
    return CEMPlanner(model, [-1.0], [1.0], cfg, termination_fn=None, generator=generator)


def _seed(config: ToyConfig, task: int, episode: int, purpose: int) -> int:
    return (config.seed * 1_000_003 + task * 10_007 + episode * 101 + purpose) % (2**31)


def run_toy(
    config: ToyConfig | None = None,
    progress: bool = False,
    out: str | Path | None = None,
    **overrides: object,
) -> dict:
    """Run the didactic example on both tasks; optionally write ``toy.json`` and ``toy.png``.

    :param config: settings (default :class:`ToyConfig`); ``overrides`` replace its fields,
        e.g. ``run_toy(episodes=4, steps=60)``.
    :param progress: show a tqdm bar (environment steps) on stderr.
    :param out: directory for ``toy.json`` and ``toy.png`` (``None``: write nothing).
    :returns: the content of ``toy.json``: ``{"config", "parameterization", "wall_s",
        "tasks": [{"pole_length", "episodes": [{"episode", "goal_x", "distance",
        "random", "eta_a": {"mean", "std", "true", ...}, "eta_l", "eta_x",
        "svi_loss"}, ...]}]}``; episode 0 is the prior (``distance`` ``None``).
    """
    config = config if config is not None else ToyConfig()
    if overrides:
        fields = asdict(config)
        unknown = sorted(set(overrides) - set(fields))
        if unknown:
            raise ToyError(f"unknown toy settings: {', '.join(unknown)}")
        fields.update(overrides)
        config = ToyConfig(**fields)  # type: ignore[arg-type]
    pyro.clear_param_store()
    start = time.perf_counter()
    # Every tensor here has a few hundred rows: intra-op threads only add wake-up latency
    # (measured 7 ms per op with 2 threads on a busy 2-core machine, 4 us with one).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    per_task = config.random_steps + (config.episodes - 1) * config.steps
    bar = None
    if progress:
        import sys

        from tqdm.auto import tqdm

        bar = tqdm(total=per_task * len(config.pole_lengths), desc="toy", unit="step",
                   file=sys.stderr, dynamic_ncols=True, mininterval=0.5)
    try:
        tasks = [
            _run_task(config, t, length, bar) for t, length in enumerate(config.pole_lengths)
        ]
    finally:
        torch.set_num_threads(threads)
        if bar is not None:
            bar.close()
    result = {
        "config": asdict(config),
        "parameterization": {
            "eta_a": "softplus(z_a)",
            "eta_l": "softplus(z_l)",
            "eta_x": "z_x",
            "prior": "N(0, 1) per latent before episode 1; then the previous posterior "
            "with variance + diffusion^2",
            "likelihood": "next_obs ~ N(cartpole_dynamics, obs_noise), "
            "reward ~ N(-d^2, reward_noise)",
        },
        "wall_s": time.perf_counter() - start,
        "tasks": tasks,
    }
    if out is not None:
        write_outputs(result, Path(out))
    return result


def _run_task(config: ToyConfig, index: int, pole_length: float, bar) -> dict:
    env = CartPoleSwingUpEnv(
        pole_length=pole_length,
        action_scale=config.action_scale,
        goal_x=config.goal_x,
        reward_mode="squared",
        track_limit=False,
    )
    generator = torch.Generator().manual_seed(_seed(config, index, 0, 7))
    planner = _planner(config, generator)
    n_latents = planner.num_latent_samples
    belief = Belief.standard_normal()
    prefix = f"toy.task{index}.q"

    def truth(episode: int) -> tuple[float, float, float]:
        return (config.action_scale, pole_length, config.goal_in(episode))

    rows = [{
        "episode": 0, "goal_x": config.goal_in(0), "distance": None, "random": False,
        **natural_posterior(belief, truth(0), config.mc_samples, _seed(config, index, 0, 3)),
        "svi_loss": None,
    }]
    for episode in range(1, config.episodes + 1):
        goal = config.goal_in(episode)
        env.set_task(goal_x=goal)
        prior = belief if episode == 1 else belief.widened(config.diffusion)
        random = episode == 1
        planner.reset()
        current = belief  # planning uses the posterior after the previous episode

        def act(obs: np.ndarray, current: Belief = current) -> np.ndarray:
            z = current.sample(n_latents, generator)
            latents = {"dynamics": z, "reward": z}
            return planner.plan(torch.as_tensor(obs, dtype=torch.float32), latents).numpy()

        def on_step(_episode: Episode) -> None:
            if bar is not None:
                bar.update(1)

        if bar is not None:
            bar.set_postfix_str(f"l={pole_length} episode {episode}")
        torch.manual_seed(_seed(config, index, episode, 1))
        data = play(
            env,
            None if random else act,
            config.random_steps if random else config.steps,
            _seed(config, index, episode, 0),
            on_step=on_step,
        )
        pyro.set_rng_seed(_seed(config, index, episode, 2))
        belief, loss = infer_episode(data.tensors(), prior, config, prefix)
        rows.append({
            "episode": episode,
            "goal_x": goal,
            "distance": float(np.mean([info["tip_distance"] for info in data.info])),
            "random": random,
            **natural_posterior(belief, truth(episode), config.mc_samples,
                                _seed(config, index, episode, 3)),
            "svi_loss": loss,
        })
    return {"pole_length": pole_length, "episodes": rows}


# --------------------------------------------------------------------------------------------
# Outputs


def write_outputs(result: dict, out: Path) -> tuple[Path, Path]:
    """Write ``toy.json`` and ``toy.png`` under ``out`` (created)."""
    import json

    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "toy.json"
    json_path.write_text(json.dumps(result, indent=1) + "\n")
    png_path = plot_toy(result, out / "toy.png")
    return json_path, png_path


_COLORS = {"eta_a": "tab:blue", "eta_l": "tab:orange", "eta_x": "tab:green"}
_LABELS = {"eta_a": r"$\eta_a$ action scale", "eta_l": r"$\eta_l$ pole length (m)",
           "eta_x": r"$\eta_x$ goal x (m)"}


def plot_toy(result: dict, path: Path) -> Path:
    """Figure 2's layout: a column per task; top, distance to the goal per episode; bottom,
    posterior mean +- one std (solid, band) and the true value (dashed), episode 0 the prior."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = result["tasks"]
    move = result["config"].get("move_episode", 0)
    fig, axes = plt.subplots(2, len(tasks), figsize=(5.0 * len(tasks), 6.4), sharex=True,
                             squeeze=False)
    d_max = max(r["distance"] for t in tasks for r in t["episodes"] if r["distance"] is not None)
    for col, task in enumerate(tasks):
        rows = task["episodes"]
        top, bottom = axes[0, col], axes[1, col]
        eps = [r["episode"] for r in rows if r["distance"] is not None]
        dist_ = [r["distance"] for r in rows if r["distance"] is not None]
        top.plot(eps, dist_, "o-", color="k")
        for e, d in zip(eps, dist_):
            top.annotate(f"{d:.2f}", (e, d), textcoords="offset points", xytext=(0, 6),
                         ha="center", fontsize=8)
        top.set_ylim(0, 1.1 * d_max)
        top.set_title(f"pole length {task['pole_length']} m")
        top.set_ylabel("mean tip-to-goal distance (m)" if col == 0 else "")
        top.annotate("random", (eps[0], dist_[0]), textcoords="offset points", xytext=(8, -4),
                     fontsize=8)
        episodes = [r["episode"] for r in rows]
        for name in FACTORS:
            mean = np.array([r[name]["mean"] for r in rows])
            std = np.array([r[name]["std"] for r in rows])
            true = np.array([r[name]["true"] for r in rows])
            c = _COLORS[name]
            bottom.plot(episodes, mean, "o-", color=c, label=_LABELS[name], ms=4)
            bottom.fill_between(episodes, mean - std, mean + std, color=c, alpha=0.25, lw=0)
            bottom.plot(episodes, true, "--", color=c, lw=1.2)
        bottom.set_xlabel("episode (0: prior)")
        bottom.set_ylabel("posterior mean $\\pm$ std" if col == 0 else "")
        moved = 0 < move <= max(episodes)
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
            if moved:
                ax.axvline(move - 0.5, color="grey", lw=0.8, ls=":")
        if moved:
            top.text(move - 0.45, 1.02 * d_max, "goal moves", fontsize=8, color="grey")
        bottom.set_xticks(episodes)
    axes[1, 0].legend(fontsize=8, loc="lower right")
    fig.suptitle("Didactic example: inferring the hidden parameters (dashed: true values)",
                 fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
