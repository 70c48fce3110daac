"""Past the paper's LQR: the push recovery and the drive envelope, in the in-process loop (the
simulator's world and the controller, the state codec between them), against the paper's
controller on the same pushes; the envelope's bounds from the robot's parameters and their
telemetry flag. The scenarios through the processes are in tests/test_scenarios.py and the
ten-seed table in bench/beyond.py."""

import math

import numpy as np
import pytest

from whleaper.control.envelope import LIMITED_SIDEWAYS, LIMITED_SPEED, LIMITED_YAW_RATE, DriveEnvelope
from whleaper.modes.controller import ControllerSettings
from whleaper.sim.inprocess import InProcessLoop
from whleaper.wire.messages import TELEMETRY_LIMITED, TELEMETRY_RECOVERING, Teleop, decode_telemetry


def _push(robot, dv_m_s: float, axis: int = 0, settings=None, seconds: float = 3.0) -> dict:
    """Balance, push the base for 0.1 s with the force that gives the whole robot ``dv_m_s``;
    returns whether it fell, its peak base tilt [°], how far it ended from where it was pushed
    [m], whether the recovery flag was up, and its speed at the end."""
    loop = InProcessLoop(robot, settings=settings)
    loop.balance()
    start = np.array(loop.world.truth()["wheel_centre_m"][:2])
    force = [0.0, 0.0, 0.0]
    force[axis] = robot.total_mass_kg * dv_m_s / 0.1
    loop.world.push(force, 0.1)
    peak, recovering = 0.0, False
    for _ in range(int(seconds * 100)):
        loop.run(0.01)
        roll, pitch, _ = loop.world.truth()["base_rpy_rad"]
        peak = max(peak, abs(roll), abs(pitch))
        recovering |= bool(decode_telemetry(loop.ctl.telemetry())["flags"] & TELEMETRY_RECOVERING)
        if loop.ctl.fallen:
            break
    truth = loop.world.truth()
    return {"fell": loop.ctl.fallen, "peak_deg": math.degrees(peak), "events": loop.events,
            "distance_m": float(np.linalg.norm(np.array(truth["wheel_centre_m"][:2]) - start)),
            "recovering": recovering, "speed_m_s": abs(truth["forward_speed_m_s"])}


@pytest.mark.slow
@pytest.mark.parametrize("dv", [2.0, -2.0])
def test_a_push_of_2_m_s_either_way_is_held_by_the_recovery_and_felled_the_paper_lqr(robot, dv):
    """Δv 2 m/s of the whole robot (256 N for 0.1 s): the paper's LQR races back to its
    position reference and falls; with the recovery layer the robot rolls off the push, stops
    within 1.5 m, stands still and hands back to the nominal LQR."""
    paper = _push(robot, dv, settings=ControllerSettings(push_recovery=False, drive_envelope=False), seconds=2.0)
    assert paper["fell"]
    held = _push(robot, dv)
    assert not held["fell"] and held["peak_deg"] < 34.0, held
    assert held["recovering"] and held["distance_m"] < 1.5 and held["speed_m_s"] < 0.1, held
    assert any("push recovery engaged" in e for e in held["events"])
    assert any("push recovery calm" in e for e in held["events"])


def test_the_recovery_does_not_engage_in_ordinary_driving(robot):
    """A 1 m/s drive and stop within the teleop's ramps stays on the nominal LQR: the figures of
    today's scenarios are the paper's controller's."""
    loop = InProcessLoop(robot)
    loop.balance()
    loop.run(2.0, speed_m_s=1.0)
    loop.run(2.0, speed_m_s=0.0)
    assert not loop.ctl.fallen and loop.ctl.core.recovery.engagements == 0


def test_the_envelope_comes_from_the_robot_parameters(robot):
    """Speed: 0.6 of the wheels' top ground speed (60 rad/s × 0.09 m); yaw rate: the natural
    frequency √(g/l) of the straight-legged pendulum; sideways: 0.3 g (d/2)/h, widened by the
    legs' split."""
    env = DriveEnvelope.for_robot(robot)
    assert env.speed_max_m_s == pytest.approx(0.6 * 60.0 * 0.09)
    assert 4.0 < env.yaw_rate_max_rad_s < 5.0
    assert 0.4 < env.com_height_m < 0.5 and env.track_m == pytest.approx(0.24)
    a0 = env.sideways_max_m_s2(0.0)
    assert a0 == pytest.approx(0.3 * 9.81 * 0.12 / env.com_height_m)
    assert env.sideways_max_m_s2(0.24) == pytest.approx(2 * a0)
    assert env.limit(1.0, 0.5) == (1.0, 0.5, 0)
    speed, yaw, bits = env.limit(4.0, -6.0)
    assert speed == env.speed_max_m_s and bits == LIMITED_SPEED | LIMITED_YAW_RATE | LIMITED_SIDEWAYS
    assert abs(speed * yaw) == pytest.approx(a0) and yaw < 0
    assert env.limit(2.0, 2.0)[1] == pytest.approx(a0 / 2.0)


def test_a_turn_beyond_the_envelope_is_limited_flagged_and_told_and_the_robot_stays_up(robot):
    """Without the turn posture, 2 m/s with 2 rad/s (4 m/s² sideways, which tips the robot over
    its outer wheel): the yaw rate is held to the legs-together envelope from the turn's start, the
    telemetry flags it while the holder asks, an event tells it, and the flag clears when the
    holder asks for less. (With the posture: tests/test_turn.py.)"""
    loop = InProcessLoop(robot, settings=ControllerSettings(turn_posture=False))
    loop.balance()
    ctl, env = loop.ctl, loop.ctl.envelope
    loop.run(3.0, speed_m_s=2.0, yaw_rate_rad_s=2.0)
    assert not ctl.fallen
    assert decode_telemetry(ctl.telemetry())["flags"] & TELEMETRY_LIMITED
    assert ctl.limited & LIMITED_SIDEWAYS
    assert abs(ctl._command["yaw_rate_rad_s"]) <= env.sideways_max_m_s2() / 2.0 + 1e-9
    w = loop.world.truth()["base_angular_velocity_rad_s"][2]
    assert 0.5 * env.sideways_max_m_s2() / 2.0 < w < 2.0 * env.sideways_max_m_s2() / 2.0
    assert any("limited to the drive envelope" in e for e in loop.events)
    loop.run(1.5, speed_m_s=0.0, yaw_rate_rad_s=0.0)
    assert not ctl.fallen and ctl.limited == 0
    assert not decode_telemetry(ctl.telemetry())["flags"] & TELEMETRY_LIMITED
    assert any("within the drive envelope again" in e for e in loop.events)


def test_the_speed_asked_beyond_the_envelope_is_flagged_and_held_at_its_bound(robot):
    """The teleop's speed range is the envelope's (3.24 m/s for Whleaper), not the protocol's
    constant: asking 5 m/s drives at 3.24 and says so."""
    loop = InProcessLoop(robot)
    ctl = loop.ctl
    ctl.on_teleop(Teleop(client_id=1, seq=1, take_control=True, speed_m_s=5.0))
    for k in range(3000):
        ctl.teleop.latest_t = k * 1e-3
        ctl.teleop.update(k * 1e-3, 1e-3)
    ctl.t_s = 3.0
    values, _ = ctl._command_now()
    assert values["speed_m_s"] == pytest.approx(ctl.envelope.speed_max_m_s) and ctl.limited == LIMITED_SPEED
    assert ctl.teleop.limits.fields["speed_m_s"].upper == pytest.approx(3.24)


@pytest.mark.slow
@pytest.mark.parametrize("dv", [1.0, -1.0])
def test_a_sideways_push_of_1_m_s_is_held_by_spreading_the_legs_and_crouching(robot, dv):
    """Δv 1 m/s sideways (128 N for 0.1 s, 6.4 J against the 1.8 J that tips the robot over a
    wheel): the paper's controller falls over the wheel; the sideways recovery engages within the
    push, spreads the legs to 0.24 m and lowers the base, the robot stays up, and the pose
    returns to the teleop's (once calm, or 2 s after the push at the latest)."""
    paper = _push(robot, dv, axis=1, settings=ControllerSettings(push_recovery=False, drive_envelope=False), seconds=2.0)
    assert paper["fell"]
    held = _push(robot, dv, axis=1, seconds=4.0)
    assert not held["fell"] and held["peak_deg"] < 34.0, held
    assert any("sideways recovery engaged" in e for e in held["events"])
    assert any(e.startswith("sideways recovery") and "back to the teleop's pose" in e for e in held["events"])


def test_a_small_sideways_push_leaves_the_pose_alone(robot):
    """Δv 0.39 m/s sideways (50 N), which the robot takes without it: the reflex stays idle."""
    held = _push(robot, 0.39, axis=1, seconds=1.5)
    assert not held["fell"] and not any("sideways recovery" in e for e in held["events"]), held["events"]


@pytest.mark.slow
def test_a_005_m_curb_at_1_m_s_is_driven_over_by_crouching_at_the_edge_and_not_without(robot):
    """The wheels stop dead against a 0.05 m edge (0.56 of their radius) at 1 m/s. Without the
    crouch the body pitches over them and the robot falls at the edge; with it the wheels climb
    and the robot drives on past 1.8 m, told by a `curb` event."""
    def drive(settings=None):
        loop = InProcessLoop(robot, settings=settings)
        loop.world.set_terrain(kind="step", height_m=0.05, distance_m=1.0)
        loop.world.reset(hold=True)
        loop.balance()
        for _ in range(40):
            loop.run(0.1, speed_m_s=1.0)
            if loop.ctl.fallen or loop.world.truth()["wheel_centre_m"][0] > 1.8:
                break
        return loop
    without = drive(ControllerSettings(push_recovery=False, drive_envelope=False))
    assert without.ctl.fallen and without.world.truth()["wheel_centre_m"][0] < 1.0
    loop = drive()
    truth = loop.world.truth()
    assert not loop.ctl.fallen and truth["wheel_centre_m"][0] > 1.8 and truth["wheel_centre_m"][2] > 0.13
    assert any(e.startswith("curb: the wheels blocked") for e in loop.events)


def test_braking_and_a_standing_push_do_not_crouch(robot):
    """The curb reflex needs the wheels blocked while driving: a stop from 1 m/s at the teleop's
    ramp and a push backward at a standstill leave it idle."""
    loop = InProcessLoop(robot)
    loop.balance()
    loop.run(2.0, speed_m_s=1.0)
    loop.run(2.0, speed_m_s=0.0)
    assert loop.ctl.curb.engagements == 0
    held = _push(robot, -1.0)
    assert not any(e.startswith("curb:") for e in held["events"])
