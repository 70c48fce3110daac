"""The turn posture (whleaper/control/turn.py, experimental): its geometry from the model, when it
forms and how fast, and 2 m/s with 2 rad/s held in the in-process loop where the legs-together
robot falls."""

import math

import numpy as np
import pytest

from whleaper.control.envelope import DriveEnvelope
from whleaper.control.ik import PoseCommand
from whleaper.control.turn import TurnGeometry, TurnPosture
from whleaper.modes.controller import ControllerSettings
from whleaper.sim.inprocess import InProcessLoop


@pytest.fixture(scope="module")
def posture(robot):
    return TurnPosture(robot, DriveEnvelope.for_robot(robot).sideways_max_m_s2())


def test_the_formed_posture_nearly_triples_the_tip_over_threshold_and_holds_4_m_s2(robot, posture):
    together = TurnGeometry.of_pose(robot, PoseCommand())
    formed = posture.geometry
    assert formed.track_m == pytest.approx(together.track_m + 0.24, abs=2e-3)  # the split, at the contacts
    assert 0.30 < formed.com_height_m < 0.37 < together.com_height_m  # crouched to 0.36 m
    assert formed.tip_m_s2() > 2.5 * together.tip_m_s2()
    assert posture.a_max == pytest.approx(0.6 * formed.tip_m_s2())
    assert posture.a_max >= 4.0  # 2 m/s with 2 rad/s fits


def test_a_turn_within_the_legs_together_bound_leaves_pose_gains_and_yaw_alone(posture):
    posture.reset()
    pose = PoseCommand()
    for _ in range(100):
        yaw, out, limited = posture.step(1e-3, 2.0, 0.3, pose, 2.0)  # 0.6 m/s² < 0.76
    assert (yaw, out, limited, posture.level, posture.gain_scale) == (0.3, pose, False, 0.0, 1.0)
    assert out is pose  # the same object: the IK's targets are not remade


def test_past_the_bound_the_wheels_roll_apart_toed_out_and_the_yaw_waits_for_the_posture(posture):
    posture.reset()
    s, pose, dt = posture.settings, PoseCommand(), 1e-3
    v, asked = 0.5, 4.0  # 2 m/s² asked at 0.5 m/s: the toe bounds how fast the legs spread
    for _ in range(200):
        yaw, out, limited = posture.step(dt, v, asked, pose, v)
    rate = v * math.tan(s.toe_max_rad) / (0.5 * s.split_m)  # λ per second the toe allows
    assert rate < 1.0 / s.form_s
    assert posture.level == pytest.approx(0.2 * rate, rel=1e-6)
    assert out.wheel_toe_rad == pytest.approx(s.toe_max_rad)  # toed out, at its bound
    assert out.leg_split_m == pytest.approx(s.split_m * posture.level)
    assert limited and yaw == pytest.approx(posture.a0 / v)  # the legs-together bound until formed
    for _ in range(int(1.2 / (rate * dt))):
        yaw, out, limited = posture.step(dt, v, asked, pose, v)
    assert posture.level == 1.0 and out.wheel_toe_rad == 0.0 and posture.gain_scale == s.stiffness
    assert out.base_height_m == pytest.approx(s.height_m) and out.leg_split_m == pytest.approx(s.split_m)
    rising = [posture.step(dt, v, asked, pose, v)[0] for _ in range(100)]
    assert np.diff(rising).max() <= s.yaw_accel_rad_s2 * dt + 1e-12  # then the yaw rate rises at its rate
    assert rising[-1] > posture.a0 / v
    held = posture.step(0.0, 0.0, asked, pose, 0.0)[1]  # stopped: the posture holds where it is
    assert posture.level == 1.0 and held.leg_split_m == pytest.approx(s.split_m)


def _turn(robot, settings: ControllerSettings, seconds: float = 5.0) -> dict:
    loop = InProcessLoop(robot, settings=settings)
    loop.balance()
    loop.run(1.0, speed_m_s=2.0)
    yaw, roll, track = [], 0.0, []
    for _ in range(int(seconds * 100)):
        loop.run(0.01, speed_m_s=2.0, yaw_rate_rad_s=2.0)
        if loop.ctl.fallen:
            break
        t = loop.world.truth()
        yaw.append(t["base_angular_velocity_rad_s"][2])
        roll = max(roll, abs(math.degrees(t["base_rpy_rad"][0])))
        c = np.array(t["wheel_contacts_m"])
        track.append(float(np.linalg.norm(c[0, :2] - c[1, :2])))
    return {"fell": loop.ctl.fallen, "yaw_end": float(np.mean(yaw[-100:])) if yaw else 0.0, "roll_deg": roll,
            "track_m": track[-1] if track else 0.0}


def test_2_m_s_with_2_rad_s_is_held_on_the_turn_posture_and_tips_the_legs_together_robot(robot):
    """The teleop's own limits (no drive envelope) tip the robot over its outer wheel; the turn
    posture spreads and stiffens the legs, then turns at the 2 rad/s asked with the base level."""
    held = _turn(robot, ControllerSettings(turn_posture=True))
    assert not held["fell"]
    assert held["yaw_end"] == pytest.approx(2.0, abs=0.1)
    assert held["track_m"] > 0.42 and held["roll_deg"] < 5.0
    tipped = _turn(robot, ControllerSettings(drive_envelope=False), seconds=3.0)
    assert tipped["fell"]
