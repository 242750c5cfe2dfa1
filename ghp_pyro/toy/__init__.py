"""The didactic example: inferring the cartpole's hidden parameters, nothing else learned.

Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs: Transferable Model-based RL in a
Handful of Trials", AAAI 2020, Section "Didactic example with multiple factors" (Figure 2).
The dynamics and reward of the swing-up cartpole are known up to their hidden parameters
``eta = (eta_a, eta_l, eta_x)`` (action scale, pole length, goal x of the pole tip); the
parameters are replaced by latent variables and inferred by mean-field variational inference,
and the cart is controlled by random search (CEM) on the latent-conditioned known model.

Modules
    :mod:`~ghp_pyro.toy.config`
        :class:`ToyConfig`, the settings (defaults: the documented run).
    :mod:`~ghp_pyro.toy.inference`
        The parameterization (:func:`to_eta`), the episode model, guide and SVI with
        restarts (:func:`infer_episode`), the Laplace check and the natural-unit posterior.
    :mod:`~ghp_pyro.toy.control`
        :func:`run_toy`: the episodes of each task, control by CEM, the result dict.
    :mod:`~ghp_pyro.toy.plot`
        ``toy.json`` and the Figure 2 plot (:func:`write_outputs`, :func:`plot_toy`).

Bad settings and a diverged SVI raise :class:`~ghp_pyro.config.ConfigError`.
"""

from ghp_pyro.toy.config import ToyConfig
from ghp_pyro.toy.control import run_toy
from ghp_pyro.toy.inference import (
    FACTORS,
    SITES,
    Belief,
    episode_model,
    infer_episode,
    laplace_approximation,
    natural_posterior,
    restart_elbos,
    restart_offsets,
    to_eta,
)
from ghp_pyro.toy.plot import plot_toy, write_outputs

__all__ = [
    "FACTORS",
    "SITES",
    "Belief",
    "ToyConfig",
    "episode_model",
    "infer_episode",
    "laplace_approximation",
    "natural_posterior",
    "plot_toy",
    "restart_elbos",
    "restart_offsets",
    "run_toy",
    "to_eta",
    "write_outputs",
]
