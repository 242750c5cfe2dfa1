import dataclasses
import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from ghp_pyro.envs.cartpole import (
    CartPoleSwingUpEnv,
    cartpole_dynamics,
    cartpole_reward,
    cartpole_termination,
    energy,
)


@pytest.mark.parametrize(
    "task",
    [
        dict(pole_length=0.5, action_scale=1.0, goal_x=0.0),
        dict(pole_length=0.9, action_scale=0.8, goal_x=1.0),
        dict(pole_length=0.7, action_scale=1.2, goal_x=-1.0),
    ],
)
def test_check_env(task):
    env = gym.make("ghp_pyro/CartPoleSwingUp-v0", **task)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.unwrapped.task == task


@pytest.mark.parametrize("theta0", [0.3, 1.5, 2.5, math.pi - 0.05])
def test_energy_conserved_without_friction_or_force(theta0):
    env = CartPoleSwingUpEnv(friction=0.0, track_limit=False)
    env.reset(seed=0)
    env._state = np.array([0.0, 0.2, theta0, -0.5])
    e0 = energy(0.2, theta0, -0.5, env.pole_length)
    drift = 0.0
    for _ in range(200):
        env.step(np.zeros(1, dtype=np.float32))
        _, x_dot, theta, theta_dot = env._state
        drift = max(drift, abs(energy(x_dot, theta, theta_dot, env.pole_length) - e0))
    assert drift < 1e-3


def test_friction_dissipates_energy():
    env = CartPoleSwingUpEnv(track_limit=False)
    env.reset(seed=0)
    env._state = np.array([0.0, 1.0, 2.0, 0.0])
    e0 = energy(1.0, 2.0, 0.0, env.pole_length)
    for _ in range(200):
        env.step(np.zeros(1, dtype=np.float32))
    assert energy(env._state[1], env._state[2], env._state[3], env.pole_length) < e0


@pytest.mark.parametrize("mode", ["exp", "squared"])
@pytest.mark.parametrize("path", ["numpy", "torch"])
def test_torch_functions_match_env_step(mode, path):
    env = CartPoleSwingUpEnv(pole_length=0.7, action_scale=1.2, goal_x=1.0, reward_mode=mode,
                             track_limit=False)
    obs, _ = env.reset(seed=3)
    # Without gradients on the CPU the dynamics run in numpy; with them (the toy's inference)
    # in torch: both must be the env's equations.
    eta = torch.tensor(env.eta, dtype=torch.float32, requires_grad=path == "torch")
    rng = np.random.default_rng(0)
    worst_obs, worst_rew = 0.0, 0.0
    for _ in range(100):
        action = rng.uniform(-1, 1, size=1).astype(np.float32)
        next_obs, reward, *_ = env.step(action)
        o, a = torch.from_numpy(obs)[None], torch.from_numpy(action)[None]
        pred = cartpole_dynamics(o, a, eta).detach()
        pred_r = cartpole_reward(o, a, torch.from_numpy(next_obs)[None], eta, mode=mode).detach()
        worst_obs = max(worst_obs, (pred[0] - torch.from_numpy(next_obs)).abs().max().item())
        worst_rew = max(worst_rew, abs(pred_r.item() - reward))
        obs = next_obs
    assert worst_obs < 1e-5
    assert worst_rew < 1e-5


def test_torch_functions_are_batched_and_differentiable():
    obs = torch.randn(7, 3, 5)
    act = torch.rand(7, 3, 1) * 2 - 1
    eta = torch.tensor([1.0, 0.6, 0.5], requires_grad=True)
    nxt = cartpole_dynamics(obs, act, eta)
    r = cartpole_reward(obs, act, nxt, eta)
    assert nxt.shape == (7, 3, 5) and r.shape == (7, 3)
    r.sum().backward()
    assert torch.isfinite(eta.grad).all() and eta.grad.abs().sum() > 0


def test_track_limit_terminates_and_can_be_switched_off():
    for limit in (True, False):
        env = CartPoleSwingUpEnv(track_limit=limit)
        env.reset(seed=0)
        terminated = False
        for _ in range(200):
            _, _, terminated, _, _ = env.step(np.ones(1, dtype=np.float32))
            if terminated:
                break
        assert terminated == limit
    obs = torch.tensor([[2.5, 0, 1, 0, 0], [0.0, 0, 1, 0, 0], [-3.0, 0, 1, 0, 0]])
    assert cartpole_termination(obs).tolist() == [True, False, True]


def test_reset_options_switch_task():
    env = gym.make("ghp_pyro/CartPoleSwingUp-v0")
    env.reset(seed=0, options={"pole_length": 0.9, "goal_x": 1.0})
    assert env.unwrapped.task["pole_length"] == 0.9 and env.unwrapped.task["goal_x"] == 1.0
    with pytest.raises(ValueError, match="valid"):
        env.reset(options={"mass": 2.0})


def test_an_oracle_return_is_its_tasks_alone_and_is_shared_between_runs(tmp_path, monkeypatch):
    """A task's oracle return does not depend on the tasks planned beside it, so that runs
    can share the machine-wide cache whatever order they fill it in."""
    from ghp_pyro import oracle
    from ghp_pyro.config import resolve
    from ghp_pyro.envs.families import get_family
    from ghp_pyro.oracle import oracle_returns, shared_cache_dir

    cfg = resolve("cartpole-swingup", "smoke")
    family = get_family(cfg.env)
    a, b, c = family.split("train")[:3]
    env = family.make_env(a)
    together = oracle_returns(cfg, family, env, [a, b], "train", tmp_path / "one.json")
    assert len(list(shared_cache_dir().glob("*.json"))) == 2
    for f in shared_cache_dir().glob("*.json"):
        f.unlink()  # plan again, beside another task
    again = oracle_returns(cfg, family, env, [c, a], "train", tmp_path / "two.json")
    assert again[1] == together[0]
    # a third run finds both in the shared cache (and records them as its own), planning none
    with monkeypatch.context() as m:
        m.setattr(oracle, "_plan_oracle", lambda *a, **k: pytest.fail("planned a cached task"))
        third = oracle_returns(cfg, family, env, [a, c], "train", tmp_path / "three.json")
    assert third == [together[0], again[0]]
    assert len(json.loads((tmp_path / "three.json").read_text())) == 2
    # another seed is another oracle
    other = oracle_returns(dataclasses.replace(cfg, seed=1), family, env, [a], "train", None)
    assert len(list(shared_cache_dir().glob("*.json"))) == 3 and other[0] is not None


def test_an_episode_and_its_oracle_start_from_the_same_state(monkeypatch, smoke_run):
    """The fit's and the adaptation's episodes are scored against the oracle reset with the
    episode's own seed, so both start from one state."""
    from ghp_pyro import adaptation, loop, oracle
    from ghp_pyro.adaptation import FittedRun
    from ghp_pyro.config import resolve
    from ghp_pyro.envs.families import get_family

    cfg = resolve("cartpole-swingup", "smoke")
    family = get_family(cfg.env)
    task = family.split("holdout")[0]
    (played,) = oracle._plan_oracle(cfg, family, family.make_env(task), [task], "test",
                                    start_seeds=[1234])
    start, _ = family.make_env(task).reset(seed=1234)
    assert np.array_equal(played.obs[0], start)

    episode_seeds, oracle_seeds = [], []
    for module in (loop, adaptation):
        run_tasks = module.run_tasks

        def recording(envs, fam, tasks, policy, steps, seeds, *rest, run_tasks=run_tasks):
            episode_seeds.append(list(seeds))
            return run_tasks(envs, fam, tasks, policy, steps, seeds, *rest)

        monkeypatch.setattr(module, "run_tasks", recording)
    oracle_returns = oracle.oracle_returns

    def recorded(*args, start_seeds=None, **kwargs):
        oracle_seeds.append(list(start_seeds))
        return oracle_returns(*args, start_seeds=start_seeds, **kwargs)

    monkeypatch.setattr(loop, "oracle_returns", recorded)
    monkeypatch.setattr(adaptation, "oracle_returns", recorded)
    run = FittedRun.load(smoke_run)
    run.adapt("holdout", episodes=2, out_name="paired")
    assert episode_seeds == oracle_seeds and len(oracle_seeds) == 2
    assert episode_seeds[0] != episode_seeds[1]  # each episode its own start, its own oracle
    episode_seeds.clear(), oracle_seeds.clear()
    loop.fit(cfg, family, smoke_run.parent / "paired_fit")
    assert episode_seeds == oracle_seeds and len(oracle_seeds) == len(loop.batches(
        loop.schedule(cfg, family.split("train")), 0))


def test_an_edit_to_an_envs_reward_changes_the_oracle_cache_key(tmp_path, monkeypatch):
    import shutil

    from ghp_pyro import oracle
    from ghp_pyro.config import resolve
    from ghp_pyro.envs.families import get_family

    package = tmp_path / "ghp_pyro"
    shutil.copytree(Path(oracle.__file__).parent, package,
                    ignore=shutil.ignore_patterns("__pycache__"))
    before = oracle.code_version(package)
    assert before == oracle.code_version(package)  # the same sources, the same version
    cartpole = package / "envs" / "cartpole.py"
    text = cartpole.read_text()
    assert "def cartpole_reward(" in text
    cartpole.write_text(text.replace("def cartpole_reward(", "def cartpole_reward(  ", 1))
    assert oracle.code_version(package) != before
    # and the key of every cached return carries it
    cfg = resolve("cartpole-swingup", "smoke")
    task = get_family("cartpole-swingup").split("train")[0]
    keys = []
    for root in (None, package):
        monkeypatch.setattr(oracle, "_CODE_VERSION", [oracle.code_version(root)])
        keys.append(oracle._oracle_key(cfg, task, "train"))
    assert keys[0] != keys[1] and keys[0]["code"] == oracle.code_version()
