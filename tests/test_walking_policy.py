"""The walking policy's interface (whleaper/walking/policy.py): the observation, the reference
gait and the joint targets, the numpy MLP and its file, the policies of a configuration, the
robot's mirror image, and the wheels' heading and speed holds."""

import json
import math

import numpy as np
import pytest
from walking_helpers import constant_policy, random_policy, yaw_quat

from whleaper.model.robot import load_whleaper
from whleaper.resources import POLICIES_DIR
from whleaper.walking.policy import (
    ACTION_SIZE,
    GAIT_PERIOD_S,
    OBS_SIZE,
    POLICY_DT_S,
    SWING_LIFT_M,
    WHEEL_ACTION_SCALE_RAD,
    LegJoints,
    MlpPolicy,
    PolicyFileError,
    gravity_in_base,
    joint_targets,
    observation,
    reference_offsets,
    robot_config,
    stand_pose,
)


@pytest.fixture(scope="module")
def robot():
    return load_whleaper()


def test_gravity_in_base_points_down_and_follows_a_pitch():
    assert gravity_in_base((1, 0, 0, 0)) == pytest.approx([0, 0, -1])
    a = math.radians(20)  # nose down by 20° about y: gravity leans toward +x in the body frame
    g = gravity_in_base((math.cos(a / 2), 0, math.sin(a / 2), 0))
    assert g == pytest.approx([math.sin(a), 0, -math.cos(a)], abs=1e-12)


def test_observation_layout_holds_each_measurement_where_the_table_says(robot):
    joints = LegJoints.for_robot(robot)
    q_stand = stand_pose(robot)
    q = q_stand + 0.01 * np.arange(10)
    dq = np.arange(10, dtype=float)
    brake = np.array([q[joints.wheels[0]] - 0.2, q[joints.wheels[1]] + 0.1])
    obs = observation(joints, q_stand, brake, (1, 0, 0, 0), (4, 0, 0), q, dq, np.full(10, 0.5), (0.25, -0.1, 1.0), 0.15)
    assert obs.shape == (OBS_SIZE,)
    assert obs[3] == pytest.approx(1.0)  # 0.25 × 4 rad/s
    assert obs[6:14] == pytest.approx(0.01 * joints.legs)
    assert obs[14:22] == pytest.approx(0.05 * joints.legs)
    assert obs[22:24] == pytest.approx(0.05 * joints.wheels)
    assert obs[24:26] == pytest.approx([0.2, -0.1])
    assert obs[36:39] == pytest.approx([0.5, -0.5, 1.0])
    assert obs[39:41] == pytest.approx([1.0, 0.0], abs=1e-12)  # a quarter of the 0.6 s gait period


def test_joint_targets_stay_in_the_joint_ranges_and_the_wheels_near_their_brake(robot):
    joints = LegJoints.for_robot(robot)
    q_stand, brake = stand_pose(robot), np.array([3.0, -7.0])
    for action in (np.full(10, 50.0), np.full(10, -50.0), np.random.default_rng(1).uniform(-3, 3, 10)):
        q = joint_targets(joints, q_stand, brake, robot.lower_rad, robot.upper_rad, action)
        legs = joints.legs
        assert np.all(q[legs] >= robot.lower_rad[legs]) and np.all(q[legs] <= robot.upper_rad[legs])
        assert np.all(np.abs(q[joints.wheels] - brake) <= WHEEL_ACTION_SCALE_RAD + 1e-12)


def wheel_centres(robot, q):
    from whleaper.control.ik import LegIK
    legs = np.concatenate([q[robot.legs[s].pose_idx] for s in ("left", "right")])
    return {side: np.asarray(c[0]) for side, c in LegIK(robot).forward(legs).items()}


def test_the_reference_gait_lifts_each_swing_foot_straight_up_by_its_clearance_in_turn(robot):
    joints = LegJoints.for_robot(robot)
    q_stand = stand_pose(robot)
    stand = wheel_centres(robot, q_stand)
    lift = SWING_LIFT_M
    for t, swing, stance in ((0.25 * GAIT_PERIOD_S, "right", "left"), (0.75 * GAIT_PERIOD_S, "left", "right")):
        q = joint_targets(joints, q_stand, np.zeros(2), robot.lower_rad, robot.upper_rad, np.zeros(ACTION_SIZE),
                          reference_offsets(joints, t, lift))
        c = wheel_centres(robot, q)
        assert c[swing][2] - stand[swing][2] == pytest.approx(lift, abs=1e-6)  # mid-swing: the full 6 cm
        assert np.linalg.norm(c[swing][:2] - stand[swing][:2]) < 1e-6  # straight up, under the hip
        assert np.linalg.norm(c[stance] - stand[stance]) < 1e-9  # the stance leg stands
    for t in (0.0, 0.5 * GAIT_PERIOD_S, GAIT_PERIOD_S):  # between two swings both feet are down
        assert np.abs(reference_offsets(joints, t, lift)).max() < 1e-9
    assert not reference_offsets(joints, 0.1, 0.0).any()  # a policy trained without a reference


def test_the_striding_reference_places_the_swing_foot_ahead_by_the_commanded_speed(robot):
    """Each wheel goes from v T/4 behind its hip to v T/4 ahead over its swing and back over its
    stance: the base moves at v over the standing foot (0.3 m/s forward, 0.1 m/s left)."""
    joints = LegJoints.for_robot(robot)
    q_stand = stand_pose(robot)
    stand = wheel_centres(robot, q_stand)
    v = np.array([0.3, 0.1])
    quarter = 0.25 * GAIT_PERIOD_S * v  # 4.5 cm forward, 1.5 cm sideways

    def offsets(t):
        q = joint_targets(joints, q_stand, np.zeros(2), robot.lower_rad, robot.upper_rad, np.zeros(ACTION_SIZE),
                          reference_offsets(joints, t, 0.04, (v[0], v[1], 0.0)))
        return {side: c - stand[side] for side, c in wheel_centres(robot, q).items()}

    start, mid, end = offsets(0.0), offsets(0.25 * GAIT_PERIOD_S), offsets(0.5 * GAIT_PERIOD_S - 1e-9)
    assert start["right"][:2] == pytest.approx(-quarter, abs=1e-3)  # the right foot swings: from behind
    assert end["right"][:2] == pytest.approx(quarter, abs=1e-3)  # to ahead
    assert start["left"][:2] == pytest.approx(quarter, abs=1e-3) and end["left"][:2] == pytest.approx(-quarter, abs=1e-3)
    assert mid["right"][2] == pytest.approx(0.04, abs=1e-6) and abs(mid["left"][2]) < 1e-9  # mid-swing: lifted
    still = reference_offsets(joints, 0.1, 0.04, (0.0, 0.0, 0.5))  # no speed: in place, as without a stride
    assert still == pytest.approx(reference_offsets(joints, 0.1, 0.04), abs=1e-12)


def test_a_lateral_stride_gain_widens_the_sideways_step_only(robot):
    """``lateral_gain`` 1.6 at 0.3 m/s forward, 0.1 m/s left: each wheel's sideways excursion at
    the start of a swing is 1.6 × the 1.5 cm of the plain stride (2.4 cm), its forward one the
    same 4.5 cm, its lift the same 4 cm; a policy file's gain outside [0.5, 3] is refused."""
    from whleaper.walking.policy import lateral_stride_gain
    joints = LegJoints.for_robot(robot)
    q_stand = stand_pose(robot)
    stand = wheel_centres(robot, q_stand)
    quarter = 0.25 * GAIT_PERIOD_S * np.array([0.3, 1.6 * 0.1])

    def offsets(t, gain):
        q = joint_targets(joints, q_stand, np.zeros(2), robot.lower_rad, robot.upper_rad, np.zeros(ACTION_SIZE),
                          reference_offsets(joints, t, 0.04, (0.3, 0.1, 0.0), gain))
        return {side: c - stand[side] for side, c in wheel_centres(robot, q).items()}

    start, mid = offsets(0.0, 1.6), offsets(0.25 * GAIT_PERIOD_S, 1.6)
    assert start["right"][:2] == pytest.approx(-quarter, abs=1e-3)
    assert start["left"][:2] == pytest.approx(quarter, abs=1e-3)
    assert mid["right"][2] == pytest.approx(0.04, abs=1e-6)
    plain = offsets(0.0, 1.0)["left"]
    assert plain[1] == pytest.approx(0.015, abs=1e-3) and start["left"][1] / plain[1] == pytest.approx(1.6, abs=0.01)
    assert lateral_stride_gain({}) == 1.0 and lateral_stride_gain({"lateral_stride_gain": 1.6}) == 1.6
    for bad in (0.2, 4.0, "wide", True, float("nan")):
        with pytest.raises(PolicyFileError, match="lateral_stride_gain"):
            lateral_stride_gain({"lateral_stride_gain": bad})
    with pytest.raises(PolicyFileError, match="lateral_stride_gain"):  # a policy file with one does not load
        constant_policy(0.0, lateral_stride_gain=9.0)


def test_policy_file_round_trips_and_bad_files_are_refused(tmp_path):
    policy = random_policy()
    path = tmp_path / "p.npz"
    policy.save(path)
    again = MlpPolicy.load(path)
    obs = np.random.default_rng(2).standard_normal(OBS_SIZE)
    assert again(obs) == pytest.approx(policy(obs), abs=1e-12) and again.meta == {"config": "10dof"}
    with pytest.raises(PolicyFileError, match="not found"):
        MlpPolicy.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "bad.npz", W0=np.zeros((3, 3)))
    with pytest.raises(PolicyFileError):
        MlpPolicy.load(tmp_path / "bad.npz")
    with pytest.raises(PolicyFileError, match="inputs"):
        MlpPolicy([(np.zeros((4, 5)), np.zeros(4))], np.zeros(5), np.ones(5))
    arrays = dict(np.load(path))
    for key, bad in (("gait_period_s", 0.5), ("lateral_stride_gain", 9.0)):  # a gait no walker can run
        np.savez(tmp_path / f"{key}.npz", **{**arrays, "meta": np.array(json.dumps({**policy.meta, key: bad}))})
        with pytest.raises(PolicyFileError, match=f"policy file .*{key}"):
            MlpPolicy.load(tmp_path / f"{key}.npz")


def test_configurations_are_named_by_their_locks():
    assert robot_config([]) == "10dof" and robot_config(["hip_yaw"]) == "8dof"
    assert robot_config(["hip_yaw", "hip_roll"]) == "6dof"


def test_the_controller_finds_a_configurations_sideways_policy_beside_its_walking_one(tmp_path):
    """``walk_*.npz`` of the policy directory: the walking policy under its configuration, the
    sideways one (``role`` in its metadata) under ``<config>/sideways``; a broken file is skipped."""
    from whleaper.walking import load_walk_policies
    constant_policy(0.0).save(tmp_path / "walk_10dof.npz")
    constant_policy(0.3, role="sideways").save(tmp_path / "walk_10dof_sideways.npz")
    (tmp_path / "walk_broken.npz").write_bytes(b"not a numpy archive")
    policies = load_walk_policies(None, tmp_path)
    assert sorted(policies) == ["10dof", "10dof/sideways"]
    assert policies["10dof/sideways"].weights[-1][1][0] == pytest.approx(0.3)


def mirrored_quat(quat) -> tuple:
    """The attitude of the mirror image (across the world's and the base's x-z planes): M R M."""
    w, x, y, z = quat
    return (w, -x, y, -z)


def test_the_mirrored_pose_puts_each_wheel_at_the_mirror_image_of_the_other_and_keeps_the_ranges(robot):
    """For 20 random poses within the ranges, the mirror image's joint angles (legs swapped, hip
    yaws negated: the signs come from the URDF's axes) place each wheel centre, with its
    orientation, at the mirror image (y → −y) of the other one's (Pinocchio, base at the origin);
    the ranges and the stance are their own mirror images, and mirroring twice gives the pose."""
    import pinocchio as pin

    from whleaper.walking.policy import RobotMirror
    mirror = RobotMirror(robot)
    m = np.diag([1.0, -1.0, 1.0])
    data = robot.model.createData()
    rng = np.random.default_rng(4)

    def wheels(q):
        pin.framesForwardKinematics(robot.model, data, robot.configuration(q))
        return [data.oMf[robot.legs[s].wheel_center_frame_id].copy() for s in ("left", "right")]

    yaw = [robot.joint_index(f"{s}_hip_yaw") for s in ("left", "right")]
    q = robot.random_positions(rng)
    assert mirror.joints(q)[yaw] == pytest.approx(-q[yaw[::-1]])
    for _ in range(20):
        q = robot.random_positions(rng)
        qm = mirror.joints(q)
        assert np.all(qm >= robot.lower_rad) and np.all(qm <= robot.upper_rad)
        assert mirror.joints(qm) == pytest.approx(q, abs=1e-15)
        (left, right), (left_m, right_m) = wheels(q), wheels(qm)
        for a, b in ((left, right_m), (right, left_m)):
            assert b.translation == pytest.approx(m @ a.translation, abs=1e-12)
            assert b.rotation == pytest.approx(m @ a.rotation @ m, abs=1e-12)
    assert mirror.joints(stand_pose(robot)) == pytest.approx(stand_pose(robot))


def test_the_reference_gait_half_a_period_on_is_its_own_mirror_image(robot):
    """The mirror image of the reference gait, its clock half a period on and its command
    mirrored (lateral speed negated), is the reference gait: the other foot swings, the stride
    mirrored. This is what lets the policy act on the mirror image about the same reference."""
    from whleaper.walking.policy import RobotMirror
    mirror = RobotMirror(robot)
    joints = LegJoints.for_robot(robot)
    for t in np.linspace(0.0, GAIT_PERIOD_S, 13):
        for command in ((0.0, 0.1, 0.0), (0.2, -0.12, 0.0), (-0.1, 0.05, 0.3)):
            mirrored_command = (command[0], -command[1], -command[2])
            q = np.zeros(robot.num_joints)
            q[joints.legs] = reference_offsets(joints, t + 0.5 * GAIT_PERIOD_S, 0.04, mirrored_command)
            expected = reference_offsets(joints, t, 0.04, command)
            assert mirror.joints(q)[joints.legs] == pytest.approx(expected, abs=1e-12)
            assert np.abs(expected).max() > 0.0 or t % (0.5 * GAIT_PERIOD_S) < 1e-9


def test_the_mirrored_observation_is_the_one_the_mirror_image_of_the_state_makes(robot):
    """The observation of a random state, mirrored, equals the observation built from the state's
    mirror image: the attitude M R M, the rates (−ωx, ωy, −ωz), the mirrored joints, brakes and
    last action, the command (forward, −lateral, −yaw rate), the gait clock half a period on. The
    mirrored action mirrored back is the action."""
    from whleaper.walking.policy import RobotMirror
    mirror = RobotMirror(robot)
    joints = LegJoints.for_robot(robot)
    rng = np.random.default_rng(9)
    q_stand = stand_pose(robot)
    for _ in range(10):
        quat = rng.standard_normal(4)
        quat /= np.linalg.norm(quat)
        gyro, dq = rng.standard_normal(3), rng.standard_normal(10)
        q = robot.random_positions(rng)
        q[joints.wheels] = rng.uniform(-3.0, 3.0, 2)
        brake = q[joints.wheels] + rng.uniform(-0.5, 0.5, 2)
        action, command, t = rng.uniform(-1, 1, ACTION_SIZE), rng.uniform(-0.1, 0.1, 3), rng.uniform(0, 5)
        obs = observation(joints, q_stand, brake, quat, gyro, q, dq, action, command, t)
        wheels = np.zeros(10)
        wheels[joints.wheels] = brake
        expected = observation(joints, q_stand, mirror.joints(wheels)[joints.wheels], mirrored_quat(quat),
                               (-gyro[0], gyro[1], -gyro[2]), mirror.joints(q), mirror.joints(dq), mirror.action(action),
                               (command[0], -command[1], -command[2]), t + 0.5 * GAIT_PERIOD_S)
        assert mirror.observation(obs) == pytest.approx(expected, abs=1e-12)
        assert mirror.action(mirror.action(action)) == pytest.approx(action)


def test_the_wheel_heading_hold_turns_the_brakes_apart_toward_its_reference(robot):
    """The base 0.2 rad left of where the hold started: the wheels are asked to turn it right at
    kp × 0.2 = 0.2 rad/s (and the integral's), the left brake rolled forward and the right back by
    ½ × rate × W / r per second each (W = 0.24 m between the wheels, r = 0.09 m); held there, the
    integral takes the rate to its 0.5 rad/s bound, never past it. A base 0.8 rad off, with no turn
    asked, is turned back at the 0.5 rad error's rate and the reference stays where it was; a
    commanded turn ahead of the base by more waits for it; a base that follows a commanded yaw
    rate is asked nothing more. Given a reference of its caller's, it holds that one instead."""
    from whleaper.walking.policy import WheelHeadingHold
    hold = WheelHeadingHold(robot)
    assert (hold.track_m, hold.wheel_radius_m) == (pytest.approx(0.24), pytest.approx(0.09))
    assert hold.update(yaw_quat(0.0), 0.0, POLICY_DT_S) == pytest.approx([0.0, 0.0])  # the reference
    step = hold.update(yaw_quat(0.2), 0.0, POLICY_DT_S)
    rate = -1.0 * 0.2 - 0.5 * 0.2 * POLICY_DT_S
    assert hold.rate == pytest.approx(rate)
    assert step == pytest.approx([-0.5 * rate * 0.24 / 0.09 * POLICY_DT_S, 0.5 * rate * 0.24 / 0.09 * POLICY_DT_S])
    assert step[0] > 0.0 > step[1]  # left forward, right back: a right turn
    for _ in range(1000):
        hold.update(yaw_quat(0.2), 0.0, POLICY_DT_S)
    assert hold.rate == pytest.approx(-0.5)
    wide = WheelHeadingHold(robot, max_rate_rad_s=2.0)  # a bound above the clipped error's rate
    wide.update(yaw_quat(0.0), 0.0, POLICY_DT_S)
    wide.update(yaw_quat(0.8), 0.0, POLICY_DT_S)  # pushed round 0.8 rad: the error is clipped, not the reference
    assert wide.reference == pytest.approx(0.0) and wide.rate == pytest.approx(-1.0 * 0.5 - 0.5 * 0.5 * POLICY_DT_S)
    hold.reset()
    hold.update(yaw_quat(0.0), 1.0, POLICY_DT_S)
    for _ in range(50):  # asked to turn left at 1 rad/s, the base does not: the reference waits 0.5 rad ahead
        hold.update(yaw_quat(0.0), 1.0, POLICY_DT_S)
    assert hold.reference == pytest.approx(0.5)
    hold.reset()
    for k in range(100):  # the base turns left at the 0.1 rad/s asked
        hold.update(yaw_quat(0.1 * POLICY_DT_S * k), 0.1, POLICY_DT_S)
    assert abs(hold.rate) < 1e-9
    hold.reset()
    hold.update(yaw_quat(0.0), 1.0, POLICY_DT_S, reference=-0.2)  # the caller's: 0.2 rad right of the base
    assert hold.reference == pytest.approx(-0.2) and hold.rate == pytest.approx(-1.0 * 0.2 - 0.5 * 0.2 * POLICY_DT_S)


def test_the_wheel_heading_hold_keeps_a_policy_that_turns_on_its_own_near_its_heading():
    """The committed walking policy stepping in place (zero command) in the training environment
    turns more than 1.5 rad in 10 s on its own. A stiff hold (3 /s, at most 2 rad/s) keeps it
    within 0.45 rad of where it started and ends within 0.3 rad; with the hold's reference turned
    0.3 rad left after 2 s, it follows: its mean heading over the last 4 s is within 0.1 rad of
    the new reference. The authority, not the defaults: the walking policy was not trained with
    the hold, and this checks the hold's reach, not how the untrained policy takes the default
    one (1 /s, at most 0.5 rad/s)."""
    from training.walk_env import WalkEnv
    from whleaper.walking.policy import WheelHeadingHold, heading_of
    policy = MlpPolicy.load(POLICIES_DIR / "walk_10dof.npz")
    turned = {}
    for held, turn in ((False, 0.0), (True, 0.0), (True, 0.3)):
        env = WalkEnv(seed=3, randomize=False, command=(0.0, 0.0, 0.0), reference_lift_m=policy.meta["swing_lift_m"],
                      reference_stride=True, wheel_heading_hold=held)
        obs, _ = env.reset()
        if held:
            env.heading_hold = WheelHeadingHold(env.robot, kp=3.0, max_rate_rad_s=2.0)
        start = heading_of(env.sensors.quat_wxyz)
        headings = []
        for k in range(500):
            if k == 100 and turn:
                env.heading_hold.reference += turn
            obs, _, fallen, _, _ = env.step(policy(obs))
            assert not fallen
            headings.append(heading_of(env.sensors.quat_wxyz))
        env.close()
        turned[held, turn] = np.unwrap([start] + headings) - start
    assert abs(turned[False, 0.0][-1]) > 1.5, turned[False, 0.0][-1]
    held = turned[True, 0.0]
    assert np.abs(held).max() < 0.45 and abs(held[-1]) < 0.3, (np.abs(held).max(), held[-1])
    assert turned[True, 0.3][300:].mean() == pytest.approx(0.3, abs=0.1)


def test_the_wheel_speed_hold_rolls_both_brakes_back_against_a_creep_forward(robot):
    """Creeping forward at 0.1 m/s with no forward speed asked: both brakes roll back together at
    kp × 0.1 = 0.05 m/s (and the integral's), 1/r rad per metre (r = 0.09 m); the integral takes it
    to its 0.15 m/s bound, never past it; at the commanded speed it asks nothing. Told not to
    roll against the command, it asks nothing of a base faster than asked (either way), and its
    integral does not wind up: slower than asked afterwards, it rolls with the command at once."""
    from whleaper.walking.policy import WheelSpeedHold
    hold = WheelSpeedHold(robot)
    step = hold.update(0.1, 0.0, POLICY_DT_S)
    speed = -(0.5 * 0.1 + 0.5 * 0.1 * POLICY_DT_S)
    assert hold.speed == pytest.approx(speed)
    assert step == pytest.approx([speed / 0.09 * POLICY_DT_S] * 2) and step[0] < 0.0
    for _ in range(1000):
        hold.update(0.1, 0.0, POLICY_DT_S)
    assert hold.speed == pytest.approx(-0.15)
    hold.reset()
    assert hold.update(0.1, 0.1, POLICY_DT_S) == pytest.approx([0.0, 0.0])
    for _ in range(1000):  # 0.1 m/s faster than asked for 20 s, not rolling against the command
        assert hold.update(0.4, 0.3, POLICY_DT_S, against=False) == pytest.approx([0.0, 0.0])
    assert hold.pi.integral <= 0.0
    hold.update(0.2, 0.3, POLICY_DT_S, against=False)  # then 0.1 m/s slower: forward at kp × 0.1 and more
    assert hold.speed >= 0.5 * 0.1
    hold.reset()
    for _ in range(100):  # walking back faster than asked: never forward, against it
        hold.update(-0.3, -0.1, POLICY_DT_S, against=False)
        assert hold.speed == pytest.approx(0.0)
    hold.update(-0.05, -0.1, POLICY_DT_S, against=False)  # slower than asked: back with it
    assert hold.speed <= -0.5 * 0.05
