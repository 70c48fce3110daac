"""BalanceCore on the full multibody robot in pybullet (in-process, no services): the model's
signs, the estimator on a physics engine's sensor data and the LQR torques, end to end."""

import math

import numpy as np
import pinocchio as pin
import pybullet
import pybullet_data
import pytest

from whleaper.control.core import BalanceCore
from whleaper.control.ik import LegIK, PoseCommand
from whleaper.model.params import DEFAULT_URDF_FILE
from whleaper.model.robot import nominal_joint_positions

DT = 1e-3


class Sim:
    """The robot standing on a plane, wheels torque-controlled, legs position-controlled."""

    def __init__(self, robot, pose: PoseCommand, base_pitch_rad: float):
        self.robot = robot
        self.client = pybullet.connect(pybullet.DIRECT)
        c = self.client
        pybullet.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        pybullet.setGravity(0, 0, -9.81, physicsClientId=c)
        pybullet.setTimeStep(DT, physicsClientId=c)
        self.plane = pybullet.loadURDF("plane.urdf", physicsClientId=c)
        nominal = nominal_joint_positions(robot)
        posture = np.concatenate([nominal[leg.pose_idx] for leg in robot.legs.values()])
        solved = LegIK(robot, posture=posture).solve_pose(pose)
        assert all(r.reachable for r in solved.values())
        q0 = np.zeros(robot.num_joints)
        for side in ("left", "right"):
            q0[robot.legs[side].pose_idx] = solved[side].q
        quat = pybullet.getQuaternionFromEuler([0.0, base_pitch_rad, 0.0])
        data = robot.model.createData()
        pin.framesForwardKinematics(robot.model, data, robot.configuration(q0, np.array(quat)))
        lowest = min(data.oMf[leg.wheel_center_frame_id].translation[2] for leg in robot.legs.values())
        # Wheels resting on the plane (implicit cylinders: a true round wheel, not a polygon).
        self.body = pybullet.loadURDF(
            str(DEFAULT_URDF_FILE), [0.0, 0.0, robot.wheel_radius_m - lowest], quat,
            flags=pybullet.URDF_USE_INERTIA_FROM_FILE | pybullet.URDF_USE_IMPLICIT_CYLINDER, physicsClientId=c)
        names = {pybullet.getJointInfo(self.body, j, physicsClientId=c)[1].decode(): j
                 for j in range(pybullet.getNumJoints(self.body, physicsClientId=c))}
        self.idx = [names[n] for n in robot.joint_names]
        self.wheels = [names[n] for n in ("left_wheel", "right_wheel")]
        for j, q in zip(self.idx, q0):
            pybullet.resetJointState(self.body, j, q, physicsClientId=c)
        for j in self.wheels:
            pybullet.setJointMotorControl2(self.body, j, pybullet.VELOCITY_CONTROL, force=0, physicsClientId=c)

    def sensors(self):
        c = self.client
        _, orn = pybullet.getBasePositionAndOrientation(self.body, physicsClientId=c)
        _, ang = pybullet.getBaseVelocity(self.body, physicsClientId=c)
        rot = np.array(pybullet.getMatrixFromQuaternion(orn)).reshape(3, 3)
        states = pybullet.getJointStates(self.body, self.idx, physicsClientId=c)
        return ([orn[3], orn[0], orn[1], orn[2]], rot.T @ np.array(ang),
                np.array([s[0] for s in states]), np.array([s[1] for s in states]))

    def wheel_centre(self):
        """Mean position and velocity of the two wheel centres (their links' CoM)."""
        states = [pybullet.getLinkState(self.body, j, computeLinkVelocity=True, physicsClientId=self.client)
                  for j in self.wheels]
        return 0.5 * (np.array(states[0][0]) + np.array(states[1][0])), 0.5 * (np.array(states[0][6]) + np.array(states[1][6]))

    def apply(self, out):
        c, robot = self.client, self.robot
        for name, j, q_des, tau in zip(robot.joint_names, self.idx, out.q_des, out.tau_ff):
            if name.endswith("wheel"):
                pybullet.setJointMotorControl2(self.body, j, pybullet.TORQUE_CONTROL, force=tau, physicsClientId=c)
            else:
                pybullet.setJointMotorControl2(self.body, j, pybullet.POSITION_CONTROL, targetPosition=q_des,
                                               force=robot.effort_nm[robot.joint_index(name)], physicsClientId=c)
        pybullet.stepSimulation(physicsClientId=c)

    def close(self):
        pybullet.disconnect(self.client)


@pytest.fixture
def sim(robot, request):
    pose, pitch = request.param
    s = Sim(robot, pose, pitch)
    yield s
    s.close()


@pytest.mark.parametrize("sim", [(PoseCommand(base_height_m=0.50), 0.15)], indirect=True)
def test_recovers_from_a_tilt_and_balances_in_place(robot, sim):
    core = BalanceCore(robot)
    x0 = sim.wheel_centre()[0][0]
    speed_errors = []
    for k in range(3000):
        true_speed = sim.wheel_centre()[1][0]  # at the instant the sensors are read
        out = core.tick(k * DT, *sim.sensors(), PoseCommand(base_height_m=0.50))
        sim.apply(out)
        speed_errors.append(out.state.x_dot_m_s - true_speed)
    centre, _ = sim.wheel_centre()
    assert abs(out.state.theta_rad) < 0.01
    assert abs(centre[0] - x0) < 0.05  # back where it started
    # Odometry equals the engine's wheel-centre velocity once the wheels are loaded: in the first
    # milliseconds the recovery torque meets a normal force still building up and the wheels slip
    # (odometry assumes rolling).
    assert max(abs(e) for e in speed_errors[50:]) < 0.005
    assert max(abs(t) for t in out.wheel_torque_nm) < 1.0  # holding still costs almost nothing


@pytest.mark.parametrize("sim", [(PoseCommand(base_height_m=0.45, leg_split_m=0.1), 0.0)], indirect=True)
def test_drives_at_the_commanded_speed_with_split_legs(robot, sim):
    core = BalanceCore(robot)
    pose = PoseCommand(base_height_m=0.45, leg_split_m=0.1)
    speeds = []
    for k in range(4000):
        out = core.tick(k * DT, *sim.sensors(), pose, speed_m_s=0.5)
        sim.apply(out)
        speeds.append(sim.wheel_centre()[1][0])
    assert np.mean(speeds[-1000:]) == pytest.approx(0.5, abs=0.03)
    assert abs(out.state.theta_rad - out.gain.theta_eq_rad) < 0.02
    assert math.isfinite(out.state.x_m) and out.state.x_m > 1.2


@pytest.mark.parametrize("guarded", [True, False])
def test_a_sideways_push_that_lifts_a_wheel_does_not_send_the_speed_estimate_running(robot, monkeypatch, guarded):
    """Balancing in SLIDE on the simulator's world, a sideways push (50 N for 0.1 s at the base)
    tips the robot onto one wheel; the lifted wheel spins free under the LQR's torque. The
    speed estimate discounts it (the slip guard counts the ticks) and stays within 0.15 m/s of
    the wheels' true speed: the base pitches under 5° and the wheels stay within 10 cm. Without
    the guard (its dead band made huge) the estimate ran to 5.8 m/s here and the LQR braked the
    robot over: what this test would see (pitch past 15°, or a fall)."""
    import whleaper.control.estimation as estimation
    from whleaper.sim.inprocess import InProcessLoop
    if not guarded:  # the Python and the native tick read it there
        monkeypatch.setattr(estimation, "SLIP_DEADBAND_M_S", 1e9)
    loop = InProcessLoop(robot)
    try:
        loop.balance()
        w = loop.world
        start = prev = np.array(w.truth()["wheel_centre_m"][:2])
        w.push([0.0, 50.0, 0.0], 0.1)
        error = pitch = far = 0.0
        for k in range(3000):
            loop.run(0.001)
            truth = w.truth()
            centre, yaw = np.array(truth["wheel_centre_m"][:2]), truth["base_rpy_rad"][2]
            v = (centre - prev) / 0.001 @ np.array([math.cos(yaw), math.sin(yaw)])
            prev = centre
            if loop.ctl.mode.name != "SLIDE":
                break
            error = max(error, abs(loop.ctl.last.state.x_dot_m_s - v)) if k > 5 else error
            pitch, far = max(pitch, abs(truth["base_rpy_rad"][1])), max(far, float(np.linalg.norm(centre - start)))
        slips = loop.ctl.core.estimator.slip_ticks
        if guarded:
            assert loop.ctl.mode.name == "SLIDE"
            assert slips > 50, slips  # a wheel was off the ground and discounted
            assert error < 0.15, error  # [m/s]
            assert math.degrees(pitch) < 5.0 and far < 0.1, (math.degrees(pitch), far)
        else:
            assert slips == 0
            assert loop.ctl.mode.name != "SLIDE" or math.degrees(pitch) > 15.0, math.degrees(pitch)
    finally:
        loop.world.close()
