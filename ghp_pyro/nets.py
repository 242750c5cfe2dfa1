"""Batched Gaussian MLP ensembles: the dynamics and reward models of a GHP-MDP.

Perez, Such, Karaletsos, AAAI 2020, Section 3: an ensemble of M probabilistic networks, each a
diagonal Gaussian over its target, each trained on its own bootstrap of the data, with point
estimates of the weights (no priors). Here an ensemble is one :class:`~pyro.nn.PyroModule`
whose weights carry a leading member dimension ``[E, in, out]``, so one batched matmul per
layer evaluates every member. Latent inputs enter the first layer through their own weight
block (unstandardized).

Inputs are standardized and targets de-standardized with data statistics kept as buffers; the
predicted log-variance is softly bounded by learned limits (:func:`soft_bound_logvar`), as in
PETS (Chua et al. 2018). A net with a ``log_offset`` models ``log(y + c)`` instead.

:class:`FoldedEnsemble` (from :meth:`GaussianEnsemble.folded`) is a detached, inference-only
view of an ensemble with the standardization folded into the weights, and kernels that write
into caller-provided buffers: the planner's fast rollout
(:class:`~ghp_pyro.planning.LearnedModel`) is built on it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import pyro.distributions as dist
import torch
import torch.nn.functional as F
from pyro.nn import PyroModule
from torch import nn

from ghp_pyro.likelihoods import ShiftedLogNormal, TargetRangeError


class EnsembleLinear(PyroModule):
    """A linear layer for ``E`` members at once: ``[..., E, N, in] -> [..., E, N, out]``."""

    def __init__(self, ensemble_size: int, in_features: int, out_features: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(
            torch.empty(ensemble_size, in_features, out_features).uniform_(-bound, bound)
        )
        self.bias = nn.Parameter(torch.zeros(ensemble_size, 1, out_features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.matmul(x, self.weight) + self.bias


def _spread(x: torch.Tensor) -> torch.Tensor | float:
    """Per-column std for standardizing; 1 where a column (nearly) never varies, as in PETS,
    since dividing by a tiny std would blow any later deviation up a millionfold."""
    if len(x) < 2:
        return 1.0
    std = x.std(0)
    return torch.where(std < 1e-6, torch.ones_like(std), std)


def _member_rows(
    x: torch.Tensor, lead: torch.Size, members: int, share_lead: bool = False
) -> torch.Tensor:
    """``x [..., E or 1, N, d]`` as member-major rows ``[E, prod(lead) * N, d]``.

    With ``share_lead`` an ``x`` without the leading dims is returned as ``[E, N, d]``, once
    for all leading indices (the caller broadcasts it).
    """
    n, d = x.shape[-2:]
    if x.dim() == 2:  # [N, d]: the same rows for every member
        x = x.unsqueeze(0)
    if share_lead and x.dim() == 3:
        return x.expand(members, n, d)
    x = x.expand(*lead, members, n, d).movedim(-3, 0)
    return x.reshape(members, -1, d)


def soft_bound_logvar(
    raw: torch.Tensor, min_logvar: torch.Tensor, max_logvar: torch.Tensor
) -> torch.Tensor:
    """PETS' soft bounds on a predicted log-variance: smooth in ``raw``, it approaches
    ``max_logvar`` from below and ``min_logvar`` from above (standardized target units).

    The one definition of the bounds: :meth:`GaussianEnsemble.forward` and
    :class:`FoldedEnsemble` both call it.
    """
    logvar = max_logvar - F.softplus(max_logvar - raw)
    return min_logvar + F.softplus(logvar - min_logvar)


class GaussianEnsemble(PyroModule):
    """An ensemble of MLPs predicting a diagonal Gaussian over a target.

    :param input_dims: sizes of the observed input parts (e.g. ``(obs_dim, act_dim)``); they are
        standardized and concatenated.
    :param latent_dim: size of the latent input (0 for none); enters unstandardized.
    :param output_dim: size of the target.
    :param hidden: hidden layer sizes, e.g. ``(256, 256, 256)``.
    :param ensemble_size: number of members ``E``.
    :param heteroscedastic: predict the log-variance from the inputs (PETS). ``False`` learns
        one log-variance per member and output dimension instead, so that every row weighs the
        same in the fit of the mean: with a sparse target (a reward that is zero almost
        everywhere) a heteroscedastic net explains its rare large values away as noise.
    :param log_offset: ``None``: the Gaussian is over the target. ``c > 0``: over
        ``log(target + c)`` (the target must stay above ``-c``): :meth:`distribution` is then
        a :class:`~ghp_pyro.likelihoods.ShiftedLogNormal`, and the mean, variance and
        standardization are those of the log-scale target.
    """

    def __init__(
        self,
        input_dims: Sequence[int],
        latent_dim: int,
        output_dim: int,
        hidden: Sequence[int],
        ensemble_size: int,
        heteroscedastic: bool = True,
        log_offset: float | None = None,
    ) -> None:
        super().__init__()
        if log_offset is not None and not log_offset > 0:
            raise ValueError(f"log_offset must be positive or None, got {log_offset!r}")
        self.heteroscedastic = bool(heteroscedastic)
        self.log_offset = None if log_offset is None else float(log_offset)
        self.input_dims = tuple(int(d) for d in input_dims)
        self.input_dim = sum(self.input_dims)
        self.latent_dim = int(latent_dim)
        self.output_dim = int(output_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.ensemble_size = int(ensemble_size)
        if not self.hidden:
            raise ValueError("an ensemble needs at least one hidden layer")
        sizes = (self.input_dim + self.latent_dim, *self.hidden)
        # A PyroModule container, indexed (never sliced), so every layer keeps its Pyro name.
        self.layers = PyroModule[nn.ModuleList](
            [EnsembleLinear(ensemble_size, i, o) for i, o in zip(sizes[:-1], sizes[1:])]
        )
        self.head = EnsembleLinear(ensemble_size, self.hidden[-1], 2 * output_dim)
        self.max_logvar = nn.Parameter(torch.full((ensemble_size, 1, output_dim), 0.5))
        self.min_logvar = nn.Parameter(torch.full((ensemble_size, 1, output_dim), -10.0))
        self.register_buffer("input_loc", torch.zeros(self.input_dim))
        self.register_buffer("input_scale", torch.ones(self.input_dim))
        self.register_buffer("target_loc", torch.zeros(output_dim))
        self.register_buffer("target_scale", torch.ones(output_dim))
        if self.log_offset is not None:  # the largest log-scale target seen: the planner's cap
            self.register_buffer("target_max", torch.full((output_dim,), math.inf))

    # Standardization ----------------------------------------------------------------------
    @torch.no_grad()
    def fit_normalizer(self, inputs: torch.Tensor, targets: torch.Tensor) -> None:
        """Set the standardization from data: ``inputs [N, input_dim]``, ``targets [N, out]``
        (on the log scale with a ``log_offset``: :meth:`modelled`)."""
        targets = self.modelled(targets)
        self.input_loc.copy_(inputs.mean(0))
        self.input_scale.copy_(_spread(inputs))
        self.target_loc.copy_(targets.mean(0))
        self.target_scale.copy_(_spread(targets))
        if self.log_offset is not None and len(targets):
            self.target_max.copy_(targets.max(0).values)

    def modelled(self, targets: torch.Tensor) -> torch.Tensor:
        """The targets as the Gaussian sees them: ``log(targets + c)`` with a ``log_offset``
        (:class:`TargetRangeError` for a target at or below ``-c``)."""
        if self.log_offset is None:
            return targets
        low = float(targets.min()) if targets.numel() else 0.0
        if low <= -self.log_offset:
            raise TargetRangeError(f"{self.log_offset:g} models log(y + {self.log_offset:g}), but "
                             f"the data has a target of {low:g}; give an offset above "
                             f"{-low:g}, or none (a Gaussian)")
        return torch.log(targets + self.log_offset)

    def distribution(self, mean: torch.Tensor, logvar: torch.Tensor) -> dist.Distribution:
        """The likelihood of the target given :meth:`forward`'s ``(mean, log_variance)``:
        ``Normal``, or a :class:`~ghp_pyro.likelihoods.ShiftedLogNormal` with a ``log_offset``."""
        scale = torch.exp(0.5 * logvar)
        if self.log_offset is None:
            return dist.Normal(mean, scale)
        return ShiftedLogNormal(mean, scale, self.log_offset)

    # Forward ------------------------------------------------------------------------------
    def first_layer(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The first layer split as ``(W_inputs [E, in, H], W_latent [E, dz, H], b [E, 1, H])``."""
        w = self.layers[0].weight
        return w[:, : self.input_dim], w[:, self.input_dim :], self.layers[0].bias

    def forward(
        self, inputs: Sequence[torch.Tensor], latent: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Predict ``(mean, log_variance)`` of the target, in target units (of
        ``log(target + c)`` with a ``log_offset``: :meth:`distribution` makes the likelihood).

        :param inputs: observed parts, each ``[..., E or 1, N, d_i]``.
        :param latent: ``[..., E or 1, N, latent_dim]`` or ``None`` when ``latent_dim == 0``.
        :returns: both ``[..., E, N, d]``, the leading dims broadcast from the arguments'.
        """
        x = torch.cat(tuple(inputs), dim=-1) if len(inputs) > 1 else inputs[0]
        x = (x - self.input_loc) / self.input_scale
        e, n = self.ensemble_size, x.shape[-2]
        lead = x.shape[:-3]
        if self.latent_dim:
            lead = torch.broadcast_shapes(lead, latent.shape[:-3])
            n = torch.broadcast_shapes(x.shape[-2:-1], latent.shape[-2:-1])[0]
        w_x, w_z, b = self.first_layer()
        # Rows are laid out member-major, [E, (leading dims x N), H]: each layer is then one
        # bias-fused batched matmul against the members' own weights, which a broadcast
        # matmul over [..., E, N, H] would copy per leading index (and sum back in backward).
        h = torch.baddbmm(b, _member_rows(x, lead, e, share_lead=True), w_x)
        if self.latent_dim:
            h = (h.view(e, -1, n, h.shape[-1])
                 + torch.bmm(_member_rows(latent, lead, e), w_z).view(e, -1, n, h.shape[-1]))
            h = h.view(e, -1, h.shape[-1])
        h = F.silu(h)
        for layer in self.layers[1:]:
            h = F.silu(torch.baddbmm(layer.bias, h, layer.weight))
        head = self.head
        out = torch.baddbmm(head.bias, h, head.weight)
        if not self.heteroscedastic:  # the head's bias alone sets the log-variance
            d = self.output_dim
            out = torch.cat((out[..., :d], head.bias[..., d:].expand_as(out[..., d:])), -1)
        # Back to [..., E, N, 2d] (a view): leading dims first, as the arguments had them.
        out = out.view(e, *lead, n, out.shape[-1]).movedim(0, -3)
        return self.head_to_gaussian(out)

    def head_to_gaussian(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Split the head's output into mean and softly bounded log-variance, de-standardized
        (on the log scale with a ``log_offset``)."""
        mean, logvar = out.split(self.output_dim, dim=-1)
        logvar = soft_bound_logvar(logvar, self.min_logvar, self.max_logvar)
        mean = mean * self.target_scale + self.target_loc
        return mean, logvar + 2.0 * torch.log(self.target_scale)

    def logvar_bound_penalty(self) -> torch.Tensor:
        """PETS' regularizer that keeps the learned log-variance bounds tight."""
        return 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())

    def folded(self, ensemble_size: int | None = None) -> FoldedEnsemble:
        """A :class:`FoldedEnsemble` of the current weights, for fast inference.

        :param ensemble_size: members to present (default: this ensemble's); a one-member
            ensemble may be broadcast to more.
        """
        return FoldedEnsemble(self, self.ensemble_size if ensemble_size is None else ensemble_size)


# --------------------------------------------------------------------------------------------
# The folded view: fast inference


def _column_major(w: torch.Tensor) -> torch.Tensor:
    """The same ``[E, in, out]`` values with the ``in`` dimension contiguous."""
    return w.transpose(1, 2).contiguous().transpose(1, 2)


class FoldedEnsemble:
    """A :class:`GaussianEnsemble`'s weights rearranged for inference (no autograd).

    Input standardization is folded into the first layer (``((x - m) / s) W = x (W / s) -
    (m / s) W``) and the target's de-standardization into the mean columns of the head, so
    neither costs a pass over the rows. The first layer is kept as one block per input part
    and one for the latent (:meth:`first_layer` applies them by separate matmuls), and as one
    whole (:attr:`input_weight`) for inputs laid out in one buffer, as the planner's rollout
    keeps them.
    A snapshot: fold again after the ensemble's weights change.

    :param net: the ensemble.
    :param ensemble_size: members ``E`` to present: ``net.ensemble_size``, or any when ``net``
        has one member (its weights are broadcast).

    :ivar bias: first-layer bias with the standardization folded in, ``[E, 1, H0]``.
    :ivar parts: first-layer weight block of each observed input part, ``[E, d_i, H0]``.
    :ivar latent_weight: the latent's block ``[E, dz, H0]``, or ``None`` without a latent.
    :ivar output_dim: size of the target.
    :ivar log_offset: the net's ``log_offset`` (its mean and variance are then of
        ``log(target + c)``), and ``target_max`` ``[E, 1, d]`` the largest such target seen.
    :ivar widths: hidden layer sizes.
    """

    def __init__(self, net: GaussianEnsemble, ensemble_size: int) -> None:
        e = ensemble_size
        if net.ensemble_size not in (1, e):
            raise ValueError(f"ensemble of {net.ensemble_size} members, expected 1 or {e}")
        w_x, w_z, b = (t.detach() for t in net.first_layer())
        inv_scale = 1.0 / net.input_scale
        folded = w_x * inv_scale[:, None]
        self.bias = (b - torch.matmul((net.input_loc * inv_scale), w_x)[:, None]).expand(e, 1, -1)
        self.parts: list[torch.Tensor] = [
            p.expand(e, -1, -1) for p in folded.split(list(net.input_dims), dim=1)
        ]
        self.latent_weight = w_z.expand(e, -1, -1) if net.latent_dim else None
        self.hidden = [
            (layer.weight.detach().expand(e, -1, -1), layer.bias.detach().expand(e, 1, -1))
            for layer in net.layers[1:]
        ]
        d = net.output_dim
        scale = net.target_scale
        w_head, b_head = net.head.weight.detach(), net.head.bias.detach()
        if not net.heteroscedastic:  # a constant log-variance: the head's bias alone
            w_head = torch.cat((w_head[..., :d], torch.zeros_like(w_head[..., d:])), -1)
        # Stored transposed (a column-major view): MKL's skinny-output GEMM runs about twice
        # as fast this way for the head's few output columns (measured, 2 cores).
        self.head_weight = _column_major(
            torch.cat((w_head[..., :d] * scale, w_head[..., d:]), -1)
        ).expand(e, -1, -1)
        self.head_bias = torch.cat(
            (b_head[..., :d] * scale + net.target_loc, b_head[..., d:]), -1
        ).expand(e, 1, -1)
        self.max_logvar = net.max_logvar.detach()
        self.min_logvar = net.min_logvar.detach()
        self.log_target_scale = torch.log(scale)
        self.output_dim = d
        self.log_offset = net.log_offset
        self.target_max = net.target_max.expand(e, 1, d) if net.log_offset else None
        self.widths = net.hidden
        self.groups = 1
        self._grouped: list[tuple[torch.Tensor, torch.Tensor]] = []
        self._reset_caches()

    def _reset_caches(self) -> None:
        self._input_weight: torch.Tensor | None = None
        self._head_t: tuple[torch.Tensor, torch.Tensor] | None = None
        self._std_constants: tuple[torch.Tensor, torch.Tensor] | None = None

    def first_layer(
        self, parts: Sequence[torch.Tensor], latent: torch.Tensor | None
    ) -> torch.Tensor:
        """First-layer pre-activation of whole rows ``[E, n, H0]`` (the general, unblocked
        path): ``parts`` are the observed inputs ``[E, n, d_i]``, ``latent [E, n, dz]``."""
        pre = torch.baddbmm(self.bias, parts[0], self.parts[0])
        for x, w in zip(parts[1:], self.parts[1:]):
            pre.baddbmm_(x, w)
        if self.latent_weight is not None:
            pre.baddbmm_(latent, self.latent_weight)
        return pre

    @classmethod
    def concat(cls, folds: Sequence[FoldedEnsemble]) -> FoldedEnsemble:
        """One view whose members are those of ``folds`` in order (e.g. one ensemble per task,
        stacked so that all tasks' rows go through one batched matmul per layer)."""
        if len(folds) == 1:
            return folds[0]
        out = cls.__new__(cls)
        first = folds[0]

        def cat(tensors: Sequence[torch.Tensor]) -> torch.Tensor:
            e = [f.bias.shape[0] for f in folds]
            return torch.cat([t.expand(n, *t.shape[1:]) for t, n in zip(tensors, e)])

        out.bias = cat([f.bias for f in folds])
        out.parts = [cat(ps) for ps in zip(*(f.parts for f in folds))]
        out.latent_weight = (None if first.latent_weight is None
                             else cat([f.latent_weight for f in folds]))
        out.hidden = [(cat([f.hidden[i][0] for f in folds]), cat([f.hidden[i][1] for f in folds]))
                      for i in range(len(first.hidden))]
        out.head_weight = _column_major(cat([f.head_weight for f in folds]))
        out.head_bias = cat([f.head_bias for f in folds])
        d = first.output_dim
        out.max_logvar = cat([f.max_logvar.expand(-1, 1, d) for f in folds])
        out.min_logvar = cat([f.min_logvar.expand(-1, 1, d) for f in folds])
        out.log_target_scale = cat([f.log_target_scale.expand(f.bias.shape[0], 1, d)
                                    for f in folds])
        out.output_dim, out.widths = d, first.widths
        if len({f.log_offset for f in folds}) > 1:
            raise ValueError("folds to concatenate model their targets on different scales")
        out.log_offset = first.log_offset
        out.target_max = (None if first.log_offset is None
                          else cat([f.target_max.expand(f.bias.shape[0], 1, d) for f in folds]))
        out.groups, out._grouped = 1, []
        out._reset_caches()
        return out

    def split_rows(self, groups: int) -> None:
        """Evaluate each member's rows as ``groups`` matmuls of one batch (see ``groups``).

        With 5 members on 2 threads a batched matmul of 5 splits unevenly; 10 half-size
        matrices split evenly. The weights are repeated per group once, here (a cached view
        is split once for all its rollouts).
        """
        if groups == self.groups and (groups == 1 or self._grouped):
            return
        self.groups = groups
        self._grouped = [
            (w.repeat_interleave(groups, 0), b.repeat_interleave(groups, 0))
            for w, b in (*self.hidden, (self.head_weight, self.head_bias))
        ]

    def trunk_and_head(
        self,
        pre: torch.Tensor,
        buffers: tuple[torch.Tensor, torch.Tensor] | None = None,
        out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Hidden layers and head from the first-layer pre-activation ``pre [E, n, H0]``.

        ``pre`` is overwritten. With ``buffers`` (two flat tensors of at least ``E * n *
        max(hidden)`` elements) and ``out`` no memory is allocated: layers ping-pong between the
        two buffers, which therefore stay in cache.

        :return: the head's output ``[E, n, 2 * output_dim]``: the mean in target units, then
            the raw log-variance (see :meth:`gaussian`, :meth:`std`).
        """
        e, n, _ = pre.shape
        layers = [*self.hidden, (self.head_weight, self.head_bias)]
        g = self.groups
        if buffers is not None and out is not None and g > 1 and n % g == 0:
            layers, e, n = self._grouped, e * g, n // g
            pre = pre.view(e, n, pre.shape[-1])
        h = F.silu(pre, inplace=True)
        for i, (w, b) in enumerate(layers[:-1]):
            if buffers is None:
                h = torch.baddbmm(b, h, w)
            else:
                dst = buffers[i % 2][: e * n * w.shape[-1]].view(e, n, w.shape[-1])
                h = torch.baddbmm(b, h, w, out=dst)
            F.silu(h, inplace=True)
        w, b = layers[-1]
        if out is None:
            return torch.baddbmm(b, h, w)
        torch.baddbmm(b, h, w, out=out.view(e, n, out.shape[-1]))
        return out

    # The rollout's kernels -------------------------------------------------------------------
    @property
    def input_weight(self) -> torch.Tensor:
        """The whole first layer ``[E, sum(d_i) + dz, H0]``: the parts' blocks, then the
        latent's, for inputs laid out ``[x_1, ..., x_k, z]`` in one buffer."""
        if self._input_weight is None:
            blocks = [*self.parts, *([] if self.latent_weight is None else [self.latent_weight])]
            self._input_weight = torch.cat(blocks, dim=1)
        return self._input_weight

    def trunk(self, pre: torch.Tensor, buffers: tuple[torch.Tensor, torch.Tensor]
              ) -> torch.Tensor:
        """The hidden layers from the first-layer pre-activation ``pre [E, n, H0]`` (a
        contiguous buffer, overwritten), in the two flat ``buffers``: returns the last hidden
        activation ``[E, n, H]``, a view of one of them."""
        e, n, _ = pre.shape
        g = self.groups if n % self.groups == 0 else 1
        layers = self._grouped[:-1] if g > 1 else self.hidden
        h = F.silu(pre.view(e * g, n // g, pre.shape[-1]), inplace=True)
        for i, (w, b) in enumerate(layers):
            dst = buffers[i % 2][: e * n * w.shape[-1]].view(e * g, n // g, w.shape[-1])
            h = F.silu(torch.baddbmm(b, h, w, out=dst), inplace=True)
        return h.view(e, n, h.shape[-1])

    @property
    def head_feature_major(self) -> bool:
        """Whether :meth:`head` writes ``[E, 2d, n]`` (weights on the left): MKL's GEMM with a
        few output columns is slow, with few rows it is not (2 cores, 64 hidden units: 0.70 ms
        -> 0.20 ms for the 10 columns of a 5-dimensional state; 0.25 -> 0.55 ms for 2 columns,
        so narrower heads stay row-major)."""
        return 2 * self.output_dim >= 8

    def head(self, h: torch.Tensor, out: torch.Tensor, columns: int | None = None
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """The head on the last hidden activation ``h [E, n, H]``, into the flat buffer
        ``out``: returns ``(mean, raw log-variance)`` as ``[E, n, d]`` views (strided when
        :attr:`head_feature_major`). ``columns=1`` computes the mean's first column alone
        (the reward's mean; the log-variance returned is then empty)."""
        e, n, _ = h.shape
        d = self.output_dim
        if columns == 1:
            rows = out[: e * n].view(e, n, 1)
            torch.baddbmm(self.head_bias[..., :1], h, self.head_weight[..., :1], out=rows)
            return rows, rows[..., :0]
        if self.head_feature_major:
            if self._head_t is None:
                self._head_t = (self.head_weight.transpose(1, 2).contiguous(),
                                self.head_bias.transpose(1, 2).contiguous())
            w_t, b_t = self._head_t
            features = out[: e * n * 2 * d].view(e, 2 * d, n)
            torch.baddbmm(b_t, w_t, h.transpose(1, 2), out=features)
            return features[:, :d].transpose(1, 2), features[:, d:].transpose(1, 2)
        rows = out[: e * n * 2 * d].view(e, n, 2 * d)
        torch.baddbmm(self.head_bias, h, self.head_weight, out=rows)
        return rows[..., :d], rows[..., d:]

    def std_of_raw(self, raw: torch.Tensor) -> torch.Tensor:
        """:meth:`std` from the raw log-variance alone, in 6 elementwise kernels instead of 9:
        ``exp(0.5 * bounded + log scale)`` with the bounds' constants gathered."""
        if self._std_constants is None:
            span = self.max_logvar - self.min_logvar
            offset = 0.5 * self.min_logvar + self.log_target_scale
            self._std_constants = (span, offset)
        span, offset = self._std_constants
        upper = F.softplus(self.max_logvar - raw)  # max - bounded-above = softplus(max - raw)
        lower = F.softplus(span - upper)  # bounded - min
        return torch.add(offset, lower, alpha=0.5).exp_()

    def bounded_logvar(self, raw: torch.Tensor) -> torch.Tensor:
        """The soft log-variance bounds (:func:`soft_bound_logvar`), in standardized units."""
        return soft_bound_logvar(raw, self.min_logvar, self.max_logvar)

    def gaussian(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, log-variance)`` in target units, as :meth:`GaussianEnsemble.forward`."""
        d = self.output_dim
        return out[..., :d], self.bounded_logvar(out[..., d:]) + 2.0 * self.log_target_scale

    def std(self, out: torch.Tensor) -> torch.Tensor:
        """Standard deviation in target units from the head's output."""
        raw = out[..., self.output_dim :]
        return torch.exp(0.5 * self.bounded_logvar(raw) + self.log_target_scale)
