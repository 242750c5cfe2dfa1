"""The oracle: the same CEM planner on a task's true model, where the family knows it
(:meth:`~ghp_pyro.envs.families.TaskFamily.known_model`; the cartpole), and the metric lines
of episodes scored against it (``oracle_fraction``: a return over the oracle's).

On a switched schedule (:class:`~ghp_pyro.switching.Switch`) the oracle plans on the task's
true model until the switch and on the switched task's from then on: it is told of the change
when it happens, never before, and keeps its warm start across it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import gymnasium as gym
import torch

from ghp_pyro.agents import done_penalty, planner_config
from ghp_pyro.config import Config
from ghp_pyro.envs.families import Task, TaskFamily
from ghp_pyro.episodes import Episode, reseed, run_tasks, seed_for
from ghp_pyro.files import write_text
from ghp_pyro.planning import CEMPlanner, FunctionModel
from ghp_pyro.scores import fraction, rounded

if TYPE_CHECKING:
    from ghp_pyro.switching import Switch

#: bump when the oracle's computation changes, so that shared cache entries of the old one go
ORACLE_VERSION = 2


def shared_cache_dir() -> Path:
    """Where oracle returns are kept for every run on this machine: ``$GHP_PYRO_CACHE/oracle``
    (default ``~/.cache/ghp-pyro/oracle``), one file per return."""
    root = os.environ.get("GHP_PYRO_CACHE") or Path.home() / ".cache" / "ghp-pyro"
    return Path(root) / "oracle"


def _oracle_key(cfg: Config, task: Task, phase: str, switch: Switch | None = None) -> dict:
    """Everything one oracle return depends on (a switched schedule adds its switch)."""
    key = {
        "version": ORACLE_VERSION, "env": cfg.env, "task": str(task),
        "seed": seed_for(cfg, "oracle", 0), "episode_steps": cfg.loop.episode_steps,
        "planner": dataclasses.asdict(planner_config(cfg, phase, particles=1)),
    }
    if switch is not None:
        key["switch"] = {"step": switch.step, "changes": [[k, str(v)] for k, v in switch.changes]}
    return key


def _task_seed(base: int, task: Task) -> int:
    """The noise seed of one task's oracle: from the task itself, not its place in a batch."""
    digest = hashlib.sha256(str(task).encode()).digest()
    return (base * 1_000_003 + int.from_bytes(digest[:6], "big")) % (2**63)


def oracle_returns(cfg: Config, family: TaskFamily, env: gym.Env, tasks: list[Task],
                   phase: str, cache_path: Path | None) -> list[float | None]:
    """Returns of the planner, with the settings of ``phase``, on each task's true dynamics and
    reward; ``None`` where the family's model is not known.

    Each task's return depends on the task, the run's oracle seed, the planner's settings and
    the episode length, never on which other tasks are planned beside it (its own noise
    stream): so returns are cached for every run on the machine (:func:`shared_cache_dir`,
    one file per return, written atomically, so parallel runs need no lock), and in the run's
    ``cache_path``, which keeps the returns the run used (its entries written before this
    cache existed, keyed ``task|steps|penalty``, are read first: old runs keep their oracle).
    The tasks found in neither are planned together, in lockstep."""
    return [None if o is None else o["return"]
            for o in oracle_episodes(cfg, family, env, tasks, phase, cache_path)]


def oracle_episodes(cfg: Config, family: TaskFamily, env: gym.Env, tasks: list[Task],
                    phase: str, cache_path: Path | None, switch: Switch | None = None
                    ) -> list[dict | None]:
    """As :func:`oracle_returns`, each task's oracle episode as ``{"return": ...}``; with a
    ``switch`` (on every task), the oracle's on the switched schedule, with its
    ``return_before_switch`` and ``return_after_switch`` too, cached with the switch in its
    key. A switch that changes nothing of a task gives the task's plain oracle."""
    if not family.has_known_model:
        return [None] * len(tasks)
    penalty = done_penalty(cfg, phase)

    def changes(t: Task) -> Switch | None:
        return switch if switch is not None and switch.task_after(family, t) != t else None

    entries = {}  # task -> (its full key, its file's name, legacy and new run-cache keys)
    for t in tasks:
        full = _oracle_key(cfg, t, phase, changes(t))
        digest = hashlib.sha256(json.dumps(full, sort_keys=True).encode()).hexdigest()[:32]
        legacy = f"{t}|{cfg.loop.episode_steps}|{penalty}"
        if changes(t) is not None:  # (switched oracles are newer than the legacy keys)
            legacy = f"{legacy}|{changes(t)}"
        entries[t] = (full, f"{digest}.json", legacy, f"{legacy}|{digest}")
    cache = json.loads(cache_path.read_text()) if cache_path and cache_path.exists() else {}
    shared = shared_cache_dir()
    found: dict[Task, dict] = {}
    for t, (_, file, legacy, run_key) in entries.items():
        if legacy in cache or run_key in cache:
            value = cache[legacy] if legacy in cache else cache[run_key]
            found[t] = value if isinstance(value, dict) else {"return": value}
        elif (shared / file).exists():
            stored = json.loads((shared / file).read_text())
            found[t] = {k: v for k, v in stored.items() if k != "key"}
    missing = list(dict.fromkeys(t for t in tasks if t not in found))
    for group in (lambda t: changes(t) is None, lambda t: changes(t) is not None):
        planned = [t for t in missing if group(t)]
        if not planned:
            continue
        the_switch = changes(planned[0])
        played = _plan_oracle(cfg, family, env, planned, phase, the_switch)
        for t, episode in zip(planned, played, strict=True):
            found[t] = {"return": episode.ret}
            if the_switch is not None:
                found[t]["return_before_switch"] = float(sum(episode.reward[: the_switch.step]))
                found[t]["return_after_switch"] = float(sum(episode.reward[the_switch.step:]))
            shared.mkdir(parents=True, exist_ok=True)
            full, file = entries[t][:2]
            write_text(shared / file, json.dumps({"key": full, **found[t]}))
    new = {entries[t][3]: found[t]["return"] if changes(t) is None else found[t] for t in tasks
           if entries[t][2] not in cache and entries[t][3] not in cache}
    if new and cache_path is not None:
        cache.update(new)
        write_text(cache_path, json.dumps(cache, indent=1))
    return [found[t] for t in tasks]


def _plan_oracle(cfg: Config, family: TaskFamily, env: gym.Env, tasks: list[Task],
                 phase: str, switch: Switch | None = None) -> list[Episode]:
    """One oracle episode of each task, all in lockstep, each with its own noise stream; with
    a ``switch``, each task changes at its step, and the oracle plans on the switched task's
    model from then on (its warm start kept)."""
    pcfg = planner_config(cfg, phase, particles=1)
    n = len(tasks)
    after = [switch.task_after(family, t) for t in tasks] if switch is not None else []
    # slots 0 .. n-1: the tasks' models; n .. 2n-1: the switched tasks'
    models = family.known_models([*tasks, *after], env)
    planner = CEMPlanner(FunctionModel(*models, num_tasks=n + len(after)),
                         torch.as_tensor(env.action_space.low),
                         torch.as_tensor(env.action_space.high), pcfg,
                         termination_fn=family.termination)
    seed = seed_for(cfg, "oracle", 0)
    reseed(seed)
    planner.reset(n + len(after))
    streams = [torch.Generator().manual_seed(_task_seed(seed, t)) for t in tasks]
    shape = (pcfg.population, pcfg.horizon, env.action_space.shape[0])
    switched = [False] * n

    def draws(generator: torch.Generator) -> torch.Tensor:
        eps = torch.empty(shape)
        if pcfg.sampling == "truncated":
            return torch.nn.init.trunc_normal_(eps, a=-2.0, b=2.0, generator=generator)
        return eps.normal_(generator=generator)

    def act(obs, active):
        # (a few draws per task and step: the oracle runs once per task and run)
        noise = [torch.stack([draws(streams[i]) for i in active])
                 for _ in range(pcfg.iterations)]
        slots = [i + n if switched[i] else i for i in active]
        return planner.plan_tasks(torch.as_tensor(obs, dtype=torch.float32), tasks=slots,
                                  noise=noise).numpy()

    def on_step(episodes: list[Episode], stepped: list[int]) -> None:
        if switch is not None and len(episodes[stepped[0]]) == switch.step:
            for i in stepped:  # from the next step on, as in adaptation
                envs[i].unwrapped.set_task(**family.env_task_kwargs(after[i]))
                switched[i] = True
            planner.copy_warm_starts(stepped, [i + n for i in stepped])

    envs = [family.make_env(t) for t in tasks]
    return run_tasks(envs, family, tasks, act, cfg.loop.episode_steps, [seed] * n, on_step)


def oracle_return(cfg: Config, family: TaskFamily, env: gym.Env, task: Task, phase: str,
                  cache_path: Path | None) -> float | None:
    """:func:`oracle_returns` of one task."""
    return oracle_returns(cfg, family, env, [task], phase, cache_path)[0]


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
