"""Settings of the didactic example (:class:`ToyConfig`).

Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs: Transferable Model-based RL in a
Handful of Trials", AAAI 2020, Section "Didactic example with multiple factors" (Figure 2).
The defaults are the documented run: two tasks (pole lengths 0.5 and 0.7 m), five episodes
each, the first random (200 steps), the goal moving from 0 to 1 m at the start of episode 4.
A bad value raises :class:`~ghp_pyro.config.ConfigError` naming the field, as every settings
dataclass of the package does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ghp_pyro import validation
from ghp_pyro.config import ConfigError

__all__ = ["ToyConfig"]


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
    :raises ~ghp_pyro.config.ConfigError: on a bad value, naming the field.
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
            raise ConfigError(str(e)) from None
        if not self.pole_lengths or min(self.pole_lengths) <= 0:
            raise ConfigError("pole_lengths must be one or more positive lengths")

    def goal_in(self, episode: int) -> float:
        """The true goal during ``episode`` (1-based; 0 is the prior)."""
        moved = self.move_episode > 0 and episode >= self.move_episode
        return self.moved_goal_x if moved else self.goal_x
