"""LQR balancing on the nonlinear WIP, and the gain schedule against exact Riccati solves."""

import math

import numpy as np
import pytest
from conftest import leg_pose

from whleaper.control import wip
from whleaper.control.lqr import GainSchedule, LqrWeights, forward_gain
from whleaper.control.pendulum import equivalent_pendulum

DT = 1e-3
TORQUE_LIMIT = 2 * 18.0  # both wheel motors at peak

POSES = {"shallowest": (0, 0), "nominal": (-30, 60), "deepest": (-60, 120)}


@pytest.fixture(scope="module")
def schedule(robot):
    return GainSchedule.for_robot(robot, LqrWeights(), DT)


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("x0", [[0.0, 0.0, 0.3, 0.0], [1.0, 0.0, 0.0, 0.0]], ids=["tilt_0.3rad", "position_1m"])
def test_lqr_settles_within_3s_without_exceeding_wheel_torque(robot, pose, x0):
    params = wip.WipParameters.from_pendulum(equivalent_pendulum(robot, leg_pose(robot, *POSES[pose])))
    k = forward_gain(params, LqrWeights(), DT)
    traj = wip.simulate(params, x0, lambda t, s: -float(k @ s), 4.0, DT, torque_limit=TORQUE_LIMIT)
    after = traj.t >= 3.0
    assert np.all(np.abs(traj.state[after, 2]) < 0.01), "tilt not within 0.01 rad after 3 s"
    assert np.all(np.abs(traj.state[after, 0]) < 0.02), "position not within 2 cm after 3 s"
    # The commanded torque itself (before the clamp) stays within both motors' peak.
    assert np.max(np.abs(traj.torque)) <= TORQUE_LIMIT


def test_closed_loop_is_stable_over_the_schedule(schedule):
    params = schedule.base
    for l_p in schedule.l_grid[::4]:
        for i_p in schedule.i_grid[::3]:
            p = wip.WipParameters(params.m_w, params.I_w, params.R, params.m_p, i_p, l_p)
            ad, bd = wip.discretize(*wip.linearize(p), DT)
            k = forward_gain(p, LqrWeights(), DT)
            assert max(abs(np.linalg.eigvals(ad - bd @ k[None, :]))) < 1.0


@pytest.mark.slow
def test_scheduled_gain_is_within_2_percent_of_exact_over_the_pose_range(robot, schedule, rng):
    poses = [robot.random_positions(rng) for _ in range(300)]
    poses += [np.where(np.isfinite(robot.lower_rad), robot.lower_rad, 0.0),
              np.where(np.isfinite(robot.upper_rad), robot.upper_rad, 0.0),
              leg_pose(robot, 0, 0), leg_pose(robot, -60, 120), leg_pose(robot, -60, 0, hip_roll_deg=-20)]
    worst = 0.0
    for qj in poses:
        ep = equivalent_pendulum(robot, qj)
        params = wip.WipParameters.from_pendulum(ep)
        assert schedule.lookup(ep.l_p, ep.I_p, params.yaw_input_gain).in_range
        worst = max(worst, schedule.relative_error(params))
    assert worst < 0.02


def test_lookup_outside_the_table_is_clamped_flagged_and_counted(schedule):
    before = schedule.lookups_out_of_range
    gain = schedule.lookup(5.0, 0.15, 6.0)
    assert not gain.in_range
    assert schedule.lookups_out_of_range == before + 1
    assert np.all(np.isfinite(gain.k_forward))


@pytest.mark.slow
def test_slope_gains_hold_the_robot_still_on_a_15_degree_slope(robot):
    slope = math.radians(15)
    params = wip.WipParameters.from_pendulum(equivalent_pendulum(robot, leg_pose(robot, -30, 60)))
    sched = GainSchedule.for_robot(robot, LqrWeights(), DT, slope_rad=slope, samples=300)
    ep = equivalent_pendulum(robot, leg_pose(robot, -30, 60))
    g = sched.lookup(ep.l_p, ep.I_p, params.yaw_input_gain)
    x_ref = np.array([0.0, 0.0, g.theta_eq_rad, 0.0])
    traj = wip.simulate(params, [0.3, 0.0, 0.0, 0.0], lambda t, s: g.torque_eq_nm - float(g.k_forward @ (s - x_ref)),
                        5.0, DT, slope_rad=slope, torque_limit=TORQUE_LIMIT)
    assert abs(traj.state[-1, 0]) < 0.01
    assert traj.state[-1, 2] == pytest.approx(g.theta_eq_rad, abs=1e-3)
    assert traj.applied[-1] == pytest.approx(g.torque_eq_nm, rel=1e-2)
