"""Planning: model-predictive control by CEM with trajectory sampling, over plain tensors.

The controller of Algorithm 1 of Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs:
Transferable Model-based RL in a Handful of Trials" (AAAI 2020), which plans as PETS does
(Chua, Calandra, McAllister, Levine, "Deep Reinforcement Learning in a Handful of Trials using
Probabilistic Dynamics Models", NeurIPS 2018). No Pyro inside: latents arrive as tensors.

- :mod:`~ghp_pyro.planning.cem`: :class:`CEMConfig`, :class:`CEMPlanner` (CEM over action
  sequences, warm-started MPC);
- :mod:`~ghp_pyro.planning.rollout`: :func:`evaluate_action_sequences` (TS-infinity
  particles, the early-termination rule), :class:`RolloutResult`;
- :mod:`~ghp_pyro.planning.rows`: :class:`RowLayout`, where each task, candidate and
  particle of a rollout sits in the rows a model evaluates;
- :mod:`~ghp_pyro.planning.planning_model`: the model interface (:class:`PlanningModel`,
  :class:`Rollout`), :class:`FunctionModel` (known dynamics and reward);
- :mod:`~ghp_pyro.planning.learned_model`: :class:`LearnedModel` (two
  :class:`~ghp_pyro.nets.GaussianEnsemble`, fast rollout).
"""

from ghp_pyro.planning.cem import CEMConfig, CEMPlanner, LatentSamples
from ghp_pyro.planning.learned_model import LearnedModel
from ghp_pyro.planning.planning_model import FunctionModel, PlanningModel, Rollout
from ghp_pyro.planning.rollout import RolloutResult, TerminationFn, evaluate_action_sequences
from ghp_pyro.planning.rows import RowLayout

__all__ = [
    "CEMConfig",
    "CEMPlanner",
    "FunctionModel",
    "LatentSamples",
    "LearnedModel",
    "PlanningModel",
    "Rollout",
    "RolloutResult",
    "RowLayout",
    "TerminationFn",
    "evaluate_action_sequences",
]
