"""Where and with what a run ran: the CPU model and the git commit of the source
(:func:`provenance`), and the versions of the packages its numbers depend on (:func:`versions`);
every kind of run writes both into its ``summary.json``."""

from __future__ import annotations

from pathlib import Path

import torch


def provenance() -> dict[str, str | None]:
    """Where a run ran: the CPU model (fits are deterministic per seed and CPU, not across
    CPUs) and the git commit of the ghp-pyro source it imported, with ``+dirty`` when that
    tree had uncommitted changes (``None`` outside a git checkout)."""
    import subprocess

    from ghp_pyro.machine import cpu_model

    source = Path(__file__).resolve().parent

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(source), *args], capture_output=True,
                                 text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if commit and git("status", "--porcelain", "--untracked-files=no", "--", "."):
        commit += "+dirty"
    return {"cpu": cpu_model(), "commit": commit}


def versions() -> dict[str, str]:
    import gymnasium
    import mujoco
    import pyro

    import ghp_pyro

    return {"ghp_pyro": ghp_pyro.__version__, "pyro": pyro.__version__,
            "torch": torch.__version__, "gymnasium": gymnasium.__version__,
            "mujoco": mujoco.__version__}
