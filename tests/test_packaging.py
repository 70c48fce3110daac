"""The package installed from a wheel (not editable, away from the checkout) finds its own files:
the robot's description and hardware files, the walking policies, the scenarios, the zenoh
configurations and the compiled tick's source, all through :mod:`whleaper.resources`."""

import subprocess
import sys
import zipfile

import pytest

from whleaper.resources import REPO_ROOT

pytestmark = pytest.mark.process

CHECK = """
import json, os, sys
import whleaper
from whleaper import resources as r
from whleaper.control import native
from whleaper.model import load_whleaper
from whleaper.net.transport import DEFAULT_CONFIG
from whleaper.walking import load_walk_policies
from whleaper.analysis.timeline import load_timeline
robot = load_whleaper()
print(json.dumps({
    "package": whleaper.__file__, "repo_root": str(r.REPO_ROOT),
    "mass_kg": robot.total_mass_kg, "policies": sorted(load_walk_policies(None)),
    "course_entries": len(load_timeline(r.SCENARIOS_DIR / "course.toml").entries),
    "zenoh_config": os.path.isfile(DEFAULT_CONFIG), "tick_source": native.SOURCE.is_file() and all(h.is_file() for h in native.HEADERS),
    "hardware": os.path.isfile(r.ROBOTS_DIR / "hardware.toml"),
}))
"""


def test_a_wheel_installed_away_from_the_checkout_finds_every_file_it_needs(tmp_path):
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheels),
                    str(REPO_ROOT)], check=True, capture_output=True, text=True, timeout=600)
    (wheel,) = wheels.glob("whleaper-*.whl")
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    run = subprocess.run([sys.executable, "-c", CHECK], cwd=tmp_path, env={"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin"},
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    import json
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got["package"].startswith(str(site)), got  # the wheel's copy, not the checkout's
    assert got["repo_root"] == "None", got  # no checkout around it
    assert got["mass_kg"] == pytest.approx(12.8, abs=1e-6)
    assert {"10dof", "8dof", "6dof", "10dof/sideways"} <= set(got["policies"]), got
    assert got["course_entries"] > 3 and got["zenoh_config"] and got["tick_source"] and got["hardware"], got
