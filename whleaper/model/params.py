"""Robot parameters: read from the TOML parameter source, inertias derived from solid geometry.

``whleaper/robots/whleaper.toml`` lists the geometry, joint ranges and, per link, the solids (boxes and
cylinders of uniform density) the link is made of. This module turns those solids into a link's
mass, centre of mass and inertia tensor (parallel-axis composition); the URDF generator writes the
result, so every number in the URDF traces back to the parameter file.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from whleaper.errors import InvalidInputError, ParameterError
from whleaper.resources import ROBOTS_DIR

DEFAULT_PARAMETER_FILE = ROBOTS_DIR / "whleaper.toml"
DEFAULT_URDF_FILE = ROBOTS_DIR / "urdf" / "whleaper.urdf"

_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class Solid:
    """A solid box or cylinder of uniform density, placed in a link frame (axis-aligned)."""

    shape: str  # "box" | "cylinder"
    mass: float  # [kg]
    centre: np.ndarray  # [m], in the link frame
    size: tuple[float, float, float] | None = None  # box edges [m]
    radius: float | None = None  # cylinder [m]
    length: float | None = None  # cylinder [m]
    axis: str | None = None  # cylinder axis: "x" | "y" | "z"

    def inertia_about_centre(self) -> np.ndarray:
        """Inertia tensor [kg m^2] about the solid's own centre, in link axes."""
        m = self.mass
        if self.shape == "box":
            a, b, c = self.size
            return np.diag([m * (b * b + c * c), m * (a * a + c * c), m * (a * a + b * b)]) / 12.0
        r, h = self.radius, self.length
        transverse = m * (3.0 * r * r + h * h) / 12.0
        diag = np.full(3, transverse)
        diag[_AXES[self.axis]] = 0.5 * m * r * r
        return np.diag(diag)

    def mirrored(self) -> Solid:
        """The same solid mirrored in the x-z plane (left leg -> right leg)."""
        centre = self.centre * np.array([1.0, -1.0, 1.0])
        return Solid(self.shape, self.mass, centre, self.size, self.radius, self.length, self.axis)


@dataclass(frozen=True)
class LinkInertia:
    """Mass, centre of mass and inertia about the centre of mass of one link."""

    mass: float  # [kg]
    com: np.ndarray  # [m], link frame
    inertia: np.ndarray  # [kg m^2], about com, link axes


def compose(solids: list[Solid]) -> LinkInertia:
    """Composite inertia of several solids (parallel-axis theorem)."""
    mass = sum(s.mass for s in solids)
    com = sum(s.mass * s.centre for s in solids) / mass
    inertia = np.zeros((3, 3))
    for s in solids:
        d = s.centre - com
        inertia += s.inertia_about_centre() + s.mass * (d @ d * np.eye(3) - np.outer(d, d))
    return LinkInertia(mass, com, inertia)


@dataclass(frozen=True)
class JointLimit:
    lower_rad: float  # -inf for a continuous joint
    upper_rad: float  # +inf for a continuous joint
    effort_nm: float
    velocity_rad_s: float


@dataclass(frozen=True)
class RobotParameters:
    """Everything the URDF generator needs, read from the parameter file."""

    name: str
    wheel_joints: tuple[str, str]
    imu_frame: str
    wheel_center_frames: tuple[str, str]
    hip_half_spacing: float
    thigh_length: float
    calf_length: float
    wheel_radius: float
    wheel_width: float
    imu_position: np.ndarray
    limits: dict[str, JointLimit]  # by joint kind ("hip_roll", ...)
    links: dict[str, list[Solid]]  # by link kind ("base", "thigh", ...), left-leg placement

    def link_inertia(self, kind: str, mirrored: bool = False) -> LinkInertia:
        solids = self.links[kind]
        return compose([s.mirrored() for s in solids] if mirrored else solids)

    @property
    def total_mass(self) -> float:
        legs = sum(sum(s.mass for s in v) for k, v in self.links.items() if k != "base")
        return sum(s.mass for s in self.links["base"]) + 2.0 * legs


def _solid(entry: dict, where: str) -> Solid:
    try:
        shape = entry["shape"]
        mass = float(entry["mass"])
        centre = np.array(entry["centre"], dtype=float)
        if shape == "box":
            size = tuple(float(x) for x in entry["size"])
            if len(size) != 3 or min(size) <= 0.0:
                raise ParameterError(f"{where}: box size must be three positive lengths")
            solid = Solid(shape, mass, centre, size=size)
        elif shape == "cylinder":
            axis = entry["axis"]
            if axis not in _AXES:
                raise ParameterError(f"{where}: cylinder axis must be x, y or z, not {axis!r}")
            solid = Solid(shape, mass, centre, radius=float(entry["radius"]),
                          length=float(entry["length"]), axis=axis)
        else:
            raise ParameterError(f"{where}: unknown shape {shape!r} (box or cylinder)")
    except KeyError as exc:
        raise ParameterError(f"{where}: missing key {exc.args[0]!r}") from None
    if mass <= 0.0 or centre.shape != (3,) or not np.all(np.isfinite(centre)):
        raise ParameterError(f"{where}: mass must be positive and centre three finite numbers")
    return solid


def read_toml(path: str | Path, what: str, error: type[Exception] = InvalidInputError) -> dict:
    """A TOML file as a dict; a missing or malformed file is an ``error`` naming ``what`` and ``path``."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise error(f"{what} {path}: {exc}") from None


def load_parameters(path: str | Path = DEFAULT_PARAMETER_FILE) -> RobotParameters:
    """Read and check a robot parameter file (TOML)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ParameterError(f"cannot read parameter file {path}: {exc}") from exc
    try:
        robot, geo = raw["robot"], raw["geometry"]
        limits = {}
        for kind, entry in raw["limits"].items():
            lower = math.radians(entry["lower_deg"]) if "lower_deg" in entry else -math.inf
            upper = math.radians(entry["upper_deg"]) if "upper_deg" in entry else math.inf
            if not lower < upper:
                raise ParameterError(f"limits.{kind}: lower must be below upper")
            limits[kind] = JointLimit(lower, upper, float(entry["effort"]), float(entry["velocity"]))
        links = {kind: [_solid(e, f"links.{kind}[{i}]") for i, e in enumerate(entries)]
                 for kind, entries in raw["links"].items()}
        required = {"base", "hip_roll", "hip_yaw", "thigh", "calf", "wheel"}
        if not required <= links.keys():
            raise ParameterError(f"links: missing {sorted(required - links.keys())}")
        return RobotParameters(
            name=robot["name"],
            wheel_joints=tuple(robot["wheel_joints"]),
            imu_frame=robot["imu_frame"],
            wheel_center_frames=tuple(robot["wheel_center_frames"]),
            hip_half_spacing=float(geo["hip_half_spacing"]),
            thigh_length=float(geo["thigh_length"]),
            calf_length=float(geo["calf_length"]),
            wheel_radius=float(geo["wheel_radius"]),
            wheel_width=float(geo["wheel_width"]),
            imu_position=np.array(geo["imu_position"], dtype=float),
            limits=limits,
            links=links,
        )
    except KeyError as exc:
        raise ParameterError(f"{path}: missing key {exc.args[0]!r}") from None
