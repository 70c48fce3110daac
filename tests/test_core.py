"""The per-tick balance core closing the loop on the nonlinear WIP (signs and units end to end)."""

import math

import numpy as np
import pytest
from conftest import leg_pose

from whleaper.control import wip
from whleaper.control.core import BalanceCore
from whleaper.control.ik import PoseCommand
from whleaper.control.pendulum import equivalent_pendulum
from whleaper.errors import InvalidInputError, NonFiniteInputError, ShapeMismatchError

DT = 1e-3


@pytest.fixture(scope="module")
def core(robot):
    return BalanceCore(robot)


def _sensors(robot, qj_legs, offset, state):
    """IMU and encoders of a robot whose pendulum is in WIP state [x, ẋ, θ, θ̇] (legs fixed)."""
    x, xd, th, thd = state
    beta, betad = th - offset, thd
    quat = np.array([math.cos(beta / 2), 0.0, math.sin(beta / 2), 0.0])
    qj, dqj = qj_legs.copy(), np.zeros(robot.num_joints)
    for side in ("left", "right"):
        hp, kn = qj[robot.joint_index(f"{side}_hip_pitch")], qj[robot.joint_index(f"{side}_knee")]
        w = robot.joint_index(f"{side}_wheel")
        qj[w], dqj[w] = x / 0.09 - (beta + hp + kn), xd / 0.09 - betad
    return quat, np.array([0.0, betad, 0.0]), qj, dqj


@pytest.mark.parametrize("x0", [[0.0, 0.0, 0.15, 0.0], [0.5, 0.0, 0.0, 0.0]], ids=["tilt", "position"])
def test_core_balances_the_nonlinear_pendulum_from_its_own_sensor_readings(robot, core, x0):
    qj = leg_pose(robot, -30, 60)
    ep = equivalent_pendulum(robot, qj)
    params = wip.WipParameters.from_pendulum(ep)
    core.reset()
    pose = PoseCommand(base_height_m=0.52)
    state = np.array(x0, float)
    core.estimator.reset(x_m=state[0])
    step = wip.symbolic().rk4_period
    worst_torque = 0.0
    for k in range(3000):
        out = core.tick(k * DT, *_sensors(robot, qj, ep.tilt_offset_rad, state), pose)
        total = sum(out.wheel_torque_nm)
        worst_torque = max(worst_torque, max(abs(m) for m in out.wheel_torque_nm))
        state = np.array(step(state, total, params.vector(), 0.0, DT)).ravel()
    assert abs(state[2]) < 0.01 and abs(state[0]) < 0.02
    assert worst_torque <= 18.0


def test_core_drives_at_the_commanded_speed(robot, core):
    qj = leg_pose(robot, -30, 60)
    ep = equivalent_pendulum(robot, qj)
    params = wip.WipParameters.from_pendulum(ep)
    core.reset()
    core.estimator.reset()
    state = np.zeros(4)
    step = wip.symbolic().rk4_period
    for k in range(4000):
        out = core.tick(k * DT, *_sensors(robot, qj, ep.tilt_offset_rad, state), PoseCommand(), speed_m_s=0.5)
        state = np.array(step(state, sum(out.wheel_torque_nm), params.vector(), 0.0, DT)).ravel()
    assert state[1] == pytest.approx(0.5, abs=0.02)
    assert state[0] == pytest.approx(0.5 * 4.0, abs=0.1)


def test_core_outputs_respect_joint_ranges_and_torque_limits_whatever_is_asked(robot, core):
    quat, gyro, qj, dqj = _sensors(robot, leg_pose(robot, -30, 60), 0.0, [0.0, 0.0, 0.4, 5.0])
    core.reset()
    for k in range(50):
        out = core.tick(k * DT, quat, gyro, qj, dqj, PoseCommand(base_height_m=2.0, leg_split_m=3.0, base_twist_rad=1.0),
                        speed_m_s=100.0, yaw_rate_rad_s=-100.0)
        legs = [i for i in range(robot.num_joints) if not robot.joint_names[i].endswith("wheel")]
        assert np.all(out.q_des[legs] >= robot.lower_rad[legs]) and np.all(out.q_des[legs] <= robot.upper_rad[legs])
        assert np.all(np.abs(out.tau_ff) <= robot.effort_nm)


def test_core_rejects_bad_sensor_data_with_typed_errors(robot, core):
    quat, gyro, qj, dqj = _sensors(robot, leg_pose(robot, -30, 60), 0.0, np.zeros(4))
    core.reset()
    bad_q = qj.copy()
    bad_q[2] = np.nan
    with pytest.raises(NonFiniteInputError):
        core.tick(0.0, quat, gyro, bad_q, dqj, PoseCommand())
    with pytest.raises(ShapeMismatchError):
        core.tick(0.0, quat[:3], gyro, qj, dqj, PoseCommand())
    with pytest.raises(NonFiniteInputError):
        core.tick(0.0, quat, gyro, qj, dqj, PoseCommand(), speed_m_s=math.nan)
    with pytest.raises(InvalidInputError, match="PoseCommand"):
        core.tick(0.0, quat, gyro, qj, dqj, {"base_height_m": 0.5})
    out = core.tick(0.001, quat, gyro, qj, dqj, PoseCommand())  # still works afterwards
    assert np.all(np.isfinite(out.tau_ff))
    with pytest.raises(InvalidInputError, match="not after"):  # a stale or reordered message
        core.tick(0.0005, quat, gyro, qj, dqj, PoseCommand())


def test_core_runs_on_another_wheeled_biped(robot):
    """Upkie (2-DOF legs): the same tick, given only its URDF and wheel joint names."""
    from pathlib import Path

    import upkie_description

    from whleaper.model.robot import RobotConfig, RobotModel
    upkie = RobotModel(RobotConfig(Path(upkie_description.URDF_PATH), ("left_wheel", "right_wheel")))
    core = BalanceCore(upkie)
    qj = upkie.joint_vector({"left_hip": -0.4, "right_hip": 0.4, "left_knee": 0.8, "right_knee": -0.8})
    out = core.tick(0.0, [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0], qj, np.zeros(upkie.num_joints),
                    PoseCommand(base_height_m=0.45))
    assert np.all(np.isfinite(out.tau_ff)) and np.all(np.abs(out.tau_ff) <= upkie.effort_nm)
    assert 0.0 < out.state.pendulum.l_p < 0.5


def test_held_pose_skips_the_converged_ik_and_commands_the_same_angles(robot):
    core = BalanceCore(robot)
    quat, gyro, qj, dqj = _sensors(robot, leg_pose(robot, -30, 60), 0.0, np.zeros(4))
    pose = PoseCommand(base_height_m=0.47, leg_split_m=0.05)
    outputs = [core.tick(k * DT, quat, gyro, qj, dqj, pose).q_des for k in range(60)]
    solves = core.ik.solves
    later = [core.tick((60 + k) * DT, quat, gyro, qj, dqj, pose).q_des for k in range(20)]
    assert core.ik.solves == solves  # converged: no further QP
    np.testing.assert_allclose(later[-1], outputs[-1], atol=1e-12)
    new_pose = PoseCommand(base_height_m=0.50, leg_split_m=0.05)
    core.tick(1.0, quat, gyro, qj, dqj, new_pose)
    assert core.ik.solves == solves + 1  # a new command wakes the IK up


def test_core_converges_to_the_camber_aware_pose_of_solve_pose(robot):
    core = BalanceCore(robot)
    quat, gyro, qj, dqj = _sensors(robot, leg_pose(robot, -30, 60), 0.0, np.zeros(4))
    pose = PoseCommand(base_height_m=0.48, leg_split_m=0.30)
    for k in range(300):
        out = core.tick(k * DT, quat, gyro, qj, dqj, pose)
    from whleaper.control.ik import LegIK
    reference = LegIK(robot, posture=core.ik.posture).solve_pose(pose)
    expected = np.concatenate([reference[s].q for s in ("left", "right")])
    np.testing.assert_allclose(out.q_des[core._leg_idx], expected, atol=1e-6)
    assert core.state.ik_converged  # and then it stops solving
