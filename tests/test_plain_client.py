"""docs/protocol.md is enough for a client in another language: tests/plain_client.py, written from
the document alone with zenoh and the standard library (none of the project's modules), takes
control, brings the robot from its support to balancing, drives it forward about a metre and a
half, and gets the documented replies and errors."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from whleaper.net.processes import Stack

pytestmark = pytest.mark.process

CLIENT = Path(__file__).with_name("plain_client.py")


def test_a_client_written_from_the_protocol_document_alone_drives_the_robot():
    with Stack(timing="lockstep") as stack:
        run = subprocess.run([sys.executable, "-I", str(CLIENT), stack.connect, stack.robot_id], capture_output=True,
                             text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got["project_modules"] == [], got  # zenoh and the standard library only
    assert got["start_mode"] == "DAMP" and got["stand"] is True and got["slide"] is True, got
    # 3 s asked 0.5 m/s (ramped in at 2 m/s², out over the last 1.5 s): about 1.5 m, balancing.
    assert 1.0 < got["driven_m"] < 2.2 and got["end_mode"] == "SLIDE", got
    assert got["max_speed_seen"] > 0.35, got
    assert got["holder"] == 7001, got  # the client that took control holds it
    assert {"m_p", "I_p", "l_p", "tilt_offset_rad"} <= set(got["pendulum_keys"]) and 0.1 < got["l_p"] < 0.6, got
    assert got["mode_3"].endswith("InvalidInputError"), got  # a number is not a mode name
    assert got["telemetry_messages"] > 300, got
