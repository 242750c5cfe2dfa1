"""A task family over an env that Gymnasium ships: ``Pendulum-v1`` with its gravity and mass.

Gravity is a constructor keyword of the env (``g``); the mass is an attribute (``m``) that
the family's env function sets on the unchanged env. Both change the dynamics; the reward
(``-(theta^2 + 0.1 thetadot^2 + 0.001 u^2)``) is the same in every task, so no factor
affects it. There is no known model, so runs report returns and no oracle fraction.

    ghp-pyro tasks --env docs/families/pendulum.py
    ghp-pyro fit --env docs/families/pendulum.py --structure structured
    ghp-pyro adapt --task holdout
"""

import gymnasium as gym

from ghp_pyro.envs.families import Factor, Task, TaskFamily


def make_pendulum(task: Task) -> gym.Env:
    """The pendulum of ``task``: gravity through the constructor, the mass set after."""
    env = gym.make("Pendulum-v1", g=task["gravity"])
    env.unwrapped.m = task["mass"]
    return env


def retask(env: gym.Env, task: Task) -> None:
    """Change a pendulum to ``task`` mid-episode (runs with ``adapt --switch``)."""
    env.unwrapped.g = task["gravity"]
    env.unwrapped.m = task["mass"]


FAMILY = TaskFamily(
    name="pendulum-gravity-mass",
    gym_id=None,
    factors=(
        Factor("gravity", (8.0, 10.0, 12.0, 11.0), ("dynamics",), holdout=(11.0,),
               wide_extra=(9.0,)),
        Factor("mass", (0.8, 1.0, 1.2), ("dynamics",), wide_extra=(0.9, 1.1)),
    ),
    termination=None,  # a pendulum never terminates
    num_train=6,
    num_weak=3,
    max_episode_steps=200,
    make_task_env=make_pendulum,
    retask=retask,
    preset_overrides={"cpu": {"loop": {"episode_steps": 200}}},
)
