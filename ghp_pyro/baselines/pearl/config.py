"""PEARL's configuration: :class:`PearlConfig` (the original's values by default) and its
presets (:func:`pearl_preset`: ``smoke``, ``cpu``, ``paper``) for the ``train`` and ``wide``
task sets.

The ``paper`` preset holds the hyperparameters of Rakelly et al., ICML 2019 (reference code:
katerakelly/oyster); ``cpu`` is this project's, sized to a 2-core CPU.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any

import yaml

from ghp_pyro import config as ghp_config
from ghp_pyro import validation
from ghp_pyro.config import ConfigError
from ghp_pyro.envs.families import DEFAULT_ENV, get_family
from ghp_pyro.files import write_text

#: The run kind recorded in a PEARL run's ``config.yaml`` (:attr:`ghp_pyro.run_dir.RunDir.kind`).
KIND = "pearl"
#: The presets of :func:`pearl_preset`: the names of the model's presets (PEARL's ``cpu`` and
#: ``paper`` are its oracle's).
PEARL_PRESETS = ghp_config.PRESETS
#: The task sets a run trains on: the family's ``train`` split (PEARL) or ``wide`` (PEARL-N).
TASK_SETS = ("train", "wide")
#: The structure name (what plots and summaries call the run) of each task set.
STRUCTURES = {"train": "pearl", "wide": "pearl-wide"}


@dataclass
class PearlConfig:
    """Everything a PEARL fit and its evaluation need (defaults: the original's values).

    :param kind: the run kind, always ``pearl`` (so a run directory says what it holds).
    :param env: the task family.
    :param tasks: ``train`` (PEARL) or ``wide`` (PEARL-N, the family's ``wide`` split).
    :param structure: ``pearl`` or ``pearl-wide``, set from ``tasks`` (the name plots use).
    :param preset: the preset the config came from.
    :param seed: run seed.
    :param split_seed: seed of the family's task splits.
    :param device: where the nets train (``cpu`` or ``cuda``).
    :param latent_dim: size of the task latent ``z``.
    :param hidden: hidden layers of the policy, Q and V nets.
    :param encoder_hidden: hidden layers of the context encoder.
    :param use_next_obs_in_context: put ``s'`` into the context transitions.
    :param lr: Adam learning rate of every net (policy, Q, V, encoder).
    :param reward_scale: reward multiplier in the Bellman target (the entropy trade-off).
    :param discount: discount factor.
    :param tau: Polyak rate of the target V.
    :param kl_weight: weight of ``KL(q(z | c) || N(0, I))`` in the encoder's loss.
    :param policy_mean_reg: L2 weight on the policy's pre-tanh mean.
    :param policy_std_reg: L2 weight on the policy's log-std.
    :param meta_batch: tasks per gradient step (drawn with replacement).
    :param batch_size: RL transitions per task per gradient step.
    :param context_batch: context transitions per task per gradient step.
    :param train_steps: gradient steps per iteration.
    :param iterations: iterations of (collect, train).
    :param episode_steps: steps per episode (fewer if the env terminates).
    :param initial_episodes: prior-``z`` episodes per training task before the first training.
    :param tasks_per_iteration: tasks drawn (with replacement) for collection per iteration.
    :param prior_episodes: episodes per drawn task with ``z`` from the prior.
    :param posterior_episodes: posterior-``z`` episodes that also feed the encoder buffer.
    :param extra_posterior_episodes: posterior-``z`` episodes for the RL buffer only.
    :param buffer_size: capacity of each task's replay buffer (transitions).
    :param eval_episodes: test episodes per task of an adaptation or evaluation.
    :param exploration_episodes: test episodes with ``z`` from the prior before the posterior.
    :param eval_deterministic: act with the policy's mean at test time.
    :param oracle_preset: GHP preset whose planner gives the oracle, on a family whose model is
        known (``None``: none).
    """

    kind: str = KIND
    env: str = DEFAULT_ENV
    tasks: str = "train"
    structure: str = "pearl"
    preset: str = "paper"
    seed: int = 0
    split_seed: int = 0
    device: str = "cpu"
    latent_dim: int = 5
    hidden: tuple[int, ...] = (300, 300, 300)
    encoder_hidden: tuple[int, ...] = (200, 200, 200)
    use_next_obs_in_context: bool = True
    lr: float = 3e-4
    reward_scale: float = 5.0
    discount: float = 0.99
    tau: float = 0.005
    kl_weight: float = 0.1
    policy_mean_reg: float = 1e-3
    policy_std_reg: float = 1e-3
    meta_batch: int = 16
    batch_size: int = 256
    context_batch: int = 100
    train_steps: int = 2000
    iterations: int = 500
    episode_steps: int = 200
    initial_episodes: int = 10
    tasks_per_iteration: int = 5
    prior_episodes: int = 2
    posterior_episodes: int = 0
    extra_posterior_episodes: int = 2
    buffer_size: int = 1_000_000
    eval_episodes: int = 3
    exploration_episodes: int = 1
    eval_deterministic: bool = True
    oracle_preset: str | None = "paper"

    def __post_init__(self) -> None:
        if self.kind != KIND:
            raise ConfigError(f"kind must be {KIND}, got {self.kind!r}")
        if self.tasks not in TASK_SETS:
            raise ConfigError(f"unknown task set {self.tasks!r}; valid: {', '.join(TASK_SETS)}")
        if self.preset not in PEARL_PRESETS:
            raise ConfigError(f"unknown preset {self.preset!r}; valid: "
                              f"{', '.join(PEARL_PRESETS)}")
        if self.oracle_preset is not None and self.oracle_preset not in ghp_config.PRESETS:
            raise ConfigError(f"unknown oracle_preset {self.oracle_preset!r}; valid: "
                              f"{', '.join(ghp_config.PRESETS)} or null")
        self.structure = STRUCTURES[self.tasks]
        self.hidden, self.encoder_hidden = tuple(self.hidden), tuple(self.encoder_hidden)
        positive = ("latent_dim", "meta_batch", "batch_size", "context_batch", "episode_steps",
                    "initial_episodes", "buffer_size", "eval_episodes")
        non_negative = ("train_steps", "iterations", "tasks_per_iteration", "prior_episodes",
                        "posterior_episodes", "extra_posterior_episodes",
                        "exploration_episodes")
        try:
            validation.at_least(self, 1, *positive)
            validation.at_least(self, 0, *non_negative, "seed", "split_seed")
            validation.within(self, "tau", 0.0, 1.0, "[0, 1]")
            validation.within(self, "discount", 0.0, 1.0, "[0, 1]")
            validation.layer_sizes(self, "hidden", "encoder_hidden")
            validation.positive(self, "lr", "reward_scale")
            validation.one_of(self, "device", ghp_config.DEVICES)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        if self.prior_episodes + self.posterior_episodes == 0:
            # the drawn task's encoder buffer is emptied each iteration and must be refilled
            raise ConfigError("prior_episodes + posterior_episodes must be at least 1: they "
                              "refill each drawn task's encoder buffer")

    def to_dict(self) -> dict[str, Any]:
        """The fields as a plain dict."""
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        """The fields as YAML (the run directory's ``config.yaml``, ``kind`` first)."""
        return yaml.safe_dump(ghp_config._plain(self.to_dict()), sort_keys=False)

    def save(self, path: str | os.PathLike) -> None:
        """Write :meth:`to_yaml` to ``path`` (atomically)."""
        write_text(path, self.to_yaml())

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PearlConfig:
        """A config from a mapping; :class:`ConfigError` names an unknown key or bad value."""
        return ghp_config._build(cls, data, "config")

    @classmethod
    def load(cls, path: str | os.PathLike) -> PearlConfig:
        """The config of a ``config.yaml``."""
        return cls.from_dict(ghp_config.read_yaml(path))


def pearl_preset(env: str = DEFAULT_ENV, name: str = "cpu", tasks: str = "train",
                 **top: Any) -> PearlConfig:
    """The preset ``name`` for family ``env`` and task set ``tasks``.

    - ``smoke``: seconds (tests).
    - ``cpu``: the cartpole family on a 2-core CPU, about 40 minutes (nets 128x2, encoder
      64x2, meta-batch 10 of 64 transitions, 400 gradient steps per iteration, 250 iterations,
      100-step episodes, 5 tasks per iteration with one prior and one RL-only posterior
      episode).
    - ``paper``: the original's hyperparameters (latent 5, nets 300x3, encoder 200x3, lr 3e-4,
      reward scale 5, discount 0.99, tau 0.005, KL weight 0.1, meta-batch 16, batch 256,
      context batch 100, 2000 gradient steps per iteration, 500 iterations, 200-step episodes,
      initial 2000 steps, 5 tasks per iteration with 400 prior and 400 RL-only posterior steps).

    A family whose model is not known gets no oracle (``oracle_preset=None``).

    :param top: further values to set (any :class:`PearlConfig` field).
    :raises ConfigError: for an unknown preset, task set or key.
    :raises TaskError: for an unknown env.
    """
    family = get_family(env)
    if name not in PEARL_PRESETS:
        raise ConfigError(f"unknown preset {name!r}; valid: {', '.join(PEARL_PRESETS)}")
    if name == "smoke":
        cfg = PearlConfig(
            preset=name, tasks=tasks, latent_dim=2, hidden=(16, 16), encoder_hidden=(16,),
            meta_batch=4, batch_size=16, context_batch=8, train_steps=5, iterations=2,
            episode_steps=12, initial_episodes=1, tasks_per_iteration=2, prior_episodes=1,
            posterior_episodes=0, extra_posterior_episodes=1, buffer_size=10_000,
            eval_episodes=2, oracle_preset="smoke",
        )
    elif name == "cpu":
        cfg = PearlConfig(
            preset=name, tasks=tasks, hidden=(128, 128), encoder_hidden=(64, 64),
            meta_batch=10, batch_size=64, context_batch=100, train_steps=400,
            iterations=250, episode_steps=100, initial_episodes=2, tasks_per_iteration=5,
            prior_episodes=1, posterior_episodes=0, extra_posterior_episodes=1,
            buffer_size=200_000, eval_episodes=5, oracle_preset="cpu",
        )
    else:
        cfg = PearlConfig(preset=name, tasks=tasks, oracle_preset="paper")
    cfg.env = family.key
    if not family.has_known_model:
        cfg.oracle_preset = None
    fields = {f.name for f in dataclasses.fields(PearlConfig)}
    for k, v in top.items():
        if k not in fields:
            raise ConfigError(f"unknown PEARL config key {k!r}")
        setattr(cfg, k, v)
    cfg.__post_init__()  # validate the values set above
    return cfg
