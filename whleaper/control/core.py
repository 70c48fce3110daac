"""The per-tick balance core: estimate → pendulum → scheduled gain → LQR → leg IK → feed-forward.

:class:`BalanceCore` is what the controller service calls once per 1 ms state message in SLIDE
mode. It is pure computation: no I/O, no clock (time comes in with the sensors), so tests and the
benchmark run it in-process exactly as the service does.
"""

from __future__ import annotations

import math

import numpy as np

from whleaper.control import wip
from whleaper.control.estimation import StateEstimator
from whleaper.control.feedforward import GravityFeedforward
from whleaper.control.ik import LegIK, LegTargets, PoseCommand, leg_targets_for_pose
from whleaper.control.lqr import GainSchedule, LqrWeights, ScheduledGain
from whleaper.control.recovery import PushRecovery, RecoverySettings
from whleaper.control.tick import CoreOutput, TickState
from whleaper.control.wip import yaw_input_gain
from whleaper.errors import InvalidInputError, UnknownJointError
from whleaper.model.robot import RobotModel, check_scalar, check_vector, nominal_joint_positions

_sum = np.add.reduce


class BalanceCore:
    """One SLIDE tick. Holds the estimator, the gain schedule, the persistent IK QP of both legs
    and the LQR references (position and heading integrate the commanded speeds)."""

    def __init__(self, robot: RobotModel, schedule: GainSchedule | None = None, dt: float = 1e-3,
                 weights: LqrWeights | None = None, ik_iterations_per_tick: int = 1, posture=None,
                 native: bool | None = None, recovery: RecoverySettings | bool = True):
        """``posture``: joint angles the legs return to when a task leaves them free (default:
        Whleaper's nominal pose, or the middle of each joint range on another robot).
        ``native``: run the tick compiled (:mod:`whleaper.control.native`, same results); None: when it
        builds on this machine, True: always (a build error raises), False: never. ``recovery``: the
        push recovery layer's settings (:mod:`whleaper.control.recovery`); True: the defaults,
        False: none (the nominal LQR alone, the paper's controller)."""
        self.robot, self.dt = robot, dt
        weights = weights or LqrWeights()
        self.schedule = schedule if schedule is not None else GainSchedule.for_robot(robot, weights, dt)
        self.estimator = StateEstimator(robot)
        self.state = TickState(self.estimator.memory)
        if posture is None:
            try:
                posture = nominal_joint_positions(robot)
            except UnknownJointError:
                finite = np.isfinite(robot.lower_rad) & np.isfinite(robot.upper_rad)
                posture = np.where(finite, 0.5 * (np.nan_to_num(robot.lower_rad) + np.nan_to_num(robot.upper_rad)), 0.0)
        posture = robot.check_joints("posture", posture)
        self.ik = LegIK(robot, tuple(robot.legs), posture=np.concatenate([posture[leg.pose_idx] for leg in robot.legs.values()]))
        self._leg_idx = np.concatenate([leg.pose_idx for leg in robot.legs.values()])
        self.feedforward = GravityFeedforward(robot)
        self.ik_iterations = ik_iterations_per_tick
        self._neg_effort = -robot.effort_nm
        self._pose: PoseCommand | None = None
        self.target_axles: dict[str, np.ndarray] = {}  # the wheel axles the targets were made with
        self.recovery: PushRecovery | None = None
        if recovery is not False:
            self.recovery = PushRecovery(self.schedule, None if recovery is True else recovery)
        self.targets: dict[str, LegTargets] = {}  # the legs' IK targets for the current pose
        self.reset()
        self.slope_rad = 0.0  # ground slope along the heading (uphill forward positive), see set_slope
        self.yaw_torque_ff_nm = 0.0  # extra M_right − M_left this tick (the controller's feed-forwards)
        self.locked: tuple[str, ...] = ()
        self._native_module = None
        self._native = None
        if native is None or native:
            from whleaper.control import native as compiled
            self._native_module = compiled.load(raise_errors=bool(native))
            self._make_native()

    @property
    def compiled(self) -> bool:
        """Whether the ticks run compiled (:mod:`whleaper.control.native`), not in Python."""
        return self._native is not None

    def _make_native(self) -> None:
        if self._native_module is not None:
            from whleaper.control.native.bridge import NativeTick
            self._native = NativeTick(self, self._native_module)

    @property
    def x_ref(self) -> float:
        """The forward LQR's position reference [m] (:attr:`state`)."""
        return self.state.x_ref_m

    @x_ref.setter
    def x_ref(self, value: float) -> None:
        self.state.x_ref_m = value

    @property
    def psi_ref(self) -> float | None:
        """The heading reference [rad] (:attr:`state`); None: the next estimate's heading."""
        return self.state.psi_ref_rad

    @psi_ref.setter
    def psi_ref(self, value: float | None) -> None:
        self.state.psi_ref_rad = value

    def set_slope(self, slope_rad: float) -> float:
        """The ground's slope along the robot's heading (positive: uphill forward). Each tick then
        balances about the slope's equilibrium: the pendulum leans uphill by ``θ_eq`` and the
        wheels add the torque that holds the robot against gravity along the slope (equation 5 at
        ``q̈ = 0``); the gains stay those of level ground (they change little within 30°)."""
        slope = check_scalar("slope_rad", slope_rad)
        if abs(slope) > math.radians(30.0):
            raise InvalidInputError("slope_rad: beyond 30° is out of the robot's range")
        self.slope_rad = slope
        return slope

    def _finish(self, out: CoreOutput, t_s: float, elapsed: float) -> CoreOutput:
        """``out`` moved to the slope's equilibrium, ``u = τ_eq(α) − K (x − x_ref)`` with
        ``θ − θ_eq(α)`` (the level-ground torque plus ``τ_eq(α) + k_θ θ_eq(α)``), the push
        recovery's change of the forward torque (:mod:`whleaper.control.recovery`) and the yaw
        feed-forward ``yaw_torque_ff_nm`` added to the torque difference."""
        extra = 0.0
        if self.slope_rad != 0.0:
            gain = out.gain
            x_eq, torque_eq = wip.equilibrium(wip.WipParameters.from_pendulum(out.state.pendulum), self.slope_rad)
            theta_eq = float(x_eq[2])
            extra = torque_eq + float(gain.k_forward[2]) * theta_eq
            out.gain = ScheduledGain(gain.k_forward, gain.k_yaw, theta_eq, torque_eq, gain.in_range)
            out.reference = out.reference.copy()
            out.reference[2] = theta_eq
        rec = self.recovery
        if rec is not None:
            change = rec.torque(t_s, elapsed, out.state, out.gain, out.reference)
            if change is not None:
                extra += change
            if rec.new_x_ref is not None:
                self.state.x_ref_m = rec.new_x_ref
        diff = self.yaw_torque_ff_nm
        if extra == 0.0 and diff == 0.0:
            return out
        robot = self.robot
        left, right = robot.legs["left"], robot.legs["right"]
        lim_l, lim_r = robot.effort_nm[left.wheel_idx], robot.effort_nm[right.wheel_idx]
        m_l = min(max(out.wheel_torque_nm[0] + 0.5 * (extra - diff), -lim_l), lim_l)
        m_r = min(max(out.wheel_torque_nm[1] + 0.5 * (extra + diff), -lim_r), lim_r)
        out.tau_ff[left.wheel_idx] = left.wheel_forward_sign * m_l
        out.tau_ff[right.wheel_idx] = right.wheel_forward_sign * m_r
        out.wheel_torque_nm = (m_l, m_r)
        return out

    def lock(self, kinds) -> tuple[str, ...]:
        """Plans the legs without the joint kinds ``kinds`` (``hip_roll``, ``hip_yaw``, ``hip_pitch``),
        held at the posture's angle: the controller of a robot with fewer DOF, or of one whose
        joints the simulator locks. ``()`` frees them all. Not for a tick: rebuilds the IK's QP."""
        robot = self.robot
        kinds = tuple(sorted(set(kinds)))
        names = [robot.joint_names[k] for k in self._leg_idx]
        leg_kinds = {name.split("_", 1)[1] for name in names}
        unknown = [k for k in kinds if k not in leg_kinds or k == "knee"]
        if unknown:
            raise UnknownJointError(f"lock: {unknown} are not lockable; lockable are "
                                    f"{sorted(leg_kinds - {'knee'})}")
        lower, upper = self.ik._range[0].copy(), self.ik._range[1].copy()
        for i, name in enumerate(names):
            if name.split("_", 1)[1] in kinds:
                lower[i] = upper[i] = self.ik.posture[i]
        self.ik.set_bounds(lower, upper)
        self.locked = kinds
        self.state.ik_converged, self.state.refresh_targets = False, True
        self._make_native()
        return kinds

    def reset(self, x_m: float = 0.0, psi_rad: float | None = 0.0) -> None:
        """Restarts the estimate and the references at ``x_m`` and heading ``psi_rad``; with
        ``psi_rad`` None both take the heading of the first estimate (the robot keeps its heading)."""
        self.estimator.reset(x_m, psi_rad)
        self.state.x_ref_m, self.state.psi_ref_rad = x_m, psi_rad
        if self.recovery is not None:
            self.recovery.reset()
        self._t_ref: float | None = None  # time of the last reference update

    def update_targets(self, pose: PoseCommand) -> None:
        """The legs' IK targets for ``pose``, remade when a new pose command arrives or when the
        wheels' camber (which moves their contact points) has moved since they were made."""
        state = self.state
        if pose is not self._pose or state.refresh_targets:
            self.target_axles = dict(self.ik.axles)  # a snapshot: the IK replaces its entries
            self.targets = leg_targets_for_pose(self.robot, pose, self.target_axles)
            self._pose, state.refresh_targets, state.ik_converged = pose, False, False

    def step_ik(self, pose: PoseCommand) -> np.ndarray:
        """The leg angles of this tick for ``pose``: ``ik_iterations`` QP steps towards its targets.
        Once the IK has converged on unchanged targets another step would return the same angles:
        it is skipped (a held pose costs no QP)."""
        self.update_targets(pose)
        ik, state = self.ik, self.state
        if not state.ik_converged:
            for _ in range(self.ik_iterations):
                before = ik.q
                moved = ik.step(self.targets) - before
                if float(moved @ moved) < ik.settings.converged_step_rad ** 2:
                    state.ik_converged = True
                    break
            used = self.target_axles
            if max(float(np.abs(ik.axles[side] - used[side]).max()) for side in used) > 1e-6:
                state.refresh_targets = True
        return ik.q

    def _fast_inputs(self, t_s, quat, gyro, q, dq, speed, yaw_rate):
        """The inputs as floats and float arrays if they all have the right types and shapes and
        are finite (one check for all), else None: the per-input checks then name the bad one."""
        n = self.robot.num_joints
        if not (type(quat) is np.ndarray and type(gyro) is np.ndarray and type(q) is np.ndarray
                and type(dq) is np.ndarray and quat.shape == (4,) and gyro.shape == (3,) and q.shape == (n,)
                and dq.shape == (n,) and quat.dtype == np.float64 and gyro.dtype == np.float64
                and q.dtype == np.float64 and dq.dtype == np.float64):
            return None
        try:
            t_s, speed, yaw_rate = float(t_s), float(speed), float(yaw_rate)
        except (TypeError, ValueError):
            return None
        if not math.isfinite(t_s + speed + yaw_rate + _sum(quat) + _sum(gyro) + _sum(q) + _sum(dq)):
            return None
        return t_s, quat, gyro, q, dq, speed, yaw_rate

    def tick(self, t_s: float, imu_quat_wxyz, gyro_rad_s, joint_positions, joint_velocities,
             pose: PoseCommand, speed_m_s: float = 0.0, yaw_rate_rad_s: float = 0.0) -> CoreOutput:
        robot = self.robot
        if not isinstance(pose, PoseCommand):
            raise InvalidInputError(f"pose: expected a PoseCommand, got {type(pose).__name__}")
        if self._native is not None:
            fast = self._fast_inputs(t_s, imu_quat_wxyz, gyro_rad_s, joint_positions, joint_velocities,
                                     speed_m_s, yaw_rate_rad_s)
            if fast is not None:  # all well formed (else the checks below raise the typed error)
                t_s, quat, gyro, q_meas, dq_meas, speed, yaw_rate = fast
                elapsed = self.dt if self._t_ref is None else min(max(t_s - self._t_ref, 0.0), 50.0 * self.dt)
                out = self._native.tick(self, t_s, quat, gyro, q_meas, dq_meas, pose, speed, yaw_rate, elapsed)
                self._t_ref = t_s
                return self._finish(out, t_s, elapsed)
        speed = check_scalar("speed_m_s", speed_m_s)
        yaw_rate = check_scalar("yaw_rate_rad_s", yaw_rate_rad_s)
        q_meas = robot.check_joints("joint_positions", joint_positions)
        dq_meas = robot.check_joints("joint_velocities", joint_velocities)
        t_s = check_scalar("t_s", t_s)
        # The references advance by the time that really passed: a tick the caller skipped (a
        # late state) must not slow the commanded speed down.
        elapsed = self.dt if self._t_ref is None else min(max(t_s - self._t_ref, 0.0), 50.0 * self.dt)
        if self._native is not None:
            quat = check_vector("imu_quat_wxyz", imu_quat_wxyz, 4)
            gyro = check_vector("gyro_rad_s", gyro_rad_s, 3)
            out = self._native.tick(self, t_s, quat, gyro, q_meas, dq_meas, pose, speed, yaw_rate, elapsed)
            self._t_ref = t_s
            return self._finish(out, t_s, elapsed)
        est = self.estimator.update(t_s, imu_quat_wxyz, gyro_rad_s, q_meas, dq_meas, checked=True)
        self._t_ref = t_s
        ep = est.pendulum
        gain = self.schedule.lookup(ep.l_p, ep.I_p, yaw_input_gain(ep))
        state = self.state
        state.x_ref_m += speed * elapsed
        if state.psi_ref_rad is None:
            state.psi_ref_rad = est.psi_rad
        state.psi_ref_rad += yaw_rate * elapsed
        x_ref, psi_ref = state.x_ref_m, state.psi_ref_rad
        k0, k1, k2, k3 = gain.k_forward.tolist()
        u_fwd = gain.torque_eq_nm - (k0 * (est.x_m - x_ref) + k1 * (est.x_dot_m_s - speed)
                                     + k2 * (est.theta_rad - gain.theta_eq_rad) + k3 * est.theta_dot_rad_s)
        ky0, ky1 = gain.k_yaw.tolist()
        u_yaw = -(ky0 * (est.psi_rad - psi_ref) + ky1 * (est.psi_dot_rad_s - yaw_rate))
        ref = np.array((x_ref, speed, gain.theta_eq_rad, 0.0))
        q_des = q_meas.copy()
        q_des[self._leg_idx] = self.step_ik(pose)
        tau, _ = self.feedforward.torques(q_meas, ep, checked=True)  # gravity at the measured pose
        # Wheel torques: M_right − M_left = u_yaw, M_right + M_left = u_fwd.
        left, right = robot.legs["left"], robot.legs["right"]
        m_l = 0.5 * (u_fwd - u_yaw)
        m_r = 0.5 * (u_fwd + u_yaw)
        lim_l, lim_r = robot.effort_nm[left.wheel_idx], robot.effort_nm[right.wheel_idx]
        m_l, m_r = min(max(m_l, -lim_l), lim_l), min(max(m_r, -lim_r), lim_r)
        tau[left.wheel_idx] = left.wheel_forward_sign * m_l
        tau[right.wheel_idx] = right.wheel_forward_sign * m_r
        tau = np.minimum(np.maximum(tau, self._neg_effort), robot.effort_nm)
        out = CoreOutput(q_des, tau, (m_l, m_r), est, gain, ref, self.targets)
        return self._finish(out, t_s, elapsed)
