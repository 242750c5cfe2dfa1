"""PEARL: off-policy meta-RL with a probabilistic context encoder, the paper's model-free baseline.

Rakelly, Zhou, Quillen, Finn, Levine, "Efficient Off-Policy Meta-Reinforcement Learning via
Probabilistic Context Variables", ICML 2019 (reference code: katerakelly/oyster). Written from
the paper's description for this project's task families, in plain torch. The package is laid
out as Stable Baselines' SAC:

- :mod:`~ghp_pyro.baselines.pearl.config`: :class:`PearlConfig` and :func:`pearl_preset`;
- :mod:`~ghp_pyro.baselines.pearl.nets`: the MLPs, the context encoder, the policy;
- :mod:`~ghp_pyro.baselines.pearl.buffers`: per-task replay and encoder buffers;
- :mod:`~ghp_pyro.baselines.pearl.learner`: SAC plus the encoder, batched over tasks;
- :mod:`~ghp_pyro.baselines.pearl.pearl_run`: a run's collection, training, checkpoints and test
  protocol (:class:`PearlRun`, :func:`fit_pearl`).

What is the same as the original
    - SAC in its first form (Haarnoja et al. 2018): twin Q nets, a state-value net V with a
      Polyak-averaged target copy, a tanh-Gaussian policy, no learned temperature.
    - A permutation-invariant context encoder: every transition ``(s, a, r, s')`` of the
      context gives a Gaussian factor; ``q(z | c)`` is their product (the prior is not one of
      the factors, as in oyster), trained through the critic's Bellman loss plus a KL to
      ``N(0, I)``.
    - Data collection in ``prior``, ``posterior`` and RL-only ``posterior_rl`` episodes, from
      separate RL and encoder buffers; gradient steps on a meta-batch of tasks.
    - Test time: one exploration episode with ``z`` from the prior, then ``z`` from the
      posterior of all the transitions collected in the task so far; the policy's mean acts.

How it differs
    - Collection is counted in whole episodes, not transitions (oyster cuts the last path to
      the step budget), so every metrics line is a full episode.
    - The first episode of the ``posterior`` phases already uses the posterior of the encoder
      buffer (oyster's ``collect_data`` starts each call from the prior).
    - ``s'`` is in the context by default (``use_next_obs_in_context``; oyster's default is off,
      on for its dynamics-varying envs): the cartpole family varies dynamics.
    - The tanh log-density correction uses the exact ``log(1 - tanh(u)^2)``, not ``+1e-6``.
    - The episode length, the step budgets and the net sizes of the ``cpu`` preset are this
      project's, sized to a 2-core CPU; ``paper`` holds the original's values.

A PEARL run directory's ``config.yaml`` says ``kind: pearl``; :class:`PearlRun` is a
:class:`~ghp_pyro.evaluation.TestableRun`, so ``PearlRun.load(path).evaluate()`` tests it as a
GHP-MDP fit is tested.
"""

from ghp_pyro.baselines.pearl.buffers import TaskBuffers, context_of
from ghp_pyro.baselines.pearl.config import (
    KIND,
    PEARL_PRESETS,
    STRUCTURES,
    TASK_SETS,
    PearlConfig,
    pearl_preset,
)
from ghp_pyro.baselines.pearl.learner import PearlLearner
from ghp_pyro.baselines.pearl.nets import (
    ContextEncoder,
    TanhGaussianPolicy,
    kl_to_standard_normal,
    mlp,
)
from ghp_pyro.baselines.pearl.pearl_run import (
    ALGORITHM,
    PHASES,
    PearlRun,
    collection_plan,
    fit_pearl,
    is_pearl_run,
    summarize_pearl,
    training_tasks,
)
from ghp_pyro.run_dir import default_run_dir

__all__ = [
    "ALGORITHM",
    "KIND",
    "PEARL_PRESETS",
    "PHASES",
    "STRUCTURES",
    "TASK_SETS",
    "ContextEncoder",
    "PearlConfig",
    "PearlLearner",
    "PearlRun",
    "TanhGaussianPolicy",
    "TaskBuffers",
    "collection_plan",
    "context_of",
    "default_run_dir",
    "fit_pearl",
    "is_pearl_run",
    "kl_to_standard_normal",
    "mlp",
    "pearl_preset",
    "summarize_pearl",
    "training_tasks",
]
