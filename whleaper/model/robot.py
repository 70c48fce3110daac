"""The robot model: a Pinocchio model with a free-flyer base, joint order, limits and frames.

:class:`RobotModel` loads any URDF whose two wheel joints are named in its :class:`RobotConfig`
(Whleaper's by default, but also e.g. Upkie's). It owns the mapping between the library's joint
arrays (one angle per actuated joint, in ``joint_names`` order) and Pinocchio's configuration
vector (where a continuous joint takes two numbers, cos and sin), checks every input array, and
finds each leg as the chain of joints from the base to a wheel.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from whleaper.errors import (
    MissingWheelJointError,
    ModelConfigurationError,
    NonFiniteInputError,
    ShapeMismatchError,
    UnknownFrameError,
    UnknownJointError,
)
from whleaper.model.joints import JOINT_NAMES, SIDES, WHEEL_JOINT_NAMES
from whleaper.model.params import DEFAULT_PARAMETER_FILE, DEFAULT_URDF_FILE, load_parameters

_add_reduce = np.add.reduce


def check_vector(name: str, value, size: int) -> np.ndarray:
    """``value`` as a float array of shape ``(size,)``, or a typed error naming ``name``."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ShapeMismatchError(f"{name}: not an array of numbers ({exc})") from None
    if arr.shape != (size,):
        raise ShapeMismatchError(f"{name}: expected shape ({size},), got {arr.shape}")
    if not math.isfinite(_add_reduce(arr)):  # NaN or inf propagate into the sum: one reduction
        bad = np.flatnonzero(~np.isfinite(arr)).tolist()
        if not bad:  # finite values whose sum overflows: no physical quantity is that large
            raise NonFiniteInputError(f"{name}: values too large to be physical (sum overflows)")
        raise NonFiniteInputError(f"{name}: non-finite value at index {bad}")
    return arr


def check_scalar(name: str, value) -> float:
    """``value`` as a finite float, or a typed error naming ``name``."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ShapeMismatchError(f"{name}: expected a number, got {type(value).__name__}") from None
    if not math.isfinite(x):
        raise NonFiniteInputError(f"{name}: non-finite value {x}")
    return x


@dataclass(frozen=True)
class RobotConfig:
    """What the library must be told about a robot beyond its URDF.

    Only ``urdf_path`` and ``wheel_joints`` are required. The wheel radius defaults to the radius of
    the largest cylinder or sphere collision shape on the wheel (or a link fixed to it); the wheel
    centres default to the wheel joints' origins, which lie on the axles.
    """

    urdf_path: Path
    wheel_joints: tuple[str, str]  # (left, right)
    joint_names: tuple[str, ...] | None = None  # actuated joints, array order; default: URDF order
    wheel_radius_m: float | None = None
    wheel_center_frames: tuple[str, str] | None = None
    imu_frame: str | None = None


def whleaper_config(parameter_file: Path = DEFAULT_PARAMETER_FILE, urdf_path: Path = DEFAULT_URDF_FILE) -> RobotConfig:
    """The configuration of the nominal Whleaper, read from its parameter file."""
    params = load_parameters(parameter_file)
    return RobotConfig(
        urdf_path=Path(urdf_path),
        wheel_joints=params.wheel_joints,
        joint_names=JOINT_NAMES,
        wheel_radius_m=params.wheel_radius,
        wheel_center_frames=params.wheel_center_frames,
        imu_frame=params.imu_frame,
    )


def _wheel_radius_from_urdf(urdf_path: Path, wheel_joint: str) -> float | None:
    """Largest collision cylinder or sphere radius on the wheel and the links fixed to it (a hub
    motor's rotor may carry a smaller cylinder than the tyre)."""
    root = ET.parse(urdf_path).getroot()
    joints = root.findall("joint")
    child = next((j.find("child").get("link") for j in joints if j.get("name") == wheel_joint), None)
    links = {link.get("name"): link for link in root.findall("link")}
    queue = [child] if child else []
    radii = []
    while queue:
        name = queue.pop(0)
        link = links.get(name)
        if link is not None:
            radii += [float(shape.get("radius")) for shape in link.findall("collision/geometry/*")
                      if shape.tag in ("cylinder", "sphere") and shape.get("radius")]
        queue += [j.find("child").get("link") for j in joints
                  if j.get("type") == "fixed" and j.find("parent").get("link") == name]
    return max(radii) if radii else None


@dataclass(frozen=True)
class JointInfo:
    name: str
    joint_id: int  # Pinocchio joint index
    idx_q: int
    idx_v: int
    continuous: bool  # two configuration numbers (cos, sin)
    lower_rad: float
    upper_rad: float
    effort_nm: float
    velocity_rad_s: float


@dataclass
class Leg:
    """One leg: the joints from the base to the wheel, and the wheel."""

    side: str
    pose_joints: tuple[str, ...]  # base -> wheel, wheel excluded
    wheel_joint: str
    wheel_joint_id: int
    wheel_center_frame_id: int
    wheel_axis_local: np.ndarray  # wheel joint axis in the wheel joint frame, pointing left
    wheel_parent_joint_id: int  # the joint the wheel hangs from (the axle does not spin with it)
    axle_in_parent: np.ndarray  # the wheel axis (pointing left) in that parent joint's frame
    pose_idx: np.ndarray = field(repr=False)  # indices of pose_joints in the joint array
    pose_idx_v: np.ndarray = field(repr=False)  # their Pinocchio velocity indices
    wheel_idx: int = 0  # index of the wheel in the joint array
    wheel_idx_v: int = 0
    wheel_forward_sign: float = 1.0  # +1 if a positive wheel velocity rolls the robot forward
    axle_column: int | None = None  # set when axle_in_parent is ± a unit axis
    axle_column_sign: float = 1.0


class RobotModel:
    """Pinocchio model of a two-wheeled robot with a free-flyer base.

    Joint arrays (positions, velocities, torques) always have one entry per actuated joint in
    :attr:`joint_names` order. Pinocchio configurations built by :meth:`configuration` place the
    base at the origin with the given orientation (identity by default), so a frame's placement is
    then expressed in the base frame.
    """

    def __init__(self, config: RobotConfig):
        self.config = config
        path = Path(config.urdf_path)
        if not path.is_file():
            raise ModelConfigurationError(f"URDF not found: {path}")
        try:
            self.model: pin.Model = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer())
        except (RuntimeError, ValueError) as exc:
            raise ModelConfigurationError(f"cannot load URDF {path}: {exc}") from exc
        self.data: pin.Data = self.model.createData()
        model = self.model
        urdf_joints = [n for n in model.names[2:]]  # 0: universe, 1: free flyer
        for wheel in config.wheel_joints:
            if wheel not in urdf_joints:
                raise MissingWheelJointError(
                    f"wheel joint {wheel!r} is not in {path.name}; its joints are {urdf_joints}")
        names = tuple(config.joint_names) if config.joint_names is not None else tuple(urdf_joints)
        if len(set(names)) != len(names):
            raise ModelConfigurationError(f"duplicate joint names in {names}")
        self.joint_names: tuple[str, ...] = names
        self.num_joints = len(names)
        self._index = {}
        infos = []
        for k, name in enumerate(names):
            if name not in urdf_joints:
                raise UnknownJointError(f"joint {name!r} is not in {path.name}; its joints are {urdf_joints}")
            jid = model.getJointId(name)
            jm = model.joints[jid]
            if jm.nv != 1:
                raise ModelConfigurationError(f"joint {name!r} has {jm.nv} DOF; only 1-DOF joints are supported")
            continuous = jm.nq == 2
            lo = -math.inf if continuous else float(model.lowerPositionLimit[jm.idx_q])
            hi = math.inf if continuous else float(model.upperPositionLimit[jm.idx_q])
            infos.append(JointInfo(name, jid, jm.idx_q, jm.idx_v, continuous, lo, hi,
                                   float(model.effortLimit[jm.idx_v]), float(model.velocityLimit[jm.idx_v])))
            self._index[name] = k
        self.joints: tuple[JointInfo, ...] = tuple(infos)
        self.lower_rad = np.array([j.lower_rad for j in infos])
        self.upper_rad = np.array([j.upper_rad for j in infos])
        self.effort_nm = np.array([j.effort_nm for j in infos])
        self.velocity_limit_rad_s = np.array([j.velocity_rad_s for j in infos])
        self.idx_v = np.array([j.idx_v for j in infos])
        rev = [k for k, j in enumerate(infos) if not j.continuous]
        cont = [k for k, j in enumerate(infos) if j.continuous]
        self._rev_k, self._rev_q = np.array(rev, int), np.array([infos[k].idx_q for k in rev], int)
        self._cont_k = np.array(cont, int)
        self._cont_q = np.array([infos[k].idx_q for k in cont], int)
        self._q_neutral = pin.neutral(model)
        self.total_mass_kg = float(pin.computeTotalMass(model))

        if config.wheel_radius_m is not None:
            self.wheel_radius_m = check_scalar("wheel_radius_m", config.wheel_radius_m)
        else:
            radius = _wheel_radius_from_urdf(path, config.wheel_joints[0])
            if radius is None:
                raise ModelConfigurationError(
                    f"no cylinder or sphere collision on wheel {config.wheel_joints[0]!r}: give wheel_radius_m")
            self.wheel_radius_m = radius
        self.imu_frame_id = self.frame_id(config.imu_frame) if config.imu_frame else None
        if self.imu_frame_id is not None and model.frames[self.imu_frame_id].parentJoint != 1:
            raise ModelConfigurationError(f"IMU frame {config.imu_frame!r} must be fixed to the base")
        self.legs: dict[str, Leg] = {}
        self._build_legs()

    # -- construction helpers ------------------------------------------------------------------

    def _build_legs(self) -> None:
        model, data = self.model, self.data
        q = self._q_neutral.copy()
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        centre_frames = self.config.wheel_center_frames or (None, None)
        for side, wheel, centre in zip(SIDES, self.config.wheel_joints, centre_frames):
            jid = model.getJointId(wheel)
            if wheel not in self._index:
                raise ModelConfigurationError(f"wheel joint {wheel!r} must be one of the actuated joints")
            chain = [model.names[j] for j in model.supports[jid] if j > 1 and j != jid]
            for name in chain:
                if name not in self._index:
                    raise ModelConfigurationError(f"leg joint {name!r} must be one of the actuated joints")
            if centre is None:
                fid = model.addFrame(pin.Frame(f"{wheel}_axle_origin", jid, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
                self.data = data = model.createData()
                pin.computeJointJacobians(model, data, q)
                pin.updateFramePlacements(model, data)
            else:
                fid = self.frame_id(centre)
            # The wheel axis in its joint frame: the angular part of its motion subspace.
            axis = pin.getJointJacobian(model, data, jid, pin.ReferenceFrame.LOCAL)[3:, model.joints[jid].idx_v].copy()
            parent = model.parents[jid]
            self.legs[side] = Leg(side, tuple(chain), wheel, jid, fid, axis, parent,
                                  model.jointPlacements[jid].rotation @ axis,
                                  np.array([self._index[n] for n in chain], int),
                                  np.array([model.joints[model.getJointId(n)].idx_v for n in chain], int),
                                  self._index[wheel], model.joints[jid].idx_v)
        #: position of each leg's first joint (the wheel's, for a robot without legs) in the base frame
        self.hip_centers = {side: model.jointPlacements[model.getJointId((*leg.pose_joints, leg.wheel_joint)[0])].translation.copy()
                            for side, leg in self.legs.items()}
        # Orient each wheel axis to point left (from the right wheel centre to the left one).
        left_c = data.oMf[self.legs["left"].wheel_center_frame_id].translation
        right_c = data.oMf[self.legs["right"].wheel_center_frame_id].translation
        lateral = left_c - right_c
        if np.linalg.norm(lateral) < 1e-6:
            raise ModelConfigurationError("the two wheel centres coincide")
        for leg in self.legs.values():
            axis_world = data.oMi[leg.wheel_joint_id].rotation @ leg.wheel_axis_local
            sign = 1.0 if axis_world @ lateral > 0.0 else -1.0
            leg.wheel_axis_local = sign * leg.wheel_axis_local
            leg.axle_in_parent = sign * leg.axle_in_parent
            k = int(np.argmax(np.abs(leg.axle_in_parent)))
            if abs(abs(leg.axle_in_parent[k]) - 1.0) < 1e-12:
                leg.axle_column, leg.axle_column_sign = k, float(np.sign(leg.axle_in_parent[k]))
        # Wheels (with everything that turns with them): mass, and spin inertia about the axles.
        pin.crba(model, data, q, pin.Convention.WORLD)
        self.wheel_mass_kg = 0.0
        self.wheel_spin_inertia = 0.0
        for side, leg in self.legs.items():
            y = data.oYcrb[leg.wheel_joint_id]
            a = self.axle(data, side)
            self.wheel_mass_kg += float(y.mass)
            self.wheel_spin_inertia += float(a @ y.inertia @ a)
            # A positive rotation about a left-pointing axis rolls the wheel forward.
            leg.wheel_forward_sign = sign

    @property
    def configuration_map(self) -> dict[str, np.ndarray]:
        """How a joint vector maps into Pinocchio's configuration (:meth:`configuration`): the
        revolute joints' indices and their ``q`` slots, the continuous (wheel) joints' indices and
        their ``(cos, sin)`` slots, and the neutral configuration the rest comes from. The
        compiled tick builds the same map from it."""
        return dict(rev_k=self._rev_k.copy(), rev_q=self._rev_q.copy(), cont_k=self._cont_k.copy(),
                    cont_q=self._cont_q.copy(), q_neutral=self._q_neutral.copy())

    # -- lookups ------------------------------------------------------------------------------

    def joint_index(self, name: str) -> int:
        """Index of joint ``name`` in the library's joint arrays."""
        try:
            return self._index[name]
        except KeyError:
            raise UnknownJointError(f"unknown joint {name!r}; joints are {list(self.joint_names)}") from None

    def frame_id(self, name: str) -> int:
        """Pinocchio frame index of ``name`` (body or operational frames first)."""
        if not self.model.existFrame(name):
            raise UnknownFrameError(f"unknown frame {name!r}")
        return self.model.getFrameId(name)

    def joint_vector(self, values: dict[str, float], default: float = 0.0) -> np.ndarray:
        """A joint array from a ``{joint name: value}`` mapping (unknown names raise)."""
        out = np.full(self.num_joints, float(default))
        for name, value in values.items():
            out[self.joint_index(name)] = check_scalar(name, value)
        return out

    # -- conversions ---------------------------------------------------------------------------

    def check_joints(self, name: str, value) -> np.ndarray:
        return check_vector(name, value, self.num_joints)

    def configuration(self, joint_positions, base_quat_xyzw=None, base_position=None, *, checked: bool = False) -> np.ndarray:
        """Pinocchio configuration from joint angles [rad] (and optionally the base pose)."""
        qj = joint_positions if checked else self.check_joints("joint_positions", joint_positions)
        q = self._q_neutral.copy()
        q[self._rev_q] = qj[self._rev_k]
        if self._cont_k.size:
            angles = qj[self._cont_k]
            q[self._cont_q] = np.cos(angles)
            q[self._cont_q + 1] = np.sin(angles)
        if base_quat_xyzw is not None:
            q[3:7] = base_quat_xyzw
        if base_position is not None:
            q[0:3] = base_position
        return q

    def velocity(self, joint_velocities, base_angular=None, base_linear=None, *, checked: bool = False) -> np.ndarray:
        """Pinocchio velocity from joint velocities [rad/s]; base twist in the base frame."""
        dq = joint_velocities if checked else self.check_joints("joint_velocities", joint_velocities)
        v = np.zeros(self.model.nv)
        v[self.idx_v] = dq
        if base_linear is not None:
            v[0:3] = base_linear
        if base_angular is not None:
            v[3:6] = base_angular
        return v

    def joint_positions_from_configuration(self, q: np.ndarray) -> np.ndarray:
        out = np.zeros(self.num_joints)
        out[self._rev_k] = q[self._rev_q]
        if self._cont_k.size:
            out[self._cont_k] = np.arctan2(q[self._cont_q + 1], q[self._cont_q])
        return out

    def clamp_positions(self, joint_positions) -> np.ndarray:
        """Joint angles clipped to their ranges (continuous joints unchanged)."""
        return np.clip(self.check_joints("joint_positions", joint_positions), self.lower_rad, self.upper_rad)

    def random_positions(self, rng: np.random.Generator, margin_rad: float = 0.0) -> np.ndarray:
        """Uniform random joint angles inside the ranges (continuous joints in [-pi, pi])."""
        lo = np.where(np.isfinite(self.lower_rad), self.lower_rad + margin_rad, -math.pi)
        hi = np.where(np.isfinite(self.upper_rad), self.upper_rad - margin_rad, math.pi)
        return rng.uniform(lo, hi)

    def axle(self, data: pin.Data, side: str) -> np.ndarray:
        """Unit axle (pointing left) of a wheel, from ``data`` after forward kinematics.

        Read from the wheel's parent joint, which every kinematics routine updates when it updates
        the wheel centre (a frame Jacobian of the centre does not always place the wheel joint).
        Always a new array: Pinocchio's ``.rotation`` is a view into ``data``, which the next
        kinematics call overwrites.
        """
        leg = self.legs[side]
        if leg.axle_column is not None:  # axle along a parent axis: read one column (cheaper)
            column = data.oMi[leg.wheel_parent_joint_id].rotation[:, leg.axle_column]
            return column.copy() if leg.axle_column_sign > 0.0 else -column
        return data.oMi[leg.wheel_parent_joint_id].rotation @ leg.axle_in_parent

    def imu_placement(self) -> pin.SE3:
        """Placement of the IMU frame in the base frame."""
        if self.imu_frame_id is None:
            return pin.SE3.Identity()
        return self.model.frames[self.imu_frame_id].placement


def load_whleaper() -> RobotModel:
    """The nominal Whleaper model from ``whleaper/robots/urdf/whleaper.urdf``."""
    return RobotModel(whleaper_config())


def nominal_joint_positions(robot: RobotModel, hip_pitch_rad: float = -math.pi / 6, knee_rad: float = math.pi / 3) -> np.ndarray:
    """Whleaper's nominal pose (knee 60 deg, hip pitch -30 deg: wheel under the hip)."""
    values = {}
    for side in SIDES:
        values[f"{side}_hip_pitch"] = hip_pitch_rad
        values[f"{side}_knee"] = knee_rad
    return robot.joint_vector(values)


__all__ = [
    "RobotConfig", "RobotModel", "Leg", "JointInfo", "check_vector", "check_scalar",
    "whleaper_config", "load_whleaper", "nominal_joint_positions", "WHEEL_JOINT_NAMES",
]
