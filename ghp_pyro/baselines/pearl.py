"""PEARL: off-policy meta-RL with a probabilistic context encoder, the paper's model-free baseline.

Rakelly, Zhou, Quillen, Finn, Levine, "Efficient Off-Policy Meta-Reinforcement Learning via
Probabilistic Context Variables", ICML 2019 (reference code: katerakelly/oyster). Written from
the paper's description for this project's task families, in plain torch.

What is the same as the original
    - SAC in its first form (Haarnoja et al. 2018): twin Q nets, a state-value net V with a
      Polyak-averaged target copy (``tau``), a tanh-Gaussian policy, no learned temperature: the
      entropy trade-off is set by the reward scale.
    - A permutation-invariant context encoder: every transition ``(s, a, r, s')`` of the
      context gives a Gaussian factor ``N(mu_i, sigma_i^2)``; ``q(z | c)`` is their product
      (the prior is not one of the factors, as in oyster). The encoder is trained through the
      critic's Bellman loss plus ``kl_weight * KL(q(z | c) || N(0, I))`` (summed over tasks
      and latent dimensions); the policy and V see ``z`` detached. One ``z`` is drawn per task
      and per gradient step.
    - Data collection: an initial pool per training task with ``z`` from the prior; then per
      iteration ``tasks_per_iteration`` tasks drawn with replacement, each with its encoder
      buffer cleared, then episodes with ``z`` from the prior (phase ``prior``, to the replay
      and encoder buffers), with ``z`` from the posterior (``posterior``, both buffers) and with
      ``z`` from the posterior that only feed the RL replay buffer (``posterior_rl``). A new
      ``z`` is drawn for every episode; the posterior comes from ``context_batch`` transitions
      of the task's encoder buffer. Gradient steps take a meta-batch of tasks drawn with
      replacement, ``batch_size`` RL transitions per task from its replay buffer and
      ``context_batch`` context transitions per task from its encoder buffer; the meta-batch is
      one batched tensor computation.
    - Test time: one exploration episode with ``z`` from the prior, then ``z`` drawn from the
      posterior of all the transitions collected in the task so far, re-inferred after every
      episode; actions are the policy's mean.

How it differs
    - Collection is counted in whole episodes, not transitions (oyster cuts the last path to
      the step budget), so every metrics line is a full episode.
    - The first episode of the ``posterior`` phases already uses the posterior of the encoder
      buffer (oyster's ``collect_data`` starts each call from the prior).
    - ``s'`` is in the context by default (``use_next_obs_in_context``; oyster's default is off,
      on for its dynamics-varying envs): the cartpole family varies dynamics.
    - The tanh log-density correction uses the exact ``log(1 - tanh(u)^2)``, not ``+1e-6``.
    - The episode length, the step budgets and the net sizes of the ``cpu`` preset are this
      project's, sized to a 2-core CPU; ``paper`` holds the original's values.

Every random draw is seeded from (run seed, purpose, index), as in :mod:`ghp_pyro.loop`, and
the checkpoint after every iteration holds the nets, optimizers and both buffers, so a resumed
run continues exactly where it stopped.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
import yaml
from torch import Tensor, nn

from ghp_pyro import config as ghp_config
from ghp_pyro import validation
from ghp_pyro.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from ghp_pyro.config import ConfigError
from ghp_pyro.envs.families import Task, TaskFamily, get_family
from ghp_pyro.loop import (
    Episode,
    Progress,
    RunDir,
    RunError,
    env_dims,
    fraction,
    on_device,
    oracle_return,
    point_latest,
    record_evaluation,
    reseed,
    run_episode,
    seed_for,
    summarize_adapt,
    versions,
    write_summary,
)

__all__ = [
    "PEARL_PRESETS",
    "TASK_SETS",
    "ContextEncoder",
    "PearlConfig",
    "PearlLearner",
    "PearlRun",
    "TanhGaussianPolicy",
    "TaskBuffers",
    "adapt_pearl",
    "collection_plan",
    "context_of",
    "default_run_dir",
    "evaluate_pearl",
    "fit_pearl",
    "is_pearl_run",
    "kl_to_standard_normal",
    "mlp",
    "pearl_preset",
    "summarize_pearl",
    "training_tasks",
]

PEARL_PRESETS = ("smoke", "cpu", "paper")
TASK_SETS = ("train", "wide")
STRUCTURES = {"train": "pearl", "wide": "pearl-wide"}
PHASES = ("initial", "prior", "posterior", "posterior_rl")
ALGORITHM = "pearl"


# ---------------------------------------------------------------------------------------------
# Configuration


@dataclass
class PearlConfig:
    """Everything a PEARL fit and its evaluation need (defaults: the original's values).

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
    :param eval_episodes: test episodes per task of ``evaluate_pearl``.
    :param exploration_episodes: test episodes with ``z`` from the prior before the posterior.
    :param eval_deterministic: act with the policy's mean at test time.
    :param oracle_preset: GHP preset whose planner gives the cartpole oracle (``None``: none).
    """

    env: str = "cartpole-swingup"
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
        """The fields as YAML (the run directory's ``config.yaml``)."""
        return yaml.safe_dump(ghp_config._plain(self.to_dict()), sort_keys=False)

    def save(self, path: str | os.PathLike) -> None:
        """Write :meth:`to_yaml` to ``path``."""
        Path(path).write_text(self.to_yaml())

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PearlConfig:
        """A config from a mapping; :class:`ConfigError` names an unknown key or bad value."""
        return ghp_config._build(cls, data, "config")

    @classmethod
    def load(cls, path: str | os.PathLike) -> PearlConfig:
        """The config of a ``config.yaml``."""
        return cls.from_dict(ghp_config.read_yaml(path))


def pearl_preset(env: str = "cartpole-swingup", name: str = "cpu", tasks: str = "train",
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
    cfg.env = family.name
    if family.name != "cartpole-swingup":
        cfg.oracle_preset = None
    for k, v in top.items():
        if k not in {f.name for f in dataclasses.fields(PearlConfig)}:
            raise ConfigError(f"unknown PEARL config key {k!r}")
        setattr(cfg, k, v)
    cfg.__post_init__()
    return cfg


def default_run_dir(cfg: PearlConfig, root: str | os.PathLike = "runs") -> Path:
    """``runs/<env>_<structure>_seed<seed>``, as :func:`ghp_pyro.loop.default_run_dir`."""
    return Path(root) / f"{cfg.env}_{cfg.structure}_seed{cfg.seed}"


def training_tasks(cfg: PearlConfig, family: TaskFamily | None = None) -> list[Task]:
    """The tasks a run trains on: the family's ``train`` or ``wide`` split."""
    family = family or get_family(cfg.env)
    return family.split(cfg.tasks, cfg.split_seed)


_OFFSETS = {"tasks": 5, "collect": 6}


def _seed(cfg: PearlConfig, purpose: str, index: int) -> int:
    """As :func:`ghp_pyro.loop.seed_for` (same seeds for shared purposes), plus PEARL's."""
    if purpose in _OFFSETS:
        return (cfg.seed * 1_000_003 + _OFFSETS[purpose] * 100_003 + index) % (2**31)
    return seed_for(cfg, purpose, index)  # type: ignore[arg-type]  (reads cfg.seed only)


# ---------------------------------------------------------------------------------------------
# Networks


def mlp(sizes: Sequence[int], init_w: float = 3e-3) -> nn.Sequential:
    """ReLU MLP with rlkit-style initialization (fan-in uniform, bias 0.1, small last layer).

    :param sizes: layer widths, input first, output last.
    :param init_w: half-width of the uniform initialization of the last layer.
    """
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        lin = nn.Linear(n_in, n_out)
        if i == len(sizes) - 2:
            nn.init.uniform_(lin.weight, -init_w, init_w)
            nn.init.uniform_(lin.bias, -init_w, init_w)
            layers.append(lin)
        else:
            bound = 1.0 / math.sqrt(n_in)
            nn.init.uniform_(lin.weight, -bound, bound)
            nn.init.constant_(lin.bias, 0.1)
            layers += [lin, nn.ReLU()]
    return nn.Sequential(*layers)


class ContextEncoder(nn.Module):
    """``q(z | c)``: a product of per-transition Gaussian factors, permutation invariant.

    :param context_dim: size of one context transition.
    :param latent_dim: size of ``z``.
    :param hidden: hidden layer widths.
    """

    def __init__(self, context_dim: int, latent_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.latent_dim = latent_dim
        self.net = mlp([context_dim, *hidden, 2 * latent_dim])

    def factors(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """Per-transition ``(mu, sigma^2)``, each ``[..., N, latent_dim]``."""
        out = self.net(context)
        mu, raw = out[..., : self.latent_dim], out[..., self.latent_dim:]
        return mu, F.softplus(raw).clamp(min=1e-7)

    def forward(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """``context [T, N, d] -> (loc [T, L], var [T, L])`` of ``q(z | c)`` per task.

        The product of ``N`` Gaussians: precision the sum of the precisions, mean the
        precision-weighted mean. Sums over ``N``, so any order of the rows gives the same.
        """
        mu, var = self.factors(context)
        precision = var.reciprocal()
        post_var = precision.sum(-2).reciprocal()
        return post_var * (mu * precision).sum(-2), post_var


class TanhGaussianPolicy(nn.Module):
    """``a = tanh(u)``, ``u ~ N(mean(s, z), std(s, z))``; log-std clamped to [-20, 2].

    :param in_dim: size of ``[s, z]``.
    :param act_dim: action size (actions lie in [-1, 1]).
    :param hidden: hidden layer widths.
    """

    LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0

    def __init__(self, in_dim: int, act_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.body = mlp([in_dim, *hidden, 2 * act_dim], init_w=1e-3)
        self.act_dim = act_dim

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Pre-tanh ``(mean, log_std)``."""
        out = self.body(x)
        mean, log_std = out[..., : self.act_dim], out[..., self.act_dim:]
        return mean, log_std.clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)

    def sample(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """A reparameterized action: ``(action, log_prob [..., 1], mean, log_std)``."""
        mean, log_std = self(x)
        u = mean + log_std.exp() * torch.randn_like(mean)
        # log N(u) - log(1 - tanh(u)^2), the latter as 2 (log 2 - u - softplus(-2u)).
        log_prob = (-0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std
                    - 0.5 * math.log(2 * math.pi))
        log_prob = log_prob - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return torch.tanh(u), log_prob.sum(-1, keepdim=True), mean, log_std


def kl_to_standard_normal(loc: Tensor, var: Tensor) -> Tensor:
    """``KL(N(loc, var) || N(0, I))`` elementwise."""
    return 0.5 * (var + loc**2 - 1.0 - var.log())


# ---------------------------------------------------------------------------------------------
# Replay buffers, one per task, in one tensor


class TaskBuffers:
    """A ring buffer of transitions per task, stored as ``[num_tasks, length, ...]`` tensors.

    Storage grows by doubling up to ``capacity`` per task; :meth:`sample` draws a batch for a
    whole meta-batch of tasks with one gather.

    :param num_tasks: number of tasks.
    :param obs_dim: observation size.
    :param act_dim: action size.
    :param capacity: the most transitions a task keeps (the oldest are overwritten).
    :param device: where the tensors live.
    """

    FIELDS = ("obs", "act", "reward", "next_obs", "terminal")

    def __init__(self, num_tasks: int, obs_dim: int, act_dim: int, capacity: int,
                 device: str | torch.device = "cpu") -> None:
        self.num_tasks, self.capacity, self.device = num_tasks, capacity, torch.device(device)
        self.size = torch.zeros(num_tasks, dtype=torch.long)
        self.pos = torch.zeros(num_tasks, dtype=torch.long)
        shapes = {"obs": (obs_dim,), "act": (act_dim,), "reward": (), "next_obs": (obs_dim,),
                  "terminal": ()}
        self.data = {k: torch.zeros(num_tasks, 0, *shapes[k], device=self.device)
                     for k in self.FIELDS}

    @property
    def length(self) -> int:
        """Allocated transitions per task (at most ``capacity``)."""
        return self.data["obs"].shape[1]

    def _reserve(self, n: int) -> None:
        if n <= self.length:
            return
        new = min(self.capacity, max(n, 2 * self.length, 64))
        for k, v in self.data.items():
            pad = torch.zeros(v.shape[0], new - v.shape[1], *v.shape[2:], device=self.device)
            self.data[k] = torch.cat([v, pad], 1)

    def add(self, task: int, obs: np.ndarray, act: np.ndarray, reward: np.ndarray,
            next_obs: np.ndarray, terminal: np.ndarray) -> None:
        """Append one task's transitions (arrays with a leading transition dimension)."""
        values = {"obs": obs, "act": act, "reward": reward, "next_obs": next_obs,
                  "terminal": terminal}
        n = len(reward)
        if n == 0:
            return
        if n > self.capacity:
            values = {k: v[-self.capacity:] for k, v in values.items()}
            n = self.capacity
        self._reserve(min(self.capacity, int(self.size[task]) + n))
        idx = (self.pos[task] + torch.arange(n)) % self.capacity
        idx = idx.to(self.device)
        for k, v in values.items():
            self.data[k][task, idx] = torch.as_tensor(np.asarray(v), dtype=torch.float32,
                                                      device=self.device)
        self.pos[task] = (self.pos[task] + n) % self.capacity
        self.size[task] = min(int(self.size[task]) + n, self.capacity)

    def add_episode(self, task: int, episode: Episode) -> None:
        """Append the transitions of an :class:`~ghp_pyro.loop.Episode`."""
        if not len(episode):
            return
        terminal = np.zeros(len(episode), dtype=np.float32)
        terminal[-1] = float(episode.terminated)
        self.add(task, np.stack(episode.obs), np.stack(episode.act),
                 np.asarray(episode.reward), np.stack(episode.next_obs), terminal)

    def clear(self, task: int) -> None:
        """Forget a task's transitions."""
        self.size[task] = 0
        self.pos[task] = 0

    def sample(self, tasks: Tensor, n: int) -> dict[str, Tensor]:
        """``n`` transitions per task of ``tasks [M]``, uniformly with replacement: ``[M, n, ...]``.

        Draws from torch's global generator. Every task in ``tasks`` must hold data.
        """
        sizes = self.size[tasks]
        if bool((sizes == 0).any()):
            raise ValueError("sampling from an empty task buffer")
        idx = (torch.rand(len(tasks), n) * sizes[:, None]).long()
        t = tasks.to(self.device)[:, None]
        idx = idx.to(self.device)
        return {k: v[t, idx] for k, v in self.data.items()}

    def state_dict(self) -> dict[str, Any]:
        """Sizes, ring positions and the filled part of the storage (tensors only)."""
        used = int(self.size.max()) if self.num_tasks else 0
        return {"capacity": self.capacity, "size": self.size.clone(), "pos": self.pos.clone(),
                **{k: v[:, :used].cpu().clone() for k, v in self.data.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` of buffers of the same tasks and capacity."""
        if state["size"].shape != self.size.shape or state["capacity"] != self.capacity:
            raise CheckpointError("the checkpoint's buffers do not match the run's tasks")
        self.size, self.pos = state["size"].clone(), state["pos"].clone()
        for k in self.FIELDS:
            self.data[k] = state[k].to(self.device).clone()


def context_of(batch: dict[str, Tensor], use_next_obs: bool) -> Tensor:
    """Context rows ``[s, a, r(, s')]`` of a batch of transitions ``[..., N, ...]``."""
    parts = [batch["obs"], batch["act"], batch["reward"][..., None]]
    if use_next_obs:
        parts.append(batch["next_obs"])
    return torch.cat(parts, -1)


# ---------------------------------------------------------------------------------------------
# The learner


class PearlLearner:
    """The nets, their optimizers and the SAC + encoder update, batched over tasks.

    :param cfg: the run's configuration.
    :param obs_dim: observation size.
    :param act_dim: action size (actions in [-1, 1]).
    """

    def __init__(self, cfg: PearlConfig, obs_dim: int, act_dim: int) -> None:
        self.cfg, self.obs_dim, self.act_dim = cfg, obs_dim, act_dim
        L, h = cfg.latent_dim, cfg.hidden
        self.context_dim = obs_dim + act_dim + 1 + (obs_dim if cfg.use_next_obs_in_context else 0)
        self.encoder = ContextEncoder(self.context_dim, L, cfg.encoder_hidden)
        self.policy = TanhGaussianPolicy(obs_dim + L, act_dim, h)
        self.q1 = mlp([obs_dim + act_dim + L, *h, 1])
        self.q2 = mlp([obs_dim + act_dim + L, *h, 1])
        self.v = mlp([obs_dim + L, *h, 1])
        self.target_v = mlp([obs_dim + L, *h, 1])
        self.target_v.load_state_dict(self.v.state_dict())
        self.target_v.requires_grad_(False)
        self._target_params = list(self.target_v.parameters())
        self._v_params = list(self.v.parameters())
        self.device = torch.device(cfg.device)
        for net in self.nets.values():
            net.to(self.device)
        # Adam is per parameter: one optimizer per backward pass is the same as one per net.
        critic = [*self.encoder.parameters(), *self.q1.parameters(), *self.q2.parameters()]
        actor = [*self.v.parameters(), *self.policy.parameters()]
        fused = self.device.type in ("cpu", "cuda")
        self.optimizers = {
            "critic": torch.optim.Adam(critic, lr=cfg.lr, fused=fused),
            "actor": torch.optim.Adam(actor, lr=cfg.lr, fused=fused),
        }

    @property
    def nets(self) -> dict[str, nn.Module]:
        """Every net by name: ``encoder``, ``policy``, ``q1``, ``q2``, ``v``, ``target_v``."""
        return {"encoder": self.encoder, "policy": self.policy, "q1": self.q1, "q2": self.q2,
                "v": self.v, "target_v": self.target_v}

    # Inference and acting -------------------------------------------------------------------
    def prior(self) -> tuple[Tensor, Tensor]:
        """``(loc, var)`` of ``N(0, I)``, ``[latent_dim]`` each."""
        L = self.cfg.latent_dim
        return torch.zeros(L, device=self.device), torch.ones(L, device=self.device)

    @torch.no_grad()
    def posterior(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """``(loc, var)`` of ``q(z | c)`` for one task's context ``[N, context_dim]``."""
        if len(context) == 0:
            return self.prior()
        loc, var = self.encoder(context.to(self.device)[None])
        return loc[0], var[0]

    @staticmethod
    def sample_z(loc: Tensor, var: Tensor) -> Tensor:
        """One draw of ``z ~ N(loc, var)``."""
        return loc + var.sqrt() * torch.randn_like(loc)

    @torch.no_grad()
    def act(self, obs: np.ndarray, z: Tensor, deterministic: bool = False) -> np.ndarray:
        """An action for one observation under latent ``z``."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).reshape(1, -1)
        mean, log_std = self.policy(torch.cat([o, z.reshape(1, -1)], -1))
        u = mean if deterministic else mean + log_std.exp() * torch.randn_like(mean)
        return torch.tanh(u)[0].cpu().numpy()

    # Training ------------------------------------------------------------------------------
    def update(self, batch: dict[str, Tensor], context: Tensor) -> dict[str, Tensor]:
        """One gradient step on a meta-batch.

        :param batch: RL transitions ``[M, B, ...]`` (keys of :attr:`TaskBuffers.FIELDS`).
        :param context: context transitions ``[M, N, context_dim]`` of the same ``M`` tasks.
        :returns: detached losses: ``q_loss``, ``v_loss``, ``policy_loss``, ``kl``.
        """
        cfg = self.cfg
        M, B = batch["reward"].shape
        obs = batch["obs"].reshape(M * B, -1)
        act = batch["act"].reshape(M * B, -1)
        next_obs = batch["next_obs"].reshape(M * B, -1)
        reward = batch["reward"].reshape(M * B, 1)
        terminal = batch["terminal"].reshape(M * B, 1)

        loc, var = self.encoder(context)
        z_task = self.sample_z(loc, var)
        z = z_task[:, None, :].expand(M, B, cfg.latent_dim).reshape(M * B, -1)
        kl = kl_to_standard_normal(loc, var).sum()

        # Critic and encoder: the Bellman error of both Q nets, plus the KL.
        with torch.no_grad():
            target_v = self.target_v(torch.cat([next_obs, z], -1))
            q_target = cfg.reward_scale * reward + (1.0 - terminal) * cfg.discount * target_v
        sa_z = torch.cat([obs, act, z], -1)
        q_loss = (F.mse_loss(self.q1(sa_z), q_target) + F.mse_loss(self.q2(sa_z), q_target))
        self.optimizers["critic"].zero_grad(set_to_none=True)
        (q_loss + cfg.kl_weight * kl).backward()
        self.optimizers["critic"].step()

        # Policy and V see z detached, and the updated Q nets; their parameters are disjoint,
        # so one backward pass serves both losses.
        zd = z.detach()
        s_z = torch.cat([obs, zd], -1)
        new_act, log_pi, mean, log_std = self.policy.sample(s_z)
        self.q1.requires_grad_(False)
        self.q2.requires_grad_(False)
        try:
            new_sa_z = torch.cat([obs, new_act, zd], -1)
            min_q = torch.min(self.q1(new_sa_z), self.q2(new_sa_z))
        finally:
            self.q1.requires_grad_(True)
            self.q2.requires_grad_(True)
        v_loss = F.mse_loss(self.v(s_z), (min_q - log_pi).detach())
        policy_loss = ((log_pi - min_q).mean() + cfg.policy_mean_reg * (mean**2).mean()
                       + cfg.policy_std_reg * (log_std**2).mean())
        self.optimizers["actor"].zero_grad(set_to_none=True)
        (v_loss + policy_loss).backward()
        self.optimizers["actor"].step()
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._v_params, cfg.tau)
        return {"q_loss": q_loss.detach(), "v_loss": v_loss.detach(),
                "policy_loss": policy_loss.detach(), "kl": kl.detach()}

    def train(self, replay: TaskBuffers, context: TaskBuffers, steps: int) -> dict[str, float]:
        """``steps`` gradient steps on meta-batches drawn from the buffers; mean losses.

        Draws from torch's global generator (seed it first for a reproducible round).
        """
        cfg = self.cfg
        sums: dict[str, Tensor] = {}
        for _ in range(steps):
            tasks = torch.randint(replay.num_tasks, (cfg.meta_batch,))
            batch = replay.sample(tasks, cfg.batch_size)
            ctx = context_of(context.sample(tasks, cfg.context_batch),
                             cfg.use_next_obs_in_context)
            for k, v in self.update(batch, ctx).items():
                sums[k] = sums.get(k, 0.0) + v
        out = {k: float(v) / steps for k, v in sums.items()}
        bad = [k for k, v in out.items() if not math.isfinite(v)]
        if bad:
            from ghp_pyro.inference import NonFiniteLossError

            raise NonFiniteLossError(f"PEARL {', '.join(bad)} became non-finite")
        return out

    def state_dict(self) -> dict[str, Any]:
        """The nets' and optimizers' state dicts."""
        return {"nets": {k: v.state_dict() for k, v in self.nets.items()},
                "optimizers": {k: v.state_dict() for k, v in self.optimizers.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`; :class:`CheckpointError` when the sizes differ."""
        try:
            for k, net in self.nets.items():
                net.load_state_dict(state["nets"][k])
            for k, opt in self.optimizers.items():
                opt.load_state_dict(state["optimizers"][k])
        except (KeyError, RuntimeError, ValueError) as e:
            raise CheckpointError(f"the checkpoint's nets do not match the config: "
                                  f"{str(e).splitlines()[0]}") from e


# ---------------------------------------------------------------------------------------------
# Runs


def collection_plan(cfg: PearlConfig, iteration: int, num_tasks: int
                    ) -> list[tuple[int, list[str], bool]]:
    """The episodes of one iteration: ``(task index, phases, clear the encoder buffer first)``.

    Iteration 0 starts with ``initial_episodes`` prior-``z`` episodes on every task; then
    ``tasks_per_iteration`` tasks drawn with replacement (seeded by the iteration).
    """
    blocks: list[tuple[int, list[str], bool]] = []
    if iteration == 0:
        blocks += [(ti, ["initial"] * cfg.initial_episodes, False) for ti in range(num_tasks)]
    gen = torch.Generator().manual_seed(_seed(cfg, "tasks", iteration))
    phases = (["prior"] * cfg.prior_episodes + ["posterior"] * cfg.posterior_episodes
              + ["posterior_rl"] * cfg.extra_posterior_episodes)
    for ti in torch.randint(num_tasks, (cfg.tasks_per_iteration,), generator=gen).tolist():
        blocks.append((ti, list(phases), True))
    return blocks


@dataclass
class PearlRun:
    """A PEARL run: its config, directory, tasks, env, learner and buffers."""

    cfg: PearlConfig
    rd: RunDir
    family: TaskFamily
    tasks: list[Task]
    env: gym.Env
    learner: PearlLearner
    replay: TaskBuffers
    context: TaskBuffers

    @classmethod
    def create(cls, cfg: PearlConfig, run_dir: str | os.PathLike) -> PearlRun:
        """Fresh nets (seeded by the run seed) and empty buffers."""
        family = get_family(cfg.env)
        tasks = training_tasks(cfg, family)
        env = family.make_env(tasks[0])
        obs_dim, act_dim = env_dims(env)
        reseed(_seed(cfg, "init", 0))
        learner = PearlLearner(cfg, obs_dim, act_dim)
        replay = TaskBuffers(len(tasks), obs_dim, act_dim, cfg.buffer_size, cfg.device)
        context = TaskBuffers(len(tasks), obs_dim, act_dim, cfg.buffer_size, cfg.device)
        return cls(cfg, RunDir(run_dir), family, tasks, env, learner, replay, context)

    @classmethod
    def load(cls, run_dir: str | os.PathLike, device: str | None = None
             ) -> tuple[PearlRun, dict[str, Any]]:
        """The run in ``run_dir`` at its last checkpoint (on ``device``, default: its own), and
        the checkpoint's counters.

        :raises RunError: when ``run_dir`` holds no PEARL run.
        :raises CheckpointError: when its checkpoint is missing, unreadable or foreign.
        """
        rd = RunDir(run_dir)
        if not rd.config.exists():
            raise RunError(f"{rd.path} is not a run directory (no config.yaml)")
        if not is_pearl_run(rd.path):
            raise RunError(f"{rd.path} holds a GHP-MDP run, not a PEARL run")
        cfg = on_device(PearlConfig.load(rd.config), device, rd.path)
        run = cls.create(cfg, rd.path)
        state = load_checkpoint(rd.checkpoint)
        run.restore(state)
        return run, state

    def restore(self, state: dict[str, Any]) -> None:
        """Load nets, optimizers and buffers from a checkpoint of this config."""
        if state.get("algorithm") != ALGORITHM:
            raise CheckpointError(f"{self.rd.checkpoint} is not a PEARL checkpoint")
        if state.get("env") != self.cfg.env or state.get("tasks") != self.cfg.tasks:
            raise CheckpointError(
                f"{self.rd.checkpoint} belongs to {state.get('env')} ({state.get('tasks')} "
                f"tasks), not {self.cfg.env} ({self.cfg.tasks} tasks)")
        self.learner.load_state_dict(state["learner"])
        self.replay.load_state_dict(state["replay"])
        self.context.load_state_dict(state["context"])

    @functools.cached_property
    def oracle_config(self) -> ghp_config.Config | None:
        """The GHP config whose planner gives the oracle (cartpole only), or ``None``."""
        if self.cfg.oracle_preset is None or self.family.name != "cartpole-swingup":
            return None
        ocfg = ghp_config.preset(self.cfg.env, self.cfg.oracle_preset, seed=self.cfg.seed)
        ocfg.loop.episode_steps = self.cfg.episode_steps
        return ocfg

    def episode_line(self, index: int, phase: str, task: Task, episode: Episode,
                     total_before: int, wall: float, test: bool) -> dict[str, Any]:
        """A metrics line, with the oracle fraction where an oracle is known."""
        ocfg = self.oracle_config
        oracle = None
        if ocfg is not None:
            penalty = ocfg.adapt.done_penalty if test else ocfg.planner.done_penalty
            oracle = oracle_return(ocfg, self.env, task, penalty, self.rd.oracle)
        return {
            "episode": index, "phase": phase, "task": str(task),
            "return": round(episode.ret, 4), "oracle_fraction": _round(fraction(episode.ret,
                                                                                oracle)),
            "steps": len(episode), "total_steps": total_before + len(episode),
            "wall_s": round(wall, 3),
        }

    def context_posterior(self, task_index: int) -> tuple[Tensor, Tensor]:
        """``q(z | c)`` of ``context_batch`` transitions from the task's encoder buffer."""
        if int(self.context.size[task_index]) == 0:
            return self.learner.prior()
        batch = self.context.sample(torch.tensor([task_index]), self.cfg.context_batch)
        ctx = context_of(batch, self.cfg.use_next_obs_in_context)[0]
        return self.learner.posterior(ctx)

    def checkpoint(self, iteration: int, episode: int, total_steps: int, wall: float,
                   last_train: dict[str, float]) -> None:
        """Write the checkpoint of a completed iteration atomically."""
        save_checkpoint(self.rd.checkpoint, {
            "algorithm": ALGORITHM, "env": self.cfg.env, "tasks": self.cfg.tasks,
            "structure": self.cfg.structure, "iteration": iteration, "episode": episode,
            "total_steps": total_steps, "wall_s": wall, "learner": self.learner.state_dict(),
            "replay": self.replay.state_dict(), "context": self.context.state_dict(),
            "last_train": dict(last_train),
        })


def is_pearl_run(run_dir: str | os.PathLike) -> bool:
    """Whether ``run_dir`` holds a PEARL run (its config.yaml names structure ``pearl*``)."""
    path = Path(run_dir) / "config.yaml"
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return False
    return isinstance(data, dict) and str(data.get("structure", "")).startswith("pearl")


def fit_pearl(cfg: PearlConfig, run_dir: str | os.PathLike, resume: bool = False,
              progress: Progress | None = None) -> dict:
    """Train (or resume) PEARL on the run's tasks; returns the summary.

    Writes ``config.yaml``, ``metrics.jsonl`` (one line per episode), an atomic checkpoint
    after every iteration and ``summary.json``. A resumed fit reruns the interrupted iteration
    and cuts ``metrics.jsonl`` back to the checkpoint. ``progress`` advances once per iteration.

    :raises CheckpointError: on ``resume`` with a missing, unreadable or foreign checkpoint.
    :raises RunError: on ``resume`` of a directory holding another kind of run.
    """
    progress = progress or Progress()
    rd = RunDir(run_dir)
    if resume and rd.config.exists() and not is_pearl_run(rd.path):
        raise RunError(f"{rd.path} holds a GHP-MDP run, not a PEARL run")
    run = PearlRun.create(cfg, rd.path)
    start, done, total_steps, wall_before, last_train = 0, 0, 0, 0.0, {}
    if resume:
        state = load_checkpoint(rd.checkpoint)
        run.restore(state)
        start, done = int(state["iteration"]), int(state["episode"])
        total_steps, wall_before = int(state["total_steps"]), float(state["wall_s"])
        last_train = dict(state.get("last_train", {}))
        rd.write_metrics([m for m in rd.read_metrics() if m["episode"] < done])
    else:
        rd.path.mkdir(parents=True, exist_ok=True)
        cfg.save(rd.config)
        rd.write_metrics([])
    point_latest(rd.path)
    learner = run.learner
    t_start = time.perf_counter() - wall_before
    progress.start(cfg.iterations, start, f"pearl{'-wide' if cfg.tasks == 'wide' else ''}")
    try:
        for it in range(start, cfg.iterations):
            returns = []
            for ti, phases, clear in collection_plan(cfg, it, len(run.tasks)):
                if clear:
                    run.context.clear(ti)
                task = run.tasks[ti]
                for phase in phases:
                    seed = _seed(cfg, "episode", done)
                    reseed(seed)
                    if phase in ("initial", "prior"):
                        loc, var = learner.prior()
                    else:
                        loc, var = run.context_posterior(ti)
                    z = learner.sample_z(loc, var)
                    episode = run_episode(run.env, run.family, task,
                                          lambda o, z=z: learner.act(o, z),
                                          cfg.episode_steps, seed)
                    run.replay.add_episode(ti, episode)
                    if phase != "posterior_rl":
                        run.context.add_episode(ti, episode)
                    line = run.episode_line(done, phase, task, episode, total_steps,
                                            time.perf_counter() - t_start, test=False)
                    line["iteration"] = it
                    line.update(last_train)
                    total_steps = line["total_steps"]
                    rd.append_metric(line)
                    returns.append(line["return"])
                    done += 1
            reseed(_seed(cfg, "train", it))
            last_train = {k: round(v, 5) for k, v in
                          learner.train(run.replay, run.context, cfg.train_steps).items()}
            wall = time.perf_counter() - t_start
            run.checkpoint(it + 1, done, total_steps, wall, last_train)
            progress.advance({"iteration": it, "phase": "iteration",
                              "return": float(np.mean(returns)) if returns else float("nan"),
                              **last_train})
    finally:
        progress.close()
    return summarize_pearl(cfg, rd, total_steps, time.perf_counter() - t_start)


def summarize_pearl(cfg: PearlConfig, rd: RunDir, total_steps: int, wall: float) -> dict:
    """``summary.json``: the training tasks' return, each task's last posterior-``z`` episode.

    Keeps the ``weak`` and ``holdout`` entries an evaluation wrote before.
    """
    metrics = rd.read_metrics()
    last: dict[str, dict] = {}
    for m in metrics:
        if m["phase"] in ("posterior", "posterior_rl"):
            last[m["task"]] = m
    if not last:  # no posterior episodes yet: each task's last episode
        last = {m["task"]: m for m in metrics}
    return write_summary(rd, {
        "env": cfg.env, "structure": cfg.structure, "seed": cfg.seed, "preset": cfg.preset,
        "tasks": cfg.tasks, "total_steps": total_steps, "wall_s": round(wall, 2),
        "threads": torch.get_num_threads(),
        "iterations": max([m.get("iteration", -1) for m in metrics], default=-1) + 1,
        "versions": versions(),
    }, list(last.values()))


def adapt_pearl(run: PearlRun, split: str = "holdout", episodes: int | None = None,
                progress: Progress | None = None, out_name: str | None = None) -> dict:
    """PEARL's test protocol on each task of ``split`` (a split name or one task string).

    Per task: ``exploration_episodes`` episodes with ``z`` from the prior, then ``z`` drawn
    from ``q(z | c)`` of every transition collected in the task so far, re-inferred after each
    episode; nets frozen. Writes ``adapt/<out_name or split>/metrics.jsonl`` and
    ``summary.json`` in the shape of :func:`ghp_pyro.loop.adapt`.
    """
    progress = progress or Progress()
    cfg, family, learner = run.cfg, run.family, run.learner
    tasks = family.resolve_tasks(split, cfg.split_seed)
    episodes = cfg.eval_episodes if episodes is None else episodes
    if episodes < 1:
        raise RunError(f"episodes must be at least 1, not {episodes}")
    out = run.rd.adapt_dir(out_name or family.canonical_spec(split))
    out.mkdir(parents=True, exist_ok=True)
    metrics_path = out / "metrics.jsonl"
    run.rd.write_metrics([], metrics_path)
    lines: list[dict] = []
    total_steps, t0 = 0, time.perf_counter()
    progress.start(len(tasks) * episodes, 0, f"pearl {split}")
    try:
        for ti, task in enumerate(tasks):
            seen: list[Tensor] = []
            for ep in range(episodes):
                seed = seed_for(cfg, "adapt", ti * 1000 + ep)  # type: ignore[arg-type]
                reseed(seed)
                use_posterior = ep >= cfg.exploration_episodes and bool(seen)
                context = torch.cat(seen) if seen else torch.zeros(0, learner.context_dim)
                loc, var = learner.posterior(context) if use_posterior else learner.prior()
                z = learner.sample_z(loc, var)
                episode = run_episode(
                    run.env, family, task,
                    lambda o, z=z: learner.act(o, z, deterministic=cfg.eval_deterministic),
                    cfg.episode_steps, seed)
                if len(episode):
                    seen.append(context_of({
                        "obs": torch.as_tensor(np.stack(episode.obs), dtype=torch.float32),
                        "act": torch.as_tensor(np.stack(episode.act), dtype=torch.float32),
                        "reward": torch.as_tensor(episode.reward, dtype=torch.float32),
                        "next_obs": torch.as_tensor(np.stack(episode.next_obs),
                                                    dtype=torch.float32),
                    }, cfg.use_next_obs_in_context))
                line = run.episode_line(ep, "adapt", task, episode, total_steps,
                                        time.perf_counter() - t0, test=True)
                line["z_source"] = "posterior" if use_posterior else "prior"
                line["context_transitions"] = len(context)
                line["posterior"] = {"z": [loc.cpu().tolist(), var.sqrt().cpu().tolist()]}
                total_steps = line["total_steps"]
                lines.append(line)
                run.rd.append_metric(line, metrics_path)
                progress.advance(line)
    finally:
        progress.close()
    summary = summarize_adapt(cfg, split, lines)  # type: ignore[arg-type]
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def evaluate_pearl(run_dir: str | os.PathLike, episodes: int | None = None,
                   progress: Progress | None = None, device: str | None = None) -> dict:
    """Weak and strong generalization of a PEARL run: :func:`adapt_pearl` on ``weak`` and
    ``holdout``; writes ``evaluation.json`` and updates ``summary.json``, as
    :func:`ghp_pyro.loop.evaluate`.

    :param run_dir: the run directory of a :func:`fit_pearl`.
    :param episodes: test episodes per task (default: the config's ``eval_episodes``).
    :param device: where to run (default: the run's own device).
    :raises RunError: when ``run_dir`` holds no PEARL run.
    :raises CheckpointError: when its checkpoint is missing, unreadable or foreign.
    """
    run, _ = PearlRun.load(run_dir, device)
    cfg = run.cfg
    episodes = cfg.eval_episodes if episodes is None else episodes
    result: dict[str, Any] = {"env": cfg.env, "structure": cfg.structure, "seed": cfg.seed,
                              "episodes_per_task": episodes, "splits": {}}
    for split in ("weak", "holdout"):
        if not run.family.split(split, cfg.split_seed):
            continue
        result["splits"][split] = adapt_pearl(run, split, episodes, progress,
                                              out_name=f"eval_{split}")
    return record_evaluation(run.rd, result)


def _round(x: float | None, digits: int = 4) -> float | None:
    return None if x is None else round(x, digits)
