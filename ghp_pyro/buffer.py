"""Transitions with the factor values of their task, and the minibatches a structure sees.

Every transition remembers which training task it came from; a task's *contexts* are the
indices a structure plates over: its index among the training tasks (``"task"``, the joint
model's plate) and the index of each factor's value (``factor.name``, the structured model's
plates). The test task of adaptation is the single context 0 of plates of size 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ghp_pyro.envs.families import Task, TaskFamily

TASK_CONTEXT = "task"


@dataclass(frozen=True)
class Context:
    """Where one task sits in every plate: ``indices[name]`` of ``sizes[name]`` values."""

    indices: dict[str, int]
    sizes: dict[str, int]
    is_test: bool = False

    @staticmethod
    def test(family: TaskFamily) -> Context:
        """The context of a test task: fresh latents, one per plate."""
        names = [TASK_CONTEXT] + [f.name for f in family.factors]
        return Context({n: 0 for n in names}, {n: 1 for n in names}, is_test=True)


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
        )

    @property
    def ensemble_size(self) -> int:
        return self.obs.shape[0]

    @staticmethod
    def probe_for(context: Context, obs_dim: int, act_dim: int) -> TransitionBatch:
        """A one-row batch that carries only ``context``, to read a model's latents."""
        zeros = torch.zeros
        return TransitionBatch(
            obs=zeros(1, 1, obs_dim), act=zeros(1, 1, act_dim), next_obs=zeros(1, 1, obs_dim),
            reward=zeros(1, 1),
            contexts={k: torch.full((1, 1), v, dtype=torch.long)
                      for k, v in context.indices.items()},
            num_contexts=dict(context.sizes), num_data=1, positions=torch.zeros(1,
                                                                                 dtype=torch.long),
            probe=True,
        )


@dataclass
class ReplayBuffer:
    """All transitions so far, each with the index of its task in ``tasks``.

    :param family: the task family.
    :param tasks: the tasks whose transitions it holds, in plate order.
    """

    family: TaskFamily
    tasks: list[Task]
    obs: torch.Tensor = field(default=None)  # type: ignore[assignment]
    act: torch.Tensor = field(default=None)  # type: ignore[assignment]
    next_obs: torch.Tensor = field(default=None)  # type: ignore[assignment]
    reward: torch.Tensor = field(default=None)  # type: ignore[assignment]
    task_index: torch.Tensor = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.obs is None:
            self.obs = torch.zeros(0, 0)
            self.act = torch.zeros(0, 0)
            self.next_obs = torch.zeros(0, 0)
            self.reward = torch.zeros(0)
            self.task_index = torch.zeros(0, dtype=torch.long)
        table = [[i] + list(self.family.indices(t)) for i, t in enumerate(self.tasks)]
        self._context_table = torch.tensor(
            table, dtype=torch.long, device=self.device
        ).reshape(len(self.tasks), -1)
        self._context_names = [TASK_CONTEXT] + [f.name for f in self.family.factors]

    def __len__(self) -> int:
        return int(self.task_index.shape[0])

    @property
    def device(self) -> torch.device:
        return self.task_index.device

    def add(self, task: Task, obs, act, next_obs, reward) -> None:
        """Append transitions of ``task`` (array-likes ``[n, ...]``)."""
        def as2d(x):
            return torch.as_tensor(x, dtype=torch.float32, device=self.device).reshape(
                len(reward), -1)

        obs, act, next_obs = as2d(obs), as2d(act), as2d(next_obs)
        reward = torch.as_tensor(reward, dtype=torch.float32, device=self.device).reshape(-1)
        if len(self) == 0:
            self.obs, self.act, self.next_obs = obs, act, next_obs
            self.reward = reward
        else:
            self.obs = torch.cat([self.obs, obs])
            self.act = torch.cat([self.act, act])
            self.next_obs = torch.cat([self.next_obs, next_obs])
            self.reward = torch.cat([self.reward, reward])
        idx = torch.full((len(reward),), self.tasks.index(task), dtype=torch.long,
                         device=self.device)
        self.task_index = torch.cat([self.task_index, idx])

    def of_task(self, task: Task) -> ReplayBuffer:
        """The transitions of one task, as a buffer of its own."""
        keep = self.task_index == self.tasks.index(task)
        out = ReplayBuffer(self.family, [task]).to(self.device)
        if keep.any():
            out.add(task, self.obs[keep], self.act[keep], self.next_obs[keep], self.reward[keep])
        return out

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
        return ReplayBuffer(self.family, self.tasks, self.obs, self.act, self.next_obs,
                            self.reward, self.task_index)

    def to(self, device: torch.device | str) -> ReplayBuffer:
        """The buffer on ``device``: its batches are gathered there and what it adds goes
        there."""
        return ReplayBuffer(self.family, self.tasks, self.obs.to(device), self.act.to(device),
                            self.next_obs.to(device), self.reward.to(device),
                            self.task_index.to(device))

    def state_dict(self) -> dict:
        return {"obs": self.obs, "act": self.act, "next_obs": self.next_obs,
                "reward": self.reward, "task_index": self.task_index,
                "tasks": [str(t) for t in self.tasks]}

    @classmethod
    def from_state_dict(cls, family: TaskFamily, state: dict) -> ReplayBuffer:
        tasks = [family.parse_task(s) for s in state["tasks"]]
        return cls(family, tasks, state["obs"], state["act"], state["next_obs"],
                   state["reward"], state["task_index"])
