"""The Generalist (Perez et al. 2020, Section 5): the ensembles with no latent at all.

The paper's negative control: one model for every task, unable to tell them apart. The
Specialist is this model trained on one task's data alone (a mode of the training loop).
"""

from __future__ import annotations

from ghp_pyro.buffer import TransitionBatch
from ghp_pyro.structure import Structure


class Generalist(Structure):
    """PETS-style ensembles shared by all tasks, without latents."""

    def latent_dims(self) -> tuple[int, int]:
        return 0, 0

    def model(self, batch: TransitionBatch) -> None:
        self.likelihood(batch)
