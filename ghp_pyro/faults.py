"""Crash points: places where a test may kill the process, to check that a run directory
survives a kill at the dangerous moments (between a temporary file and its rename, before the
first checkpoint, ...).

``GHP_PYRO_CRASH_AT=<point>[@<n>]`` kills the process with SIGKILL the ``n``-th time (default:
the first) it passes :func:`crash_point` ``(<point>)``. Points: ``episode-logged`` (an
episode's metrics line is written, its transitions and checkpoint not yet) and
``replace:<file name>`` (a file's new contents are complete in a temporary file, not yet
renamed over it, e.g. ``replace:checkpoint.pt`` or ``replace:summary.json``). Unset, a
crash point costs one dictionary lookup.
"""

from __future__ import annotations

import os
import signal
from collections import Counter

ENV = "GHP_PYRO_CRASH_AT"
_passed: Counter[str] = Counter()


def crash_point(point: str) -> None:
    """Kill this process here if ``GHP_PYRO_CRASH_AT`` names ``point`` (and this pass)."""
    wanted = os.environ.get(ENV)
    if not wanted:
        return
    name, _, nth = wanted.partition("@")
    if name != point:
        return
    _passed[point] += 1
    if _passed[point] == int(nth or 1):
        os.kill(os.getpid(), signal.SIGKILL)
