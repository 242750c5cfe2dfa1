"""Likelihoods of the nets' targets beyond a Gaussian.

A reward that is a narrow bump (the cartpole swing-up's ``exp(-d^2 / (2 w^2))``) is tiny almost
everywhere, and its tiny values, falling with the distance from the goal, are a planner's only
signal far from it: a Gaussian over ``r`` fits them as zero plus noise, a Gaussian over
``log(r + c)`` keeps them apart (``docs/RESULTS.md``, "Why the learned reward plans badly").
"""

from __future__ import annotations

import pyro.distributions as dist
import torch
from pyro.distributions.transforms import AffineTransform


class TargetRangeError(ValueError):
    """Data outside what a net can model (a target at or below ``-c`` for a ``log_offset``)."""


class ShiftedLogNormal(dist.TransformedDistribution):
    """``y`` with ``log(y + offset) ~ Normal(loc, scale)``: a log-normal moved down by
    ``offset``, the likelihood of a net with a ``log_offset``."""

    arg_constraints = {"loc": dist.constraints.real, "scale": dist.constraints.positive}

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor, offset: float,
                 validate_args: bool | None = None) -> None:
        self.offset = float(offset)
        super().__init__(dist.LogNormal(loc, scale), AffineTransform(-self.offset, 1.0),
                         validate_args=validate_args)

    @property
    def support(self) -> dist.constraints.Constraint:
        return dist.constraints.greater_than(-self.offset)

    loc = property(lambda self: self.base_dist.loc)
    scale = property(lambda self: self.base_dist.scale)
    mean = property(lambda self: self.base_dist.mean - self.offset)
    variance = property(lambda self: self.base_dist.variance)

    def expand(self, batch_shape, _instance=None):
        new = self._get_checked_instance(ShiftedLogNormal, _instance)
        new.offset = self.offset
        return super().expand(batch_shape, _instance=new)


def log_scale_median(mean: torch.Tensor, offset: float, cap: torch.Tensor) -> torch.Tensor:
    """The median ``exp(mean) - offset`` of a :class:`ShiftedLogNormal` from its log-scale
    mean, the mean capped at ``cap`` (the largest log-scale target seen): the planner's
    reward. ``exp`` of a mean extrapolated above the data promised returns of 1e30 in early
    rounds; the log-normal's own mean ``exp(mean + var / 2) - offset`` would also scale each
    member's rewards by that member's variance (``docs/RESULTS.md``)."""
    return torch.exp(torch.minimum(mean, cap)) - offset
