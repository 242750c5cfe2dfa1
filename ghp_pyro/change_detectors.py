"""Change detectors for online re-adaptation (:mod:`ghp_pyro.switching`): whether a test
task's latest transitions say its hidden parameters changed, and which factor did.

- :class:`BayesFactorDetector` (``cusum``): Page's CUSUM (Biometrika 1954) of the log Bayes
  factor of each factor's latent drawn afresh from its prior against the current guide, on
  the transitions not yet scored (:func:`~ghp_pyro.inference.log_bayes_factors`), less a
  drift per transition.
- :class:`ChangeDetector` (``nll``): per net, the latest window's predictive NLL against the
  transitions since the last change, in standard errors of the latter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ghp_pyro.buffer import Context, ReplayBuffer
from ghp_pyro.envs.families import TaskFamily
from ghp_pyro.inference import log_bayes_factors, transition_nll
from ghp_pyro.structure import Structure

NETS = {"dynamics": "delta", "reward": "reward"}  # each net's observed site
#: The latent draws of each look of the ``cusum`` detector.
DETECTOR_SAMPLES = 20


def slice_buffer(data: ReplayBuffer, start: int) -> ReplayBuffer:
    """The transitions of ``data`` from ``start`` on, as a buffer of their own."""
    return ReplayBuffer(data.family, data.tasks, *data.columns(len(data), start).values())


def suspects(family: TaskFamily, degraded: set[str]) -> list[str]:
    """The factors whose latents feed exactly the nets in ``degraded`` (the agent's factors
    feed the dynamics net)."""
    def nets(factor) -> set[str]:
        return {"dynamics" if a in ("dynamics", "agent") else a for a in factor.affects}

    return [f.name for f in family.factors if nets(f) == set(degraded)]


@dataclass
class ChangeDetector:
    """Per test task, whether the latest window of transitions is explained worse than the
    transitions before it, since the last change, by each net (see :class:`Schedule`)."""

    structure: Structure
    context: Context
    threshold: float
    window: int
    since: int = 0
    scores: list[dict] = field(default_factory=list)

    def degraded(self, data: ReplayBuffer) -> set[str]:
        """The nets whose latest ``window`` transitions of ``data`` degraded."""
        n = len(data)
        if n - self.since < 3 * self.window:  # two windows of baseline at least
            return set()
        out, score = set(), {"transitions": n}
        for net, site in NETS.items():
            nll = transition_nll(self.structure, data, self.context, sites=(site,))
            base, latest = nll[self.since: n - self.window], nll[n - self.window:]
            error = base.std() / math.sqrt(self.window) + 1e-6
            z = float((latest.mean() - base.mean()) / error)
            score[net] = round(z, 2)
            if z > self.threshold:
                out.add(net)
        self.scores.append(score)
        return out


class BayesFactorDetector:
    """Per test task, a CUSUM of the log Bayes factor of each hypothesis (a factor's latents
    drawn afresh from their prior) on the transitions not yet adapted on, against the
    current guide (see the module docstring).

    :param structure: the structure whose test guide is adapted.
    :param context: the task's test context.
    :param hypotheses: name -> the latent sites it redraws (a factor's, or every site).
    :param threshold: the alarm's level, in nats.
    :param seed: the seed of the detector's own draws.
    :param drift: nats per transition taken off each look's log Bayes factor (Page's
        reference value).
    :param from_episode: the first episode (0-based) in which it looks; the transitions of
        earlier episodes are never scored.
    """

    def __init__(self, structure: Structure, context: Context,
                 hypotheses: dict[str, list[str]], threshold: float, seed: int,
                 drift: float = 0.0, from_episode: int = 0) -> None:
        self.structure, self.context, self.hypotheses = structure, context, hypotheses
        self.threshold, self.drift, self.from_episode = threshold, drift, from_episode
        self.generator = torch.Generator().manual_seed(seed)
        self.sums = dict.fromkeys(hypotheses, 0.0)
        self.left_zero = dict.fromkeys(hypotheses, 0)  # where each sum last left zero
        self.seen = 0  # transitions scored, each once
        self.scores: list[dict] = []

    def look(self, data: ReplayBuffer, episode: int = 0) -> tuple[str, int] | None:
        """Score the transitions of ``data`` not yet scored (in ``episode``, 0-based); on an
        alarm, the suspected hypothesis and where its change began (a transition index), the
        sums back at 0."""
        n = len(data)
        if episode < self.from_episode:
            self.seen = n
            return None
        if n <= self.seen:
            return None
        window = slice_buffer(data, self.seen)
        factors = log_bayes_factors(self.structure, window, self.context, self.hypotheses,
                                    DETECTOR_SAMPLES, self.generator)
        for h, lbf in factors.items():
            if self.sums[h] == 0.0:
                self.left_zero[h] = self.seen
            self.sums[h] = max(0.0, self.sums[h] + lbf - self.drift * len(window))
        self.seen = n
        self.scores.append({"transitions": n, **{h: round(v, 2) for h, v in self.sums.items()}})
        suspect = max(self.sums, key=self.sums.get)
        if self.sums[suspect] <= self.threshold:
            return None
        began = self.left_zero[suspect]
        self.sums = dict.fromkeys(self.hypotheses, 0.0)
        return suspect, began
