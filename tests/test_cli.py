import json

import pytest
from click.testing import CliRunner

from ghp_pyro.cli.main import main


def test_help_lists_commands():
    result = CliRunner().invoke(main, ["--help"])
    assert result.exit_code == 0
    assert "tasks" in result.output


def test_tasks_json_lists_three_families():
    result = CliRunner().invoke(main, ["tasks", "--json"])
    assert result.exit_code == 0, result.output
    families = json.loads(result.output)
    assert [f["name"] for f in families] == [
        "cartpole-swingup", "direction-ant", "crippled-leg-direction-ant"
    ]
    for f in families:
        assert set(f) >= {"name", "gym_id", "factors", "splits"}
        assert set(f["splits"]) == {"train", "weak", "holdout", "wide"}
        assert all({"name", "values", "affects"} <= set(x) for x in f["factors"])


def test_unknown_env_is_one_line_exit_2():
    result = CliRunner().invoke(main, ["tasks", "--env", "hopper"])
    assert result.exit_code == 2
    assert "unknown env 'hopper'" in result.output
    assert "Traceback" not in result.output


@pytest.mark.parametrize(("args", "message"), [
    (["bench", "svi", "--hidden", "0"], "expected sizes >= 1"),
    (["bench", "svi", "--hidden", "wide"], "expected sizes >= 1"),
    (["bench", "planner", "--ensemble", "0"], "0 is not in the range x>=1"),
])
def test_bad_bench_sizes_are_one_line_exit_2(args, message):
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2 and message in result.output, result.output
