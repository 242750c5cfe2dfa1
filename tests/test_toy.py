"""The didactic example (paper Figure 2): a reduced run must show both properties of the issue.

1. After episode 1 (200 random steps) every hidden parameter's posterior mean is within 10 % of
   its true value (eta_x within 0.05 m) on both tasks, and every controlled episode's mean
   tip-to-goal distance is at most half the random episode's (except the episode in which the
   goal moves, planned with the old goal by design).
2. After the episode in which the goal moves, the goal's posterior mean is within 0.05 m of the
   new goal, and each other parameter's mean has moved by less than twice its posterior std
   before the move.

Reduced: 3 episodes with the goal moving in episode 3 (the default: 5, moving in 4), 45 steps
per planned episode, a smaller CEM population, 2 particles and 150 SVI steps (default 400;
at 150 the posterior values are at most 0.4 of their bounds on an AMD EPYC, the planned
distance 0.78 of its bound, as at 300); the random episode keeps the paper's 200 steps.
Thresholds are the issue's.
"""

from __future__ import annotations

import json

import pyro
import pyro.distributions as dist
import pytest
import torch
from click.testing import CliRunner
from pyro.infer import TraceMeanField_ELBO

from ghp_pyro import toy as toy_module
from ghp_pyro.cli.toy import toy
from ghp_pyro.config import ConfigError
from ghp_pyro.toy import FACTORS, ToyConfig, run_toy


@pytest.fixture(autouse=True)
def single_thread(fresh_pyro):
    """After conftest's fixture: one thread, as run_toy takes (its tensors are tiny, and a
    second thread only waits for a busy core)."""
    torch.set_num_threads(1)


REDUCED = dict(episodes=3, move_episode=3, steps=45, population=50, particles=2,
               svi_steps=150, mc_samples=2000)


@pytest.fixture(scope="module")
def reduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("toy")
    return run_toy(ToyConfig(**REDUCED), out=out), out


def _rows(result):
    return {t["pole_length"]: t["episodes"] for t in result["tasks"]}


def test_posterior_after_random_episode_and_control(reduced):
    result, _ = reduced
    tasks = _rows(result)
    assert sorted(tasks) == [0.5, 0.7]
    for length, rows in tasks.items():
        first = rows[1]
        assert first["random"]
        for name in ("eta_a", "eta_l"):
            p = first[name]
            assert abs(p["mean"] - p["true"]) <= 0.1 * abs(p["true"]), (length, name, p)
        assert first["eta_l"]["true"] == length
        assert abs(first["eta_x"]["mean"] - first["eta_x"]["true"]) <= 0.05, (length, first)
        random_distance = first["distance"]
        move = result["config"]["move_episode"]
        # The move episode is planned with the old goal on purpose (the surprise that
        # inference after it must absorb), so its tip sits about 1 m from the new goal.
        for row in rows[2:]:
            assert not row["random"]
            if row["episode"] == move:
                continue
            assert row["distance"] <= 0.5 * random_distance, (length, row["episode"],
                                                               row["distance"], random_distance)


def test_only_the_goal_follows_the_move(reduced):
    result, _ = reduced
    move = result["config"]["move_episode"]
    new_goal = result["config"]["moved_goal_x"]
    for length, rows in _rows(result).items():
        before, after = rows[move - 1], rows[move]
        assert before["eta_x"]["true"] != after["eta_x"]["true"] == new_goal
        assert abs(after["eta_x"]["mean"] - new_goal) <= 0.05, (length, after["eta_x"])
        for name in ("eta_a", "eta_l"):
            moved = abs(after[name]["mean"] - before[name]["mean"])
            assert moved < 2 * before[name]["std"], (length, name, moved, before[name])


def test_outputs_follow_the_schema(reduced):
    result, out = reduced
    on_disk = json.loads((out / "toy.json").read_text())
    assert on_disk["tasks"] == json.loads(json.dumps(result["tasks"]))
    for task in on_disk["tasks"]:
        assert set(task) >= {"pole_length", "episodes"}
        episodes = task["episodes"]
        assert [e["episode"] for e in episodes] == list(range(REDUCED["episodes"] + 1))
        assert episodes[0]["distance"] is None  # episode 0 is the prior
        for e in episodes:
            for name in FACTORS:
                assert set(e[name]) >= {"mean", "std", "true"}
                assert all(isinstance(e[name][k], float) for k in ("mean", "std", "true"))
                assert e[name]["std"] > 0
            if e["episode"]:
                assert isinstance(e["distance"], float) and e["distance"] >= 0
        # the prior: softplus of N(0, 1) has mean about 0.81
        assert episodes[0]["eta_a"]["mean"] == pytest.approx(0.81, abs=0.05)
    png = (out / "toy.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_cli_tiny_run(tmp_path):
    out = tmp_path / "cli"
    res = CliRunner().invoke(toy, [
        "--out", str(out), "--episodes", "2", "--steps", "3", "--random-steps", "20",
        "--population", "10", "--particles", "1", "--horizon", "3", "--svi-steps", "5",
        "--quiet",
    ])
    assert res.exit_code == 0, res.output
    assert (out / "toy.png").exists()
    assert "pole 0.5" in res.output and "pole 0.7" in res.output
    result = json.loads((out / "toy.json").read_text())
    expected = {"episodes": 2, "steps": 3, "random_steps": 20, "population": 10,
                "particles": 1, "horizon": 3, "svi_steps": 5}
    assert {k: result["config"][k] for k in expected} == expected


@pytest.mark.parametrize("args", [["--episodes", "0"], ["--population", "0"],
                                  ["--svi-steps", "-1"]])
def test_cli_bad_values_are_usage_errors(tmp_path, args):
    res = CliRunner().invoke(toy, ["--out", str(tmp_path / "x"), "--quiet", *args])
    assert res.exit_code == 2
    assert f"{args[0]} must be an integer >= 1" in res.output  # named as the flag
    assert not (tmp_path / "x").exists()


def test_config_validation():
    with pytest.raises(ConfigError, match="unknown toy settings"):
        run_toy(bogus=1)
    with pytest.raises(ConfigError, match="obs_noise"):
        ToyConfig(obs_noise=0.0)


def test_episode_loss_counts_each_transition_once_per_restart():
    """Each transition counts once per restart, whatever the number of ELBO particles."""
    g = torch.Generator().manual_seed(0)
    data = {"obs": torch.randn(7, 5, generator=g), "act": torch.randn(7, 1, generator=g),
            "next_obs": torch.randn(7, 5, generator=g), "reward": torch.randn(7, generator=g)}

    def point_guide(data, prior, obs_noise, reward_noise, restarts):
        with pyro.plate("restarts", restarts, dim=-2):
            for site in toy_module.SITES:
                pyro.sample(site, dist.Delta(torch.tensor(0.3)))

    prior = toy_module.Belief.standard_normal()
    losses = {
        (p, r): TraceMeanField_ELBO(num_particles=p, vectorize_particles=True,
                                    max_plate_nesting=2)
        .loss(toy_module.episode_model, point_guide, data, prior, 0.1, 0.1, r)
        for p in (1, 4) for r in (1, 3)
    }
    for (p, r), loss in losses.items():
        assert loss == pytest.approx(r * losses[1, 1], rel=1e-5), (p, r)


def test_restarts_find_the_moved_goal_that_one_start_mirrors():
    """The tip waits near x = 0.05 while the goal has moved to 1: ``-d^2`` is explained almost
    as well by the goal mirrored through the tip (about -0.9). SVI from the prior's loc finds
    the mirror; with restarts, the best ELBO is the true goal's."""
    from ghp_pyro.envs.cartpole import cartpole_dynamics, cartpole_reward

    g = torch.Generator().manual_seed(0)
    n = 100
    theta = 0.01 * torch.randn(n, generator=g)  # balanced upright
    obs = torch.stack([0.05 + 0.01 * torch.randn(n, generator=g),
                       0.01 * torch.randn(n, generator=g), theta.cos(), theta.sin(),
                       0.01 * torch.randn(n, generator=g)], -1)
    act = 0.1 * torch.randn(n, 1, generator=g)
    eta = torch.tensor([1.0, 0.5, 1.0])
    next_obs = cartpole_dynamics(obs, act, eta)
    data = {"obs": obs, "act": act, "next_obs": next_obs,
            "reward": cartpole_reward(obs, act, next_obs, eta, mode="squared")}
    # the belief of the old goal, x = 0; action scale and pole length known (latent units)
    prior = toy_module.Belief(torch.tensor([0.5413, -0.4328, 0.0]), torch.full((3,), 0.1))
    goal = {}
    for restarts in (1, 3):
        pyro.clear_param_store()
        pyro.set_rng_seed(0)
        config = ToyConfig(svi_steps=300, restarts=restarts)
        belief, _ = toy_module.infer_episode(data, prior, config, "restart_test")
        goal[restarts] = float(belief.loc[2])
    assert goal[1] < -0.5, goal
    assert abs(goal[3] - 1.0) < 0.01, goal


def test_svi_matches_the_laplace_approximation_of_a_short_random_episode():
    """SVI's posterior against an independent one (the log joint in plain torch, its mode and
    curvature): on 20 random steps with noise 0.1 the posterior is wide enough for the default
    400 steps to converge. A likelihood counted 4 times (as the bug that counted it once per
    ELBO particle did) gives std ratios of 0.49 here."""
    from ghp_pyro.envs.cartpole import CartPoleSwingUpEnv
    from ghp_pyro.episodes import play

    env = CartPoleSwingUpEnv(pole_length=0.5, action_scale=1.0, goal_x=0.0,
                             reward_mode="squared", track_limit=False)
    data = play(env, None, 20, 2).tensors()
    prior = toy_module.Belief.standard_normal()
    config = ToyConfig(obs_noise=0.1, reward_noise=0.1)
    pyro.set_rng_seed(0)
    svi, _ = toy_module.infer_episode(data, prior, config, "laplace_test")
    laplace = toy_module.laplace_approximation(data, prior, config, svi.loc)
    mean_error = (svi.loc.double() - laplace.loc) / laplace.scale
    ratio = svi.scale.double() / laplace.scale
    assert mean_error.abs().max() < 0.1, mean_error  # measured: 0.02
    assert 0.8 < ratio.min() and ratio.max() < 1.25, ratio  # measured: 0.93 to 0.99
