"""Gravity feed-forward: a planar hand calculation and whole-body static balance."""

import math

import numpy as np
import pinocchio as pin
import pytest
from conftest import leg_pose

from whleaper.control.feedforward import GravityFeedforward, balanced_attitude
from whleaper.control.pendulum import equivalent_pendulum
from whleaper.errors import NonFiniteInputError

G = 9.81


@pytest.fixture(scope="module")
def ff(robot):
    return GravityFeedforward(robot)


@pytest.mark.parametrize("hip_pitch_deg, knee_deg", [(-30, 60), (-60, 120), (-20, 70)])
def test_knee_and_hip_pitch_torques_match_a_planar_hand_calculation(robot, ff, hip_pitch_deg, knee_deg):
    qj = leg_pose(robot, hip_pitch_deg, knee_deg)
    ep = equivalent_pendulum(robot, qj)
    beta = -ep.tilt_offset_rad  # balanced: the base pitched so the pendulum is upright
    hp, kn = math.radians(hip_pitch_deg), math.radians(knee_deg)

    def along(angle, length):  # a link hanging down, rotated by `angle` about +y: (x, z)
        return -length * math.sin(angle), -length * math.cos(angle)

    knee = along(beta + hp, 0.25)
    thigh_beam = along(beta + hp, 0.125)
    calf_mid = tuple(a + b for a, b in zip(knee, along(beta + hp + kn, 0.125)))
    wheel = tuple(a + b for a, b in zip(knee, along(beta + hp + kn, 0.25)))
    n = 12.8 * G / 2  # each wheel carries half the weight, at the point below its centre
    # Moment balance about each axis of what hangs below it (vertical forces only):
    # τ = x_contact N − g Σ m_i x_i, with x measured from the joint.
    tau_knee = (wheel[0] - knee[0]) * n - G * (0.4 * (calf_mid[0] - knee[0]) + 0.8 * (wheel[0] - knee[0]))
    tau_hip = wheel[0] * n - G * (0.5 * thigh_beam[0] + 0.4 * calf_mid[0] + 0.8 * wheel[0])
    tau, forces = ff.torques(qj)
    for side in ("left", "right"):
        assert tau[robot.joint_index(f"{side}_knee")] == pytest.approx(tau_knee, abs=1e-6)
        assert tau[robot.joint_index(f"{side}_hip_pitch")] == pytest.approx(tau_hip, abs=1e-6)
        assert tau[robot.joint_index(f"{side}_hip_roll")] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(np.linalg.norm(forces, axis=1), [n, n], rtol=1e-9)


def test_asymmetric_pose_contact_forces_balance_the_whole_robot(robot, ff):
    qj = leg_pose(robot, -30, 60, hip_roll_deg=-15, right=(0, 3, -45, 90))
    ep = equivalent_pendulum(robot, qj)
    tau, forces = ff.torques(qj, ep)
    weight = robot.total_mass_kg * G
    rot = balanced_attitude(ep)
    world_forces = forces @ rot.T
    np.testing.assert_allclose(world_forces.sum(axis=0), [0.0, 0.0, weight], atol=1e-9)
    # Moments about the whole robot's CoM vanish (the CoM is above the support line).
    q = robot.configuration(qj, pin.Quaternion(rot).coeffs())
    com = pin.centerOfMass(robot.model, robot.model.createData(), q)
    from whleaper.control.pendulum import contact_point
    moment = np.zeros(3)
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    for side, f in zip(("left", "right"), world_forces):
        leg = robot.legs[side]
        c = data.oMf[leg.wheel_center_frame_id].translation
        p = contact_point(c, robot.axle(data, side), np.array([0.0, 0.0, 1.0]), robot.wheel_radius_m)
        moment += np.cross(p - com, f)
    # Roll and yaw moments vanish. The pitch moment is what the wheels carry because a yawed and
    # cambered wheel touches the ground slightly off the point below its centre, while the
    # balanced attitude (like the LQR) puts the pendulum above the wheel centres: it must amount
    # to under 2 mm of CoM offset from the contact line.
    assert moment[0] == pytest.approx(0.0, abs=1e-8) and moment[2] == pytest.approx(0.0, abs=1e-8)
    assert abs(moment[1]) / weight < 2e-3
    assert world_forces[0, 2] != pytest.approx(world_forces[1, 2], rel=1e-3)  # split, unequal load


def test_feedforward_needs_no_more_than_the_motors_give_anywhere_in_the_squat_range(robot, ff):
    for knee in np.linspace(0, 120, 13):
        tau, _ = ff.torques(leg_pose(robot, -knee / 2, knee))
        assert np.all(np.abs(tau) <= robot.effort_nm)
    assert ff.torques(leg_pose(robot, 0, 0))[0] == pytest.approx(np.zeros(10), abs=1e-9)  # straight legs


def test_bad_pose_raises(ff):
    with pytest.raises(NonFiniteInputError):
        ff.torques(np.full(10, np.nan))
