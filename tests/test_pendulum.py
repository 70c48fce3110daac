"""Equivalent pendulum (paper eq. 1) against independent computations."""

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from conftest import leg_pose

from whleaper.control.pendulum import contact_point, equivalent_pendulum
from whleaper.errors import InvalidInputError, NonFiniteInputError, ShapeMismatchError
from whleaper.model.robot import RobotConfig, RobotModel


def _without_wheels(robot):
    model = pin.Model(robot.model)
    for leg in robot.legs.values():
        for j in range(model.njoints):  # the wheel and anything that hangs from it
            if leg.wheel_joint_id in model.supports[j]:
                model.inertias[j] = pin.Inertia.Zero()
    return model


def _pendulum_inertia_by_parallel_axis(robot, q, com, axis):
    """Σ over the non-wheel links of R I Rᵀ + m (|d|² I − d dᵀ), about the axis through com."""
    model, data = robot.model, robot.model.createData()
    pin.forwardKinematics(model, data, q)
    wheel_bodies = {j for leg in robot.legs.values() for j in range(model.njoints) if leg.wheel_joint_id in model.supports[j]}
    total = np.zeros((3, 3))
    for j in range(1, model.njoints):
        if j in wheel_bodies:
            continue
        inertia, placement = model.inertias[j], data.oMi[j]
        d = placement.act(inertia.lever) - com
        rot = placement.rotation
        total += rot @ inertia.inertia @ rot.T + inertia.mass * (d @ d * np.eye(3) - np.outer(d, d))
    return axis @ total @ axis


def test_mass_com_and_inertia_agree_with_independent_computations_at_200_random_poses(robot, rng):
    no_wheels = _without_wheels(robot)
    data = no_wheels.createData()
    m_expected = pin.computeTotalMass(no_wheels)
    assert m_expected == pytest.approx(11.2)
    for _ in range(200):
        qj = robot.random_positions(rng)
        ep = equivalent_pendulum(robot, qj)
        q = robot.configuration(qj)
        com = pin.centerOfMass(no_wheels, data, q)
        assert ep.m_p == pytest.approx(m_expected, abs=1e-9)
        np.testing.assert_allclose(ep.com, com, atol=1e-9)
        i_p = _pendulum_inertia_by_parallel_axis(robot, q, com, ep.axle_axis)
        assert ep.I_p == pytest.approx(i_p, abs=1e-9)


def test_nominal_pendulum_length_matches_a_hand_calculation(robot):
    # Nominal pose: hip pitch -30 deg, knee 60 deg, wheel under the hip, 0.25 m links.
    s30, c30 = math.sin(math.radians(30)), math.cos(math.radians(30))
    axle_z = -2 * 0.25 * c30
    # Per leg: hip roll+yaw (1.0 kg) and knee motor (0.7 kg) at the hip; thigh beam 0.5 kg at its
    # middle; calf 0.4 kg at its middle. Base 6 kg at +0.05 m.
    thigh_mid = (0.125 * s30, -0.125 * c30)
    calf_mid = (0.25 * s30 - 0.125 * s30, -0.25 * c30 - 0.125 * c30)
    mx = 2 * (0.5 * thigh_mid[0] + 0.4 * calf_mid[0])
    mz = 6.0 * 0.05 + 2 * (0.5 * thigh_mid[1] + 0.4 * calf_mid[1])
    com_x, com_z = mx / 11.2, mz / 11.2
    l_hand = math.hypot(com_x, com_z - axle_z)
    ep = equivalent_pendulum(robot, leg_pose(robot, -30, 60))
    assert ep.l_p == pytest.approx(l_hand, abs=2e-3)
    assert ep.l_p == pytest.approx(0.427, abs=2e-3)
    assert math.degrees(ep.tilt_offset_rad) == pytest.approx(math.degrees(math.atan2(com_x, com_z - axle_z)), abs=0.05)
    assert ep.wheel_track == pytest.approx(0.24, abs=1e-12)
    assert ep.wheel_mass == pytest.approx(1.6)
    assert ep.wheel_spin_inertia == pytest.approx(2 * 0.5 * 0.8 * 0.09**2)


def test_squatting_shortens_the_pendulum(robot):
    lengths = [equivalent_pendulum(robot, leg_pose(robot, -k / 2, k)).l_p for k in (0, 30, 60, 90, 120)]
    assert all(a > b for a, b in zip(lengths, lengths[1:]))
    assert lengths[0] - lengths[-1] > 0.2  # 0.59 m -> 0.34 m hip height


def test_asymmetric_poses_move_the_axle_frame_with_the_wheels(robot):
    # Right leg shorter and split, left hip yawed: the axle is the line between the wheel centres.
    qj = leg_pose(robot, -30, 60, hip_roll_deg=-10, hip_yaw_deg=4, right=(-5, 0, -50, 100))
    ep = equivalent_pendulum(robot, qj)
    c_l, c_r = ep.wheel_centers
    np.testing.assert_allclose(ep.axle_axis, (c_l - c_r) / np.linalg.norm(c_l - c_r), atol=1e-12)
    np.testing.assert_allclose(ep.axle_midpoint, 0.5 * (c_l + c_r), atol=1e-12)
    frame = np.vstack([ep.forward_axis, ep.axle_axis, ep.normal_axis])
    np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(frame) == pytest.approx(1.0)
    r = ep.com - ep.axle_midpoint
    assert ep.l_p == pytest.approx(math.hypot(r @ ep.forward_axis, r @ ep.normal_axis), abs=1e-12)
    # Each contact point is one wheel radius from its centre, in the wheel plane.
    for c, a, p in zip(ep.wheel_centers, ep.wheel_axles, ep.contact_points):
        assert np.linalg.norm(p - c) == pytest.approx(0.09, abs=1e-12)
        assert (p - c) @ a == pytest.approx(0.0, abs=1e-12)


def test_tilt_is_base_pitch_plus_offset_and_length_does_not_depend_on_it(robot):
    qj = leg_pose(robot, -40, 70)
    ep0 = equivalent_pendulum(robot, qj)
    for pitch in (-0.3, -0.05, 0.2):
        up_in_base = pin.rpy.rpyToMatrix(0.0, pitch, 0.0).T @ np.array([0.0, 0.0, 1.0])
        ep = equivalent_pendulum(robot, qj, ground_normal=up_in_base)
        assert ep.tilt_offset_rad == pytest.approx(ep0.tilt_offset_rad + pitch, abs=1e-12)
        assert ep.l_p == pytest.approx(ep0.l_p, abs=1e-12)
        assert ep.I_p == pytest.approx(ep0.I_p, abs=1e-12)


def test_contact_point_of_a_cambered_wheel_is_below_the_centre_on_the_rim():
    # Wheel cambered 20 deg about x: the contact moves sideways by R sin(20°)... in the wheel plane.
    camber = math.radians(20)
    axle = np.array([0.0, math.cos(camber), math.sin(camber)])
    p = contact_point(np.zeros(3), axle, np.array([0.0, 0.0, 1.0]), 0.09)
    assert np.linalg.norm(p) == pytest.approx(0.09)
    assert p @ axle == pytest.approx(0.0, abs=1e-15)
    assert p[2] == pytest.approx(-0.09 * math.cos(camber))


def test_the_same_function_runs_on_upkie_given_only_its_wheel_joint_names():
    import upkie_description
    upkie = RobotModel(RobotConfig(Path(upkie_description.URDF_PATH), ("left_wheel", "right_wheel")))
    total = upkie.total_mass_kg
    straight = equivalent_pendulum(upkie, np.zeros(upkie.num_joints))
    assert straight.m_p == pytest.approx(total - straight.wheel_mass)
    # Upkie's axles are 0.397 m apart in its URDF's nominal pose, its wheels 5 cm in radius.
    assert straight.wheel_track == pytest.approx(0.3968, abs=1e-3)
    assert straight.wheel_radius == pytest.approx(0.05)
    bent = upkie.joint_vector({"left_hip": -0.6, "right_hip": 0.6, "left_knee": 1.2, "right_knee": -1.2})
    crouched = equivalent_pendulum(upkie, bent)
    assert 0.1 < crouched.l_p < straight.l_p < 0.5
    no_wheels = _without_wheels(upkie)
    com = pin.centerOfMass(no_wheels, no_wheels.createData(), upkie.configuration(bent))
    np.testing.assert_allclose(crouched.com, com, atol=1e-9)


def test_the_same_function_runs_on_tiago_from_example_robot_data():
    from importlib.metadata import files  # the package ships URDFs only, no Python module
    urdf = next(Path(f.locate()) for f in files("example-robot-data") if str(f).endswith("tiago_no_hand.urdf"))
    tiago = RobotModel(RobotConfig(urdf, ("wheel_left_joint", "wheel_right_joint")))
    ep = equivalent_pendulum(tiago, np.zeros(tiago.num_joints))
    assert ep.m_p == pytest.approx(tiago.total_mass_kg - ep.wheel_mass)
    assert ep.wheel_radius == pytest.approx(0.0985)
    assert 0.1 < ep.l_p < 1.0


@pytest.mark.parametrize("bad, error", [(np.full(10, np.nan), NonFiniteInputError), (np.zeros(8), ShapeMismatchError)])
def test_bad_poses_raise_typed_errors(robot, bad, error):
    with pytest.raises(error):
        equivalent_pendulum(robot, bad)


def test_bad_ground_normal_raises(robot):
    with pytest.raises(NonFiniteInputError):
        equivalent_pendulum(robot, leg_pose(robot, -30, 60), ground_normal=np.array([0.0, np.inf, 1.0]))
    with pytest.raises(InvalidInputError, match="parallel"):
        equivalent_pendulum(robot, leg_pose(robot, -30, 60), ground_normal=np.array([0.0, 1.0, 0.0]))


def test_a_returned_pendulum_is_not_changed_by_later_calls(robot):
    """Pinocchio returns views into its data: nothing kept in a result may alias them."""
    first = equivalent_pendulum(robot, leg_pose(robot, -30, 60))
    kept = [np.copy(first.wheel_centers[0]), np.copy(first.wheel_axles[0]), np.copy(first.com)]
    equivalent_pendulum(robot, leg_pose(robot, -60, 120, hip_roll_deg=-20, hip_yaw_deg=5))
    np.testing.assert_array_equal(first.wheel_centers[0], kept[0])
    np.testing.assert_array_equal(first.wheel_axles[0], kept[1])
    np.testing.assert_array_equal(first.com, kept[2])
