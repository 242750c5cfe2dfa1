"""Benchmark of one round of a fit: training, planning every training task, env steps.

One ``cpu``-preset round (by default of the structured model on cartpole-swingup) as
:func:`ghp_pyro.loop.fit` runs it: the random-policy episodes first (collected, not timed),
then the round's training (one SVI call per step, ``train.steps`` steps) and one planned episode
per training task, all tasks in lockstep. The episode's time is split into planning (the
agent's latents and CEM step), env steps and the rest (recording, Python); the planner's
GFLOP/s count ``2 x in x out`` per layer per row of every net evaluated, at the batched shape
of the round, against the roofline: the hidden layer's batched matmul at that shape.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
import pyro
import torch

from ghp_pyro.buffer import ReplayBuffer
from ghp_pyro.config import resolve, training_tasks
from ghp_pyro.envs.families import get_family
from ghp_pyro.episodes import env_dims, reseed, run_tasks, seed_for
from ghp_pyro.learners import make_learner
from ghp_pyro.machine import cpu_model
from ghp_pyro.provenance import versions


def _flop_per_row(net: torch.nn.Module) -> int:
    sizes = (net.input_dim + net.latent_dim, *net.hidden, 2 * net.output_dim)
    return sum(2 * i * o for i, o in zip(sizes[:-1], sizes[1:]))


def _roofline(members: int, rows: int, width: int, repeats: int = 20) -> float:
    """GFLOP/s of the hidden layer's batched matmul ``[E, rows, H] x [E, H, H]``."""
    x, w = torch.randn(members, rows, width), torch.randn(members, width, width) / width**0.5
    out = torch.empty(members, rows, width)
    torch.bmm(x, w, out=out)
    start = time.perf_counter()
    for _ in range(repeats):
        torch.bmm(x, w, out=out)
    return 2 * members * rows * width * width * repeats / (time.perf_counter() - start) / 1e9


def bench_fit(env: str = "cartpole-swingup", structure: str = "structured",
              preset_name: str = "cpu", seed: int = 0,
              sets: dict[str, Any] | None = None) -> dict[str, Any]:
    """Time one round of a fit of ``structure`` on ``env`` at ``preset_name``.

    :param sets: settings over the preset's, as ``fit --set`` takes them
        (:func:`~ghp_pyro.config.parse_sets`), e.g. ``{"train": {"steps": 500}}``.

    :return: ``train_s``, ``plan_s``, ``env_s``, ``other_s``, ``round_s`` (their sum),
        ``tasks``, ``tasks_per_s`` (planned episodes per second of the round), ``env_steps``,
        ``planning_steps`` (lockstep calls), ``planner_gflop_per_s``, ``roofline_gflop_per_s``
        and ``roofline_fraction`` at the batched shape, and the machine.
    """
    cfg = resolve(env, preset_name, None, sets, structure=structure, seed=seed)
    pyro.clear_param_store()
    family = get_family(cfg.env)
    tasks = training_tasks(cfg, family)
    envs = [family.make_env(t) for t in tasks]
    reseed(seed_for(cfg, "init", 0))
    learner = make_learner(cfg, family, tasks, *env_dims(envs[0]))
    buffer = ReplayBuffer(family, tasks)
    for rep in range(cfg.loop.random_episodes):
        first = rep * len(tasks)
        seeds = [seed_for(cfg, "episode", first + i) for i in range(len(tasks))]
        for task, episode in zip(tasks, run_tasks(envs, family, tasks, None,
                                                  cfg.loop.episode_steps, seeds)):
            episode.add_to(buffer, task)
    load_before = os.getloadavg()[0]

    start = time.perf_counter()
    learner.train(buffer, 0)
    train_s = time.perf_counter() - start

    agent = learner.agent(envs[0], "train")
    agent.reset()
    policy = learner.policy(agent, tasks)
    plan_s, calls, rows_planned = 0.0, 0, 0

    def timed_policy(obs: np.ndarray, active: list[int]) -> np.ndarray:
        nonlocal plan_s, calls, rows_planned
        t0 = time.perf_counter()
        actions = policy(obs, active)
        plan_s += time.perf_counter() - t0
        calls += 1
        rows_planned += len(active)
        return actions

    env_s = 0.0
    for e in envs:  # time each env's step where it is called
        inner = e.step

        def step(action, inner=inner):
            nonlocal env_s
            t0 = time.perf_counter()
            out = inner(action)
            env_s += time.perf_counter() - t0
            return out

        e.step = step
    first = cfg.loop.random_episodes * len(tasks)
    reseed(seed_for(cfg, "episode", first))
    start = time.perf_counter()
    episodes = run_tasks(envs, family, tasks, timed_policy, cfg.loop.episode_steps,
                         [seed_for(cfg, "episode", first + i) for i in range(len(tasks))])
    episode_s = time.perf_counter() - start
    load_after = os.getloadavg()[0]

    p = cfg.planner
    structure_ = learner.structures[0]
    flop_per_model_step = _flop_per_row(structure_.dynamics) + _flop_per_row(structure_.reward)
    model_steps = rows_planned * p.population * p.particles * p.horizon * p.iterations
    planner_gflops = model_steps * flop_per_model_step / plan_s / 1e9
    e = cfg.model.ensemble_size
    members = e * len(tasks) if cfg.structure == "specialist" else e
    rows = (1 if cfg.structure == "specialist" else len(tasks)) * p.population * p.particles // e
    roof = _roofline(members, rows, max(cfg.model.dynamics_hidden))
    round_s = train_s + episode_s
    steps = cfg.train.steps
    if cfg.structure == "specialist":  # each task's model takes its own steps
        steps = len(tasks) * (cfg.train.specialist_steps or steps)
    return {
        "env": cfg.env, "structure": cfg.structure, "preset": cfg.preset, "seed": seed,
        "tasks": len(tasks), "episode_steps": cfg.loop.episode_steps,
        "train_steps": steps, "settings": sets or {},
        "train_s": train_s, "plan_s": plan_s, "env_s": env_s,
        "other_s": episode_s - plan_s - env_s, "round_s": round_s,
        "tasks_per_s": len(tasks) / round_s,
        "env_steps": sum(len(ep) for ep in episodes), "planning_steps": calls,
        "train_ms_per_step": 1000 * train_s / steps,
        "plan_ms_per_step": 1000 * plan_s / max(1, calls),
        "planner_gflop_per_s": planner_gflops,
        "roofline_shape": [members, rows, max(cfg.model.dynamics_hidden),
                           max(cfg.model.dynamics_hidden)],
        "roofline_gflop_per_s": roof, "roofline_fraction": planner_gflops / roof,
        "threads": torch.get_num_threads(), "cpu": cpu_model(),
        "load_average_before": load_before, "load_average_after": load_after,
        "versions": versions(),
    }
