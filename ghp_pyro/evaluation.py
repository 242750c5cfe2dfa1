"""Test-time protocol shared by every kind of run: adapt on a split's tasks, evaluate on the
``weak`` and ``holdout`` splits.

A run kind (a GHP-MDP fit, :class:`ghp_pyro.adaptation.FittedRun`; PEARL,
:class:`ghp_pyro.baselines.pearl.PearlRun`) subclasses :class:`TestableRun` and says how it
meets one unseen task (:meth:`TestableRun.adapt_task`); the files written, their names and
their summaries are the same for all of them: ``adapt/<split or task>/metrics.jsonl`` and
``summary.json``, ``evaluation.json``, and the splits' returns in the run's ``summary.json``.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ghp_pyro.envs.families import Task, TaskFamily
from ghp_pyro.episodes import Progress
from ghp_pyro.files import write_json
from ghp_pyro.run_dir import RunDir, RunError
from ghp_pyro.summaries import record_evaluation, summarize_adapt
from ghp_pyro.switching import Schedule, summarize_schedule

#: The splits of an evaluation: weak and strong generalization.
EVALUATION_SPLITS = ("weak", "holdout")


@dataclass
class TestClock:
    """Steps and seconds since an adaptation started, for its metric lines."""

    total_steps: int = 0
    start: float = field(default_factory=time.perf_counter)

    def wall(self) -> float:
        return time.perf_counter() - self.start


class TestableRun:
    """A loaded run that can meet unseen tasks. Subclasses have ``cfg`` (with ``env``,
    ``structure``, ``seed``, ``split_seed``), ``rd`` (:class:`~ghp_pyro.run_dir.RunDir`) and
    ``family``, and define :meth:`adapt_task` (or :meth:`adapt_tasks`) and
    :meth:`test_episodes`."""

    cfg: Any
    rd: RunDir
    family: TaskFamily
    #: What the progress bar calls an adaptation of this kind of run.
    progress_name = "adapt"
    #: Whether :meth:`adapt_tasks` takes a schedule of changes (``--switch``, ``--on-change``).
    takes_schedule = False

    def test_episodes(self, evaluation: bool) -> int:
        """The default number of test episodes per task (of ``evaluate`` or of ``adapt``)."""
        raise NotImplementedError

    def adapt_task(self, task_index: int, task: Task, episodes: int, clock: TestClock
                   ) -> Iterator[dict]:
        """Meet ``task`` (the ``task_index``-th of its split) for ``episodes`` episodes, yielding
        each episode's metrics line (``clock`` gives its ``total_steps`` and ``wall_s``)."""
        raise NotImplementedError

    def adapt_tasks(self, tasks: list[Task], episodes: int, clock: TestClock,
                    schedule: Schedule | None = None) -> Iterator[dict]:
        """Meet every task of a split, yielding the metrics lines in a fixed order. By
        default one task after another (:meth:`adapt_task`); a run kind that can meet them
        together (a GHP-MDP fit, in lockstep) overrides this instead, and may take a
        ``schedule`` of changes (:mod:`ghp_pyro.switching`; it then sets
        :attr:`takes_schedule`)."""
        for ti, task in enumerate(tasks):
            yield from self.adapt_task(ti, task, episodes, clock)

    def adaptation_dir(self, split: str, schedule: Schedule | None = None,
                       out_name: str | None = None) -> Path:
        """Where :meth:`adapt` writes an adaptation to ``split``: ``adapt/<out_name or
        split>/``, with a ``schedule`` of changes ``adapt/<split>_<schedule>/``."""
        name = out_name or self.family.canonical_spec(split)
        return self.rd.adapt_dir(name if schedule is None or schedule.is_plain
                                 else f"{name}_{schedule.name()}")

    def adapt(self, split: str = "holdout", episodes: int | None = None,
              progress: Progress | None = None, out_name: str | None = None,
              schedule: Schedule | None = None) -> dict:
        """Test-time learning on each task of ``split`` (a split name or one task string);
        writes ``adapt/<out_name or split>/`` (with a ``schedule`` of changes,
        ``adapt/<split>_<schedule>/``) and returns its summary."""
        progress = progress or Progress()
        tasks = self.family.resolve_tasks(split, self.cfg.split_seed)
        episodes = self.test_episodes(evaluation=False) if episodes is None else episodes
        if episodes < 1:
            raise RunError(f"episodes must be at least 1, not {episodes}")
        plain = schedule is None or schedule.is_plain
        if not plain and not self.takes_schedule:  # refused before anything is written
            raise RunError(f"a {self.progress_name} run takes no --switch or --on-change")
        if not plain:
            last = max((s.episode for s in schedule.switches if s.episode is not None),
                       default=None)
            if last is not None and last >= episodes:
                raise RunError(f"--switch in episode {last + 1}, but the test has {episodes} "
                               f"episode{'s' if episodes > 1 else ''} (--episodes)")
        out = self.adaptation_dir(split, None if plain else schedule, out_name)
        out.mkdir(parents=True, exist_ok=True)
        self.rd.remove_stale_temp_files()
        # summary.json marks a complete adaptation: gone first, written last, so that a killed
        # one is never read as complete (plots leave such a directory out).
        (out / "summary.json").unlink(missing_ok=True)
        metrics_path = out / "metrics.jsonl"
        self.rd.write_metrics([], metrics_path)
        lines: list[dict] = []
        clock = TestClock()
        progress.start(len(tasks) * episodes, 0, f"{self.progress_name} {split}")
        try:
            lines_of = (self.adapt_tasks(tasks, episodes, clock) if plain
                        else self.adapt_tasks(tasks, episodes, clock, schedule))
            for line in lines_of:
                clock.total_steps = line["total_steps"]
                lines.append(line)
                self.rd.append_metric(line, metrics_path)
                progress.advance(line)
        finally:
            progress.close()
        summary = summarize_adapt(self.cfg, split, lines)
        if not plain:
            summary["schedule"] = summarize_schedule(schedule, lines)
        write_json(out / "summary.json", summary)
        return summary

    def evaluate(self, episodes: int | None = None, progress: Progress | None = None) -> dict:
        """Weak and strong generalization: :meth:`adapt` on the ``weak`` and ``holdout`` splits
        (those the family has); writes ``evaluation.json`` and updates ``summary.json``."""
        episodes = self.test_episodes(evaluation=True) if episodes is None else episodes
        result: dict[str, Any] = {"env": self.cfg.env, "structure": self.cfg.structure,
                                  "seed": self.cfg.seed, "episodes_per_task": episodes,
                                  "splits": {}}
        for split in EVALUATION_SPLITS:
            if not self.family.split(split, self.cfg.split_seed):
                continue
            result["splits"][split] = self.adapt(split, episodes, progress,
                                                 out_name=f"eval_{split}")
        return record_evaluation(self.rd, result)
