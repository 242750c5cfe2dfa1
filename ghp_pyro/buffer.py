"""Transitions with the factor values of their task, and the minibatches a structure sees.

Every transition remembers which training task it came from; a task's *contexts* are the
indices a structure plates over: its index among the training tasks (``"task"``, the joint
model's plate) and the index of each factor's value (``factor.name``, the structured model's
plates). The test task of adaptation is the single context 0 of plates of size 1.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import torch

from ghp_pyro.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from ghp_pyro.envs.families import Task, TaskFamily

TASK_CONTEXT = "task"


@dataclass(frozen=True)
class Context:
    """Where one task sits in every plate: ``indices[name]`` of ``sizes[name]`` values."""

    indices: dict[str, int]
    sizes: dict[str, int]
    is_test: bool = False

    @staticmethod
    def test(family: TaskFamily, index: int = 0, count: int = 1) -> Context:
        """The context of test task ``index`` of ``count`` adapted together: fresh latents of
        its own, one per plate (each test task is its own context of every plate)."""
        names = [TASK_CONTEXT] + [f.name for f in family.factors]
        return Context({n: index for n in names}, {n: count for n in names}, is_test=True)


def context_sizes(family: TaskFamily, tasks: list[Task]) -> dict[str, int]:
    """Plate sizes: the number of training tasks and of each factor's values."""
    return {TASK_CONTEXT: len(tasks), **{f.name: len(f.all_values) for f in family.factors}}


def task_context(family: TaskFamily, tasks: list[Task], task: Task) -> Context:
    """The context of a training task."""
    idx = {TASK_CONTEXT: tasks.index(task)}
    idx.update(zip((f.name for f in family.factors), family.indices(task)))
    return Context(idx, context_sizes(family, tasks))


@dataclass
class TransitionBatch:
    """A minibatch laid out per ensemble member: tensors ``[E, B, ...]``.

    :param positions: the subsample positions ``[B]`` inside each member's bootstrap of the data;
        the ``transitions`` plate scales by ``num_data / B`` from them.
    :param contexts: per plate name, the context index of every row ``[E, B]``.
    :param num_contexts: per plate name, the plate's size.
    :param row_weight: ``[B]``, each row's weight in the likelihood, or ``None`` (all 1): a
        batch of several test tasks' minibatches weighs each task's rows by its own
        ``N_t / B_t``, so that each task's ELBO is what it would be alone.
    """

    obs: torch.Tensor
    act: torch.Tensor
    next_obs: torch.Tensor
    reward: torch.Tensor
    contexts: dict[str, torch.Tensor]
    num_contexts: dict[str, int]
    num_data: int
    positions: torch.Tensor
    probe: bool = False
    row_weight: torch.Tensor | None = None

    def select(self, z: torch.Tensor, name: str) -> torch.Tensor:
        """Each row's latent from per-context latents ``z [..., n, d]`` -> ``[..., E, B, d]``.

        Latents sampled under a plate at dim -1 come as ``[n, d]``, or ``[P, 1, n, d]`` with
        vectorized particles (the particle plate sits left of the model's two plates).
        """
        n, d = z.shape[-2:]
        if self.probe and n != self.num_contexts[name]:  # the model's first run: not per SVI step
            raise ValueError(
                f"batch.select(z, {name!r}): z holds {n} latents at dim -2, the {name!r} plate "
                f"has {self.num_contexts[name]} contexts; sample z under pyro.plate(..., "
                f"batch.num_contexts[{name!r}], dim=-1)")
        if z.dim() > 2:
            z = z.reshape(-1, n, d)
            return z[:, self.contexts[name]]
        return z[self.contexts[name]]

    def to(self, device: torch.device | str) -> TransitionBatch:
        """The batch on ``device``."""
        if self.obs.device == torch.device(device):
            return self
        return TransitionBatch(
            self.obs.to(device), self.act.to(device), self.next_obs.to(device),
            self.reward.to(device), {k: v.to(device) for k, v in self.contexts.items()},
            self.num_contexts, self.num_data, self.positions.to(device), self.probe,
            None if self.row_weight is None else self.row_weight.to(device),
        )

    @property
    def ensemble_size(self) -> int:
        return self.obs.shape[0]

    @staticmethod
    def probe_for(context: Context | list[Context], obs_dim: int, act_dim: int
                  ) -> TransitionBatch:
        """A batch of one row per context (of one set of plates) that carries only the
        contexts, to read a model's latents."""
        contexts = context if isinstance(context, list) else [context]
        if any(c.sizes != contexts[0].sizes for c in contexts):
            raise ValueError("contexts probed together must have the same plates")
        zeros, n = torch.zeros, len(contexts)
        return TransitionBatch(
            obs=zeros(1, n, obs_dim), act=zeros(1, n, act_dim), next_obs=zeros(1, n, obs_dim),
            reward=zeros(1, n),
            contexts={k: torch.tensor([[c.indices[k] for c in contexts]], dtype=torch.long)
                      for k in contexts[0].indices},
            num_contexts=dict(contexts[0].sizes), num_data=n,
            positions=torch.arange(n, dtype=torch.long), probe=True,
        )


_COLUMNS = ("obs", "act", "next_obs", "reward", "task_index")


class ReplayBuffer:
    """All transitions so far, each with the index of its task in ``tasks``.

    The columns (``obs``, ``act``, ``next_obs``, ``reward``, ``task_index``) are views of
    storage that doubles its capacity when full, so adding an episode costs time in proportion
    to the episode, not to the buffer.

    :param family: the task family.
    :param tasks: the tasks whose transitions it holds, in plate order.
    """

    def __init__(self, family: TaskFamily, tasks: list[Task], obs: torch.Tensor | None = None,
                 act: torch.Tensor | None = None, next_obs: torch.Tensor | None = None,
                 reward: torch.Tensor | None = None, task_index: torch.Tensor | None = None
                 ) -> None:
        self.family, self.tasks = family, list(tasks)
        if obs is None:
            obs, act, next_obs = torch.zeros(0, 0), torch.zeros(0, 0), torch.zeros(0, 0)
            reward, task_index = torch.zeros(0), torch.zeros(0, dtype=torch.long)
        # Given columns are used as they are (a copy's views): storage of exactly their length,
        # so that adding to one buffer never writes into another's.
        self._storage = {"obs": obs, "act": act, "next_obs": next_obs, "reward": reward,
                         "task_index": task_index}
        self._size = int(task_index.shape[0])
        table = [[i] + list(self.family.indices(t)) for i, t in enumerate(self.tasks)]
        self._context_table = torch.tensor(
            table, dtype=torch.long, device=self.device
        ).reshape(len(self.tasks), -1)
        self._context_names = [TASK_CONTEXT] + [f.name for f in self.family.factors]

    obs = property(lambda self: self._storage["obs"][: self._size])
    act = property(lambda self: self._storage["act"][: self._size])
    next_obs = property(lambda self: self._storage["next_obs"][: self._size])
    reward = property(lambda self: self._storage["reward"][: self._size])
    task_index = property(lambda self: self._storage["task_index"][: self._size])

    def __len__(self) -> int:
        return self._size

    @property
    def device(self) -> torch.device:
        return self._storage["task_index"].device

    def add(self, task: Task, obs, act, next_obs, reward) -> None:
        """Append transitions of ``task`` (array-likes ``[n, ...]``)."""
        def as2d(x):
            return torch.as_tensor(x, dtype=torch.float32, device=self.device).reshape(
                len(reward), -1)

        rows = {"obs": as2d(obs), "act": as2d(act), "next_obs": as2d(next_obs),
                "reward": torch.as_tensor(reward, dtype=torch.float32,
                                          device=self.device).reshape(-1)}
        n = len(rows["reward"])
        rows["task_index"] = torch.full((n,), self.tasks.index(task), dtype=torch.long,
                                        device=self.device)
        self.extend(rows)

    def extend(self, rows: dict[str, torch.Tensor]) -> None:
        """Append rows given as columns (``obs``, ``act``, ``next_obs``, ``reward``,
        ``task_index``)."""
        n = int(rows["task_index"].shape[0])
        if self._size == 0:  # the first rows fix the columns' widths
            self._storage = {k: rows[k].to(self.device).clone() for k in _COLUMNS}
        else:
            self._reserve(self._size + n)
            for k in _COLUMNS:
                self._storage[k][self._size: self._size + n] = rows[k]
        self._size += n

    def _reserve(self, size: int) -> None:
        capacity = int(self._storage["task_index"].shape[0])
        if size <= capacity:
            return
        capacity = max(size, 2 * capacity)
        for k, column in self._storage.items():
            grown = column.new_empty((capacity, *column.shape[1:]))
            grown[: self._size] = column[: self._size]
            self._storage[k] = grown

    def of_task(self, task: Task) -> ReplayBuffer:
        """The transitions of one task, as a buffer of its own."""
        keep = self.task_index == self.tasks.index(task)
        out = ReplayBuffer(self.family, [task]).to(self.device)
        if keep.any():
            out.add(task, self.obs[keep], self.act[keep], self.next_obs[keep], self.reward[keep])
        return out

    def rows(self, index: torch.Tensor) -> ReplayBuffer:
        """The transitions at ``index``, as a buffer of the same tasks."""
        index = index.to(self.device)
        return ReplayBuffer(self.family, self.tasks,
                            *(c[index] for c in self.columns(self._size).values()))

    def bootstrap(self, ensemble_size: int, generator: torch.Generator | None = None):
        """One bootstrap resample of the data per member: indices ``[E, N]``."""
        n = len(self)
        return torch.randint(0, n, (ensemble_size, n), generator=generator)

    def batch(
        self,
        boot: torch.Tensor,
        positions: torch.Tensor,
        context: Context | None = None,
    ) -> TransitionBatch:
        """Gather the rows ``boot[:, positions]``.

        :param context: when given (adaptation), every row is put in that single context
            instead of its task's training contexts.
        """
        positions = positions.to(self.device)
        idx = boot.to(self.device)[:, positions]
        if context is None:
            table = self._context_table[self.task_index[idx]]  # [E, B, plates]
            contexts = {n: table[..., i] for i, n in enumerate(self._context_names)}
            num = context_sizes(self.family, self.tasks)
        else:
            contexts = {n: torch.full_like(idx, v) for n, v in context.indices.items()}
            num = dict(context.sizes)
        return TransitionBatch(
            obs=self.obs[idx], act=self.act[idx], next_obs=self.next_obs[idx],
            reward=self.reward[idx], contexts=contexts, num_contexts=num,
            num_data=boot.shape[1], positions=positions,
        )

    def copy(self) -> ReplayBuffer:
        """A buffer with the same transitions, to extend without touching this one."""
        return ReplayBuffer(self.family, self.tasks, *self.columns(self._size).values())

    def to(self, device: torch.device | str) -> ReplayBuffer:
        """The buffer on ``device``: its batches are gathered there and what it adds goes
        there."""
        return ReplayBuffer(self.family, self.tasks,
                            *(c.to(device) for c in self.columns(self._size).values()))

    def columns(self, stop: int, start: int = 0) -> dict[str, torch.Tensor]:
        """Rows ``start:stop`` of every column (views)."""
        return {k: v[start:stop] for k, v in self._storage.items()}

    def state_dict(self) -> dict:
        """Every transition, in one dict (a checkpoint that holds the buffer whole)."""
        columns = {k: v.clone() for k, v in self.columns(self._size).items()}  # not the storage
        return {**columns, "tasks": [str(t) for t in self.tasks]}

    @classmethod
    def from_state_dict(cls, family: TaskFamily, state: dict) -> ReplayBuffer:
        tasks = [family.parse_task(s) for s in state["tasks"]]
        return cls(family, tasks, *(state[k] for k in _COLUMNS))


class EpisodeStore:
    """A fit's replay buffer on disk as it grows: one file per episode, written once
    (atomically) and never rewritten, so that saving costs time and bytes in proportion to the
    episode. The checkpoint holds the buffer's *manifest*: the tasks and, per episode, its
    index, row count and SHA-256. So a file written after the last checkpoint (by an episode
    that a resume reruns, and rewrites) is never read, and a damaged one is detected.

    :param directory: where the episode files go (a run's ``transitions/``).
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)

    def path(self, episode: int) -> Path:
        return self.directory / f"episode{episode:06d}.pt"

    def write(self, episode: int, buffer: ReplayBuffer, start: int) -> dict:
        """Write the rows ``start:`` of ``buffer`` (episode ``episode``'s); its manifest entry."""
        rows = buffer.columns(len(buffer), start)
        # clone(): a view would save the whole storage behind it
        digest = save_checkpoint(self.path(episode), {k: v.cpu().clone() for k, v in rows.items()})
        return {"episode": episode, "rows": len(buffer) - start, "sha256": digest}

    @staticmethod
    def manifest(buffer: ReplayBuffer, entries: list[dict]) -> dict:
        """What a checkpoint holds of a buffer stored in episode files."""
        return {"tasks": [str(t) for t in buffer.tasks], "episode_files": list(entries)}

    def load(self, family: TaskFamily, state: dict) -> tuple[ReplayBuffer, list[dict]]:
        """The buffer a checkpoint's ``state["buffer"]`` describes, and its manifest entries.

        A checkpoint written before episode files (the whole buffer inside it) loads as well.
        :raises CheckpointError: when a listed file is missing, damaged or of another size.
        """
        if "episode_files" not in state:
            buffer = ReplayBuffer.from_state_dict(family, state)
            return buffer, []
        buffer = ReplayBuffer(family, [family.parse_task(s) for s in state["tasks"]])
        for entry in state["episode_files"]:
            path = self.path(entry["episode"])
            data = path.read_bytes() if path.is_file() else b""
            if hashlib.sha256(data).hexdigest() != entry["sha256"]:
                raise CheckpointError(f"{path} is missing or damaged (its checksum is not the "
                                      "checkpoint's); the run cannot be resumed")
            rows = load_checkpoint(path)
            if int(rows["task_index"].shape[0]) != entry["rows"]:
                raise CheckpointError(f"{path} holds {rows['task_index'].shape[0]} rows, not "
                                      f"the checkpoint's {entry['rows']}")
            buffer.extend(rows)
        return buffer, list(state["episode_files"])
