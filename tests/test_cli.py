import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from ghp_pyro.cli.main import main


def test_help_lists_commands():
    result = CliRunner().invoke(main, ["--help"])
    assert result.exit_code == 0
    for command in ("fit", "adapt", "evaluate", "plot", "config", "tasks", "bench", "pearl",
                    "sweep", "toy"):
        assert f"  {command} " in result.output, command
    for group in ([], ["bench"]):  # each command's summary whole, never cut with "..."
        listing = CliRunner().invoke(main, [*group, "--help"]).output.split("Commands:")[1]
        assert "..." not in listing, listing


def test_set_overrides_one_setting_and_a_bad_key_is_one_line(tmp_path):
    run = tmp_path / "run"
    r = CliRunner().invoke(main, ["fit", "--preset", "smoke", "--set", "loop.rounds=1",
                                  "--set", "model.dynamics_hidden=[8, 8]", "--run-dir",
                                  str(run), "--quiet"])
    assert r.exit_code == 0, r.output
    import yaml

    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["loop"]["rounds"] == 1 and saved["model"]["dynamics_hidden"] == [8, 8]
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert {json.loads(x)["phase"] for x in lines} == {"random", "train"}
    assert len(lines) == 2 * 10  # one random pass and one round of the 10 training tasks
    for sets, words in ((["loop.bogus=1"], "unknown key(s) bogus in config.loop"),
                        (["rounds"], "expected KEY=VALUE"),
                        (["env=direction-ant"], "its own option, --env"),
                        (["train.stop_on=auc"], "stop_on must be one of nll, mse, got 'auc'")):
        bad = tmp_path / "bad"
        r = CliRunner().invoke(main, ["fit", "--preset", "smoke", "--run-dir", str(bad),
                                      *[x for s in sets for x in ("--set", s)]])
        assert r.exit_code == 2 and words in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1 and not bad.exists()
    r = CliRunner().invoke(main, ["fit", "--resume", "--run-dir", str(run), "--set",
                                  "loop.rounds=2"])
    assert r.exit_code == 2 and "drop --set" in r.output, r.output


def test_tasks_json_lists_three_families():
    result = CliRunner().invoke(main, ["tasks", "--json"])
    assert result.exit_code == 0, result.output
    families = json.loads(result.output)
    assert [f["name"] for f in families] == [
        "cartpole-swingup", "direction-ant", "crippled-leg-direction-ant"
    ]
    for f in families:
        assert set(f) >= {"name", "gym_id", "factors", "splits"}
        assert set(f["splits"]) == {"train", "weak", "holdout", "wide", "validation"}
        assert all({"name", "values", "affects"} <= set(x) for x in f["factors"])


def test_unknown_env_is_one_line_exit_2():
    result = CliRunner().invoke(main, ["tasks", "--env", "hopper"])
    assert result.exit_code == 2
    assert "unknown env 'hopper'" in result.output
    assert len(result.output.strip().splitlines()) == 1, result.output


@pytest.mark.parametrize(("args", "message"), [
    (["bench", "svi", "--hidden", "0"], "expected sizes >= 1"),
    (["bench", "svi", "--hidden", "wide"], "expected sizes >= 1"),
    (["bench", "planner", "--ensemble", "0"], "0 is not in the range x>=1"),
    (["bench", "fit", "--seed", "-1"], "-1 is not in the range x>=0"),
    (["bench", "fit", "--set", "train.stepz=5"], "unknown key(s) stepz in config.train"),
    # checked before mbrl-lib is imported (it is not installed here): its 20 particles
    (["bench", "mbrl", "--mbrl-ensemble-size", "3"],
     "invalid --mbrl-ensemble-size 3: mbrl-lib splits its 20 particles evenly over the 3 "
     "members that plan; valid: 1, 2, 4 or any size from 5 up (its 5 elites plan)"),
])
def test_bad_bench_sizes_are_one_line_exit_2(args, message):
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2 and message in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1, result.output


def test_bench_fit_times_a_round_under_the_settings_given():
    result = CliRunner().invoke(main, [
        "bench", "fit", "--preset", "smoke", "--structure", "specialist", "--set",
        "train.specialist_steps=3", "--set", "loop.episode_steps=6", "--threads", "1",
        "--json"])
    assert result.exit_code == 0, result.output
    r = json.loads(result.output.strip().splitlines()[-1])
    assert r["settings"] == {"train": {"specialist_steps": 3}, "loop": {"episode_steps": 6}}
    assert r["train_steps"] == 3 * r["tasks"]  # each task's model its own 3 steps
    assert r["episode_steps"] == 6 and 0 < r["env_steps"] <= 6 * r["tasks"]


@pytest.mark.parametrize(("args", "message", "command"), [
    (["fit", "--preset", "laptop"], "'laptop' is not one of 'smoke', 'cpu', 'paper'", "fit"),
    (["fit", "--no-such-flag"], "No such option '--no-such-flag'", "fit"),
    (["fitt"], "No such command 'fitt'. Did you mean 'fit'?", ""),
    (["bench", "planner", "--device", "tpu"], "invalid device 'tpu'; valid: cpu, cuda, cuda:N",
     "bench planner"),
    (["bench", "fit", "--structure", "flat"], "'flat' is not one of 'joint', 'structured'",
     "bench fit"),
    (["pearl", "--tasks", "weak"], "'weak' is not one of 'train', 'wide'", "pearl"),
    (["sweep", "--threads-per-run", "0"], "0 is not in the range x>=1", "sweep"),
])
def test_click_usage_errors_are_one_line_naming_the_command(args, message, command):
    result = CliRunner().invoke(main, args, prog_name="ghp-pyro")
    assert result.exit_code == 2 and message in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1, result.output
    assert f"(see '{' '.join(['ghp-pyro', command]).strip()} --help')" in result.output


def test_no_subcommand_still_prints_the_help():
    result = CliRunner().invoke(main, ["bench"])
    assert "Commands:" in result.output and "planner" in result.output


def test_ctrl_c_in_a_command_that_keeps_no_state_is_one_line_and_130(monkeypatch):
    import ghp_pyro.benchmarks.storage

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ghp_pyro.benchmarks.storage, "bench_storage", interrupted)
    result = CliRunner().invoke(main, ["bench", "storage"])
    assert result.exit_code == 130, result.output
    assert result.output.strip() == "interrupted; run the command again"


def test_bench_on_a_cuda_device_the_machine_lacks_is_one_line(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    result = CliRunner().invoke(main, ["bench", "planner", "--device", "cuda:7"])
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1, result.output
    message = "'--device': cuda:7: this machine has 1 CUDA device(s); valid: cuda, cuda:0"
    assert message in result.output, result.output



@pytest.mark.parametrize("saved", [False, True])
@pytest.mark.parametrize(("command", "module", "function", "unit"), [
    ("fit", "ghp_pyro.loop", "fit", "round"),
    ("pearl", "ghp_pyro.cli.pearl", "fit_pearl", "iteration"),
])
def test_ctrl_c_in_a_run_says_how_to_go_on_with_or_without_a_checkpoint(
        tmp_path, monkeypatch, command, module, function, unit, saved):
    def interrupted(cfg, family, run_dir, **kwargs):  # Ctrl-C before or after the first checkpoint
        Path(run_dir).mkdir(parents=True)
        if saved:
            (Path(run_dir) / "checkpoint.pt").write_bytes(b"")
        raise KeyboardInterrupt

    monkeypatch.setattr(f"{module}.{function}", interrupted)
    run = tmp_path / "run"
    result = CliRunner().invoke(main, [command, "--preset", "smoke", "--run-dir", str(run)])
    assert result.exit_code == 130
    expected = (f"the last completed {unit} is saved. Continue with: ghp-pyro {command} "
                f"--resume --run-dir {run}" if saved else
                f"interrupted before the first {unit} was saved; `ghp-pyro {command} --run-dir "
                f"{run}` starts it over")
    assert expected in result.output, result.output
