"""Sweeps: every (structure, seed) fit and its evaluation as a Ray task, then plots and a table.

A sweep is a plan of runs, each with its own run directory ``<root>/<env>_<structure>_seed<seed>``
(:func:`ghp_pyro.run_dir.default_run_dir`). Planning reads the directories, so a sweep stopped
halfway continues where it stopped when started again: a finished run (complete summary.json
and evaluation.json) is kept, a run whose fit finished is only evaluated, a run with a
checkpoint is resumed from it, anything else is fitted from scratch. A worker re-reads its
directory when it starts, so a task that Ray retries after a crash resumes too.

Each run is the same computation as ``ghp-pyro fit`` then ``ghp-pyro evaluate`` with the same
config: every random draw comes from the run's seed (see :func:`ghp_pyro.episodes.seed_for`), so
its metrics do not depend on running in a sweep, on the other runs, or on their order (given
the same number of torch threads, ``threads`` here).

Ray is optional (``pip install 'ghp-pyro[sweep]'``); everything except :func:`run_sweep` works
without it. The report (table, claims, plots) is :mod:`ghp_pyro.sweep_report`.
"""

from __future__ import annotations

import json
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ghp_pyro import loop
from ghp_pyro.adaptation import FittedRun
from ghp_pyro.config import Config, ConfigError, check_structure_name, resolve, training_tasks
from ghp_pyro.envs.families import TaskFamily, get_family
from ghp_pyro.evaluation import EVALUATION_SPLITS
from ghp_pyro.learners import check_builds
from ghp_pyro.run_dir import RunDir, default_run_dir, first_difference, structure_label

RAY_MISSING = "sweep runs on Ray, which is not installed: pip install 'ghp-pyro[sweep]'"

SKIP, EVALUATE, RESUME, FIT = "skip", "evaluate", "resume", "fit"

#: How often (seconds) a sweep reads its runs' metrics files for its progress bar.
PROGRESS_EVERY_S = 2.0


class SweepError(ConfigError):
    """A bad sweep input (seeds, structures, a run directory, Ray missing); one line naming the
    problem."""


# ---------------------------------------------------------------------------------------------
# Inputs


def parse_seeds(text: str) -> list[int]:
    """``0-4`` -> 0..4; ``0,2,5``; or both (``0-2,7``). Non-negative, each once, in order."""
    seeds: list[int] = []
    for part in str(text).replace(" ", "").split(","):
        try:
            if "-" in part:
                lo_s, hi_s = part.split("-")
                lo, hi = int(lo_s), int(hi_s)
                if lo > hi:
                    raise ValueError
                seeds += range(lo, hi + 1)
            else:
                seeds.append(int(part))
        except ValueError:
            where = "" if part == text.strip() else f" at {part!r}"
            raise SweepError(f"bad seeds {text!r}{where}; valid: a range like 0-4, "
                             "a list like 0,2,5, or both (0-2,7), of seeds >= 0") from None
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"seeds {text!r} name a seed twice")
    return seeds


def parse_structures(text: str) -> list[str]:
    """A comma-separated list of structure names or ``.py`` files (made absolute, loaded)."""
    out: list[str] = []
    for name in (s.strip() for s in str(text).split(",")):
        if name.endswith(".py"):
            path = Path(name).expanduser().resolve()
            if not path.is_file():
                raise SweepError(f"structure file {name} does not exist")
            from ghp_pyro.models import load_structure

            load_structure(str(path))  # a broken file fails now, before anything runs
            out.append(str(path))
        else:
            check_structure_name(name)
            out.append(name)
    labels = [structure_label(s) for s in out]
    twice = sorted({x for x in labels if labels.count(x) > 1})
    if twice:
        raise SweepError(f"structure {twice[0]} is named twice (run directories would clash)")
    return out


# ---------------------------------------------------------------------------------------------
# Planning


@dataclass(frozen=True)
class PlannedRun:
    """One run of a sweep: its config, directory and what is left to do (``action``)."""

    cfg: Config
    family: TaskFamily
    run_dir: Path
    action: str

    label = property(lambda self: structure_label(self.cfg.structure))
    seed = property(lambda self: self.cfg.seed)


def read_json_or_none(path: Path) -> dict | None:
    """A JSON object from ``path``; ``None`` where it is missing, unreadable or not an object."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def run_state(cfg: Config, family: TaskFamily, run_dir: str | Path) -> str:
    """What is left to do in ``run_dir``: ``skip``, ``evaluate``, ``resume`` or ``fit``.

    The fit is complete when summary.json is readable and metrics.jsonl holds every episode of
    the schedule; the run is finished when evaluation.json is readable too, was made with the
    config's ``eval_episodes`` and summary.json holds its splits (``evaluate`` writes them last).
    A finished run needs no checkpoint (a report's committed per-run files are kept as they are);
    evaluating or resuming does.
    """
    rd = RunDir(run_dir)
    summary = read_json_or_none(rd.summary)
    if summary is not None and "train" in summary:
        if len(rd.read_metrics()) == fit_episodes(cfg, family):
            evaluation = read_json_or_none(rd.evaluation)
            if (evaluation is not None
                    and evaluation.get("episodes_per_task") == cfg.adapt.eval_episodes
                    and all(split in summary for split in evaluation.get("splits", {}))):
                return SKIP
            if rd.checkpoint.exists():
                return EVALUATE
    return RESUME if rd.checkpoint.exists() else FIT


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """A nested config dict as ``{"section.key": value}`` (tuples as lists, as YAML has them)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
    return out


def check_run_dir(cfg: Config, run_dir: Path) -> None:
    """A run directory with a checkpoint or a summary must hold a run of ``cfg``, else
    :class:`SweepError`."""
    rd = RunDir(run_dir)
    if not rd.checkpoint.exists() and not rd.summary.exists():
        return  # nothing to continue or keep: a fresh fit rewrites the directory
    if not rd.config.exists():
        raise SweepError(f"{run_dir} holds a run but no config.yaml; remove it "
                         "or pick another --root")
    try:
        saved = Config.load(rd.config)
    except ConfigError as e:
        raise SweepError(f"{run_dir}: {e}") from None
    # the config's order: the preset before its values
    if diff := first_difference(flatten(saved.to_dict()), flatten(cfg.to_dict())):
        key, old, new = diff
        raise SweepError(f"{run_dir} holds a run of another config ({key} is {old!r} there, "
                         f"{new!r} here); run the sweep with that run's options or pick "
                         "another --root")


def plan_sweep(env: str | None, structures: list[str], seeds: list[int],
               preset: str | None = None,
               root: str | Path = "runs/sweep", config_file: str | Path | None = None
               ) -> list[PlannedRun]:
    """Every (structure, seed) run, seed-major (a sweep stopped early has whole seeds). Each
    structure that a run will fit from scratch is built once here, as ``fit`` builds it, so
    that one that cannot be built is one line before Ray starts, not a failure per worker."""
    plan, built = [], set()
    for seed in seeds:
        for structure in structures:
            cfg = resolve(env, preset, config_file, structure=structure, seed=seed)
            family = get_family(cfg.env)
            run_dir = default_run_dir(cfg, root)
            check_run_dir(cfg, run_dir)
            plan.append(PlannedRun(cfg, family, run_dir, run_state(cfg, family, run_dir)))
            if plan[-1].action == FIT and structure not in built:
                check_builds(cfg, family)
                built.add(structure)
    return plan


def fit_episodes(cfg: Config, family: TaskFamily) -> int:
    """The episodes of a run's fit: its schedule over its training tasks."""
    return len(loop.schedule(cfg, training_tasks(cfg, family)))


def episodes_planned(cfg: Config, family: TaskFamily) -> int:
    """Every episode a run plays: its fit's schedule, then its evaluation's test episodes."""
    tests = sum(len(family.split(split, cfg.split_seed)) for split in EVALUATION_SPLITS)
    return fit_episodes(cfg, family) + tests * cfg.adapt.eval_episodes


def episodes_played(run_dir: str | Path) -> int:
    """The episodes a run's metrics files hold so far (a resumed round or a restarted
    evaluation rewrites its lines, so this can go down)."""
    rd = RunDir(run_dir)
    paths = [rd.metrics, *(rd.adapt_dir(f"eval_{split}") / "metrics.jsonl"
                           for split in EVALUATION_SPLITS)]
    played = 0
    for path in paths:
        try:
            played += path.read_bytes().count(b"\n")
        except OSError:  # not written yet
            pass
    return played


# ---------------------------------------------------------------------------------------------
# Running


def execute_run(cfg: Config, run_dir: str, threads: int = 1) -> dict:
    """Fit (or resume) and evaluate one run, as needed; the body of a sweep's Ray task."""
    import torch

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    family = get_family(cfg.env)  # (a Ray worker is sent the config, not the family)
    action = run_state(cfg, family, run_dir)
    rd = RunDir(run_dir)
    if action in (FIT, RESUME):
        # A fit makes any older evaluation stale (and summarize_fit would carry it over).
        rd.evaluation.unlink(missing_ok=True)
        rd.summary.unlink(missing_ok=True)  # (fit removes what a killed worker left)
        loop.fit(cfg, family, run_dir, resume=action == RESUME)
    if action != SKIP:
        FittedRun.load(run_dir).evaluate()
    return {"action": action, "wall_s": round(time.perf_counter() - t0, 2)}


@dataclass
class RunResult:
    """How a dispatched run ended: ``error`` is None when it finished."""

    run: PlannedRun
    action: str
    wall_s: float | None = None
    error: str | None = None
    detail: str | None = None  # the full error text (a remote traceback)


def error_line(e: BaseException) -> str:
    """One line naming a run's failure (a Ray task error: the worker's exception)."""
    cause = getattr(e, "cause", None) or e  # a RayTaskError wraps the worker's exception
    text = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {text[0]}" if text else type(cause).__name__


def start_ray(address: str | None = None, num_cpus: int | None = None, quiet: bool = False
              ) -> bool:
    """Connect to ``address`` or start a local Ray instance; True when this call started it."""
    try:
        import ray
    except ImportError:
        raise SweepError(RAY_MISSING) from None
    if ray.is_initialized():
        return False
    options = dict(logging_level="ERROR", log_to_driver=not quiet)
    if address:
        _check_reachable(address)
        try:
            ray.init(address=address, **options)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise SweepError(f"cannot connect to Ray at {address}: "
                             f"{error_line(e).split(': ', 1)[-1]}") from None
    else:
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, **options)
    return True


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """A ``HOST:PORT`` or ``ray://HOST:PORT`` address must answer (Ray itself retries long)."""
    import socket

    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        return  # ``auto`` and the like: Ray's own error is quick
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as e:
        raise SweepError(f"cannot reach a Ray cluster at {address} ({e.strerror or e}); "
                         "start one with `ray start --head`, or leave --address out for a "
                         "local instance") from None


def run_sweep(plan: list[PlannedRun], address: str | None = None, num_cpus: int | None = None,
              threads: int = 1, on_result: Callable[[RunResult, int, int], None] | None = None,
              quiet: bool = False, on_progress: Callable[[int, int], None] | None = None
              ) -> list[RunResult]:
    """FittedRun every planned run not finished yet as a Ray task; one failure stops no other.

    :param address: an existing Ray cluster; None starts a local instance of ``num_cpus``
        CPUs (None: all), shut down at the end.
    :param threads: torch threads (and Ray CPUs) per run.
    :param on_result: called with each result as it comes, and (done, total) so far.
    :param on_progress: called every few seconds with the episodes played so far and the
        episodes planned, over the runs still to do (read from their run directories, which
        the caller must see: a cluster's --root is on a shared filesystem).
    """
    todo = [p for p in plan if p.action != SKIP]
    if not todo:
        return []
    started = start_ray(address, num_cpus, quiet)
    import ray

    try:
        gpus = 1 if any(p.cfg.device == "cuda" for p in todo) else 0
        if started and not address:
            have = ray.cluster_resources()
            if have.get("CPU", 0) < threads:
                raise SweepError(f"--threads-per-run {threads} is more than the "
                                 f"{have.get('CPU', 0):g} CPUs of the local Ray instance")
            if have.get("GPU", 0) < gpus:
                raise SweepError("the config asks for device cuda but the local Ray "
                                 "instance has no GPU")
        task = ray.remote(execute_run)
        refs = {}
        for p in todo:
            ref = task.options(num_cpus=threads, num_gpus=gpus, max_retries=2,
                               name=f"{p.label}-seed{p.seed}").remote(
                p.cfg, str(p.run_dir.resolve()), threads)
            refs[ref] = p
        results: list[RunResult] = []
        pending = list(refs)
        planned = [episodes_planned(p.cfg, p.family) for p in todo]

        def report_progress() -> None:
            on_progress(sum(min(episodes_played(p.run_dir), n) for p, n in zip(todo, planned)),
                        sum(planned))

        polled = float("-inf")
        try:
            while pending:
                if on_progress is not None and time.monotonic() - polled >= PROGRESS_EVERY_S:
                    polled = time.monotonic()
                    report_progress()
                # A timeout, so that Python sees a Ctrl-C between waits.
                ready, pending = ray.wait(pending, num_returns=1, timeout=0.5)
                for ref in ready:
                    p = refs[ref]
                    try:
                        out = ray.get(ref)
                        result = RunResult(p, out["action"], out["wall_s"])
                    except Exception as e:  # noqa: BLE001 (one run's failure is reported)
                        detail = "".join(traceback.format_exception_only(type(e), e))
                        result = RunResult(p, p.action, None, error_line(e), detail)
                    results.append(result)
                    if on_result is not None:
                        on_result(result, len(results), len(todo))
            if on_progress is not None:
                report_progress()
        except BaseException:
            for ref in pending:  # a killed fit keeps its checkpoint: the next sweep resumes it
                ray.cancel(ref, force=True)
            raise
        return results
    finally:
        if started:
            ray.shutdown()
