"""Glue between :class:`whleaper.control.core.BalanceCore` and the compiled tick (``tick.cpp``).

:func:`native_spec` collects the plain data the native core is built from (indices, vectors,
tables: no Pinocchio objects cross the boundary). :class:`NativeTick` runs one tick of a
``BalanceCore`` natively and builds its :class:`~whleaper.control.tick.CoreOutput`. The state one tick
hands the next is the core's :class:`~whleaper.control.tick.TickState` (the estimator's
distance, heading, clock and speed, the LQR references, the IK's flags) with the IK's angles, axles
and counters: it goes into every native call and comes back out, so ``core.reset()``,
``core.estimator.reset()`` or the controller's own IK steps (STAND mode) act on the native tick
too. The pose-target logic is BalanceCore.tick's, in Python. Only public attributes cross.
"""

from __future__ import annotations

import math

import numpy as np

from whleaper.control import estimation
from whleaper.control.estimation import EstimatedState
from whleaper.control.lqr import ScheduledGain
from whleaper.control.pendulum import EquivalentPendulum
from whleaper.control.tick import CoreOutput
from whleaper.errors import InvalidInputError

_NAN = math.nan
# The scalar outputs of NativeCore.tick, in order (tick.cpp kScalarNames).
_SCALARS = ("wheel_torque_left", "wheel_torque_right", "roll", "pitch", "yaw", "theta", "theta_dot", "x", "x_dot",
            "psi", "psi_dot", "m_p", "I_p", "l_p", "tilt_offset", "wheel_track", "yaw_inertia", "theta_eq",
            "torque_eq", "in_range", "x_ref", "psi_ref", "ik_steps", "ik_failures", "ik_converged",
            "refresh_targets", "slip")


def native_spec(core) -> dict:
    """The constructor data of ``NativeCore`` for a (Python) ``BalanceCore``."""
    robot, est, ik, ff, schedule = core.robot, core.estimator, core.ik, core.feedforward, core.schedule
    model, qmap = robot.model, robot.configuration_map
    if tuple(robot.legs) != ("left", "right") or ik.sides != ("left", "right"):
        raise ValueError("the native tick expects the legs (left, right)")
    legs = [dict(pose_idx=leg.pose_idx.tolist(), pose_idx_v=[int(k) for k in leg.pose_idx_v],
                 wheel_joint_id=leg.wheel_joint_id, wheel_center_frame_id=leg.wheel_center_frame_id,
                 wheel_parent_joint_id=leg.wheel_parent_joint_id, wheel_idx=leg.wheel_idx,
                 axle_in_parent=np.asarray(leg.axle_in_parent, float), wheel_forward_sign=float(leg.wheel_forward_sign))
            for leg in robot.legs.values()]
    return dict(
        urdf_path=str(robot.config.urdf_path),
        frame_names=[f.name for f in model.frames], frame_parents=[int(f.parentJoint) for f in model.frames],
        frame_placements=[f.placement.homogeneous for f in model.frames],
        njoints=model.njoints, nq=model.nq, nv=model.nv,
        num_joints=robot.num_joints, rev_k=qmap["rev_k"].tolist(), rev_q=qmap["rev_q"].tolist(),
        cont_k=qmap["cont_k"].tolist(), cont_q=qmap["cont_q"].tolist(), idx_v=robot.idx_v.tolist(),
        q_neutral=qmap["q_neutral"], effort=robot.effort_nm, legs=legs,
        imu_aligned=est.imu_aligned, base_r_imu=est.base_r_imu, wheel_com_at_centre=est.wheel_com_at_centre,
        slip_deadband=estimation.SLIP_DEADBAND_M_S,
        wheel_radius=robot.wheel_radius_m, wheel_mass=robot.wheel_mass_kg, wheel_spin_inertia=robot.wheel_spin_inertia,
        gravity=ff.gravity_m_s2, weight=ff.weight_n, dt=core.dt,
        l_grid=schedule.l_grid.tolist(), i_grid=schedule.i_grid.tolist(), b_grid=schedule.b_grid.tolist(),
        table=schedule.table.ravel().tolist(), k_yaw=schedule.k_yaw.ravel().tolist(),
        ik_lower=ik.lower, ik_upper=ik.upper, ik_posture=ik.posture, ik_pin_q=ik.pin_q_idx.tolist(),
        ik_iterations=core.ik_iterations,
        ik_settings=dict(position_weight=ik.settings.position_weight, angle_weight=ik.settings.angle_weight,
                         damping=ik.settings.damping, damping_gain=ik.settings.damping_gain,
                         posture_weight=ik.settings.posture_weight,
                         converged_step_rad=ik.settings.converged_step_rad),
    )


def _targets_array(targets) -> np.ndarray:
    """Per-leg targets as rows ``[centre (3), heading, camber]``, NaN for a free angle."""
    rows = []
    for side in ("left", "right"):
        t = targets[side]
        rows.append((*np.asarray(t.wheel_center_m, float).tolist(),
                     _NAN if t.heading_rad is None else t.heading_rad, _NAN if t.camber_rad is None else t.camber_rad))
    return np.array(rows)


class NativeTick:
    """Runs ``BalanceCore.tick`` of one core natively (``module``: the loaded extension)."""

    def __init__(self, core, module):
        self.native = module.NativeCore(native_spec(core))
        layout = self.native.layout()
        if tuple(layout.pop("scalar_names")) != _SCALARS:
            raise RuntimeError("tick.cpp's scalar outputs differ from bridge.py's")
        self._s = {name: slice(at, at + n) for name, (at, n) in layout.items()}
        self._wheels = (core.robot.wheel_mass_kg, core.robot.wheel_spin_inertia, core.robot.wheel_radius_m)
        self._pushed_targets = None  # the core.targets object the native core holds
        self._pushed_axles = (None, None)  # the ik.axles arrays the native core holds

    def tick(self, core, t_s: float, quat: np.ndarray, gyro: np.ndarray, q_meas: np.ndarray, dq_meas: np.ndarray,
             pose, speed: float, yaw_rate: float, ref_dt: float):
        """One tick from checked inputs (BalanceCore.tick has checked them); the references
        advance by ``ref_dt``."""
        ik, state = core.ik, core.state
        mem = state.estimator
        core.update_targets(pose)
        run_ik = not state.ik_converged
        if run_ik:
            axles = ik.axles
            if axles["left"] is not self._pushed_axles[0] or axles["right"] is not self._pushed_axles[1]:
                self.native.set_axles(np.array([axles["left"], axles["right"]]))  # IK stepped in Python
                self._pushed_axles = (axles["left"], axles["right"])
            if core.targets is not self._pushed_targets:
                used = core.target_axles
                self.native.set_targets(_targets_array(core.targets), np.array([used["left"], used["right"]]))
                self._pushed_targets = core.targets
        psi_ref, psi, t_prev = state.psi_ref_rad, mem.psi_rad, mem.t_prev_s
        try:
            out = self.native.tick(t_s, quat, gyro, q_meas, dq_meas, speed, yaw_rate, state.x_ref_m,
                                   _NAN if psi_ref is None else psi_ref, mem.x_m, _NAN if psi is None else psi,
                                   _NAN if t_prev is None else t_prev,
                                   0.0 if mem.x_dot_prev_m_s is None else mem.x_dot_prev_m_s, ik.q, run_ik, ref_dt)
        except ValueError as exc:  # time not increasing, non-unit quaternion: InvalidInputError as in Python
            raise InvalidInputError(str(exc)) from None
        s = self._s
        (m_l, m_r, roll, pitch, yaw, theta, theta_dot, x, x_dot, psi, psi_dot, m_p, i_p, l_p, tilt, track,
         yaw_inertia, theta_eq, torque_eq, in_range, x_ref, psi_ref, steps, failures, converged,
         refresh, slip) = out[s["scalars"]].tolist()
        mem.x_m, mem.psi_rad, mem.t_prev_s, mem.x_dot_prev_m_s = x, psi, t_s, x_dot
        mem.slip_ticks += int(slip)
        state.x_ref_m, state.psi_ref_rad = x_ref, psi_ref
        if run_ik:
            ik.solves += int(steps)
            ik.failures += int(failures)
            ik.q = out[s["ik_q"]].copy()
            axles = out[s["ik_axles"]].reshape(2, 3)
            ik.axles["left"], ik.axles["right"] = left, right = axles[0].copy(), axles[1].copy()
            self._pushed_axles = (left, right)
            state.ik_converged = converged == 1.0
            if refresh == 1.0:
                state.refresh_targets = True
        if in_range != 1.0:
            core.schedule.lookups_out_of_range += 1
        wheel_mass, spin_inertia, radius = self._wheels
        ep = EquivalentPendulum(m_p, i_p, l_p, tilt, out[s["com"]], out[s["axle_midpoint"]], out[s["axle_axis"]],
                                out[s["forward_axis"]], out[s["normal_axis"]], wheel_mass, spin_inertia, radius, track,
                                yaw_inertia, (out[s["centre_left"]], out[s["centre_right"]]),
                                (out[s["axle_left"]], out[s["axle_right"]]),
                                (out[s["contact_left"]], out[s["contact_right"]]))
        state = EstimatedState(out[s["base_rotation"]].reshape(3, 3), roll, pitch, yaw, out[s["omega"]], theta,
                               theta_dot, x, x_dot, psi, psi_dot, ep)
        gain = ScheduledGain(out[s["k_forward"]], out[s["k_yaw"]], theta_eq, torque_eq, in_range == 1.0)
        return CoreOutput(out[s["q_des"]], out[s["tau"]], (m_l, m_r), state, gain, out[s["reference"]], core.targets)
