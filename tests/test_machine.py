"""The machine a run runs on: its idle cores, which set a command's default thread count."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

# free_cores is bound at import, before conftest's session-wide fixture stands in for it.
from ghp_pyro import machine
from ghp_pyro.machine import free_cores, usable_cores

BUSY_LOOP = "while True: pass"


def _cores_limited_by_quota() -> bool:
    """A cgroup CPU quota: /proc/stat then counts CPUs beyond what this process gets."""
    try:
        return Path("/sys/fs/cgroup/cpu.max").read_text().split()[0] != "max"
    except (OSError, IndexError):
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/stat")
@pytest.mark.skipif(os.cpu_count() != usable_cores() or _cores_limited_by_quota(),
                    reason="/proc/stat counts CPUs this process may not use")
def test_free_cores_sees_programs_that_hold_every_core_and_threads_stay_at_least_one(
        monkeypatch):
    cores = usable_cores()
    busy = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(cores)]
    try:
        time.sleep(0.5)  # the interpreters started and spinning
        assert free_cores(window_s=0.5) == 0
        monkeypatch.setattr(machine, "free_cores", free_cores)  # the real measurement
        assert machine.default_threads() == 1
    finally:
        for p in busy:
            p.kill()
            p.wait()


def test_free_cores_without_proc_stat_is_every_usable_core(monkeypatch):
    monkeypatch.setattr(machine, "_cpu_times", lambda: None)
    assert free_cores() == usable_cores() >= 1
