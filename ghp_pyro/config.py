"""One typed configuration for a run: presets ``smoke``, ``cpu`` and ``paper``, YAML overrides.

Every run directory keeps its fully resolved ``config.yaml``, from which the run can be rerun.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ghp_pyro import validation
from ghp_pyro.envs.families import DEFAULT_ENV, Task, TaskFamily, get_family
from ghp_pyro.planning import CEMConfig
from ghp_pyro.structure import ModelConfig

PRESETS = ("smoke", "cpu", "paper")
DEVICES = ("cpu", "cuda")


class ConfigError(ValueError):
    """A bad configuration value or file; one line naming the problem."""


#: The held-out scores a round's early stop can look at (:attr:`TrainConfig.stop_on`).
STOP_ON = ("nll", "mse")


@dataclass
class TrainConfig:
    """SVI training of nets and guide, once per round on all data so far.

    :param steps: SVI steps per round.
    :param batch_size: transitions per member per step.
    :param lr: Adam learning rate.
    :param weight_decay: L2 decay on net parameters, against the per-transition loss (in
        which each member's data weigh 1/E: see :meth:`~ghp_pyro.inference.Trainer.svi_for`).
    :param num_particles: latent samples per step (the paper's M = 2).
    :param specialist_steps: SVI steps per round for each of the Specialist's per-task models;
        ``None`` gives each ``steps`` (ten tasks then cost ten times one model's training).
    :param holdout_fraction: the part of the data a round holds out to stop its training
        early (mbrl-lib's ``validation_ratio``; 0: every round takes all ``steps`` on all the
        data): every ``eval_every`` steps the held-out transitions' score (``stop_on``), the
        round stopped after ``patience`` looks without a 1% improvement and the best look's
        weights kept.
    :param eval_every: SVI steps between looks at the held-out score.
    :param patience: looks without improvement before a round stops.
    :param stop_on: the held-out score: ``nll`` (the transitions' negative log-likelihood) or
        ``mse`` (the squared error of the predicted means, averaged over the state change's
        dimensions and the reward: mbrl-lib's ``ModelTrainer``, whose ``eval_score`` it is).
        A net whose variances overfit before its means stop improving is stopped early by the
        first and not by the second.
    :param fresh_start: each round trains nets and guide from their initial weights with a
        fresh optimizer (default: warm, from the last round's, as mbrl-lib's PETS does).
    """

    steps: int = 1500
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 5e-5
    num_particles: int = 2
    specialist_steps: int | None = None
    holdout_fraction: float = 0.0
    eval_every: int = 100
    patience: int = 5
    stop_on: str = "nll"
    fresh_start: bool = False

    def __post_init__(self) -> None:
        validation.flag(self, "fresh_start")
        validation.at_least(self, 1, "steps", "batch_size", "num_particles", "eval_every",
                            "patience")
        validation.within(self, "holdout_fraction", 0.0, 0.5, "[0, 0.5]")
        validation.one_of(self, "stop_on", STOP_ON)
        if self.specialist_steps is not None:
            validation.at_least(self, 1, "specialist_steps")
        validation.positive(self, "lr")
        validation.within(self, "weight_decay", 0.0, math.inf, "[0, inf)")


@dataclass
class LoopConfig:
    """Algorithm 1's outer loop.

    :param random_episodes: random-policy episodes per training task before any training.
    :param rounds: rounds of (train, one planned episode per training task).
    :param episode_steps: steps per episode (fewer if the env terminates).
    :param train_tasks: the first this many of the family's training tasks are the fit's
        (``None``: all of them): a cheaper fit, e.g. a Specialist measured on a few tasks,
        whose per-task models do not see each other's data.
    """

    random_episodes: int = 1
    rounds: int = 8
    episode_steps: int = 100
    train_tasks: int | None = None

    def __post_init__(self) -> None:
        validation.at_least(self, 1, "random_episodes", "episode_steps")  # no training on no data
        validation.at_least(self, 0, "rounds")
        if self.train_tasks is not None:
            validation.at_least(self, 1, "train_tasks")


#: What adaptation does about a detected change of a test task (:mod:`ghp_pyro.switching`).
ON_CHANGE = ("continue", "reset", "factor")
#: The change detectors (:mod:`ghp_pyro.switching`): ``nll``, a window's predictive NLL
#: against the data since the last change; ``cusum``, a CUSUM of the log Bayes factor of a
#: factor's latent drawn afresh from its prior.
DETECTORS = ("nll", "cusum")


@dataclass
class AdaptConfig:
    """Test-time inference (the paper's protocol by default).

    :param every: environment steps between adaptation rounds.
    :param iterations: SVI iterations per round.
    :param lr_multiplier: adaptation learning rate over the training one (paper: 5).
    :param episodes: episodes per task for ``adapt``.
    :param eval_episodes: episodes per task for ``evaluate``.
    :param done_penalty: the planner's done penalty at test time (paper: -100).
    :param switches: changes of the test tasks during their episodes for ``adapt``, each
        ``[EPISODE@]STEP:factor=value,...`` (:mod:`ghp_pyro.switching`; ``--switch``).
    :param on_change: what adaptation does about a change: ``continue`` (the paper's
        adaptation, unaware of changes), ``reset`` or ``factor`` (``--on-change``).
    :param detector: how a change is detected: ``cusum`` (the default) or ``nll`` (see
        :data:`DETECTORS`).
    :param change_threshold: ``nll``: a net's latest window of transitions counts as a change
        when its mean predictive NLL exceeds that of the transitions since the last change by
        this many standard errors.
    :param cusum_threshold: ``cusum``: an alarm when a factor's cumulative log Bayes factor
        (less the drift) passes this many nats. The defaults of the threshold, the drift and
        the first episode were chosen on the training tasks of two ``cpu`` fits of the
        cartpole family (its log-scale reward) adapting at 5x every 10 steps, for at most 5%
        of episodes without a change to alarm (``docs/results/detector/``); that family's
        ``cpu`` preset, at 50x every 5, has its own (drift 20, 200 nats); another family or
        budget calibrates its own.
    :param cusum_drift: ``cusum``: nats per transition taken off each look's log Bayes factor
        before it is summed (Page's reference value): the evidence for a change that a
        window shows without one, as the latents absorb what the nets get wrong.
    :param cusum_from_episode: ``cusum``: the episode of a test task (from 1) from which the
        detector looks; in the first, the posterior is still leaving the prior, and every
        window is evidence against it.
    """

    every: int = 10
    iterations: int = 100
    lr_multiplier: float = 5.0
    episodes: int = 1
    eval_episodes: int = 5
    done_penalty: float = -100.0
    switches: tuple[str, ...] = ()
    on_change: str = "continue"
    detector: str = "cusum"
    change_threshold: float = 5.0
    cusum_threshold: float = 750.0
    cusum_drift: float = 0.0
    cusum_from_episode: int = 2

    def __post_init__(self) -> None:
        validation.at_least(self, 1, "every", "iterations", "episodes", "eval_episodes",
                            "cusum_from_episode")
        validation.within(self, "cusum_drift", 0, math.inf, "[0, inf)")
        validation.positive(self, "lr_multiplier", "change_threshold", "cusum_threshold")
        validation.number(self, "done_penalty")
        validation.one_of(self, "on_change", ON_CHANGE)
        validation.one_of(self, "detector", DETECTORS)
        if not all(isinstance(s, str) for s in self.switches):
            raise ValueError(f"switches must be strings like 2@50:goal_x=1.0, got "
                             f"{list(self.switches)!r}")


#: The built-in structures (``specialist`` is the Generalist trained per task, a mode of the
#: training loop); a structure may also be a ``.py`` file defining ``STRUCTURE``.
STRUCTURE_NAMES = ("joint", "structured", "generalist", "specialist")


def is_structure_name(name: str) -> bool:
    """Whether ``name`` names a structure: a built-in one, or a ``.py`` file."""
    return name in STRUCTURE_NAMES or str(name).endswith(".py")


def check_structure_name(name: str) -> None:
    """:class:`ConfigError` naming the valid structures, unless ``name`` is one."""
    if not is_structure_name(name):
        raise ConfigError(f"unknown structure {name!r}; valid: {', '.join(STRUCTURE_NAMES)} "
                          "or a .py file")


@dataclass
class Config:
    """Everything a fit, adaptation and evaluation need (``kind``: what its run directory
    holds, see :mod:`ghp_pyro.run_dir`; ``threads``: the torch CPU threads the fit runs with,
    ``None`` for the command's default, :func:`ghp_pyro.machine.default_threads`: the fit
    records the count it chose, so that ``--resume`` reuses it; ``structure_args``: keyword
    arguments of a structure file's class, e.g. ``{spread: 0.5}``; ``true_reward``: plan with
    each task's true reward instead of the reward net's, in every phase, a diagnostic of how
    much of the gap to the oracle is reward learning, for families with a known model (the
    cartpole); the reward net is still trained and its latents still inferred)."""

    kind: str = "fit"
    env: str = DEFAULT_ENV
    structure: str = "structured"
    preset: str = "cpu"
    seed: int = 0
    split_seed: int = 0
    device: str = "cpu"
    threads: int | None = None
    structure_args: dict[str, Any] = field(default_factory=dict)
    true_reward: bool = False
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    planner: CEMConfig = field(default_factory=CEMConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    adapt: AdaptConfig = field(default_factory=AdaptConfig)

    def __post_init__(self) -> None:
        validation.one_of(self, "kind", ("fit",))
        validation.one_of(self, "device", DEVICES)
        validation.at_least(self, 0, "seed", "split_seed")
        if self.threads is not None:
            validation.at_least(self, 1, "threads")
        validation.flag(self, "true_reward")
        if not is_structure_name(self.structure):
            raise ValueError(f"structure must be one of {', '.join(STRUCTURE_NAMES)} or a .py "
                             f"file, got {self.structure!r}")
        if not isinstance(self.structure_args, dict) or not all(
                isinstance(k, str) for k in self.structure_args):
            raise ValueError("structure_args must be a mapping of setting names to values, "
                             f"got {self.structure_args!r}")
        e, p = self.model.ensemble_size, self.planner.particles
        if p % e:
            raise ValueError(f"planner.particles ({p}) must be a multiple of "
                             f"model.ensemble_size ({e})")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(_plain(self.to_dict()), sort_keys=False)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        return _build(cls, data, "config")

    @classmethod
    def load(cls, path: str | Path) -> Config:
        return cls.from_dict(read_yaml(path))


def training_tasks(cfg: Config, family: TaskFamily) -> list[Task]:
    """The tasks a fit of ``cfg`` plays and trains on: ``family``'s training split, cut to its
    first ``cfg.loop.train_tasks``.

    :raises ConfigError: if ``train_tasks`` asks for more tasks than the split has.
    """
    tasks = family.split("train", cfg.split_seed)
    wanted = cfg.loop.train_tasks
    if wanted is not None and wanted > len(tasks):
        raise ConfigError(f"loop.train_tasks is {wanted}, but {family.key} has "
                          f"{len(tasks)} training tasks; valid: 1 to {len(tasks)}")
    return tasks if wanted is None else tasks[:wanted]


def read_yaml(path: str | Path) -> dict[str, Any]:
    """A YAML mapping from ``path``, or a :class:`ConfigError` in one line."""
    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8")) or {}
    except UnicodeDecodeError as e:
        raise ConfigError(f"cannot read config {path}: not UTF-8 text (byte "
                          f"0x{e.object[e.start]:02x} at offset {e.start}); save it as UTF-8"
                          ) from e
    except yaml.MarkedYAMLError as e:  # say where: line and column of the problem
        mark = e.problem_mark or e.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(f"cannot read config {path}{where}: "
                          f"{e.problem or e.context}") from e
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"cannot read config {path}: {e}".splitlines()[0]) from e
    if not isinstance(data, dict):
        raise ConfigError(f"config {path} must be a mapping")
    return data


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(unknown)} in {where}; valid: {', '.join(fields)}"
        )
    kwargs = {}
    for name, value in data.items():
        ftype = fields[name].type
        sub = _DATACLASSES.get(ftype if isinstance(ftype, str) else getattr(ftype, "__name__", ""))
        if sub is not None:
            if not isinstance(value, dict):
                raise ConfigError(f"{where}.{name} must be a mapping")
            kwargs[name] = _build(sub, value, f"{where}.{name}")
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        elif ftype in ("float", "float | None") and isinstance(value, str):
            # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                kwargs[name] = float(value)
            except ValueError:
                raise ConfigError(f"{where}.{name} must be a number, got {value!r}") from None
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from e


_DATACLASSES = {c.__name__: c for c in (ModelConfig, TrainConfig, CEMConfig, LoopConfig,
                                        AdaptConfig)}


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Deep-merge ``override`` into ``base``."""
    out = dict(base)
    for k, v in override.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def preset(env: str = DEFAULT_ENV, name: str = "cpu", **top: Any) -> Config:
    """The preset ``name`` for family ``env``: the preset's shared base below, then the
    family's own values (:attr:`~ghp_pyro.envs.families.TaskFamily.preset_overrides`).

    - ``smoke``: seconds on any family (tests).
    - ``cpu``: the default. Cartpole: a fit of 7 to 15 minutes on 2 cores. Ant families: a
      reduced budget, a fit and a one-episode evaluation in 4 to 7 minutes of one core, a
      smoke test of the method rather than a reproduction (docs/RESULTS.md).
    - ``paper``: the paper's sizes (GPU scale).
    """
    family = get_family(env)
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    if name == "smoke":
        cfg = Config(
            model=ModelConfig(ensemble_size=2, dynamics_hidden=(16, 16), reward_hidden=(8,)),
            train=TrainConfig(steps=20, batch_size=64),
            planner=CEMConfig(horizon=5, population=16, iterations=2, particles=2),
            loop=LoopConfig(random_episodes=1, rounds=1, episode_steps=12),
            adapt=AdaptConfig(every=5, iterations=5, episodes=1, eval_episodes=1),
        )
    elif name == "cpu":
        cfg = Config()  # the dataclasses' defaults
    else:
        cfg = Config(
            model=ModelConfig(ensemble_size=5, dynamics_hidden=(256, 256, 256),
                              reward_hidden=(32,), latent_dim=4),
            train=TrainConfig(steps=2000),
            planner=CEMConfig.paper(),
            loop=LoopConfig(random_episodes=1),
        )
    if overrides := family.preset_overrides.get(name):
        cfg = Config.from_dict(merge(cfg.to_dict(), overrides))
    return dataclasses.replace(cfg, env=family.key, preset=name, **top)


def parse_sets(texts: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` settings as the nested mapping a YAML file would hold: ``KEY`` a
    dotted path (``loop.rounds``), ``VALUE`` read as YAML (``2``, ``[64, 64]``, ``true``).

    :raises ConfigError: for a setting not of that form, in one line.
    """
    out: dict[str, Any] = {}
    for text in texts:
        key, sep, raw = text.partition("=")
        path = key.strip().split(".")
        if not sep or not all(path):
            raise ConfigError(f"--set {text!r}: expected KEY=VALUE, e.g. loop.rounds=2")
        try:
            value = yaml.safe_load(raw) if raw.strip() else raw
        except yaml.YAMLError:
            value = raw  # as text, as a YAML file's unquoted string
        node = out
        for part in path[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {text!r}: {part} is set to a value above")
        node[path[-1]] = value
    return out


def resolve(
    env: str | None = None,
    preset_name: str | None = None,
    config_file: str | Path | None = None,
    sets: dict[str, Any] | None = None,
    **top: Any,
) -> Config:
    """Preset, then the YAML file's values, then the ``--set`` ones (:func:`parse_sets`),
    then the given top-level options.

    The family and the preset come from the arguments, else from the file's ``env`` and
    ``preset`` keys, else ``cartpole-swingup`` and ``cpu``: the preset's values must be those
    of the family and preset the config says it has. An argument that contradicts the file is
    a :class:`ConfigError`; a ``--set`` key is checked as a file's is.
    """
    for key in ("env", "preset"):
        if key in (sets or {}):
            raise ConfigError(f"--set {key}: the {key} has its own option, --{key}")
    data = read_yaml(config_file) if config_file is not None else {}
    data = merge(data, sets or {})
    env = _agree("env", env, data.get("env"), config_file, canon=lambda n: get_family(n).key)
    preset_name = _agree("preset", preset_name, data.get("preset"), config_file)
    cfg = preset(env or DEFAULT_ENV, preset_name or "cpu")
    data = {k: v for k, v in data.items() if k not in ("env", "preset")}  # cfg has them now
    if data:
        cfg = Config.from_dict(merge(cfg.to_dict(), data))
    try:  # replace() checks the new values as the constructor does
        cfg = dataclasses.replace(cfg, **{k: v for k, v in top.items() if v is not None})
    except ValueError as e:
        raise ConfigError(f"config: {e}") from e
    get_family(cfg.env)
    return cfg


def _agree(key: str, given: str | None, in_file: Any, config_file: str | Path | None,
           canon: Any = str) -> str | None:
    """``given``, else the file's value; both, when they name different things: an error."""
    if given is None or in_file is None:
        return given if given is not None else in_file
    if not isinstance(in_file, str) or canon(given) != canon(in_file):
        raise ConfigError(f"--{key} {given}, but {config_file} says {key}: {in_file}; "
                          "drop one of them")
    return given
