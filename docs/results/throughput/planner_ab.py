"""The planning step before and after lockstep, timed interleaved in one process.

Usage: ``python docs/results/throughput/planner_ab.py /path/to/worktree-of-de8432a``

The old planner and nets are copied out of the given worktree (the commit before lockstep planning)
into a temporary package ``oldghp``, so both versions run in this process on the same weights:
the old one task at a time, the new one task at a time and all tasks in lockstep. Shapes: the
``cpu`` preset's on cartpole-swingup (10 tasks, 5 members, 2x64 dynamics with a latent of 8,
2x64 reward with one variance and a latent of 4, population 100, 10 particles, horizon 15,
3 iterations). Prints the median milliseconds of a planning step of all tasks.
"""

from __future__ import annotations

import re
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from ghp_pyro.nets import GaussianEnsemble
from ghp_pyro.planning import CEMConfig, CEMPlanner, LearnedModel


def old_package(worktree: Path, into: Path) -> None:
    root = into / "oldghp"
    (root / "planning").mkdir(parents=True)
    for name in ("nets.py", "validation.py"):
        shutil.copy(worktree / "ghp_pyro" / name, root / name)
    for f in (worktree / "ghp_pyro" / "planning").glob("*.py"):
        shutil.copy(f, root / "planning" / f.name)
    (root / "__init__.py").write_text("")
    for f in root.rglob("*.py"):
        f.write_text(re.sub(r"\bghp_pyro\b", "oldghp", f.read_text()))


def planners(worktree: Path, tasks: int = 10) -> tuple:
    """The old and the new planner on the same random nets, with every task's observation
    and latents: ``(old, new, obs [T, ds], latents {key: [T, N, d]})``."""
    tmp = Path(tempfile.mkdtemp())
    old_package(worktree, tmp)
    sys.path.insert(0, str(tmp))
    from oldghp.nets import GaussianEnsemble as OldEnsemble
    from oldghp.planning import CEMConfig as OldConfig
    from oldghp.planning import CEMPlanner as OldPlanner
    from oldghp.planning import LearnedModel as OldModel

    torch.manual_seed(0)
    dyn = GaussianEnsemble((5, 1), 8, 5, (64, 64), 5)
    rew = GaussianEnsemble((5, 1, 5), 4, 1, (64, 64), 5, heteroscedastic=False)
    with torch.no_grad():
        dyn.target_scale.fill_(0.05)  # bounded random trajectories, like a trained model's
    old_dyn = OldEnsemble((5, 1), 8, 5, (64, 64), 5)
    old_rew = OldEnsemble((5, 1, 5), 4, 1, (64, 64), 5, heteroscedastic=False)
    old_dyn.load_state_dict(dyn.state_dict())
    old_rew.load_state_dict(rew.state_dict())
    z = {"dynamics": torch.randn(tasks, 30, 8), "reward": torch.randn(tasks, 30, 4)}
    obs = torch.randn(tasks, 5)
    new = CEMPlanner(LearnedModel(dyn, rew), [-1.0], [1.0], CEMConfig())
    old = OldPlanner(OldModel(old_dyn, old_rew), [-1.0], [1.0], OldConfig())
    return old, new, obs, z


def main(worktree: Path, tasks: int = 10, rounds: int = 5) -> None:
    old, new, obs, z = planners(worktree, tasks)
    times: dict[str, list[float]] = {"before, one task at a time": [],
                                     "after, one task at a time": [],
                                     "after, all tasks in lockstep": []}
    for rnd in range(rounds + 1):  # round 0 warms up
        t0 = time.perf_counter()
        for i in range(tasks):
            old.plan(obs[i], {k: v[i] for k, v in z.items()})
        t1 = time.perf_counter()
        for i in range(tasks):
            new.plan(obs[i], {k: v[i] for k, v in z.items()})
        t2 = time.perf_counter()
        new.reset(tasks)
        new.plan_tasks(obs, z)
        t3 = time.perf_counter()
        if rnd:
            for key, t in zip(times, (t1 - t0, t2 - t1, t3 - t2)):
                times[key].append(t)
    for key, values in times.items():
        print(f"{key:30} {1000 * statistics.median(values):7.1f} ms")
    first, last = (statistics.median(v) for v in (times[k] for k in list(times)[::2]))
    print(f"speedup {first / last:.2f}x ({torch.get_num_threads()} threads)")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
