"""PEARL's per-task replay buffers (:class:`TaskBuffers`) and the context rows the encoder
reads (:func:`context_of`).

A run keeps two: the RL replay buffer the SAC losses sample from, and the encoder buffer the
context is drawn from (Rakelly et al., ICML 2019, sample the context apart from the RL
batch).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from ghp_pyro.checkpoint import CheckpointError
from ghp_pyro.episodes import Episode


class TaskBuffers:
    """A ring buffer of transitions per task, stored as ``[num_tasks, length, ...]`` tensors.

    Storage grows by doubling up to ``capacity`` per task; :meth:`sample` draws a batch for a
    whole meta-batch of tasks with one gather.

    :param num_tasks: number of tasks.
    :param obs_dim: observation size.
    :param act_dim: action size.
    :param capacity: the most transitions a task keeps (the oldest are overwritten).
    :param device: where the tensors live.
    """

    FIELDS = ("obs", "act", "reward", "next_obs", "terminal")

    def __init__(self, num_tasks: int, obs_dim: int, act_dim: int, capacity: int,
                 device: str | torch.device = "cpu") -> None:
        self.num_tasks, self.capacity, self.device = num_tasks, capacity, torch.device(device)
        self.size = torch.zeros(num_tasks, dtype=torch.long)
        self.pos = torch.zeros(num_tasks, dtype=torch.long)
        shapes = {"obs": (obs_dim,), "act": (act_dim,), "reward": (), "next_obs": (obs_dim,),
                  "terminal": ()}
        self.data = {k: torch.zeros(num_tasks, 0, *shapes[k], device=self.device)
                     for k in self.FIELDS}

    @property
    def length(self) -> int:
        """Allocated transitions per task (at most ``capacity``)."""
        return self.data["obs"].shape[1]

    def _reserve(self, n: int) -> None:
        if n <= self.length:
            return
        new = min(self.capacity, max(n, 2 * self.length, 64))
        for k, v in self.data.items():
            pad = torch.zeros(v.shape[0], new - v.shape[1], *v.shape[2:], device=self.device)
            self.data[k] = torch.cat([v, pad], 1)

    def add(self, task: int, obs: np.ndarray, act: np.ndarray, reward: np.ndarray,
            next_obs: np.ndarray, terminal: np.ndarray) -> None:
        """Append one task's transitions (arrays with a leading transition dimension)."""
        values = {"obs": obs, "act": act, "reward": reward, "next_obs": next_obs,
                  "terminal": terminal}
        n = len(reward)
        if n == 0:
            return
        if n > self.capacity:  # only the newest fit
            values = {k: v[-self.capacity:] for k, v in values.items()}
            n = self.capacity
        self._reserve(min(self.capacity, int(self.size[task]) + n))
        idx = (self.pos[task] + torch.arange(n)) % self.capacity
        idx = idx.to(self.device)
        for k, v in values.items():
            self.data[k][task, idx] = torch.as_tensor(np.asarray(v), dtype=torch.float32,
                                                      device=self.device)
        self.pos[task] = (self.pos[task] + n) % self.capacity
        self.size[task] = min(int(self.size[task]) + n, self.capacity)

    def add_episode(self, task: int, episode: Episode) -> None:
        """Append the transitions of an :class:`~ghp_pyro.episodes.Episode`."""
        if not len(episode):
            return
        terminal = np.zeros(len(episode), dtype=np.float32)
        terminal[-1] = float(episode.terminated)  # a time limit is no terminal state
        self.add(task, np.stack(episode.obs), np.stack(episode.act),
                 np.asarray(episode.reward), np.stack(episode.next_obs), terminal)

    def clear(self, task: int) -> None:
        """Forget a task's transitions."""
        self.size[task] = 0
        self.pos[task] = 0

    def sample(self, tasks: Tensor, n: int) -> dict[str, Tensor]:
        """``n`` transitions per task of ``tasks [M]``, uniformly with replacement: ``[M, n, ...]``.

        Draws from torch's global generator. Every task in ``tasks`` must hold data.
        """
        sizes = self.size[tasks]
        if bool((sizes == 0).any()):
            raise ValueError("sampling from an empty task buffer")
        idx = (torch.rand(len(tasks), n) * sizes[:, None]).long()
        t = tasks.to(self.device)[:, None]
        idx = idx.to(self.device)
        return {k: v[t, idx] for k, v in self.data.items()}

    def state_dict(self) -> dict[str, Any]:
        """Sizes, ring positions and the filled part of the storage (tensors only)."""
        used = int(self.size.max()) if self.num_tasks else 0
        return {"capacity": self.capacity, "size": self.size.clone(), "pos": self.pos.clone(),
                **{k: v[:, :used].cpu().clone() for k, v in self.data.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` of buffers of the same tasks and capacity."""
        if state["size"].shape != self.size.shape or state["capacity"] != self.capacity:
            raise CheckpointError("the checkpoint's buffers do not match the run's tasks")
        self.size, self.pos = state["size"].clone(), state["pos"].clone()
        for k in self.FIELDS:
            self.data[k] = state[k].to(self.device).clone()


def context_of(batch: dict[str, Tensor], use_next_obs: bool) -> Tensor:
    """Context rows ``[s, a, r(, s')]`` of a batch of transitions ``[..., N, ...]``."""
    parts = [batch["obs"], batch["act"], batch["reward"][..., None]]
    if use_next_obs:
        parts.append(batch["next_obs"])
    return torch.cat(parts, -1)
