"""Algorithm 1 of the GHP-MDP paper end to end: collect, train, plan, adapt, evaluate.

Perez, Such, Karaletsos, AAAI 2020, Algorithm 1. A *fit* first collects random-policy data on
every training task, then runs rounds of: train nets and guide on all data so far, run one MPC
episode per training task (done penalty 0), add its transitions to the replay buffer. *Adapt*
runs the test-time protocol on unseen tasks: fresh test-task latents at the prior, nets frozen,
every ``every`` steps ``iterations`` SVI steps on the task's data so far at 5x the training
learning rate, done penalty -100; the posterior and data carry over between a task's episodes.

The Generalist is a structure without latents; the Specialist is the Generalist trained per
task on that task's data only, through the same loop and budget. Every random draw is seeded
from (run seed, episode), so a resumed run continues exactly where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pyro
import torch

import ghp_pyro
from ghp_pyro.buffer import Context, ReplayBuffer, task_context
from ghp_pyro.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from ghp_pyro.config import Config
from ghp_pyro.envs.cartpole import cartpole_dynamics, cartpole_reward
from ghp_pyro.envs.families import Task, TaskFamily, get_family
from ghp_pyro.inference import Adapter, Trainer, member_nll
from ghp_pyro.models import Generalist, load_structure
from ghp_pyro.planner import CEMPlanner, FunctionModel, LearnedModel
from ghp_pyro.structure import Structure

SPECIALIST = "specialist"


class RunError(ValueError):
    """A run directory that cannot be used as asked; one line naming the problem."""


def on_device(cfg: Any, device: str | None, run_dir: str | os.PathLike) -> Any:
    """A run's config moved to ``device`` (``None``: where it was configured), e.g. a run
    trained on a GPU evaluated on a laptop; a CUDA device this machine lacks is a RunError."""
    if device is not None:
        cfg = dataclasses.replace(cfg, device=device)
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise RunError(f"{run_dir} runs on cuda, which is not available here; valid: cpu "
                       "(--device cpu)")
    return cfg


# ---------------------------------------------------------------------------------------------
# Seeds: every draw is a function of (run seed, purpose, index), never of history.


def seed_for(cfg: Config, purpose: str, index: int) -> int:
    offsets = {"episode": 0, "train": 1, "adapt": 2, "oracle": 3, "init": 4}
    return (cfg.seed * 1_000_003 + offsets[purpose] * 100_003 + index) % (2**31)


def reseed(seed: int) -> None:
    pyro.set_rng_seed(seed)  # python, numpy and torch


# ---------------------------------------------------------------------------------------------
# Episodes


@dataclass
class Episode:
    """The transitions of one episode, and the env's ``info`` of each step."""

    obs: list[np.ndarray] = field(default_factory=list)
    act: list[np.ndarray] = field(default_factory=list)
    next_obs: list[np.ndarray] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)
    info: list[dict] = field(default_factory=list)
    terminated: bool = False

    @property
    def ret(self) -> float:
        return float(sum(self.reward))

    def __len__(self) -> int:
        return len(self.reward)

    def reward_parts(self) -> dict[str, float]:
        """The return split into the parts the env reports in ``info`` as ``reward_<part>``
        (the Ant envs: ``forward``, the velocity along the task's direction; ``ctrl``;
        ``survive``), summed over the episode; empty for an env that reports none."""
        names = [k for k in (self.info[0] if self.info else {}) if k.startswith("reward_")]
        return {k.removeprefix("reward_"): round(float(sum(i[k] for i in self.info)), 4)
                for k in names}

    def add_to(self, buffer: ReplayBuffer, task: Task) -> None:
        if len(self):
            buffer.add(task, np.stack(self.obs), np.stack(self.act), np.stack(self.next_obs),
                       np.asarray(self.reward))

    def tensors(self) -> dict[str, torch.Tensor]:
        """``obs``, ``act``, ``next_obs`` and ``reward`` as float32 tensors."""
        def f32(rows) -> torch.Tensor:
            return torch.as_tensor(np.asarray(rows), dtype=torch.float32)

        return {"obs": f32(np.stack(self.obs)), "act": f32(np.stack(self.act)),
                "next_obs": f32(np.stack(self.next_obs)), "reward": f32(self.reward)}


def play(
    env: gym.Env,
    policy: Callable[[np.ndarray], np.ndarray] | None,
    steps: int,
    seed: int,
    reset_options: dict | None = None,
    on_step: Callable[[Episode], None] | None = None,
) -> Episode:
    """One episode of at most ``steps`` steps; ``policy=None`` acts uniformly at random.

    :param reset_options: passed to ``env.reset`` (a family's task settings).
    :param on_step: called after every step with the episode so far.
    """
    obs, _ = env.reset(seed=seed, options=reset_options)
    env.action_space.seed(seed)
    episode = Episode()
    for _ in range(steps):
        action = env.action_space.sample() if policy is None else policy(obs)
        action = np.asarray(action, dtype=np.float32).reshape(env.action_space.shape)
        next_obs, reward, terminated, truncated, info = env.step(action)
        episode.obs.append(obs)
        episode.act.append(action)
        episode.next_obs.append(next_obs)
        episode.reward.append(float(reward))
        episode.info.append(info)
        if on_step is not None:
            on_step(episode)
        obs = next_obs
        if terminated or truncated:
            episode.terminated = bool(terminated)
            break
    return episode


def run_episode(
    env: gym.Env,
    family: TaskFamily,
    task: Task,
    policy: Callable[[np.ndarray], np.ndarray] | None,
    steps: int,
    seed: int,
    on_step: Callable[[Episode], None] | None = None,
) -> Episode:
    """One episode on ``task`` of ``family`` (see :func:`play`)."""
    return play(env, policy, steps, seed, family.env_task_kwargs(task), on_step)


# ---------------------------------------------------------------------------------------------
# Agents


class Agent:
    """A model acting on one task by MPC: per step, fresh guide latents for every particle.

    :param structure: the trained structure.
    :param planner: the planner, planning with ``structure``'s nets.
    :param context: the task's context (a training task's, or ``Context.test`` when adapting).
    """

    def __init__(self, structure: Structure, planner: CEMPlanner, context: Context) -> None:
        self.structure = structure
        self.planner = planner
        self.context = context

    def reset(self) -> None:
        self.planner.reset()

    def act(self, obs: np.ndarray) -> np.ndarray:
        latents = None
        if self.structure.has_latents:
            latents = self.structure.latents(self.context, self.planner.num_latent_samples)
        obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.planner.device)
        return self.planner.plan(obs_t, latents).cpu().numpy()


def make_planner(structure: Structure, env: gym.Env, cfg: Config, done_penalty: float
                 ) -> CEMPlanner:
    family = get_family(cfg.env)
    planner_cfg = dataclasses.replace(cfg.planner, done_penalty=done_penalty)
    model = LearnedModel(structure.dynamics, structure.reward)
    return CEMPlanner(
        model,
        torch.as_tensor(env.action_space.low, dtype=torch.float32),
        torch.as_tensor(env.action_space.high, dtype=torch.float32),
        planner_cfg,
        termination_fn=family.termination,
        device=cfg.device,
    )


# ---------------------------------------------------------------------------------------------
# The learner: one structure, or one Generalist per task (the Specialist)


class Learner:
    """The models of a run and their trainers.

    :param cfg: the run's configuration (``cfg.structure`` a name or a ``.py`` path).
    :param family: the task family.
    :param tasks: the training tasks.
    :param obs_dim: observation size.
    :param act_dim: action size.
    """

    def __init__(self, cfg: Config, family: TaskFamily, tasks: list[Task], obs_dim: int,
                 act_dim: int) -> None:
        self.cfg, self.family, self.tasks = cfg, family, list(tasks)
        self.specialist = cfg.structure == SPECIALIST
        if self.specialist:
            self.structures = [
                Generalist(family, [t], obs_dim, act_dim, cfg.model, name=f"specialist{i}")
                for i, t in enumerate(tasks)
            ]
        else:
            cls = load_structure(cfg.structure)
            self.structures = [cls(family, tasks, obs_dim, act_dim, cfg.model)]
        for s in self.structures:
            s.to(cfg.device)
        t = cfg.train
        self.trainers = [Trainer(s, t.lr, t.weight_decay, t.num_particles)
                         for s in self.structures]
        self._loaded_optim: list[dict[str, Any]] = [{} for _ in self.trainers]

    def structure_for(self, task: Task) -> Structure:
        return self.structures[self.tasks.index(task)] if self.specialist else self.structures[0]

    def context_for(self, task: Task) -> Context:
        if self.specialist:
            return task_context(self.family, [task], task)
        return task_context(self.family, self.tasks, task)

    def train(self, buffer: ReplayBuffer, seed: int) -> dict[str, float]:
        """One training round on all data so far (each specialist on its own task's)."""
        reseed(seed)
        gen = torch.Generator().manual_seed(seed)
        losses = []
        steps = self.cfg.train.steps
        if self.specialist and self.cfg.train.specialist_steps is not None:
            steps = self.cfg.train.specialist_steps
        for task, trainer in zip(self.tasks, self.trainers):
            data = buffer.of_task(task) if self.specialist else buffer
            out = trainer.fit(data, steps, self.cfg.train.batch_size, gen)
            losses.append(float(np.mean(out[-50:])))
            if not self.specialist:
                break
        return {"train_loss": float(np.mean(losses))}

    def state_dict(self) -> dict[str, Any]:
        # A loaded optimizer state waits in Pyro until the parameter's first step, and
        # get_state() leaves it out: a checkpoint written before the next training round
        # (a resumed fit's remaining episodes) would lose Adam's moments.
        optimizers = [{**pending, **t.optim.get_state()}
                      for pending, t in zip(self._loaded_optim, self.trainers, strict=True)]
        if any(None in opt for opt in optimizers):
            # Pyro names the state by the global store, which another run's load cleared.
            raise RunError("the global param store was cleared since this run last trained "
                           "(another run was loaded or fitted): its optimizer state has no "
                           "names to save; save a run before loading another")
        return {
            "structures": [s.state_dict() for s in self.structures],
            "optimizers": optimizers,
            "pyro_names": [s._pyro_name for s in self.structures],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for s, sd in zip(self.structures, state["structures"], strict=True):
            try:
                s.load_state_dict(sd)
            except RuntimeError as e:  # e.g. a structure file edited after the fit
                detail = " ".join(str(e).split("\n", 1)[-1].split())
                raise CheckpointError(
                    f"the checkpoint does not fit structure {self.cfg.structure} ({detail}); "
                    "was the structure changed after the fit?") from e
        # The optimizer's state is keyed by Pyro parameter names, which carry the structure's
        # name at save time; it may have another now (a name in use gets a suffix).
        saved = state.get("pyro_names", [s.base_name for s in self.structures])
        self._loaded_optim = [_renamed(opt, old, s._pyro_name) for s, opt, old
                              in zip(self.structures, state["optimizers"], saved, strict=True)]
        for t, opt in zip(self.trainers, self._loaded_optim, strict=True):
            t.optim.set_state(opt)


def _renamed(optim_state: dict[str, Any], old: str, new: str) -> dict[str, Any]:
    """``optim_state`` with the parameter-name prefix ``old.`` replaced by ``new.``."""
    if old == new:
        return optim_state
    return {new + k[len(old):] if isinstance(k, str) and k.startswith(old + ".") else k: v
            for k, v in optim_state.items()}


def env_dims(env: gym.Env) -> tuple[int, int]:
    return int(env.observation_space.shape[0]), int(env.action_space.shape[0])


# ---------------------------------------------------------------------------------------------
# The oracle: the same planner on the true cartpole model


def oracle_return(cfg: Config, env: gym.Env, task: Task, done_penalty: float,
                  cache_path: Path | None) -> float | None:
    """Return of the planner on ``task``'s true dynamics and reward (cartpole only), cached."""
    family = get_family(cfg.env)
    if family.name != "cartpole-swingup":
        return None
    key = f"{task}|{cfg.loop.episode_steps}|{done_penalty}"
    cache = json.loads(cache_path.read_text()) if cache_path and cache_path.exists() else {}
    if key in cache:
        return cache[key]
    eta = torch.tensor([task["action_scale"], task["pole_length"], task["goal_x"]])
    mode = env.unwrapped.reward_mode
    model = FunctionModel(
        lambda o, a, z: cartpole_dynamics(o, a, eta),
        lambda o, a, o2, z: cartpole_reward(o, a, o2, eta, mode=mode),
    )
    planner_cfg = dataclasses.replace(cfg.planner, done_penalty=done_penalty, particles=1)
    planner = CEMPlanner(model, torch.as_tensor(env.action_space.low),
                         torch.as_tensor(env.action_space.high), planner_cfg,
                         termination_fn=family.termination)
    seed = seed_for(cfg, "oracle", 0)
    reseed(seed)

    def act(obs):
        return planner.plan(torch.as_tensor(obs, dtype=torch.float32)).numpy()

    value = run_episode(env, family, task, act, cfg.loop.episode_steps, seed).ret
    if cache_path is not None:
        cache[key] = value
        tmp = cache_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(cache, indent=1))
        os.replace(tmp, cache_path)
    return value


def fraction(ret: float, oracle: float | None) -> float | None:
    # An oracle that scores nothing (a too-short episode) makes the ratio meaningless.
    if oracle is None or not math.isfinite(ret) or abs(oracle) < 1e-2:
        return None
    return ret / oracle


# ---------------------------------------------------------------------------------------------
# Run directories


class RunDir:
    """The files of one run."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    config = property(lambda self: self.path / "config.yaml")
    metrics = property(lambda self: self.path / "metrics.jsonl")
    checkpoint = property(lambda self: self.path / "checkpoint.pt")
    summary = property(lambda self: self.path / "summary.json")
    oracle = property(lambda self: self.path / "oracle.json")
    evaluation = property(lambda self: self.path / "evaluation.json")

    def adapt_dir(self, split: str) -> Path:
        return self.path / "adapt" / split.replace("=", "-").replace(",", "_")

    def read_metrics(self, path: Path | None = None) -> list[dict]:
        path = path or self.metrics
        if not path.exists():
            return []
        lines = []
        for line in path.read_text().splitlines():
            try:
                lines.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by a crash: everything after it is gone too
        return lines

    def write_metrics(self, lines: list[dict], path: Path | None = None) -> None:
        path = path or self.metrics
        tmp = path.with_suffix(".tmp")
        tmp.write_text("".join(json.dumps(x) + "\n" for x in lines))
        os.replace(tmp, path)

    def append_metric(self, line: dict, path: Path | None = None) -> None:
        with open(path or self.metrics, "a") as f:
            f.write(json.dumps(line) + "\n")
            f.flush()
            os.fsync(f.fileno())


def default_run_dir(cfg: Config, root: str | os.PathLike = "runs") -> Path:
    structure = Path(cfg.structure).stem if cfg.structure.endswith(".py") else cfg.structure
    return Path(root) / f"{cfg.env}_{structure}_seed{cfg.seed}"


def point_latest(run_dir: Path) -> None:
    """``latest`` beside ``run_dir`` -> ``run_dir`` (a relative symlink), unless a ``latest``
    there is something other than such a link: a user's file or directory is left alone."""
    latest = run_dir.parent / "latest"
    if latest.exists() and not latest.is_symlink():
        warnings.warn(f"{latest} is not a symlink; left as it is, not pointed at {run_dir.name}",
                      stacklevel=2)
        return
    try:
        if latest.is_symlink():
            latest.unlink()
        latest.symlink_to(run_dir.name)
    except OSError:
        pass


def versions() -> dict[str, str]:
    import gymnasium
    import mujoco

    return {"ghp_pyro": ghp_pyro.__version__, "pyro": pyro.__version__,
            "torch": torch.__version__, "gymnasium": gymnasium.__version__,
            "mujoco": mujoco.__version__}


# ---------------------------------------------------------------------------------------------
# Fit


@dataclass
class Progress:
    """Progress reporting hooks (the CLI passes tqdm bars; tests pass nothing)."""

    start: Callable[[int, int, str], None] = lambda total, done, desc: None
    advance: Callable[[dict], None] = lambda line: None
    close: Callable[[], None] = lambda: None


def schedule(cfg: Config, tasks: list[Task]) -> list[tuple[str, Task, int]]:
    """Every episode of a fit: ``(phase, task, round)``; round -1 for random episodes."""
    plan = [("random", t, -1) for _ in range(cfg.loop.random_episodes) for t in tasks]
    plan += [("train", t, r) for r in range(cfg.loop.rounds) for t in tasks]
    return plan


def fit(cfg: Config, run_dir: str | os.PathLike, resume: bool = False,
        progress: Progress | None = None, tensorboard: bool = False) -> dict:
    """Run (or resume) Algorithm 1 with learning; returns the summary.

    The checkpoint is written atomically after every episode; a resumed fit reruns the
    interrupted episode and cuts ``metrics.jsonl`` back to the checkpoint.
    """
    progress = progress or Progress()
    rd = RunDir(run_dir)
    pyro.clear_param_store()
    family = get_family(cfg.env)
    tasks = family.split("train", cfg.split_seed)
    env = family.make_env(tasks[0])
    obs_dim, act_dim = env_dims(env)
    reseed(seed_for(cfg, "init", 0))
    learner = Learner(cfg, family, tasks, obs_dim, act_dim)
    buffer = ReplayBuffer(family, tasks)
    done, total_steps, wall_before, last_train = 0, 0, 0.0, {}
    if resume:
        state = load_checkpoint(rd.checkpoint)
        if state.get("env") != cfg.env:
            raise RunError(f"{rd.path} holds a run of {state.get('env')}, not {cfg.env}")
        learner.load_state_dict(state["learner"])
        buffer = ReplayBuffer.from_state_dict(family, state["buffer"])
        done, total_steps = state["episode"], state["total_steps"]
        wall_before, last_train = state["wall_s"], dict(state.get("last_train", {}))
        rd.write_metrics([m for m in rd.read_metrics() if m["episode"] < done])
    else:
        rd.path.mkdir(parents=True, exist_ok=True)
        cfg.save(rd.config)
        rd.write_metrics([])
    point_latest(rd.path)  # now, so that a fit still running or killed is the latest too
    writer = _tensorboard(rd.path) if tensorboard else None
    plan = schedule(cfg, tasks)
    planners = {}
    t_start = time.perf_counter() - wall_before
    progress.start(len(plan), done, "fit")
    try:
        for index in range(done, len(plan)):
            phase, task, rnd = plan[index]
            if phase == "train" and (index == 0 or plan[index - 1][2] != rnd):
                last_train = learner.train(buffer, seed_for(cfg, "train", rnd))
            reseed(seed_for(cfg, "episode", index))
            structure = learner.structure_for(task)
            policy = None
            if phase == "train":
                key = id(structure)
                if key not in planners:
                    planners[key] = make_planner(structure, env, cfg, cfg.planner.done_penalty)
                agent = Agent(structure, planners[key], learner.context_for(task))
                agent.reset()
                policy = agent.act
            episode = run_episode(env, family, task, policy, cfg.loop.episode_steps,
                                  seed_for(cfg, "episode", index))
            line = _episode_line(cfg, env, rd, index, phase, task, episode, total_steps,
                                 time.perf_counter() - t_start, cfg.planner.done_penalty)
            if phase == "train":
                # The episode's transitions are held out from the model that planned it.
                held_out = ReplayBuffer(family, structure.tasks)
                episode.add_to(held_out, task)
                nll = member_nll(structure, held_out)
                line.update(last_train, member_nll=[round(float(x), 4) for x in nll])
            episode.add_to(buffer, task)
            total_steps = line["total_steps"]
            # The line first: a kill between the two leaves a line the resume cuts away and an
            # episode it reruns, never a completed episode without its line.
            rd.append_metric(line)
            save_checkpoint(rd.checkpoint, {
                "env": cfg.env, "structure": cfg.structure, "episode": index + 1,
                "total_steps": total_steps, "wall_s": line["wall_s"],
                "learner": learner.state_dict(), "buffer": buffer.state_dict(),
                "last_train": last_train,
            })
            if writer is not None:
                writer.add_scalar(f"return/{phase}", line["return"], total_steps)
            progress.advance(line)
    finally:
        progress.close()
        if writer is not None:
            writer.close()
    return summarize_fit(cfg, rd, total_steps, time.perf_counter() - t_start)


def _tensorboard(path: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as e:
        raise RunError("--tensorboard needs the tensorboard package: "
                       "pip install 'ghp-pyro[tensorboard]'") from e
    return SummaryWriter(str(path / "tensorboard"))


def _episode_line(cfg: Config, env: gym.Env, rd: RunDir, index: int, phase: str, task: Task,
                  episode: Episode, total_before: int, wall: float, done_penalty: float
                  ) -> dict:
    oracle = oracle_return(cfg, env, task, done_penalty, rd.oracle)
    line = {
        "episode": index, "phase": phase, "task": str(task), "return": round(episode.ret, 4),
        "oracle_fraction": _round(fraction(episode.ret, oracle)), "steps": len(episode),
        "total_steps": total_before + len(episode), "wall_s": round(wall, 3),
    }
    if parts := episode.reward_parts():
        line["reward_parts"] = parts  # e.g. how much of an Ant's return is walking
    return line


def _round(x: float | None, digits: int = 4) -> float | None:
    return None if x is None else round(x, digits)


def summarize_fit(cfg: Config, rd: RunDir, total_steps: int, wall: float) -> dict:
    metrics = rd.read_metrics()
    rounds = [m for m in metrics if m["phase"] == "train"]
    tasks = {m["task"] for m in metrics}
    last = rounds[-len(tasks):] if rounds else []
    return write_summary(rd, {
        "env": cfg.env, "structure": cfg.structure, "seed": cfg.seed, "preset": cfg.preset,
        "total_steps": total_steps, "wall_s": round(wall, 2),
        "threads": torch.get_num_threads(), "versions": versions(),
    }, last)


def write_summary(rd: RunDir, summary: dict, last: list[dict]) -> dict:
    """Write ``summary.json``: ``summary`` plus, as ``train``, the mean return and oracle
    fraction of ``last`` (each training task's latest episode), keeping the ``weak`` and
    ``holdout`` entries an evaluation wrote before."""
    summary = dict(summary, train={
        "return": _round(_mean([m["return"] for m in last])),
        "oracle_fraction": _round(_mean([m["oracle_fraction"] for m in last])),
    })
    previous = json.loads(rd.summary.read_text()) if rd.summary.exists() else {}
    for split in ("weak", "holdout"):
        if split in previous:
            summary[split] = previous[split]
    rd.summary.write_text(json.dumps(summary, indent=2))
    return summary


def _mean(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


# ---------------------------------------------------------------------------------------------
# Loading a run, adaptation and evaluation


@dataclass
class Run:
    """A trained run, loaded: its config, env, learner and directory."""

    cfg: Config
    rd: RunDir
    family: TaskFamily
    env: gym.Env
    learner: Learner

    @classmethod
    def load(cls, run_dir: str | os.PathLike, device: str | None = None) -> Run:
        """The run in ``run_dir`` at its last checkpoint, on ``device`` (default: its own)."""
        rd = RunDir(run_dir)
        if not rd.config.exists():
            raise RunError(f"{rd.path} is not a run directory (no config.yaml)")
        cfg = on_device(Config.load(rd.config), device, rd.path)
        state = load_checkpoint(rd.checkpoint)
        if state.get("env") != cfg.env:
            raise CheckpointError(f"{rd.checkpoint} belongs to env {state.get('env')}, "
                                  f"not {cfg.env}")
        pyro.clear_param_store()
        family = get_family(cfg.env)
        tasks = family.split("train", cfg.split_seed)
        env = family.make_env(tasks[0])
        learner = Learner(cfg, family, tasks, *env_dims(env))
        learner.load_state_dict(state["learner"])
        return cls(cfg, rd, family, env, learner)

    def agent(self, task: Task | None = None, done_penalty: float | None = None) -> Agent:
        """An agent for a training task, or (``task=None``) for the adapted test task."""
        penalty = self.cfg.adapt.done_penalty if done_penalty is None else done_penalty
        if task is None:
            structure = self.learner.structures[0]
            return Agent(structure, make_planner(structure, self.env, self.cfg, penalty),
                         Context.test(self.family))
        structure = self.learner.structure_for(task)
        return Agent(structure, make_planner(structure, self.env, self.cfg, penalty),
                     self.learner.context_for(task))


class TestTimeLearner:
    """What a run does on an unseen task: infer its latents, or (Specialist) learn from scratch.

    :param run: the trained run.
    :param task: the unseen task.
    """

    def __init__(self, run: Run, task: Task) -> None:
        self.run = run
        cfg = run.cfg
        self.lr = cfg.train.lr * cfg.adapt.lr_multiplier
        if run.learner.specialist:
            obs_dim, act_dim = env_dims(run.env)
            pyro.get_param_store().clear()  # the trained specialists are not used here
            self.structure = Generalist(run.family, [task], obs_dim, act_dim, cfg.model,
                                        name="specialist_test").to(cfg.device)
            self.trainer = Trainer(self.structure, self.lr, cfg.train.weight_decay,
                                   cfg.train.num_particles)
            self.context = task_context(run.family, [task], task)
        else:
            self.structure = run.learner.structures[0]
            self.adapter = Adapter(self.structure, self.lr, cfg.train.num_particles)
            self.context = Context.test(run.family)
        self.agent = Agent(self.structure,
                           make_planner(self.structure, run.env, cfg, cfg.adapt.done_penalty),
                           self.context)
        self.rounds = 0
        self.trace: list[dict[str, list]] = []  # the test latent's mean after each round

    def update(self, data: ReplayBuffer) -> None:
        """One round of test-time learning on the task's data so far."""
        it = self.run.cfg.adapt.iterations
        if self.run.learner.specialist:
            self.trainer.fit(data, it, self.run.cfg.train.batch_size)
        else:
            self.adapter.step(data, it, self.run.cfg.train.batch_size)
        self.rounds += 1
        snapshot = self.posterior()
        if snapshot:
            self.trace.append({site: loc for site, (loc, _) in snapshot.items()})

    def posterior(self) -> dict[str, list]:
        if self.run.learner.specialist or not self.structure.has_latents:
            return {}
        return {site: [loc[0].tolist(), scale[0].tolist()]
                for site, (loc, scale) in self.structure.posterior(test=True).items()}


def adapt(run: Run, split: str = "holdout", episodes: int | None = None,
          progress: Progress | None = None, out_name: str | None = None) -> dict:
    """Test-time inference on each task of ``split`` (a split name or one task string)."""
    progress = progress or Progress()
    cfg, family = run.cfg, run.family
    tasks = family.resolve_tasks(split, cfg.split_seed)
    episodes = cfg.adapt.episodes if episodes is None else episodes
    out = run.rd.adapt_dir(out_name or family.canonical_spec(split))
    out.mkdir(parents=True, exist_ok=True)
    metrics_path = out / "metrics.jsonl"
    run.rd.write_metrics([], metrics_path)
    lines, total_steps, t0 = [], 0, time.perf_counter()
    progress.start(len(tasks) * episodes, 0, f"adapt {split}")
    try:
        for ti, task in enumerate(tasks):
            reseed(seed_for(cfg, "adapt", ti * 1000 + 999))  # a Specialist's fresh weights
            learner = TestTimeLearner(run, task)
            data = ReplayBuffer(family, [task])
            for ep in range(episodes):
                seed = seed_for(cfg, "adapt", ti * 1000 + ep)
                reseed(seed)
                learner.agent.reset()

                def on_step(episode: Episode, data=data, task=task, learner=learner) -> None:
                    if len(episode) % cfg.adapt.every == 0:
                        so_far = data.copy()  # earlier episodes plus this one up to now
                        episode.add_to(so_far, task)
                        learner.update(so_far)

                episode = run_episode(run.env, family, task, learner.agent.act,
                                      cfg.loop.episode_steps, seed, on_step)
                episode.add_to(data, task)
                line = _episode_line(cfg, run.env, run.rd, ep, "adapt", task, episode,
                                     total_steps, time.perf_counter() - t0,
                                     cfg.adapt.done_penalty)
                line["adapt_rounds"] = learner.rounds
                line["posterior"] = learner.posterior()
                line["posterior_trace"], learner.trace = learner.trace, []
                total_steps = line["total_steps"]
                lines.append(line)
                run.rd.append_metric(line, metrics_path)
                progress.advance(line)
    finally:
        progress.close()
    summary = summarize_adapt(cfg, split, lines)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def summarize_adapt(cfg: Config, split: str, lines: list[dict]) -> dict:
    per_task: dict[str, dict] = {}
    for task in dict.fromkeys(m["task"] for m in lines):
        mine = [m for m in lines if m["task"] == task]
        per_task[task] = {
            "return": _round(_mean([m["return"] for m in mine])),
            "first_episode_return": mine[0]["return"],
            "oracle_fraction": _round(_mean([m["oracle_fraction"] for m in mine])),
        }
    return {
        "env": cfg.env, "structure": cfg.structure, "seed": cfg.seed, "split": split,
        "episodes_per_task": len(lines) // max(1, len(per_task)),
        "return": _round(_mean([t["return"] for t in per_task.values()])),
        "first_episode_return": _round(_mean([t["first_episode_return"]
                                              for t in per_task.values()])),
        "oracle_fraction": _round(_mean([t["oracle_fraction"] for t in per_task.values()])),
        "tasks": per_task,
    }


def evaluate(run: Run, episodes: int | None = None, progress: Progress | None = None) -> dict:
    """Weak and strong generalization: adaptation on the ``weak`` and ``holdout`` splits."""
    episodes = run.cfg.adapt.eval_episodes if episodes is None else episodes
    result = {"env": run.cfg.env, "structure": run.cfg.structure, "seed": run.cfg.seed,
              "episodes_per_task": episodes, "splits": {}}
    for split in ("weak", "holdout"):
        if not run.family.split(split, run.cfg.split_seed):
            continue
        result["splits"][split] = adapt(run, split, episodes, progress,
                                        out_name=f"eval_{split}")
    return record_evaluation(run.rd, result)


def record_evaluation(rd: RunDir, result: dict) -> dict:
    """Write ``evaluation.json`` and each split's returns into ``summary.json``."""
    rd.evaluation.write_text(json.dumps(result, indent=2))
    if rd.summary.exists():
        summary = json.loads(rd.summary.read_text())
        for split, s in result["splits"].items():
            summary[split] = {"return": s["return"], "oracle_fraction": s["oracle_fraction"],
                              "first_episode_return": s["first_episode_return"]}
        rd.summary.write_text(json.dumps(summary, indent=2))
    return result
