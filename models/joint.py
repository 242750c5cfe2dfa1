"""The joint latent variable model (Perez et al. 2020, Section 3.1).

One latent per training task, ``4K`` dimensions for ``K`` factors (the sum of the factors'
sizes, see :class:`~ghp_pyro.structure.ModelConfig`), conditioning both the
dynamics and the reward: ``p(z_k) prod_t p(s'|s, a, z_k) p(r|s, a, s', z_k)``.
"""

from __future__ import annotations

import pyro

from ghp_pyro.buffer import TASK_CONTEXT, TransitionBatch
from ghp_pyro.structure import Structure


class Joint(Structure):
    """One latent per task, shared by dynamics and reward."""

    def latent_dims(self) -> tuple[int, int]:
        d = sum(self.factor_latent_dim(f.name) for f in self.family.factors)
        return d, d

    def model(self, batch: TransitionBatch) -> None:
        d, _ = self.latent_dims()
        with pyro.plate("tasks", batch.num_contexts[TASK_CONTEXT], dim=-1):
            z_task = pyro.sample("z_task", self.standard_normal(d))
        z = batch.select(z_task, TASK_CONTEXT)
        self.likelihood(batch, z_dynamics=z, z_reward=z)
