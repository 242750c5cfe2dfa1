"""Multi-task MuJoCo Ant environments: direction-conditioned and crippled-leg variants.

These are the Ant tasks used to evaluate Generalized Hidden Parameter MDPs (GHP-MDPs) in

    Christian F. Perez, Felipe Petroski Such, Theofanis Karaletsos,
    "Generalized Hidden Parameter MDPs: Transferable Model-based RL in a Handful of Trials",
    AAAI 2020.

A task is described by *factors of variation*:

* :class:`DirectionAntEnv` -- the **reward** varies: the ant is paid for the velocity of its torso
  along a goal direction (one of the 8 compass :data:`DIRECTIONS`, or any angle).
* :class:`CrippledLegDirectionAntEnv` -- the **dynamics** vary as well: one of the four legs
  (:data:`LEG_NAMES`) is crippled, i.e. its two motors deliver no torque.

Both are Gymnasium's MuJoCo ``Ant-v5`` with a 27-dim observation
(``qpos[2:]`` (13) followed by ``qvel`` (14); contact forces are excluded) and no contact cost.
Tasks are switched through ``reset(options={...})`` or :meth:`DirectionAntEnv.set_task`, and
the current task is reported by :attr:`DirectionAntEnv.task`. :func:`ant_termination` is the
batched torch counterpart of the environments' termination rule, for use on model predictions.
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np
import torch
from gymnasium import utils
from gymnasium.envs.mujoco.ant_v5 import AntEnv

__all__ = [
    "DIRECTIONS",
    "HEALTHY_Z_RANGE",
    "LEG_ACTUATORS",
    "LEG_NAMES",
    "OBS_DIM",
    "CrippledLegDirectionAntEnv",
    "DirectionAntEnv",
    "ant_termination",
]

#: Goal directions, name -> angle in radians, counter-clockwise from east (+x) = 0, north (+y)
#: = pi/2. The dict order is the canonical task order.
DIRECTIONS: dict[str, float] = {
    "E": 0.0,
    "NE": math.pi / 4,
    "N": math.pi / 2,
    "NW": 3 * math.pi / 4,
    "W": math.pi,
    "SW": 5 * math.pi / 4,
    "S": 3 * math.pi / 2,
    "SE": 7 * math.pi / 4,
}

#: Leg ``i`` is the body called ``LEG_NAMES[i]`` in Gymnasium's ``ant.xml``.
LEG_NAMES: tuple[str, ...] = ("front_left_leg", "front_right_leg", "back_leg", "right_back_leg")

#: Action indices ``(hip, ankle)`` of each leg. ``ant.xml`` leaves its motors unnamed, so the
#: mapping is defined through the joints they drive: leg ``i`` has joints ``hip_{i+1}`` and
#: ``ankle_{i+1}``, and the XML lists the motors in the order hip_4, ankle_4, hip_1, ankle_1,
#: hip_2, ankle_2, hip_3, ankle_3 -- hence leg 3 owns action indices 0 and 1.
LEG_ACTUATORS: tuple[tuple[int, int], ...] = ((2, 3), (4, 5), (6, 7), (0, 1))

#: Torso heights (``qpos[2]``) for which the ant counts as healthy (Ant-v5's default).
HEALTHY_Z_RANGE: tuple[float, float] = (0.2, 1.0)

#: Observation size: ``qpos[2:]`` (13) + ``qvel`` (14).
OBS_DIM: int = 27

_TWO_PI = 2.0 * math.pi


def canonical_direction(direction: str | float) -> tuple[str | float, float]:
    """Validate ``direction`` and return ``(canonical value, angle in radians)``.

    A float equal (mod 2 pi) to a named direction is canonicalised to the name, so that the same
    task always has the same :attr:`DirectionAntEnv.task`.
    """
    if isinstance(direction, str):
        if direction not in DIRECTIONS:
            raise ValueError(
                f"Unknown direction {direction!r}; valid choices are {', '.join(DIRECTIONS)} "
                "or an angle in radians."
            )
        return direction, DIRECTIONS[direction]
    # bool is an int subclass; True as an angle is almost surely a bug.
    if isinstance(direction, bool) or not isinstance(direction, (int, float, np.number)):
        raise ValueError(
            f"direction must be one of {', '.join(DIRECTIONS)} or an angle in radians, "
            f"got {direction!r}."
        )
    angle = float(direction)
    if not math.isfinite(angle):
        raise ValueError(f"direction angle must be finite, got {angle!r}.")
    for name, named_angle in DIRECTIONS.items():
        diff = (angle - named_angle) % _TWO_PI
        if min(diff, _TWO_PI - diff) < 1e-9:
            return name, named_angle
    return angle, angle


def _actuator_joint_names(model: mujoco.MjModel) -> list[str | None]:
    """Names of the joints driven by each actuator, in action order."""
    return [
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, int(model.actuator_trnid[i, 0]))
        for i in range(model.nu)
    ]


def _check_leg_actuators(model: mujoco.MjModel) -> None:
    """Raise if :data:`LEG_ACTUATORS` does not match the loaded model.

    Guards against a custom ``xml_file`` whose motor order differs from Gymnasium's ``ant.xml``,
    which would otherwise silently cripple the wrong leg.
    """
    joints = _actuator_joint_names(model)
    for leg, (hip, ankle) in enumerate(LEG_ACTUATORS):
        expected = (f"hip_{leg + 1}", f"ankle_{leg + 1}")
        found = (joints[hip] if hip < len(joints) else None,
                 joints[ankle] if ankle < len(joints) else None)
        if found != expected:
            raise ValueError(
                f"Leg {leg} ({LEG_NAMES[leg]}) expects actuators {LEG_ACTUATORS[leg]} to drive "
                f"joints {expected}, but the model has {found}."
            )


class DirectionAntEnv(AntEnv):
    """Ant-v5 rewarded for running along a goal direction.

    Reward per step::

        r = v . (cos g, sin g) + healthy_reward - 0.5 * |a|^2

    where ``v`` is the torso's xy velocity, computed by finite differences of the torso body's
    ``xpos`` over one environment step exactly as Ant-v5 computes ``x_velocity``,
    ``healthy_reward`` is 1 while healthy (Ant-v5's rule), and ``a`` is the commanded action
    clipped to the action space. Episodes terminate when unhealthy: torso height outside
    :data:`HEALTHY_Z_RANGE` or a non-finite state.

    :param direction: goal direction, a key of :data:`DIRECTIONS` or an angle in radians
        (counter-clockwise from +x).
    :param kwargs: forwarded to :class:`gymnasium.envs.mujoco.ant_v5.AntEnv` (e.g.
        ``render_mode``). ``include_cfrc_ext_in_observation`` and ``contact_cost_weight`` are
        fixed (to ``False`` and ``0``) and may not be passed.
    :raises ValueError: if ``direction`` is not a valid direction.
    """

    #: Names of the task factors accepted by :meth:`set_task` / ``reset(options=...)``.
    TASK_FACTORS: tuple[str, ...] = ("direction",)

    def __init__(self, direction: str | float = "E", **kwargs: Any) -> None:
        # Validate before the (comparatively slow) model load.
        self._direction, self._goal_angle = canonical_direction(direction)
        kwargs.setdefault("healthy_z_range", HEALTHY_Z_RANGE)
        super().__init__(
            include_cfrc_ext_in_observation=False,
            contact_cost_weight=0.0,
            **kwargs,
        )
        # AntEnv registered its own positional args for pickling/copying; re-register ours so
        # that a copy is rebuilt with the same task.
        utils.EzPickle.__init__(self, direction=direction, **kwargs)

    # ------------------------------------------------------------------ task interface
    @property
    def task(self) -> dict[str, Any]:
        """Current task factors in canonical form, e.g. ``{"direction": "NE"}``.

        A direction given as an angle that is not one of :data:`DIRECTIONS` stays a float.
        """
        return {"direction": self._direction}

    @property
    def goal_angle(self) -> float:
        """Goal direction in radians."""
        return self._goal_angle

    def set_task(self, **factors: Any) -> None:
        """Switch task; factors not given keep their current value.

        Takes effect from the next step; :meth:`reset` calls this with its ``options``.

        :param factors: ``direction=`` (a key of :data:`DIRECTIONS` or an angle in radians).
        :raises ValueError: on an unknown factor or an invalid value (nothing is changed then).
        """
        self._validate_factor_names(factors)
        if "direction" in factors:
            self._direction, self._goal_angle = canonical_direction(factors["direction"])

    def _validate_factor_names(self, factors: dict[str, Any]) -> None:
        unknown = sorted(set(factors) - set(self.TASK_FACTORS))
        if unknown:
            raise ValueError(
                f"Unknown task factor(s) {unknown}; valid factors are {list(self.TASK_FACTORS)}."
            )

    def reset(
        self,
        *,
        seed: int | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the simulation, switching task first if ``options`` names task factors.

        :param seed: RNG seed for the initial-state noise.
        :param options: task factors for :meth:`set_task`, e.g. ``{"direction": "NE"}``.
        :return: ``(observation, info)``.
        """
        if options:
            self.set_task(**options)
        return super().reset(seed=seed)

    # ------------------------------------------------------------------ dynamics / reward
    def _transform_action(self, action: np.ndarray) -> np.ndarray:
        """Map the commanded action to the motor controls sent to MuJoCo (identity here).

        Subclasses alter the dynamics by overriding this hook; the control cost is always
        charged on the commanded action.
        """
        return action

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance one environment step (``frame_skip`` MuJoCo steps).

        :param action: 8-dim motor command; values outside ``[-1, 1]`` are clipped.
        :return: ``(observation, reward, terminated, truncated, info)``; ``truncated`` is always
            ``False`` (time limits belong to the ``TimeLimit`` wrapper).
        """
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise ValueError(
                f"Action dimension mismatch. Expected {self.action_space.shape}, "
                f"found {action.shape}"
            )
        # MuJoCo clamps ctrl to ctrlrange anyway (ctrllimited="true"); clipping here makes the
        # charged control cost match what the motors can actually be commanded to do.
        commanded = np.clip(action, self.action_space.low, self.action_space.high)

        xy_position_before = self.data.body(self._main_body).xpos[:2].copy()
        self.do_simulation(self._transform_action(commanded), self.frame_skip)
        xy_position_after = self.data.body(self._main_body).xpos[:2].copy()

        xy_velocity = (xy_position_after - xy_position_before) / self.dt
        x_velocity, y_velocity = float(xy_velocity[0]), float(xy_velocity[1])
        goal_velocity = (
            x_velocity * math.cos(self._goal_angle) + y_velocity * math.sin(self._goal_angle)
        )

        healthy = bool(self.is_healthy)
        healthy_reward = float(healthy) * float(self._healthy_reward)
        ctrl_cost = float(self.control_cost(commanded))
        reward = goal_velocity + healthy_reward - ctrl_cost
        terminated = (not healthy) and self._terminate_when_unhealthy

        observation = self._get_obs()
        info = {
            "x_position": float(self.data.qpos[0]),
            "y_position": float(self.data.qpos[1]),
            "distance_from_origin": float(np.linalg.norm(self.data.qpos[0:2], ord=2)),
            "x_velocity": x_velocity,
            "y_velocity": y_velocity,
            "goal_velocity": goal_velocity,
            "reward_forward": goal_velocity,
            "reward_ctrl": -ctrl_cost,
            "reward_survive": healthy_reward,
            **self._task_info(),
        }

        if self.render_mode == "human":
            self.render()
        return observation, reward, terminated, False, info

    def _task_info(self) -> dict[str, Any]:
        """Task entries added to every ``info`` dict."""
        return {"direction": self._goal_angle}

    def _get_reset_info(self) -> dict[str, Any]:
        return {**super()._get_reset_info(), **self._task_info()}


class CrippledLegDirectionAntEnv(DirectionAntEnv):
    """:class:`DirectionAntEnv` with one crippled leg.

    The two motor commands of leg ``leg`` (see :data:`LEG_NAMES`, :data:`LEG_ACTUATORS`) are
    multiplied by zero before they reach MuJoCo, so that leg is passive. The reward is unchanged:
    the control cost is still charged on the full commanded action, so the reward depends on the
    direction only and the leg affects the dynamics only.

    :param direction: goal direction, a key of :data:`DIRECTIONS` or an angle in radians.
    :param leg: index of the crippled leg, 0-3.
    :param kwargs: forwarded to :class:`DirectionAntEnv`.
    :raises ValueError: if ``direction`` or ``leg`` is invalid, or if the model's motors do not
        match :data:`LEG_ACTUATORS`.
    """

    TASK_FACTORS: tuple[str, ...] = ("leg", "direction")

    def __init__(self, direction: str | float = "E", leg: int = 0, **kwargs: Any) -> None:
        self._leg = self._validate_leg(leg)
        super().__init__(direction=direction, **kwargs)
        _check_leg_actuators(self.model)
        utils.EzPickle.__init__(self, direction=direction, leg=leg, **kwargs)

    @staticmethod
    def _validate_leg(leg: Any) -> int:
        valid = isinstance(leg, (int, np.integer)) and not isinstance(leg, bool)
        if not valid or not 0 <= int(leg) < len(LEG_NAMES):
            choices = ", ".join(f"{i} ({name})" for i, name in enumerate(LEG_NAMES))
            raise ValueError(f"Invalid leg {leg!r}; valid choices are {choices}.")
        return int(leg)

    @property
    def task(self) -> dict[str, Any]:
        """Current task factors, e.g. ``{"leg": 1, "direction": "NE"}``."""
        return {"leg": self._leg, **super().task}

    @property
    def leg(self) -> int:
        """Index of the crippled leg."""
        return self._leg

    def set_task(self, **factors: Any) -> None:
        """Switch task; factors not given keep their current value.

        :param factors: ``leg=`` (0-3) and/or ``direction=``.
        :raises ValueError: on an unknown factor or an invalid value (nothing is changed then).
        """
        self._validate_factor_names(factors)
        # Validate everything before changing anything, so a failed call leaves the task intact.
        leg = self._validate_leg(factors["leg"]) if "leg" in factors else self._leg
        direction = {k: v for k, v in factors.items() if k == "direction"}
        super().set_task(**direction)
        self._leg = leg

    def _transform_action(self, action: np.ndarray) -> np.ndarray:
        ctrl = action.copy()
        ctrl[list(LEG_ACTUATORS[self._leg])] *= 0.0
        return ctrl

    def _task_info(self) -> dict[str, Any]:
        return {**super()._task_info(), "leg": self._leg}


def ant_termination(next_obs: torch.Tensor) -> torch.Tensor:
    """Batched termination rule of the Ant environments, for predicted observations.

    Mirrors Ant-v5's healthy check: a state is terminal when the torso height
    ``next_obs[..., 0]`` (= ``qpos[2]``) lies outside :data:`HEALTHY_Z_RANGE` or any entry is
    non-finite. Vectorised; works on any device and under :func:`torch.inference_mode`.

    :param next_obs: observations of shape ``[..., 27]``.
    :return: bool tensor of shape ``[...]``, ``True`` where terminated.
    :raises ValueError: if the last dimension is not 27.
    """
    if next_obs.shape[-1] != OBS_DIM:
        raise ValueError(
            f"Expected observations of shape [..., {OBS_DIM}], got {tuple(next_obs.shape)}."
        )
    z = next_obs[..., 0]
    min_z, max_z = HEALTHY_Z_RANGE
    # NaN compares False, so a NaN height is already unhealthy; isfinite also catches +-inf
    # elsewhere in the state, as Ant-v5's np.isfinite(state).all() does.
    healthy = torch.isfinite(next_obs).all(dim=-1) & (z >= min_z) & (z <= max_z)
    return ~healthy
