"""Algorithm 1 of the GHP-MDP paper: collect, train, plan.

Perez, Such, Karaletsos, AAAI 2020, Algorithm 1. A *fit* first collects random-policy data on
every training task, then runs rounds of: train nets and guide on all data so far, run one MPC
episode per training task (the planner's settings of the ``train`` phase: done penalty 0), add
its transitions to the replay buffer. Within a round the model is fixed, so the round's episodes
run in lockstep: one planning step plans every task still running. The checkpoint is written
atomically after every round and every draw is seeded from (run seed, purpose, index), so a
resumed fit reruns an interrupted round and ends exactly as an uninterrupted one. Test-time
adaptation is :mod:`ghp_pyro.adaptation`.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import pyro
import torch

from ghp_pyro.buffer import EpisodeStore, ReplayBuffer
from ghp_pyro.checkpoint import load_checkpoint, save_checkpoint
from ghp_pyro.config import Config, training_tasks
from ghp_pyro.diagnostics import model_optimism, round_diagnostics, rounded_floats
from ghp_pyro.envs.families import Task, TaskFamily
from ghp_pyro.episodes import Episode, Progress, env_dims, reseed, run_tasks, seed_for
from ghp_pyro.faults import crash_point
from ghp_pyro.files import write_text
from ghp_pyro.inference import member_nll, one_step_errors
from ghp_pyro.learners import Learner, check_fit_checkpoint, make_learner
from ghp_pyro.oracle import episode_line, oracle_returns
from ghp_pyro.provenance import provenance, versions
from ghp_pyro.run_dir import (
    RunDir,
    RunError,
    first_difference,
    keep_family,
    keep_structure,
    own_structure,
    point_latest,
)
from ghp_pyro.summaries import write_summary

#: What a fit's directory holds once it has a run in it.
RUN_FILES = ("checkpoint.pt", "metrics.jsonl", "summary.json", "evaluation.json")


class PlannedEpisode(NamedTuple):
    """One episode of a fit's schedule."""

    phase: str  # random or train
    task: Task
    round: int  # -1 for the random episodes


@dataclass(frozen=True)
class Batch:
    """Episodes of the schedule that run in lockstep, all of one phase and round.

    :param episodes: their indices in the schedule.
    :param starts_round: whether a training round starts with it (the model trains first).
    """

    episodes: range
    phase: str
    round: int
    tasks: list[Task]
    starts_round: bool


def schedule(cfg: Config, tasks: list[Task]) -> list[PlannedEpisode]:
    """Every episode of a fit: the random episodes (round -1), then the rounds."""
    plan = [PlannedEpisode("random", t, -1) for _ in range(cfg.loop.random_episodes)
            for t in tasks]
    plan += [PlannedEpisode("train", t, r) for r in range(cfg.loop.rounds) for t in tasks]
    return plan


def batches(plan: list[PlannedEpisode], start: int) -> list[Batch]:
    """The episodes of ``plan`` from ``start`` on, in the batches that run in lockstep: each
    pass of the random episodes over the tasks, and each round (a batch cut by ``start``, a
    resume of a checkpoint written mid-round by an older version, runs its remaining
    episodes)."""
    size = len({episode.task for episode in plan}) or 1
    out, at = [], start
    while at < len(plan):
        end = (at // size + 1) * size
        first = plan[at]
        starts_round = first.phase == "train" and (at == 0 or plan[at - 1].round != first.round)
        episodes = range(at, min(end, len(plan)))
        out.append(Batch(episodes, first.phase, first.round, [plan[i].task for i in episodes],
                         starts_round))
        at = end
    return out


# ---------------------------------------------------------------------------------------------
# Which fit a run directory holds, checked before anything runs


def interrupted_before_first_round(run_dir: str | os.PathLike) -> bool:
    """A fit's directory with nothing to keep: a config and metrics, no checkpoint, summary or
    evaluation (a fit killed before its first checkpoint)."""
    path = Path(run_dir)
    return ((path / "config.yaml").exists() and (path / "metrics.jsonl").exists()
            and not any((path / n).exists() for n in RUN_FILES if n != "metrics.jsonl"))


def check_new_run_dir(run_dir: str | os.PathLike) -> None:
    """A new fit's directory must hold no run (but one interrupted before its first round).

    :raises RunError: naming what it holds and how to continue it.
    """
    if interrupted_before_first_round(run_dir):
        return
    held = [n for n in RUN_FILES if (Path(run_dir) / n).exists()]
    if held:
        raise RunError(f"{run_dir} already holds a run ({', '.join(held)}); pass --resume "
                       "to continue it, or --run-dir for a new one")


def resume_config(run_dir: str | os.PathLike, given: dict[str, Any],
                  family: TaskFamily | None = None, config_file: str | None = None) -> Config:
    """The config of the fit in ``run_dir`` that ``--resume`` continues, checked against what
    the command was given.

    :param given: the settings given (``structure``, ``seed``, ``device``, ``preset``;
        ``None`` where not given), each of which must be the run's.
    :param family: the family given, which must be the run's.
    :param config_file: a YAML file given, which ``--resume`` refuses.
    :raises RunError: for a directory without a fit or a setting that is not the run's.
    """
    if not (Path(run_dir) / "config.yaml").exists():
        raise RunError(f"--resume: {run_dir} holds no run to resume")
    if RunDir(run_dir).kind == "pearl":
        raise RunError(f"--resume: {run_dir} holds a PEARL run, not a GHP-MDP run; continue "
                       f"it with: ghp-pyro pearl --resume --run-dir {run_dir}")
    cfg = Config.load(Path(run_dir) / "config.yaml")
    if family is not None and family.key != cfg.env:
        raise RunError(f"{run_dir} holds a run of {cfg.env}, not {family.key}")
    given = dict(given)
    structure = given.get("structure")
    if structure and structure.endswith(".py"):  # a path: as typed, or absolute
        same = (Path(structure).expanduser().resolve()
                == Path(cfg.structure).expanduser().resolve())
        given["structure"] = cfg.structure if same else structure
    given = {k: v for k, v in given.items() if v is not None}
    if diff := first_difference({k: getattr(cfg, k) for k in given}, given):
        key, saved, value = diff
        raise RunError(f"{run_dir} holds a run with {key} {saved}, not {value}; --resume "
                       "continues it as it was configured")
    if config_file is not None:
        raise RunError("--resume continues a run with its own config.yaml; drop --config")
    return cfg


def resume_state(cfg: Config, rd: RunDir) -> dict:
    """The checkpoint a fit of ``cfg`` in ``rd`` resumes from, checked before anything runs:
    a fit's checkpoint of the same family, with ``metrics.jsonl`` holding a line for each of
    its episodes (so that the resumed fit ends exactly as an uninterrupted one would).

    :raises CheckpointError: when the checkpoint is missing, unreadable or foreign.
    :raises RunError: when it belongs to another family or the metrics lost its episodes.
    """
    state = load_checkpoint(rd.checkpoint)
    check_fit_checkpoint(state, rd.checkpoint)
    if state.get("env") != cfg.env:
        raise RunError(f"{rd.path} holds a run of {state.get('env')}, not {cfg.env}")
    rd.check_summary(f"ghp-pyro fit --resume --run-dir {rd.path}")
    done = state["episode"]
    kept = [m["episode"] for m in rd.read_metrics() if m["episode"] < done]
    if kept != list(range(done)):
        raise RunError(f"{rd.metrics} holds {len(kept)} of the {done} episodes the checkpoint "
                       "has done (lost or cut); the fit cannot continue exactly: start it over "
                       "in a new --run-dir")
    return state


# ---------------------------------------------------------------------------------------------
# A fit, batch by batch


@dataclass
class FitState:
    """A fit in progress: its run, its learner and data, and how far it has come."""

    cfg: Config
    family: TaskFamily
    rd: RunDir
    tasks: list[Task]
    envs: dict[Task, Any]
    learner: Learner
    buffer: ReplayBuffer
    store: EpisodeStore
    stored: list = field(default_factory=list)  # the buffer's episode files, in order
    done: int = 0  # episodes of the schedule played and saved
    total_steps: int = 0
    wall_before: float = 0.0  # seconds of the fit before this process resumed it
    last_train: dict = field(default_factory=dict)  # the last round's training metrics
    agent: Any = None  # planning all training tasks in lockstep, kept between rounds

    @property
    def env(self):
        """The env of the first training task (spaces, planner bounds)."""
        return self.envs[self.tasks[0]]


def open_fit(cfg: Config, family: TaskFamily, rd: RunDir, resume: bool) -> FitState:
    """The fit of ``cfg`` in ``rd``: built, and, on ``resume``, restored from its checkpoint
    with ``metrics.jsonl`` cut back to it; else its directory started (``config.yaml``, the
    structure file it keeps, empty metrics)."""
    pyro.clear_param_store()
    tasks = training_tasks(cfg, family)
    envs = {task: family.make_env(task) for task in tasks}
    reseed(seed_for(cfg, "init", 0))
    built = own_structure(rd, cfg) if resume else cfg  # the run's own copy
    learner = make_learner(built, family, tasks, *env_dims(envs[tasks[0]]))
    state = FitState(cfg, family, rd, tasks, envs, learner, ReplayBuffer(family, tasks),
                     EpisodeStore(rd.transitions))
    if resume:
        saved = resume_state(cfg, rd)
        learner.restore(saved, rd.checkpoint)
        state.buffer, state.stored = state.store.load(family, saved["buffer"])
        state.done, state.total_steps = saved["episode"], saved["total_steps"]
        state.wall_before, state.last_train = saved["wall_s"], dict(saved.get("last_train", {}))
        rd.remove_stale_temp_files()
        rd.write_metrics([m for m in rd.read_metrics() if m["episode"] < state.done])
    else:
        rd.path.mkdir(parents=True, exist_ok=True)
        rd.remove_stale_temp_files()
        write_text(rd.config, cfg.to_yaml())  # atomically, as every file of a run
        keep_structure(rd, cfg.structure)
        keep_family(rd, cfg.env)
        rd.write_metrics([])
    return state


def play_batch(state: FitState, batch: Batch) -> list[Episode]:
    """The batch's episodes, played together: at random, or by the learner's agent after the
    round's training."""
    cfg = state.cfg
    if batch.starts_round:
        state.last_train = state.learner.train(state.buffer, batch.round)
    reseed(seed_for(cfg, "episode", batch.episodes[0]))
    policy = None
    if batch.phase == "train":
        state.agent = state.agent or state.learner.agent(state.env, "train")
        state.agent.reset()
        policy = state.learner.policy(state.agent, batch.tasks)
    return run_tasks([state.envs[t] for t in batch.tasks], state.family, batch.tasks, policy,
                     cfg.loop.episode_steps, [seed_for(cfg, "episode", i)
                                              for i in batch.episodes])


def score_batch(state: FitState, batch: Batch, episodes: list[Episode],
                clock: Callable[[], float]) -> list[dict]:
    """The batch's ``metrics.jsonl`` lines: each episode against the oracle's from the same
    start state and, in a round, the diagnostics of the model that planned it
    (:mod:`ghp_pyro.diagnostics`: its one-step error on the episode's transitions, which no
    training has seen yet, and its optimism) (``clock``: the fit's seconds so far, read once
    the oracle is known)."""
    cfg = state.cfg
    starts = [seed_for(cfg, "episode", i) for i in batch.episodes]  # as play_batch's
    oracles = oracle_returns(state.cfg, state.family, state.env, batch.tasks, "train",
                             state.rd.oracle, start_seeds=starts)
    wall = clock()
    lines, total_steps = [], state.total_steps
    for index, task, episode, oracle in zip(batch.episodes, batch.tasks, episodes, oracles):
        line = episode_line(index, batch.phase, task, episode, total_steps, wall, oracle)
        if batch.phase == "train":
            # The episode's transitions are held out from the model that planned it.
            structure = state.learner.structure_for(task)
            held_out = ReplayBuffer(state.family, structure.tasks)
            episode.add_to(held_out, task)
            nll = member_nll(structure, held_out)
            line.update(state.last_train, round=batch.round,
                        member_nll=[round(float(x), 4) for x in nll])
            line.update({f"heldout_{k}": rounded_floats(v)
                         for k, v in one_step_errors(structure, held_out).items()})
            slot = state.learner.tasks.index(task)
            line.update(model_optimism(state.agent.predicted_returns[slot], episode.reward,
                                       cfg.planner.horizon, episode.terminated) or {})
        total_steps = line["total_steps"]
        lines.append(line)
    return lines


def commit_batch(state: FitState, batch: Batch, episodes: list[Episode], lines: list[dict]
                 ) -> None:
    """The batch kept: lines first, then the episodes' transitions, then the checkpoint that
    lists them, so that a kill in between leaves lines the resume cuts away and a batch it
    reruns, never a completed round without its lines."""
    for line in lines:
        state.rd.append_metric(line)
        crash_point("episode-logged")
    for index, task, episode in zip(batch.episodes, batch.tasks, episodes):
        at = len(state.buffer)
        episode.add_to(state.buffer, task)
        if len(state.buffer) > at:
            state.stored.append(state.store.write(index, state.buffer, at))
    state.done, state.total_steps = batch.episodes[-1] + 1, lines[-1]["total_steps"]
    save_checkpoint(state.rd.checkpoint, {
        "env": state.cfg.env, "structure": state.cfg.structure, "episode": state.done,
        "total_steps": state.total_steps, "wall_s": lines[-1]["wall_s"],
        "learner": state.learner.state_dict(),
        "buffer": EpisodeStore.manifest(state.buffer, state.stored),
        "last_train": state.last_train,
    })


def fit(cfg: Config, family: TaskFamily, run_dir: str | os.PathLike, resume: bool = False,
        progress: Progress | None = None, tensorboard: bool = False) -> dict:
    """Run (or resume) Algorithm 1 with learning on ``family``; returns the summary.

    The episodes of a round run in lockstep (one planning step for all tasks); the checkpoint
    is written atomically after every round, so a resumed fit reruns an interrupted round and
    cuts ``metrics.jsonl`` back to the checkpoint. ``cfg.threads`` (where set) is torch's
    thread count for the fit.
    """
    if family.key != cfg.env:
        raise ValueError(f"the config is of {cfg.env}, the family {family.key}")
    progress = progress or Progress()
    rd = RunDir(run_dir)
    summary_writer = _summary_writer() if tensorboard else None  # before anything is written
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    state = open_fit(cfg, family, rd, resume)
    point_latest(rd.path)  # now, so that a fit still running or killed is the latest too
    writer = summary_writer(str(rd.path / "tensorboard")) if summary_writer else None
    plan = schedule(cfg, state.tasks)
    t_start = time.perf_counter() - state.wall_before
    progress.start(len(plan), state.done, "fit")
    try:
        for batch in batches(plan, state.done):
            episodes = play_batch(state, batch)
            lines = score_batch(state, batch, episodes, lambda: time.perf_counter() - t_start)
            commit_batch(state, batch, episodes, lines)
            for line in lines:
                if writer is not None:
                    writer.add_scalar(f"return/{line['phase']}", line["return"],
                                      line["total_steps"])
                progress.advance(line)
    finally:
        progress.close()
        if writer is not None:
            writer.close()
    return summarize_fit(cfg, rd, state.total_steps, time.perf_counter() - t_start)


def _summary_writer() -> type:
    """TensorBoard's ``SummaryWriter``, or a one-line error naming the extra to install."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as e:
        raise RunError("--tensorboard needs the tensorboard package: "
                       "pip install 'ghp-pyro[tensorboard]'") from e
    return SummaryWriter


def summarize_fit(cfg: Config, rd: RunDir, total_steps: int, wall: float) -> dict:
    """``summary.json`` of a fit: the last round's mean return and oracle fraction, and the
    models' diagnostics per round (:func:`~ghp_pyro.diagnostics.round_diagnostics`)."""
    metrics = rd.read_metrics()
    rounds = [m for m in metrics if m["phase"] == "train"]
    tasks = {m["task"] for m in metrics}
    last = rounds[-len(tasks):] if rounds else []
    return write_summary(rd, {
        "env": cfg.env, "structure": cfg.structure, "seed": cfg.seed, "preset": cfg.preset,
        "total_steps": total_steps, "wall_s": round(wall, 2),
        "threads": torch.get_num_threads(), "versions": versions(), **provenance(),
        "rounds": round_diagnostics(metrics),
    }, last)
