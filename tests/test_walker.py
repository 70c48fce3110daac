"""The WALK mode's walker (whleaper/walking/walker.py), driven tick by tick: the hand-back between
two swings, the heading and speed loops, the stopped hold, the sideways policy's hand-over (its
ramp, gain, mirror image, gains and gait clock), the wheels' part (WalkSettings, walk_settings) and
the leg odometry."""

import math

import numpy as np
import pytest
from walking_helpers import constant_policy, random_policy, yaw_quat

from whleaper.model.robot import load_whleaper
from whleaper.resources import POLICIES_DIR
from whleaper.walking.policy import (
    ACTION_SCALE_RAD,
    ACTION_SIZE,
    GAIT_PERIOD_S,
    OBS_SIZE,
    POLICY_DT_S,
    SWING_LIFT_M,
    LegJoints,
    MlpPolicy,
    PolicyFileError,
    joint_targets,
    reference_offsets,
    stand_pose,
)
from whleaper.walking.walker import WalkPhase


@pytest.fixture(scope="module")
def robot():
    return load_whleaper()


def test_the_walker_strides_sideways_as_wide_as_the_acting_policy_was_trained(robot):
    """The walking policy (gain 1) and a sideways one trained on a 1.6× sideways stride: while
    the sideways policy acts on a 0.1 m/s lateral command, the hip rolls' targets are the
    reference's with its gain (the actions are zero), not the walking policy's."""
    from whleaper.walking.walker import Walker
    joints = LegJoints.for_robot(robot)
    wide = constant_policy(0.0, role="sideways", stride=True, lateral_stride_gain=1.6)
    walker = Walker(robot, constant_policy(0.0, stride=True), sideways=wide)
    q = stand_pose(robot)
    walker.start_policy(0.0, q)
    cmd = np.array([0.0, 0.1, 0.0])
    t = 0.0
    walker.tick(t, (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), cmd)
    while walker.active == "walk":
        t = round(t + 0.02, 6)
        walker.tick(t, (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), cmd)
    rolls = [joints.legs[0], joints.legs[4]]
    widened = []
    for _ in range(60):  # the lateral command's ramp, and more
        t = round(t + 0.02, 6)
        phase = walker.policy_t
        q_des, _, _ = walker.tick(t, (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), cmd)
        asked = walker.policy_command  # the command as asked of the policy (its lateral speed ramped)
        ref = {gain: joint_targets(joints, walker.q_stand, walker.wheel_hold, robot.lower_rad, robot.upper_rad,
                                   np.zeros(ACTION_SIZE), reference_offsets(joints, phase, walker.lift_m, asked, gain))
               for gain in (1.6, 1.0)}
        assert q_des == pytest.approx(ref[1.6], abs=1e-9)
        widened.append(np.abs(ref[1.6][rolls] - ref[1.0][rolls]).max())
    assert max(widened) > 0.015  # 0.6 × the 0.037 rad of hip roll a 1.5 cm sideways stride asks


def test_walk_to_slide_hands_back_only_between_two_swings_of_the_reference_gait(robot):
    from whleaper.walking.walker import Walker
    policy = random_policy(scale=0.0)
    policy.meta["swing_lift_m"] = SWING_LIFT_M
    walker = Walker(robot, policy)
    q = stand_pose(robot)
    walker.start_policy(0.0, q)
    t = 0.0
    while t < 0.47:  # the policy at 50 Hz; the stop request lands at 0.47 s, in the second swing
        walker.tick(t, (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), np.zeros(3))
        t = round(t + 0.001, 6)
    walker.stop(t)
    knee = robot.legs["left"].pose_idx[3]
    last_swing_knee = 0.0
    while walker.phase != WalkPhase.HANDBACK:
        q_des, _, _ = walker.tick(t, (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), np.zeros(3))
        last_swing_knee = max(last_swing_knee, q_des[knee] - q[knee]) if t > 0.9 else 0.0
        t = round(t + 0.001, 6)
    # Not at 0.47 + stop.min_s (1.07 s, mid-swing) but at the next touch-down, 1.2 s (four half periods):
    # the left foot's last swing (0.9 to 1.2 s) ran to its end.
    assert t - 0.001 == pytest.approx(4 * 0.5 * GAIT_PERIOD_S, abs=0.0015)
    assert last_swing_knee > 0.3  # the knee bent by 2δ ≈ 0.38 rad at mid-swing


def test_walk_to_slide_waits_for_a_still_base_before_handing_back_and_not_forever(robot):
    """The LQR is handed a pendulum near rest: at a touch-down with the base pitching at 0.5 rad/s
    the hand-back waits; once the rate is under 0.3 rad/s it goes at the next touch-down; a base
    that never stills is handed back after stop.max_s all the same."""
    from whleaper.walking.walker import Walker, WalkSettings
    policy = random_policy(scale=0.0)
    policy.meta["swing_lift_m"] = SWING_LIFT_M
    q = stand_pose(robot)

    def handback_time(rate_at) -> float:
        walker = Walker(robot, policy)
        walker.start_policy(0.0, q)
        walker.stop(0.0)
        t = 0.0
        while walker.phase != WalkPhase.HANDBACK:
            walker.tick(t, (1, 0, 0, 0), np.array([0.0, rate_at(t), 0.0]), q, np.zeros(10), np.zeros(3))
            t = round(t + 0.001, 6)
            assert t < 10.0
        return t - 0.001

    half = 0.5 * GAIT_PERIOD_S
    assert handback_time(lambda t: 0.0) == pytest.approx(2 * half, abs=0.0015)  # the touch-down at stop.min_s (0.6 s)
    # rocking until 1.45 s: not at 0.6, 0.9 or 1.2 s but at the touch-down after it stilled (1.5 s)
    assert handback_time(lambda t: 0.5 if t < 1.45 else 0.1) == pytest.approx(5 * half, abs=0.0015)
    never = handback_time(lambda t: 0.5)
    stop_max = WalkSettings().stop.max_s
    assert stop_max <= never <= stop_max + half + 0.002  # the first touch-down after stop.max_s


def looped_walker(robot):
    """A Walker of a still policy whose file asks for the loops, started in the standing pose."""
    from whleaper.walking.walker import Walker
    q = stand_pose(robot)
    policy = random_policy(scale=0.0)
    policy.meta["tracking_loops"] = True
    walker = Walker(robot, policy)
    walker.start_policy(0.0, q)
    return walker, q


def test_heading_hold_turns_the_policy_back_to_its_heading_within_its_authority(robot):
    """A base yawed 0.2 rad left of where the policy started is asked to turn right: the heading
    PI's proportional part (0.5/s × 0.2 rad = 0.1 rad/s), growing with the integral, never more
    than 0.25 rad/s beyond the teleop's yaw rate; standing, and for a policy without
    ``tracking_loops``, the policy is asked the teleop's command unchanged."""
    from whleaper.walking.walker import Walker, WalkSettings
    walker, q = looped_walker(robot)
    forward = np.array([0.2, 0.0, 0.0])  # the loops act walking forward (or turning)
    walker.tick(0.0, yaw_quat(0.0), np.zeros(3), q, np.zeros(10), forward)  # the reference: heading 0
    asked = []
    for k in range(1, 200):  # 4 s yawed 0.2 rad to the left
        walker.tick(0.02 * k, yaw_quat(0.2), np.zeros(3), q, np.zeros(10), forward)
        asked.append(walker.policy_command[2])
    walker.tick(4.0, yaw_quat(0.2), np.zeros(3), q, np.zeros(10), np.zeros(3))
    assert walker.policy_command == pytest.approx([0.0, 0.0, 0.0])  # standing: the policy as trained
    s = WalkSettings()
    assert asked[0] == pytest.approx(-s.heading.kp * 0.2, abs=0.01)
    assert asked[-1] < asked[0] - 0.05  # the integral adds to it
    assert min(asked) >= -s.heading.max_rate_rad_s - 1e-12
    plain = Walker(robot, random_policy(scale=0.0))
    plain.start_policy(0.0, q)
    for k in range(50):
        plain.tick(0.02 * k, yaw_quat(0.2 if k else 0.0), np.zeros(3), q, np.zeros(10), np.array([0.3, 0.0, 0.1]))
    assert plain.policy_command == pytest.approx([0.3, 0.0, 0.1])


def test_speed_loop_raises_the_command_of_a_robot_that_does_not_move_but_never_past_its_bound(robot):
    """Asked 0.2 m/s, a robot standing still (odometry: 0): after a gait period the policy is
    asked more, up to 0.2 + 0.15 m/s and never more; asked to walk sideways, the policy gets the
    teleop's command unchanged."""
    from whleaper.walking.walker import WalkSettings
    walker, q = looped_walker(robot)
    asked = []
    for k in range(400):
        walker.tick(0.02 * k, (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), np.array([0.2, 0.0, 0.0]))
        asked.append(walker.policy_command[0])
    window = round(GAIT_PERIOD_S / POLICY_DT_S)
    assert asked[:window - 1] == pytest.approx([0.2] * (window - 1))  # waits for a full gait period
    bound = 0.2 + WalkSettings().speed.max_m_s
    assert asked[window + 10] > 0.2 and bound - 0.01 < max(asked) <= bound + 1e-12 and asked[-1] > bound - 0.01
    walker.tick(8.0, (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), np.array([0.2, 0.1, 0.0]))
    assert walker.policy_command == pytest.approx([0.2, 0.1, 0.0])


def test_a_sideways_policy_takes_a_sideways_command_between_two_swings_and_hands_the_stop_back(robot):
    """With a sideways policy, a pure sideways command asked mid-swing (0.47 s) goes to it at the
    next touch-down (0.6 s), a forward command back to the walking policy at the touch-down after
    it; a diagonal command stays with the walking policy. Told to stand after walking sideways,
    the sideways policy stands (it was trained with a zero command in a fifth of its commands;
    the walking policy taking over from its sideways gait at a stop risks a fall), and the stop
    before the hand-back is its own too."""
    from whleaper.walking.walker import Walker
    walker = Walker(robot, constant_policy(0.0), sideways=constant_policy(0.3, role="sideways"))
    q = stand_pose(robot)
    walker.start_policy(0.0, q)
    roll = robot.legs["left"].pose_idx[0]
    acted = []

    def run(until: float, command) -> None:
        t = acted[-1][0] + 0.001 if acted else 0.0
        while t < until - 1e-9:
            q_des, _, _ = walker.tick(round(t, 6), (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), np.asarray(command, float))
            acted.append((round(t, 6), walker.active, q_des[roll] - q[roll]))
            t += 0.001

    run(0.47, (0.0, 0.0, 0.0))
    run(1.0, (0.0, 0.1, 0.0))
    first_sideways = next(t for t, who, _ in acted if who == "sideways")
    assert first_sideways == pytest.approx(2 * 0.5 * GAIT_PERIOD_S, abs=0.0015)
    assert acted[-1][2] == pytest.approx(0.3 * ACTION_SCALE_RAD, abs=1e-9)  # its hip roll (within 5° of the range)
    run(1.25, (0.2, 0.0, 0.0))
    back = next(t for t, who, _ in acted if t > 1.0 and who == "walk")
    assert back == pytest.approx(4 * 0.5 * GAIT_PERIOD_S, abs=0.0015) and walker.handovers == 2
    run(1.5, (0.05, 0.1, 0.0))  # diagonal: the walking policy's
    assert walker.active == "walk"
    run(1.81, (0.0, 0.1, 0.0))
    assert walker.active == "sideways" and walker.handovers == 3
    run(2.5, (0.0, 0.0, 0.0))  # told to stand: it stands, no handover
    assert walker.active == "sideways" and walker.handovers == 3
    run(2.75, (0.2, 0.0, 0.0))  # a forward command: the walking policy's, at the next touch-down
    assert walker.active == "walk" and walker.handovers == 4
    run(3.1, (0.0, 0.1, 0.0))
    walker.stop(3.1)
    run(3.5, (0.0, 0.1, 0.0))
    assert walker.phase == WalkPhase.STOP and walker.active == "sideways" and walker.handovers == 5


def test_the_sideways_policy_is_asked_its_lateral_speed_gradually_after_it_takes_over(robot):
    """The lateral speed asked of the sideways policy ramps from zero over ``sideways.ramp_s``
    (1 s) from the touch-down it takes over at: asked 0.1 m/s at once, its gait meets the
    command's first steps from the walking policy's with a lurch. It ramps to ``sideways.gain``
    (1.2) times the teleop's 0.1 m/s: 0.12."""
    from whleaper.walking.walker import Walker
    walker = Walker(robot, constant_policy(0.0), sideways=constant_policy(0.3, role="sideways"))
    q = stand_pose(robot)
    walker.start_policy(0.0, q)
    asked = {}
    t = 0.0
    while t < 2.0:
        walker.tick(round(t, 6), (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), np.array([0.0, 0.1 if t >= 0.47 else 0.0, 0.0]))
        asked[round(t, 3)] = (walker.active, float(walker.policy_command[1]))
        t += POLICY_DT_S
    took = min(k for k, (who, _) in asked.items() if who == "sideways")
    assert took == pytest.approx(GAIT_PERIOD_S, abs=1e-6)  # the touch-down after the command
    assert asked[took][1] == pytest.approx(0.0, abs=1e-12)
    assert asked[round(took + 0.5, 3)][1] == pytest.approx(0.06, abs=1e-9)
    assert asked[round(took + 1.0, 3)][1] == pytest.approx(0.12, abs=1e-9)
    assert max(v for _, v in asked.values()) == pytest.approx(0.12, abs=1e-12)  # never more than that


@pytest.mark.parametrize("teleop, trained, expected", [
    (0.1, [0.1, 0.15], 0.12),  # the gain: it walks slower than asked
    (-0.1, [0.1, 0.15], -0.12),  # either way
    (0.1, [0.1, 0.11], 0.11),  # never faster than it was trained
    (0.14, [0.1, 0.15], 0.15),
    (0.15, [0.1, 0.12], 0.15),  # and never slower than the teleop's
    (0.1, 0.1, 0.1)])
def test_the_sideways_policy_is_asked_more_than_the_teleop_but_no_faster_than_it_was_trained(robot, teleop, trained,
                                                                                              expected):
    """Once its ramp is in, the sideways policy is asked ``sideways.gain`` (1.2) times the
    teleop's lateral speed (it walks slower than it is asked), capped at the fastest of its
    file's ``lateral_speed_m_s``, but never less than the teleop asks."""
    from whleaper.walking.walker import Walker
    walker = Walker(robot, constant_policy(0.0), sideways=constant_policy(0.3, role="sideways",
                                                                           lateral_speed_m_s=trained))
    q = stand_pose(robot)
    walker.start_policy(0.0, q)
    t = 0.0
    while t < 2.5:
        walker.tick(round(t, 6), (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), np.array([0.0, teleop, 0.0]))
        t += POLICY_DT_S
    assert walker.active == "sideways" and walker.policy_command[1] == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("bad", ["fast", [], [0.1, 0.5], [-0.1], True])
def test_a_sideways_policy_file_with_a_bad_trained_speed_is_refused(robot, bad):
    from whleaper.walking.walker import Walker
    with pytest.raises(PolicyFileError, match="lateral_speed_m_s"):
        Walker(robot, constant_policy(0.0), sideways=constant_policy(0.3, role="sideways", lateral_speed_m_s=bad))


def test_the_heading_hold_steers_a_sideways_policy_trained_to_turn_and_leaves_one_that_was_not_alone(robot):
    """Walking sideways, the base yawed 0.2 rad left of where the sideways policy took over: one
    trained with yaw rates (``lateral_yaw_rad_s``) is asked to turn right (heading PI, 0.5/s ×
    0.2 rad, never more than its trained 0.15 rad/s); one trained without is asked no turn."""
    from whleaper.walking.walker import Walker
    q = stand_pose(robot)
    for trained, expect in ((0.15, True), (0.0, False)):
        meta = {"role": "sideways", "lateral_yaw_rad_s": trained} if trained else {"role": "sideways"}
        walker = Walker(robot, constant_policy(0.0), sideways=constant_policy(0.0, **meta))
        walker.start_policy(0.0, q)
        asked = []
        for k in range(150):
            walker.tick(0.02 * k, yaw_quat(0.0 if k == 0 else 0.2), np.zeros(3), q, np.zeros(10), np.array([0.0, 0.1, 0.0]))
            assert walker.active == "sideways"
            asked.append(walker.policy_command[2])
        if expect:
            assert asked[1] == pytest.approx(-0.5 * 0.2, abs=0.01) and min(asked) >= -0.15 - 1e-12
            assert asked[-1] == pytest.approx(-0.15, abs=0.002)  # the integral grew it to the bound
        else:
            assert asked == pytest.approx([0.0] * len(asked))


def test_a_sideways_policy_walks_to_its_mirrored_side_on_the_mirror_image(robot):
    """A sideways policy whose file says ``mirrored_side = "right"``: asked to go left, its
    left-hip-roll action drives the left hip roll; asked to go right, it acts on the mirror
    image, so the same action drives the right hip roll (the left one holds); the change of side
    is a handover, between two swings. Any other ``mirrored_side`` is refused."""
    from whleaper.walking.walker import Walker
    q = stand_pose(robot)
    walker = Walker(robot, constant_policy(0.0), sideways=constant_policy(0.3, role="sideways", mirrored_side="right"))
    walker.start_policy(0.0, q)
    left, right = robot.legs["left"].pose_idx[0], robot.legs["right"].pose_idx[0]
    t, rolls = 0.0, {}
    for command in ((0.0, 0.1, 0.0), (0.0, -0.1, 0.0)):
        for _ in range(round(GAIT_PERIOD_S / POLICY_DT_S) + 1):  # a touch-down comes within a gait period
            q_des, _, _ = walker.tick(round(t, 6), (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), np.asarray(command))
            t += POLICY_DT_S
        rolls[command[1]] = (walker.active, walker.mirrored, q_des[left] - q[left], q_des[right] - q[right])
    assert rolls[0.1] == pytest.approx(("sideways", False, 0.3 * ACTION_SCALE_RAD, 0.0))
    assert rolls[-0.1] == pytest.approx(("sideways", True, 0.0, 0.3 * ACTION_SCALE_RAD))
    assert walker.handovers == 2
    with pytest.raises(PolicyFileError, match="mirrored_side"):
        Walker(robot, constant_policy(0.0), sideways=constant_policy(0.0, role="sideways", mirrored_side="both"))


def test_each_policy_runs_with_the_leg_gains_it_was_trained_with_and_bad_gains_are_refused(robot):
    """A sideways policy trained with a stiffer hip roll (``leg_kp`` in its metadata) gets that
    stiffness while it acts, the walking policy the default before and after it."""
    from whleaper.walking.policy import WALK_KD, WALK_KP, walk_gains
    from whleaper.walking.walker import Walker
    stiff = constant_policy(0.0, role="sideways", leg_kp=[150.0, 30.0, 40.0, 60.0], leg_kd=[3.0, 0.8, 1.0, 1.5])
    walker = Walker(robot, constant_policy(0.0), sideways=stiff)
    q = stand_pose(robot)
    walker.start_policy(0.0, q)
    roll = robot.legs["right"].pose_idx[0]
    _, kp, kd = walker.tick(0.0, (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), np.zeros(3))
    assert (kp[roll], kd[roll]) == (WALK_KP[0], WALK_KD[0])
    _, kp, kd = walker.tick(0.02, (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), np.array([0.0, 0.1, 0.0]))
    assert walker.active == "walk"  # mid-swing: not yet
    t = 0.02
    while walker.active == "walk":
        t = round(t + 0.02, 6)
        _, kp, kd = walker.tick(t, (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), np.array([0.0, 0.1, 0.0]))
    assert (kp[roll], kd[roll]) == (150.0, 3.0)
    joints = LegJoints.for_robot(robot)
    with pytest.raises(PolicyFileError, match="four positive kp"):
        walk_gains(robot, joints, {"leg_kp": [150.0, -1.0, 40.0, 60.0]})
    with pytest.raises(PolicyFileError, match="four positive kp"):
        walk_gains(robot, joints, {"leg_kd": [1.0, 1.0]})
    with pytest.raises(PolicyFileError, match="four positive kp"):  # a policy file with them does not load
        constant_policy(0.0, leg_kp=[150.0, 30.0])


def test_a_sideways_policy_trained_with_the_wheels_holding_its_heading_gets_that_hold(robot):
    """A sideways policy with ``wheel_heading_hold`` in its metadata, the base yawed 0.2 rad left
    of where it took over: its wheels' brake angles turn apart (left forward, right back: a right
    turn), and it is asked no yaw rate (the wheels hold the heading, not a command it was trained
    to follow); the walking policy's wheels, without that metadata, stay braked where they were."""
    from whleaper.walking.walker import Walker
    q = stand_pose(robot)
    joints = LegJoints.for_robot(robot)
    for held in (True, False):
        meta = {"role": "sideways", "lateral_yaw_rad_s": 0.15}
        walker = Walker(robot, constant_policy(0.0), sideways=constant_policy(0.0, wheel_heading_hold=held, **meta))
        walker.start_policy(0.0, q)
        braked = walker.wheel_hold.copy()
        for k in range(50):
            q_des, _, _ = walker.tick(0.02 * k, yaw_quat(0.0 if k == 0 else 0.2), np.zeros(3), q, np.zeros(10),
                                      np.array([0.0, 0.1, 0.0]))
            assert walker.active == "sideways"
        moved = walker.wheel_hold - braked
        if held:
            assert moved[0] > 0.05 and moved[1] < -0.05 and moved[0] == pytest.approx(-moved[1])
            assert q_des[joints.wheels] == pytest.approx(walker.wheel_hold)  # zero wheel actions: at the brakes
            assert walker.policy_command[2] == 0.0
        else:
            assert moved == pytest.approx([0.0, 0.0]) and walker.policy_command[2] < -0.1  # the yaw-rate hold instead


def test_walking_forward_the_wheels_hold_the_heading_and_with_assist_roll_forward_at_most_their_speed(robot):
    """Walking forward with the loops (the walking policy's file asks for them), the base 0.2 rad
    left of the heading the loops began at from 1 s before the wheels join, and the odometry at
    rest. For the first 2 s (``wheels.after_s``: not as the policy starts to walk) the wheels
    stay braked; then, holding the policy's heading reference (not the heading they join at, so
    that the two holds do not fight), they
    turn apart, the left forward and the right back (a right turn, at the hold's 0.5 rad/s bound
    once its integral has grown). With ``assist`` (the default), once a gait period is in the
    odometry, they also roll forward together, at ``wheels.speed_m_s`` (0.05 m/s) and never
    faster, their authority ramping in over ``wheels.ramp_s`` (1.5 s) from the join; with
    ``steer`` they do not. With the wheels' spin read as the base going 0.5 m/s, faster than
    asked, they never roll back: rolling the feet back under a base falling forward tips it over
    faster (``wheels.against``). Asked to turn on the spot they only turn apart (the right
    forward, to the left); standing before walking, walking sideways, and with ``braked``, they
    stay braked where they were."""
    from whleaper.walking.walker import Walker, WalkSettings, walk_settings
    q = stand_pose(robot)
    sign = np.array([robot.legs[side].wheel_forward_sign for side in ("left", "right")])
    r, cap = robot.wheel_radius_m, WalkSettings().wheels.speed_m_s
    assert cap == pytest.approx(0.05) and walk_settings() == WalkSettings()
    join = round(WalkSettings().wheels.after_s / POLICY_DT_S)
    assert join == 100

    def walk(command, settings=None, steps=300, dq=None):
        dq = np.zeros(10) if dq is None else dq
        policy = random_policy(scale=0.0)
        policy.meta["tracking_loops"] = True
        walker = Walker(robot, policy, settings=settings)
        walker.start_policy(0.0, q)
        braked, rolled, speeds = walker.wheel_hold.copy(), [], []
        for k in range(steps):
            yaw = 0.2 if k > join - 50 else 0.0  # yawed 1 s before the wheels join
            walker.tick(0.02 * k, yaw_quat(yaw), np.zeros(3), q, dq, np.array(command))
            rolled.append((walker.wheel_hold - braked) * sign)  # each wheel's roll forward [rad]
            speeds.append(0.0 if walker.forward_speed is None else walker.forward_speed.speed)
        return walker, np.array(rolled), np.array(speeds)

    for mode in ("steer", "assist"):
        walker, rolled, speeds = walk([0.3, 0.0, 0.0], walk_settings(mode), steps=600)  # 12 s
        apart = rolled[:, 0] - rolled[:, 1]
        assert apart[join - 1] == pytest.approx(0.0), mode  # the wheels join the loops after 2 s of walking
        assert apart[-1] > 1.0 and np.all(np.diff(apart) >= -1e-12), mode  # left forward of right: turning right
        assert walker.forward_heading.rate == pytest.approx(-0.5), mode
        together = 0.5 * (rolled[:, 0] + rolled[:, 1]) * r  # [m] rolled forward
        if mode == "steer":
            assert together == pytest.approx(np.zeros_like(together), abs=1e-12)
            continue
        assert together[join - 1] == pytest.approx(0.0) and together[join + 5] > 0.0  # joining with the heading
        ramp = round(WalkSettings().wheels.ramp_s / POLICY_DT_S)  # their authority ramps in over 1.5 s
        assert ramp == 75
        early = (together[join + 25] - together[join + 24]) / POLICY_DT_S  # a third of the way in
        assert 0.0 < early < 0.5 * cap, early
        assert 0.0 < speeds.max() <= cap + 1e-12 and speeds[-1] == pytest.approx(cap)
        assert (together[-1] - together[-51]) / (50 * POLICY_DT_S) == pytest.approx(cap, rel=1e-6)
    from whleaper.model.joints import JOINT_NAMES, WHEEL_JOINT_NAMES
    spin = np.zeros(10)  # both wheels rolling forward at 0.5 m/s: the odometry reads the base going 0.5 m/s
    for side, name in zip(("left", "right"), WHEEL_JOINT_NAMES):
        spin[JOINT_NAMES.index(name)] = 0.5 / r * robot.legs[side].wheel_forward_sign
    walker, rolled, speeds = walk([0.3, 0.0, 0.0], walk_settings("assist"), steps=400, dq=spin)
    assert walker.odometry.velocity[0] == pytest.approx(0.5, abs=0.02)
    assert np.all(speeds >= 0.0) and np.all(rolled[:, 0] + rolled[:, 1] >= -1e-12)
    _, rolled, _ = walk([0.0, 0.0, 0.3], walk_settings("assist"))  # asked to turn left, the base does not
    assert rolled[-1, 0] - rolled[-1, 1] < -0.1 and rolled[-1, 0] + rolled[-1, 1] == pytest.approx(0.0, abs=1e-9)
    _, rolled, _ = walk([0.3, 0.0, 0.0], steps=99)  # the first 2 s of walking: the policy and its loops alone
    assert rolled == pytest.approx(np.zeros_like(rolled))
    for command, mode in (([0.0, 0.0, 0.0], "assist"), ([0.0, 0.1, 0.0], "assist"), ([0.3, 0.0, 0.0], "braked")):
        _, rolled, _ = walk(command, walk_settings(mode), steps=300)
        assert rolled == pytest.approx(np.zeros_like(rolled)), (command, mode)
    with pytest.raises(ValueError):
        walk_settings("rolling")


def test_stopped_after_walking_the_wheels_roll_back_against_a_drift_forward_at_most_their_speed(robot):
    """A robot whose odometry says it rolls forward, stopped after walking forward: for
    ``hold.after_s`` (1 s) the braked wheels stay, then they roll back together (both the same
    way, against the drift), at most ``wheels.speed_m_s``, beside the policy being asked
    back; with ``braked`` they stay."""
    from whleaper.walking.walker import LegOdometry, Walker, WalkSettings, walk_settings
    q = stand_pose(robot)
    sign = np.array([robot.legs[side].wheel_forward_sign for side in ("left", "right")])
    dq = np.zeros(10)
    dq[[robot.legs[s].wheel_idx for s in ("left", "right")]] = 1.0
    assert LegOdometry(robot).update((1, 0, 0, 0), np.zeros(3), q, dq)[0] > 0.05  # rolling forward
    cap = WalkSettings().wheels.speed_m_s
    for mode in ("steer", "braked"):
        policy = random_policy(scale=0.0)
        policy.meta["tracking_loops"] = True
        walker = Walker(robot, policy, settings=walk_settings(mode))
        walker.start_policy(0.0, q)
        t = 0.0
        walker.tick(t, (1, 0, 0, 0), np.zeros(3), q, dq, np.array([0.2, 0.0, 0.0]))  # walks
        braked = walker.wheel_hold.copy()
        speeds, moved = [], []
        for _ in range(300):  # stopped
            t = round(t + POLICY_DT_S, 6)
            walker.tick(t, (1, 0, 0, 0), np.zeros(3), q, dq, np.zeros(3))
            speeds.append(0.0 if walker.forward_speed is None else walker.forward_speed.speed)
            moved.append(float(np.abs(walker.wheel_hold - braked).max()))
        wait = round(WalkSettings().hold.after_s / POLICY_DT_S)
        assert max(moved[:wait - 1]) == 0.0  # they wait while the base stops over its feet
        rolled = (walker.wheel_hold - braked) * sign
        assert walker.policy_command[0] < -0.1  # the policy is asked back either way
        if mode == "braked":
            assert rolled == pytest.approx([0.0, 0.0]) and walker.forward_speed is None
            continue
        assert rolled[0] == pytest.approx(rolled[1]) and rolled[0] < -1.0  # back, together
        assert min(speeds) >= -cap - 1e-12 and speeds[-1] == pytest.approx(-cap)


def test_a_sideways_policy_trained_with_the_wheels_holding_its_speed_gets_that_hold(robot):
    """A sideways policy with ``wheel_speed_hold`` in its metadata, the encoders saying both wheels
    roll forward at 1 rad/s (the leg odometry: 0.09 m/s forward): once the odometry has a gait
    period, both brakes roll back, together; without that metadata they stay where they were."""
    from whleaper.walking.walker import Walker
    q = stand_pose(robot)
    joints = LegJoints.for_robot(robot)
    dq = np.zeros(10)
    dq[joints.wheels] = 1.0
    for held in (True, False):
        walker = Walker(robot, constant_policy(0.0), sideways=constant_policy(0.0, role="sideways", wheel_speed_hold=held))
        walker.start_policy(0.0, q)
        braked = walker.wheel_hold.copy()
        for k in range(60):
            q_des, _, _ = walker.tick(0.02 * k, (1, 0, 0, 0), np.zeros(3), q, dq, np.array([0.0, 0.1, 0.0]))
        assert walker.active == "sideways"
        moved = walker.wheel_hold - braked
        if held:
            assert walker.odometry.velocity[0] == pytest.approx(0.09, abs=0.005)
            assert moved[0] < -0.02 and moved[0] == pytest.approx(moved[1])
            assert q_des[joints.wheels] == pytest.approx(walker.wheel_hold)
        else:
            assert moved == pytest.approx([0.0, 0.0])


def test_a_sideways_policy_of_another_reference_gait_is_refused(robot):
    from whleaper.walking.walker import Walker
    with pytest.raises(ValueError, match="swing_lift_m"):
        Walker(robot, constant_policy(0.0), sideways=constant_policy(0.0, swing_lift_m=0.02, role="sideways"))


def test_a_sideways_policy_on_a_faster_gait_clock_steps_at_its_period_and_hands_over_between_two_swings(robot):
    """A sideways policy trained on a 0.48 s gait period (``gait_period_s`` in its metadata) beside
    a walking one on 0.6 s: the shared clock counts gait cycles, so the sideways command asked
    mid-swing goes to it at the walking gait's touch-down (0.6 s); from there its reference swings
    a foot every 0.24 s (the right foot up by the full lift at mid-swing, 0.72 s, down at 0.84 s)
    and its observation's phase turns at its period; a forward command goes back to the walking
    policy at the sideways gait's touch-down (1.08 s), whose next touch-down comes 0.3 s later. A
    period that is not a whole number of policy steps a half is refused."""
    from whleaper.walking.walker import Walker
    seen = []

    class Recording(MlpPolicy):
        def __call__(self, obs):
            seen.append((self.meta.get("role", "walk"), np.array(obs)))
            return super().__call__(obs)

    def recording(roll: float, **meta) -> MlpPolicy:
        p = constant_policy(roll, **meta)
        return Recording(p.weights, p.obs_mean, np.ones(OBS_SIZE), p.clip_obs, p.meta)

    walker = Walker(robot, recording(0.0), sideways=recording(0.3, role="sideways", gait_period_s=0.48))
    joints = LegJoints.for_robot(robot)
    q = stand_pose(robot)
    walker.start_policy(0.0, q)
    knee_r = joints.legs[7]
    acted = {}
    t = 0.0
    while t < 1.7:
        cmd = (0.2, 0.0, 0.0) if t >= 0.9 else (0.0, 0.1 if t >= 0.47 else 0.0, 0.0)
        q_des, _, _ = walker.tick(round(t, 6), (1, 0, 0, 0), np.zeros(3), q, np.zeros(10), np.asarray(cmd, float))
        acted[round(t, 3)] = (walker.active, q_des[knee_r] - q[knee_r])
        t += POLICY_DT_S
    took = min(k for k, (who, _) in acted.items() if who == "sideways")
    back = min(k for k, (who, _) in acted.items() if k > 0.9 and who == "walk")
    assert took == pytest.approx(0.6, abs=1e-6) and back == pytest.approx(1.08, abs=1e-6) and walker.handovers == 2
    full = reference_offsets(joints, 0.12, SWING_LIFT_M, None, 1.0, 0.48)[7]  # the knee's at mid-swing
    assert full > 0.1
    assert acted[0.72][1] == pytest.approx(full, abs=1e-9)  # mid-swing of the right foot, 0.12 s after 0.6
    assert abs(acted[0.84][1]) < 1e-9 and abs(acted[1.08][1]) < 1e-9  # touch-downs, both feet down
    sideways_obs = [obs for who, obs in seen if who == "sideways"]
    assert len(sideways_obs) == 24  # 0.6 to 1.06 s
    phases = np.unwrap([math.atan2(o[39], o[40]) for o in sideways_obs])
    assert np.diff(phases) == pytest.approx(2 * math.pi * POLICY_DT_S / 0.48, abs=1e-9)  # its own period
    assert sideways_obs[0][39:41] == pytest.approx([0.0, 1.0], abs=1e-9)  # a whole cycle in at 0.6 s
    walk_after = [obs for who, obs in seen if who == "walk"][-30:]
    assert np.diff(np.unwrap([math.atan2(o[39], o[40]) for o in walk_after])) == pytest.approx(
        2 * math.pi * POLICY_DT_S / GAIT_PERIOD_S, abs=1e-9)
    assert abs(acted[1.38][1]) < 1e-9 and acted[1.24][1] == pytest.approx(
        reference_offsets(joints, 0.16, SWING_LIFT_M)[7], abs=1e-9)  # the walking gait's swing, 0.3 s long
    for bad in (0.5, 0.3, "0.48", True):
        with pytest.raises(PolicyFileError, match="gait_period_s"):
            Walker(robot, constant_policy(0.0), sideways=constant_policy(0.3, role="sideways", gait_period_s=bad))


def test_stopped_after_walking_the_policy_is_asked_back_against_its_drift_but_not_before_walking(robot):
    """A robot whose odometry says it rolls forward (both wheels turning), asked to stand:
    before any walk it is asked exactly that (stepping in place, no loop); after a forward
    command and then a stop it is asked to stand for ``hold.after_s`` (1 s: asked back at once
    while still going forward, the base tips forward), then to walk backwards: the hold PI's
    proportional part (1.0 × the speed) growing with the integral to at most 0.15 m/s; never
    sideways; a sideways command is the teleop's and ends the hold."""
    from whleaper.walking.walker import LegOdometry, WalkSettings
    walker, q = looped_walker(robot)
    dq = np.zeros(10)
    dq[[robot.legs[s].wheel_idx for s in ("left", "right")]] = 1.0
    v = LegOdometry(robot).update((1, 0, 0, 0), np.zeros(3), q, dq)[0]
    assert v > 0.05  # rolling forward
    window = round(GAIT_PERIOD_S / POLICY_DT_S)
    t = 0.0
    for _ in range(3 * window):  # stepping in place before walking: the policy as trained
        walker.tick(t, (1, 0, 0, 0), np.zeros(3), q, dq, np.zeros(3))
        assert walker.policy_command == pytest.approx([0.0, 0.0, 0.0])
        t = round(t + POLICY_DT_S, 6)
    walker.tick(t, (1, 0, 0, 0), np.zeros(3), q, dq, np.array([0.2, 0.0, 0.0]))  # walks
    t = round(t + POLICY_DT_S, 6)
    asked = []
    for _ in range(300):  # stopped
        walker.tick(t, (1, 0, 0, 0), np.zeros(3), q, dq, np.zeros(3))
        asked.append(walker.policy_command.copy())
        t = round(t + POLICY_DT_S, 6)
    asked = np.array(asked)
    s = WalkSettings()
    wait = round(s.hold.after_s / POLICY_DT_S)
    assert wait == 50 and np.all(asked[:wait] == 0.0)  # standing still asked while it stops over its feet
    assert asked[wait, 0] == pytest.approx(-(s.hold.kp + s.hold.ki * POLICY_DT_S) * v, rel=0.05)
    assert asked[-1, 0] == pytest.approx(-s.hold.max_m_s, abs=1e-3) and asked[:, 0].min() >= -s.hold.max_m_s - 1e-12
    assert np.all(asked[:, 1:] == 0.0)
    walker.tick(t, (1, 0, 0, 0), np.zeros(3), q, dq, np.array([0.0, 0.1, 0.0]))
    assert walker.policy_command == pytest.approx([0.0, 0.1, 0.0])
    walker.tick(round(t + POLICY_DT_S, 6), (1, 0, 0, 0), np.zeros(3), q, dq, np.zeros(3))
    assert walker.policy_command == pytest.approx([0.0, 0.0, 0.0])  # sideways ended the hold


def test_leg_odometry_follows_the_simulated_base_velocity_while_the_policy_walks():
    """The committed policy walking at 0.3 m/s in the training environment (pybullet, no
    randomisation): the odometry's forward and lateral speed (median over a gait period) against
    pybullet's base velocity averaged over the same period, from 2 s to 10 s: bias under
    0.03 m/s and RMS error under 0.05 m/s."""
    import pybullet

    from training.walk_env import WalkEnv
    from whleaper.walking.walker import LegOdometry
    policy = MlpPolicy.load(POLICIES_DIR / "walk_10dof.npz")
    env = WalkEnv(seed=3, randomize=False, command=(0.3, 0.0, 0.0), reference_lift_m=policy.meta["swing_lift_m"],
                  reference_stride=True)
    obs, _ = env.reset()
    odometry = LegOdometry(env.robot)
    window = round(GAIT_PERIOD_S / POLICY_DT_S)
    truth, errors = [], []
    for k in range(500):
        obs, _, fallen, _, _ = env.step(policy(obs))
        assert not fallen
        s = env.sensors
        v = odometry.update(s.quat_wxyz, s.gyro, s.q, s.dq)
        lin, _ = pybullet.getBaseVelocity(env.world.body, physicsClientId=env.world.client)
        _, orn = pybullet.getBasePositionAndOrientation(env.world.body, physicsClientId=env.world.client)
        yaw = pybullet.getEulerFromQuaternion(orn)[2]
        truth.append((math.cos(yaw) * lin[0] + math.sin(yaw) * lin[1], -math.sin(yaw) * lin[0] + math.cos(yaw) * lin[1]))
        if k >= 100:
            errors.append(v - np.mean(truth[-window:], axis=0))
    env.close()
    errors = np.array(errors)
    assert np.mean(truth[100:], axis=0)[0] > 0.1  # it does walk forward
    assert np.all(np.abs(errors.mean(axis=0)) < 0.03), errors.mean(axis=0)
    assert np.all(np.sqrt((errors ** 2).mean(axis=0)) < 0.05), np.sqrt((errors ** 2).mean(axis=0))
