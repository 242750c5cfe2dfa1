"""A PEARL run: training (:func:`fit_pearl`) and the test protocol (:class:`PearlRun`, a
:class:`~ghp_pyro.evaluation.TestableRun`), after Rakelly et al., ICML 2019 (reference code:
katerakelly/oyster).

- Collection (:func:`collection_plan`): an initial pool per training task with ``z`` from the
  prior; then per iteration ``tasks_per_iteration`` tasks drawn with replacement, each with its
  encoder buffer cleared, then episodes with ``z`` from the prior (phase ``prior``, to the
  replay and encoder buffers), with ``z`` from the posterior (``posterior``, both buffers) and
  with ``z`` from the posterior that only feed the RL replay buffer (``posterior_rl``). A new
  ``z`` is drawn for every episode; the posterior comes from ``context_batch`` transitions of
  the task's encoder buffer. Then ``train_steps`` gradient steps (:class:`PearlLearner`).
- Test time (:meth:`PearlRun.adapt_task`): ``exploration_episodes`` episodes with ``z`` from
  the prior, then ``z`` drawn from the posterior of all the transitions collected in the task
  so far, re-inferred after every episode; actions are the policy's mean; nets frozen.

Every random draw is seeded from (run seed, purpose, index) (:func:`ghp_pyro.episodes.seed_for`),
and the checkpoint after every iteration holds the nets, optimizers and both buffers, so a
resumed run continues exactly where it stopped.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from ghp_pyro import config as ghp_config
from ghp_pyro import oracle
from ghp_pyro.baselines.pearl.buffers import TaskBuffers, context_of
from ghp_pyro.baselines.pearl.config import KIND, PearlConfig
from ghp_pyro.baselines.pearl.learner import PearlLearner
from ghp_pyro.checkpoint import (
    CheckpointError,
    load_checkpoint,
    missing_keys,
    save_checkpoint,
)
from ghp_pyro.envs.families import Task, TaskFamily
from ghp_pyro.episodes import (
    Episode,
    Progress,
    adapt_episode_index,
    env_dims,
    reseed,
    run_episode,
    seed_for,
)
from ghp_pyro.evaluation import TestableRun, TestClock
from ghp_pyro.provenance import provenance, versions
from ghp_pyro.run_dir import (
    RunDir,
    RunError,
    keep_family,
    on_device,
    point_latest,
    run_family,
)
from ghp_pyro.summaries import write_summary

#: The phases of training episodes, in the order an iteration collects them.
PHASES = ("initial", "prior", "posterior", "posterior_rl")
#: The ``algorithm`` a PEARL checkpoint names.
ALGORITHM = "pearl"
#: What a PEARL checkpoint holds (:meth:`PearlRun.checkpoint`).
CHECKPOINT_KEYS = ("algorithm", "env", "tasks", "structure", "iteration", "episode",
                   "total_steps", "wall_s", "learner", "replay", "context")


def training_tasks(cfg: PearlConfig, family: TaskFamily) -> list[Task]:
    """The tasks a run trains on: the family's ``train`` or ``wide`` split."""
    return family.split(cfg.tasks, cfg.split_seed)


def collection_plan(cfg: PearlConfig, iteration: int, num_tasks: int
                    ) -> list[tuple[int, list[str], bool]]:
    """The episodes of one iteration: ``(task index, phases, clear the encoder buffer first)``.

    Iteration 0 starts with ``initial_episodes`` prior-``z`` episodes on every task; then
    ``tasks_per_iteration`` tasks drawn with replacement (seeded by the iteration).
    """
    blocks: list[tuple[int, list[str], bool]] = []
    if iteration == 0:
        blocks += [(ti, ["initial"] * cfg.initial_episodes, False) for ti in range(num_tasks)]
    gen = torch.Generator().manual_seed(seed_for(cfg, "tasks", iteration))
    phases = (["prior"] * cfg.prior_episodes + ["posterior"] * cfg.posterior_episodes
              + ["posterior_rl"] * cfg.extra_posterior_episodes)
    for ti in torch.randint(num_tasks, (cfg.tasks_per_iteration,), generator=gen).tolist():
        blocks.append((ti, list(phases), True))
    return blocks


def buffer_posterior(learner: PearlLearner, context: TaskBuffers, task_index: int,
                     cfg: PearlConfig) -> tuple[Tensor, Tensor]:
    """``q(z | c)`` of ``context_batch`` transitions from a task's encoder buffer (the prior
    when it is empty): the ``z`` of a training episode with ``z`` from the posterior."""
    if int(context.size[task_index]) == 0:
        return learner.prior()
    batch = context.sample(torch.tensor([task_index]), cfg.context_batch)
    return learner.posterior(context_of(batch, cfg.use_next_obs_in_context)[0])


def is_pearl_run(run_dir: str | os.PathLike) -> bool:
    """Whether ``run_dir`` holds a PEARL run (its ``config.yaml`` says ``kind: pearl``)."""
    return RunDir(run_dir).kind == KIND


@dataclass
class PearlRun(TestableRun):
    """A PEARL run: its config, directory, tasks, env, learner and buffers.

    As a :class:`~ghp_pyro.evaluation.TestableRun` it has ``adapt(split, episodes, progress,
    out_name)`` and ``evaluate(episodes, progress)``, with PEARL's test protocol per task.
    """

    cfg: PearlConfig
    rd: RunDir
    family: TaskFamily
    tasks: list[Task]
    env: gym.Env
    learner: PearlLearner
    replay: TaskBuffers
    context: TaskBuffers
    task_envs: dict[Task, gym.Env] = field(default_factory=dict)

    progress_name = "pearl"

    def env_of(self, task: Task) -> gym.Env:
        """The env an episode of ``task`` plays in: the shared one, which a registered env
        takes its task in at reset, or the task's own (a family's ``make_task_env``)."""
        if self.family.make_task_env is None:
            return self.env
        if task not in self.task_envs:
            self.task_envs[task] = self.family.make_env(task)
        return self.task_envs[task]

    @classmethod
    def create(cls, cfg: PearlConfig, family: TaskFamily, run_dir: str | os.PathLike
               ) -> PearlRun:
        """Fresh nets (seeded by the run seed) and empty buffers, on ``family``'s tasks."""
        tasks = training_tasks(cfg, family)
        env = family.make_env(tasks[0])
        obs_dim, act_dim = env_dims(env)
        reseed(seed_for(cfg, "init", 0))
        learner = PearlLearner(cfg, obs_dim, act_dim)
        replay = TaskBuffers(len(tasks), obs_dim, act_dim, cfg.buffer_size, cfg.device)
        context = TaskBuffers(len(tasks), obs_dim, act_dim, cfg.buffer_size, cfg.device)
        return cls(cfg, RunDir(run_dir), family, tasks, env, learner, replay, context)

    @classmethod
    def load(cls, run_dir: str | os.PathLike, device: str | None = None) -> PearlRun:
        """The run in ``run_dir`` at its last checkpoint (on ``device``, default: its own).

        Everything an evaluation reads or rewrites is checked here, before any episode: the
        config, ``summary.json`` and the checkpoint.

        :raises RunError: when ``run_dir`` holds no PEARL run, or its ``summary.json`` is
            unreadable (:meth:`restore`).
        :raises CheckpointError: when its checkpoint is missing, unreadable, foreign or lacks
            what a PEARL checkpoint holds.
        """
        rd = RunDir(run_dir)
        if not rd.config.exists():
            raise RunError(f"{rd.path} is not a run directory (no config.yaml)")
        if rd.kind != KIND:
            raise RunError(f"{rd.path} holds a GHP-MDP run, not a PEARL run")
        cfg = on_device(PearlConfig.load(rd.config), device, rd.path)
        run = cls.create(cfg, run_family(rd, cfg.env), rd.path)  # as its config.yaml names it
        run.restore(load_checkpoint(rd.checkpoint))
        return run

    def restore(self, state: dict[str, Any]) -> None:
        """Load nets, optimizers and buffers from a checkpoint of this config (of an
        evaluation or a resumed fit: both rewrite ``summary.json``, checked here too).

        :raises CheckpointError: in one line naming the file, when the checkpoint is not
            PEARL's (a fit's copied in), lacks what a PEARL checkpoint holds, or belongs to
            another family, task set or size of nets or buffers.
        :raises RunError: when the run's ``summary.json`` is unreadable.
        """
        path = self.rd.checkpoint
        if state.get("algorithm") != ALGORITHM:
            fit = " (a GHP-MDP fit's)" if "algorithm" not in state and "buffer" in state else ""
            raise CheckpointError(f"{path} is not a PEARL checkpoint{fit}")
        buffer_keys = ("capacity", "size", "pos", *TaskBuffers.FIELDS)
        missing = missing_keys(state, CHECKPOINT_KEYS, {"learner": ("nets", "optimizers"),
                                                        "replay": buffer_keys,
                                                        "context": buffer_keys})
        if missing:
            raise CheckpointError(f"{path} is not a complete PEARL checkpoint: it lacks "
                                  f"{', '.join(missing)}")
        if state.get("env") != self.cfg.env or state.get("tasks") != self.cfg.tasks:
            raise CheckpointError(
                f"{path} belongs to {state.get('env')} ({state.get('tasks')} "
                f"tasks), not {self.cfg.env} ({self.cfg.tasks} tasks)")
        try:
            self.learner.load_state_dict(state["learner"])
            self.replay.load_state_dict(state["replay"])
            self.context.load_state_dict(state["context"])
        except CheckpointError as e:  # name the file
            raise CheckpointError(f"{path}: {e}") from e
        self.rd.check_summary(f"ghp-pyro pearl --resume --run-dir {self.rd.path}")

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

    # Metric lines -------------------------------------------------------------------------
    @functools.cached_property
    def oracle_config(self) -> ghp_config.Config | None:
        """The GHP config whose planner gives the oracle, or ``None`` (no oracle preset, or a
        family whose model is not known)."""
        if self.cfg.oracle_preset is None or not self.family.has_known_model:
            return None
        ocfg = ghp_config.preset(self.cfg.env, self.cfg.oracle_preset, seed=self.cfg.seed)
        ocfg.loop.episode_steps = self.cfg.episode_steps  # the oracle plays PEARL's episodes
        return ocfg

    def episode_line(self, index: int, phase: str, task: Task, episode: Episode,
                     total_before: int, wall: float, planning_phase: str,
                     start_seed: int | None = None) -> dict[str, Any]:
        """A metrics line, with the oracle fraction where an oracle is known.

        :param planning_phase: ``train`` or ``test``: the oracle's planner settings.
        :param start_seed: the seed the episode's env was reset with, where its oracle starts
            from the same state (the test episodes); ``None``: the task's one oracle (the
            training episodes, collected one at a time: an oracle each would cost one more
            planned episode per episode collected).
        """
        ocfg = self.oracle_config
        score = (None if ocfg is None
                 else oracle.oracle_return(ocfg, self.family, self.env, task, planning_phase,
                                            self.rd.oracle, start_seed))
        return oracle.episode_line(index, phase, task, episode, total_before, wall, score)

    # Training -----------------------------------------------------------------------------
    def context_posterior(self, task_index: int) -> tuple[Tensor, Tensor]:
        """``q(z | c)`` of ``context_batch`` transitions from the task's encoder buffer."""
        return buffer_posterior(self.learner, self.context, task_index, self.cfg)

    def collect(self, task_index: int, phase: str, seed: int) -> Episode:
        """One training episode of ``phase`` on a training task, added to its buffers."""
        reseed(seed)
        learner = self.learner
        if phase in ("initial", "prior"):
            loc, var = learner.prior()
        else:
            loc, var = self.context_posterior(task_index)
        z = learner.sample_z(loc, var)
        episode = run_episode(self.env_of(self.tasks[task_index]), self.family,
                              self.tasks[task_index],
                              lambda o: learner.act(o, z), self.cfg.episode_steps, seed)
        self.replay.add_episode(task_index, episode)
        if phase != "posterior_rl":
            self.context.add_episode(task_index, episode)
        return episode

    # Test time (TestableRun) --------------------------------------------------------------
    def test_episodes(self, evaluation: bool) -> int:
        """``eval_episodes``, for an adaptation and an evaluation alike."""
        return self.cfg.eval_episodes

    def adapt_task(self, task_index: int, task: Task, episodes: int, clock: TestClock
                   ) -> Iterator[dict]:
        """PEARL's test protocol on one unseen task, one metrics line per episode.

        ``exploration_episodes`` episodes with ``z`` from the prior, then ``z`` drawn from
        ``q(z | c)`` of every transition collected in the task so far, re-inferred after each
        episode; nets frozen.
        """
        cfg, learner = self.cfg, self.learner
        seen: list[Tensor] = []
        for ep in range(episodes):
            seed = seed_for(cfg, "adapt", adapt_episode_index(task_index, ep))
            reseed(seed)
            use_posterior = ep >= cfg.exploration_episodes and bool(seen)
            context = torch.cat(seen) if seen else torch.zeros(0, learner.context_dim)
            loc, var = learner.posterior(context) if use_posterior else learner.prior()
            z = learner.sample_z(loc, var)
            episode = run_episode(
                self.env_of(task), self.family, task,
                lambda o, z=z: learner.act(o, z, deterministic=cfg.eval_deterministic),
                cfg.episode_steps, seed)
            if len(episode):
                seen.append(context_of(episode.tensors(), cfg.use_next_obs_in_context))
            line = self.episode_line(ep, "adapt", task, episode, clock.total_steps,
                                     clock.wall(), "test", start_seed=seed)
            line["z_source"] = "posterior" if use_posterior else "prior"
            line["context_transitions"] = len(context)
            line["posterior"] = {"z": [loc.cpu().tolist(), var.sqrt().cpu().tolist()]}
            yield line


def fit_pearl(cfg: PearlConfig, family: TaskFamily, run_dir: str | os.PathLike,
              resume: bool = False, progress: Progress | None = None) -> dict:
    """Train (or resume) PEARL on the run's tasks of ``family``; returns the summary.

    Writes ``config.yaml``, ``metrics.jsonl`` (one line per episode), an atomic checkpoint
    after every iteration and ``summary.json``. A resumed fit reruns the interrupted iteration
    and cuts ``metrics.jsonl`` back to the checkpoint. ``progress`` advances once per iteration.

    :raises CheckpointError: on ``resume`` with a missing, unreadable or foreign checkpoint.
    :raises RunError: on ``resume`` of a directory holding another kind of run.
    """
    progress = progress or Progress()
    rd = RunDir(run_dir)
    if resume and rd.config.exists() and rd.kind != KIND:
        raise RunError(f"{rd.path} holds a GHP-MDP run, not a PEARL run")
    run = PearlRun.create(cfg, family, rd.path)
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
        keep_family(rd, cfg.env)
        rd.write_metrics([])
    rd.remove_stale_temp_files()  # left by a kill between a temporary file and its rename
    point_latest(rd.path)
    t_start = time.perf_counter() - wall_before
    progress.start(cfg.iterations, start, cfg.structure)
    try:
        for it in range(start, cfg.iterations):
            returns = []
            for ti, phases, clear in collection_plan(cfg, it, len(run.tasks)):
                if clear:
                    run.context.clear(ti)
                for phase in phases:
                    episode = run.collect(ti, phase, seed_for(cfg, "episode", done))
                    line = run.episode_line(done, phase, run.tasks[ti], episode, total_steps,
                                            time.perf_counter() - t_start, "train")
                    line["iteration"] = it
                    line.update(last_train)  # the losses of the round before
                    total_steps = line["total_steps"]
                    rd.append_metric(line)
                    returns.append(line["return"])
                    done += 1
            reseed(seed_for(cfg, "train", it))
            last_train = {k: round(v, 5) for k, v in
                          run.learner.train(run.replay, run.context, cfg.train_steps).items()}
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
        "versions": versions(), **provenance(),
    }, list(last.values()))
