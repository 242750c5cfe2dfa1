"""A regular (non-editable) install works from outside the repository."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_regular_install_imports_from_outside_repo(tmp_path):
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--target", str(target), str(ROOT)],
        check=True, capture_output=True, cwd=tmp_path,
    )
    assert not (target / "models").exists() and not (target / "cli").exists()
    # Every subpackage, each checked: an editable install of the same project (as in a dev
    # venv) would otherwise supply one the regular install lacks from the repository.
    modules = ["ghp_pyro", "ghp_pyro.models", "ghp_pyro.cli.main", "ghp_pyro.envs.families",
               "ghp_pyro.baselines.pearl", "ghp_pyro.planning", "ghp_pyro.toy",
               "ghp_pyro.benchmarks.fit"]
    code = f"import importlib\nfor m in {modules!r}: print(importlib.import_module(m).__file__)"
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True,
        cwd=tmp_path, env={"PYTHONPATH": str(target), "PATH": ""},
    )
    files = out.stdout.split()
    assert len(files) == len(modules), out.stdout
    for module, file in zip(modules, files):
        assert Path(file).is_relative_to(target), (module, file)
