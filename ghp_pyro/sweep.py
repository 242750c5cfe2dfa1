"""Sweeps: every (structure, seed) fit and its evaluation as a Ray task, then plots and a table.

A sweep is a plan of runs, each with its own run directory ``<root>/<env>_<structure>_seed<seed>``
(:func:`ghp_pyro.loop.default_run_dir`). Planning reads the directories, so a sweep stopped
halfway continues where it stopped when started again: a finished run (complete summary.json
and evaluation.json) is kept, a run whose fit finished is only evaluated, a run with a
checkpoint is resumed from it, anything else is fitted from scratch. A worker re-reads its
directory when it starts, so a task that Ray retries after a crash resumes too.

Each run is the same computation as ``ghp-pyro fit`` then ``ghp-pyro evaluate`` with the same
config: every random draw comes from the run's seed (see :func:`ghp_pyro.loop.seed_for`), so
its metrics do not depend on running in a sweep, on the other runs, or on their order (given
the same number of torch threads, ``threads`` here).

Ray is optional (``pip install 'ghp-pyro[sweep]'``); everything except :func:`run_sweep` works
without it.
"""

from __future__ import annotations

import json
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ghp_pyro import loop
from ghp_pyro.config import STRUCTURE_NAMES, Config, resolve
from ghp_pyro.loop import RunDir

RAY_MISSING = "sweep runs on Ray, which is not installed: pip install 'ghp-pyro[sweep]'"

#: The table's columns: (key, header, path into summary.json).
METRICS: tuple[tuple[str, str, tuple[str, str]], ...] = (
    ("train.return", "train return", ("train", "return")),
    ("train.oracle_fraction", "train oracle frac.", ("train", "oracle_fraction")),
    ("weak.first_episode_return", "weak 1st ep.", ("weak", "first_episode_return")),
    ("weak.return", "weak return", ("weak", "return")),
    ("holdout.first_episode_return", "holdout 1st ep.", ("holdout", "first_episode_return")),
    ("holdout.return", "holdout return", ("holdout", "return")),
)

SKIP, EVALUATE, RESUME, FIT = "skip", "evaluate", "resume", "fit"


class SweepError(ValueError):
    """A bad sweep input (seeds, structures, a run directory); one line naming the problem."""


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


def structure_label(structure: str) -> str:
    """The short name of a structure: its name, or a ``.py`` file's stem."""
    return Path(structure).stem if structure.endswith(".py") else structure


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
        elif name in STRUCTURE_NAMES:
            out.append(name)
        else:
            raise SweepError(f"unknown structure {name!r}; valid: "
                             f"{', '.join(STRUCTURE_NAMES)} or a .py file")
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
    run_dir: Path
    action: str

    label = property(lambda self: structure_label(self.cfg.structure))
    seed = property(lambda self: self.cfg.seed)


def _read_json(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def run_state(cfg: Config, run_dir: str | Path) -> str:
    """What is left to do in ``run_dir``: ``skip``, ``evaluate``, ``resume`` or ``fit``.

    The fit is complete when summary.json is readable and metrics.jsonl holds every episode of
    the schedule; the run is finished when evaluation.json is readable too, was made with the
    config's ``eval_episodes`` and summary.json holds its splits (``evaluate`` writes them last).
    A finished run needs no checkpoint (a report's committed per-run files are kept as they are);
    evaluating or resuming does.
    """
    rd = RunDir(run_dir)
    summary = _read_json(rd.summary)
    if summary is not None and "train" in summary:
        from ghp_pyro.envs.families import get_family

        tasks = get_family(cfg.env).split("train", cfg.split_seed)
        if len(rd.read_metrics()) == len(loop.schedule(cfg, tasks)):
            evaluation = _read_json(rd.evaluation)
            if (evaluation is not None
                    and evaluation.get("episodes_per_task") == cfg.adapt.eval_episodes
                    and all(split in summary for split in evaluation.get("splits", {}))):
                return SKIP
            if rd.checkpoint.exists():
                return EVALUATE
    return RESUME if rd.checkpoint.exists() else FIT


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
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
    from ghp_pyro.config import ConfigError

    try:
        saved = Config.load(rd.config)
    except ConfigError as e:
        raise SweepError(f"{run_dir}: {e}") from None
    old, new = _flat(saved.to_dict()), _flat(cfg.to_dict())
    for key in dict.fromkeys([*new, *old]):  # the config's order: preset before its values
        if old.get(key) != new.get(key):
            raise SweepError(f"{run_dir} holds a run of another config ({key} is "
                             f"{old.get(key)!r} there, {new.get(key)!r} here); run the sweep "
                             "with that run's options or pick another --root")


def plan_sweep(env: str | None, structures: list[str], seeds: list[int],
               preset: str | None = None,
               root: str | Path = "runs/sweep", config_file: str | Path | None = None
               ) -> list[PlannedRun]:
    """Every (structure, seed) run, seed-major (a sweep stopped early has whole seeds)."""
    plan = []
    for seed in seeds:
        for structure in structures:
            cfg = resolve(env, preset, config_file, structure=structure, seed=seed)
            run_dir = loop.default_run_dir(cfg, root)
            check_run_dir(cfg, run_dir)
            plan.append(PlannedRun(cfg, run_dir, run_state(cfg, run_dir)))
    return plan


# ---------------------------------------------------------------------------------------------
# Running


def execute_run(cfg: Config, run_dir: str, threads: int = 1) -> dict:
    """Fit (or resume) and evaluate one run, as needed; the body of a sweep's Ray task."""
    import torch

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    action = run_state(cfg, run_dir)
    rd = RunDir(run_dir)
    if action in (FIT, RESUME):
        # A fit makes any older evaluation stale (and summarize_fit would carry it over).
        rd.evaluation.unlink(missing_ok=True)
        rd.summary.unlink(missing_ok=True)
        for tmp in rd.path.glob(rd.checkpoint.name + ".*.tmp"):  # left by a killed worker
            tmp.unlink(missing_ok=True)
        loop.fit(cfg, run_dir, resume=action == RESUME)
    if action != SKIP:
        loop.evaluate(loop.Run.load(run_dir))
    return {"action": action, "wall_s": round(time.perf_counter() - t0, 2)}


@dataclass
class RunResult:
    """How a dispatched run ended: ``error`` is None when it finished."""

    run: PlannedRun
    action: str
    wall_s: float | None = None
    error: str | None = None
    detail: str | None = None  # the full error text (a remote traceback)


def _error_line(e: BaseException) -> str:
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
                             f"{_error_line(e).split(': ', 1)[-1]}") from None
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
              quiet: bool = False) -> list[RunResult]:
    """Run every planned run not finished yet as a Ray task; one failure stops no other.

    :param address: an existing Ray cluster; None starts a local instance of ``num_cpus``
        CPUs (None: all), shut down at the end.
    :param threads: torch threads (and Ray CPUs) per run.
    :param on_result: called with each result as it comes, and (done, total) so far.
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
        try:
            while pending:
                # A timeout, so that Python sees a Ctrl-C between waits.
                ready, pending = ray.wait(pending, num_returns=1, timeout=0.5)
                for ref in ready:
                    p = refs[ref]
                    try:
                        out = ray.get(ref)
                        result = RunResult(p, out["action"], out["wall_s"])
                    except Exception as e:  # noqa: BLE001 (one run's failure is reported)
                        detail = "".join(traceback.format_exception_only(type(e), e))
                        result = RunResult(p, p.action, None, _error_line(e), detail)
                    results.append(result)
                    if on_result is not None:
                        on_result(result, len(results), len(todo))
        except BaseException:
            for ref in pending:  # a killed fit keeps its checkpoint: the next sweep resumes it
                ray.cancel(ref, force=True)
            raise
        return results
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------------------------------
# The report: table, files, plots


def _get(summary: dict, path: tuple[str, str]) -> float | None:
    value = summary.get(path[0], {}).get(path[1])
    return None if value is None else float(value)


def summarize_sweep(plan: list[PlannedRun], results: list[RunResult],
                    root: str | Path = "runs/sweep") -> dict:
    """The sweep's report: per run its status and values, per structure the table."""
    from ghp_pyro import claims

    by_dir = {r.run.run_dir: r for r in results}
    runs = []
    for p in plan:
        r = by_dir.get(p.run_dir)
        finished = run_state(p.cfg, p.run_dir) == SKIP
        error = r.error if r is not None else None
        if not finished and error is None:
            error = "the run did not finish"
        summary = _read_json(RunDir(p.run_dir).summary) if finished else None
        runs.append({
            "structure": p.label, "seed": p.seed, "run_dir": str(p.run_dir),
            "action": p.action if r is None else r.action,
            "status": "finished" if finished else "failed",
            "wall_s": None if r is None else r.wall_s, "error": None if finished else error,
            "traceback": None if finished or r is None else r.detail,
            "values": {key: _get(summary, path) for key, _, path in METRICS} if summary else {},
        })
    table = {}
    for label in dict.fromkeys(p.label for p in plan):
        mine = [x for x in runs if x["structure"] == label and x["status"] == "finished"]
        row: dict[str, Any] = {"n": len(mine), "seeds": [x["seed"] for x in mine]}
        for key, _, _ in METRICS:
            values = [x["values"][key] for x in mine if x["values"].get(key) is not None]
            mean, lo, hi = claims.t_interval(values) if values else (None, None, None)
            row[key] = {"mean": mean, "lo": lo, "hi": hi, "n": len(values)}
        table[label] = row
    first = plan[0].cfg if plan else Config()
    return {
        "env": first.env, "preset": first.preset, "root": str(root),
        "overrides": overrides(first),
        "structures": list(table), "seeds": list(dict.fromkeys(p.seed for p in plan)),
        "interval": "95% t-interval of the mean over seeds",
        "metrics": {key: header for key, header, _ in METRICS},
        "table": table, "runs": runs,
        "failed": [x["run_dir"] for x in runs if x["status"] == "failed"],
    }


def overrides(cfg: Config) -> dict[str, Any]:
    """The values of ``cfg`` that differ from its preset's (a ``--config`` file's), flattened."""
    from ghp_pyro.config import preset

    base = _flat(preset(cfg.env, cfg.preset).to_dict())
    return {k: v for k, v in _flat(cfg.to_dict()).items()
            if k not in ("structure", "seed") and base.get(k) != v}


def _cell(stat: dict, fmt: str) -> str:
    if stat["mean"] is None:
        return "-"
    if stat["n"] == 1:
        return format(stat["mean"], fmt)
    return f"{stat['mean']:{fmt}} [{stat['lo']:{fmt}}, {stat['hi']:{fmt}}]"


def markdown_table(report: dict) -> str:
    """The table of a report as Markdown: mean [95% t-interval] over seeds."""
    headers = ["structure", "runs"] + [h for _, h, _ in METRICS]
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for label, row in report["table"].items():
        cells = [label, str(row["n"])] + [
            _cell(row[key], ".3f" if key.endswith("fraction") else ".4g") for key, _, _ in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_report(report: dict) -> str:
    seeds = ", ".join(map(str, report["seeds"]))
    text = [f"# Sweep: {report['env']}, {report['preset']} preset, seeds {seeds}", "",
            f"Mean and {report['interval']} (a single run: its value).", ""]
    if report.get("overrides"):
        text += ["Overrides of the preset: " + ", ".join(
            f"`{k}: {v}`" for k, v in report["overrides"].items()) + ".", ""]
    text += [markdown_table(report), ""]
    failed = [x for x in report["runs"] if x["status"] == "failed"]
    if failed:
        text += ["## Failed runs", ""]
        text += [f"- {x['structure']} seed {x['seed']} ({x['run_dir']}): {x['error']}"
                 for x in failed]
        text.append("")
    if report.get("claims"):
        from ghp_pyro.claims import markdown

        text += ["## The paper's claims", "", markdown(report["claims"])]
    if report.get("plots"):
        files = [Path(p) for p in report["plots"]]
        text += ["## Plots", ""] + [f"![{p.stem}]({p.name})" for p in files
                                    if p.suffix == ".png"] + [""]
        others = [f"[{p.name}]({p.name})" for p in files if p.suffix != ".png"]
        if others:
            text += ["The claims' tests alone: " + ", ".join(others) + ".", ""]
    return "\n".join(text)


def plot_sweep(report: dict, out: str | Path) -> list[Path]:
    """Learning curves, adaptation curves, posteriors and the claims (``claims.png``,
    ``claims.json``, ``claims.md``) of the finished runs, into ``out``."""
    from ghp_pyro.plots import plot_runs, structure_of

    finished = finished_runs(report)
    if not finished:
        return []

    def posterior_first(run_dir: Path) -> tuple[bool, bool]:
        # plot_runs draws the posteriors of its first run: a structure with latents, the
        # structured one (a latent per factor) if there is one.
        label = structure_of(RunDir(run_dir))
        return label in ("generalist", loop.SPECIALIST), label != "structured"

    return plot_runs(sorted(finished, key=posterior_first), Path(out), report.get("claims"))


def finished_runs(report: dict) -> list[Path]:
    return [Path(x["run_dir"]) for x in report["runs"] if x["status"] == "finished"]


def write_report(report: dict, root: str | Path) -> list[Path]:
    """``<root>/sweep.json`` and ``<root>/sweep.md``."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    paths = [root / "sweep.json", root / "sweep.md"]
    paths[0].write_text(json.dumps(report, indent=2))
    paths[1].write_text(markdown_report(report))
    return paths


@dataclass
class SweepOutcome:
    """Everything a finished sweep produced."""

    report: dict
    results: list[RunResult] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    plot_error: str | None = None


def finish_sweep(plan: list[PlannedRun], results: list[RunResult], root: str | Path
                 ) -> SweepOutcome:
    """Table, plots and the report files, after :func:`run_sweep`."""
    from ghp_pyro import claims

    report = summarize_sweep(plan, results, root)
    finished = finished_runs(report)
    report["claims"] = claims.report(finished) if finished else {}
    plot_error = None
    try:
        plots = plot_sweep(report, root)
    except Exception as e:  # noqa: BLE001 (the table is still worth writing)
        plots, plot_error = [], _error_line(e)
    report["plots"] = [str(p) for p in plots]
    report["plot_error"] = plot_error
    files = write_report(report, root) + plots
    return SweepOutcome(report, results, files, plot_error)
