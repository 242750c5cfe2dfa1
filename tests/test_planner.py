"""Tests of the CEM / TS-infinity planner (real components, small budgets)."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest
import torch

import ghp_pyro  # noqa: F401  (registers the environments)
from ghp_pyro.envs.cartpole import cartpole_dynamics, cartpole_reward, cartpole_termination
from ghp_pyro.nets import GaussianEnsemble
from ghp_pyro.planning import CEMConfig, CEMPlanner, FunctionModel, LearnedModel


def _line_model(reward_fn, ensemble_size: int = 1) -> FunctionModel:
    """A 1-D known model: ``x' = x + a``."""
    return FunctionModel(lambda o, a, z: o + a, reward_fn, ensemble_size=ensemble_size)


# --------------------------------------------------------------------------------------------
# Control on the true cartpole


@pytest.mark.parametrize("goal_x", [0.0, 1.0])
def test_swings_up_and_holds_on_known_cartpole(goal_x: float) -> None:
    torch.manual_seed(0)
    env = gymnasium.make("ghp_pyro/CartPoleSwingUp-v0", goal_x=goal_x, reward_mode="exp")
    eta = torch.as_tensor(env.unwrapped.eta, dtype=torch.float32)
    model = FunctionModel(
        lambda o, a, z: cartpole_dynamics(o, a, eta),
        lambda o, a, o2, z: cartpole_reward(o, a, o2, eta, mode="exp"),
    )
    config = CEMConfig(population=100, horizon=15, iterations=3, particles=1)
    planner = CEMPlanner(
        model,
        env.action_space.low,
        env.action_space.high,
        config,
        termination_fn=cartpole_termination,
    )
    obs, _ = env.reset(seed=0)
    planner.reset()
    distances = []
    for _ in range(100):
        action = planner.plan(torch.as_tensor(obs)).numpy()
        obs, _, terminated, _, info = env.step(action)
        distances.append(info["tip_distance"])
        assert not terminated
    assert max(distances[-20:]) < 0.1, distances[-20:]


# --------------------------------------------------------------------------------------------
# Early termination


@pytest.mark.parametrize("done_penalty", [-100.0, 0.0])
def test_done_penalty_steers_away_from_termination(done_penalty: float) -> None:
    # Pushing right pays more (all rewards negative) but x > 0 terminates: with -100 the
    # planner stays left; with 0 terminating beats any surviving return, so it goes right.
    torch.manual_seed(0)
    model = _line_model(lambda o, a, o2, z: a[..., 0] - 2.0)
    config = CEMConfig(
        horizon=1, population=100, iterations=3, particles=1, done_penalty=done_penalty
    )
    planner = CEMPlanner(model, [-1.0], [1.0], config, termination_fn=lambda o: o[..., 0] > 0)
    action = planner.plan(torch.zeros(1)).item()
    if done_penalty < 0:
        assert action <= 0.0
    else:
        assert action > 0.0


def test_termination_rules() -> None:
    # Two members: member 0 moves right by 1 per step, member 1 stays. Reward 1 per step,
    # termination past x = 1.5, so member 0's particle terminates at step 2 of 3.
    shift = torch.tensor([1.0, 0.0]).view(2, 1, 1)
    model = FunctionModel(
        lambda o, a, z: o + shift, lambda o, a, o2, z: torch.ones(o.shape[:2]), ensemble_size=2
    )
    actions = torch.zeros(1, 3, 1)
    results = {}
    for rule in ("particle", "candidate"):
        config = CEMConfig(horizon=3, particles=2, done_penalty=-100.0, termination_rule=rule)
        planner = CEMPlanner(model, [-1.0], [1.0], config, lambda o: o[..., 0] > 1.5)
        results[rule] = planner.rollout(torch.zeros(1), actions)
    particle = results["particle"]
    assert particle.terminated.tolist() == [[True, False]]
    # A terminated particle's return is done_penalty, not its rewards before terminating.
    assert particle.particle_returns.tolist() == [[-100.0, 3.0]]
    assert particle.returns.item() == pytest.approx((-100.0 + 3.0) / 2)
    # Algorithm 1: one terminated particle gives the whole candidate done_penalty.
    assert results["candidate"].returns.item() == -100.0


# --------------------------------------------------------------------------------------------
# Trajectory sampling: members and latents


def test_particles_keep_their_member_over_the_horizon() -> None:
    members = 4
    shift = torch.arange(1.0, members + 1).view(members, 1, 1)  # member e adds e + 1
    model = FunctionModel(
        lambda o, a, z: o + shift, lambda o, a, o2, z: o2[..., 0], ensemble_size=members
    )
    config = CEMConfig(horizon=6, particles=8)
    planner = CEMPlanner(model, [-1.0], [1.0], config)
    result = planner.rollout(torch.zeros(1), torch.rand(5, 6, 1) * 2 - 1)
    deltas = result.observations.diff(dim=0)[..., 0]  # [H, population, P]
    expected = (result.member + 1).float().expand_as(deltas)
    assert torch.equal(deltas, expected)
    assert result.member.tolist() == [0, 0, 1, 1, 2, 2, 3, 3]


def _latent_echo_planner(particles: int) -> CEMPlanner:
    # The next observation is the particle's latent: the trajectory shows which z a row saw.
    model = FunctionModel(
        lambda o, a, z: z.clone(),
        lambda o, a, o2, z: z[..., 0],
        ensemble_size=2,
        dynamics_latent_dim=2,
        reward_latent_dim=2,
    )
    return CEMPlanner(model, [-1.0], [1.0], CEMConfig(horizon=2, particles=particles))


def test_each_particle_sees_its_own_latent() -> None:
    planner = _latent_echo_planner(particles=6)
    z = torch.randn(6, 2)  # a wide guide
    result = planner.rollout(
        torch.zeros(2), torch.zeros(4, 2, 1), latents={"dynamics": z, "reward": z + 10}
    )
    seen = result.observations[1]  # [population, P, 2]
    assert torch.equal(seen, z.expand(4, 6, 2))  # particle p got sample p, in every candidate
    assert torch.equal(result.rewards[0], (z[:, 0] + 10).expand(4, 6))
    assert len({tuple(row.tolist()) for row in seen[0]}) == 6


def test_latents_fresh_per_iteration_or_once_per_step() -> None:
    seen: list[torch.Tensor] = []

    def dynamics(o, a, z):
        seen.append(z[0, :2, 0].clone())
        return o + a

    model = FunctionModel(dynamics, lambda o, a, o2, z: o2[..., 0], dynamics_latent_dim=1)
    config = CEMConfig(horizon=1, population=4, iterations=3, particles=2)
    planner = CEMPlanner(model, [-1.0], [1.0], config)
    assert planner.num_latent_samples == 6
    fresh = torch.arange(6.0).view(6, 1)
    planner.plan(torch.zeros(1), {"dynamics": fresh})
    assert [s.tolist() for s in seen] == [[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]]
    seen.clear()
    planner.plan(torch.zeros(1), {"dynamics": fresh[:2]})
    assert [s.tolist() for s in seen] == [[0.0, 1.0]] * 3
    once = CEMPlanner(model, [-1.0], [1.0], CEMConfig(iterations=3, particles=2, latents="step"))
    assert once.num_latent_samples == 2
    with pytest.raises(ValueError, match="latents"):
        planner.plan(torch.zeros(1), {"dynamics": fresh[:5]})
    with pytest.raises(ValueError, match="dynamics"):
        planner.plan(torch.zeros(1))


# --------------------------------------------------------------------------------------------
# The learned model's fast path


def _random_nets(obs_dim=3, act_dim=2, latent_dim=4, ensemble=5, seed=0,
                 heteroscedastic_reward=True):
    torch.manual_seed(seed)
    dynamics = GaussianEnsemble((obs_dim, act_dim), latent_dim, obs_dim, (32, 48, 32), ensemble)
    reward = GaussianEnsemble((obs_dim, act_dim, obs_dim), latent_dim, 1, (16,), ensemble,
                              heteroscedastic=heteroscedastic_reward)
    with torch.no_grad():  # non-trivial standardization, to exercise its folding
        for net in (dynamics, reward):
            net.fit_normalizer(
                torch.randn(64, net.input_dim) * 3 + 1, torch.randn(64, net.output_dim) * 0.5 - 0.2
            )
            net.max_logvar.uniform_(-1, 1)
    return dynamics, reward


@pytest.mark.parametrize("heteroscedastic_reward", [True, False])
def test_fast_kernels_match_gaussian_ensemble_forward(heteroscedastic_reward: bool) -> None:
    dynamics, reward = _random_nets(heteroscedastic_reward=heteroscedastic_reward)
    model = LearnedModel(dynamics, reward)
    obs, act, nxt = torch.randn(5, 40, 3), torch.randn(5, 40, 2), torch.randn(5, 40, 3)
    z = torch.randn(5, 40, 4)
    with torch.inference_mode():
        for ours, theirs in (
            (model.dynamics_distribution(obs, act, z), dynamics((obs, act), z)),
            (model.reward_distribution(obs, act, nxt, z), reward((obs, act, nxt), z)),
        ):
            for a, b in zip(ours, theirs):
                torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def _generic_rollout_of(dynamics: GaussianEnsemble, reward_fn) -> FunctionModel:
    """The reference for a fast rollout: the generic one, calling ``dynamics``'
    :meth:`~ghp_pyro.nets.GaussianEnsemble.forward` (its mean) on expanded rows, and
    ``reward_fn(o, a, o2, z)``."""
    return FunctionModel(lambda o, a, z: o + dynamics((o, a), z)[0], reward_fn,
                         ensemble_size=5, dynamics_latent_dim=4, reward_latent_dim=4)


# (6, ...): several blocks and a ragged last one; row groups 3 fit some blocks, not others.
@pytest.mark.parametrize(("block_rows", "row_groups"), [(None, None), (6, 1), (6, 2), (6, 3)])
def test_fast_rollout_matches_forward_row_by_row(
    block_rows: int | None, row_groups: int | None
) -> None:
    dynamics, reward = _random_nets()
    reference = _generic_rollout_of(dynamics, lambda o, a, o2, z: reward((o, a, o2), z)[0][..., 0])
    fast = LearnedModel(
        dynamics, reward, sample_dynamics=False, block_rows=block_rows, row_groups=row_groups
    )
    config = CEMConfig(horizon=4, particles=10)
    latents = {"dynamics": torch.randn(10, 4), "reward": torch.randn(10, 4)}
    obs, actions = torch.randn(3), torch.rand(7, 4, 2) * 2 - 1
    expected = CEMPlanner(reference, [-1, -1], [1, 1], config).rollout(obs, actions, latents)
    got = CEMPlanner(fast, [-1, -1], [1, 1], config).rollout(obs, actions, latents)
    torch.testing.assert_close(got.observations, expected.observations, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got.rewards, expected.rewards, rtol=1e-5, atol=1e-5)


def test_sampled_rollout_spreads_particles_and_plans() -> None:
    dynamics, reward = _random_nets()
    model = LearnedModel(dynamics, reward)
    config = CEMConfig(horizon=3, population=20, iterations=2, particles=10, reward="sample")
    planner = CEMPlanner(model, [-1, -1], [1, 1], config)
    z = torch.zeros(planner.num_latent_samples, 4)
    result = planner.rollout(torch.randn(3), torch.zeros(2, 3, 2), {"dynamics": z, "reward": z})
    # Same member, same latent, same actions: particles differ by the model's noise only.
    assert result.observations[1, 0, 0].ne(result.observations[1, 0, 1]).all()
    action = planner.plan(torch.randn(3), {"dynamics": z, "reward": z})
    assert action.shape == (2,) and bool(((action >= -1) & (action <= 1)).all())


# --------------------------------------------------------------------------------------------
# CEM mechanics


def test_warm_start_shifts_the_previous_plan() -> None:
    torch.manual_seed(0)
    model = _line_model(lambda o, a, o2, z: -((o2[..., 0] - 0.7) ** 2))
    config = CEMConfig(horizon=5, population=50, iterations=2, particles=1)
    planner = CEMPlanner(model, [-1.0], [2.0], config)
    middle = torch.tensor([[0.5]])
    assert torch.equal(planner.initial_mean(), middle.expand(5, 1))
    assert planner.last_plan() is None
    first = planner.plan(torch.zeros(1))
    plan = planner.last_plan().clone()  # the final CEM mean, kept for the warm start
    assert torch.equal(first, plan[0])
    assert torch.equal(planner.initial_mean(), torch.cat((plan[1:], middle)))
    planner.reset()
    assert planner.last_plan() is None
    assert torch.equal(planner.initial_mean(), middle.expand(5, 1))


@pytest.mark.parametrize("smoothing", ["std", "variance"])
def test_refit_smooths_the_chosen_spread_statistic(smoothing: str) -> None:
    config = CEMConfig(horizon=2, population=30, iterations=2, particles=1, alpha=0.25,
                       smoothing=smoothing)
    planner = CEMPlanner(_line_model(lambda o, a, o2, z: -(a[..., 0] - 0.3).square()),
                         [-1.0], [1.0], config)
    mean, std = torch.zeros(2, 1), torch.ones(2, 1)
    elites = torch.tensor([[[0.2], [0.0]], [[0.4], [0.0]], [[0.6], [0.6]]])
    new_mean, new_std = planner.refit(mean, std, elites)
    torch.testing.assert_close(new_mean, torch.tensor([[0.3], [0.15]]))
    elite_var = torch.tensor([[0.08 / 3], [0.08]])  # population variances of the two steps
    expected = (0.25 + 0.75 * elite_var).sqrt() if smoothing == "variance" else (
        0.25 + 0.75 * elite_var.sqrt())
    torch.testing.assert_close(new_std, expected)
    action = planner.plan(torch.zeros(1)).item()  # and it plans with it
    assert abs(action - 0.3) < 0.3


def test_actions_stay_within_bounds_and_config_is_checked() -> None:
    model = _line_model(lambda o, a, o2, z: a[..., 0] * 100)  # wants to push past the bound
    for sampling in ("clip", "truncated"):
        config = CEMConfig(horizon=2, population=30, iterations=2, particles=1, sampling=sampling)
        planner = CEMPlanner(model, [-0.5], [0.25], config)
        action = planner.plan(torch.zeros(1)).item()
        assert -0.5 <= action <= 0.25
        assert action > 0.1
    with pytest.raises(ValueError, match="multiple"):
        CEMPlanner(
            _line_model(lambda *a: a[0][..., 0], ensemble_size=3),
            [-1],
            [1],
            CEMConfig(particles=10),
        )
    with pytest.raises(ValueError, match="termination_rule"):
        CEMConfig(termination_rule="any")
    with pytest.raises(ValueError, match="smoothing must be one of std, variance"):
        CEMConfig(smoothing="var")
    assert CEMConfig.paper().population == 512
    assert np.isclose(CEMConfig().num_elites, 10)


# --------------------------------------------------------------------------------------------
# Tasks in lockstep


def _double_nets(seed: int, latent_dim: int = 4):
    dynamics, reward = _random_nets(latent_dim=latent_dim, seed=seed)
    return dynamics.double(), reward.double()


def _injected_noise(config: CEMConfig, tasks: int, seed: int = 1) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(tasks, config.population, config.horizon, 2, dtype=torch.float64,
                        generator=gen) for _ in range(config.iterations)]


@pytest.mark.parametrize("per_task", [False, True])
def test_a_task_planned_alone_and_in_a_batch_of_ten_gets_the_same_plan(per_task: bool) -> None:
    # Float64 and injected sampling noise: any difference is the batching's, not rounding's.
    # Shared nets with per-task latents (a GHP-MDP), or one model per task (the Specialist).
    config = CEMConfig(horizon=4, population=30, iterations=2, particles=10)
    tasks = 10
    if per_task:
        nets = [_double_nets(seed, latent_dim=0) for seed in range(tasks)]
        batch_model = LearnedModel([d for d, _ in nets], [r for _, r in nets],
                                   sample_dynamics=False)
        latents = None
    else:
        dynamics, reward = _double_nets(0)
        batch_model = LearnedModel(dynamics, reward, sample_dynamics=False)
        gen = torch.Generator().manual_seed(2)
        z = torch.randn(tasks, config.iterations * 10, 4, dtype=torch.float64, generator=gen)
        latents = {"dynamics": z, "reward": z.flip(-1)}
    obs = torch.randn(tasks, 3, dtype=torch.float64)
    noise = _injected_noise(config, tasks)
    batch = CEMPlanner(batch_model, [-1, -1], [1, 1], config, dtype=torch.float64)
    batch.reset(tasks)
    together = batch.plan_tasks(obs, latents, noise=noise)
    assert together.shape == (tasks, 2)
    for t in (0, 3, 9):
        if per_task:
            alone_model = LearnedModel(*nets[t], sample_dynamics=False)
            alone_latents = None
        else:
            alone_model = batch_model
            alone_latents = {k: v[t] for k, v in latents.items()}
        alone = CEMPlanner(alone_model, [-1, -1], [1, 1], config, dtype=torch.float64)
        alone.reset(1)
        action = alone.plan_tasks(obs[t:t + 1], None if alone_latents is None else
                                  {k: v[None] for k, v in alone_latents.items()},
                                  noise=[n[t:t + 1] for n in noise])
        torch.testing.assert_close(action[0], together[t], rtol=1e-12, atol=1e-12)
        # The final CEM mean (what the elites refitted) is the same, not just its first step.
        torch.testing.assert_close(alone._previous_plans[0], batch._previous_plans[t],
                                   rtol=1e-12, atol=1e-12)
        if not per_task:  # the single-task API plans as a batch of one, draw for draw
            alone.reset(1)
            torch.manual_seed(11)
            single = alone.plan(obs[t], alone_latents)
            alone.reset(1)
            torch.manual_seed(11)
            batched = alone.plan_tasks(obs[t:t + 1],
                                       {k: v[None] for k, v in alone_latents.items()})
            assert single.shape == (2,)
            torch.testing.assert_close(single, batched[0], rtol=1e-12, atol=1e-12)


def test_a_task_that_drops_out_leaves_the_others_their_plans() -> None:
    config = CEMConfig(horizon=4, population=30, iterations=2, particles=10)
    dynamics, reward = _double_nets(0)
    model = LearnedModel(dynamics, reward, sample_dynamics=False)
    gen = torch.Generator().manual_seed(3)
    z = torch.randn(4, config.iterations * 10, 4, dtype=torch.float64, generator=gen)
    latents = {"dynamics": z, "reward": z}
    obs = torch.randn(4, 3, dtype=torch.float64)
    steps = [_injected_noise(config, 4, seed) for seed in (5, 6)]
    full, dropped = (CEMPlanner(model, [-1, -1], [1, 1], config, dtype=torch.float64)
                     for _ in range(2))
    for planner in (full, dropped):
        planner.reset(4)
        planner.plan_tasks(obs, latents, noise=steps[0])
    step_1_plan = dropped._previous_plans[1].clone()
    # Step 2: task 1 has terminated and drops out of one batch; the others get the same.
    a_full = full.plan_tasks(obs, latents, noise=steps[1])
    keep = [0, 2, 3]
    a_kept = dropped.plan_tasks(obs[keep], {k: v[keep] for k, v in latents.items()},
                                tasks=keep, noise=[n[keep] for n in steps[1]])
    torch.testing.assert_close(a_kept, a_full[keep], rtol=1e-12, atol=1e-12)
    # Its warm start is untouched: the slot still holds its step-1 plan.
    assert torch.equal(dropped._previous_plans[1], step_1_plan)
    assert not torch.equal(full._previous_plans[1], step_1_plan)


def test_per_task_known_models_plan_each_task_on_its_own_dynamics() -> None:
    # The oracle's lockstep model: every task's true dynamics, selected by task index.
    goals = torch.tensor([-0.5, 0.3, 0.8])

    def reward(o, a, o2, z, tasks):
        return -(o2[..., 0] - goals[tasks][:, None]).square()

    model = FunctionModel(lambda o, a, z, tasks: o + a, reward, num_tasks=3)
    config = CEMConfig(horizon=3, population=200, iterations=4, particles=1)
    planner = CEMPlanner(model, [-1.0], [1.0], config)
    torch.manual_seed(0)
    planner.reset(3)
    actions = planner.plan_tasks(torch.zeros(2, 1), tasks=[0, 2])
    assert actions[0].item() == pytest.approx(-0.5, abs=0.1)
    assert actions[1].item() == pytest.approx(0.8, abs=0.15)


@pytest.mark.parametrize("per_task", [False, True])
def test_planning_with_the_true_reward_scores_each_tasks_predicted_states(per_task: bool) -> None:
    """``LearnedModel(true_reward=...)``: the learned dynamics, each planned task's own known
    reward on the predicted transitions (rows regrouped by task and back), in the fused
    rollout and the generic one alike; the reward net plays no part."""
    from ghp_pyro.planning.rollout import evaluate_action_sequences

    goals = torch.tensor([-0.5, 0.3, 0.8, 1.5])

    def reward(o, a, o2, z, tasks):  # rows grouped by task: [T, R, ds]
        return -(o2[..., 0] - goals[tasks][:, None]).square() + 0.1 * a[..., 0] - o[..., 1]

    if per_task:
        nets = [_random_nets(latent_dim=0, seed=s) for s in range(4)]
        model = LearnedModel([d for d, _ in nets], [r for _, r in nets], sample_dynamics=False,
                             true_reward=reward)
        dz = 0
    else:
        model = LearnedModel(*_random_nets(), sample_dynamics=False, true_reward=reward)
        dz = 4
    tasks = torch.tensor([3, 0, 2])  # slots, not 0 ... T - 1
    t, pop, horizon, k = 3, 6, 4, 2
    z = torch.randn(t, 5, k, dz)
    actions = torch.rand(t, pop, horizon, 2)
    result = evaluate_action_sequences(model, torch.randn(t, 3), actions, z, z, tasks=tasks,
                                       record=True)
    o, o2 = result.observations[:-1], result.observations[1:]  # [H, T, pop, P, ds]
    act = actions.permute(2, 0, 1, 3)[:, :, :, None]  # [H, T, pop, 1, da]
    expected = (-(o2[..., 0] - goals[tasks][None, :, None, None]).square()
                + 0.1 * act[..., 0] - o[..., 1])
    torch.testing.assert_close(result.rewards, expected, rtol=1e-5, atol=1e-5)
    for net in model.reward_nets:
        with torch.no_grad():
            for p in net.parameters():
                p.add_(1.0)
    again = evaluate_action_sequences(model, result.observations[0, :, 0, 0], actions, z, z,
                                      tasks=tasks, record=True)
    torch.testing.assert_close(again.rewards, result.rewards)
    # The generic path (rows [M, R]: task-major per member when shared, M = T * E per task).
    members = model.ensemble_size * (t if per_task else 1)
    grid = torch.randn(model.ensemble_size, t, 8, 3)  # [E, T, R', ds]
    rows = (grid.transpose(0, 1) if per_task else grid).reshape(members, -1, 3)
    got = model.reward(rows, rows[..., :2], rows, None, tasks)
    want = (-(grid[..., 0] - goals[tasks][None, :, None]).square() + 0.1 * grid[..., 0]
            - grid[..., 1])
    want = (want.transpose(0, 1) if per_task else want).reshape(members, -1)
    torch.testing.assert_close(got, want)


def test_a_rollout_that_blew_up_is_never_an_elite() -> None:
    """A return of +inf (a model that blew up, here wherever the first action is above 0.5)
    or NaN ranks below every finite one: the planner chooses the best finite plan."""
    def reward(o, a, o2, z):
        r = -(a[..., 0] - 0.2).abs()
        r = torch.where(a[..., 0] > 0.5, torch.inf, r)
        return torch.where(a[..., 0] < -0.5, torch.nan, r)

    torch.manual_seed(0)
    planner = CEMPlanner(_line_model(reward), [-1.0], [1.0],
                         CEMConfig(population=200, horizon=2, iterations=4, particles=1))
    result = planner.rollout(torch.zeros(1), torch.tensor([[[0.9], [0.9]], [[-0.9], [0.0]],
                                                            [[0.2], [0.2]]]))
    assert result.returns.tolist()[:2] == [-math.inf, -math.inf]
    assert math.isfinite(result.returns[2])
    action = planner.plan(torch.zeros(1))
    assert -0.5 <= action.item() <= 0.5, action


def _log_scale_reward_nets(heteroscedastic_reward: bool
                           ) -> tuple[GaussianEnsemble, GaussianEnsemble]:
    """Random dynamics nets and a log-scale reward net (offset 0.01) of non-trivial widths."""
    dynamics, _ = _random_nets()
    torch.manual_seed(1)
    reward = GaussianEnsemble((3, 2, 3), 4, 1, (16,), 5, heteroscedastic=heteroscedastic_reward,
                              log_offset=0.01)
    with torch.no_grad():
        reward.fit_normalizer(torch.randn(64, 8) * 3 + 1, torch.rand(64, 1) ** 4)
        reward.max_logvar.uniform_(-1, 1)
    return dynamics, reward


@pytest.mark.parametrize("heteroscedastic_reward", [True, False])
def test_fast_rollout_of_a_log_scale_reward_matches_its_likelihood(
    heteroscedastic_reward: bool
) -> None:
    """``reward="mean"``: each row's reward is the median of the net's shifted log-normal."""
    dynamics, reward = _log_scale_reward_nets(heteroscedastic_reward)

    def median(o, a, o2, z):  # the planner's reward: the median of the net's shifted log-normal
        return reward.distribution(*reward((o, a, o2), z)).icdf(torch.tensor(0.5))[..., 0]

    reference = _generic_rollout_of(dynamics, median)
    fast = LearnedModel(dynamics, reward, sample_dynamics=False)
    config = CEMConfig(horizon=4, particles=10, reward="mean")
    latents = {"dynamics": torch.randn(10, 4), "reward": torch.randn(10, 4)}
    obs, actions = torch.randn(3), torch.rand(7, 4, 2) * 2 - 1
    got = CEMPlanner(fast, [-1, -1], [1, 1], config).rollout(obs, actions, latents)
    expected = CEMPlanner(reference, [-1, -1], [1, 1], config).rollout(obs, actions, latents)
    torch.testing.assert_close(got.rewards, expected.rewards, rtol=1e-5, atol=1e-5)
    o, a, o2, z = torch.randn(5, 6, 3), torch.randn(5, 6, 2), torch.randn(5, 6, 3), \
        torch.randn(5, 6, 4)
    with torch.no_grad():
        torch.testing.assert_close(fast.reward(o, a, o2, z, None), median(o, a, o2, z),
                                   rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("heteroscedastic_reward", [True, False])
def test_fast_rollout_draws_a_log_scale_reward_from_its_likelihood(
        heteroscedastic_reward: bool) -> None:
    """``reward="sample"``: each row's reward is a draw of the net's shifted log-normal, so its
    probability integral transform, ``Phi((log(r + c) - loc) / scale)`` with the row's own
    ``loc`` and ``scale``, is uniform over the rows (no cap in the way here)."""
    dynamics, reward = _log_scale_reward_nets(heteroscedastic_reward)
    reward.target_max.fill_(math.inf)

    def log_space_loc(o, a, o2, z):
        return reward((o, a, o2), z)[0][..., 0]

    def log_space_scale(o, a, o2, z):
        return torch.exp(0.5 * reward((o, a, o2), z)[1])[..., 0]

    latents = {"dynamics": torch.randn(10, 4), "reward": torch.randn(10, 4)}
    obs, actions = torch.randn(3), torch.rand(7, 4, 2) * 2 - 1
    mean_config = CEMConfig(horizon=4, particles=10, reward="mean")
    # each row's loc and scale, laid out as the fast rollout lays out its draws
    loc, scale = (CEMPlanner(_generic_rollout_of(dynamics, fn), [-1, -1], [1, 1], mean_config)
                  .rollout(obs, actions, latents).rewards
                  for fn in (log_space_loc, log_space_scale))
    fast = LearnedModel(dynamics, reward, sample_dynamics=False)
    torch.manual_seed(2)
    drawn = CEMPlanner(fast, [-1, -1], [1, 1], CEMConfig(horizon=4, particles=10,
                                                         reward="sample")
                       ).rollout(obs, actions, latents).rewards
    assert bool((drawn > -0.01).all())  # the likelihood's support
    u = torch.distributions.Normal(0.0, 1.0).cdf((torch.log(drawn + 0.01) - loc) / scale)
    u = u.flatten().sort().values.double()
    assert len(u) == 7 * 10 * 4
    rank = torch.arange(1, len(u) + 1, dtype=torch.float64)
    ks = float(torch.maximum(rank / len(u) - u, u - (rank - 1) / len(u)).max())
    assert ks < 0.1, ks  # Kolmogorov-Smirnov: its 1% level at 280 draws is 0.097
    assert float(scale.std()) > 0.01 or not heteroscedastic_reward  # rows of unlike widths


def test_a_log_scale_reward_is_capped_at_the_largest_reward_seen() -> None:
    # exp of a log-scale mean extrapolated above the data would promise unbounded returns.
    dynamics, _ = _random_nets()
    reward = GaussianEnsemble((3, 2, 3), 4, 1, (16,), 5, heteroscedastic=False, log_offset=0.01)
    with torch.no_grad():
        reward.fit_normalizer(torch.randn(64, 8), torch.rand(64, 1) * 0.5)
        assert torch.allclose(reward.target_max, torch.log(torch.tensor([0.5 + 0.01])), atol=0.1)
        reward.head.bias[..., 0] += 50.0  # every prediction far above anything seen
    fast = LearnedModel(dynamics, reward, sample_dynamics=False)
    latents = {"dynamics": torch.randn(10, 4), "reward": torch.randn(10, 4)}
    for mode in ("mean", "sample"):
        got = CEMPlanner(fast, [-1, -1], [1, 1], CEMConfig(horizon=4, particles=10, reward=mode)
                         ).rollout(torch.randn(3), torch.rand(7, 4, 2) * 2 - 1, latents)
        largest = float(reward.target_max.exp() - 0.01)
        torch.testing.assert_close(got.rewards, torch.full_like(got.rewards, largest))
    o, a, o2, z = (torch.randn(5, 6, d) for d in (3, 2, 3, 4))
    with torch.no_grad():
        assert float(fast.reward(o, a, o2, z, None).max()) <= largest + 1e-6
