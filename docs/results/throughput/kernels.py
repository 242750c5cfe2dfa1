"""Kernels per CEM iteration of one lockstep planning step, at de8432a beside the current planner.

Usage: ``python docs/results/throughput/kernels.py /path/to/worktree-of-de8432a``

Counts the ATen operators that do work (views, reshapes and allocations left out) in
``torch.profiler`` over one planning step at the ``cpu`` preset's shapes: the old planner
planning 10 tasks one after another, the new one planning them in lockstep. Divided by the
3 CEM iterations of the step.
"""

from __future__ import annotations

import collections
import sys
from pathlib import Path

from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).parent))
from planner_ab import planners  # noqa: E402

from ghp_pyro.planning import CEMConfig  # noqa: E402

NO_WORK = {"aten::view", "aten::as_strided", "aten::slice", "aten::expand", "aten::select",
           "aten::alias", "aten::transpose", "aten::reshape", "aten::unsqueeze", "aten::empty",
           "aten::empty_strided", "aten::unbind", "aten::split", "aten::narrow", "aten::t",
           "aten::permute", "aten::squeeze", "aten::detach", "aten::lift_fresh",
           "aten::resolve_conj", "aten::resolve_neg", "aten::_reshape_alias", "aten::result_type",
           "aten::contiguous", "aten::empty_like", "aten::item", "aten::_local_scalar_dense",
           "aten::is_nonzero", "aten::to", "aten::_unsafe_view", "aten::matmul", "aten::chunk",
           "aten::stack", "aten::_to_copy", "aten::zeros", "aten::zero_", "aten::ones",
           "aten::full", "aten::fill_", "aten::clone", "aten::lift"}


def kernels(plan) -> collections.Counter:
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        plan()
    counts = collections.Counter()
    for event in prof.key_averages():
        if event.key.startswith("aten::") and event.key not in NO_WORK:
            counts[event.key] += event.count
    return counts


def main(worktree: Path, tasks: int = 10) -> None:
    old, new, obs, z = planners(worktree, tasks)
    new.reset(tasks)

    def before() -> None:
        for i in range(tasks):
            old.plan(obs[i], {k: v[i] for k, v in z.items()})

    def after() -> None:
        new.plan_tasks(obs, z)

    iterations = CEMConfig().iterations
    for plan in (before, after):
        plan()  # warm-up (and the new planner's folded weights, cached)
    counts = {"before (10 tasks one after another)": kernels(before),
              "after (10 tasks in lockstep)": kernels(after)}
    for name, c in counts.items():
        total = sum(c.values()) / iterations
        top = ", ".join(f"{k.removeprefix('aten::')} {v / iterations:.0f}"
                        for k, v in c.most_common(8))
        print(f"{name}: {total:.0f} kernels per CEM iteration ({top})")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
