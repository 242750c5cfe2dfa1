"""Every kind of saved run behind one door: :func:`load_run` reads a run directory's ``kind``
(``config.yaml``) and loads a GHP-MDP fit (:class:`ghp_pyro.adaptation.FittedRun`) or a PEARL
run (:class:`ghp_pyro.baselines.pearl.PearlRun`); both are
:class:`~ghp_pyro.evaluation.TestableRun` with ``adapt`` and ``evaluate``.
:func:`load_posterior_run` loads the run whose posteriors ``ghp-pyro plot`` draws.
"""

from __future__ import annotations

import os
from pathlib import Path

from ghp_pyro.adaptation import FittedRun
from ghp_pyro.baselines.pearl import PearlRun
from ghp_pyro.evaluation import TestableRun
from ghp_pyro.run_dir import KINDS, RunDir, RunError

_LOADERS = {"fit": FittedRun.load, "pearl": PearlRun.load}


def load_run(run_dir: str | os.PathLike, device: str | None = None) -> TestableRun:
    """The run in ``run_dir`` at its last checkpoint, on ``device`` (default: its own).

    :raises RunError: when ``run_dir`` holds no run, or one of an unknown kind.
    """
    rd = RunDir(run_dir)
    if not rd.config.exists():
        raise RunError(f"{rd.path} is not a run directory (no config.yaml)")
    kind = rd.kind
    if kind not in _LOADERS:
        raise RunError(f"{rd.path} holds a run of kind {kind!r}; valid: {', '.join(KINDS)}")
    return _LOADERS[kind](rd.path, device)


def posterior_run_dir(run_dirs: list[Path]) -> Path | None:
    """The run whose posteriors ``ghp-pyro plot`` draws: the first fitted run with a
    checkpoint; ``None`` where there is none."""
    runs = [RunDir(d) for d in run_dirs]
    fitted = [r for r in runs if r.config.exists() and r.checkpoint.exists() and r.kind == "fit"]
    return fitted[0].path if fitted else None


def load_posterior_run(run_dirs: list[Path]) -> FittedRun | None:
    """The run of :func:`posterior_run_dir`, loaded on the CPU; ``None`` where none of
    ``run_dirs`` is a fitted run with a checkpoint.

    :raises CheckpointError: when its checkpoint does not load.
    """
    chosen = posterior_run_dir(run_dirs)
    # reads the guide only: a cuda run plots anywhere, and its summary.json is not read
    return None if chosen is None else FittedRun.load(chosen, device="cpu",
                                                      rewrites_summary=False)
