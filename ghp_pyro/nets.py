"""Batched Gaussian MLP ensembles: the dynamics and reward models of a GHP-MDP.

Perez, Such, Karaletsos, AAAI 2020, Section 3: an ensemble of M probabilistic networks, each a
diagonal Gaussian over its target, each trained on its own bootstrap of the data, with point
estimates of the weights (no priors). Here an ensemble is one :class:`~pyro.nn.PyroModule`
whose weights carry a leading member dimension ``[E, in, out]``, so one batched matmul per
layer evaluates every member. Latent inputs enter the first layer through their own weight
block, so a latent can be projected once and reused (the planner does so).

Inputs are standardized and targets de-standardized with data statistics kept as buffers; the
predicted log-variance is softly bounded by learned limits, as in PETS (Chua et al. 2018).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from pyro.nn import PyroModule
from torch import nn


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
    """

    def __init__(
        self,
        input_dims: Sequence[int],
        latent_dim: int,
        output_dim: int,
        hidden: Sequence[int],
        ensemble_size: int,
        heteroscedastic: bool = True,
    ) -> None:
        super().__init__()
        self.heteroscedastic = bool(heteroscedastic)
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

    # Standardization ----------------------------------------------------------------------
    @torch.no_grad()
    def fit_normalizer(self, inputs: torch.Tensor, targets: torch.Tensor) -> None:
        """Set the standardization from data: ``inputs [N, input_dim]``, ``targets [N, out]``."""
        self.input_loc.copy_(inputs.mean(0))
        self.input_scale.copy_(_spread(inputs))
        self.target_loc.copy_(targets.mean(0))
        self.target_scale.copy_(_spread(targets))

    # Forward ------------------------------------------------------------------------------
    def first_layer(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The first layer split as ``(W_inputs [E, in, H], W_latent [E, dz, H], b [E, 1, H])``."""
        w = self.layers[0].weight
        return w[:, : self.input_dim], w[:, self.input_dim :], self.layers[0].bias

    def forward(
        self, inputs: Sequence[torch.Tensor], latent: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Predict ``(mean, log_variance)`` of the target, in target units.

        :param inputs: observed parts, each ``[..., E or 1, N, d_i]``.
        :param latent: ``[..., E or 1, N, latent_dim]`` or ``None`` when ``latent_dim == 0``.
        """
        x = torch.cat(tuple(inputs), dim=-1) if len(inputs) > 1 else inputs[0]
        x = (x - self.input_loc) / self.input_scale
        w_x, w_z, b = self.first_layer()
        h = torch.matmul(x, w_x) + b
        if self.latent_dim:
            h = h + torch.matmul(latent, w_z)
        h = F.silu(h)
        for i in range(1, len(self.layers)):
            h = F.silu(self.layers[i](h))
        out = self.head(h)
        if not self.heteroscedastic:  # the head's bias alone sets the log-variance
            d = self.output_dim
            out = torch.cat((out[..., :d], self.head.bias[..., d:].expand_as(out[..., d:])), -1)
        return self.head_to_gaussian(out)

    def head_to_gaussian(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Split the head's output into mean and softly bounded log-variance, de-standardized."""
        mean, logvar = out.split(self.output_dim, dim=-1)
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + F.softplus(logvar - self.min_logvar)
        mean = mean * self.target_scale + self.target_loc
        return mean, logvar + 2.0 * torch.log(self.target_scale)

    def logvar_bound_penalty(self) -> torch.Tensor:
        """PETS' regularizer that keeps the learned log-variance bounds tight."""
        return 0.01 * (self.max_logvar.sum() - self.min_logvar.sum())
