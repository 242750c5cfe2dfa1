"""PEARL's point-navigation check: the family, its oracle and score, and the loop."""

import numpy as np
import pytest
import torch

from ghp_pyro.baselines.pearl.point_navigation import (
    EPISODE_STEPS,
    MAX_STEP,
    NUM_TRAIN,
    PointNavigation,
    PointNavigationPearl,
    goals,
    oracle_return,
    point_config,
    score,
)
from ghp_pyro.episodes import play


def test_goals_lie_on_the_upper_half_circle_in_a_fixed_order():
    g = goals()
    assert g.shape == (100, 2)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-6)
    assert (g[:, 1] >= -1e-6).all()
    angles = np.arctan2(g[:, 1], g[:, 0])
    np.testing.assert_allclose(np.sort(angles), np.linspace(0, np.pi, 100), atol=1e-6)
    # oyster's order (its seed-1337 shuffle of the 100 angles): the first goals are these
    assert np.rint(angles[:6] / np.pi * 99).astype(int).tolist() == [2, 48, 86, 44, 59, 56]
    assert len({tuple(x) for x in g[:NUM_TRAIN]} & {tuple(x) for x in g[NUM_TRAIN:]}) == 0


def test_env_moves_at_most_a_tenth_per_axis_and_rewards_minus_the_distance():
    env = PointNavigation()
    obs, _ = env.reset(options={"goal": (1.0, 0.0)})
    np.testing.assert_array_equal(obs, [0.0, 0.0])
    obs, reward, terminated, truncated, _ = env.step(np.array([5.0, -0.5]))
    np.testing.assert_allclose(obs, [0.1, -0.05], atol=1e-7)
    assert np.isclose(reward, -np.hypot(0.9, 0.05))
    assert not terminated and not truncated
    seeing = PointNavigation(observe_goal=True)
    obs, _ = seeing.reset(options={"goal": (0.0, 1.0)})
    np.testing.assert_array_equal(obs, [0.0, 0.0, 0.0, 1.0])
    assert seeing.observation_space.shape == (4,)
    obs, reward, *_ = seeing.step(np.array([0.0, 1.0]))
    np.testing.assert_allclose(obs, [0.0, 0.1, 0.0, 1.0], atol=1e-7)
    assert np.isclose(reward, -0.9)


def test_oracle_is_the_best_return_and_scores_are_normalised():
    env, rng = PointNavigation(), np.random.default_rng(0)
    for goal in goals()[::17]:
        best = oracle_return(goal)
        played = play(env, lambda o, g=goal: np.clip((g - o) / 0.1, -1, 1), EPISODE_STEPS, 0,
                      {"goal": goal})
        assert np.isclose(sum(played.reward), best, atol=1e-4)
        straight = play(env, lambda o, g=goal: (g - o) / max(np.linalg.norm(g - o), 1e-9),
                        EPISODE_STEPS, 0, {"goal": goal})
        assert sum(straight.reward) <= best + 1e-4
        for _ in range(20):
            noisy = play(env, lambda o, g=goal: np.clip((g - o) / 0.1, -1, 1)
                         + rng.normal(0, 0.5, 2), EPISODE_STEPS, 0, {"goal": goal})
            assert sum(noisy.reward) <= best + 1e-4
        assert np.isclose(score(best, goal), 1.0)
        assert np.isclose(score(-EPISODE_STEPS * 1.0, goal), 0.0, atol=1e-6)


def test_an_iteration_fills_the_buffers_as_the_collection_plan_says_and_tests_three_episodes():
    cfg = point_config(hidden=(16, 16), encoder_hidden=(16,), train_steps=3, meta_batch=4,
                       batch_size=16, context_batch=8, initial_episodes=1, prior_episodes=2,
                       extra_posterior_episodes=1, tasks_per_iteration=3)
    pearl = PointNavigationPearl(cfg)
    out = pearl.iteration(0)
    assert np.isfinite(out["q_loss"]) and np.isfinite(out["train_return"])
    # 80 initial episodes, then 3 drawn tasks x 3 episodes, 20 steps each
    assert pearl.total_steps == (NUM_TRAIN + 3 * 3) * EPISODE_STEPS
    assert int(pearl.replay.size.sum()) == pearl.total_steps
    # A drawn task's encoder buffer is cleared, then holds only its prior episodes.
    drawn = [int(s) for s in pearl.context.size if s != EPISODE_STEPS]
    assert drawn and all(s == 2 * EPISODE_STEPS for s in drawn), drawn
    goal = pearl.goals[-1]
    lines = pearl.test(goal, seed=0)
    assert len(lines) == 3
    for line in lines:  # no episode beats the oracle's, and each is scored against it
        assert line["return"] <= oracle_return(goal) + 1e-4
        assert line["score"] == pytest.approx(score(line["return"], goal))
        reach = EPISODE_STEPS * MAX_STEP * 2**0.5  # the farthest 20 bounded steps go
        assert 0 <= line["final_distance"] <= np.linalg.norm(goal) + reach
    # the same seed, the same episodes
    assert lines == pearl.test(pearl.goals[-1], seed=0)


def test_a_restored_state_goes_on_as_an_uninterrupted_run():
    cfg = point_config(hidden=(16, 16), encoder_hidden=(16,), train_steps=3, meta_batch=4,
                       batch_size=16, context_batch=8, initial_episodes=1, prior_episodes=1,
                       extra_posterior_episodes=1, tasks_per_iteration=2)
    straight = PointNavigationPearl(cfg)
    straight.iteration(0)
    straight.iteration(1)
    first = PointNavigationPearl(cfg)
    first.iteration(0)
    resumed = PointNavigationPearl(cfg)
    resumed.load_state_dict(first.state_dict())
    resumed.iteration(1)
    for a, b in zip(straight.learner.policy.parameters(), resumed.learner.policy.parameters()):
        assert torch.equal(a, b)
    assert resumed.total_steps == straight.total_steps
    assert straight.test(straight.goals[-1], seed=3) == resumed.test(resumed.goals[-1], seed=3)
