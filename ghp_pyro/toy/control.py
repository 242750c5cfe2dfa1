"""Running the didactic example: episodes, control by CEM, and :func:`run_toy`.

Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs: Transferable Model-based RL in a
Handful of Trials", AAAI 2020, Section "Didactic example with multiple factors" (Figure 2).
Each task (a pole length) runs its own sequence of episodes; the hidden parameters are
inferred after each by :func:`~ghp_pyro.toy.inference.infer_episode`, and the cart is
controlled by random search (CEM) on the latent-conditioned known model.

Episodes and the random-walk prior
    Episode 1 acts uniformly at random for ``random_steps`` (200) steps; inference follows
    every episode, on that episode's data only; episodes 2+ are planned. So that a changed
    parameter can be followed without forgetting the others, the posterior after episode
    ``k`` becomes the prior of episode ``k + 1`` widened by a diffusion ``d`` per latent (a
    Gaussian random walk of the latents between episodes): ``N(loc_k, sqrt(scale_k^2 + d^2))``
    (default ``d = 0.1`` in latent units). At the start of episode ``move_episode`` (4) the goal
    moves from ``goal_x`` (0 m) to ``moved_goal_x`` (1 m); that episode is planned with the
    old belief, and inference after it must move ``z_x`` only.

Control
    :class:`~ghp_pyro.planning.CEMPlanner` on a :class:`~ghp_pyro.planning.FunctionModel` of
    the known dynamics and squared reward conditioned on each particle's latent ``z`` (both
    functions get the whole 3-vector); every planning step draws ``planner.num_latent_samples``
    fresh guide samples, so each candidate is scored under posterior samples.

Distance
    An episode's ``distance`` is the mean over its steps of the tip-to-goal distance of the
    next observation, with the goal in force during that episode.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pyro
import torch

from ghp_pyro.config import ConfigError
from ghp_pyro.envs.cartpole import (
    CartPoleSwingUpEnv,
    cartpole_dynamics,
    cartpole_reward,
)
from ghp_pyro.episodes import Episode, play
from ghp_pyro.planning import CEMConfig, CEMPlanner, FunctionModel
from ghp_pyro.toy.config import ToyConfig
from ghp_pyro.toy.inference import Belief, infer_episode, natural_posterior, to_eta
from ghp_pyro.toy.plot import write_outputs

__all__ = ["run_toy"]

Tensor = torch.Tensor


def _planner(config: ToyConfig, generator: torch.Generator) -> CEMPlanner:
    """CEM on the known dynamics and squared reward, both conditioned on the latents ``z``."""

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
    """The seed of one draw: from the run seed, task, episode and purpose, never history."""
    return (config.seed * 1_000_003 + task * 10_007 + episode * 101 + purpose) % (2**31)


def run_toy(
    config: ToyConfig | None = None,
    progress: bool = False,
    out: str | Path | None = None,
    **overrides: object,
) -> dict:
    """Run the didactic example on both tasks; optionally write ``toy.json`` and ``toy.png``.

    :param config: settings (default :class:`~ghp_pyro.toy.config.ToyConfig`); ``overrides``
        replace its fields, e.g. ``run_toy(episodes=4, steps=60)``.
    :param progress: show a tqdm bar (environment steps) on stderr.
    :param out: directory for ``toy.json`` and ``toy.png`` (``None``: write nothing).
    :returns: the content of ``toy.json``: ``{"config", "parameterization", "wall_s",
        "tasks": [{"pole_length", "episodes": [{"episode", "goal_x", "distance",
        "random", "eta_a": {"mean", "std", "true", ...}, "eta_l", "eta_x",
        "svi_loss"}, ...]}]}``; episode 0 is the prior (``distance`` ``None``).
    :raises ~ghp_pyro.config.ConfigError: on an unknown or bad setting, an ``out`` that cannot
        be a directory (checked before the computation), or a diverged SVI.
    """
    config = config if config is not None else ToyConfig()
    if overrides:
        fields = asdict(config)
        unknown = sorted(set(overrides) - set(fields))
        if unknown:
            raise ConfigError(f"unknown toy settings: {', '.join(unknown)}")
        fields.update(overrides)
        config = ToyConfig(**fields)  # type: ignore[arg-type]
    if out is not None:
        _check_out(Path(out))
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


def _check_out(out: Path) -> None:
    """``out`` must be a directory or able to become one: the first of it and its parents
    that exists is a directory, not a file."""
    for p in (out, *out.parents):
        if p.exists():
            if not p.is_dir():
                raise ConfigError(f"out {out}: {p} is a file, not a directory")
            return


def _run_task(config: ToyConfig, index: int, pole_length: float, bar) -> dict:
    """The episodes of one task (pole length): ``{"pole_length", "episodes": [rows]}``."""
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
