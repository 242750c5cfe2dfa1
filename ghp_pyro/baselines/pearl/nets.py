"""PEARL's networks: the MLPs of SAC's Q, V and policy nets, the permutation-invariant context
encoder ``q(z | c)`` and the tanh-Gaussian policy (Rakelly et al., ICML 2019; the initialization
follows rlkit, on which katerakelly/oyster builds).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def mlp(sizes: Sequence[int], init_w: float = 3e-3) -> nn.Sequential:
    """ReLU MLP with rlkit-style initialization (fan-in uniform, bias 0.1, small last layer).

    :param sizes: layer widths, input first, output last.
    :param init_w: half-width of the uniform initialization of the last layer.
    """
    layers: list[nn.Module] = []
    last = len(sizes) - 2
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        lin = nn.Linear(n_in, n_out)
        if i == last:
            # a small output layer: near-zero Q values and actions at the start
            nn.init.uniform_(lin.weight, -init_w, init_w)
            nn.init.uniform_(lin.bias, -init_w, init_w)
            layers.append(lin)
        else:
            bound = 1.0 / math.sqrt(n_in)
            nn.init.uniform_(lin.weight, -bound, bound)
            nn.init.constant_(lin.bias, 0.1)
            layers += [lin, nn.ReLU()]
    return nn.Sequential(*layers)


class ContextEncoder(nn.Module):
    """``q(z | c)``: a product of per-transition Gaussian factors, permutation invariant.

    :param context_dim: size of one context transition.
    :param latent_dim: size of ``z``.
    :param hidden: hidden layer widths.
    """

    def __init__(self, context_dim: int, latent_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.latent_dim = latent_dim
        self.net = mlp([context_dim, *hidden, 2 * latent_dim])

    def factors(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """Per-transition ``(mu, sigma^2)``, each ``[..., N, latent_dim]``."""
        out = self.net(context)
        mu, raw = out[..., : self.latent_dim], out[..., self.latent_dim:]
        return mu, F.softplus(raw).clamp(min=1e-7)

    def forward(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """``context [T, N, d] -> (loc [T, L], var [T, L])`` of ``q(z | c)`` per task.

        The product of ``N`` Gaussians: precision the sum of the precisions, mean the
        precision-weighted mean. Sums over ``N``, so any order of the rows gives the same.
        """
        mu, var = self.factors(context)
        precision = var.reciprocal()
        post_var = precision.sum(-2).reciprocal()
        return post_var * (mu * precision).sum(-2), post_var


class TanhGaussianPolicy(nn.Module):
    """``a = tanh(u)``, ``u ~ N(mean(s, z), std(s, z))``; log-std clamped to [-20, 2].

    :param in_dim: size of ``[s, z]``.
    :param act_dim: action size (actions lie in [-1, 1]).
    :param hidden: hidden layer widths.
    """

    LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0

    def __init__(self, in_dim: int, act_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.body = mlp([in_dim, *hidden, 2 * act_dim], init_w=1e-3)
        self.act_dim = act_dim

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Pre-tanh ``(mean, log_std)``."""
        out = self.body(x)
        mean, log_std = out[..., : self.act_dim], out[..., self.act_dim:]
        return mean, log_std.clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)

    def sample(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """A reparameterized action: ``(action, log_prob [..., 1], mean, log_std)``."""
        mean, log_std = self(x)
        u = mean + log_std.exp() * torch.randn_like(mean)
        # log N(u) - log(1 - tanh(u)^2), the latter exactly as 2 (log 2 - u - softplus(-2u)).
        log_prob = (-0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std
                    - 0.5 * math.log(2 * math.pi))
        log_prob = log_prob - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return torch.tanh(u), log_prob.sum(-1, keepdim=True), mean, log_std


def kl_to_standard_normal(loc: Tensor, var: Tensor) -> Tensor:
    """``KL(N(loc, var) || N(0, I))`` elementwise."""
    return 0.5 * (var + loc**2 - 1.0 - var.log())
