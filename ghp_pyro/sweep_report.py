"""The report of a sweep (:mod:`ghp_pyro.sweep`): per run its status and values, per structure
a table of means with 95% t-intervals over seeds, the paper's claims (:mod:`ghp_pyro.claims`)
and the plots (:mod:`ghp_pyro.plots`), written to ``sweep.json`` and ``sweep.md``. Built from
the run directories' files alone, so a finished sweep's report is rebuilt without Ray.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ghp_pyro import claims
from ghp_pyro.config import Config, preset
from ghp_pyro.learners import SPECIALIST
from ghp_pyro.plots import check_plot_inputs, plot_runs
from ghp_pyro.run_dir import RunDir, structure_of
from ghp_pyro.saved_runs import load_posterior_run
from ghp_pyro.sweep import (
    SKIP,
    PlannedRun,
    RunResult,
    error_line,
    flatten,
    read_json_or_none,
    run_state,
)

#: The table's columns: (key, header, path into summary.json).
METRICS: tuple[tuple[str, str, tuple[str, str]], ...] = (
    ("train.return", "train return", ("train", "return")),
    ("train.oracle_fraction", "train oracle frac.", ("train", "oracle_fraction")),
    ("weak.first_episode_return", "weak 1st ep.", ("weak", "first_episode_return")),
    ("weak.return", "weak return", ("weak", "return")),
    ("holdout.first_episode_return", "holdout 1st ep.", ("holdout", "first_episode_return")),
    ("holdout.return", "holdout return", ("holdout", "return")),
)


def _get(summary: dict, path: tuple[str, str]) -> float | None:
    value = summary.get(path[0], {}).get(path[1])
    return None if value is None else float(value)


def summarize_sweep(plan: list[PlannedRun], results: list[RunResult],
                    root: str | Path = "runs/sweep") -> dict:
    """The sweep's report: per run its status and values, per structure the table."""
    by_dir = {r.run.run_dir: r for r in results}
    runs = []
    for p in plan:
        r = by_dir.get(p.run_dir)
        finished = run_state(p.cfg, p.family, p.run_dir) == SKIP
        error = r.error if r is not None else None
        if not finished and error is None:
            error = "the run did not finish"
        summary = read_json_or_none(RunDir(p.run_dir).summary) if finished else None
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
    base = flatten(preset(cfg.env, cfg.preset).to_dict())
    return {k: v for k, v in flatten(cfg.to_dict()).items()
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
        text += ["## The paper's claims", "", claims.markdown(report["claims"])]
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
    finished = finished_runs(report)
    if not finished:
        return []

    def posterior_first(run_dir: Path) -> tuple[bool, bool]:
        # plot_runs draws the posteriors of its first run: a structure with latents, the
        # structured one (a latent per factor) if there is one.
        label = structure_of(RunDir(run_dir))
        return label in ("generalist", SPECIALIST), label != "structured"

    inputs = check_plot_inputs(sorted(finished, key=posterior_first), Path(out),
                               report.get("claims"))
    return plot_runs(inputs, load_posterior_run([rd.path for rd in inputs.runs]))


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
    """Table, plots and the report files, after :func:`ghp_pyro.sweep.run_sweep`."""
    report = summarize_sweep(plan, results, root)
    finished = finished_runs(report)
    report["claims"] = claims.report(finished) if finished else {}
    plot_error = None
    try:
        plots = plot_sweep(report, root)
    except Exception as e:  # noqa: BLE001 (the table is still worth writing)
        plots, plot_error = [], error_line(e)
    report["plots"] = [str(p) for p in plots]
    report["plot_error"] = plot_error
    files = write_report(report, root) + plots
    return SweepOutcome(report, results, files, plot_error)
