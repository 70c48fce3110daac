"""State estimation on a synthetic trajectory with known truth (squatting, rocking, driving, turning)."""

import math

import numpy as np
import pinocchio as pin
import pytest

from whleaper.control.estimation import StateEstimator
from whleaper.errors import InvalidInputError, NonFiniteInputError, ShapeMismatchError

DT = 1e-3
R_WHEEL, TRACK = 0.09, 0.24


def _truth(t):
    """x, ẋ, θ, θ̇, ψ, ψ̇ and the leg angles (knee, knee rate) at time t."""
    w = 2 * math.pi
    x, xd = 0.5 * t + 0.2 * math.sin(w * 0.7 * t), 0.5 + 0.2 * w * 0.7 * math.cos(w * 0.7 * t)
    th, thd = 0.1 * math.sin(w * 1.1 * t), 0.1 * w * 1.1 * math.cos(w * 1.1 * t)
    psi, psid = 0.3 * math.sin(w * 0.3 * t), 0.3 * w * 0.3 * math.cos(w * 0.3 * t)
    knee, kneed = math.radians(60 + 30 * math.sin(w * 0.5 * t)), math.radians(30 * w * 0.5 * math.cos(w * 0.5 * t))
    return x, xd, th, thd, psi, psid, knee, kneed


def _offset_of_pendulum(robot, knee):
    """Tilt of the pendulum CoM from the base z axis (independent: a wheel-less model's CoM)."""
    model = pin.Model(robot.model)
    for leg in robot.legs.values():
        model.inertias[leg.wheel_joint_id] = pin.Inertia.Zero()
    qj = robot.joint_vector({"left_hip_pitch": -knee / 2, "right_hip_pitch": -knee / 2, "left_knee": knee, "right_knee": knee})
    q = robot.configuration(qj)
    data = model.createData()
    com = pin.centerOfMass(model, data, q)
    pin.framesForwardKinematics(model, data, q)
    mid = 0.5 * (data.oMf[robot.legs["left"].wheel_center_frame_id].translation
                 + data.oMf[robot.legs["right"].wheel_center_frame_id].translation)
    r = com - mid
    return math.atan2(r[0], r[2])


def _sensors(robot, t, rng, noise=True):
    x, xd, th, thd, psi, psid, knee, kneed = _truth(t)
    h = 1e-6
    offset = _offset_of_pendulum(robot, knee)
    offset_rate = (_offset_of_pendulum(robot, knee + h * kneed) - _offset_of_pendulum(robot, knee - h * kneed)) / (2 * h)
    beta, betad = th - offset, thd - offset_rate  # base pitch gives the remaining tilt
    rot = pin.rpy.rpyToMatrix(0.0, 0.0, psi) @ pin.rpy.rpyToMatrix(0.0, beta, 0.0)
    omega_world = np.array([0.0, 0.0, psid]) + betad * (pin.rpy.rpyToMatrix(0.0, 0.0, psi) @ np.array([0.0, 1.0, 0.0]))
    gyro = rot.T @ omega_world
    if noise:
        gyro = gyro + rng.normal(0.0, 0.005, 3)
        rot = rot @ pin.exp3(rng.normal(0.0, math.radians(0.05), 3))
    quat = pin.Quaternion(rot)
    hp, hpd = -knee / 2, -kneed / 2
    qj = np.zeros(robot.num_joints)
    dqj = np.zeros(robot.num_joints)
    # Wheel encoders: the wheel's spin in the world is base pitch + hip pitch + knee + encoder.
    for side, sign in (("left", -1.0), ("right", 1.0)):
        s, sd = x + sign * TRACK / 2 * psi, xd + sign * TRACK / 2 * psid
        idx = {k: robot.joint_index(f"{side}_{k}") for k in ("hip_pitch", "knee", "wheel")}
        qj[idx["hip_pitch"]], qj[idx["knee"]] = hp, knee
        dqj[idx["hip_pitch"]], dqj[idx["knee"]] = hpd, kneed
        qj[idx["wheel"]] = s / R_WHEEL - (beta + hp + knee)
        dqj[idx["wheel"]] = sd / R_WHEEL - (betad + hpd + kneed)
    if noise:
        qj = np.round(qj / (2 * math.pi / 16384)) * (2 * math.pi / 16384)  # 14-bit encoders
        dqj = dqj + rng.normal(0.0, 0.002, dqj.size)
    return np.array([quat.w, quat.x, quat.y, quat.z]), gyro, qj, dqj


def test_tilt_and_velocity_estimates_track_the_truth(robot, rng):
    est = StateEstimator(robot)
    errors = {"theta": [], "theta_dot": [], "x_dot": [], "x": [], "psi": [], "psi_dot": []}
    for k in range(3000):
        t = k * DT
        quat, gyro, qj, dqj = _sensors(robot, t, rng)
        s = est.update(t, quat, gyro, qj, dqj)
        x, xd, th, thd, psi, psid, *_ = _truth(t)
        if k == 0:
            est.reset(x_m=x, psi_rad=s.psi_rad)
            continue
        errors["theta"].append(s.theta_rad - th)
        errors["theta_dot"].append(s.theta_dot_rad_s - thd)
        errors["x_dot"].append(s.x_dot_m_s - xd)
        errors["x"].append(s.x_m - x)
        errors["psi"].append(s.psi_rad - psi)
        errors["psi_dot"].append(s.psi_dot_rad_s - psid)
    worst = {k: float(np.max(np.abs(v))) for k, v in errors.items()}
    assert worst["theta"] < math.radians(0.5), worst
    assert worst["x_dot"] < 0.02, worst
    assert worst["theta_dot"] < 0.05, worst
    assert worst["x"] < 0.01, worst  # 1.5 m driven
    assert worst["psi"] < math.radians(0.5), worst
    assert worst["psi_dot"] < 0.05, worst


def test_without_noise_the_estimate_is_exact(robot, rng):
    est = StateEstimator(robot)
    for t in (0.0, 0.37, 1.91):
        s = est.update(t, *_sensors(robot, t, rng, noise=False))
        x, xd, th, thd, psi, psid, *_ = _truth(t)
        assert s.theta_rad == pytest.approx(th, abs=1e-9)
        assert s.theta_dot_rad_s == pytest.approx(thd, abs=1e-6)
        assert s.x_dot_m_s == pytest.approx(xd, abs=1e-6)
        assert s.psi_dot_rad_s == pytest.approx(psid, abs=1e-6)


def _spin(t):
    """An unloaded left wheel spinning up under its torque and gripping again: its encoder's
    extra angle and rate [rad, rad/s] over the rolling, 0.1 s up to 40 rad/s (3.6 m/s at the
    rim), held to 1.4 s, 0.1 s down (1.0–1.5 s)."""
    if not 1.0 <= t <= 1.5:
        return 0.0, 0.0
    up, top, down = min(t - 1.0, 0.1), max(0.0, min(t, 1.4) - 1.1), max(0.0, t - 1.4)
    angle = 200.0 * up ** 2 + 40.0 * top + 40.0 * down - 200.0 * down ** 2
    rate = 400.0 * up if t < 1.1 else (40.0 if t <= 1.4 else 40.0 - 400.0 * down)
    return angle, rate


@pytest.mark.parametrize("guarded", [True, False])
def test_a_wheel_spinning_without_grip_is_not_read_as_speed(robot, rng, monkeypatch, guarded):
    """Driving, turning, squatting and rocking (the trajectory above), the left wheel loses its
    grip for half a second and spins up to 40 rad/s: the speed estimate follows the right
    wheel and stays within half the dead band (0.1 m/s) of the truth, and nearer once the slip
    is plain (the mean of the two would be 1.8 m/s off);
    no update is discounted while both wheels roll. Unguarded (the dead band made huge) the
    same run is more than 1.5 m/s off: what the guard prevents."""
    import whleaper.control.estimation as estimation
    if not guarded:
        monkeypatch.setattr(estimation, "SLIP_DEADBAND_M_S", 1e9)
    est = StateEstimator(robot)
    wheel = robot.joint_index("left_wheel")
    errors, rolling_slips = [], 0
    for k in range(2000):
        t = k * DT
        quat, gyro, qj, dqj = _sensors(robot, t, rng)
        angle, rate = _spin(t)
        qj[wheel] += angle
        dqj[wheel] += rate
        s = est.update(t, quat, gyro, qj, dqj)
        if k == 0:
            est.reset(x_m=_truth(t)[0], psi_rad=s.psi_rad)
            continue
        errors.append(abs(s.x_dot_m_s - _truth(t)[1]))
        if t < 1.0 or t > 1.6:
            rolling_slips = est.slip_ticks if t < 1.0 else rolling_slips
    worst = max(errors)
    if guarded:
        assert worst < 0.5 * estimation.SLIP_DEADBAND_M_S + 0.01, worst
        assert max(errors[1150:1350]) < 0.02  # spinning at 40 rad/s: the right wheel's alone
        assert rolling_slips == 0  # nothing discounted before the slip
        assert 0.3 * 500 < est.slip_ticks <= 500  # the half second of slip, and nothing after it
        assert max(errors[1600:]) < 0.02  # rolling again: the two wheels' mean, as before
    else:
        assert worst > 1.5, worst


def test_pitching_the_body_in_place_is_not_read_as_motion(robot, rng):
    """Odometry corrected for pitch: the encoders turn as the body rocks, the robot does not move."""
    est = StateEstimator(robot)
    qj = robot.joint_vector({"left_hip_pitch": -0.5, "right_hip_pitch": -0.5, "left_knee": 1.0, "right_knee": 1.0})
    for k in range(1000):
        t = k * DT
        beta, betad = 0.2 * math.sin(2 * math.pi * 2 * t), 0.2 * 2 * math.pi * 2 * math.cos(2 * math.pi * 2 * t)
        quat = np.array([math.cos(beta / 2), 0.0, math.sin(beta / 2), 0.0])
        q = qj.copy()
        dq = np.zeros(robot.num_joints)
        q[[4, 9]], dq[[4, 9]] = -beta, -betad  # wheels held still on the ground: encoders see -pitch
        s = est.update(t, quat, [0.0, betad, 0.0], q, dq)
        assert abs(s.x_dot_m_s) < 1e-9
    assert abs(s.x_m) < 1e-9


@pytest.mark.parametrize("field, bad, error", [
    ("quat", [1.0, 0.0, math.nan, 0.0], NonFiniteInputError),
    ("quat", [1.0, 0.0, 0.0], ShapeMismatchError),
    ("quat", [0.0, 0.0, 0.0, 0.0], InvalidInputError),
    ("gyro", [0.0, math.inf, 0.0], NonFiniteInputError),
    ("q", np.zeros(9), ShapeMismatchError),
    ("dq", np.full(10, math.nan), NonFiniteInputError),
])
def test_bad_sensor_data_raises_typed_errors_and_leaves_the_estimator_usable(robot, field, bad, error):
    est = StateEstimator(robot)
    good = {"quat": [1.0, 0.0, 0.0, 0.0], "gyro": [0.0, 0.0, 0.0], "q": np.zeros(10), "dq": np.zeros(10)}
    with pytest.raises(error):
        est.update(0.0, *({**good, field: bad}).values())
    s = est.update(0.001, *good.values())
    assert math.isfinite(s.theta_rad)


def test_an_imu_mounted_rotated_gives_the_same_estimate(robot, rng, tmp_path):
    """The IMU's mounting rotation (from the URDF) is undone: same tilt as an aligned IMU."""
    from whleaper.model.params import DEFAULT_URDF_FILE
    from whleaper.model.robot import RobotConfig, RobotModel
    text = DEFAULT_URDF_FILE.read_text().replace(
        '<child link="imu"/>\n    <origin xyz="0 0 0.05" rpy="0 0 0"/>',
        '<child link="imu"/>\n    <origin xyz="0 0 0.05" rpy="3.14159265358979 0 1.5707963267949"/>')
    assert 'rpy="3.14159265358979' in text
    path = tmp_path / "rotated_imu.urdf"
    path.write_text(text)
    rotated = RobotModel(RobotConfig(path, ("left_wheel", "right_wheel"), imu_frame="imu", wheel_radius_m=0.09))
    base_r_imu = rotated.imu_placement().rotation
    est_aligned, est_rotated = StateEstimator(robot), StateEstimator(rotated)
    for t in (0.1, 0.2, 0.3):
        quat, gyro, qj, dqj = _sensors(robot, t, rng, noise=False)
        r_base = pin.Quaternion(quat[0], *quat[1:]).matrix()
        q_imu = pin.Quaternion(r_base @ base_r_imu)  # what the mounted IMU reports
        a = est_aligned.update(t, quat, gyro, qj, dqj)
        b = est_rotated.update(t, [q_imu.w, q_imu.x, q_imu.y, q_imu.z], base_r_imu.T @ gyro, qj, dqj)
        assert b.theta_rad == pytest.approx(a.theta_rad, abs=1e-9)
        assert b.theta_dot_rad_s == pytest.approx(a.theta_dot_rad_s, abs=1e-9)
        assert b.pitch_rad == pytest.approx(a.pitch_rad, abs=1e-9)
