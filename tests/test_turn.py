"""The turn posture (whleaper/control/turn.py, experimental): its geometry from the model, when it
forms and how fast, and 2 m/s with 2 rad/s held in the in-process loop where the legs-together
robot falls."""

import math

import numpy as np
import pytest

from whleaper.control.envelope import DriveEnvelope
from whleaper.control.ik import LegIK, PoseCommand
from whleaper.control.turn import TurnGeometry, TurnPosture
from whleaper.model.robot import nominal_joint_positions
from whleaper.modes.controller import ControllerSettings
from whleaper.sim.inprocess import InProcessLoop
from whleaper.wire.messages import TELEMETRY_LIMITED, decode_telemetry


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


def _legs(robot, pose: PoseCommand) -> np.ndarray:
    """Both legs' angles (base to wheel) that realise ``pose``."""
    q = nominal_joint_positions(robot)
    legs = np.concatenate([q[leg.pose_idx] for leg in robot.legs.values()])
    solved = LegIK(robot, posture=legs).solve_pose(pose, q0=legs)
    return np.concatenate([solved[side].q for side in robot.legs])


def test_the_spread_is_measured_from_the_legs_angles(robot, posture):
    assert posture.spread_m(_legs(robot, PoseCommand())) == pytest.approx(0.0, abs=1e-3)
    assert posture.spread_m(_legs(robot, PoseCommand(base_height_m=0.36, leg_split_m=0.24))) == pytest.approx(0.24, abs=2e-3)


def test_a_turn_within_the_legs_together_bound_leaves_pose_gains_and_yaw_alone(robot, posture):
    posture.reset()
    pose, together = PoseCommand(), _legs(robot, PoseCommand())
    yaw, out, limited = posture.step(1e-3, 2.0, 0.3, pose, 2.0, together)  # 0.6 m/s² < 0.76
    assert (yaw, limited, posture.level, posture.gain_scale) == (0.3, False, 0.0, 1.0)
    assert out is pose  # the same object: the IK's targets are not remade


def test_past_the_bound_the_wheels_roll_apart_toed_out_and_the_yaw_waits_for_the_posture(robot, posture):
    posture.reset()
    s, pose, dt, v, asked = posture.settings, PoseCommand(), 1e-3, 2.0, 2.0  # 4 m/s² asked
    yaw, out, limited = posture.step(dt, v, asked, pose, v, _legs(robot, PoseCommand()))
    assert limited and yaw == pytest.approx(posture.a0 / v)  # the legs-together bound until formed
    assert posture.level == 0.0
    assert out.wheel_toe_rad == pytest.approx(s.toe_max_rad)  # toed out, at its bound
    assert out.leg_split_m == pytest.approx(s.lead_m)  # the legs asked just past where they are
    assert out.base_height_m == pytest.approx(pose.base_height_m)  # the crouch follows the spread
    formed = _legs(robot, PoseCommand(base_height_m=s.height_m, leg_split_m=s.split_m))
    rising = [posture.step(dt, v, asked, pose, v, formed) for _ in range(300)]
    out = rising[-1][1]
    assert posture.level == 1.0 and posture.gain_scale == s.stiffness and out.wheel_toe_rad == 0.0
    assert out.base_height_m == pytest.approx(s.height_m) and out.leg_split_m == pytest.approx(s.split_m)
    yaws = [r[0] for r in rising]
    assert np.diff(yaws).max() <= s.yaw_accel_rad_s2 * dt + 1e-12  # the yaw rate rises at its rate
    assert yaws[-1] == pytest.approx(posture.a0 / v + 0.3 * s.yaw_accel_rad_s2, abs=2e-3)
    half = _legs(robot, PoseCommand(base_height_m=0.44, leg_split_m=0.12))
    yaw, out, limited = posture.step(dt, 0.0, 0.0, pose, 0.0, half)  # stopped, the turn over
    assert posture.level == pytest.approx(0.5, abs=0.02) and out.wheel_toe_rad == 0.0  # it holds …
    assert out.leg_split_m == pytest.approx(posture.spread_m(half) - s.lead_m)  # … not pushing
    yaw, out, limited = posture.step(dt, 1.0, 0.0, pose, 1.0, half)  # rolling again: toed in
    assert out.wheel_toe_rad == pytest.approx(-s.toe_max_rad)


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


def test_with_hip_yaw_locked_the_turn_stays_within_the_legs_together_bound(robot):
    """8 DOF cannot roll its wheels apart: a hard turn is limited to the upright robot's bound, as
    without the posture, and the robot stays up."""
    loop = InProcessLoop(robot, settings=ControllerSettings())
    loop.run(0.01)
    loop.world.lock(["hip_yaw"])
    loop.ctl.lock(["hip_yaw"])
    loop.balance()
    loop.run(1.0, speed_m_s=2.0)
    loop.run(2.0, speed_m_s=2.0, yaw_rate_rad_s=2.0)
    assert not loop.ctl.fallen and loop.ctl.turn.level == 0.0
    bound = loop.ctl.envelope.sideways_max_m_s2() / 2.0
    assert loop.world.truth()["base_angular_velocity_rad_s"][2] == pytest.approx(bound, abs=0.1)
    assert loop.ctl.limited


def test_a_turn_past_the_formed_postures_bound_is_held_at_it_and_flagged(robot):
    """2 m/s asking 3 rad/s (6 m/s²): once formed the turn rises to the posture's 4.2 m/s² bound,
    no further, and the telemetry says the command is limited."""
    loop = InProcessLoop(robot, settings=ControllerSettings())
    loop.balance()
    loop.run(1.0, speed_m_s=2.0)
    loop.run(5.0, speed_m_s=2.0, yaw_rate_rad_s=3.0)
    ctl = loop.ctl
    assert not ctl.fallen and ctl.turn.level == 1.0
    assert abs(ctl._command["yaw_rate_rad_s"]) <= ctl.turn.a_max / 2.0 + 1e-9
    assert loop.world.truth()["base_angular_velocity_rad_s"][2] == pytest.approx(ctl.turn.a_max / 2.0, abs=0.15)
    assert ctl.limited and decode_telemetry(ctl.telemetry())["flags"] & TELEMETRY_LIMITED
