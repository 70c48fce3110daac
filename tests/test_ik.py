"""Leg IK as a ProxSuite QP: accuracy on reachable targets, limits and flags on unreachable ones,
and the teleop pose helpers."""

import math

import numpy as np
import pinocchio as pin
import pytest

from whleaper.control.ik import LegIK, LegTargets, PoseCommand, leg_targets_for_pose, wheel_angles
from whleaper.errors import InvalidInputError, NonFiniteInputError, ShapeMismatchError, UnknownJointError

NOMINAL = [0.0, 0.0, -math.pi / 6, math.pi / 3] * 2
MM, DEG = 1e-3, math.radians(1.0)


@pytest.fixture
def ik(robot):
    return LegIK(robot, posture=NOMINAL)


def _targets_from_pose(ik, q_legs, with_angles=True):
    return {side: LegTargets(p, *(wheel_angles(a) if with_angles else (None, None)))
            for side, (p, a) in ik.forward(q_legs).items()}


def test_1000_random_reachable_targets_converge_below_1mm_and_0_2_degrees(ik, rng):
    worst_pos = worst_ang = 0.0
    for _ in range(1000):
        q_true = rng.uniform(ik.lower, ik.upper)
        result = ik.solve(_targets_from_pose(ik, q_true), q0=ik.posture)  # cold start every time
        for r in result.values():
            assert r.reachable
            worst_pos = max(worst_pos, r.position_error_m)
            worst_ang = max(worst_ang, r.heading_error_rad, r.camber_error_rad)
    assert worst_pos < 1 * MM
    assert worst_ang < 0.2 * DEG


def _unreachable_targets(ik, rng, kind):
    hips = {"left": np.array([0.0, 0.12, 0.0]), "right": np.array([0.0, -0.12, 0.0])}
    q = rng.uniform(ik.lower, ik.upper)
    fw = ik.forward(q)
    if kind == "too_far":  # along a straight leg's direction, beyond its 0.5 m reach
        q[[3, 7]] = 0.0
        fw = ik.forward(q)
        d = rng.uniform(0.55, 0.9)
        return {s: LegTargets(hips[s] + d / 0.5 * (p - hips[s])) for s, (p, a) in fw.items()}, d - 0.5
    if kind == "too_close":  # inside the 0.25 m the 120 deg knee allows
        return {s: LegTargets(hips[s] + rng.uniform(0.0, 0.2) * (p - hips[s]) / np.linalg.norm(p - hips[s]))
                for s, (p, a) in fw.items()}, None
    if kind == "heading":  # reachable position, heading beyond hip yaw's +-5 deg
        return {s: LegTargets(p, wheel_angles(a)[0] + rng.choice([-1, 1]) * math.radians(rng.uniform(12, 30)), None)
                for s, (p, a) in fw.items()}, None
    # camber beyond what hip roll gives at that position
    return {s: LegTargets(p, None, rng.choice([-1, 1]) * math.radians(rng.uniform(30, 60))) for s, (p, a) in fw.items()}, None


@pytest.mark.parametrize("kind", ["too_far", "too_close", "heading", "camber"])
def test_unreachable_targets_are_flagged_and_never_exceed_a_joint_limit(ik, rng, kind):
    for _ in range(250):  # 4 kinds x 250 = 1000 unreachable targets per leg
        targets, expected_error = _unreachable_targets(ik, rng, kind)
        result = ik.solve(targets, q0=ik.posture)
        for side, r in result.items():
            assert not r.reachable
            sl = ik.slices[side]
            assert np.all(r.q >= ik.lower[sl]) and np.all(r.q <= ik.upper[sl])
            if expected_error is not None:  # the closest feasible pose: the leg stretched at the target
                assert r.position_error_m == pytest.approx(expected_error, abs=1 * MM)


def test_warm_start_tracks_a_moving_target_in_few_iterations(ik, rng):
    q = np.array(NOMINAL)
    ik.solve(_targets_from_pose(ik, q), q0=ik.posture)
    iterations = []
    for _ in range(50):
        q = np.clip(q + rng.normal(0.0, 0.002, q.size), ik.lower, ik.upper)  # 1 kHz-sized motion
        result = ik.solve(_targets_from_pose(ik, q))
        iterations.append(result["left"].iterations)
        assert result["left"].position_error_m < 1e-5
    assert np.median(iterations) <= 4


def test_pose_command_is_realised_with_both_wheels_on_the_ground(robot, ik):
    cmd = PoseCommand(base_height_m=0.45, base_roll_rad=0.05, leg_split_m=0.10, wheel_heading_rad=0.03,
                      base_twist_rad=0.05)
    result = ik.solve(leg_targets_for_pose(robot, cmd), q0=ik.posture)
    assert all(r.reachable for r in result.values())
    q = np.concatenate([result[s].q for s in ("left", "right")])
    base_rot = pin.rpy.rpyToMatrix(0.0, 0.0, cmd.base_twist_rad) @ pin.rpy.rpyToMatrix(cmd.base_roll_rad, 0.0, 0.0)
    base_pos = np.array([0.0, 0.0, cmd.base_height_m])
    centres = {s: base_rot @ p + base_pos for s, (p, a) in ik.forward(q).items()}
    for side, (_, a) in ik.forward(q).items():
        assert centres[side][2] == pytest.approx(robot.wheel_radius_m, abs=1 * MM)  # on the ground
        assert centres[side][0] == pytest.approx(0.0, abs=1 * MM)
        heading, _ = wheel_angles(base_rot @ a)
        assert heading == pytest.approx(cmd.wheel_heading_rad, abs=0.2 * DEG)
    track = centres["left"][1] - centres["right"][1]
    assert track == pytest.approx(0.24 + cmd.leg_split_m, abs=1 * MM)


def test_squat_range_of_design_section_1_is_reachable(robot, ik):
    for height in (0.34 + 0.005, 0.52, 0.59 - 0.005):
        result = ik.solve(leg_targets_for_pose(robot, PoseCommand(base_height_m=height)), q0=ik.posture)
        assert all(r.reachable for r in result.values()), height
    too_high = ik.solve(leg_targets_for_pose(robot, PoseCommand(base_height_m=0.65)), q0=ik.posture)
    assert not any(r.reachable for r in too_high.values())


def test_bad_targets_raise_typed_errors(robot, ik):
    good = leg_targets_for_pose(robot, PoseCommand())
    with pytest.raises(NonFiniteInputError):
        ik.solve({**good, "left": LegTargets(np.array([0.0, np.nan, -0.4]))})
    with pytest.raises(ShapeMismatchError):
        ik.solve({**good, "left": LegTargets(np.zeros(2))})
    with pytest.raises(InvalidInputError, match="right"):
        ik.solve({"left": good["left"]})
    with pytest.raises(NonFiniteInputError):
        leg_targets_for_pose(robot, PoseCommand(base_height_m=math.inf))
    with pytest.raises(UnknownJointError):
        LegIK(robot, sides=("middle",))


def test_solve_pose_puts_the_contact_points_of_cambered_wheels_where_commanded(robot, ik):
    """Splitting the legs cambers the wheels: the contact, not the centre, must land on the mark."""
    from whleaper.control.pendulum import contact_point
    cmd = PoseCommand(base_height_m=0.48, base_roll_rad=0.03, leg_split_m=0.30, wheel_heading_rad=0.02)
    result = ik.solve_pose(cmd, q0=ik.posture)
    assert all(r.reachable for r in result.values())
    q = np.concatenate([result[s].q for s in ("left", "right")])
    base_rot = pin.rpy.rpyToMatrix(cmd.base_roll_rad, 0.0, 0.0)
    base_pos = np.array([0.0, 0.0, cmd.base_height_m])
    contacts, cambers = {}, {}
    for side, (p, a) in ik.forward(q).items():
        centre, axle = base_rot @ p + base_pos, base_rot @ a
        contacts[side] = contact_point(centre, axle, np.array([0.0, 0.0, 1.0]), robot.wheel_radius_m)
        cambers[side] = abs(wheel_angles(axle)[1])
    assert min(cambers.values()) > math.radians(10)  # really cambered: 16 deg of hip roll
    for side in ("left", "right"):
        assert contacts[side][2] == pytest.approx(0.0, abs=1 * MM)
        assert contacts[side][0] == pytest.approx(0.0, abs=1 * MM)
    assert contacts["left"][1] - contacts["right"][1] == pytest.approx(0.24 + 0.30, abs=1 * MM)


def test_solve_pose_converges_camber_and_targets_together_and_a_pose_asked_again_costs_two_qp_steps(robot, ik):
    """A cambered pose (split and roll): the answer is the fixed point, its targets made from its
    own axles are where its wheel centres are (to 1 µm), and warm-started the same pose again
    takes two QP steps and gives the same angles (the kinematics RPC answers such repeats)."""
    cmd = PoseCommand(base_height_m=0.45, base_roll_rad=0.08, leg_split_m=0.06)
    first = ik.solve_pose(cmd)
    q = np.concatenate([first[s].q for s in ("left", "right")])
    placed = ik.forward(q)
    targets = leg_targets_for_pose(robot, cmd, {side: axle for side, (_, axle) in placed.items()})
    for side, (centre, _) in placed.items():
        assert np.linalg.norm(targets[side].wheel_center_m - centre) < 1e-6
    before = ik.solves
    again = ik.solve_pose(cmd)
    assert ik.solves - before <= 2
    assert np.abs(np.concatenate([again[s].q for s in ("left", "right")]) - q).max() < 1e-9
