"""Benchmark: what saving a fit's replay buffer costs over a run, in bytes and seconds.

A synthetic run of ``episodes`` episodes of ``steps`` transitions (by default the paper's Ant
scale, about 372,000 transitions of a 27-dimensional observation and 8-dimensional action)
saved after every episode two ways, in one process:

- *episode files* (what a fit does, :class:`~ghp_pyro.buffer.EpisodeStore`): each episode's
  transitions written once, the checkpoint holding their manifest; linear in the data;
- *whole buffer* (what a fit did before): the checkpoint holding every transition, rewritten
  after every episode; quadratic. Timed at ``whole_samples`` points of the run and summed
  from them (the cost of a save is linear in the buffer's size), since the full run writes
  tens of gigabytes.

Memory: appending an episode to the buffer (capacity doubling) against concatenating the whole
buffer each time (``torch.cat``, as before), timed over the whole run.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ghp_pyro.buffer import EpisodeStore, ReplayBuffer
from ghp_pyro.checkpoint import save_checkpoint
from ghp_pyro.envs.families import get_family


def bench_storage(episodes: int = 372, steps: int = 1000, obs_dim: int = 27, act_dim: int = 8,
                  whole_samples: int = 8, directory: str | Path | None = None) -> dict:
    """Bytes written and seconds spent saving, per scheme; see the module docstring."""
    family = get_family("crippled-leg-direction-ant")
    tasks = family.split("train")
    gen = torch.Generator().manual_seed(0)

    def episode_rows() -> tuple:
        return (torch.randn(steps, obs_dim, generator=gen), torch.rand(steps, act_dim,
                generator=gen), torch.randn(steps, obs_dim, generator=gen),
                torch.randn(steps, generator=gen))

    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        root = Path(tmp)
        # Episode files: every episode saved as a fit saves it.
        buffer, store, stored = ReplayBuffer(family, tasks), EpisodeStore(root / "files"), []
        files_bytes, files_s, append_s = 0, 0.0, 0.0
        for k in range(episodes):
            rows = episode_rows()
            t0 = time.perf_counter()
            start = len(buffer)
            buffer.add(tasks[k % len(tasks)], *rows)
            t1 = time.perf_counter()
            stored.append(store.write(k, buffer, start))
            save_checkpoint(root / "checkpoint.pt", {"buffer": EpisodeStore.manifest(buffer,
                                                                                     stored)})
            t2 = time.perf_counter()
            append_s += t1 - t0
            files_s += t2 - t1
            files_bytes += store.path(k).stat().st_size + (root / "checkpoint.pt").stat().st_size
        # Whole buffer: a save at a few sizes of the same buffer, then summed over every size.
        sizes = np.unique(np.linspace(1, episodes, whole_samples).round().astype(int))
        measured = []
        for n in sizes:
            part = ReplayBuffer(family, tasks, *buffer.columns(n * steps).values())
            t0 = time.perf_counter()
            save_checkpoint(root / "whole.pt", {"buffer": part.state_dict()})
            measured.append((int(n), time.perf_counter() - t0,
                             (root / "whole.pt").stat().st_size))
        ns = np.array([m[0] for m in measured], dtype=float)
        every = np.arange(1, episodes + 1, dtype=float)
        whole_s = float(np.interp(every, ns, [m[1] for m in measured]).sum())
        whole_bytes = float(np.interp(every, ns, [m[2] for m in measured]).sum())
        # The buffer in memory as before: the whole of it concatenated at every episode.
        cat_s, columns = 0.0, None
        gen.manual_seed(0)
        for _ in range(episodes):
            rows = episode_rows()
            t0 = time.perf_counter()
            columns = rows if columns is None else tuple(torch.cat([c, r])
                                                         for c, r in zip(columns, rows))
            cat_s += time.perf_counter() - t0
    transitions = episodes * steps
    return {
        "episodes": episodes, "steps": steps, "transitions": transitions,
        "obs_dim": obs_dim, "act_dim": act_dim,
        "episode_files": {"bytes": files_bytes, "save_s": round(files_s, 3),
                          "bytes_per_transition": round(files_bytes / transitions, 1)},
        "whole_buffer": {"bytes": whole_bytes, "save_s": round(whole_s, 3),
                         "bytes_per_transition": round(whole_bytes / transitions, 1),
                         "measured": [{"episodes": n, "save_s": round(s, 4), "bytes": b}
                                      for n, s, b in measured]},
        "append_s": {"doubling": round(append_s, 3), "concatenate": round(cat_s, 3)},
    }
