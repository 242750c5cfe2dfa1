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

#: The sources an oracle return depends on (the envs' dynamics, rewards and terminations, the
#: families, the planner, the episodes' stepping and seeds, the oracle itself), under the
#: package: their hash keys the cache, so that a change to any of them plans anew.
ORACLE_SOURCES = ("envs", "planning", "oracle.py", "agents.py", "episodes.py", "config.py")
_PACKAGE = Path(__file__).resolve().parent


def code_version(root: Path | None = None) -> str:
    """The package version and a SHA-256 over :data:`ORACLE_SOURCES` under ``root`` (default:
    this package), file by file in name order."""
    import ghp_pyro

    root = _PACKAGE if root is None else root
    digest = hashlib.sha256(ghp_pyro.__version__.encode())
    for source in ORACLE_SOURCES:
        path = root / source
        for file in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            digest.update(str(file.relative_to(root)).encode() + b"\0" + file.read_bytes())
    return f"{ghp_pyro.__version__}+{digest.hexdigest()[:16]}"


_CODE_VERSION: list[str] = []  # computed once per process


def _code_version() -> str:
    if not _CODE_VERSION:
        _CODE_VERSION.append(code_version())
    return _CODE_VERSION[0]


def shared_cache_dir() -> Path:
    """Where oracle returns are kept for every run on this machine: ``$GHP_PYRO_CACHE/oracle``
    (default ``~/.cache/ghp-pyro/oracle``), one file per return."""
    root = os.environ.get("GHP_PYRO_CACHE") or Path.home() / ".cache" / "ghp-pyro"
    return Path(root) / "oracle"


def _oracle_key(cfg: Config, task: Task, phase: str, switch: Switch | None = None,
                start_seed: int | None = None) -> dict:
    """Everything one oracle return depends on: the code (:func:`code_version`), the task,
    the seeds, the episode length and the planner; a switched schedule adds its switch."""
    key = {
        "code": _code_version(), "env": cfg.env, "task": str(task),
        "seed": seed_for(cfg, "oracle", 0), "start_seed": start_seed,
        "episode_steps": cfg.loop.episode_steps,
        "planner": dataclasses.asdict(planner_config(cfg, phase, particles=1)),
    }
    if switch is not None:
        key["switch"] = {"step": switch.step, "changes": [[k, str(v)] for k, v in switch.changes]}
    return key


def _task_seed(base: int, task: Task, start_seed: int | None = None) -> int:
    """The noise seed of one task's oracle episode: from the task itself (and the episode's
    start), not its place in a batch."""
    text = str(task) if start_seed is None else f"{task}|{start_seed}"
    digest = hashlib.sha256(text.encode()).digest()
    return (base * 1_000_003 + int.from_bytes(digest[:6], "big")) % (2**63)


def oracle_returns(cfg: Config, family: TaskFamily, env: gym.Env, tasks: list[Task],
                   phase: str, cache_path: Path | None,
                   start_seeds: list[int] | None = None) -> list[float | None]:
    """Returns of the planner, with the settings of ``phase``, on each task's true dynamics and
    reward; ``None`` where the family's model is not known.

    :param start_seeds: the seed each task's env is reset with, the agent's episode's, so
        that an episode and its oracle start from the same state (paired); ``None``: the
        run's one oracle seed for every task (each task's oracle shared by its episodes).

    Each task's return depends on the task, its start, the run's oracle seed, the planner's
    settings, the episode length and the code (:func:`code_version`), never on which other
    tasks are planned beside it (its own noise stream): so returns are cached for every run
    on the machine (:func:`shared_cache_dir`, one file per return, written atomically, so
    parallel runs need no lock), and in the run's ``cache_path``, which keeps the returns the
    run used (an unpaired oracle's entries written before the shared cache existed, keyed
    ``task|steps|penalty``, are read first: old runs keep their oracle). The tasks found in
    neither are planned together, in lockstep."""
    return [None if o is None else o["return"]
            for o in oracle_episodes(cfg, family, env, tasks, phase, cache_path,
                                     start_seeds=start_seeds)]


def oracle_episodes(cfg: Config, family: TaskFamily, env: gym.Env, tasks: list[Task],
                    phase: str, cache_path: Path | None, switch: Switch | None = None,
                    start_seeds: list[int] | None = None) -> list[dict | None]:
    """As :func:`oracle_returns`, each task's oracle episode as ``{"return": ...}``; with a
    ``switch`` (on every task), the oracle's on the switched schedule, with its
    ``return_before_switch`` and ``return_after_switch`` too, cached with the switch in its
    key. A switch that changes nothing of a task gives the task's plain oracle."""
    if not family.has_known_model:
        return [None] * len(tasks)
    penalty = done_penalty(cfg, phase)
    starts = [None] * len(tasks) if start_seeds is None else list(start_seeds)
    if len(starts) != len(tasks):
        raise ValueError(f"{len(starts)} start seeds for {len(tasks)} tasks")

    def changes(t: Task) -> Switch | None:
        return switch if switch is not None and switch.task_after(family, t) != t else None

    episodes = list(dict.fromkeys(zip(tasks, starts)))  # (task, start seed), each once
    entries = {}  # episode -> (its full key, its file's name, legacy and new run-cache keys)
    for t, start in episodes:
        full = _oracle_key(cfg, t, phase, changes(t), start)
        digest = hashlib.sha256(json.dumps(full, sort_keys=True).encode()).hexdigest()[:32]
        legacy = f"{t}|{cfg.loop.episode_steps}|{penalty}"
        if changes(t) is not None:  # (switched oracles are newer than the legacy keys)
            legacy = f"{legacy}|{changes(t)}"
        entries[t, start] = (full, f"{digest}.json", None if start is not None else legacy,
                             f"{legacy}|{digest}")
    cache = json.loads(cache_path.read_text()) if cache_path and cache_path.exists() else {}
    shared = shared_cache_dir()
    found: dict[tuple[Task, int | None], dict] = {}
    for episode, (_, file, legacy, run_key) in entries.items():
        if legacy in cache or run_key in cache:
            value = cache[legacy] if legacy in cache else cache[run_key]
            found[episode] = value if isinstance(value, dict) else {"return": value}
        elif (shared / file).exists():
            stored = json.loads((shared / file).read_text())
            found[episode] = {k: v for k, v in stored.items() if k != "key"}
    missing = [e for e in episodes if e not in found]
    for group in (lambda e: changes(e[0]) is None, lambda e: changes(e[0]) is not None):
        planned = [e for e in missing if group(e)]
        if not planned:
            continue
        the_switch = changes(planned[0][0])
        played = _plan_oracle(cfg, family, env, [t for t, _ in planned], phase, the_switch,
                              [start for _, start in planned])
        for episode, played_episode in zip(planned, played, strict=True):
            found[episode] = {"return": played_episode.ret}
            if the_switch is not None:
                rewards = played_episode.reward
                found[episode]["return_before_switch"] = float(sum(rewards[: the_switch.step]))
                found[episode]["return_after_switch"] = float(sum(rewards[the_switch.step:]))
            shared.mkdir(parents=True, exist_ok=True)
            full, file = entries[episode][:2]
            write_text(shared / file, json.dumps({"key": full, **found[episode]}))
    new = {entries[e][3]: found[e]["return"] if changes(e[0]) is None else found[e]
           for e in episodes if entries[e][2] not in cache and entries[e][3] not in cache}
    if new and cache_path is not None:
        cache.update(new)
        write_text(cache_path, json.dumps(cache, indent=1))
    return [found[t, start] for t, start in zip(tasks, starts)]


def _plan_oracle(cfg: Config, family: TaskFamily, env: gym.Env, tasks: list[Task],
                 phase: str, switch: Switch | None = None,
                 start_seeds: list[int | None] | None = None) -> list[Episode]:
    """One oracle episode of each task, all in lockstep, each with its own noise stream and
    its env reset with its start seed (``None``: the run's oracle seed); with a ``switch``,
    each task changes at its step, and the oracle plans on the switched task's model from
    then on (its warm start kept)."""
    pcfg = planner_config(cfg, phase, particles=1)
    n = len(tasks)
    starts = [None] * n if start_seeds is None else list(start_seeds)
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
    streams = [torch.Generator().manual_seed(_task_seed(seed, t, start))
               for t, start in zip(tasks, starts)]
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
                family.set_task(envs[i], after[i])
                switched[i] = True
            planner.copy_warm_starts(stepped, [i + n for i in stepped])

    envs = [family.make_env(t) for t in tasks]
    return run_tasks(envs, family, tasks, act, cfg.loop.episode_steps,
                     [seed if start is None else start for start in starts], on_step)


def oracle_return(cfg: Config, family: TaskFamily, env: gym.Env, task: Task, phase: str,
                  cache_path: Path | None, start_seed: int | None = None) -> float | None:
    """:func:`oracle_returns` of one task."""
    return oracle_returns(cfg, family, env, [task], phase, cache_path,
                          None if start_seed is None else [start_seed])[0]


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
