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
from ghp_pyro.episodes import Episode, reseed, run_episode, seed_for
from ghp_pyro.planning import CEMPlanner, FunctionModel
from ghp_pyro.runs import fraction, rounded, write_text


def oracle_return(cfg: Config, env: gym.Env, task: Task, phase: str,
                  cache_path: Path | None) -> float | None:
    """Return of the planner, with the settings of ``phase``, on ``task``'s true dynamics and
    reward; ``None`` where the family's model is not known. Cached in ``cache_path``."""
    family = get_family(cfg.env)
    known = family.known_model(task, env)
    if known is None:
        return None
    penalty = done_penalty(cfg, phase)
    key = f"{task}|{cfg.loop.episode_steps}|{penalty}"
    cache = json.loads(cache_path.read_text()) if cache_path and cache_path.exists() else {}
    if key in cache:
        return cache[key]
    planner = CEMPlanner(FunctionModel(*known), torch.as_tensor(env.action_space.low),
                         torch.as_tensor(env.action_space.high),
                         planner_config(cfg, phase, particles=1),
                         termination_fn=family.termination)
    seed = seed_for(cfg, "oracle", 0)
    reseed(seed)

    def act(obs):
        return planner.plan(torch.as_tensor(obs, dtype=torch.float32)).numpy()

    value = run_episode(env, family, task, act, cfg.loop.episode_steps, seed).ret
    if cache_path is not None:
        cache[key] = value
        write_text(cache_path, json.dumps(cache, indent=1))
    return value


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
