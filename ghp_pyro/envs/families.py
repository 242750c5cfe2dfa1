"""Task families of a GHP-MDP: factors of variation, their values, the parts they affect, splits.

A *task* is one assignment of a value to every factor, written canonically as
``factor=value,factor=value`` (e.g. ``leg=1,direction=NE``). A family defines the standard
splits of the paper (Perez, Such, Karaletsos, AAAI 2020, Section 5):

- ``train``: the training tasks, covering every standard value of every factor at least once;
- ``weak``: unseen combinations of seen values (weak generalization);
- ``holdout``: tasks with a held-out value (strong generalization);
- ``wide``: a larger training set from the same factor ranges, disjoint from ``weak`` and
  ``holdout`` (for the PEARL-N baseline);
- ``validation``: for settings chosen by looking at returns, never tested on: unseen
  combinations of seen values that are neither ``train`` nor ``weak`` (as many as ``weak``
  has, where there are), and tasks with a value of a held-out factor that is neither seen
  nor held out (one of its ``wide_extra`` values; as many as ``holdout`` has, at least 3).
  It is drawn after the other splits, so adding it changed none of their draws; ``wide``
  overlaps it.

Splits are drawn from a *split seed*, separate from the run seed, so every run of a family
sees the same tasks unless asked otherwise.
"""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import torch

from ghp_pyro.envs.ant import DIRECTIONS, LEG_NAMES, ant_termination
from ghp_pyro.envs.cartpole import cartpole_dynamics, cartpole_reward, cartpole_termination

PARTS = ("dynamics", "agent", "reward")
SPLITS = ("train", "weak", "holdout", "wide", "validation")
#: The family every command uses when none is named.
DEFAULT_ENV = "cartpole-swingup"

#: A family's true model of one task: batched torch ``dynamics(obs, act, z)`` and
#: ``reward(obs, act, next_obs, z)`` (``z`` ignored), as the oracle plans with them.
KnownModel = tuple[Callable[..., torch.Tensor], Callable[..., torch.Tensor]]


class TaskError(ValueError):
    """Bad family, task string or factor value; its message is one line naming valid choices."""


@dataclass(frozen=True)
class Factor:
    """One factor of variation.

    :param name: the factor's name, also the env's constructor keyword.
    :param values: the standard values, in a fixed order (indices into it name values).
    :param affects: which parts of the MDP the factor changes (``dynamics``, ``agent``,
        ``reward``). Agent factors (e.g. action scale) act through the dynamics.
    :param holdout: values never trained on (strong generalization).
    :param wide_extra: further values used only by the ``wide`` task set.
    :param env_value: maps a value to what the env's keyword takes (identity by default).
    """

    name: str
    values: tuple
    affects: tuple[str, ...]
    holdout: tuple = ()
    wide_extra: tuple = ()
    env_value: Callable[[Any], Any] | None = None

    @property
    def all_values(self) -> tuple:
        return self.values + self.wide_extra

    @property
    def seen_values(self) -> tuple:
        return tuple(v for v in self.values if v not in self.holdout)

    def parse(self, text: str) -> Any:
        for v in self.all_values:
            if text == str(v) or (isinstance(v, float) and _same_float(text, v)):
                return v
        raise TaskError(
            f"unknown value {text!r} for factor {self.name!r}; valid: "
            + ", ".join(str(v) for v in self.all_values)
        )

    def index(self, value: Any) -> int:
        return self.all_values.index(value)


def _same_float(text: str, value: float) -> bool:
    try:
        return math.isclose(float(text), value)
    except ValueError:
        return False


@dataclass(frozen=True, order=True)
class Task:
    """A task: the value of every factor of its family, in the family's factor order."""

    items: tuple[tuple[str, Any], ...]

    def __str__(self) -> str:
        return ",".join(f"{k}={v}" for k, v in self.items)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.items)

    def __getitem__(self, name: str) -> Any:
        return self.as_dict()[name]


@dataclass(frozen=True)
class TaskFamily:
    """A family of related MDPs sharing state and action spaces.

    Its env is a registered id whose keywords are the factors (``gym_id``; ``set_task``
    retasks it), or a function ``task -> gymnasium.Env`` wrapping an unchanged env
    (``make_task_env``; ``retask`` retasks it).

    :param name: the short name used on the command line.
    :param gym_id: the registered Gymnasium id, or ``None`` with ``make_task_env``.
    :param factors: the factors of variation, in canonical order.
    :param termination: batched torch termination of predicted observations, or ``None``.
    :param env_kwargs: fixed keywords for the env (not factors).
    :param num_train: size of the ``train`` split.
    :param num_weak: size of the ``weak`` split.
    :param num_holdout: size of the ``holdout`` split (``None``: every combination).
    :param true_model: ``(tasks, env) -> KnownModel`` where the family's dynamics and reward are
        known in closed form (the oracle plans with them), else ``None``: each task's, as
        functions ``(obs, act, z, tasks)`` and ``(obs, act, next_obs, z, tasks)`` on rows whose
        leading dimension is the tasks ``tasks`` (indices into the list) name, so that all of
        them plan in lockstep (:class:`~ghp_pyro.planning.FunctionModel` with ``num_tasks``).
    :param preset_overrides: per preset name (``smoke``, ``cpu``, ``paper``), the values this
        family sets over the preset's shared base (nested mappings of
        :class:`ghp_pyro.config.Config` sections), so that a family's settings live with it.
    :param make_task_env: ``task -> gymnasium.Env`` (instead of ``gym_id``).
    :param retask: ``(env, task) -> None``: ``make_task_env``'s env changed to ``task``.
    :param source: a user file's family's ``/abs/path.py[:NAME]`` (set by the loader).
    """

    name: str
    gym_id: str
    factors: tuple[Factor, ...]
    termination: Callable[[torch.Tensor], torch.Tensor] | None
    env_kwargs: dict = field(default_factory=dict)
    num_train: int = 10
    num_weak: int = 5
    num_holdout: int | None = None
    max_episode_steps: int = 1000
    true_model: Callable[[list[Task], gym.Env], KnownModel] | None = None
    preset_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    make_task_env: Callable[[Task], gym.Env] | None = None
    retask: Callable[[gym.Env, Task], None] | None = None
    source: str | None = None

    key = property(lambda self: self.source or self.name, doc="A run config's ``env``.")

    # Tasks --------------------------------------------------------------------------------
    def factor(self, name: str) -> Factor:
        for f in self.factors:
            if f.name == name:
                return f
        raise TaskError(
            f"unknown factor {name!r} for {self.name}; valid: "
            + ", ".join(f.name for f in self.factors)
        )

    def task(self, **values: Any) -> Task:
        """Build a task from factor values (every factor must be given)."""
        missing = [f.name for f in self.factors if f.name not in values]
        if missing:
            raise TaskError(f"task for {self.name} misses factor(s): {', '.join(missing)}")
        for name in values:
            self.factor(name)
        items = []
        for f in self.factors:
            v = values[f.name]
            if v not in f.all_values:
                f.parse(str(v))  # raises with the valid choices
                v = f.parse(str(v))
            items.append((f.name, v))
        return Task(tuple(items))

    def parse_task(self, text: str) -> Task:
        """Parse the canonical ``factor=value,...`` form."""
        values: dict[str, Any] = {}
        for part in filter(None, (p.strip() for p in text.split(","))):
            if "=" not in part:
                raise TaskError(
                    f"bad task {text!r}: expected factor=value pairs such as "
                    f"{self.example_task()}"
                )
            key, raw = (s.strip() for s in part.split("=", 1))
            if key in values:
                raise TaskError(f"bad task {text!r}: {key} is given twice")
            values[key] = self.factor(key).parse(raw)
        return self.task(**values)

    def example_task(self) -> str:
        return str(self.splits()["train"][0])

    def indices(self, task: Task) -> tuple[int, ...]:
        """Index of each factor's value in ``factor.all_values`` (the structures' plate index)."""
        return tuple(f.index(task[f.name]) for f in self.factors)

    def factors_affecting(self, part: str) -> tuple[Factor, ...]:
        """Factors acting on ``part``; agent factors act through the dynamics."""
        parts = {"dynamics": ("dynamics", "agent"), "reward": ("reward",)}[part]
        return tuple(f for f in self.factors if set(f.affects) & set(parts))

    # Splits -------------------------------------------------------------------------------
    def splits(self, split_seed: int = 0) -> dict[str, list[Task]]:
        """The standard splits, reproducible from ``split_seed``."""
        rng = random.Random(f"{self.name}:{split_seed}")
        seen = [f.seen_values for f in self.factors]
        combos = [self._combo(vals) for vals in itertools.product(*seen)]
        train = self._covering(combos, seen, rng)
        rest = [t for t in combos if t not in train]
        weak = sorted(rng.sample(rest, min(self.num_weak, len(rest))))
        holdout = [
            self._combo(vals)
            for vals in itertools.product(*[f.holdout or f.seen_values for f in self.factors])
            if any(v in f.holdout for v, f in zip(vals, self.factors))
        ]
        if self.num_holdout is not None and len(holdout) > self.num_holdout:
            holdout = sorted(rng.sample(holdout, self.num_holdout))
        held = {f.name: set(f.holdout) for f in self.factors}
        wide = [
            self._combo(vals)
            for vals in itertools.product(*[f.seen_values + f.wide_extra for f in self.factors])
        ]
        wide = [
            t for t in wide
            if t not in weak and not any(t[k] in held[k] for k in held)
        ]
        # drawn last, from the same stream: the splits above are the draws they always were
        unseen = [t for t in rest if t not in weak]
        validation = sorted(rng.sample(unseen, min(self.num_weak, len(unseen))))
        novel_values = [f.wide_extra if f.holdout and f.wide_extra else f.seen_values
                        for f in self.factors]
        novel = [self._combo(vals) for vals in itertools.product(*novel_values)
                 ] if any(f.holdout and f.wide_extra for f in self.factors) else []
        if len(novel) > max(len(holdout), 3):
            novel = sorted(rng.sample(novel, max(len(holdout), 3)))
        return {"train": train, "weak": weak, "holdout": holdout, "wide": wide,
                "validation": validation + novel}

    def split(self, name: str, split_seed: int = 0) -> list[Task]:
        splits = self.splits(split_seed)
        if name not in splits:
            raise TaskError(f"unknown split {name!r}; valid: {', '.join(SPLITS)}")
        return splits[name]

    def resolve_tasks(self, spec: str, split_seed: int = 0) -> list[Task]:
        """A split name, or one task in canonical form."""
        if spec in SPLITS and (tasks := self.split(spec, split_seed)):
            return tasks
        if spec in SPLITS or "=" not in spec:  # an empty split, or no task: a mistyped split?
            held = [s for s in SPLITS if self.split(s, split_seed)]
            problem = (f"{self.name} has no {spec} tasks" if spec in SPLITS
                       else f"unknown split or task {spec!r}")
            raise TaskError(f"{problem}; valid: {', '.join(held)} or one task as "
                            f"factor=value,... such as {self.example_task()}")
        return [self.parse_task(spec)]

    def canonical_spec(self, spec: str) -> str:
        """A split name as it is, one task in canonical form: the same task written with spaces
        or its factors in another order gets one name (e.g. its ``adapt/`` directory)."""
        return spec if spec in SPLITS else str(self.parse_task(spec))

    def _combo(self, vals: Sequence[Any]) -> Task:
        return Task(tuple((f.name, v) for f, v in zip(self.factors, vals)))

    def _covering(self, combos: list[Task], seen: list[tuple], rng: random.Random) -> list[Task]:
        """``num_train`` combinations that cover every seen value of every factor."""
        width = max(len(v) for v in seen)
        shuffled = [rng.sample(list(v), len(v)) for v in seen]
        # A Latin-style diagonal: task i takes the i-th value of each shuffled factor.
        chosen: list[Task] = []
        for i in range(width):
            t = self._combo([vals[i % len(vals)] for vals in shuffled])
            if t not in chosen:
                chosen.append(t)
        rest = [t for t in combos if t not in chosen]
        extra = rng.sample(rest, max(0, min(self.num_train - len(chosen), len(rest))))
        return sorted(chosen + extra, key=combos.index)

    # Envs ---------------------------------------------------------------------------------
    @property
    def has_known_model(self) -> bool:
        """Whether the family's true model is known, so that an oracle can score returns."""
        return self.true_model is not None

    def known_models(self, tasks: list[Task], env: gym.Env) -> KnownModel | None:
        """The true dynamics and reward of each of ``tasks`` (on ``env``'s settings), taking
        the planned tasks' indices last (see ``true_model``), or ``None``."""
        return None if self.true_model is None else self.true_model(list(tasks), env)

    def known_model(self, task: Task, env: gym.Env) -> KnownModel | None:
        """The true dynamics and reward of ``task`` alone, as functions ``(obs, act, z)`` and
        ``(obs, act, next_obs, z)``, or ``None``."""
        known = self.known_models([task], env)
        if known is None:
            return None
        dynamics, reward = known
        only = torch.zeros(1, dtype=torch.long)
        return (lambda o, a, z: dynamics(o, a, z, only),
                lambda o, a, o2, z: reward(o, a, o2, z, only))

    def env_task_kwargs(self, task: Task) -> dict[str, Any]:
        """The env keywords (and ``reset`` options) that select ``task``."""
        out = {}
        for f in self.factors:
            v = task[f.name]
            out[f.name] = f.env_value(v) if f.env_value else v
        return out

    def reset_options(self, task: Task) -> dict[str, Any] | None:
        """``env.reset``'s options for ``task``: a registered env's factors, else nothing."""
        return None if self.make_task_env is not None else self.env_task_kwargs(task)

    def make_env(self, task: Task | None = None, **kwargs: Any) -> gym.Env:
        """This family's env on ``task`` (default: the first train task)."""
        task = task if task is not None else self.splits()["train"][0]
        if self.make_task_env is not None:
            return self.make_task_env(task)
        return gym.make(self.gym_id, **{**self.env_kwargs, **self.env_task_kwargs(task),
                                        **kwargs})

    def set_task(self, env: gym.Env, task: Task) -> None:
        """Change ``env`` (one this family made) to ``task`` mid-episode (else TaskError)."""
        if self.make_task_env is not None:
            if self.retask is None:
                raise TaskError(f"{self.name}: its env cannot change task mid-episode (the "
                                "family declares no retask); valid: runs without --switch")
            self.retask(env, task)
        else:
            env.unwrapped.set_task(**self.env_task_kwargs(task))

    def describe(self, split_seed: int = 0) -> dict[str, Any]:
        """JSON-ready description: ``name``, ``gym_id``, ``factors``, ``splits``."""
        return {
            "name": self.name,
            "gym_id": self.gym_id, "source": self.source,
            "factors": [
                {
                    "name": f.name,
                    "values": list(f.values),
                    "affects": list(f.affects),
                    "holdout": list(f.holdout),
                    "wide_extra": list(f.wide_extra),
                }
                for f in self.factors
            ],
            "splits": {k: [str(t) for t in v] for k, v in self.splits(split_seed).items()},
        }


# --------------------------------------------------------------------------------------------
# The three families.

# 16-point compass for the wide set: the 8 standard directions plus the ones between them.
_WIDE_DIRECTIONS = {
    name: math.radians(deg)
    for name, deg in {
        "ENE": 22.5, "NNE": 67.5, "NNW": 112.5, "WNW": 157.5,
        "WSW": 202.5, "SSW": 247.5, "SSE": 292.5, "ESE": 337.5,
    }.items()
}
HOLDOUT_DIRECTION = "NW"
_ANGLES = {**DIRECTIONS, **_WIDE_DIRECTIONS}


def _wide_directions() -> tuple[str, ...]:
    """Intermediate directions, leaving out the two next to the held-out one."""
    held = _ANGLES[HOLDOUT_DIRECTION]
    return tuple(
        n for n, a in _WIDE_DIRECTIONS.items()
        if abs(math.remainder(a - held, 2 * math.pi)) > math.radians(30)
    )


def _direction_factor() -> Factor:
    return Factor(
        name="direction",
        values=tuple(DIRECTIONS),
        affects=("reward",),
        holdout=(HOLDOUT_DIRECTION,),
        wide_extra=_wide_directions(),
        env_value=lambda v: v if v in DIRECTIONS else _ANGLES[v],
    )


def _cartpole_models(tasks: list[Task], env: gym.Env) -> KnownModel:
    # eta [T, 1, 3]: one row of parameters per task, broadcast over that task's rows.
    eta = torch.tensor([[[t["action_scale"], t["pole_length"], t["goal_x"]]] for t in tasks])
    mode = env.unwrapped.reward_mode
    return (lambda o, a, z, chosen: cartpole_dynamics(o, a, eta[chosen]),
            lambda o, a, o2, z, chosen: cartpole_reward(o, a, o2, eta[chosen], mode=mode))


# The Ant families' presets: the cpu one a smoke test of the method, not a reproduction.
_ANT_PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {
        "model": {"dynamics_hidden": (128, 128)},
        "train": {"steps": 1000},
        "planner": {"horizon": 10, "population": 100, "iterations": 3, "particles": 10},
        "loop": {"random_episodes": 1, "rounds": 3, "episode_steps": 100},
        "adapt": {"eval_episodes": 2},
    },
    "paper": {"loop": {"rounds": 30, "episode_steps": 1000}},
}

CARTPOLE = TaskFamily(
    name="cartpole-swingup",
    gym_id="ghp_pyro/CartPoleSwingUp-v0",
    factors=(
        Factor("pole_length", (0.5, 0.7, 0.9), ("dynamics", "reward"),
               wide_extra=(0.6, 0.8)),
        Factor("action_scale", (0.8, 1.0, 1.2), ("agent",), wide_extra=(0.9, 1.1)),
        Factor("goal_x", (-1.0, 0.0, 1.0, 0.5), ("reward",), holdout=(0.5,),
               wide_extra=(-0.5,)),
    ),
    termination=cartpole_termination,
    num_train=10,
    num_weak=5,
    num_holdout=3,
    max_episode_steps=200,
    true_model=_cartpole_models,
    preset_overrides={
        # The swing-up's reward is a narrow bump: a constant-variance reward net fits it (a
        # heteroscedastic one explains it away), log(r + 1e-12) ranks its far field (~6e-12).
        "smoke": {"model": {"heteroscedastic_reward": False}},
        # Test time: 50x the training step every 5 steps, and the cusum calibrated under it.
        "cpu": {"model": {"reward_hidden": (64, 64), "heteroscedastic_reward": False,
                          "reward_log_offset": 1e-12},
                "adapt": {"lr_multiplier": 50.0, "every": 5, "cusum_threshold": 200.0,
                          "cusum_drift": 20.0}},  # docs/RESULTS.md
        "paper": {"loop": {"rounds": 15, "episode_steps": 200}},
    },
)

DIRECTION_ANT = TaskFamily(
    name="direction-ant",
    gym_id="ghp_pyro/DirectionAnt-v0",
    factors=(_direction_factor(),),
    termination=ant_termination,
    num_train=7,
    num_weak=0,
    preset_overrides=_ANT_PRESETS,
)

CRIPPLED_LEG_DIRECTION_ANT = TaskFamily(
    name="crippled-leg-direction-ant",
    gym_id="ghp_pyro/CrippledLegDirectionAnt-v0",
    factors=(
        Factor("leg", tuple(range(len(LEG_NAMES))), ("dynamics",)),
        _direction_factor(),
    ),
    termination=ant_termination,
    num_train=12,
    num_weak=5,
    preset_overrides=_ANT_PRESETS,
)

FAMILIES: dict[str, TaskFamily] = {f.name: f for f in (CARTPOLE, DIRECTION_ANT,
                                                          CRIPPLED_LEG_DIRECTION_ANT)}


class FamilyFinder:
    """Where :func:`get_family` looks beyond the package's families (:data:`FINDERS`): ``find``
    gives a family or ``None`` (a bad one raises :class:`TaskError`), ``names`` its choices."""

    def find(self, name: str) -> TaskFamily | None: ...

    def names(self) -> list[str]: ...


#: The finders: a user's files and installed packages (:mod:`ghp_pyro.envs.user_families`).
FINDERS: list[FamilyFinder] = []


def get_family(name: str) -> TaskFamily:
    """The family of a short name (``cartpole-swingup``, ...) or gym id, else of a finder
    (:data:`FINDERS`: a user's file ``path.py`` with its ``FAMILY`` or ``path.py:NAME``, a
    family installed through the ``ghp_pyro.families`` entry points)."""
    for f in FAMILIES.values():
        if name in (f.name, f.gym_id):
            return f
    for finder in FINDERS:
        if (found := finder.find(name)) is not None:
            return found
    valid = [*FAMILIES, *(n for finder in FINDERS for n in finder.names())]
    raise TaskError(f"unknown env {name!r}; valid: {', '.join(valid)} or PATH.py defining "
                    "FAMILY")

