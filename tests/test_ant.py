"""Tests for the multi-task MuJoCo Ant environments (real MuJoCo, small budgets)."""

from __future__ import annotations

import json
import math
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from ghp_pyro.envs.ant import (
    DIRECTIONS,
    LEG_ACTUATORS,
    LEG_NAMES,
    CrippledLegDirectionAntEnv,
    DirectionAntEnv,
    ant_termination,
)

DIRECTION_ID = "ghp_pyro/DirectionAnt-v0"
CRIPPLED_ID = "ghp_pyro/CrippledLegDirectionAnt-v0"


def _actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 8)).astype(np.float32)


# --------------------------------------------------------------------------- constants / XML


def test_directions_order_and_angles() -> None:
    assert list(DIRECTIONS) == ["E", "NE", "N", "NW", "W", "SW", "S", "SE"]
    for i, angle in enumerate(DIRECTIONS.values()):
        assert angle == pytest.approx(i * math.pi / 4)
    assert DIRECTIONS["N"] == pytest.approx(math.pi / 2)


def test_legs_tied_to_xml() -> None:
    env = CrippledLegDirectionAntEnv()
    model = env.model
    assert len(LEG_NAMES) == len(LEG_ACTUATORS) == 4
    assert sorted(i for pair in LEG_ACTUATORS for i in pair) == list(range(model.nu))
    for leg, (name, (hip, ankle)) in enumerate(zip(LEG_NAMES, LEG_ACTUATORS, strict=True)):
        k = leg + 1
        # ant.xml's motors are unnamed: the leg is identified through the driven joints.
        joint_names = []
        for act in (hip, ankle):
            assert model.actuator_trntype[act] == mujoco.mjtTrn.mjTRN_JOINT
            jid = int(model.actuator_trnid[act, 0])
            joint_names.append(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, jid))
        assert joint_names == [f"hip_{k}", f"ankle_{k}"]
        # The hip joint sits on body aux_k, a child of the leg's named body.
        hip_body = int(model.jnt_bodyid[model.actuator_trnid[hip, 0]])
        assert mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, hip_body) == f"aux_{k}"
        leg_body = int(model.body_parentid[hip_body])
        assert mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, leg_body) == name
        # The ankle joint's body hangs below the same hip body.
        ankle_body = int(model.jnt_bodyid[model.actuator_trnid[ankle, 0]])
        assert int(model.body_parentid[ankle_body]) == hip_body
    env.close()


# --------------------------------------------------------------------------- env checker


@pytest.mark.parametrize("direction", ["E", "NW", 1.0])
def test_check_env_direction(direction: str | float) -> None:
    env = DirectionAntEnv(direction=direction)
    assert env.observation_space.shape == (27,)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("leg", [0, 3])
@pytest.mark.parametrize("direction", ["N", "SE"])
def test_check_env_crippled(leg: int, direction: str) -> None:
    env = CrippledLegDirectionAntEnv(direction=direction, leg=leg)
    assert env.observation_space.shape == (27,)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_gymnasium_make() -> None:
    # Importing ghp_pyro registers the ids (the family's gym_id is made by name elsewhere).
    for env_id in (DIRECTION_ID, CRIPPLED_ID):
        assert gymnasium.registry[env_id].max_episode_steps == 1000, env_id
    env = gymnasium.make(DIRECTION_ID, direction="NE")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.unwrapped.task == {"direction": "NE"}
    env.close()
    env = gymnasium.make(CRIPPLED_ID, leg=2, direction="S")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (27,)
    assert env.unwrapped.task == {"leg": 2, "direction": "S"}
    env.close()


def test_pickle_keeps_task() -> None:
    env = CrippledLegDirectionAntEnv(direction="W", leg=1)
    clone = pickle.loads(pickle.dumps(env))
    assert clone.task == {"leg": 1, "direction": "W"}
    env.close()
    clone.close()


# --------------------------------------------------------------------------- task switching


def test_task_switching_and_canonical_form() -> None:
    env = DirectionAntEnv()
    assert env.task == {"direction": "E"}
    _, info = env.reset(seed=0, options={"direction": "NE"})
    assert env.task == {"direction": "NE"}
    assert info["direction"] == pytest.approx(math.pi / 4)
    env.reset(seed=0, options=None)
    assert env.task == {"direction": "NE"}
    env.reset(options={"direction": 0.3})
    assert env.task == {"direction": 0.3}
    env.set_task(direction=math.pi / 2)  # a named angle is canonicalised to its name
    assert env.task == {"direction": "N"}
    _, _, _, _, info = env.step(np.zeros(8, dtype=np.float32))
    assert info["direction"] == pytest.approx(math.pi / 2)
    env.close()

    env = CrippledLegDirectionAntEnv(direction="NE", leg=1)
    assert env.task == {"leg": 1, "direction": "NE"}
    env.reset(seed=1, options={"leg": 2, "direction": "W"})
    assert env.task == {"leg": 2, "direction": "W"}
    env.reset(options={"leg": 3})
    assert env.task == {"leg": 3, "direction": "W"}
    _, _, _, _, info = env.step(np.zeros(8, dtype=np.float32))
    assert info["leg"] == 3
    env.close()


def test_invalid_direction_and_leg() -> None:
    with pytest.raises(ValueError, match="E, NE, N, NW, W, SW, S, SE"):
        DirectionAntEnv(direction="NNE")
    env = CrippledLegDirectionAntEnv(direction="S", leg=0)
    with pytest.raises(ValueError, match="E, NE, N, NW, W, SW, S, SE"):
        env.reset(options={"direction": "up"})
    for bad_leg in (4, -1, 1.5, None):
        with pytest.raises(ValueError) as excinfo:
            env.reset(options={"leg": bad_leg})
        message = str(excinfo.value)
        assert "\n" not in message
        for i, name in enumerate(LEG_NAMES):
            assert f"{i} ({name})" in message
    with pytest.raises(ValueError, match="valid factors"):
        env.set_task(speed=1.0)
    # A failed switch leaves the task untouched, even when only one factor was bad.
    with pytest.raises(ValueError, match="Unknown direction 'bogus'; valid choices are E, NE, N"):
        env.set_task(leg=1, direction="bogus")
    assert env.task == {"leg": 0, "direction": "S"}
    env.close()
    with pytest.raises(ValueError, match="0 \\(front_left_leg\\)"):
        CrippledLegDirectionAntEnv(leg=7)


# --------------------------------------------------------------------------- crippled dynamics


@pytest.mark.parametrize("leg", range(4))
def test_crippled_leg_delivers_no_force(leg: int) -> None:
    env = CrippledLegDirectionAntEnv(leg=leg)
    env.reset(seed=leg)
    crippled = set(LEG_ACTUATORS[leg])
    for action in _actions(3, seed=leg):
        action = np.where(np.abs(action) < 0.1, 0.5, action).astype(np.float32)  # nonzero
        env.step(action)
        for i in range(8):
            if i in crippled:
                assert env.data.ctrl[i] == 0.0
                assert env.data.actuator_force[i] == 0.0
            else:
                assert env.data.ctrl[i] == pytest.approx(action[i])
                assert abs(env.data.actuator_force[i]) > 0.0
    env.close()


def test_crippled_leg_changes_dynamics() -> None:
    actions = _actions(10, seed=3)
    final = []
    for leg in range(4):
        env = CrippledLegDirectionAntEnv(leg=leg)
        obs, _ = env.reset(seed=0)
        for a in actions:
            obs, *_ = env.step(a)
        final.append(obs)
        env.close()
    for i in range(4):
        for j in range(i + 1, 4):
            assert not np.allclose(final[i], final[j])


# --------------------------------------------------------------------------- reward


@pytest.mark.parametrize("direction", ["E", "NE", "N", 2.0])
def test_opposite_direction_reward_difference(direction: str | float) -> None:
    g = DIRECTIONS[direction] if isinstance(direction, str) else float(direction)
    env = DirectionAntEnv(direction=g)
    opposite = DirectionAntEnv(direction=g + math.pi)
    env.reset(seed=5)
    opposite.reset(seed=5)
    unit = np.array([math.cos(g), math.sin(g)])
    for a in _actions(50, seed=7):
        xy_before = env.data.body("torso").xpos[:2].copy()
        obs, r, term, _, info = env.step(a)
        obs_opp, r_opp, term_opp, _, _ = opposite.step(a)
        xy_after = env.data.body("torso").xpos[:2].copy()
        np.testing.assert_array_equal(obs, obs_opp)  # identical physics
        assert term == term_opp
        v = (xy_after - xy_before) / env.dt
        assert r - r_opp == pytest.approx(2.0 * float(v @ unit), abs=1e-6)
        assert info["x_velocity"] == pytest.approx(v[0], abs=1e-9)
        assert info["y_velocity"] == pytest.approx(v[1], abs=1e-9)
        if term:
            break
    env.close()
    opposite.close()


@pytest.mark.parametrize("make_env", [
    lambda: DirectionAntEnv(direction="SW"),
    lambda: CrippledLegDirectionAntEnv(direction="NW", leg=1),
])
def test_reward_decomposition(make_env) -> None:
    env = make_env()
    env.reset(seed=2)
    g = env.goal_angle
    actions = _actions(30, seed=11)
    actions[0] *= 2.0  # out of bounds: cost is charged on the action clipped to [-1, 1]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        assert not trunc
        commanded = np.clip(a.astype(np.float64), -1.0, 1.0)
        ctrl_cost = 0.5 * float(np.sum(commanded**2))
        v_goal = info["x_velocity"] * math.cos(g) + info["y_velocity"] * math.sin(g)
        assert info["goal_velocity"] == pytest.approx(v_goal, abs=1e-9)
        assert info["reward_ctrl"] == pytest.approx(-ctrl_cost, abs=1e-9)
        assert info["direction"] == pytest.approx(g)
        healthy = 0.0 if term else 1.0
        assert r == pytest.approx(info["goal_velocity"] + healthy - ctrl_cost, abs=1e-9)
        if term:
            break
    env.close()


def test_crippled_reward_matches_intact_reward_formula() -> None:
    # The same commanded action costs the same in both envs, although the crippled leg's
    # motors are silent.
    intact = DirectionAntEnv(direction="N")
    crippled = CrippledLegDirectionAntEnv(direction="N", leg=0)
    intact.reset(seed=0)
    crippled.reset(seed=0)
    a = _actions(1, seed=0)[0]
    *_, info_i = intact.step(a)
    *_, info_c = crippled.step(a)
    assert info_c["reward_ctrl"] == pytest.approx(info_i["reward_ctrl"], abs=1e-12)
    intact.close()
    crippled.close()


# --------------------------------------------------------------------------- termination


def test_ant_termination_hand_built_batch() -> None:
    obs = torch.zeros(2, 4, 27)
    obs[0, :, 0] = torch.tensor([0.1, 0.5, 1.2, float("nan")])
    obs[1, :, 0] = torch.tensor([0.2, 1.0, 0.5, 0.5])
    obs[1, 3, 20] = float("inf")
    with torch.inference_mode():
        done = ant_termination(obs)
    assert done.shape == (2, 4)
    assert done.dtype == torch.bool
    assert done.tolist() == [[True, False, True, True], [False, False, False, True]]
    assert ant_termination(obs[0, 1]).shape == ()
    with pytest.raises(ValueError):
        ant_termination(torch.zeros(3, 29))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_ant_termination_cuda() -> None:
    obs = torch.full((5, 27), 0.5, device="cuda")
    obs[0, 0] = 1.5
    with torch.inference_mode():
        done = ant_termination(obs)
    assert done.device.type == "cuda"
    assert done.cpu().tolist() == [True, False, False, False, False]


def test_ant_termination_agrees_with_env() -> None:
    env = DirectionAntEnv()
    next_obs, terminated = [], []
    # Ordinary rollout (mostly healthy) ...
    env.reset(seed=0)
    for a in _actions(20, seed=1):
        obs, _, term, _, _ = env.step(a)
        next_obs.append(obs)
        terminated.append(term)
        if term:
            break
    # ... plus states started too high / too low, so both outcomes appear.
    for z in (1.5, 1.01, 0.9, 0.5, 0.15, 0.05):
        env.reset(seed=0)
        qpos = env.data.qpos.copy()
        qpos[2] = z
        env.set_state(qpos, np.zeros_like(env.data.qvel))
        obs, _, term, _, _ = env.step(np.zeros(8, dtype=np.float32))
        next_obs.append(obs)
        terminated.append(term)
    env.close()
    assert any(terminated) and not all(terminated)
    predicted = ant_termination(torch.as_tensor(np.stack(next_obs)))
    assert predicted.tolist() == terminated


# --------------------------------------------------------------------------- walking report


def _reward_parts_script(args: list[str]) -> subprocess.CompletedProcess:
    script = Path(__file__).parents[1] / "scripts" / "reward_parts.py"
    return subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True,
                          timeout=120)


def _speed_up(metrics: Path, by: float) -> None:
    """Add ``by`` m/s along the direction to every training step of a run's metrics."""
    lines = [json.loads(line) for line in metrics.open()]
    for m in lines:
        if m["phase"] == "train":
            m["reward_parts"]["forward"] += by * m["steps"]
    metrics.write_text("".join(json.dumps(m) + "\n" for m in lines))


def test_walking_report_on_the_committed_pilot_and_a_walking_copy(tmp_path) -> None:
    """The Ant's walking verdict on real run files: the committed DirectionAnt pilot does not
    walk; the same runs with every forward part raised past the threshold do; two uneven seeds,
    fast enough on average, get no verdict of walking."""
    pilot = Path(__file__).parents[1] / "docs" / "results" / "direction_ant_pilot"
    done = _reward_parts_script([str(pilot), "--plot", "--out", str(tmp_path / "pilot.png")])
    assert done.returncode == 0, done.stderr
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ")
            for line in done.stdout.splitlines() if line.startswith("| structured")}
    metrics = [json.loads(line) for line in
               (pilot / "direction-ant_structured_seed0" / "metrics.jsonl").open()]
    rounds = [[m for m in metrics if m["phase"] == "train"][i:i + 7] for i in range(0, 56, 7)]
    speeds = [sum(m["reward_parts"]["forward"] for m in r) / sum(m["steps"] for m in r)
              for r in rounds]  # 8 rounds of the 7 training directions
    assert float(rows["structured"][3]) == pytest.approx(np.mean(speeds[-3:]), abs=1e-3)
    assert rows["structured"][6] == "no"
    assert (tmp_path / "pilot.png").stat().st_size > 10_000

    # Three seeds, as the ant-walk study runs: the pilot's runs with 0.4, 0.45 and 0.5 m/s more
    # along the direction in every training step.
    walking = tmp_path / "walking"
    for run in pilot.glob("*_seed0"):
        for seed, faster in ((0, 0.4), (1, 0.45), (2, 0.5)):
            copy = walking / run.name.replace("seed0", f"seed{seed}")
            shutil.copytree(run, copy)
            config = (copy / "config.yaml").read_text()
            (copy / "config.yaml").write_text(config.replace("\nseed: 0\n", f"\nseed: {seed}\n"))
            _speed_up(copy / "metrics.jsonl", faster)
    done = _reward_parts_script([str(walking)])
    assert done.returncode == 0, done.stderr
    walks = [line.split(" | ")[1:7:5] for line in done.stdout.splitlines()
             if line.startswith(("| structured", "| generalist"))]
    assert walks == [["3", "yes"], ["3", "yes"]]

    # Two seeds, one at the pilot's speed and one 0.6 m/s faster: fast enough on average, but
    # the interval over seeds reaches below the random episodes, so no verdict of walking.
    uneven = tmp_path / "uneven"
    for seed in (0, 1):
        shutil.copytree(walking / f"direction-ant_structured_seed{seed}",
                        uneven / f"direction-ant_structured_seed{seed}")
    for seed, faster in ((0, -0.4), (1, 0.15)):
        _speed_up(uneven / f"direction-ant_structured_seed{seed}" / "metrics.jsonl", faster)
    done = _reward_parts_script([str(uneven)])
    assert done.returncode == 0, done.stderr
    row = next(line.split(" | ") for line in done.stdout.splitlines()
               if line.startswith("| structured"))
    assert float(row[3].split()[0]) >= 0.25 and row[6] == "no", row
    assert row[7].startswith("at the line on average"), row


def test_walking_report_at_a_shorter_budget_reads_the_first_rounds_of_running_fits(
        tmp_path) -> None:
    """``--rounds N`` judges a fit's first N rounds: a run still being played (no evaluation,
    its 6th round half written) counts at 4 rounds, its speed the mean of rounds 2-4 and no
    test column; at 6 rounds it is skipped, and a folder of none such is a one-line error."""
    pilot = Path(__file__).parents[1] / "docs" / "results" / "direction_ant_pilot"
    running = tmp_path / "running" / "direction-ant_structured_seed0"
    shutil.copytree(pilot / "direction-ant_structured_seed0", running)
    (running / "evaluation.json").unlink()
    shutil.rmtree(running / "adapt")
    metrics = [json.loads(line) for line in (running / "metrics.jsonl").open()]
    kept = metrics[:7 + 5 * 7 + 3]  # random episodes, 5 rounds of 7 tasks, 3 of the 6th
    (running / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in kept))
    rounds = [kept[7 + 7 * i:7 + 7 * (i + 1)] for i in range(5)]
    speeds = [sum(m["reward_parts"]["forward"] for m in r) / sum(m["steps"] for m in r)
              for r in rounds]

    unevaluated = _reward_parts_script([str(running.parent)])
    assert unevaluated.returncode == 1 and "not evaluated yet" in unevaluated.stderr

    done = _reward_parts_script([str(running.parent), "--rounds", "4", "--plot"])
    assert done.returncode == 0, done.stderr
    assert (running.parent / "reward_parts_rounds4.png").stat().st_size > 10_000
    assert not (running.parent / "reward_parts.png").exists()
    header, row = [line.split(" | ") for line in done.stdout.splitlines()
                   if line.startswith(("| structure |", "| structured |"))][-2:]
    assert "first episode" not in " ".join(header)
    assert row[2] == "4"
    assert float(row[3]) == pytest.approx(np.mean(speeds[1:4]), abs=1e-3)
    assert "training round 4 |" in done.stdout and "training round 5 |" not in done.stdout

    short = _reward_parts_script([str(running.parent), "--rounds", "6"])
    assert short.returncode == 1
    assert "5 of the 6 rounds played" in short.stderr
    assert short.stderr.strip().splitlines()[-1].endswith("no run with 6 complete training rounds")
    bad = _reward_parts_script([str(running.parent), "--rounds", "0"])
    assert bad.returncode == 2 and "at least 1" in bad.stderr


def test_walking_report_has_a_weak_column_where_the_family_has_a_weak_split() -> None:
    """On the committed crippled-leg smoke test (weak and holdout splits), each structure's
    weak cell is the mean over seeds of its first weak episodes' speed; DirectionAnt's table
    (no weak split) has no such column, as the test above reads it."""
    sweep = Path(__file__).parents[1] / "docs" / "results" / "ant_sweep"
    done = _reward_parts_script([str(sweep)])
    assert done.returncode == 0, done.stderr
    table = [line.split(" | ") for line in done.stdout.splitlines()
             if line.startswith("| structure |") or line.startswith("| structured |")]
    header, row = table[-2], table[-1]
    assert header[5:7] == ["weak speed, first episode", "holdout speed, first episode"]
    per_seed = []
    for run in sorted(sweep.glob("crippled-leg-direction-ant_structured_seed*")):
        first: dict[str, dict] = {}
        for line in (run / "adapt" / "eval_weak" / "metrics.jsonl").open():
            m = json.loads(line)
            first.setdefault(m["task"], m)
        per_seed.append(sum(m["reward_parts"]["forward"] for m in first.values())
                        / sum(m["steps"] for m in first.values()))
    assert len(per_seed) == 5
    assert float(row[5].split()[0]) == pytest.approx(np.mean(per_seed), abs=1e-3)


def test_true_dynamics_study_steps_rows_as_the_env_does() -> None:
    """The simulator model of docs/results/ant_walk/true_dynamics.py: rows of two tasks with
    different crippled legs step to the env's next observation exactly, and its reward is
    the env's up to the torso's displacement against its position (a physics step's lag)."""
    import importlib.util

    path = Path(__file__).parents[1] / "docs/results/ant_walk/true_dynamics.py"
    spec = importlib.util.spec_from_file_location("true_dynamics", path)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    tasks = [{"leg": 0, "direction": "E"}, {"leg": 2, "direction": "SW"}]
    envs = [CrippledLegDirectionAntEnv(**t) for t in tasks]
    sim = study.SimulatorModel(envs[0], tasks, threads=1)
    obs = np.stack([env.reset(seed=3 + i)[0] for i, env in enumerate(envs)])
    for act in _actions(20, seed=4).reshape(10, 2, 8):
        o = torch.as_tensor(obs, dtype=torch.float64)[:, None]
        a = torch.as_tensor(act * 1.3, dtype=torch.float64)[:, None]  # some beyond the range
        predicted = sim.dynamics(o, a, None, torch.tensor([0, 1]))
        rewards = sim.reward(o, a, predicted, None, torch.tensor([0, 1]))
        steps = [env.step(x) for env, x in zip(envs, act * 1.3)]
        obs = np.stack([s[0] for s in steps])
        np.testing.assert_allclose(predicted[:, 0].numpy(), obs, atol=1e-9)
        np.testing.assert_allclose(rewards[:, 0].numpy(), [s[1] for s in steps], atol=0.05)


def test_net_comparison_reads_the_committed_fits(tmp_path, capsys) -> None:
    """docs/results/ant_walk/reward_net.py with ``--net dynamics``: each round's speed is the
    round's ``forward`` parts over its steps and its dynamics MSE the mean over the state's
    dimensions of the round's held-out MSE, recomputed here from the committed lines."""
    import importlib.util

    root = Path(__file__).parents[1]
    path = root / "docs/results/ant_walk/reward_net.py"
    spec = importlib.util.spec_from_file_location("net_comparison", path)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    run = root / "docs/results/ant_walk/dynamics_net/dynamics_3x256_s300"
    lines = [json.loads(t) for t in (run / "metrics.jsonl").read_text().splitlines() if t]
    rounds = max(m["round"] for m in lines if m.get("round") is not None) + 1
    assert rounds >= 8
    last = [m for m in lines if m.get("round") == rounds - 1]
    assert len(last) == 12
    speed = sum(m["reward_parts"]["forward"] for m in last) / sum(m["steps"] for m in last)
    per_dim = np.mean([m["heldout_dynamics_mse"] for m in last], axis=0)
    study.main([str(run), "--net", "dynamics", "--plot", str(tmp_path / "nets.png")])
    row = capsys.readouterr().out.splitlines()[-1]
    assert row.startswith(f"| {rounds} | ")
    cells = row.split("|")[2].split(",")
    assert float(cells[0]) == pytest.approx(speed, abs=5e-4)
    assert float(cells[2]) == pytest.approx(per_dim.mean(), abs=5e-3)
    assert (tmp_path / "nets.png").stat().st_size > 10_000
    with pytest.raises(SystemExit) as stop:
        study.main([str(tmp_path), "--net", "dynamics"])
    assert stop.value.code == 2
