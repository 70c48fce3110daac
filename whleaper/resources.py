"""Where the stack's files are: the robot's description and hardware files, the walking policies,
the scenarios, the zenoh configurations. Every module finds them through this one place, with
:mod:`importlib.resources`, so an installed package (editable or not) finds its own files.

They are package data: ``whleaper/robots/`` (parameters, URDF, motors, hardware), ``whleaper/policies/``
(``walk_*.npz``), ``scenarios/`` (``NAME.toml``), ``whleaper/net/config/`` (``*.json5``).
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def _directory(package: str, *parts: str) -> Path:
    """A data folder of an installed package, as a file-system path (the packages are installed
    as folders, editable or not: setuptools' wheels are not zip-safe here)."""
    return Path(str(files(package).joinpath(*parts)))


#: The robot's parameter, URDF, motor and hardware files.
ROBOTS_DIR = _directory("whleaper", "robots")
#: The exported walking policies the controller loads (``walk_*.npz``).
POLICIES_DIR = _directory("whleaper", "policies")
#: The scenarios a user runs by name (``NAME.toml``).
SCENARIOS_DIR = _directory("scenarios")
#: The zenoh configurations (``local.json5``, ``network.json5``).
ZENOH_CONFIG_DIR = _directory("whleaper", "net", "config")
#: The checkout the package runs from, where there is one (an editable install): the repository's
#: documents and benches are there. None for an installed package.
REPO_ROOT: Path | None = Path(__file__).resolve().parent.parent
if not (REPO_ROOT / "pyproject.toml").is_file():
    REPO_ROOT = None
#: The wire protocol's document, whose tables are generated from :mod:`whleaper.wire`'s
#: definitions (``python -m whleaper.wire``; in the checkout only).
PROTOCOL_DOC = (REPO_ROOT / "docs" / "protocol.md") if REPO_ROOT else None
