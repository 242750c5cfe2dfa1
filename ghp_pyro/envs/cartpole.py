"""CartPole swing-up with hidden parameters, the didactic family of the GHP-MDP paper.

Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs: Transferable Model-based RL in a
Handful of Trials", AAAI 2020, Section "Didactic example". The hidden parameters are
``eta = (eta_a, eta_l, eta_x)``: the action scale, the full pole length and the goal x of the
pole tip.

The equations of motion (PILCO's, with theta measured from upright) are written once, against
an array namespace, so that the Gymnasium env (numpy, float64) and the planner / didactic
example (torch, batched and differentiable) share a single definition.

Observation: ``[x, x_dot, cos(theta), sin(theta), theta_dot]``; theta = 0 is upright, pi hanging.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import torch

# Physical constants (PILCO and its gym ports).
CART_MASS = 0.5
POLE_MASS = 0.5
FRICTION = 0.1
GRAVITY = 9.82
FORCE_SCALE = 10.0
X_LIMIT = 2.4
DT = 0.05
SUBSTEPS = 5  # RK4 substeps of 0.01 s per control step: Euler gains energy and swings itself up
REWARD_WIDTH = 0.25
REWARD_MODES = ("exp", "squared")

OBS_DIM = 5
ACT_DIM = 1


def _derivatives(xp, x_dot, theta, theta_dot, force, length, friction):
    """Accelerations (x_ddot, theta_ddot); ``xp`` is ``numpy`` or ``torch``."""
    m, big_m, g = POLE_MASS, CART_MASS, GRAVITY
    sin, cos = xp.sin(theta), xp.cos(theta)
    denom = 4.0 * (big_m + m) - 3.0 * m * cos**2
    x_ddot = (
        2.0 * m * length * theta_dot**2 * sin
        - 3.0 * m * g * sin * cos
        + 4.0 * force
        - 4.0 * friction * x_dot
    ) / denom
    theta_ddot = (
        -3.0 * m * length * theta_dot**2 * sin * cos
        + 6.0 * (big_m + m) * g * sin
        - 6.0 * (force - friction * x_dot) * cos
    ) / (length * denom)
    return x_ddot, theta_ddot


def _rk4_step(xp, state, force, length, friction, dt=DT, substeps=SUBSTEPS):
    """Integrate ``state = (x, x_dot, theta, theta_dot)`` over one control step with RK4."""
    h = dt / substeps

    def f(s):
        x_dd, th_dd = _derivatives(xp, s[1], s[2], s[3], force, length, friction)
        return (s[1], x_dd, s[3], th_dd)

    for _ in range(substeps):
        k1 = f(state)
        k2 = f(tuple(s + 0.5 * h * k for s, k in zip(state, k1)))
        k3 = f(tuple(s + 0.5 * h * k for s, k in zip(state, k2)))
        k4 = f(tuple(s + h * k for s, k in zip(state, k3)))
        state = tuple(
            s + h / 6.0 * (a + 2.0 * b + 2.0 * c + d)
            for s, a, b, c, d in zip(state, k1, k2, k3, k4)
        )
    return state


def squared_tip_distance(xp, x, cos_theta, sin_theta, length, goal_x):
    """Squared distance from the pole tip ``(x + l sin, l cos)`` to the goal ``(goal_x, l)``."""
    return (x + length * sin_theta - goal_x) ** 2 + (length * cos_theta - length) ** 2


def _reward_from_sq_distance(xp, sq_dist, mode):
    if mode == "exp":
        return xp.exp(-sq_dist / (2.0 * REWARD_WIDTH**2))
    if mode == "squared":
        return -sq_dist
    raise ValueError(f"unknown reward mode {mode!r}; valid: {', '.join(REWARD_MODES)}")


def energy(x_dot: float, theta: float, theta_dot: float, length: float) -> float:
    """Total mechanical energy (J) of cart and uniform pole; potential zero at the pivot."""
    half = 0.5 * length
    v_com_x = x_dot + half * math.cos(theta) * theta_dot
    v_com_y = -half * math.sin(theta) * theta_dot
    inertia = POLE_MASS * length**2 / 12.0
    kinetic = (
        0.5 * CART_MASS * x_dot**2
        + 0.5 * POLE_MASS * (v_com_x**2 + v_com_y**2)
        + 0.5 * inertia * theta_dot**2
    )
    return kinetic + POLE_MASS * GRAVITY * half * math.cos(theta)


# --------------------------------------------------------------------------------------------
# Batched torch functions on the observation space (planner, oracle, didactic example).
# eta: [..., 3] = (action_scale, pole_length, goal_x), broadcastable against obs[..., :1].


def cartpole_dynamics(
    obs: torch.Tensor, action: torch.Tensor, eta: torch.Tensor, friction: float = FRICTION
) -> torch.Tensor:
    """Next observation for a batch: ``(obs [..., 5], action [..., 1], eta [..., 3]) -> [..., 5]``.

    Differentiable in ``eta``; matches :meth:`CartPoleSwingUpEnv.step`.
    """
    if obs.device.type == "cpu" and not _needs_grad(obs, action, eta):
        # Planning batches are small and RK4 is ~600 elementwise ops: numpy's per-op cost is
        # several times lower than torch's, so the same equations run there.
        return _dynamics_numpy(obs, action, eta, friction)
    x, x_dot, cos_t, sin_t, theta_dot = obs.unbind(-1)
    action_scale, length = eta[..., 0], eta[..., 1]
    force = FORCE_SCALE * action_scale * action[..., 0].clamp(-1.0, 1.0)
    theta = torch.atan2(sin_t, cos_t)
    x, x_dot, theta, theta_dot = _rk4_step(
        torch, (x, x_dot, theta, theta_dot), force, length, friction
    )
    return torch.stack((x, x_dot, torch.cos(theta), torch.sin(theta), theta_dot), dim=-1)


def _needs_grad(*tensors: torch.Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def _dynamics_numpy(obs, action, eta, friction: float) -> torch.Tensor:
    o = obs.detach().numpy().astype(np.float64)
    e = torch.as_tensor(eta).detach().numpy().astype(np.float64)
    a = np.clip(action.detach().numpy()[..., 0].astype(np.float64), -1.0, 1.0)
    force = FORCE_SCALE * e[..., 0] * a
    theta = np.arctan2(o[..., 3], o[..., 2])
    x, x_dot, theta, theta_dot = _rk4_step(
        np, (o[..., 0], o[..., 1], theta, o[..., 4]), force, e[..., 1], friction
    )
    out = np.stack((x, x_dot, np.cos(theta), np.sin(theta), theta_dot), axis=-1)
    return torch.from_numpy(out.astype(np.float32))


def cartpole_reward(
    obs: torch.Tensor,
    action: torch.Tensor,
    next_obs: torch.Tensor,
    eta: torch.Tensor,
    mode: str = "exp",
) -> torch.Tensor:
    """Reward of a batch of transitions, from the tip position in ``next_obs``: ``[...]``."""
    sq = squared_tip_distance(
        torch, next_obs[..., 0], next_obs[..., 2], next_obs[..., 3], eta[..., 1], eta[..., 2]
    )
    return _reward_from_sq_distance(torch, sq, mode)


def cartpole_termination(next_obs: torch.Tensor) -> torch.Tensor:
    """Track-limit termination of predicted observations: ``[..., 5] -> bool [...]``."""
    return (next_obs[..., 0].abs() > X_LIMIT) | ~torch.isfinite(next_obs).all(-1)


def tip_distance(obs: np.ndarray | torch.Tensor, pole_length: float, goal_x: float):
    """Tip-to-goal distance of observations (numpy or torch), in metres."""
    xp = torch if isinstance(obs, torch.Tensor) else np
    sq = squared_tip_distance(xp, obs[..., 0], obs[..., 2], obs[..., 3], pole_length, goal_x)
    return sq**0.5


class CartPoleSwingUpEnv(gym.Env):
    """Swing-up cartpole whose action scale, pole length and goal are the task's hidden parameters.

    :param pole_length: full pole length ``eta_l`` (m).
    :param action_scale: multiplier ``eta_a`` of the 10 N force.
    :param goal_x: x of the goal for the pole tip ``eta_x`` (m); the goal's height is the length.
    :param reward_mode: ``"exp"`` (default, ``exp(-d^2 / (2 * 0.25^2))``, non-negative) or
        ``"squared"`` (the paper's ``-d^2``).
    :param track_limit: terminate when ``|x| > 2.4``; switch off for the didactic example.
    :param friction: cart friction coefficient (0 for energy-conservation checks).
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        pole_length: float = 0.5,
        action_scale: float = 1.0,
        goal_x: float = 0.0,
        reward_mode: str = "exp",
        track_limit: bool = True,
        friction: float = FRICTION,
        reset_noise: float = 0.05,
    ) -> None:
        if reward_mode not in REWARD_MODES:
            raise ValueError(
                f"unknown reward mode {reward_mode!r}; valid: {', '.join(REWARD_MODES)}"
            )
        self.reward_mode = reward_mode
        self.track_limit = track_limit
        self.friction = friction
        self.reset_noise = reset_noise
        self.set_task(pole_length=pole_length, action_scale=action_scale, goal_x=goal_x)
        high = np.full(OBS_DIM, np.inf, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACT_DIM,), dtype=np.float32)
        self._state = np.zeros(4)

    # Task ---------------------------------------------------------------------------------
    def set_task(self, **factors: Any) -> None:
        """Switch the hidden parameters (``pole_length``, ``action_scale``, ``goal_x``)."""
        valid = ("pole_length", "action_scale", "goal_x")
        for name, value in factors.items():
            if name not in valid:
                raise ValueError(f"unknown cartpole factor {name!r}; valid: {', '.join(valid)}")
            setattr(self, name, float(value))
        if self.pole_length <= 0 or self.action_scale <= 0:
            raise ValueError("pole_length and action_scale must be positive")

    @property
    def task(self) -> dict[str, float]:
        return {
            "pole_length": self.pole_length,
            "action_scale": self.action_scale,
            "goal_x": self.goal_x,
        }

    @property
    def eta(self) -> np.ndarray:
        """Hidden parameters in the order of the torch functions: (eta_a, eta_l, eta_x)."""
        return np.array([self.action_scale, self.pole_length, self.goal_x])

    # Gymnasium API ------------------------------------------------------------------------
    def _obs(self) -> np.ndarray:
        x, x_dot, theta, theta_dot = self._state
        return np.array(
            [x, x_dot, math.cos(theta), math.sin(theta), theta_dot], dtype=np.float32
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options:
            self.set_task(**options)
        noise = self.np_random.normal(0.0, self.reset_noise, size=4)
        self._state = np.array([0.0, 0.0, math.pi, 0.0]) + noise
        return self._obs(), {"task": self.task}

    def step(self, action):
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        force = FORCE_SCALE * self.action_scale * a
        self._state = np.array(
            _rk4_step(np, tuple(self._state), force, self.pole_length, self.friction)
        )
        obs = self._obs()
        # Reward from the float32 observation, so it is what a model of (s, a, s') can see.
        sq = squared_tip_distance(np, *obs[[0, 2, 3]].astype(np.float64), self.pole_length,
                                  self.goal_x)
        reward = float(_reward_from_sq_distance(np, sq, self.reward_mode))
        terminated = bool(self.track_limit and abs(self._state[0]) > X_LIMIT)
        info = {"tip_distance": math.sqrt(sq), "task": self.task}
        return obs, reward, terminated, False, info
