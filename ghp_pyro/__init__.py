"""ghp-pyro: Generalized Hidden Parameter MDPs in Pyro.

Perez, Such, Karaletsos, "Generalized Hidden Parameter MDPs: Transferable Model-based RL in a
Handful of Trials", AAAI 2020. Importing the package registers the task families' Gymnasium
environments (``ghp_pyro/CartPoleSwingUp-v0``, ``ghp_pyro/DirectionAnt-v0``,
``ghp_pyro/CrippledLegDirectionAnt-v0``).
"""

from __future__ import annotations

import gymnasium as gym

__version__ = "0.1.0"

_ENVS = {
    "ghp_pyro/CartPoleSwingUp-v0": ("ghp_pyro.envs.cartpole:CartPoleSwingUpEnv", 200),
    "ghp_pyro/DirectionAnt-v0": ("ghp_pyro.envs.ant:DirectionAntEnv", 1000),
    "ghp_pyro/CrippledLegDirectionAnt-v0": (
        "ghp_pyro.envs.ant:CrippledLegDirectionAntEnv",
        1000,
    ),
}


def _register() -> None:
    for env_id, (entry_point, steps) in _ENVS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=steps)


_register()

# get_family's way to a user's family files and the families packages install
import ghp_pyro.envs.user_families  # noqa: E402, F401
