"""Shared fixtures: the robot model is loaded once per test session; small helpers."""

import math
import time

import numpy as np
import pytest

from services.inprocess import InProcessLoop
from whleaper.model import load_whleaper


@pytest.fixture(scope="session")
def robot():
    return load_whleaper()


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)


def leg_pose(robot, hip_pitch_deg, knee_deg, hip_roll_deg=0.0, hip_yaw_deg=0.0, right=None):
    """Joint vector with the same leg angles on both legs (or ``right`` = (roll, yaw, pitch, knee))."""
    values = {}
    right = right or (hip_roll_deg, hip_yaw_deg, hip_pitch_deg, knee_deg)
    for side, angles in (("left", (hip_roll_deg, hip_yaw_deg, hip_pitch_deg, knee_deg)), ("right", right)):
        for kind, deg in zip(("hip_roll", "hip_yaw", "hip_pitch", "knee"), angles):
            values[f"{side}_{kind}"] = math.radians(deg)
    return robot.joint_vector(values)


def wait_until(predicate, timeout_s: float = 10.0, poll_s: float = 0.01):
    """``predicate()``'s first truthy value, polled until ``timeout_s``; AssertionError after."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        out = predicate()
        if out:
            return out
        time.sleep(poll_s)
    raise AssertionError(f"condition not reached within {timeout_s} s")


Loop = InProcessLoop  # the simulator's world and the controller in one process
