"""The kinematics RPC, without transport: JSON-able request dict in, JSON-able reply dict out.

Queries (``rpc/kinematics/<query>``); a pose ``q`` is either a list of the 10 joint angles in wire
order or an object ``{joint name: angle}`` (joints left out take the nominal pose), in radians:

- ``fk``: ``{"q", "frames": [names]}`` → each frame's position [m] and rotation (row-major 3x3)
  in the base frame (default frames: the IMU and both wheel centres);
- ``ik``: ``{"pose": {"height_m", "roll_rad", "split_m", "heading_rad", "twist_rad"}}`` (any left
  out take their defaults) → joint angles, per-leg reachability and errors;
- ``pendulum``: ``{"q"}`` → the equivalent pendulum of the pose;
- ``com``: ``{"q"}`` → total mass and centre of mass in the base frame;
- ``limits``: ``{}`` → every joint's range, velocity and effort limits;
- ``gains``: ``{"q"}`` → the scheduled LQR gain at that pose; ``{}`` → the gain the controller
  uses now (from the service's provider).

Every bad query raises a :class:`~whleaper.errors.WhleaperError` subclass; the service turns it into
an error reply (``messages.error_reply``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pinocchio as pin

from whleaper.control.ik import LegIK, PoseCommand
from whleaper.control.lqr import GainSchedule, ScheduledGain
from whleaper.control.pendulum import equivalent_pendulum
from whleaper.control.wip import yaw_input_gain
from whleaper.errors import InvalidInputError
from whleaper.model.robot import RobotModel, check_scalar, nominal_joint_positions
from whleaper.wire.keys import KINEMATICS_QUERIES
from whleaper.wire.schema import KINEMATICS_RPC, POSE_FIELDS

#: The fields each query takes (whleaper.wire.schema.KINEMATICS_RPC; their values are checked here).
QUERY_FIELDS = KINEMATICS_RPC.op_fields()


def _gain_dict(gain: ScheduledGain, source: str) -> dict:
    return {"source": source, "k_forward": gain.k_forward.tolist(), "k_yaw": gain.k_yaw.tolist(),
            "theta_eq_rad": gain.theta_eq_rad, "torque_eq_nm": gain.torque_eq_nm, "in_range": gain.in_range}


class KinematicsService:
    """Answers kinematics queries with its own model data (safe beside the control loop's)."""

    def __init__(self, robot: RobotModel, schedule: GainSchedule,
                 current_gain: Callable[[], ScheduledGain | None] | None = None):
        self.robot, self.schedule, self.current_gain = robot, schedule, current_gain
        self.data = robot.model.createData()
        self.nominal = nominal_joint_positions(robot)
        self.ik = LegIK(robot, posture=np.concatenate([self.nominal[leg.pose_idx] for leg in robot.legs.values()]))

    def handle(self, query: str, request: dict) -> dict:
        if query not in KINEMATICS_QUERIES:
            raise InvalidInputError(f"unknown query {query!r}; queries are {list(KINEMATICS_QUERIES)}")
        if not isinstance(request, dict):
            raise InvalidInputError("the request must be a JSON object")
        allowed = QUERY_FIELDS[query]
        unknown = set(request) - allowed
        if unknown:
            raise InvalidInputError(f"{query}: unknown field(s) {sorted(unknown)}; fields are {sorted(allowed)}")
        return getattr(self, f"_{query}")(request)

    def pose(self, value) -> np.ndarray:
        """Joint angles from a request's ``q`` (list or {name: angle}), checked against the ranges."""
        robot = self.robot
        if value is None:
            return self.nominal.copy()
        if isinstance(value, dict):
            q = self.nominal.copy()
            for name, angle in value.items():
                q[robot.joint_index(name)] = check_scalar(name, angle)
        elif isinstance(value, list):
            q = robot.check_joints("q", value)
        else:
            raise InvalidInputError(f"q: expected a list of {robot.num_joints} angles or an object, got {type(value).__name__}")
        bad = [robot.joint_names[i] for i in np.flatnonzero((q < robot.lower_rad - 1e-12) | (q > robot.upper_rad + 1e-12))]
        if bad:
            raise InvalidInputError(f"q: outside the joint range for {bad}")
        return q

    def _fk(self, request: dict) -> dict:
        robot = self.robot
        q = self.pose(request.get("q"))
        frames = request.get("frames", ["imu"] + [robot.model.frames[leg.wheel_center_frame_id].name
                                                  for leg in robot.legs.values()])
        if not isinstance(frames, list) or not all(isinstance(f, str) for f in frames):
            raise InvalidInputError("frames: expected a list of frame names")
        ids = [robot.frame_id(name) for name in frames]
        pin.framesForwardKinematics(robot.model, self.data, robot.configuration(q, checked=True))
        return {"frames": {name: {"position_m": self.data.oMf[i].translation.tolist(),
                                  "rotation": self.data.oMf[i].rotation.tolist()} for name, i in zip(frames, ids)}}

    def _ik(self, request: dict) -> dict:
        spec = request.get("pose", {})
        if not isinstance(spec, dict):
            raise InvalidInputError("pose: expected an object")
        unknown = set(spec) - set(POSE_FIELDS)
        if unknown:
            raise InvalidInputError(f"pose: unknown field(s) {sorted(unknown)}; fields are {sorted(POSE_FIELDS)}")
        command = PoseCommand(**{POSE_FIELDS[k]: check_scalar(k, v) for k, v in spec.items()})
        results = self.ik.solve_pose(command)
        q = self.nominal.copy()
        out = {"reachable": {}, "position_error_m": {}, "heading_error_rad": {}, "camber_error_rad": {}}
        for side, res in results.items():
            q[self.robot.legs[side].pose_idx] = res.q
            out["reachable"][side] = res.reachable
            out["position_error_m"][side] = res.position_error_m
            out["heading_error_rad"][side] = res.heading_error_rad
            out["camber_error_rad"][side] = res.camber_error_rad
        out["q"] = q.tolist()
        out["joints"] = dict(zip(self.robot.joint_names, q.tolist()))
        return out

    def _pendulum(self, request: dict) -> dict:
        ep = equivalent_pendulum(self.robot, self.pose(request.get("q")), checked=True)
        out = {}
        for name in ep.__slots__:
            v = getattr(ep, name)
            out[name] = [a.tolist() for a in v] if isinstance(v, tuple) else (v.tolist() if isinstance(v, np.ndarray) else v)
        return out

    def _com(self, request: dict) -> dict:
        robot = self.robot
        q = self.pose(request.get("q"))
        com = pin.centerOfMass(robot.model, self.data, robot.configuration(q, checked=True))
        return {"mass_kg": float(self.data.mass[0]), "com_m": com.tolist()}

    def _limits(self, request: dict) -> dict:
        r = self.robot

        def finite(x):
            return x if math.isfinite(x) else None  # JSON has no infinity: null is unbounded

        return {"joints": [{"name": n, "lower_rad": finite(lo), "upper_rad": finite(hi), "velocity_rad_s": v,
                            "effort_nm": e} for n, lo, hi, v, e in zip(
            r.joint_names, r.lower_rad.tolist(), r.upper_rad.tolist(), r.velocity_limit_rad_s.tolist(), r.effort_nm.tolist())]}

    def _gains(self, request: dict) -> dict:
        if "q" in request:
            ep = equivalent_pendulum(self.robot, self.pose(request["q"]), checked=True)
            return _gain_dict(self.schedule.lookup(ep.l_p, ep.I_p, yaw_input_gain(ep)), "pose")
        gain = self.current_gain() if self.current_gain is not None else None
        if gain is None:
            raise InvalidInputError("gains: the controller is not balancing (no gain in use); give a pose 'q'")
        return _gain_dict(gain, "current")
