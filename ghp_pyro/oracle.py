"""The oracle: the same CEM planner on a task's true model, where the family knows it
(:meth:`~ghp_pyro.envs.families.TaskFamily.known_model`; the cartpole), and the metric lines
of episodes scored against it (``oracle_fraction``: a return over the oracle's).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import gymnasium as gym
import torch

from ghp_pyro.agents import done_penalty, planner_config
from ghp_pyro.config import Config
from ghp_pyro.envs.families import Task, get_family
from ghp_pyro.episodes import Episode, reseed, run_tasks, seed_for
from ghp_pyro.planning import CEMPlanner, FunctionModel
from ghp_pyro.runs import fraction, rounded, write_text

#: bump when the oracle's computation changes, so that shared cache entries of the old one go
ORACLE_VERSION = 2


def shared_cache_dir() -> Path:
    """Where oracle returns are kept for every run on this machine: ``$GHP_PYRO_CACHE/oracle``
    (default ``~/.cache/ghp-pyro/oracle``), one file per return."""
    root = os.environ.get("GHP_PYRO_CACHE") or Path.home() / ".cache" / "ghp-pyro"
    return Path(root) / "oracle"


def _oracle_key(cfg: Config, task: Task, phase: str) -> dict:
    """Everything one oracle return depends on."""
    return {
        "version": ORACLE_VERSION, "env": cfg.env, "task": str(task),
        "seed": seed_for(cfg, "oracle", 0), "episode_steps": cfg.loop.episode_steps,
        "planner": dataclasses.asdict(planner_config(cfg, phase, particles=1)),
    }


def _task_seed(base: int, task: Task) -> int:
    """The noise seed of one task's oracle: from the task itself, not its place in a batch."""
    digest = hashlib.sha256(str(task).encode()).digest()
    return (base * 1_000_003 + int.from_bytes(digest[:6], "big")) % (2**63)


def oracle_returns(cfg: Config, env: gym.Env, tasks: list[Task], phase: str,
                   cache_path: Path | None) -> list[float | None]:
    """Returns of the planner, with the settings of ``phase``, on each task's true dynamics and
    reward; ``None`` where the family's model is not known.

    Each task's return depends on the task, the run's oracle seed, the planner's settings and
    the episode length, never on which other tasks are planned beside it (its own noise
    stream): so returns are cached for every run on the machine (:func:`shared_cache_dir`,
    one file per return, written atomically, so parallel runs need no lock), and in the run's
    ``cache_path``, which keeps the returns the run used (its entries written before this
    cache existed, keyed ``task|steps|penalty``, are read first: old runs keep their oracle).
    The tasks found in neither are planned together, in lockstep."""
    family = get_family(cfg.env)
    if not family.has_known_model:
        return [None] * len(tasks)
    penalty = done_penalty(cfg, phase)
    entries = {}  # task -> (its full key, its file's name, legacy and new run-cache keys)
    for t in tasks:
        full = _oracle_key(cfg, t, phase)
        digest = hashlib.sha256(json.dumps(full, sort_keys=True).encode()).hexdigest()[:32]
        legacy = f"{t}|{cfg.loop.episode_steps}|{penalty}"
        entries[t] = (full, f"{digest}.json", legacy, f"{legacy}|{digest}")
    cache = json.loads(cache_path.read_text()) if cache_path and cache_path.exists() else {}
    shared = shared_cache_dir()
    found = {}
    for t, (_, file, legacy, run_key) in entries.items():
        if legacy in cache:
            found[t] = cache[legacy]
        elif run_key in cache:
            found[t] = cache[run_key]
        elif (shared / file).exists():
            found[t] = json.loads((shared / file).read_text())["return"]
    missing = list(dict.fromkeys(t for t in tasks if t not in found))
    if missing:
        found.update(zip(missing, _plan_oracle(cfg, env, missing, phase)))
        shared.mkdir(parents=True, exist_ok=True)
        for t in missing:
            full, file = entries[t][:2]
            write_text(shared / file, json.dumps({"key": full, "return": found[t]}))
    new = {entries[t][3]: found[t] for t in tasks
           if entries[t][2] not in cache and entries[t][3] not in cache}
    if new and cache_path is not None:
        cache.update(new)
        write_text(cache_path, json.dumps(cache, indent=1))
    return [found[t] for t in tasks]


def _plan_oracle(cfg: Config, env: gym.Env, tasks: list[Task], phase: str) -> list[float]:
    """One oracle episode of each task, all in lockstep, each with its own noise stream."""
    family = get_family(cfg.env)
    pcfg = planner_config(cfg, phase, particles=1)
    planner = CEMPlanner(FunctionModel(*family.known_models(tasks, env), num_tasks=len(tasks)),
                         torch.as_tensor(env.action_space.low),
                         torch.as_tensor(env.action_space.high), pcfg,
                         termination_fn=family.termination)
    seed = seed_for(cfg, "oracle", 0)
    reseed(seed)
    planner.reset(len(tasks))
    streams = [torch.Generator().manual_seed(_task_seed(seed, t)) for t in tasks]
    shape = (pcfg.population, pcfg.horizon, env.action_space.shape[0])

    def draws(generator: torch.Generator) -> torch.Tensor:
        eps = torch.empty(shape)
        if pcfg.sampling == "truncated":
            return torch.nn.init.trunc_normal_(eps, a=-2.0, b=2.0, generator=generator)
        return eps.normal_(generator=generator)

    def act(obs, active):
        # (a few draws per task and step: the oracle runs once per task and run)
        noise = [torch.stack([draws(streams[i]) for i in active])
                 for _ in range(pcfg.iterations)]
        return planner.plan_tasks(torch.as_tensor(obs, dtype=torch.float32), tasks=active,
                                  noise=noise).numpy()

    envs = [family.make_env(t) for t in tasks]
    episodes = run_tasks(envs, family, tasks, act, cfg.loop.episode_steps, [seed] * len(tasks))
    return [e.ret for e in episodes]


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
