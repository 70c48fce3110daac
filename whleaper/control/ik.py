"""Leg inverse kinematics as a QP (ProxSuite), and the pose commands of the teleop.

Per leg, the targets (:class:`LegTargets`) are the wheel-centre position relative to the base, the
wheel heading and the wheel camber. Each IK iteration linearises the tasks at the current joint
angles ``q`` (4 leg joints: hip roll, hip yaw, hip pitch, knee) and solves

    min_δ  ½ Σ_t w_t |J_t δ − e_t|² + ½ λ |δ|² + ½ w_post |q + δ − q_post|²
    s.t.   q_min ≤ q + δ ≤ q_max

where ``e_t`` are task errors (position [m], heading and camber [rad]), ``λ`` a Levenberg-Marquardt
damping that grows with the squared error (short steps far from the target) and vanishes at the
solution, ``q_post`` the posture the leg returns to when a task leaves it free, and the box the
joint ranges (Table I) as hard bounds. The legs are independent, so the legs asked for (both, by
default) share one block-diagonal ProxSuite dense QP, created once and warm-started from its
previous solution. A target outside the workspace ends at the
closest feasible pose (the weighted least-squares optimum inside the bounds) with
``reachable = False``; a joint limit is never exceeded.

Angle definitions, for the wheel axle ``a`` (unit, pointing left) in the base frame:
heading ``= atan2(−a_x, a_y)`` (positive: wheel turned left, counter-clockwise seen from above),
camber ``= asin(a_z)`` (rotation of the wheel about the base x axis, REP-103 roll sign).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import proxsuite

from whleaper.errors import InvalidInputError, ModelConfigurationError, UnknownJointError
from whleaper.model.joints import SIDES
from whleaper.model.robot import RobotModel, check_scalar, check_vector

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_SOLVED = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED


@dataclass(frozen=True)
class LegTargets:
    """Targets of one leg, in the base frame. ``None`` leaves an angle free."""

    wheel_center_m: np.ndarray  # (3,)
    heading_rad: float | None = None
    camber_rad: float | None = None

    def checked(self) -> LegTargets:
        return LegTargets(
            check_vector("wheel_center_m", self.wheel_center_m, 3),
            None if self.heading_rad is None else check_scalar("heading_rad", self.heading_rad),
            None if self.camber_rad is None else check_scalar("camber_rad", self.camber_rad),
        )


@dataclass(frozen=True)
class LegIkResult:
    q: np.ndarray  # (4,) leg joint angles [rad], base -> wheel order
    reachable: bool  # all errors within the tolerances
    position_error_m: float
    heading_error_rad: float  # 0 when the heading is free
    camber_error_rad: float  # 0 when the camber is free
    iterations: int


@dataclass(frozen=True)
class IkSettings:
    position_weight: float = 1.0  # [1/m^2]
    angle_weight: float = 0.05**2  # [1/rad^2]: 1 rad of heading costs as much as 5 cm
    damping: float = 1e-8  # λ floor
    damping_gain: float = 1.0  # λ = damping + damping_gain * (weighted squared error) [1/m^2]
    posture_weight: float = 1e-9
    position_tolerance_m: float = 1e-3  # reachability flag
    angle_tolerance_rad: float = math.radians(0.2)
    max_iterations: int = 100
    converged_step_rad: float = 1e-9


def wheel_angles(axle: np.ndarray) -> tuple[float, float]:
    """(heading, camber) [rad] of a wheel whose unit axle (pointing left) is ``axle``."""
    ax, ay, az = axle
    return math.atan2(-ax, ay), math.asin(max(-1.0, min(1.0, az)))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class LegIK:
    """Persistent, warm-started QP inverse kinematics of one or more legs.

    The legs are independent, so their QP is block diagonal; stacking them in one ProxSuite problem
    costs one solver call a step instead of one per leg. Joint arrays are the legs' pose joints
    concatenated in ``sides`` order (base -> wheel within a leg).
    """

    def __init__(self, robot: RobotModel, sides: tuple[str, ...] | str = ("left", "right"), posture=None,
                 settings: IkSettings = IkSettings()):
        sides = (sides,) if isinstance(sides, str) else tuple(sides)
        for side in sides:
            if side not in robot.legs:
                raise UnknownJointError(f"unknown leg {side!r}; legs are {list(robot.legs)}")
        self.robot, self.sides, self.settings = robot, sides, settings
        self.legs = [robot.legs[side] for side in sides]
        for leg in self.legs:
            if any(robot.joints[k].continuous for k in leg.pose_idx):
                raise ModelConfigurationError(f"leg {leg.side!r}: a continuous joint cannot be a leg pose joint")
        self.sizes = [len(leg.pose_joints) for leg in self.legs]
        self.n = sum(self.sizes)
        offsets = np.cumsum([0] + self.sizes)
        self.slices = {side: slice(int(offsets[i]), int(offsets[i + 1])) for i, side in enumerate(sides)}
        self.data = robot.model.createData()
        idx = np.concatenate([leg.pose_idx for leg in self.legs])
        self.lower, self.upper = robot.lower_rad[idx], robot.upper_rad[idx]
        self._range = (self.lower.copy(), self.upper.copy())  # the joint ranges (set_bounds stays inside)
        self.posture = self.clip(np.zeros(self.n) if posture is None else check_vector("posture", posture, self.n))
        self.q = self.posture.copy()
        self._q_pin = robot.configuration(np.zeros(robot.num_joints), checked=True)
        self.pin_q_idx = np.array([robot.joints[k].idx_q for k in idx])
        self._leg_v = []
        for leg in self.legs:
            v = leg.pose_idx_v
            contiguous = np.array_equal(v, np.arange(v[0], v[0] + len(v)))
            self._leg_v.append(slice(int(v[0]), int(v[0]) + len(v)) if contiguous else v)
        rows = 5 * len(self.legs)
        self._e = np.zeros(rows)
        self._t = [np.zeros((5, 6)) for _ in self.legs]  # task rows as combinations of Jacobian rows
        for tm in self._t:
            tm[:3, :3] = math.sqrt(settings.position_weight) * np.eye(3)
        self._ae = np.zeros((rows, self.n + 1))  # [a | e]: block-diagonal task rows, errors
        self._sqrt_angle_weight = math.sqrt(settings.angle_weight)
        self._diag_end = self.n * (self.n + 2)
        self._make_qp()
        self.solves = 0
        self.failures = 0  # QP steps that did not reach the solver's tolerance
        #: each wheel's axle (base frame) at the last linearisation with an angle target
        self.axles: dict[str, np.ndarray] = {side: ax for side, (_, ax) in self.forward(self.q).items()}

    def set_bounds(self, lower, upper) -> None:
        """Replaces the QP's box (within the joint ranges): a joint whose lower and upper bound
        meet is locked there, as on a robot with fewer DOF. The warm start restarts."""
        lower = np.maximum(check_vector("lower", lower, self.n), self._range[0])
        upper = np.minimum(check_vector("upper", upper, self.n), self._range[1])
        if (lower > upper).any():
            raise InvalidInputError("IK bounds: a lower bound is above its upper bound")
        self.lower, self.upper = lower, upper
        self.q = self.clip(self.q)
        self.posture = self.clip(self.posture)
        self._make_qp()  # (a second init of the same QP object keeps its old box)

    def _make_qp(self) -> None:
        """The persistent box-constrained QP over the legs' joints, boxed by ``lower``/``upper``."""
        self.qp = proxsuite.proxqp.dense.QP(self.n, 0, 0, True)
        self.qp.settings.eps_abs = 1e-10
        self.qp.settings.eps_rel = 0.0
        self.qp.settings.verbose = False
        self.qp.settings.max_iter = 200  # bounded time in the tick; a step that stops short is dropped
        self.qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        self.qp.init(np.eye(self.n), np.zeros(self.n), None, None, None, None, None, self.lower, self.upper)

    def clip(self, q: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(q, self.lower), self.upper)

    def forward(self, q_legs) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Wheel centre [m] and unit axle of each leg at ``q_legs``, in the base frame."""
        q = self._q_pin
        q[self.pin_q_idx] = check_vector("q_legs", q_legs, self.n)
        pin.framesForwardKinematics(self.robot.model, self.data, q)
        return {leg.side: (self.data.oMf[leg.wheel_center_frame_id].translation.copy(),
                           self.robot.axle(self.data, leg.side)) for leg in self.legs}

    def _linearize(self, q_legs: np.ndarray, targets: dict[str, LegTargets]) -> list[tuple[float, float]]:
        """Fill the weighted task rows and errors ``self._ae = [a | e]`` at ``q_legs``.

        Every row is a combination of the wheel-centre frame Jacobian's rows, ``a = T J``: the
        position rows are the linear rows; since ``d(axle)/dq_k = ω_k × axle``, the heading row is
        ``(−a_z a_x/n, −a_z a_y/n, 1) · ω`` (``n = a_x² + a_y²``) and the camber row is
        ``(a_y, −a_x, 0) · ω / sqrt(1 − a_z²)``. Rows of free angles get zero weight.
        Returns per leg the heading and camber errors [rad] (the position error is in ``_e``).
        """
        model, data = self.robot.model, self.data
        q = self._q_pin
        q[self.pin_q_idx] = q_legs
        pin.computeJointJacobians(model, data, q)
        ae, e = self._ae, self._e
        sw = self._sqrt_angle_weight
        errors = []
        for i, (leg, tm, sl, cols) in enumerate(zip(self.legs, self._t, self.slices.values(), self._leg_v)):
            t = targets[leg.side]
            fid = leg.wheel_center_frame_id
            position = pin.updateFramePlacement(model, data, fid).translation
            jac = pin.getFrameJacobian(model, data, fid, _LWA)
            r = 5 * i
            e[r:r + 3] = t.wheel_center_m - position
            e_head = e_camb = 0.0
            if t.heading_rad is None and t.camber_rad is None:
                tm[3:, 3:] = 0.0
            else:
                axle = self.robot.axle(data, leg.side)
                self.axles[leg.side] = axle
                ax, ay, az = axle.tolist()
                if t.heading_rad is None:
                    tm[3, 3:] = 0.0
                else:
                    e_head = _wrap(t.heading_rad - math.atan2(-ax, ay))
                    k = -az / (ax * ax + ay * ay)
                    tm[3, 3], tm[3, 4], tm[3, 5] = sw * k * ax, sw * k * ay, sw
                if t.camber_rad is None:
                    tm[4, 3:] = 0.0
                else:
                    e_camb = t.camber_rad - math.asin(max(-1.0, min(1.0, az)))
                    k = sw / math.sqrt(max(1e-12, 1.0 - az * az))
                    tm[4, 3], tm[4, 4], tm[4, 5] = k * ay, -k * ax, 0.0
            e[r + 3], e[r + 4] = sw * e_head, sw * e_camb
            ae[r:r + 5, sl] = tm @ jac[:, cols]
            errors.append((e_head, e_camb))
        ae[:, -1] = e
        return errors

    def step(self, targets: dict[str, LegTargets], q_legs: np.ndarray | None = None) -> np.ndarray:
        """One QP iteration from ``q_legs`` (default: the last solution); targets already checked.

        The QP's variable is the new joint vector itself, so its box is the constant joint range.
        ``[a | e]ᵀ[a | e]`` gives ``aᵀa``, ``aᵀe`` and ``eᵀe`` in one product.
        """
        s = self.settings
        q = self.q if q_legs is None else q_legs
        self._linearize(q, targets)
        ae = self._ae
        m = ae.T @ ae
        n = self.n
        m.flat[0 : self._diag_end : n + 2] += s.damping + s.damping_gain * float(m[n, n]) + s.posture_weight
        h = m[:n, :n]
        # ½ (x − q)ᵀ H (x − q) − (aᵀe − w_post (q − q_post))ᵀ (x − q)  ->  linear term in x
        g = s.posture_weight * (q - self.posture) - m[:n, n] - h @ q
        self.qp.update(H=h, g=g, update_preconditioner=False)
        self.qp.solve()
        self.solves += 1
        if self.qp.results.info.status != _SOLVED:
            self.failures += 1  # keep the last pose: never command an unsolved step
            return q
        q_new = np.minimum(np.maximum(self.qp.results.x, self.lower), self.upper)  # solver round-off
        self.q = q_new
        return q_new

    def solve(self, targets: dict[str, LegTargets], q0=None, max_iterations: int | None = None) -> dict[str, LegIkResult]:
        """Iterate to convergence (or ``max_iterations``) from ``q0`` (default: last solution)."""
        s = self.settings
        missing = [side for side in self.sides if side not in targets]
        if missing:
            raise InvalidInputError(f"no targets for leg(s) {missing}")
        t = {side: targets[side].checked() for side in self.sides}
        q = self.q if q0 is None else self.clip(check_vector("q0", q0, self.n))
        limit = s.max_iterations if max_iterations is None else max_iterations
        it = 0
        for it in range(1, limit + 1):  # noqa: B007  (the count is reported below)
            q_new = self.step(t, q)
            moved = float(np.abs(q_new - q).max())
            q = q_new
            if moved < s.converged_step_rad:
                break
        out = {}
        self.q = q
        for i, (side, (eh, ec)) in enumerate(zip(self.sides, self._linearize(q, t))):
            ep, eh, ec = float(np.linalg.norm(self._e[5 * i:5 * i + 3])), abs(eh), abs(ec)
            ok = ep <= s.position_tolerance_m and eh <= s.angle_tolerance_rad and ec <= s.angle_tolerance_rad
            out[side] = LegIkResult(q[self.slices[side]].copy(), ok, ep, eh, ec, it)
        return out

    def solve_pose(self, command: PoseCommand, q0=None) -> dict[str, LegIkResult]:
        """Joint angles realising a :class:`PoseCommand` with the wheels' contact points where the
        command puts them (camber included); see :func:`leg_targets_for_pose`."""
        return _solve_pose(self, command, q0)


def _solve_pose(ik: LegIK, command: PoseCommand, q0=None) -> dict[str, LegIkResult]:
    """Camber moves the contact point and the contact point moves the target: each QP step takes
    its targets from the wheels' axles where the last step started, until the legs stop moving
    (``converged_step_rad``); then :meth:`LegIK.solve` from there reports the result.
    Warm-started (``q0`` None), the first targets take the axles of the last solution: the same
    pose asked again costs two QP steps. (Solving to convergence for each axle guess in turn took
    ~30 steps for a cambered pose asked again, and still left its axles 5e-8 apart.)"""
    s = ik.settings
    if q0 is None:
        q, axles = ik.q, dict(ik.axles)
    else:
        q = ik.clip(check_vector("q0", q0, ik.n))
        axles = {side: axle for side, (_, axle) in ik.forward(q).items()}
    for _ in range(s.max_iterations):
        q_new = ik.step(leg_targets_for_pose(ik.robot, command, axles), q)
        axles = dict(ik.axles)  # at q, where the step linearised
        moved = float(np.abs(q_new - q).max())
        q = q_new
        if moved < s.converged_step_rad:
            break
    return ik.solve(leg_targets_for_pose(ik.robot, command, axles), q0=q)


@dataclass(frozen=True)
class PoseCommand:
    """The body pose the teleop asks for (docs/design.md §4; the fields: docs/protocol.md, teleop),
    all relative to the ground under the robot.

    ``base_height_m``: base origin (hip centres) above the ground; ``base_roll_rad``: base roll, REP-103
    sign (positive: left side up); ``leg_split_m``: extra lateral spread of the wheels beyond the hip
    spacing; ``wheel_heading_rad``: both wheels' heading relative to the ground frame (positive: left);
    ``base_twist_rad``: base yaw relative to the wheels, made by the hip-yaw joints (positive: base
    turns left); ``wheel_forward_m``: wheel centres ahead of the base origin; ``wheel_toe_rad``: each
    wheel's heading turned outward by this much on top of ``wheel_heading_rad`` (left wheel left,
    right wheel right; negative: toe-in), which lets the wheels roll apart or together.
    """

    base_height_m: float = 0.52
    base_roll_rad: float = 0.0
    leg_split_m: float = 0.0
    wheel_heading_rad: float = 0.0
    base_twist_rad: float = 0.0
    wheel_forward_m: float = 0.0
    wheel_toe_rad: float = 0.0

    def towards(self, other: PoseCommand, a: float) -> PoseCommand:
        """The pose ``a`` of the way (0 to 1) from this one to ``other``, field by field."""
        b = 1.0 - a
        return PoseCommand(b * self.base_height_m + a * other.base_height_m, b * self.base_roll_rad + a * other.base_roll_rad,
                           b * self.leg_split_m + a * other.leg_split_m,
                           b * self.wheel_heading_rad + a * other.wheel_heading_rad,
                           b * self.base_twist_rad + a * other.base_twist_rad,
                           b * self.wheel_forward_m + a * other.wheel_forward_m, b * self.wheel_toe_rad + a * other.wheel_toe_rad)

    def checked(self) -> PoseCommand:
        values = (self.base_height_m, self.base_roll_rad, self.leg_split_m, self.wheel_heading_rad,
                  self.base_twist_rad, self.wheel_forward_m, self.wheel_toe_rad)
        try:
            if math.isfinite(sum(values)):
                return self
        except TypeError:
            pass
        return PoseCommand(*(check_scalar(k, getattr(self, k)) for k in self.__dataclass_fields__))


def leg_targets_for_pose(robot: RobotModel, command: PoseCommand,
                         axles: dict[str, np.ndarray] | None = None) -> dict[str, LegTargets]:
    """Per-leg targets that realise a :class:`PoseCommand` with both wheels on the ground.

    Ground frame: origin on the ground under the base origin, z up, x along the wheels. The wheels
    touch the ground at ``(wheel_forward, ±(track/2), 0)``, with ``track`` the hip spacing plus the
    leg split; the base is at height ``h`` with attitude ``Rz(twist) Rx(roll)``. A wheel whose axle is
    ``a`` has its centre ``R`` from the contact along ``unit(z − (z·a) a)``: straight above it for an
    upright wheel, ``R sin c`` inward and ``R cos c`` high for a camber ``c``. ``axles`` are the
    wheels' current axles in the base frame (``LegIK.axles``); without them the wheels are taken as
    upright (at 20° of camber the centre is then 5 mm low and 31 mm to the side for Whleaper's
    wheels), and :meth:`LegIK.solve_pose` iterates the two to agreement. Each target is the
    centre seen from the base; the camber itself is left free.
    """
    cmd = command.checked()
    hips = robot.hip_centers
    half_track = 0.5 * abs(float(hips["left"][1] - hips["right"][1])) + 0.5 * cmd.leg_split_m
    # rot = Rz(twist) Rx(roll); targets are rotᵀ (centre − base), written out on floats.
    cz, sz = math.cos(cmd.base_twist_rad), math.sin(cmd.base_twist_rad)
    cx, sx = math.cos(cmd.base_roll_rad), math.sin(cmd.base_roll_rad)
    r00, r01, r02 = cz, -sz * cx, sz * sx
    r10, r11, r12 = sz, cz * cx, -cz * sx
    r20, r21, r22 = 0.0, sx, cx
    radius = robot.wheel_radius_m
    out = {}
    for side, sign in zip(SIDES, (1.0, -1.0)):
        # Heading: the ground-frame axle (−sin δ, cos δ, 0) seen from the base.
        delta = cmd.wheel_heading_rad + sign * cmd.wheel_toe_rad
        gx, gy = -math.sin(delta), math.cos(delta)
        ax, ay = r00 * gx + r10 * gy, r01 * gx + r11 * gy
        heading_base = math.atan2(-ax, ay)
        ox, oy, oz = 0.0, 0.0, radius  # contact -> centre, ground frame
        if axles is not None:
            bx, by, bz = check_vector(f"axles[{side}]", axles[side], 3).tolist()
            a0, a1, a2 = r00 * bx + r01 * by + r02 * bz, r10 * bx + r11 * by + r12 * bz, r20 * bx + r21 * by + r22 * bz
            ux, uy, uz = -a2 * a0, -a2 * a1, 1.0 - a2 * a2
            k = radius / math.sqrt(ux * ux + uy * uy + uz * uz)
            ox, oy, oz = k * ux, k * uy, k * uz
        dx, dy, dz = cmd.wheel_forward_m + ox, sign * half_track + oy, oz - cmd.base_height_m
        centre = np.array((r00 * dx + r10 * dy + r20 * dz, r01 * dx + r11 * dy + r21 * dz,
                           r02 * dx + r12 * dy + r22 * dz))
        out[side] = LegTargets(centre, heading_base, None)
    return out


__all__ = ["LegTargets", "LegIkResult", "IkSettings", "LegIK", "PoseCommand", "leg_targets_for_pose",
           "wheel_angles"]
