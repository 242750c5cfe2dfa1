"""The structured latent variable model (Perez et al. 2020, Section 3.2).

One latent per value of each factor of variation, plated over the factor's values
(e.g. one per crippled leg, one per goal direction). Each factor's latent conditions the nets
of the parts the family says it affects: dynamics and agent factors the dynamics net, reward
factors the reward net. For factors ``c``:
``prod_c p(z_c) prod_t p(s'|s, a, z_dyn) p(r|s, a, s', z_rew)``.
"""

from __future__ import annotations

import pyro

from ghp_pyro.buffer import TransitionBatch
from ghp_pyro.structure import Structure, cat_or_none


class Structured(Structure):
    """One latent per factor value; each conditions the nets its factor affects."""

    def latent_dims(self) -> tuple[int, int]:
        return (
            sum(self.factor_latent_dim(f.name) for f in self.family.factors_affecting("dynamics")),
            sum(self.factor_latent_dim(f.name) for f in self.family.factors_affecting("reward")),
        )

    def model(self, batch: TransitionBatch) -> None:
        rows = {}
        for factor in self.family.factors:
            d = self.factor_latent_dim(factor.name)
            with pyro.plate(f"{factor.name}_values", batch.num_contexts[factor.name], dim=-1):
                z = pyro.sample(f"z_{factor.name}", self.standard_normal(d))
            rows[factor.name] = batch.select(z, factor.name)
        z_dynamics = cat_or_none([rows[f.name] for f in self.family.factors_affecting("dynamics")])
        z_reward = cat_or_none([rows[f.name] for f in self.family.factors_affecting("reward")])
        self.likelihood(batch, z_dynamics, z_reward)
