"""Every kind of run behind one door: :func:`load_run` reads a run directory's ``kind``
(``config.yaml``) and loads a GHP-MDP fit (:class:`ghp_pyro.adaptation.Run`) or a PEARL run
(:class:`ghp_pyro.baselines.pearl.PearlRun`); both are :class:`~ghp_pyro.evaluation.TestableRun`
with ``adapt`` and ``evaluate``.
"""

from __future__ import annotations

import os

from ghp_pyro.adaptation import Run
from ghp_pyro.baselines.pearl import PearlRun
from ghp_pyro.evaluation import TestableRun
from ghp_pyro.runs import KINDS, RunDir, RunError

_LOADERS = {"fit": Run.load, "pearl": PearlRun.load}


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
