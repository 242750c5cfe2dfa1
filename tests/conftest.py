import os
import shutil
import tempfile
from pathlib import Path

import pyro
import pytest
import torch
from click.testing import CliRunner

import ghp_pyro  # noqa: F401  (registers the envs)

# The machine-wide oracle cache of the tests is their own, never the user's.
os.environ["GHP_PYRO_CACHE"] = tempfile.mkdtemp(prefix="ghp-pyro-test-cache-")
# Torch's threads per test: two in one process, one per worker where pytest-xdist runs two
# (threads competing for the same cores slow every step many times over).
TEST_THREADS = 1 if os.environ.get("PYTEST_XDIST_WORKER") else 2


@pytest.fixture(autouse=True, scope="session")
def commands_take_test_threads():
    """A command run in the tests' process without ``--threads`` (in a test or a shared
    fixture) takes ``TEST_THREADS`` instead of measuring the idle cores for 0.3 s, a count that
    would depend on what the other worker is doing (``tests/test_machine.py`` tests the
    measurement itself)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("ghp_pyro.machine.free_cores", lambda window_s=0.3: TEST_THREADS)
        yield


@pytest.fixture(autouse=True)
def fresh_pyro(tmp_path_factory, monkeypatch):
    """Every test starts with an empty global param store, fixed seeds and an empty oracle
    cache."""
    monkeypatch.setenv("GHP_PYRO_CACHE", str(tmp_path_factory.mktemp("cache")))
    pyro.clear_param_store()
    pyro.set_rng_seed(0)
    torch.set_num_threads(TEST_THREADS)
    yield
    pyro.clear_param_store()


@pytest.fixture(scope="session")
def _smoke_fit(tmp_path_factory) -> Path:
    """``ghp-pyro fit --preset smoke`` (the structured model on cartpole, seed 0), once."""
    from ghp_pyro.cli.main import main

    torch.set_num_threads(TEST_THREADS)  # as every test runs
    run = tmp_path_factory.mktemp("shared") / "run"
    result = CliRunner().invoke(main, ["fit", "--preset", "smoke", "--run-dir", str(run),
                                       "--quiet"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return run


@pytest.fixture
def smoke_run(_smoke_fit, tmp_path) -> Path:
    """A copy of the session's smoke fit in this test's own directory, ``tmp_path / "run"``,
    to use, break or extend; the same files a fresh ``fit --preset smoke`` writes."""
    run = tmp_path / "run"
    shutil.copytree(_smoke_fit, run)
    return run
