"""The oracle: the same CEM planner on a task's true model, where the family knows it
(:meth:`~ghp_pyro.envs.families.TaskFamily.known_model`; the cartpole), and the metric lines
of episodes scored against it (``oracle_fraction``: a return over the oracle's).
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import torch

from ghp_pyro.agents import done_penalty, planner_config
from ghp_pyro.config import Config
from ghp_pyro.envs.families import Task, get_family
from ghp_pyro.episodes import Episode, reseed, run_tasks, seed_for
from ghp_pyro.planning import CEMPlanner, FunctionModel
from ghp_pyro.runs import fraction, rounded, write_text


def oracle_returns(cfg: Config, env: gym.Env, tasks: list[Task], phase: str,
                   cache_path: Path | None) -> list[float | None]:
    """Returns of the planner, with the settings of ``phase``, on each task's true dynamics and
    reward; ``None`` where the family's model is not known. Cached in ``cache_path``; the
    tasks not cached yet are planned together, in lockstep."""
    family = get_family(cfg.env)
    if not family.has_known_model:
        return [None] * len(tasks)
    penalty = done_penalty(cfg, phase)

    def key(task: Task) -> str:
        return f"{task}|{cfg.loop.episode_steps}|{penalty}"

    cache = json.loads(cache_path.read_text()) if cache_path and cache_path.exists() else {}
    missing = list(dict.fromkeys(t for t in tasks if key(t) not in cache))
    if missing:
        planner = CEMPlanner(FunctionModel(*family.known_models(missing, env),
                                           num_tasks=len(missing)),
                             torch.as_tensor(env.action_space.low),
                             torch.as_tensor(env.action_space.high),
                             planner_config(cfg, phase, particles=1),
                             termination_fn=family.termination)
        seed = seed_for(cfg, "oracle", 0)
        reseed(seed)
        planner.reset(len(missing))

        def act(obs, active):
            return planner.plan_tasks(torch.as_tensor(obs, dtype=torch.float32),
                                      tasks=active).numpy()

        envs = [family.make_env(t) for t in missing]
        episodes = run_tasks(envs, family, missing, act, cfg.loop.episode_steps,
                             [seed] * len(missing))
        cache.update({key(t): e.ret for t, e in zip(missing, episodes)})
        if cache_path is not None:
            write_text(cache_path, json.dumps(cache, indent=1))
    return [cache[key(t)] for t in tasks]


def oracle_return(cfg: Config, env: gym.Env, task: Task, phase: str,
                  cache_path: Path | None) -> float | None:
    """:func:`oracle_returns` of one task."""
    return oracle_returns(cfg, env, [task], phase, cache_path)[0]


def episode_line(index: int, phase: str, task: Task, episode: Episode, total_before: int,
                 wall: float, oracle: float | None) -> dict:
    """The ``metrics.jsonl`` line of one episode: its return, scored against the ``oracle``'s
    return on the task (:func:`oracle_return`; ``None``: no oracle fraction)."""
    line = {
        "episode": index, "phase": phase, "task": str(task), "return": round(episode.ret, 4),
        "oracle_fraction": rounded(fraction(episode.ret, oracle)), "steps": len(episode),
        "total_steps": total_before + len(episode), "wall_s": round(wall, 3),
    }
    if parts := episode.reward_parts():
        line["reward_parts"] = parts  # e.g. how much of an Ant's return is walking
    return line
