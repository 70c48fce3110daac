"""The code's shape holds: the layers' import contracts (``lint-imports``, configured in
pyproject.toml: the library layered, no I/O in model, control, modes and walking, clients and
services independent, drivers without emulators) and the linter (``ruff``)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from whleaper.resources import REPO_ROOT

pytestmark = pytest.mark.unit


def _tool(name: str) -> str:
    path = shutil.which(name, path=str(Path(sys.executable).parent)) or shutil.which(name)
    assert path, f"{name} is not installed (it is in the test extra: pip install -e '.[test]')"
    return path


def test_every_import_contract_is_kept():
    run = subprocess.run([_tool("lint-imports"), "--no-cache"], cwd=REPO_ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "0 broken" in run.stdout


def test_a_forbidden_import_breaks_a_contract(tmp_path):
    """The contracts are live: the same configuration over a copy of the package in which the
    control layer imports zenoh and the model imports the client API reports both broken."""
    for name in ("whleaper", "services", "clients", "training"):
        shutil.copytree(REPO_ROOT / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    shutil.copy(REPO_ROOT / "pyproject.toml", tmp_path)
    with open(tmp_path / "whleaper" / "control" / "lqr.py", "a") as f:
        f.write("\nimport zenoh  # noqa\n")
    with open(tmp_path / "whleaper" / "model" / "joints.py", "a") as f:
        f.write("\nfrom whleaper.net import client  # noqa\n")
    run = subprocess.run([_tool("lint-imports"), "--no-cache"], cwd=tmp_path, capture_output=True, text=True,
                         env={"PYTHONPATH": str(tmp_path)})
    assert run.returncode != 0
    assert "Model, control, modes and walking code does no I/O BROKEN" in run.stdout
    assert "each layer imports only those below it BROKEN" in run.stdout
    assert "whleaper.model.joints -> whleaper.net.client" in run.stdout


def test_the_code_passes_the_linter():
    run = subprocess.run([_tool("ruff"), "check", "--no-cache", "."], cwd=REPO_ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
