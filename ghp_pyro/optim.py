"""Adam for every parameter of an SVI in one fused step, through ``pyro.optim``.

:class:`pyro.optim.Adam` builds one ``torch.optim.Adam`` per parameter and steps them one by one:
at the small nets of the ``cpu`` preset (22 parameter tensors) that loop costs about as much as
the step's arithmetic. :class:`MultiTensorAdam` is a :class:`~pyro.optim.PyroOptim` that keeps
all parameters in a single ``torch.optim.Adam`` (one param group per distinct setting, e.g. the
nets' weight decay and the guide's none) and steps them together, with torch's fused kernel
(``fused=True``: one kernel per parameter, bias corrections computed inside it) where the
parameters' device and dtype have one, else the multi-tensor path (``foreach=True``; on 2 cores
the fused step of the preset's 24 tensors takes 0.27 ms, the multi-tensor one 0.89 ms, which
also reads every parameter's step count back to Python). The update of each parameter is
Adam's, elementwise as before (the two paths agree to float rounding); its state is saved and
restored per parameter name in the format of :class:`pyro.optim.Adam` (one torch Adam state
dict per parameter), so checkpoints written with either load into the other.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import pyro
import torch
from pyro.optim import PyroOptim

__all__ = ["MultiTensorAdam"]


class MultiTensorAdam(PyroOptim):
    """:class:`pyro.optim.Adam` stepped as one multi-tensor ``torch.optim.Adam``.

    :param optim_args: Adam's settings (``lr``, ``betas``, ``eps``, ``weight_decay``), or a
        callable from a parameter's name to them, as for :class:`pyro.optim.Adam`.
    """

    def __init__(self, optim_args: dict[str, Any] | Callable[..., dict[str, Any]]) -> None:
        super().__init__(torch.optim.Adam, optim_args)
        self._adam: torch.optim.Adam | None = None
        self._groups: dict[tuple, dict[str, Any]] = {}  # settings -> its param group

    def _add(self, param: torch.Tensor) -> None:
        settings = dict(self._get_optim_args(param))
        key = tuple(sorted(settings.items()))
        if self._adam is None:
            kernel = {"fused": True} if _has_fused_adam(param) else {"foreach": True}
            self._adam = torch.optim.Adam([{"params": [param], **settings}], **kernel)
            self._groups[key] = self._adam.param_groups[-1]
        elif key in self._groups:
            self._groups[key]["params"].append(param)
        else:
            self._adam.add_param_group({"params": [param], **settings})
            self._groups[key] = self._adam.param_groups[-1]
        self.optim_objs[param] = self._adam
        name = pyro.get_param_store().param_name(param)
        saved = self._state_waiting_to_be_consumed.pop(name, None)
        if saved is not None and saved.get("state"):
            # One parameter's torch Adam state dict: its only entry is the parameter's.
            (state,) = saved["state"].values()
            self._adam.state[param] = {k: _state_value(k, v, param, self._adam)
                                       for k, v in state.items()}

    def __call__(self, params: Iterable[torch.Tensor], *args: Any, **kwargs: Any) -> None:
        """One Adam step of ``params`` (the SVI step's parameters), all at once."""
        params = list(params)
        for p in params:
            if p not in self.optim_objs:
                self._add(p)
        if self._adam is None:
            return
        # Only the given parameters step, as with one optimizer each: hide the others' grads.
        chosen = {id(p) for p in params}
        hidden = [(p, p.grad) for p in self.optim_objs
                  if id(p) not in chosen and p.grad is not None]
        for p, _ in hidden:
            p.grad = None
        try:
            self._adam.step(*args, **kwargs)
        finally:
            for p, grad in hidden:
                p.grad = grad

    def get_state(self) -> dict[str, dict]:
        """Per parameter name, a torch Adam state dict of that parameter alone."""
        out = {}
        store = pyro.get_param_store()
        if self._adam is None:
            return out
        for group in self._adam.param_groups:
            settings = {k: v for k, v in group.items() if k != "params"}
            for p in group["params"]:
                state = self._adam.state.get(p)
                out[store.param_name(p)] = {
                    "state": {} if not state else {0: dict(state)},
                    "param_groups": [{**settings, "params": [0]}],
                }
        return out


def _has_fused_adam(param: torch.Tensor) -> bool:
    """Whether torch has a fused Adam kernel for ``param``'s device and dtype."""
    return param.device.type in ("cpu", "cuda") and param.is_floating_point()


def _state_value(key: str, value: Any, param: torch.Tensor, adam: torch.optim.Adam) -> Any:
    """A saved Adam state entry, as ``adam``'s kernel expects it (the fused kernel wants the
    step count as a float32 tensor on the parameter's device; ``pyro.optim.Adam`` saves it as
    a CPU tensor or, in old torch, a number)."""
    if not torch.is_tensor(value):
        value = torch.tensor(float(value)) if key == "step" else value
    if not torch.is_tensor(value):
        return value
    if key == "step" and adam.defaults.get("fused"):
        return value.to(device=param.device, dtype=torch.float32, copy=True)
    return value.clone()


class TaskRowsAdam(MultiTensorAdam):
    """:class:`MultiTensorAdam` for the guide of several test tasks adapted together, whose
    parameters hold one row per task: each row steps as if its task were adapted alone.

    A step moves only the rows of the tasks in :attr:`active` (those with data this round):
    the others keep their values and Adam moments, and each row keeps its own step count, so
    that a task whose episode ended early, or whose row was put back at the prior
    (:meth:`reset_rows`), resumes with the bias correction of its own history. Rows of one
    step count step in one fused Adam call, the other rows then put back: with every task
    active and in step, one call, as :class:`MultiTensorAdam`.

    :param optim_args: as :class:`MultiTensorAdam`'s.
    :param row_dims: each parameter whose rows are tasks -> the dim of its rows; a parameter
        not named (a latent shared by the tasks) is one row, which steps when any task does.
    """

    def __init__(self, optim_args: dict[str, Any] | Callable[..., dict[str, Any]],
                 row_dims: dict[torch.Tensor, int]) -> None:
        super().__init__(optim_args)
        self._row_dims = {id(p): d for p, d in row_dims.items()}
        self._steps: dict[int, torch.Tensor] = {}  # id(param) -> each row's step count
        #: the tasks whose rows the next steps move (``None``: all)
        self.active: set[int] | None = None

    def _rows(self, p: torch.Tensor) -> tuple[int | None, int]:
        dim = self._row_dims.get(id(p))
        return dim, 1 if dim is None else p.shape[dim]

    def _counts(self, p: torch.Tensor) -> torch.Tensor:
        if id(p) not in self._steps:
            self._steps[id(p)] = torch.zeros(self._rows(p)[1], dtype=torch.long)
        return self._steps[id(p)]

    def _moving(self, p: torch.Tensor) -> torch.Tensor:
        """Which rows of ``p`` the step moves."""
        dim, rows = self._rows(p)
        if self.active is None:
            return torch.ones(rows, dtype=torch.bool)
        if dim is None:  # shared by the tasks: moves with any of them
            return torch.tensor([bool(self.active)])
        moving = torch.zeros(rows, dtype=torch.bool)
        moving[[i for i in self.active if i < rows]] = True
        return moving

    def __call__(self, params: Iterable[torch.Tensor], *args: Any, **kwargs: Any) -> None:
        params = [p for p in params if p.grad is not None]
        moving = {id(p): self._moving(p) for p in params}
        # each row's count before this step: a row steps once, in the pass of its own count
        before = {id(p): self._counts(p).clone() for p in params}
        counts = sorted({int(c) for p in params for c in before[id(p)][moving[id(p)]]})
        for count in counts:  # (one pass where every moving row has the same history)
            chosen = [p for p in params if (before[id(p)][moving[id(p)]] == count).any()]
            kept = {}
            for p in chosen:
                keep = ~moving[id(p)] | (before[id(p)] != count)
                kept[id(p)] = (keep, self._snapshot(p, keep))
                state = self._adam.state.get(p) if self._adam is not None else None
                if state and "step" in state:
                    state["step"].fill_(count)
            super().__call__(chosen, *args, **kwargs)
            for p in chosen:
                keep, saved = kept[id(p)]
                self._put_back(p, keep, saved)
                self._counts(p)[~keep] += 1

    def _snapshot(self, p: torch.Tensor, keep: torch.Tensor) -> dict[str, torch.Tensor]:
        """The rows ``keep`` of ``p`` and of its Adam moments, to put back after a step."""
        if not keep.any():
            return {}
        dim, _ = self._rows(p)
        state = self._adam.state.get(p, {}) if self._adam is not None else {}
        tensors = {"param": p, **{k: state[k] for k in ("exp_avg", "exp_avg_sq") if k in state}}
        return {k: _select_rows(t, dim, keep).detach().clone() for k, t in tensors.items()}

    @torch.no_grad()
    def _put_back(self, p: torch.Tensor, keep: torch.Tensor, saved: dict) -> None:
        if not keep.any():
            return
        dim, _ = self._rows(p)
        state = self._adam.state[p]
        for key, rows in saved.items():
            _assign_rows(p if key == "param" else state[key], dim, keep, rows)
        for key in ("exp_avg", "exp_avg_sq"):  # moments a first step created: zero in kept rows
            if key not in saved and key in state:
                _assign_rows(state[key], dim, keep, 0.0)

    def row_state(self, p: torch.Tensor, index: int) -> dict[str, torch.Tensor | int]:
        """Task ``index``'s row of ``p``'s optimizer state: its Adam moments (none before its
        first step) and its step count."""
        dim, _ = self._rows(p)
        rows = torch.zeros(self._rows(p)[1], dtype=torch.bool)
        rows[0 if dim is None else index] = True
        state = self._adam.state.get(p, {}) if self._adam is not None else {}
        out: dict[str, torch.Tensor | int] = {
            k: _select_rows(state[k], dim, rows).clone() for k in ("exp_avg", "exp_avg_sq")
            if k in state}
        out["step"] = int(self._counts(p)[rows][0])
        return out

    @torch.no_grad()
    def reset_rows(self, params: Iterable[torch.Tensor], index: int) -> None:
        """Row ``index`` of ``params`` (a parameter shared by the tasks: all of it) starts
        over as under a fresh optimizer: zero moments and no steps."""
        for p in params:
            dim, _ = self._rows(p)
            rows = torch.zeros(self._rows(p)[1], dtype=torch.bool)
            rows[0 if dim is None else index] = True
            state = self._adam.state.get(p) if self._adam is not None else None
            for key in ("exp_avg", "exp_avg_sq"):
                if state and key in state:
                    _assign_rows(state[key], dim, rows, 0.0)
            self._counts(p)[rows] = 0


def _select_rows(t: torch.Tensor, dim: int | None, rows: torch.Tensor) -> torch.Tensor:
    return t if dim is None else t.index_select(dim, rows.nonzero().flatten().to(t.device))


def _assign_rows(t: torch.Tensor, dim: int | None, rows: torch.Tensor,
                 value: torch.Tensor | float) -> None:
    if dim is None:
        t.copy_(value) if torch.is_tensor(value) else t.fill_(value)
        return
    index = rows.nonzero().flatten().to(t.device)
    if torch.is_tensor(value):
        t.index_copy_(dim, index, value)
    else:
        t.index_fill_(dim, index, value)
