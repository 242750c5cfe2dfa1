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

import pyro
import torch

from ghp_pyro.buffer import EpisodeStore, ReplayBuffer
from ghp_pyro.checkpoint import load_checkpoint, save_checkpoint
from ghp_pyro.config import Config
from ghp_pyro.envs.families import Task, get_family
from ghp_pyro.episodes import Progress, env_dims, reseed, run_tasks, seed_for
from ghp_pyro.faults import crash_point
from ghp_pyro.inference import member_nll
from ghp_pyro.learners import check_fit_checkpoint, make_learner
from ghp_pyro.oracle import episode_line, oracle_returns
from ghp_pyro.runs import (
    RunDir,
    RunError,
    keep_structure,
    own_structure,
    point_latest,
    provenance,
    versions,
    write_summary,
    write_text,
)


def schedule(cfg: Config, tasks: list[Task]) -> list[tuple[str, Task, int]]:
    """Every episode of a fit: ``(phase, task, round)``; round -1 for random episodes."""
    plan = [("random", t, -1) for _ in range(cfg.loop.random_episodes) for t in tasks]
    plan += [("train", t, r) for r in range(cfg.loop.rounds) for t in tasks]
    return plan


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


def batches(plan: list[tuple[str, Task, int]], start: int) -> list[range]:
    """The episodes of ``plan`` from ``start`` on, in the batches that run in lockstep: each
    pass of the random episodes over the tasks, and each round (a batch cut by ``start``, a
    resume of a checkpoint written mid-round by an older version, runs its remaining
    episodes)."""
    size = len({task for _, task, _ in plan}) or 1
    out, at = [], start
    while at < len(plan):
        end = (at // size + 1) * size
        out.append(range(at, min(end, len(plan))))
        at = end
    return out


def fit(cfg: Config, run_dir: str | os.PathLike, resume: bool = False,
        progress: Progress | None = None, tensorboard: bool = False) -> dict:
    """Run (or resume) Algorithm 1 with learning; returns the summary.

    The episodes of a round run in lockstep (one planning step for all tasks); the checkpoint
    is written atomically after every round, so a resumed fit reruns an interrupted round and
    cuts ``metrics.jsonl`` back to the checkpoint. ``cfg.threads`` (where set) is torch's
    thread count for the fit.
    """
    progress = progress or Progress()
    rd = RunDir(run_dir)
    summary_writer = _summary_writer() if tensorboard else None  # before anything is written
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    pyro.clear_param_store()
    family = get_family(cfg.env)
    tasks = family.split("train", cfg.split_seed)
    envs = {task: family.make_env(task) for task in tasks}
    env = envs[tasks[0]]
    reseed(seed_for(cfg, "init", 0))
    built = own_structure(rd, cfg) if resume else cfg  # the run's own copy
    learner = make_learner(built, family, tasks, *env_dims(env))
    buffer = ReplayBuffer(family, tasks)
    store, stored = EpisodeStore(rd.transitions), []  # the buffer on disk, episode by episode
    done, total_steps, wall_before, last_train = 0, 0, 0.0, {}
    if resume:
        state = resume_state(cfg, rd)
        learner.restore(state, rd.checkpoint)
        buffer, stored = store.load(family, state["buffer"])
        done, total_steps = state["episode"], state["total_steps"]
        wall_before, last_train = state["wall_s"], dict(state.get("last_train", {}))
        rd.remove_stale_temp_files()
        rd.write_metrics([m for m in rd.read_metrics() if m["episode"] < done])
    else:
        rd.path.mkdir(parents=True, exist_ok=True)
        rd.remove_stale_temp_files()
        write_text(rd.config, cfg.to_yaml())  # atomically, as every file of a run
        keep_structure(rd, cfg.structure)
        rd.write_metrics([])
    point_latest(rd.path)  # now, so that a fit still running or killed is the latest too
    writer = summary_writer(str(rd.path / "tensorboard")) if summary_writer else None
    plan = schedule(cfg, tasks)
    agent = None  # planning all training tasks in lockstep, kept between rounds
    t_start = time.perf_counter() - wall_before
    progress.start(len(plan), done, "fit")
    try:
        for batch in batches(plan, done):
            phase, rnd = plan[batch[0]][0], plan[batch[0]][2]
            if phase == "train" and (batch[0] == 0 or plan[batch[0] - 1][2] != rnd):
                last_train = learner.train(buffer, seed_for(cfg, "train", rnd))
            reseed(seed_for(cfg, "episode", batch[0]))
            batch_tasks = [plan[i][1] for i in batch]
            policy = None
            if phase == "train":
                agent = agent or learner.agent(env, "train")
                agent.reset()
                policy = learner.policy(agent, batch_tasks)
            episodes = run_tasks([envs[t] for t in batch_tasks], family, batch_tasks, policy,
                                 cfg.loop.episode_steps, [seed_for(cfg, "episode", i)
                                                          for i in batch])
            oracles = oracle_returns(cfg, env, batch_tasks, "train", rd.oracle)
            wall = time.perf_counter() - t_start
            lines = []
            for index, task, episode, oracle in zip(batch, batch_tasks, episodes, oracles):
                line = episode_line(index, phase, task, episode, total_steps, wall, oracle)
                if phase == "train":
                    # The episode's transitions are held out from the model that planned it.
                    structure = learner.structure_for(task)
                    held_out = ReplayBuffer(family, structure.tasks)
                    episode.add_to(held_out, task)
                    nll = member_nll(structure, held_out)
                    line.update(last_train, member_nll=[round(float(x), 4) for x in nll])
                total_steps = line["total_steps"]
                lines.append(line)
            # Lines first, then the episodes' transitions, then the checkpoint that lists
            # them: a kill in between leaves lines the resume cuts away and a round it reruns,
            # never a completed round without its lines.
            for line in lines:
                rd.append_metric(line)
                crash_point("episode-logged")
            for index, task, episode in zip(batch, batch_tasks, episodes):
                at = len(buffer)
                episode.add_to(buffer, task)
                if len(buffer) > at:
                    stored.append(store.write(index, buffer, at))
            save_checkpoint(rd.checkpoint, {
                "env": cfg.env, "structure": cfg.structure, "episode": batch[-1] + 1,
                "total_steps": total_steps, "wall_s": lines[-1]["wall_s"],
                "learner": learner.state_dict(),
                "buffer": EpisodeStore.manifest(buffer, stored), "last_train": last_train,
            })
            for line in lines:
                if writer is not None:
                    writer.add_scalar(f"return/{line['phase']}", line["return"],
                                      line["total_steps"])
                progress.advance(line)
    finally:
        progress.close()
        if writer is not None:
            writer.close()
    return summarize_fit(cfg, rd, total_steps, time.perf_counter() - t_start)


def _summary_writer() -> type:
    """TensorBoard's ``SummaryWriter``, or a one-line error naming the extra to install."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as e:
        raise RunError("--tensorboard needs the tensorboard package: "
                       "pip install 'ghp-pyro[tensorboard]'") from e
    return SummaryWriter


def summarize_fit(cfg: Config, rd: RunDir, total_steps: int, wall: float) -> dict:
    """``summary.json`` of a fit: the last round's mean return and oracle fraction."""
    metrics = rd.read_metrics()
    rounds = [m for m in metrics if m["phase"] == "train"]
    tasks = {m["task"] for m in metrics}
    last = rounds[-len(tasks):] if rounds else []
    return write_summary(rd, {
        "env": cfg.env, "structure": cfg.structure, "seed": cfg.seed, "preset": cfg.preset,
        "total_steps": total_steps, "wall_s": round(wall, 2),
        "threads": torch.get_num_threads(), "versions": versions(), **provenance(),
    }, last)
