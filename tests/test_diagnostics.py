"""The models' diagnostics of a fit: one-step errors on data no training has seen, and the
planner's optimism, on real fits, real planners and the cartpole's true model."""

import json

import numpy as np
import pytest
import torch

from ghp_pyro import loop
from ghp_pyro.agents import planner_config
from ghp_pyro.config import resolve
from ghp_pyro.diagnostics import EPISODE_KEYS, ROUND_KEYS, model_optimism
from ghp_pyro.envs.families import get_family
from ghp_pyro.episodes import reseed, run_episode
from ghp_pyro.learners import SharedLearner
from ghp_pyro.planning import CEMPlanner, FunctionModel


def test_optimism_compares_each_steps_promise_with_the_next_h_rewards():
    rewards = [1.0, 2.0, 3.0, 4.0, 5.0]
    # a time limit: only steps with 2 steps ahead are scored (0-3), realized 3, 5, 7, 9
    out = model_optimism([4.0, 5.0, 8.0, 9.0, 100.0], rewards, horizon=2, terminated=False)
    assert out == {"predicted_return_h": 6.5, "realized_return_h": 6.0, "optimism": 0.5}
    # terminated: nothing comes after the end, so the last step is scored too (realized 5)
    out = model_optimism([4.0, 5.0, 8.0, 9.0, 5.0], rewards, horizon=2, terminated=True)
    assert out["realized_return_h"] == pytest.approx(29 / 5) and out["optimism"] == 0.4
    # a non-finite promise (every candidate blew up) is left out, not averaged in
    out = model_optimism([float("nan"), 5.0, 7.0, 9.0, 0.0], rewards, horizon=2,
                         terminated=False)
    assert out["predicted_return_h"] == 7.0 and out["optimism"] == 0.0
    assert model_optimism([1.0], [1.0], horizon=3, terminated=False) is None
    with pytest.raises(ValueError, match="2 predictions for 1 steps"):
        model_optimism([1.0, 2.0], [1.0], horizon=1, terminated=False)


def _true_model_episode(plan_task, act_task, steps=30):
    """One episode on ``act_task``'s env, planned on ``plan_task``'s true model (the
    oracle's planner): its optimism."""
    cfg = resolve("cartpole-swingup", "cpu", None)
    family = get_family(cfg.env)
    env = family.make_env(act_task)
    pcfg = planner_config(cfg, "train", particles=1)
    planner = CEMPlanner(FunctionModel(*family.known_models([plan_task], env), num_tasks=1),
                         torch.as_tensor(env.action_space.low),
                         torch.as_tensor(env.action_space.high), pcfg,
                         termination_fn=family.termination)
    reseed(0)
    planner.reset(1)
    promised = []

    def policy(obs):
        action = planner.plan(torch.as_tensor(obs, dtype=torch.float32))
        promised.append(float(planner.predicted_returns[0]))
        return action.numpy()

    episode = run_episode(env, family, act_task, policy, steps, seed=0)
    return model_optimism(promised, episode.reward, pcfg.horizon, episode.terminated)


def test_a_planner_on_the_true_model_is_not_optimistic_and_on_a_wrong_one_is():
    family = get_family("cartpole-swingup")
    task = family.split("train", 0)[3]
    exact = _true_model_episode(task, task)
    assert exact["realized_return_h"] > 1.0  # the pole is up and earning
    assert abs(exact["optimism"]) < 0.05 * exact["realized_return_h"], exact
    # planning for a goal 2 m away from the one the env rewards: the model promises what the
    # env does not pay
    goal = task["goal_x"]
    wrong_goal = family.task(**{**task.as_dict(), "goal_x": -goal if goal else 1.0})
    wrong = _true_model_episode(wrong_goal, task)
    assert wrong["optimism"] > 0.5 * wrong["predicted_return_h"] > 0, wrong


def test_a_rounds_heldout_error_is_on_data_no_training_has_seen(tmp_path, monkeypatch):
    """Each planned episode is scored by the model that planned it before any training round
    has had its transitions; the next round trains on them."""
    trained_on: dict[int, torch.Tensor] = {}
    scored: list[torch.Tensor] = []
    train, errors = SharedLearner.train, loop.one_step_errors

    def spy_train(self, buffer, round_index):
        trained_on[round_index] = torch.cat([buffer.obs, buffer.act], -1).clone()
        return train(self, buffer, round_index)

    def spy_errors(structure, buffer):
        scored.append(torch.cat([buffer.obs, buffer.act], -1).clone())
        return errors(structure, buffer)

    monkeypatch.setattr(SharedLearner, "train", spy_train)
    monkeypatch.setattr(loop, "one_step_errors", spy_errors)
    cfg = resolve("cartpole-swingup", "smoke", None, {"loop": {"rounds": 2}})
    summary = loop.fit(cfg, get_family(cfg.env), tmp_path / "run")
    lines = [m for m in map(json.loads, (tmp_path / "run" / "metrics.jsonl").read_text()
                            .splitlines()) if m["phase"] == "train"]
    assert len(scored) == len(lines) == 2 * len(cfg_tasks(cfg))

    def seen(rows, data):
        return (rows[:, None, :] == data[None, :, :]).all(-1).any(-1)

    for line, rows in zip(lines, scored):
        r = line["round"]
        assert not seen(rows, trained_on[r]).any()  # the model that planned it never had it
        if r + 1 in trained_on:
            assert seen(rows, trained_on[r + 1]).all()  # the next round trains on it
        assert set(EPISODE_KEYS) <= set(line), set(EPISODE_KEYS) - set(line)
        assert len(line["heldout_dynamics_mse"]) == rows.shape[1] - 1  # per state dimension
        assert line["optimism"] == pytest.approx(
            line["predicted_return_h"] - line["realized_return_h"], abs=2e-4)
    # summary.json: each round's means over its tasks
    assert [row["round"] for row in summary["rounds"]] == [0, 1]
    for row in summary["rounds"]:
        assert set(ROUND_KEYS) <= set(row) <= {"round", "oracle_fraction", *ROUND_KEYS}
        episodes = [m for m in lines if m["round"] == row["round"]]
        fractions = [m["oracle_fraction"] for m in episodes if m["oracle_fraction"] is not None]
        assert row.get("oracle_fraction") == (
            pytest.approx(np.mean(fractions), abs=1e-4) if fractions else None)
        for key in ROUND_KEYS:  # per-dimension lists averaged dimension by dimension
            expected = np.mean([m[key] for m in episodes], axis=0)
            assert np.asarray(row[key]) == pytest.approx(expected, abs=1e-4), key


def cfg_tasks(cfg):
    return get_family(cfg.env).split("train", cfg.split_seed)


def test_early_stopping_holds_out_data_stops_on_its_nll_and_keeps_the_best_weights(
        monkeypatch):
    """A round with a held-out part: never trained on, looked at every ``eval_every`` steps,
    the round stopped after ``patience`` looks without improvement, the best look's nets and
    guide restored."""
    import pyro
    from test_models import CONFIG, SYNTHETIC, buffer_of

    from ghp_pyro import inference
    from ghp_pyro.inference import Trainer, member_nll
    from ghp_pyro.models import STRUCTURES

    train = SYNTHETIC.splits()["train"]
    data = buffer_of(train, 12, seed=0)  # few transitions: the nets overfit them quickly
    pyro.clear_param_store()
    structure = STRUCTURES["structured"](SYNTHETIC, train, 2, 1, CONFIG)
    looks, trained_rows = [], []
    nll = inference.member_nll

    def recorded(s, buffer, *args, **kwargs):
        out = nll(s, buffer, *args, **kwargs)
        looks.append((torch.cat([buffer.obs, buffer.act], -1), float(out.mean())))
        return out

    batch = inference.ReplayBuffer.batch

    def seen(self, boot, positions, context=None):
        trained_rows.append(torch.cat([self.obs, self.act], -1))
        return batch(self, boot, positions, context)

    monkeypatch.setattr(inference, "member_nll", recorded)
    monkeypatch.setattr(inference.ReplayBuffer, "batch", seen)
    trainer = Trainer(structure, lr=1e-2, early_stopping=(0.25, 20, 3))
    losses = trainer.fit(data, steps=3000, batch_size=64,
                         generator=torch.Generator().manual_seed(0))
    held = looks[0][0]
    assert len(held) == round(0.25 * len(data))
    assert not (held[:, None, :] == trained_rows[0][None]).all(-1).any()  # never trained on
    stop = trainer.last_stop
    assert stop["stopped_at"] == len(losses) < 3000 and len(losses) == 20 * len(looks)
    best = min(v for _, v in looks)
    assert stop["heldout_nll"] == pytest.approx(best, abs=1e-4)
    # the weights kept are the best look's, not the last step's
    monkeypatch.undo()
    order = torch.randperm(len(data), generator=torch.Generator().manual_seed(0))
    held_buffer = data.rows(order[: len(held)])
    assert float(member_nll(structure, held_buffer).mean()) == pytest.approx(best, abs=1e-4)
    assert looks[-1][1] > best


def test_early_stopping_on_mse_looks_at_the_means_squared_error_alone(monkeypatch):
    """``stop_on="mse"`` (mbrl-lib's ``ModelTrainer``): the looks score the held-out means'
    squared error over the state change's dimensions and the reward, the held-out NLL is
    never looked at, and the best look's weights are kept."""
    import pyro
    from test_models import CONFIG, SYNTHETIC, buffer_of

    from ghp_pyro import inference
    from ghp_pyro.inference import Trainer, heldout_mse, one_step_errors
    from ghp_pyro.models import STRUCTURES

    train = SYNTHETIC.splits()["train"]
    data = buffer_of(train, 12, seed=0)
    pyro.clear_param_store()
    structure = STRUCTURES["structured"](SYNTHETIC, train, 2, 1, CONFIG)
    looks = []
    mse = inference.heldout_mse

    def recorded(s, buffer):
        looks.append(mse(s, buffer))
        return looks[-1]

    def no_nll(*args, **kwargs):
        raise AssertionError("the held-out NLL was looked at")

    monkeypatch.setattr(inference, "heldout_mse", recorded)
    monkeypatch.setattr(inference, "member_nll", no_nll)
    trainer = Trainer(structure, lr=1e-2, early_stopping=(0.25, 10, 2, "mse"))
    losses = trainer.fit(data, steps=3000, batch_size=64,
                         generator=torch.Generator().manual_seed(0))
    monkeypatch.undo()
    stop = trainer.last_stop
    assert set(stop) == {"stopped_at", "heldout_mse"}
    assert stop["stopped_at"] == len(losses) < 3000 and len(losses) == 10 * len(looks)
    best = looks[0]  # the rule: a look is the new best where it improves by 1% or more
    for score in looks[1:]:
        best = score if best - score > 0.01 * abs(best) else best
    assert stop["heldout_mse"] == pytest.approx(best, abs=1e-4)
    order = torch.randperm(len(data), generator=torch.Generator().manual_seed(0))
    held = data.rows(order[: round(0.25 * len(data))])
    assert heldout_mse(structure, held) == pytest.approx(best, abs=1e-4)
    errors = one_step_errors(structure, held)
    outputs = [*errors["dynamics_mse"], errors["reward_mse"]]
    assert heldout_mse(structure, held) == pytest.approx(sum(outputs) / len(outputs))
    # A squared error averaged over the outputs with the reward one of them, whatever computes
    # it: the rewards moved by +-c (targets only, no net's input) add c^2 / (state dims + 1).
    from ghp_pyro.buffer import ReplayBuffer

    def rewards_moved(by: float) -> ReplayBuffer:
        return ReplayBuffer(held.family, held.tasks, held.obs, held.act, held.next_obs,
                            held.reward + by, held.task_index)

    c, dims = 0.5, held.obs.shape[-1]
    moved = (heldout_mse(structure, rewards_moved(c)) + heldout_mse(structure, rewards_moved(-c))
             - 2 * heldout_mse(structure, held))
    assert moved == pytest.approx(2 * c ** 2 / (dims + 1), rel=1e-3)


@pytest.mark.parametrize("structure", ["structured", "specialist"])
def test_a_fresh_start_trains_each_round_from_the_initial_weights(structure):
    """With ``train.fresh_start`` a round's weights are those of a new learner (the same
    seed) trained on that round's data alone; warm (the default) they are not."""
    import pyro

    from ghp_pyro.buffer import ReplayBuffer
    from ghp_pyro.episodes import seed_for
    from ghp_pyro.learners import make_learner

    family = get_family("cartpole-swingup")
    tasks = family.split("train")[:3]

    def buffer(seed):
        g = torch.Generator().manual_seed(seed)
        data = ReplayBuffer(family, tasks)
        for task in tasks:
            obs, act = torch.randn(30, 5, generator=g), torch.rand(30, 1, generator=g) * 2 - 1
            data.add(task, obs, act, obs + 0.1 * torch.randn(30, 5, generator=g),
                     torch.rand(30, generator=g))
        return data

    def learner(fresh):
        cfg = resolve("cartpole-swingup", "smoke", None, {"train": {"fresh_start": fresh}},
                      structure=structure)
        pyro.clear_param_store()
        reseed(seed_for(cfg, "init", 0))  # as a fit builds its learner
        return make_learner(cfg, family, tasks, 5, 1)

    def weights(ln):
        return [{k: v.clone() for k, v in s.state_dict().items()} for s in ln.structures]

    first, second = buffer(1), buffer(2)
    runs = {}
    for fresh in (True, False):
        ln = learner(fresh)
        ln.train(first, 0)
        ln.train(second, 1)
        runs[fresh] = weights(ln)
    alone = learner(True)
    alone.train(second, 1)
    for a, b, warm in zip(runs[True], weights(alone), runs[False]):
        for key in a:
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
        assert any(not torch.equal(a[k], warm[k]) for k in a)
