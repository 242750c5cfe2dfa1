"""Run directories: the files of one run, and which run a directory holds.

A run directory holds ``config.yaml`` (with the run's ``kind``: ``fit`` for a GHP-MDP fit,
``pearl`` for the PEARL baseline), ``metrics.jsonl`` (one line per episode, appended and
fsynced), ``checkpoint.pt`` (:mod:`ghp_pyro.checkpoint`), ``summary.json``
(:mod:`ghp_pyro.summaries`), ``oracle.json``, ``evaluation.json`` and ``adapt/<split or
task>/``. Every file but the appended metrics is replaced atomically
(:func:`ghp_pyro.files.write_text`), so a crash never leaves a half-written one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import yaml

from ghp_pyro.files import load_yaml, write_json, write_text
from ghp_pyro.scores import MIN_ORACLE_RETURN

KINDS = ("fit", "pearl")


class RunError(ValueError):
    """A run directory that cannot be used as asked; one line naming the problem."""


class RunDir:
    """The files of one run."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    config = property(lambda self: self.path / "config.yaml")
    metrics = property(lambda self: self.path / "metrics.jsonl")
    checkpoint = property(lambda self: self.path / "checkpoint.pt")
    summary = property(lambda self: self.path / "summary.json")
    oracle = property(lambda self: self.path / "oracle.json")
    evaluation = property(lambda self: self.path / "evaluation.json")
    transitions = property(lambda self: self.path / "transitions")

    def remove_stale_temp_files(self) -> list[Path]:
        """Delete the temporary files an interrupted atomic write left (``*.tmp``: a write is
        complete only once renamed), here and in ``transitions/`` and ``adapt/*/``; the run
        directory must not be in use by another process."""
        stale = [p for pattern in ("*.tmp", "transitions/*.tmp", "adapt/*/*.tmp")
                 for p in self.path.glob(pattern)]
        for p in stale:
            p.unlink(missing_ok=True)
        return stale

    def adapt_dir(self, split: str) -> Path:
        return self.path / "adapt" / split.replace("=", "-").replace(",", "_")

    def read_config(self) -> dict[str, Any]:
        """``config.yaml`` as a dict (empty where it is missing or not a mapping)."""
        try:
            data = load_yaml(self.config.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            return {}
        return data if isinstance(data, dict) else {}

    @property
    def kind(self) -> str:
        """The kind of run the directory holds, from its config (``fit`` by default)."""
        return str(self.read_config().get("kind", "fit"))

    def check_summary(self, rewrite: str) -> None:
        """``summary.json``, where there is one, must be a JSON object (an evaluation rewrites
        it at its end): else a one-line :class:`RunError`, before any work, saying how to
        rewrite it (``rewrite``: the command that does)."""
        if not self.summary.exists():
            return
        try:
            summary = json.loads(self.summary.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            problem = "is not valid JSON (truncated?)"
        else:
            if isinstance(summary, dict):
                return
            problem = "is not a JSON object"
        raise RunError(f"{self.summary} {problem}; delete it and run `{rewrite}` to rewrite it")

    def adaptations(self) -> dict[str, Path]:
        """The run's complete adaptations by name (``adapt/<name>/``, sorted): those with a
        ``summary.json``, which an adaptation writes last and removes first, so that one
        killed halfway is not among them (:meth:`incomplete_adaptations`)."""
        return {p.name: p for p in self._adapt_dirs() if (p / "summary.json").is_file()}

    def incomplete_adaptations(self) -> list[Path]:
        """``adapt/<name>/`` directories of adaptations that did not finish (no summary)."""
        return [p for p in self._adapt_dirs() if not (p / "summary.json").is_file()]

    def _adapt_dirs(self) -> list[Path]:
        root = self.path / "adapt"
        return sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []

    def read_metrics(self, path: Path | None = None) -> list[dict]:
        path = path or self.metrics
        if not path.exists():
            return []
        lines = []
        for line in path.read_text().splitlines():
            try:
                lines.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by a crash: everything after it is gone too
        return lines

    def failed_oracle_tasks(self) -> set[str]:
        """The tasks of ``oracle.json`` with a return below :data:`MIN_ORACLE_RETURN`; a
        switched schedule's oracle (the one with ``return_after_switch``) scores only its own
        switched episodes, so it fails no task here."""
        if not self.oracle.exists():
            return set()
        failed = set()
        for key, value in json.loads(self.oracle.read_text()).items():
            if isinstance(value, dict) and "return_after_switch" in value:
                continue
            ret = value["return"] if isinstance(value, dict) else value
            if ret is not None and abs(ret) < MIN_ORACLE_RETURN:
                failed.add(key.split("|", 1)[0])  # keys are "task|steps|penalty[|...]"
        return failed

    def read_scored_metrics(self, path: Path | None = None) -> list[dict]:
        """:meth:`read_metrics` with no ``oracle_fraction`` on the tasks whose oracle failed
        (:meth:`failed_oracle_tasks`): so lines written under an older, lower cut-off read as
        :func:`fraction` scores new ones."""
        failed = self.failed_oracle_tasks()
        return [dict(m, oracle_fraction=None) if m.get("task") in failed else m
                for m in self.read_metrics(path)]

    def write_metrics(self, lines: list[dict], path: Path | None = None) -> None:
        write_text(path or self.metrics, "".join(json.dumps(x) + "\n" for x in lines))

    def append_metric(self, line: dict, path: Path | None = None) -> None:
        with open(path or self.metrics, "a") as f:
            f.write(json.dumps(line) + "\n")
            f.flush()
            os.fsync(f.fileno())


def first_difference(saved: dict[str, Any], wanted: dict[str, Any]
                     ) -> tuple[str, Any, Any] | None:
    """The first key (in ``wanted``'s order, then ``saved``'s) whose value differs between a
    run's saved settings and the wanted ones, as ``(key, saved value, wanted value)``; ``None``
    when they agree. The one test of whether a run directory holds the run asked for."""
    for key in dict.fromkeys([*wanted, *saved]):
        if saved.get(key) != wanted.get(key):
            return key, saved.get(key), wanted.get(key)
    return None


def on_device(cfg: Any, device: str | None, run_dir: str | os.PathLike) -> Any:
    """A run's config moved to ``device`` (``None``: where it was configured), e.g. a run
    trained on a GPU evaluated on a laptop; a CUDA device this machine lacks is a RunError."""
    import dataclasses

    if device is not None:
        cfg = dataclasses.replace(cfg, device=device)
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise RunError(f"{run_dir} runs on cuda, which is not available here; valid: cpu "
                       "(--device cpu)")
    return cfg


def structure_label(structure: str) -> str:
    """The short name of a structure: its name, or a ``.py`` file's stem."""
    return Path(structure).stem if str(structure).endswith(".py") else str(structure)


def structure_of(rd: RunDir) -> str:
    """The structure a run directory holds (a user's file: its name without ``.py``)."""
    return structure_label(load_yaml(rd.config.read_text())["structure"])


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def keep_structure(rd: RunDir, structure: str) -> None:
    """Keep a copy of a structure file in the run directory (``structure/<name>.py``, with
    ``structure/source.json``: where it came from and its SHA-256): the run loads that copy
    from then on, whatever becomes of the original."""
    if not str(structure).endswith(".py"):
        return
    source = Path(structure)
    copy = rd.path / "structure" / source.name
    copy.parent.mkdir(parents=True, exist_ok=True)
    write_text(copy, source.read_text(encoding="utf-8"))
    write_json(copy.parent / "source.json", {"original": str(source), "sha256": _sha256(copy)})


def notify_stderr(message: str) -> None:
    """Tell the user one line on standard error (the default ``notify`` of loading)."""
    print(message, file=sys.stderr)


def keep_family(rd: RunDir, env: str) -> None:
    """Keep a copy of a family file (``env``, a run's ``--env path.py[:NAME]``) in the run
    directory (``family/<name>.py``, with ``family/source.json``: where it came from and its
    SHA-256): the run loads that copy from then on (:func:`run_family`)."""
    from ghp_pyro.envs.user_families import is_family_file, split_spec

    if not is_family_file(env):
        return
    source, _ = split_spec(env)
    copy = rd.path / "family" / source.name
    copy.parent.mkdir(parents=True, exist_ok=True)
    write_text(copy, source.read_text(encoding="utf-8"))
    write_json(copy.parent / "source.json", {"original": env, "sha256": _sha256(copy)})


def run_family(rd: RunDir, env: str, notify: Callable[[str], None] = notify_stderr) -> Any:
    """The family of a run's ``env``: a family file's copy in the run directory
    (:func:`keep_family`; ``notify`` is told, in one line, when the original has changed or
    gone since), known by the original's spec as the run's config names it; else
    :func:`~ghp_pyro.envs.families.get_family` of ``env``."""
    from ghp_pyro.envs.families import get_family
    from ghp_pyro.envs.user_families import is_family_file, split_spec

    if not is_family_file(env):
        return get_family(env)
    original, attribute = split_spec(env)
    copy = rd.path / "family" / original.name
    if not copy.is_file():
        return get_family(env)
    _tell_of_original(rd, original, copy, notify)
    family = get_family(f"{copy}:{attribute}")
    return dataclasses.replace(family, source=env)


def _tell_of_original(rd: RunDir, original: Path, copy: Path,
                      notify: Callable[[str], None]) -> None:
    """One line to ``notify`` where the file a run keeps a copy of has gone or changed."""
    if not original.is_file():
        notify(f"{rd.path}: loading the run's own copy of {original.name} ({copy}); the "
               f"original {original} is gone")
    elif _sha256(original) != _sha256(copy):
        notify(f"{rd.path}: loading the run's own copy of {original.name} ({copy}); the "
               f"original {original} has changed since the fit")


def own_structure(rd: RunDir, cfg: Any, notify: Callable[[str], None] = notify_stderr) -> Any:
    """``cfg`` with its structure file replaced by the run's own copy (:func:`keep_structure`),
    where the run has one; ``notify`` is told, in one line, when the original has changed or
    gone since the fit. A run written before runs kept their copy loads the original."""
    if not str(cfg.structure).endswith(".py"):
        return cfg
    copy = rd.path / "structure" / Path(cfg.structure).name
    if not copy.is_file():
        return cfg
    original = Path(cfg.structure)
    _tell_of_original(rd, original, copy, notify)
    return dataclasses.replace(cfg, structure=str(copy))


def default_run_dir(cfg: Any, root: str | os.PathLike = "runs") -> Path:
    """``<root>/<env>_<structure label>_seed<seed>`` for a config of any kind."""
    return Path(root) / f"{env_label(cfg.env)}_{structure_label(cfg.structure)}_seed{cfg.seed}"


def env_label(env: str) -> str:
    """A run's ``env`` as a directory name says it: the family's name, or a family file's
    stem (and the name after ``:``)."""
    if not env.endswith(".py") and ".py:" not in env:
        return env
    path, _, attribute = env.partition(".py:")
    stem = Path(path if attribute else env).stem
    return f"{stem}-{attribute.lower()}" if attribute else stem


def point_latest(run_dir: Path) -> None:
    """``latest`` beside ``run_dir`` -> ``run_dir`` (a relative symlink), unless a ``latest``
    there is something other than such a link: a user's file or directory is left alone."""
    latest = run_dir.parent / "latest"
    if latest.exists() and not latest.is_symlink():
        warnings.warn(f"{latest} is not a symlink; left as it is, not pointed at {run_dir.name}",
                      stacklevel=2)
        return
    try:
        if latest.is_symlink():
            latest.unlink()
        latest.symlink_to(run_dir.name)
    except OSError:
        pass
