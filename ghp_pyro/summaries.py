"""Summaries and evaluations, the same for every kind of run: ``summary.json`` of a fit
(:func:`write_summary`), of an adaptation (:func:`summarize_adapt`), and ``evaluation.json``
with each split's returns carried into ``summary.json`` (:func:`record_evaluation`)."""

from __future__ import annotations

import json
from typing import Any

from ghp_pyro.files import write_json
from ghp_pyro.run_dir import RunDir
from ghp_pyro.scores import mean_or_none, rounded


def write_summary(rd: RunDir, summary: dict, last: list[dict]) -> dict:
    """Write ``summary.json``: ``summary`` plus, as ``train``, the mean return and oracle
    fraction of ``last`` (each training task's latest episode), keeping the ``weak`` and
    ``holdout`` entries an evaluation wrote before."""
    summary = dict(summary, train={
        "return": rounded(mean_or_none([m["return"] for m in last])),
        "oracle_fraction": rounded(mean_or_none([m["oracle_fraction"] for m in last])),
    })
    previous = json.loads(rd.summary.read_text()) if rd.summary.exists() else {}
    for split in ("weak", "holdout"):
        if split in previous:
            summary[split] = previous[split]
    write_json(rd.summary, summary)
    return summary


def summarize_adapt(cfg: Any, split: str, lines: list[dict]) -> dict:
    """An adaptation's ``summary.json``: per task and over tasks, the mean return, the first
    episode's return and the mean oracle fraction."""
    per_task: dict[str, dict] = {}
    for task in dict.fromkeys(m["task"] for m in lines):
        mine = [m for m in lines if m["task"] == task]
        per_task[task] = {
            "return": rounded(mean_or_none([m["return"] for m in mine])),
            "first_episode_return": mine[0]["return"],
            "oracle_fraction": rounded(mean_or_none([m["oracle_fraction"] for m in mine])),
        }
    return {
        "env": cfg.env, "structure": cfg.structure, "seed": cfg.seed, "split": split,
        "episodes_per_task": len(lines) // max(1, len(per_task)),
        "return": rounded(mean_or_none([t["return"] for t in per_task.values()])),
        "first_episode_return": rounded(mean_or_none([t["first_episode_return"]
                                                      for t in per_task.values()])),
        "oracle_fraction": rounded(mean_or_none([t["oracle_fraction"]
                                                 for t in per_task.values()])),
        "tasks": per_task,
    }


def record_evaluation(rd: RunDir, result: dict) -> dict:
    """Write ``evaluation.json`` and each split's returns into ``summary.json``."""
    write_json(rd.evaluation, result)
    if rd.summary.exists():
        summary = json.loads(rd.summary.read_text())
        for split, s in result["splits"].items():
            summary[split] = {"return": s["return"], "oracle_fraction": s["oracle_fraction"],
                              "first_episode_return": s["first_episode_return"]}
        write_json(rd.summary, summary)
    return result
