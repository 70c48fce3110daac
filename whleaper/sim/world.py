"""The simulated Whleaper in pybullet: motors emulated as the real ones (impedance law at the joint,
peak torques, speed derating), the IMU emulated from the base link, terrain, pushes, a support
that holds the base, and joint locks that turn the robot into a 6- or 8-DOF one.

Pure simulation (no zenoh): ``services.simulator`` wraps it in the 1 kHz process, and tests can
drive it in-process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import pybullet
import pybullet_data

from whleaper.control.feedforward import balanced_attitude
from whleaper.control.ik import LegIK, PoseCommand
from whleaper.control.pendulum import equivalent_pendulum
from whleaper.errors import InvalidInputError
from whleaper.model.params import DEFAULT_URDF_FILE
from whleaper.model.robot import RobotModel, check_scalar, check_vector, nominal_joint_positions
from whleaper.modes.motors import CommandLimits, damping_torque, impedance_torque
from whleaper.rotations import quat_mul_xyzw, rot_y, rot_z
from whleaper.wire.messages import FAULT_LOCKED, FAULT_VELOCITY_LIMIT

GRAVITY = 9.81
LOCKABLE = ("hip_roll", "hip_yaw", "hip_pitch")


@dataclass(frozen=True)
class ImuNoise:
    gyro_std_rad_s: float = 0.0
    accel_std_m_s2: float = 0.0
    gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    attitude_std_rad: float = 0.0  # small random rotation of the reported orientation


@dataclass
class Sensors:
    quat_wxyz: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    q: np.ndarray
    dq: np.ndarray


class SimWorld:
    def __init__(self, robot: RobotModel, dt: float = 1e-3, gui: bool = False, wheel_friction: float = 1.0,
                 ground_friction: float = 1.0, imu_noise: ImuNoise = ImuNoise(), seed: int = 0,
                 limits: CommandLimits | None = None, lock_kp: float = 400.0, lock_kd: float = 0.5):
        """``lock_kp``, ``lock_kd``: the gains [N m/rad], [N m s/rad] a locked joint's motor holds
        it with (:meth:`lock`)."""
        self.robot, self.dt, self.imu_noise = robot, dt, imu_noise
        self.lock_kp, self.lock_kd = float(lock_kp), float(lock_kd)
        self.limits = limits or CommandLimits.for_robot(robot)
        self.rng = np.random.default_rng(seed)
        self.client = pybullet.connect(pybullet.GUI if gui else pybullet.DIRECT)
        c = self.client
        pybullet.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        pybullet.setGravity(0, 0, -GRAVITY, physicsClientId=c)
        pybullet.setTimeStep(dt, physicsClientId=c)
        self.wheel_friction, self.ground_friction = wheel_friction, ground_friction
        self.ground: int | None = None
        self.ground_normal = np.array([0.0, 0.0, 1.0])
        self.terrain_bodies: list[int] = []
        self.terrain = {"kind": "flat"}
        self._make_plane(0.0)
        # Implicit cylinders: a true round wheel (a mesh-like polygon wheel bounces).
        self.body = pybullet.loadURDF(str(DEFAULT_URDF_FILE), [0, 0, 1], [0, 0, 0, 1],
                                      flags=pybullet.URDF_USE_INERTIA_FROM_FILE | pybullet.URDF_USE_IMPLICIT_CYLINDER,
                                      physicsClientId=c)
        names = {pybullet.getJointInfo(self.body, j, physicsClientId=c)[1].decode(): j
                 for j in range(pybullet.getNumJoints(self.body, physicsClientId=c))}
        self.idx = [names[n] for n in robot.joint_names]
        self.wheel_links = [names[robot.legs[s].wheel_joint] for s in ("left", "right")]
        self._wheel_axes = [np.array(pybullet.getJointInfo(self.body, j, physicsClientId=c)[13]) for j in self.wheel_links]
        self.obstacle_bodies: list[int] = []  # terrain boxes the robot must not touch
        # The motors are emulated here: switch off pybullet's default velocity motors.
        pybullet.setJointMotorControlArray(self.body, self.idx, pybullet.VELOCITY_CONTROL,
                                           forces=[0.0] * len(self.idx), physicsClientId=c)
        for link in self.wheel_links:
            pybullet.changeDynamics(self.body, link, lateralFriction=wheel_friction, rollingFriction=0.0,
                                    spinningFriction=0.002, physicsClientId=c)
        local_pos, local_orn = pybullet.getDynamicsInfo(self.body, -1, physicsClientId=c)[3:5]
        self._inertial_to_link = pybullet.invertTransform(local_pos, local_orn)
        data = robot.model.createData()
        q0 = robot.configuration(np.zeros(robot.num_joints), checked=True)
        pin.framesForwardKinematics(robot.model, data, q0)
        imu = robot.imu_placement()
        self._imu_pos, self._imu_rot = imu.translation.copy(), imu.rotation.copy()
        self._imu_quat = pin.Quaternion(self._imu_rot).coeffs().tolist()  # x y z w
        self._imu_aligned = bool(np.allclose(self._imu_rot, np.eye(3), atol=1e-12))
        self.locked: set[str] = set()
        self._locked_idx: list[int] = []
        self._lock_flags = np.zeros(robot.num_joints, bool)
        self.hold_cid: int | None = None
        self._push: tuple[np.ndarray, float] | None = None  # force, until time
        self.t = 0.0
        self._imu_vel_prev: np.ndarray | None = None
        self.applied_tau = np.zeros(robot.num_joints)
        self.derated = np.zeros(robot.num_joints, bool)
        nominal = nominal_joint_positions(robot)
        self._ik = LegIK(robot, posture=np.concatenate([nominal[leg.pose_idx] for leg in robot.legs.values()]))
        self.reset()

    # --- terrain ------------------------------------------------------------------------------

    def _make_plane(self, slope_rad: float) -> None:
        c = self.client
        if self.ground is not None:
            pybullet.removeBody(self.ground, physicsClientId=c)
        orn = pybullet.getQuaternionFromEuler([0.0, -slope_rad, 0.0])  # uphill forward for a positive slope
        self.ground = pybullet.loadURDF("plane.urdf", [0, 0, 0], orn, physicsClientId=c)
        pybullet.changeDynamics(self.ground, -1, lateralFriction=self.ground_friction, physicsClientId=c)
        self.ground_normal = np.array(pybullet.getMatrixFromQuaternion(orn)).reshape(3, 3)[:, 2]

    def _box(self, center, half_extents, color=(0.6, 0.6, 0.6, 1)) -> int:
        c = self.client
        col = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half_extents, physicsClientId=c)
        vis = pybullet.createVisualShape(pybullet.GEOM_BOX, halfExtents=half_extents, rgbaColor=color, physicsClientId=c)
        body = pybullet.createMultiBody(0.0, col, vis, center, physicsClientId=c)
        pybullet.changeDynamics(body, -1, lateralFriction=self.ground_friction, physicsClientId=c)
        self.terrain_bodies.append(body)
        return body

    def set_terrain(self, kind: str = "flat", angle_deg: float = 0.0, height_m: float = 0.05,
                    distance_m: float = 1.0, depth_m: float = 0.05, obstacles=()) -> dict:
        """Flat ground; a slope (uphill forward for a positive angle) through the origin; a step
        up of ``height_m`` from ``distance_m`` ahead on; a barrier (``depth_m`` deep) there; or
        box ``obstacles`` (``{"x_m", "y_m", "size_m": [sx, sy, sz]}``) on flat ground."""
        c = self.client
        for body in self.terrain_bodies:
            pybullet.removeBody(body, physicsClientId=c)
        self.terrain_bodies = []
        if kind not in ("flat", "slope", "step", "barrier", "obstacles"):
            raise InvalidInputError(f"terrain {kind!r}: expected flat, slope, step, barrier or obstacles")
        angle = math.radians(check_scalar("angle_deg", angle_deg)) if kind == "slope" else 0.0
        if abs(angle) > math.radians(30):
            raise InvalidInputError("angle_deg: a slope steeper than 30° is out of the robot's range")
        self._make_plane(angle)
        h, d = check_scalar("height_m", height_m), check_scalar("distance_m", distance_m)
        if kind in ("step", "barrier"):
            if not 0.0 < h <= 0.5:
                raise InvalidInputError("height_m: expected 0 < height <= 0.5 m")
            depth = 10.0 if kind == "step" else check_scalar("depth_m", depth_m)
            self._box([d + 0.5 * depth, 0.0, 0.5 * h], [0.5 * depth, 5.0, 0.5 * h])
        if kind == "obstacles":
            for i, ob in enumerate(obstacles):
                try:
                    x, y = check_scalar("x_m", ob["x_m"]), check_scalar("y_m", ob["y_m"])
                    size = check_vector("size_m", ob.get("size_m", [0.2, 0.2, 0.3]), 3)
                except (KeyError, TypeError) as exc:
                    raise InvalidInputError(f"obstacles[{i}]: expected {{x_m, y_m, size_m}} ({exc})") from None
                if (size <= 0).any():
                    raise InvalidInputError(f"obstacles[{i}]: sizes must be positive")
                self._box([x, y, 0.5 * size[2]], (0.5 * size).tolist(), (0.8, 0.3, 0.2, 1))
        self.obstacle_bodies = list(self.terrain_bodies) if kind == "obstacles" else []
        self.terrain = {"kind": kind, "angle_deg": math.degrees(angle), "height_m": h, "distance_m": d,
                        "obstacles": len(self.terrain_bodies) if kind == "obstacles" else 0}
        return self.terrain

    # --- robot pose ---------------------------------------------------------------------------

    def reset(self, q=None, pose: PoseCommand | None = None, pitch_rad: float = 0.0, yaw_rad: float = 0.0,
              x_m: float = 0.0, y_m: float = 0.0, hold: bool = True) -> dict:
        """Places the robot, wheels on the ground, with the legs at ``q`` (10 joint angles) or the
        :class:`PoseCommand` ``pose`` (default nominal), the pendulum upright plus ``pitch_rad``,
        heading ``yaw_rad``, at (``x_m``, ``y_m``) on the ground; ``hold`` fixes the base there
        (the robot on its support) until :meth:`release`."""
        robot, c = self.robot, self.client
        if q is not None:
            qj = robot.clamp_positions(q)
        else:
            pose = (pose or PoseCommand()).checked()
            qj = nominal_joint_positions(robot)
            solved = self._ik.solve_pose(pose)
            for side, res in solved.items():
                qj[robot.legs[side].pose_idx] = res.q
        pitch, yaw = check_scalar("pitch_rad", pitch_rad), check_scalar("yaw_rad", yaw_rad)
        x, y = check_scalar("x_m", x_m), check_scalar("y_m", y_m)
        # Pendulum upright over the axle (axle level), then the extra pitch, then the heading.
        ep = equivalent_pendulum(robot, qj)
        r_bal = balanced_attitude(ep)
        r = rot_z(yaw) @ rot_y(pitch) @ r_bal
        quat_xyzw = pin.Quaternion(r).coeffs()
        data = robot.model.createData()
        pin.framesForwardKinematics(robot.model, data, robot.configuration(qj, quat_xyzw, np.zeros(3), checked=True))
        # Lift the base so that the lowest wheel is one radius above the ground plane (through the
        # origin, normal n) at (x, y): n·(b + p_i) = radius for the lowest centre p_i.
        n = self.ground_normal
        radius = robot.wheel_radius_m
        lowest = min(float(n @ data.oMf[leg.wheel_center_frame_id].translation) for leg in robot.legs.values())
        base_z = (radius + 1e-4 - lowest - n[0] * x - n[1] * y) / n[2]
        base = np.array([x, y, base_z])
        local_pos, local_orn = pybullet.getDynamicsInfo(self.body, -1, physicsClientId=c)[3:5]
        inertial_pos, inertial_orn = pybullet.multiplyTransforms(base.tolist(), quat_xyzw.tolist(), local_pos, local_orn)
        pybullet.resetBasePositionAndOrientation(self.body, inertial_pos, inertial_orn, physicsClientId=c)
        pybullet.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        for j, angle in zip(self.idx, qj):
            pybullet.resetJointState(self.body, j, float(angle), 0.0, physicsClientId=c)
        self.release()
        if hold:
            self.hold_cid = pybullet.createConstraint(self.body, -1, -1, -1, pybullet.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                                      inertial_pos, [0, 0, 0, 1], inertial_orn,
                                                      physicsClientId=c)
            pybullet.changeConstraint(self.hold_cid, maxForce=5000, physicsClientId=c)
        self._lock_targets = qj.copy()
        self._apply_locks()
        self._imu_vel_prev = None
        self._push = None
        return {"q": qj.tolist(), "base_position_m": base.tolist(), "hold": hold, "t_s": self.t}

    def release(self) -> None:
        """Lets go of the base (the support is removed)."""
        if self.hold_cid is not None:
            pybullet.removeConstraint(self.hold_cid, physicsClientId=self.client)
            self.hold_cid = None

    def push(self, force_n, duration_s: float) -> None:
        """A force [N] (world axes) at the base's centre of mass for ``duration_s``."""
        force = check_vector("force_n", force_n, 3)
        duration = check_scalar("duration_s", duration_s)
        if not 0.0 < duration <= 2.0:
            raise InvalidInputError("duration_s: expected 0 < duration <= 2 s")
        if float(np.linalg.norm(force)) > 2000.0:
            raise InvalidInputError("force_n: more than 2000 N")
        self._push = (force, self.t + duration)

    def lock(self, kinds) -> list[str]:
        """Locks the named joint kinds (``hip_roll``, ``hip_yaw``, ``hip_pitch``) of both legs at
        their current angle (a 6-DOF robot: hip roll and yaw; 8-DOF: hip yaw). ``[]`` unlocks.

        A locked joint is held as one would lock it on the robot: the command no longer reaches its
        motor, which holds the angle at ``lock_kp`` (the stiffest gain a motor accepts,
        :class:`whleaper.modes.motors.CommandLimits`' ``kp_max``) within its torque limit. Not a rigid
        constraint: with pybullet's (a joint motor, or any gain above ~10⁴ N m/rad) a 6-DOF robot
        could not turn on its wheels: 0.6 rad/s asked for 0.87 s turned it 0.1° (22° on 10 DOF, and
        with this lock), the legs splaying fore and aft instead; the cause was not found."""
        kinds = list(kinds)
        for k in kinds:
            if k not in LOCKABLE:
                raise InvalidInputError(f"lock: {k!r} is not lockable; lockable joints are {list(LOCKABLE)}")
        self.locked = set(kinds)
        self._lock_targets = np.array([s[0] for s in pybullet.getJointStates(self.body, self.idx, physicsClientId=self.client)])
        self._apply_locks()
        return sorted(self.locked)

    def _apply_locks(self) -> None:
        # (pybullet's own motors stay off, as the constructor left them: step drives a locked joint too)
        robot = self.robot
        self._lock_flags = np.array([name.split("_", 1)[1] in self.locked for name in robot.joint_names])
        self._locked_idx = [i for i in range(robot.num_joints) if self._lock_flags[i]]

    # --- the tick -----------------------------------------------------------------------------

    def read(self) -> Sensors:
        """Sensors at the current instant: the IMU (orientation, gyro and accelerometer in its own
        frame, with the configured noise) and the joint encoders."""
        c = self.client
        pos, orn = pybullet.getBasePositionAndOrientation(self.body, physicsClientId=c)
        lin, ang = pybullet.getBaseVelocity(self.body, physicsClientId=c)
        link_pos, link_orn = pybullet.multiplyTransforms(pos, orn, *self._inertial_to_link)
        rot = np.array(pybullet.getMatrixFromQuaternion(link_orn)).reshape(3, 3)
        r_imu = rot if self._imu_aligned else rot @ self._imu_rot
        # Velocity of the IMU point: v_com + ω × (p_imu − p_com) (floats: np.cross costs ~8 µs).
        px, py, pz = (np.asarray(link_pos) + rot @ self._imu_pos - np.asarray(pos)).tolist()
        wx, wy, wz = ang
        v_imu = np.array((lin[0] + wy * pz - wz * py, lin[1] + wz * px - wx * pz, lin[2] + wx * py - wy * px))
        acc = np.zeros(3) if self._imu_vel_prev is None else (v_imu - self._imu_vel_prev) / self.dt
        self._imu_vel_prev = v_imu
        acc[2] += GRAVITY
        accel = r_imu.T @ acc
        gyro = r_imu.T @ np.array(ang)
        quat = quat_mul_xyzw(link_orn, self._imu_quat)
        noise = self.imu_noise
        if noise.gyro_std_rad_s or any(noise.gyro_bias_rad_s):
            gyro = gyro + np.asarray(noise.gyro_bias_rad_s) + noise.gyro_std_rad_s * self.rng.standard_normal(3)
        if noise.accel_std_m_s2:
            accel = accel + noise.accel_std_m_s2 * self.rng.standard_normal(3)
        if noise.attitude_std_rad:
            dq = noise.attitude_std_rad * self.rng.standard_normal(3)
            quat = quat_mul_xyzw(quat, (0.5 * dq[0], 0.5 * dq[1], 0.5 * dq[2], 1.0))
        qn = 1.0 / math.sqrt(sum(v * v for v in quat))
        states = pybullet.getJointStates(self.body, self.idx, physicsClientId=c)
        return Sensors(np.array((quat[3] * qn, quat[0] * qn, quat[1] * qn, quat[2] * qn)), gyro, accel,
                       np.array([s[0] for s in states]), np.array([s[1] for s in states]))

    def faults(self) -> list[int]:
        return [(FAULT_LOCKED if lk else 0) | (FAULT_VELOCITY_LIMIT if dr else 0)
                for lk, dr in zip(self._lock_flags.tolist(), self.derated.tolist())]

    def step(self, sensors: Sensors, command) -> None:
        """Applies one tick of motor torques and advances the physics by ``dt``. ``command`` is a
        clamped ``(q_des, dq_des, kp, kd, tau_ff)`` or None (damping)."""
        limits = self.limits
        if command is None:
            tau, self.derated = damping_torque(limits, sensors.dq), np.zeros(len(self.idx), bool)
        else:
            tau, self.derated = impedance_torque(limits, sensors.q, sensors.dq, *command)
        if self._locked_idx:  # the command does not reach a locked joint: its motor holds it
            i = self._locked_idx
            tau = tau.copy()
            hold = self.lock_kp * (self._lock_targets[i] - sensors.q[i]) - self.lock_kd * sensors.dq[i]
            tau[i] = np.clip(hold, -limits.effort_nm[i], limits.effort_nm[i])
        self.applied_tau = tau
        c = self.client
        pybullet.setJointMotorControlArray(self.body, self.idx, pybullet.TORQUE_CONTROL, forces=tau.tolist(),
                                           physicsClientId=c)
        if self._push is not None:
            force, until = self._push
            if self.t < until:
                pos, _ = pybullet.getBasePositionAndOrientation(self.body, physicsClientId=c)
                pybullet.applyExternalForce(self.body, -1, force.tolist(), pos, pybullet.WORLD_FRAME, physicsClientId=c)
            else:
                self._push = None
        pybullet.stepSimulation(physicsClientId=c)
        self.t += self.dt

    # --- ground truth -------------------------------------------------------------------------

    def truth(self) -> dict:
        """Ground truth for tests and scenarios: base link pose and velocity, wheel centres."""
        c = self.client
        pos, orn = pybullet.getBasePositionAndOrientation(self.body, physicsClientId=c)
        lin, ang = pybullet.getBaseVelocity(self.body, physicsClientId=c)
        link_pos, link_orn = pybullet.multiplyTransforms(pos, orn, *self._inertial_to_link)
        roll, pitch, yaw = pybullet.getEulerFromQuaternion(link_orn)
        wheels = [pybullet.getLinkState(self.body, j, computeLinkVelocity=True, physicsClientId=c) for j in self.wheel_links]
        centre = 0.5 * (np.array(wheels[0][0]) + np.array(wheels[1][0]))
        centre_vel = 0.5 * (np.array(wheels[0][6]) + np.array(wheels[1][6]))
        r = np.array(pybullet.getMatrixFromQuaternion(link_orn)).reshape(3, 3)
        contacts = []  # each wheel's lowest point: centre − R · (down within the wheel plane)
        for w, axis in zip(wheels, self._wheel_axes):
            axle = np.array(pybullet.getMatrixFromQuaternion(w[5])).reshape(3, 3) @ axis
            down = np.array((0.0, 0.0, -1.0)) - axle[2] * -axle
            n = float(np.linalg.norm(down))
            contacts.append((np.array(w[0]) + self.robot.wheel_radius_m * (down / n if n > 1e-9 else down)).tolist())
        hit = sum(len(pybullet.getContactPoints(self.body, b, physicsClientId=c)) for b in self.obstacle_bodies)
        return {"t_s": self.t, "base_position_m": list(link_pos), "base_rpy_rad": [roll, pitch, yaw],
                "base_velocity_m_s": list(lin), "base_angular_velocity_rad_s": list(ang),
                "forward_speed_m_s": float(centre_vel @ r[:, 0]),
                "wheel_centre_m": centre.tolist(), "wheel_centre_velocity_m_s": centre_vel.tolist(),
                "wheel_centres_m": [list(wheels[0][0]), list(wheels[1][0])], "wheel_contacts_m": contacts,
                "obstacle_contacts": hit, "q_rad": [s[0] for s in pybullet.getJointStates(self.body, self.idx, physicsClientId=c)],
                "held": self.hold_cid is not None,
                "locked": sorted(self.locked)}

    def close(self) -> None:
        pybullet.disconnect(self.client)
