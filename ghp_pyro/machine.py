"""The machine a run runs on: its CPU, and how many torch threads to use on it.

With torch's default of one thread per core, a fit on a machine busy with other work
thrashes: its OpenMP threads wait for each other on cores that other programs hold (a planning
step at the ``cpu`` preset's sizes ran 12x slower with 2 threads than with 1 beside two other
CPU-bound programs, docs/BENCHMARKS.md). :func:`default_threads` therefore counts the cores
that are idle when a command starts and uses those (at least one).
"""

from __future__ import annotations

import os
import platform
import time

__all__ = ["cpu_model", "default_threads", "free_cores", "usable_cores"]


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _cpu_times() -> tuple[float, float] | None:
    """``(busy, total)`` jiffies of all CPUs from ``/proc/stat``; ``None`` where absent."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = [float(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)  # idle + iowait
    return sum(fields) - idle, sum(fields)


def free_cores(window_s: float = 0.3) -> int:
    """Cores not busy with other work, measured over ``window_s`` seconds (Linux:
    ``/proc/stat``); elsewhere every usable core. This process is idle while it measures."""
    cores = usable_cores()
    before = _cpu_times()
    if before is None:
        return cores
    time.sleep(window_s)
    after = _cpu_times()
    if after is None or after[1] <= before[1]:
        return cores
    busy_fraction = (after[0] - before[0]) / (after[1] - before[1])
    busy = busy_fraction * (os.cpu_count() or cores)
    return max(0, min(cores, cores - round(busy)))


def default_threads() -> int:
    """The torch threads a command uses unless told: the idle cores at its start, at least 1."""
    return max(1, free_cores())


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or the platform's processor string."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"
