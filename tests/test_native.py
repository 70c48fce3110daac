"""The compiled balance tick (whleaper/control/native) against the Python tick: same outputs to 1e-9 over a
synthetic trajectory, the same errors, and it must build here (no skip)."""


import numpy as np
import pytest

from whleaper.control import native
from whleaper.control.core import BalanceCore
from whleaper.control.ik import PoseCommand
from whleaper.control.lqr import GainSchedule
from whleaper.control.synthetic import synthetic_inputs
from whleaper.errors import InvalidInputError

DT = 1e-3
TOL = 1e-9  # absolute, or relative for values above 1


@pytest.fixture(scope="module")
def module():
    return native.load(raise_errors=True)  # a failed build fails here with the compiler's message


@pytest.fixture(scope="module")
def schedule(robot):
    return GainSchedule.for_robot(robot)


def _cores(robot, schedule):
    return BalanceCore(robot, schedule, native=False), BalanceCore(robot, schedule, native=True)


def test_native_library_is_built_and_available(module):
    assert module is not None and native.available()


def test_native_model_is_the_python_model(robot, schedule, module):
    _, core = _cores(robot, schedule)
    info = core._native.native.model_info()
    model = robot.model
    assert (info["njoints"], info["nq"], info["nv"]) == (model.njoints, model.nq, model.nv)
    assert info["frame_names"] == [f.name for f in model.frames]


def _error(a, b) -> float:
    a, b = np.atleast_1d(np.asarray(a, float)), np.atleast_1d(np.asarray(b, float))
    return float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b))))


def test_native_tick_equals_the_python_tick(robot, schedule, module):
    """Over a synthetic run (squatting, splitting, rocking, driving, and from 0.5 to 0.9 s the
    left wheel spinning up to 40 rad/s without grip, which the estimators' slip guard
    discounts): every output the same to 1e-9, the same updates discounted."""
    py_core, nat_core = _cores(robot, schedule)
    held = PoseCommand(base_height_m=0.48)
    wheel = robot.joint_index("left_wheel")
    worst = {}
    for k, (t, quat, gyro, qj, dqj, pose) in enumerate(synthetic_inputs(robot, 3000, DT)):
        if k >= 2000:  # then the command is held: the IK converges and is skipped
            pose = held
        if 500 <= k < 900:
            dqj = dqj.copy()
            dqj[wheel] += min(40.0, 0.4 * (k - 500))
        a = py_core.tick(t, quat, gyro, qj, dqj, pose, speed_m_s=0.3, yaw_rate_rad_s=0.1)
        b = nat_core.tick(t, quat, gyro, qj, dqj, pose, speed_m_s=0.3, yaw_rate_rad_s=0.1)
        sa, sb, pa, pb = a.state, b.state, a.state.pendulum, b.state.pendulum
        pairs = {
            "q_des": (b.q_des, a.q_des), "tau_ff": (b.tau_ff, a.tau_ff),
            "wheel_torque": (b.wheel_torque_nm, a.wheel_torque_nm),
            "theta": (sb.theta_rad, sa.theta_rad), "theta_dot": (sb.theta_dot_rad_s, sa.theta_dot_rad_s),
            "x": (sb.x_m, sa.x_m), "x_dot": (sb.x_dot_m_s, sa.x_dot_m_s),
            "psi": (sb.psi_rad, sa.psi_rad), "psi_dot": (sb.psi_dot_rad_s, sa.psi_dot_rad_s),
            "roll_pitch_yaw": ((sb.roll_rad, sb.pitch_rad, sb.yaw_rad), (sa.roll_rad, sa.pitch_rad, sa.yaw_rad)),
            "l_p": (pb.l_p, pa.l_p), "I_p": (pb.I_p, pa.I_p), "m_p": (pb.m_p, pa.m_p),
            "tilt_offset": (pb.tilt_offset_rad, pa.tilt_offset_rad),
            "k_forward": (b.gain.k_forward, a.gain.k_forward), "k_yaw": (b.gain.k_yaw, a.gain.k_yaw),
            "gain_eq": ((b.gain.theta_eq_rad, b.gain.torque_eq_nm), (a.gain.theta_eq_rad, a.gain.torque_eq_nm)),
            "reference": (b.reference, a.reference), "ik_q": (nat_core.ik.q, py_core.ik.q),
        }
        for name, (x, y) in pairs.items():
            worst[name] = max(worst.get(name, 0.0), _error(x, y))
        assert b.gain.in_range == a.gain.in_range
        assert nat_core.state.ik_converged == py_core.state.ik_converged
    print("\nworst native-vs-Python difference:", {k: f"{v:.1e}" for k, v in worst.items()})
    assert max(worst.values()) <= TOL, worst
    assert (nat_core.ik.solves, nat_core.ik.failures) == (py_core.ik.solves, py_core.ik.failures)
    assert nat_core.estimator.slip_ticks == py_core.estimator.slip_ticks > 300  # most of the spin's 400
    assert py_core.state.ik_converged  # the held pose was reached: the last ticks skipped the QP
    assert (nat_core.x_ref, nat_core.psi_ref) == pytest.approx((py_core.x_ref, py_core.psi_ref), abs=TOL)


def test_native_tick_raises_the_python_errors(robot, schedule, module):
    quat, gyro = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
    qj, dqj = np.zeros(robot.num_joints), np.zeros(robot.num_joints)
    messages = []
    for core in _cores(robot, schedule):
        core.tick(0.01, quat, gyro, qj, dqj, PoseCommand())
        with pytest.raises(InvalidInputError, match="not after") as stale:
            core.tick(0.005, quat, gyro, qj, dqj, PoseCommand())
        with pytest.raises(InvalidInputError, match="not a unit quaternion") as bad_quat:
            core.tick(0.02, 3.0 * quat, gyro, qj, dqj, PoseCommand())
        assert isinstance(stale.value, ValueError)
        out = core.tick(0.02, quat, gyro, qj, dqj, PoseCommand())  # the state was left as it was
        messages.append((str(stale.value), str(bad_quat.value), out.state.x_m))
    assert messages[0] == messages[1]


def test_balance_core_uses_the_native_tick_when_available(robot, schedule, module):
    assert BalanceCore(robot, schedule)._native is not None
    assert BalanceCore(robot, schedule, native=False)._native is None
