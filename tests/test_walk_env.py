"""The training environment (training/walk_env.py, gymnasium over pybullet): its gait clock, its
fall, its command curriculum and its reward terms."""

import math

import numpy as np
import pytest

from whleaper.walking.policy import (
    ACTION_SCALE_RAD,
    ACTION_SIZE,
    GAIT_PERIOD_S,
    OBS_SIZE,
    POLICY_DT_S,
    PolicyFileError,
    gravity_in_base,
    reference_offsets,
)


def test_the_training_environment_runs_its_gait_clock_at_its_period():
    """``gait_period_s`` 0.48: the environment's phase, reference and mean-speed window follow
    that period (a swing 0.24 s long; the window 24 steps and one), and one that is not a whole
    number of policy steps a half is refused."""
    from training.walk_env import WalkEnv
    env = WalkEnv(seed=2, randomize=False, command=(0.0, 0.1, 0.0), reference_lift_m=0.04, reference_stride=True,
                  gait_period_s=0.48)
    obs, _ = env.reset(seed=2)
    assert env.positions.maxlen == 25
    for k in range(30):
        phase = env.phase_t
        assert obs[39] == pytest.approx(math.sin(2 * math.pi * k * POLICY_DT_S / 0.48), abs=1e-6)
        obs, *_ = env.step(np.zeros(ACTION_SIZE))
        assert env.reference == pytest.approx(reference_offsets(env.joints, phase, 0.04, (0.0, 0.1, 0.0), 1.0, 0.48),
                                              abs=1e-12)
    env.close()
    with pytest.raises(PolicyFileError, match="gait_period_s"):
        WalkEnv(gait_period_s=0.5)


def test_training_environment_steps_observes_and_ends_on_a_fall():
    from training.walk_env import WalkEnv
    env = WalkEnv(seed=3)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (OBS_SIZE,) and np.all(np.isfinite(obs))
    assert obs[0:3] == pytest.approx(gravity_in_base(env.sensors.quat_wxyz), abs=1e-6)
    total, fell_at = 0.0, None
    for k in range(250):  # 5 s: braked on round wheels without a policy, it falls
        obs, reward, terminated, truncated, info = env.step(np.zeros(ACTION_SIZE))
        assert np.isfinite(reward) and not truncated
        total += reward
        if terminated:
            fell_at = k
            break
    assert fell_at is not None and info["fallen"] and env.reward_terms["termination"] == 1.0
    env.close()


def test_the_sideways_curriculum_draws_pure_lateral_commands_in_its_share_and_none_without_hip_roll():
    from training.walk_env import WalkEnv
    env = WalkEnv(seed=5, lateral_share=0.5)
    drawn = np.array([env._draw_command() for _ in range(2000)])
    env.close()
    sideways = (drawn[:, 0] == 0) & (drawn[:, 2] == 0) & (drawn[:, 1] != 0)
    assert np.all((np.abs(drawn[sideways, 1]) >= 0.05) & (np.abs(drawn[sideways, 1]) <= 0.15))
    assert 0.35 < sideways.mean() < 0.45  # half of the four fifths that are not standing
    assert 0.4 < np.mean(drawn[sideways, 1] > 0) < 0.6  # either way
    locked = WalkEnv(seed=5, locked=("hip_roll",), lateral_share=1.0)
    assert not np.any([locked._draw_command()[1] for _ in range(200)])
    locked.close()
    with pytest.raises(ValueError, match="lateral_share"):
        WalkEnv(lateral_share=1.5)
    turning = WalkEnv(seed=5, lateral_share=1.0, lateral_yaw_rad_s=0.3)
    drawn = np.array([turning._draw_command() for _ in range(500)])
    turning.close()
    sideways = drawn[:, 1] != 0
    assert np.all(drawn[sideways, 0] == 0) and np.all(np.abs(drawn[sideways, 2]) <= 0.3)
    assert np.std(drawn[sideways, 2]) > 0.1  # uniform over ±0.3 rad/s: 0.17
    faster = WalkEnv(seed=5, lateral_share=1.0, lateral_speed_m_s=(0.1, 0.15))
    drawn = np.array([faster._draw_command() for _ in range(500)])
    faster.close()
    speeds = np.abs(drawn[drawn[:, 1] != 0, 1])
    assert speeds.min() >= 0.1 and speeds.max() <= 0.15 and np.mean(speeds) == pytest.approx(0.125, abs=0.01)
    for bad in ((0.0, 0.1), (0.12, 0.1), (0.1, 0.3)):  # beyond 0.15 m/s the controller would clip the command
        with pytest.raises(ValueError, match="lateral_speed_m_s"):
            WalkEnv(lateral_share=1.0, lateral_speed_m_s=bad)
    for side, sign in (("left", 1.0), ("right", -1.0)):  # one way only: the other is the mirror image's
        one_way = WalkEnv(seed=5, lateral_share=1.0, lateral_side=side)
        drawn = np.array([one_way._draw_command() for _ in range(300)])
        one_way.close()
        lateral = drawn[drawn[:, 1] != 0, 1]
        assert len(lateral) > 200 and np.all(sign * lateral >= 0.05)
    with pytest.raises(ValueError, match="lateral_side"):
        WalkEnv(lateral_share=1.0, lateral_side="up")


def test_the_lateral_tracking_term_weighs_a_missed_sideways_command_harder_than_track_lin():
    """Standing still when asked 0.1 m/s to the left: ``track_lin`` keeps about 82 % of its
    reward, ``track_lat`` about 37 % (off by default: the committed policies' rewards unchanged)."""
    from training.walk_env import WEIGHTS, WalkEnv
    assert WEIGHTS["track_lat"] == 0.0
    env = WalkEnv(seed=2, randomize=False, command=(0.0, 0.1, 0.0))
    env.reset(seed=2)
    env.step(np.zeros(ACTION_SIZE))  # held at the start: the base barely moves
    terms = env.reward_terms
    env.close()
    assert terms["track_lat"] == pytest.approx(math.exp(-1.0), abs=0.08)
    assert terms["track_lin"] == pytest.approx(math.exp(-0.2), abs=0.03)


def test_the_heading_term_rewards_holding_the_heading_the_command_turns_and_drops_for_a_drifted_base():
    """Asked to walk sideways without turning, a base turned 0.3 rad from where it pointed keeps
    about 17 % of ``heading``; asked to turn at 0.5 rad/s, the reference turns with it (off by
    default: the committed policies' rewards unchanged)."""
    import pybullet

    from training.walk_env import WEIGHTS, WalkEnv
    assert WEIGHTS["heading"] == 0.0
    env = WalkEnv(seed=2, randomize=False, command=(0.0, 0.1, 0.0))
    env.reset(seed=2)
    env.step(np.zeros(ACTION_SIZE))
    assert env.reward_terms["heading"] > 0.95  # on its heading
    w = env.world
    pos, orn = pybullet.getBasePositionAndOrientation(w.body, physicsClientId=w.client)
    yaw = pybullet.getEulerFromQuaternion(orn)[2]
    pybullet.resetBasePositionAndOrientation(w.body, pos, pybullet.getQuaternionFromEuler((0.0, 0.0, yaw + 0.3)),
                                             physicsClientId=w.client)
    env.step(np.zeros(ACTION_SIZE))
    assert env.reward_terms["heading"] == pytest.approx(math.exp(-0.09 / 0.05), abs=0.05)
    env.close()
    turning = WalkEnv(seed=2, randomize=False, command=(0.0, 0.0, 0.5))
    turning.reset(seed=2)
    turning.step(np.zeros(ACTION_SIZE))
    ref0 = turning.heading_ref
    for _ in range(10):
        turning.step(np.zeros(ACTION_SIZE))
    turning.close()
    assert turning.heading_ref - ref0 == pytest.approx(0.5 * 10 * POLICY_DT_S)


def test_the_training_environment_strides_sideways_with_its_lateral_stride_gain():
    """Asked 0.1 m/s to the left with the striding reference and ``lateral_stride_gain`` 1.6, the
    environment's reference (which the actions are added to, and imitation rewards) is the
    library's with that gain; a gain out of [0.5, 3] is refused."""
    from training.walk_env import WalkEnv
    env = WalkEnv(seed=2, randomize=False, command=(0.0, 0.1, 0.0), reference_lift_m=0.04, reference_stride=True,
                  lateral_stride_gain=1.6)
    env.reset(seed=2)
    widths = []
    for _ in range(8):
        phase = env.phase_t
        env.step(np.zeros(ACTION_SIZE))
        assert env.reference == pytest.approx(reference_offsets(env.joints, phase, 0.04, (0.0, 0.1, 0.0), 1.6), abs=1e-12)
        widths.append(np.abs(env.reference - reference_offsets(env.joints, phase, 0.04, (0.0, 0.1, 0.0))).max())
    env.close()
    assert max(widths) > 0.015
    with pytest.raises(PolicyFileError, match="lateral_stride_gain"):
        WalkEnv(lateral_stride_gain=0.1)


def test_the_imitation_term_rewards_legs_on_the_reference_gait_and_drops_for_legs_off_it():
    """Standing still on the reference gait's own pose (no lift) keeps ``imitation`` near 1; with
    the 4 cm lift asked and the legs held straight, the swing knee is 2δ ≈ 0.4 rad off it at
    mid-swing and the term drops under a third (off by default)."""
    from training.walk_env import WEIGHTS, WalkEnv
    assert WEIGHTS["imitation"] == 0.0
    env = WalkEnv(seed=1, randomize=False, command=(0.0, 0.0, 0.0))
    env.reset(seed=1)
    env.step(np.zeros(ACTION_SIZE))
    assert env.reward_terms["imitation"] > 0.9
    env.close()
    lifted = WalkEnv(seed=1, randomize=False, command=(0.0, 0.0, 0.0), reference_lift_m=0.04)
    lifted.reset(seed=1)
    cancel = np.zeros(ACTION_SIZE)
    dips = []
    for _ in range(15):  # through the first swing (0.3 s), the actions cancelling the lift
        ref = reference_offsets(lifted.joints, lifted.phase_t, 0.04)
        cancel[:8] = -ref / ACTION_SCALE_RAD
        lifted.step(cancel)
        dips.append(lifted.reward_terms["imitation"])
    lifted.close()
    assert min(dips) < 0.33


def test_a_narrow_swing_kernel_stops_paying_a_wheel_left_on_the_ground():
    """The swing foot's height term against the reference's 4 cm half sine: a wheel kept on the
    ground through the first swing (the actions cancelling the lift) still earns
    exp(-(4/5)^2) = 53 % of it at the top on the default 5 cm kernel, and under 5 % on a 2 cm one
    (``swing_kernel_m``); a width outside (0, 0.2] m is refused."""
    from training.walk_env import SWING_KERNEL_M, WalkEnv
    assert SWING_KERNEL_M == 0.05
    lows = {}
    for width in (0.05, 0.02):
        env = WalkEnv(seed=1, randomize=False, command=(0.0, 0.0, 0.0), reference_lift_m=0.04,
                      weights={"swing_height": 1.0}, swing_kernel_m=width)
        env.reset(seed=1)
        cancel = np.zeros(ACTION_SIZE)
        terms = []
        for _ in range(15):
            cancel[:8] = -reference_offsets(env.joints, env.phase_t, 0.04) / ACTION_SCALE_RAD
            env.step(cancel)
            terms.append(env.reward_terms["swing_height"])
        env.close()
        lows[width] = min(terms)
    assert lows[0.05] == pytest.approx(math.exp(-(0.04 / 0.05) ** 2), abs=0.12)
    assert lows[0.02] < 0.05
    with pytest.raises(ValueError, match="swing_kernel_m"):
        WalkEnv(swing_kernel_m=0.0)


def test_a_narrow_mean_speed_kernel_pays_the_last_fifth_of_a_sideways_command_and_costs_a_creep():
    """``track_mean`` on its default 0.1 m/s kernel keeps 96 % of the term for a sideways gait
    going 0.08 m/s of the 0.1 asked (a sideways gait short of its command) and 78 % for one
    creeping forward 0.05 m/s at the asked speed; on a 0.05 m/s kernel (``mean_kernel_m_s``) 85 %
    and 37 %. In the environment the same base trajectory scores the narrow kernel's term as the
    wide one's to the fourth power (the kernels' variances' ratio); a width outside [0.02, 0.5] m/s
    is refused."""
    from training.walk_env import MEAN_KERNEL_M_S, WalkEnv, mean_tracking
    assert MEAN_KERNEL_M_S == 0.1
    cmd = (0.0, 0.1, 0.0)
    assert mean_tracking(cmd, (0.0, 0.08)) == pytest.approx(0.96, abs=0.005)
    assert mean_tracking(cmd, (0.05, 0.1)) == pytest.approx(0.78, abs=0.005)
    assert mean_tracking(cmd, (0.0, 0.08), 0.05) == pytest.approx(0.85, abs=0.005)
    assert mean_tracking(cmd, (0.05, 0.1), 0.05) == pytest.approx(0.37, abs=0.005)
    runs = {}
    for width in (0.1, 0.05):
        env = WalkEnv(seed=2, randomize=False, command=cmd, weights={"track_mean": 1.0}, mean_kernel_m_s=width)
        env.reset(seed=2)
        terms = []
        for _ in range(10):
            env.step(np.zeros(ACTION_SIZE))
            terms.append(env.reward_terms["track_mean"])
        env.close()
        runs[width] = np.array(terms)
    assert 0.2 < runs[0.1].min() < 0.9  # the standing base is short of the command
    assert np.allclose(np.log(runs[0.05]), 4.0 * np.log(runs[0.1]), rtol=1e-6)
    for bad in (0.0, 0.01, 0.6, math.nan):
        with pytest.raises(ValueError, match="mean_kernel_m_s"):
            WalkEnv(mean_kernel_m_s=bad)


def test_the_period_mean_speed_rewards_going_sideways_where_the_instantaneous_one_rewards_swaying_less():
    """A stepping base sways sideways at the step rate. Going 0.1 m/s to the left as asked while
    swaying ±0.19 m/s (0.135 m/s std, a stepping sideways gait's) earns the instantaneous
    ``track_lat`` kernel 0.47, hardly more than the same sway about a 0.03 m/s mean (0.42): that
    kernel pays for swaying less, not for going sideways. Over a gait period the sway
    averages out: ``track_mean`` gives the commanded speed ≥ 0.99 and the 0.03 m/s one 0.61, and
    a forward creep of 0.07 m/s costs as much as that lateral shortfall."""
    from training.walk_env import period_mean_velocity
    period = round(GAIT_PERIOD_S / POLICY_DT_S)
    t = np.arange(10 * period + 1) * POLICY_DT_S
    sway = 0.135 * math.sqrt(2.0)  # amplitude of a sine of 0.135 m/s std at the step rate (two steps a period)

    def run(mean_lat, mean_fwd=0.0, yaw=0.3):
        v_lat = mean_lat + sway * np.sin(2.0 * math.pi * 2.0 * t / GAIT_PERIOD_S)
        lat = np.concatenate([[0.0], np.cumsum(v_lat[1:]) * POLICY_DT_S])  # lateral position in the heading frame
        fwd = mean_fwd * t
        world = np.stack([math.cos(yaw) * fwd - math.sin(yaw) * lat, math.sin(yaw) * fwd + math.cos(yaw) * lat], axis=1)
        means = np.array([period_mean_velocity(world[k - period:k + 1], yaw, POLICY_DT_S) for k in range(period, len(t))])
        inst = float(np.mean(np.exp(-(0.1 - v_lat) ** 2 / 0.01)))
        kernel = np.exp(-((0.0 - means[:, 0]) ** 2 + (0.1 - means[:, 1]) ** 2) / 0.01)
        return means, inst, float(kernel.mean())

    means, inst_asked, mean_asked = run(0.1)
    assert np.allclose(means, [0.0, 0.1], atol=0.005)  # heading frame, sway gone
    _, inst_short, mean_short = run(0.03)
    _, _, mean_creep = run(0.1, mean_fwd=0.07)
    assert inst_asked / inst_short < 1.2  # the instantaneous kernel barely tells them apart
    assert mean_asked > 0.99 and mean_short < 0.65 and mean_asked / mean_short > 1.5
    assert mean_creep == pytest.approx(mean_short, abs=0.02)
    assert np.allclose(period_mean_velocity([(1.0, 2.0)], 0.0, POLICY_DT_S), 0.0)


def test_the_training_env_scores_the_base_mean_velocity_over_the_last_gait_period():
    """No action and no reference gait, asked 0.1 m/s to the left and 0.1 rad/s to the left: the
    braked robot stands about 0.4 s (``track_mean`` and ``track_mean_yaw`` ≈ exp(−0.1²/0.01) =
    0.37, the base still), then tips back and rolls without turning (``track_mean_yaw`` stays
    0.37); ``track_mean`` follows the base's displacement over the last gait period (30 steps),
    measured here from the simulator's base position, and falls below 0.1 once it rolls back at
    more than 0.1 m/s."""
    import pybullet

    from training.walk_env import WalkEnv
    env = WalkEnv(seed=0, randomize=False, command=(0.0, 0.1, 0.1), weights={"track_mean": 1.0})
    period = round(GAIT_PERIOD_S / POLICY_DT_S)
    try:
        env.reset()
        terms, yaw_terms, xy = [], [], []
        for _ in range(2 * period):
            env.step(np.zeros(ACTION_SIZE))
            terms.append(env.reward_terms["track_mean"])
            yaw_terms.append(env.reward_terms["track_mean_yaw"])
            pos, orn = pybullet.getBasePositionAndOrientation(env.world.body, physicsClientId=env.world.client)
            xy.append((pos[0], pos[1], pybullet.getEulerFromQuaternion(orn)[2]))
    finally:
        env.close()
    assert np.mean(terms[:20]) == pytest.approx(math.exp(-1.0), abs=0.04)
    assert np.allclose(yaw_terms, math.exp(-1.0), atol=0.03)
    for k in range(period, 2 * period):
        (x0, y0, _), (x1, y1, yaw) = xy[k - period], xy[k]
        dx, dy = (x1 - x0) / GAIT_PERIOD_S, (y1 - y0) / GAIT_PERIOD_S
        v_fwd, v_lat = math.cos(yaw) * dx + math.sin(yaw) * dy, -math.sin(yaw) * dx + math.cos(yaw) * dy
        assert terms[k] == pytest.approx(math.exp(-(v_fwd ** 2 + (0.1 - v_lat) ** 2) / 0.01), abs=1e-6)
    assert terms[-1] < 0.1 and (xy[-1][0] - xy[-1 - period][0]) / GAIT_PERIOD_S < -0.1
