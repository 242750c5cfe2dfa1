"""Online re-adaptation: scheduled changes of a test task, and what the adapter does about them."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from ghp_pyro.cli.main import main
from ghp_pyro.config import ConfigError
from ghp_pyro.envs.families import get_family
from ghp_pyro.switching import (
    Schedule,
    parse_switch,
    recovery_steps,
    suspects,
)

CARTPOLE = get_family("cartpole-swingup")


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def read_jsonl(path):
    return [json.loads(x) for x in Path(path).read_text().splitlines()]


def test_a_switch_is_parsed_against_the_family():
    s = parse_switch("2@50:goal_x=1.0,pole_length=0.9", CARTPOLE, 100)
    assert (s.episode, s.step, dict(s.changes)) == (1, 50, {"goal_x": 1.0, "pole_length": 0.9})
    task = CARTPOLE.split("holdout")[0]
    after = s.task_after(CARTPOLE, task)
    assert after.as_dict() == {**task.as_dict(), "goal_x": 1.0, "pole_length": 0.9}
    assert parse_switch("50:goal_x=-1", CARTPOLE, 100).episode is None
    # each schedule its own output directory: switches, handling and a non-default threshold
    names = {Schedule((s,), mode, threshold).name() for mode in ("continue", "factor")
             for threshold in (5.0, 3.0)}
    assert len(names) == 4
    assert Schedule((s,), "factor", 3.0).name().endswith("_factor_threshold-3")
    # the default detector (cusum) is not named, nor its threshold (nats) where the default;
    # nll names itself
    assert Schedule((s,), "factor", detector="cusum").name().endswith("_factor")
    assert Schedule((s,), "factor", 9.0, detector="cusum").name().endswith(
        "_factor_threshold-9")
    assert Schedule((s,), "factor", detector="nll").name().endswith("_factor_nll")
    assert Schedule((s,), "factor", 9.0, detector="nll").name().endswith(
        "_factor_nll_threshold-9")
    for text, message in (("100:goal_x=1.0", "step 100 is not inside an episode of 100"),
                          ("50:goal=1.0", "unknown factor 'goal'"),
                          ("50:goal_x=0.3", "goal_x has no value '0.3'"),
                          ("fifty", "expected [EPISODE@]STEP:factor=value")):
        with pytest.raises(ConfigError, match=message.replace("[", r"\[")):
            parse_switch(text, CARTPOLE, 100)


def test_suspects_are_the_factors_feeding_exactly_the_degraded_nets():
    assert suspects(CARTPOLE, {"reward"}) == ["goal_x"]
    assert suspects(CARTPOLE, {"dynamics"}) == ["action_scale"]
    assert suspects(CARTPOLE, {"dynamics", "reward"}) == ["pole_length"]


def test_recovery_counts_the_steps_back_to_the_pre_switch_level():
    rewards = [1.0] * 50 + [0.0] * 7 + [1.0] * 43
    assert recovery_steps(rewards, 50, level=1.0) == 7
    assert recovery_steps(rewards, 50) == 6  # 90% of the level: one lost step of ten allowed
    assert recovery_steps([1.0] * 50 + [0.0] * 50, 50) is None
    assert recovery_steps([1.0] * 100, 50) == 0


def test_a_switch_changes_exactly_the_named_factors_at_the_named_step(smoke_run, monkeypatch):
    """The env's task, as the env itself sees it at each step of the episode."""
    env_class = type(CARTPOLE.make_env().unwrapped)
    seen = []
    step, reset = env_class.step, env_class.reset

    def recording_step(self, action):
        seen.append((self._episode_step, self.goal_x, self.pole_length, self.action_scale))
        self._episode_step += 1
        return step(self, action)

    def recording_reset(self, *args, **kwargs):
        self._episode_step = 0
        return reset(self, *args, **kwargs)

    task = CARTPOLE.split("holdout")[0]
    # (first without a switch, so that the oracle's episodes are cached: only the test's run)
    assert invoke("adapt", "--run-dir", smoke_run, "--task", str(task), "--quiet").exit_code == 0
    monkeypatch.setattr(env_class, "step", recording_step)
    monkeypatch.setattr(env_class, "reset", recording_reset)
    r = invoke("adapt", "--run-dir", smoke_run, "--task", str(task), "--switch", "6:goal_x=-1.0",
               "--quiet")
    assert r.exit_code == 0, r.output
    before = [s[1:] for s in seen if s[0] < 6]
    after = [s[1:] for s in seen if s[0] >= 6]
    assert set(before) == {(task["goal_x"], task["pole_length"], task["action_scale"])}
    assert set(after) == {(-1.0, task["pole_length"], task["action_scale"])}


def test_without_a_switch_change_handling_leaves_the_adaptation_as_it_was(smoke_run):
    """The detector reads the posterior and draws nothing: adapting with change handling that
    never fires gives the plain adaptation's episodes exactly."""
    assert invoke("adapt", "--run-dir", smoke_run, "--episodes", 2, "--quiet").exit_code == 0
    r = invoke("adapt", "--run-dir", smoke_run, "--episodes", 2, "--on-change", "reset",
               "--change-threshold", 1e9, "--quiet")
    assert r.exit_code == 0, r.output
    plain = read_jsonl(smoke_run / "adapt" / "holdout" / "metrics.jsonl")
    handled = read_jsonl(smoke_run / "adapt" / "holdout_reset_threshold-1e+09"
                         / "metrics.jsonl")
    keys = set(plain[0]) - {"wall_s"}
    assert [{k: m[k] for k in keys} for m in plain] == [{k: m[k] for k in keys}
                                                        for m in handled]
    assert all(m["detections"] == [] for m in handled)
    before = sorted(p.name for p in (smoke_run / "adapt").iterdir())
    r = invoke("adapt", "--run-dir", smoke_run, "--change-threshold", 3, "--quiet")
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "--change-threshold sets when a change is detected; it needs a --switch" in r.output
    assert sorted(p.name for p in (smoke_run / "adapt").iterdir()) == before


def test_factor_reset_puts_the_suspected_factors_latents_back_at_the_prior(smoke_run):
    from ghp_pyro.adaptation import FittedRun, TestTimeLearner
    from ghp_pyro.switching import ChangeHandling

    run = FittedRun.load(smoke_run)
    tasks = CARTPOLE.split("holdout")[:2]
    learner = TestTimeLearner(run, tasks)
    structure = learner.model.adapter.structure
    with torch.no_grad():  # as if adapted
        for p in structure.test_guide.parameters():
            p.add_(1.0)
    adapted = structure.posterior(test=True)  # (copies)
    handling = ChangeHandling(learner.model, learner.contexts,
                              Schedule(on_change="factor"), every=5)
    assert handling._reset(1, suspects(CARTPOLE, {"reward"})) == ["z_goal_x"]
    now = structure.posterior(test=True)
    assert torch.equal(now["z_goal_x"][0][1], torch.zeros(4))  # task 1's goal: at the prior
    assert torch.allclose(now["z_goal_x"][1][1], torch.ones(4))
    assert torch.equal(now["z_goal_x"][0][0], adapted["z_goal_x"][0][0])  # task 0 untouched
    for site in ("z_pole_length", "z_action_scale"):  # the other factors untouched
        assert torch.equal(now[site][0], adapted[site][0])


def test_factor_handling_needs_a_latent_per_factor(tmp_path):
    run = tmp_path / "joint"
    assert invoke("fit", "--preset", "smoke", "--structure", "joint", "--run-dir", run,
                  "--quiet").exit_code == 0
    r = invoke("adapt", "--run-dir", run, "--on-change", "factor", "--quiet")
    assert r.exit_code == 2 and "use --on-change reset" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1
    assert invoke("adapt", "--run-dir", run, "--on-change", "reset", "--switch",
                  "6:goal_x=1.0", "--quiet").exit_code == 0


def test_a_leg_switch_on_the_ant_runs_end_to_end(tmp_path):
    run = tmp_path / "ant"
    assert invoke("fit", "--env", "crippled-leg-direction-ant", "--preset", "smoke",
                  "--run-dir", run, "--quiet").exit_code == 0
    r = invoke("adapt", "--run-dir", run, "--switch", "6:leg=2", "--on-change", "factor",
               "--quiet")
    assert r.exit_code == 0, r.output
    (out,) = [p for p in (run / "adapt").iterdir() if "switch" in p.name]
    lines = read_jsonl(out / "metrics.jsonl")
    for m in lines:  # a task whose leg 2 is already crippled meets no change
        if "leg=2" in m["task"]:
            assert m["switch"] is None and "switched_to" not in m
        else:
            assert m["switch"] == "6:leg=2" and "leg=2" in m["switched_to"]
    assert any(m["switch"] for m in lines)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["schedule"]["switches"] == ["6:leg=2"]
    assert (out / "posterior_trace.png").exists()


def test_the_oracle_on_a_switched_schedule_is_told_at_the_switch(tmp_path):
    """Until the switch it is the task's own oracle (same noise, same rewards); from then on it
    plans on the switched task; it is cached with the switch in its key, and a switch that
    changes nothing of a task is that task's plain oracle."""
    import dataclasses

    from ghp_pyro.config import resolve
    from ghp_pyro.oracle import _plan_oracle, oracle_episodes, shared_cache_dir

    cfg = resolve("cartpole-swingup", "smoke")
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, episode_steps=24))
    tasks = CARTPOLE.split("holdout")[:2]
    env = CARTPOLE.make_env(tasks[0])
    switch = parse_switch("12:goal_x=-1.0", CARTPOLE, 24)
    plain = _plan_oracle(cfg, CARTPOLE, env, tasks, "test")
    switched = _plan_oracle(cfg, CARTPOLE, env, tasks, "test", switch)
    for p, s in zip(plain, switched):
        assert p.reward[:12] == s.reward[:12]
        assert np.array_equal(np.stack(p.obs[:13]), np.stack(s.obs[:13]))
        assert p.reward[12:] != s.reward[12:]  # another goal scores the same states otherwise
    cache = tmp_path / "oracle.json"
    (first, _) = oracle_episodes(cfg, CARTPOLE, env, tasks, "test", cache, switch=switch)
    assert first["return"] == pytest.approx(switched[0].ret)
    assert first["return_before_switch"] == pytest.approx(sum(switched[0].reward[:12]))
    assert first["return_after_switch"] == pytest.approx(sum(switched[0].reward[12:]))
    assert len(list(shared_cache_dir().glob("*.json"))) == 2
    other = parse_switch("12:goal_x=1.0", CARTPOLE, 24)
    oracle_episodes(cfg, CARTPOLE, env, tasks[:1], "test", cache, switch=other)
    assert len(list(shared_cache_dir().glob("*.json"))) == 3  # another switch, another entry
    own_goal = parse_switch(f"12:goal_x={tasks[0]['goal_x']}", CARTPOLE, 24)
    (same,) = oracle_episodes(cfg, CARTPOLE, env, tasks[:1], "test", cache, switch=own_goal)
    assert same == {"return": pytest.approx(plain[0].ret)}
    # the run's own cache keeps what it used, switched entries with their parts
    assert sorted(len(v) if isinstance(v, dict) else 1
                  for v in json.loads(cache.read_text()).values()) == [1, 3, 3, 3]


def test_a_switched_episode_is_scored_against_the_switched_oracle(smoke_run):
    r = invoke("adapt", "--run-dir", smoke_run, "--episodes", 2, "--switch", "2@6:goal_x=-1.0",
               "--quiet")
    assert r.exit_code == 0, r.output
    lines = read_jsonl(smoke_run / "adapt" / "holdout_switch-2@6-goal_x--1.0_continue"
                       / "metrics.jsonl")
    assert {m["episode"] for m in lines} == {0, 1}
    assert all("oracle_return_after_switch" not in m for m in lines if m["episode"] == 0)
    for m in (m for m in lines if m["episode"] == 1):
        assert m["switch"] == "2@6:goal_x=-1.0"
        assert "oracle_return_after_switch" in m and "oracle_fraction_after_switch" in m


def test_the_readme_python_schedule_runs(smoke_run):
    """The README's snippet, with the smoke run's short episodes."""
    text = Path(__file__).parents[1].joinpath("README.md").read_text()
    snippet = text.split("from ghp_pyro.switching import schedule_for")[0].rsplit("```python", 1)[1]
    snippet += "from ghp_pyro.switching import schedule_for" + text.split(
        "from ghp_pyro.switching import schedule_for")[1].split("```")[0]
    snippet = snippet.replace('"runs/latest"', repr(str(smoke_run))).replace("2@50", "2@6")
    scope = {}
    exec(snippet, scope)
    assert scope["summary"]["schedule"]["switches"] == ["2@6:goal_x=-1.0"]
    out = smoke_run / "adapt" / "holdout_switch-2@6-goal_x--1.0_factor"
    assert (out / "summary.json").exists() and (out / "posterior_trace.png").exists()


def test_a_bad_switch_in_a_fits_config_is_one_line_before_the_fit(tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text("adapt:\n  switches: ['6:goal_x=7.5']\n")
    r = invoke("fit", "--preset", "smoke", "--config", config, "--run-dir", tmp_path / "run",
               "--quiet")
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1, r.output
    assert "adapt.switches: --switch '6:goal_x=7.5': goal_x has no value '7.5'" in r.output
    assert not (tmp_path / "run").exists()


def test_the_cusum_detector_runs_end_to_end_and_names_its_factor(smoke_run):
    r = invoke("adapt", "--run-dir", smoke_run, "--episodes", 2, "--switch", "6:goal_x=1.0",
               "--on-change", "factor", "--detector", "cusum", "--change-threshold", "0.01",
               "--quiet")
    assert r.exit_code == 0, r.output
    out = smoke_run / "adapt" / "holdout_switch-6-goal_x-1.0_factor_threshold-0.01"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["schedule"]["detector"] == "cusum"
    lines = read_jsonl(out / "metrics.jsonl")
    factors = {f.name for f in CARTPOLE.factors}
    from ghp_pyro.switching import DEFAULT_FROM_EPISODE

    for m in lines:
        # every look from the detector's first episode on scored, a CUSUM per factor, never
        # below 0; none before
        armed = m["episode"] + 1 >= DEFAULT_FROM_EPISODE
        assert bool(m["change_scores"]) == armed
        assert all(set(s) == {"step", *factors} for s in m["change_scores"])
        assert all(s[f] >= 0 for s in m["change_scores"] for f in factors)
        for d in m["detections"]:  # each alarm names the factor whose latent it reset
            assert d["factor"] in factors and d["reset"] == [f"z_{d['factor']}"]
    assert any(m["detections"] for m in lines)  # at this threshold it does raise alarms
    assert (out / "posterior_trace.png").exists()
    r = invoke("adapt", "--run-dir", smoke_run, "--detector", "cusum", "--quiet")
    assert r.exit_code == 2 and "--detector sets how a change is detected" in r.output


def test_the_cusum_takes_off_its_drift_per_transition_and_looks_from_its_episode(monkeypatch):
    """Page's recursion on scripted log Bayes factors: each look adds its factor less the drift
    times the transitions it scores, never below 0; an alarm past the threshold names the
    largest sum, dated where it last left 0, and sets the sums back; the looks of episodes
    before ``from_episode`` score nothing, and their transitions are never scored later."""
    from ghp_pyro import change_detectors
    from ghp_pyro.buffer import ReplayBuffer
    from ghp_pyro.change_detectors import BayesFactorDetector

    scripted = iter([{"goal": 25.0, "pole": 5.0}, {"goal": 30.0, "pole": -30.0},
                     {"goal": 5.0, "pole": 0.0}, {"goal": 50.0, "pole": 0.0}])
    windows = []

    def fake(structure, window, context, hypotheses, samples, generator):
        windows.append(len(window))
        return next(scripted)

    monkeypatch.setattr(change_detectors, "log_bayes_factors", fake)
    task = CARTPOLE.split("train")[0]
    data = ReplayBuffer(CARTPOLE, [task])

    def grow(n):
        data.add(task, np.zeros((n, 5)), np.zeros((n, 1)), np.zeros((n, 5)), np.zeros(n))

    detector = BayesFactorDetector(None, None, {"goal": [], "pole": []}, threshold=40.0,
                                   seed=0, drift=1.0, from_episode=1)
    grow(10)
    assert detector.look(data, episode=0) is None and detector.scores == []  # not yet armed
    grow(10)
    assert detector.look(data, episode=1) is None  # goal 25 - 10, pole 5 - 10 -> 0
    assert detector.scores[-1] == {"transitions": 20, "goal": 15.0, "pole": 0.0}
    grow(5)
    assert detector.look(data, episode=1) is None  # goal 15 + 30 - 5 = 40: not past 40
    assert detector.scores[-1]["goal"] == 40.0 and detector.scores[-1]["pole"] == 0.0
    grow(5)
    assert detector.look(data, episode=1) is None  # goal 40 + 5 - 5 = 40: still not
    grow(10)
    assert detector.look(data, episode=1) == ("goal", 10)  # 40 + 50 - 10 = 80: since 10
    assert windows == [10, 5, 5, 10]  # the first episode's 10 never scored
    assert detector.sums == {"goal": 0.0, "pole": 0.0}


def test_a_cusum_schedule_names_its_drift_and_first_episode_where_not_the_default():
    s = parse_switch("2@50:goal_x=1.0", CARTPOLE, 100)
    from ghp_pyro.switching import DEFAULT_DRIFT, DEFAULT_FROM_EPISODE

    plain = Schedule((s,), "factor", detector="cusum")
    assert "drift" not in plain.name() and "from-" not in plain.name()
    other = Schedule((s,), "factor", detector="cusum", drift=DEFAULT_DRIFT + 0.5,
                     from_episode=DEFAULT_FROM_EPISODE + 1)
    assert other.name().endswith(f"_drift-{DEFAULT_DRIFT + 0.5:g}_from-"
                                 f"{DEFAULT_FROM_EPISODE + 1}")
    with pytest.raises(ConfigError, match="cusum_drift must be >= 0"):
        Schedule((s,), "factor", detector="cusum", drift=-1.0)
    with pytest.raises(ConfigError, match="cusum_from_episode must be an episode from 1"):
        Schedule((s,), "factor", detector="cusum", from_episode=0)


def test_adapt_takes_the_cusum_drift_and_first_episode_from_the_command_line(smoke_run):
    r = invoke("adapt", "--run-dir", smoke_run, "--episodes", 2, "--on-change", "factor",
               "--detector", "cusum", "--cusum-drift", 3, "--cusum-from-episode", 1, "--quiet")
    assert r.exit_code == 0, r.output
    out = smoke_run / "adapt" / "holdout_factor_drift-3_from-1"
    schedule = json.loads((out / "summary.json").read_text())["schedule"]
    assert (schedule["drift"], schedule["from_episode"]) == (3.0, 1)
    assert all(m["change_scores"] for m in read_jsonl(out / "metrics.jsonl"))  # from the first
    r = invoke("adapt", "--run-dir", smoke_run, "--cusum-drift", 3, "--quiet")
    assert r.exit_code == 2 and "--cusum-drift sets when a change is detected" in r.output
