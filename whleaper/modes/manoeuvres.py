"""Manoeuvres: short, scripted motions on top of the operator's command, while LQR keeps balance.

Every manoeuvre is a small :class:`Manoeuvre`: given the time since it started and the operator's
filtered command (the teleop values), it returns *offsets* to add to that command. Offsets start
and end at zero with zero rate (raised-cosine and smoothstep ramps), so a manoeuvre blends in and
out smoothly; stopping one early blends its offsets out over ``BLEND_S``. The controller adds the
offsets, clamps the result to the teleop ranges, and runs the usual SLIDE tick on it: the IK (with
its hard joint bounds) makes the pose, the LQR balances and steers.

The command fields (teleop names): ``speed_m_s``, ``yaw_rate_rad_s``, ``height_m``, ``roll_rad``,
``split_m``, ``heading_rad``, ``twist_rad``, and ``toe_rad`` (each wheel's heading turned outward,
a manoeuvre-only field: the operator has no axis for it), and ``twist_acc_rad_s2`` (the base's
commanded angular acceleration on its hips, for the controller's reaction feed-forward).

=====================  ===============================================================  ==========
name                   what it does                                                     needs
=====================  ===============================================================  ==========
``twist``              base yaw +A, −A and back by the hip-yaw joints, wheels still     hip_yaw
                       (``by="wheels"``: the same yaw profile by wheel differential,
                       what a robot without hip yaw can do)
``obstacle_avoidance`` legs bifurcated by ``split_m`` with hip roll, each wheel toed     hip_roll
                       out (hip yaw) along its path while the legs spread and in while
                       they close, so the spread costs little side slip; held, closed
``skate_turn``         a turn of ``angle_deg`` at the current speed on radius            hip_yaw
                       ``radius_m``: yaw rate, wheels steered into the turn by hip yaw,
                       the base leaning in
``knee_swing``         alternating knee flexion: one leg shortens as the other extends,  hip_roll
                       the base rolling with them, legs slightly spread
``squat``              deep height changes: down to ``low_m``, up to ``high_m``, back   —
=====================  ===============================================================  ==========

A manoeuvre that needs a locked joint kind is refused with the reason (:meth:`check`).
"""

from __future__ import annotations

import abc
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar

from whleaper.errors import InvalidInputError

BLEND_S = 0.3  # [s] offsets of a manoeuvre stopped early fade out over this long
FIELDS = ("speed_m_s", "yaw_rate_rad_s", "height_m", "roll_rad", "split_m", "heading_rad", "twist_rad", "toe_rad",
          "twist_acc_rad_s2")


def smoothstep(u: float) -> float:
    """0 → 1 with zero slope at both ends (cubic); clamped outside [0, 1]."""
    u = min(max(u, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


def smoothstep_rate(u: float) -> float:
    """d smoothstep / du."""
    return 6.0 * u * (1.0 - u) if 0.0 < u < 1.0 else 0.0


def plateau(t: float, ramp_s: float, hold_s: float) -> tuple[float, float]:
    """(value, rate) of a smooth 0 → 1 → 0 pulse: ramp up over ``ramp_s``, hold ``hold_s``, ramp down."""
    if t < ramp_s:
        return smoothstep(t / ramp_s), smoothstep_rate(t / ramp_s) / ramp_s
    t -= ramp_s + hold_s
    if t < 0.0:
        return 1.0, 0.0
    return 1.0 - smoothstep(t / ramp_s), -smoothstep_rate(t / ramp_s) / ramp_s


_TWIST_PEAK = math.sin(2.0 * math.pi / 3.0) * 1.5 / 2.0  # max of sin(x) (1 − cos x) / 2


def twist_profile(u: float) -> tuple[float, float]:
    """(value, d/du) of one twist cycle over u in [0, 1]: +1 at u = 1/3, −1 at 2/3, 0 with zero
    slope at both ends (``sin(2πu) (1 − cos 2πu) / 2``, normalised)."""
    if not 0.0 < u < 1.0:
        return 0.0, 0.0
    x = 2.0 * math.pi * u
    value = math.sin(x) * (1.0 - math.cos(x)) / 2.0
    rate = (math.cos(x) * (1.0 - math.cos(x)) + math.sin(x) ** 2) / 2.0 * 2.0 * math.pi
    return value / _TWIST_PEAK, rate / _TWIST_PEAK


@dataclass(frozen=True)
class Manoeuvre(abc.ABC):
    """The interface: a name, the joint kinds it needs, a duration, offsets over time."""

    name: ClassVar[str] = ""
    needs: ClassVar[tuple[str, ...]] = ()

    @property
    @abc.abstractmethod
    def duration_s(self) -> float:
        """How long it runs [s] (its offsets are zero from then on)."""

    def start(self, values: Mapping[str, float]) -> Manoeuvre:
        """The manoeuvre as it will run from the command ``values`` at its start (some depend on
        the speed then); raises :class:`InvalidInputError` if it cannot run from there."""
        return self

    def check(self, locked) -> None:
        """Raises :class:`InvalidInputError` if a joint kind it needs is locked."""
        missing = [k for k in self.needs if k in set(locked)]
        if missing:
            raise InvalidInputError(f"{self.name} needs {', '.join(missing)}, which this robot has locked")

    @abc.abstractmethod
    def offsets(self, t: float, values: Mapping[str, float]) -> dict[str, float]:
        """Offsets to add to ``values`` at ``t`` seconds after the start (all zero past the end)."""


@dataclass(frozen=True)
class Twist(Manoeuvre):
    """Base yaw to +``amplitude_deg``, to −``amplitude_deg`` and back in ``period_s``, in place."""

    name: ClassVar[str] = "twist"
    amplitude_deg: float = 4.5
    period_s: float = 0.9
    by: str = "hips"  # or "wheels"

    @property
    def needs(self) -> tuple[str, ...]:  # type: ignore[override]
        return ("hip_yaw",) if self.by == "hips" else ()

    @property
    def duration_s(self) -> float:
        return self.period_s

    def start(self, values):
        if self.by not in ("hips", "wheels"):
            raise InvalidInputError(f"twist: by must be 'hips' or 'wheels', not {self.by!r}")
        if not 0.0 < abs(self.amplitude_deg) <= 5.0 or not 0.2 <= self.period_s <= 10.0:
            raise InvalidInputError("twist: expected 0 < |amplitude_deg| <= 5 (the hip-yaw range) and 0.2 <= period_s <= 10")
        return self

    def offsets(self, t, values):
        value, rate = twist_profile(t / self.period_s)
        a = math.radians(self.amplitude_deg)
        if self.by == "hips":
            h = 1e-3
            acc = (twist_profile(t / self.period_s + h)[0] - 2.0 * value + twist_profile(t / self.period_s - h)[0]) / h ** 2
            # The base's angular acceleration on the hips: its reaction turns the wheels the other
            # way, which the controller cancels with a wheel-torque feed-forward.
            return {"twist_rad": a * value, "twist_acc_rad_s2": a * acc / self.period_s ** 2}
        return {"yaw_rate_rad_s": a * rate / self.period_s}  # the heading reference follows a * value


@dataclass(frozen=True)
class ObstacleAvoidance(Manoeuvre):
    """Spread the wheels by ``split_m`` over ``ramp_s``, hold ``hold_s``, close over ``ramp_s``;
    each wheel toed along its path (``toe = atan(lateral wheel speed / forward speed)``, at most
    ``toe_max_deg``) while it moves sideways."""

    name: ClassVar[str] = "obstacle_avoidance"
    needs: ClassVar[tuple[str, ...]] = ("hip_roll",)
    split_m: float = 0.20
    ramp_s: float = 1.5
    hold_s: float = 1.5
    toe_max_deg: float = 4.5
    toe: bool = True  # False on a robot without hip yaw

    @property
    def duration_s(self) -> float:
        return 2.0 * self.ramp_s + self.hold_s

    def start(self, values):
        if not 0.0 < self.split_m <= 0.3 or self.ramp_s < 0.2 or self.hold_s < 0.0:
            raise InvalidInputError("obstacle_avoidance: expected 0 < split_m <= 0.3, ramp_s >= 0.2, hold_s >= 0")
        return self

    def check(self, locked):
        super().check(locked)
        if "hip_yaw" in set(locked) and self.toe:
            raise InvalidInputError("obstacle_avoidance: toe needs hip_yaw, which this robot has locked (toe = false)")

    def offsets(self, t, values):
        value, rate = plateau(t, self.ramp_s, self.hold_s)
        out = {"split_m": self.split_m * value}
        v = values.get("speed_m_s", 0.0)
        if self.toe and abs(v) > 0.05:
            lateral = 0.5 * self.split_m * rate  # each wheel's sideways speed [m/s]
            limit = math.radians(self.toe_max_deg)
            out["toe_rad"] = min(max(math.atan(lateral / v), -limit), limit)
        return out


@dataclass(frozen=True)
class SkateTurn(Manoeuvre):
    """A turn of ``angle_deg`` (positive left) on ``radius_m`` at the speed it starts at: the yaw
    rate ``v / R`` (ramped over ``ramp_s``), the wheels steered ``steer_deg`` into the turn by hip
    yaw and the base leaning in by ``atan(v²/(g R))``."""

    name: ClassVar[str] = "skate_turn"
    needs: ClassVar[tuple[str, ...]] = ("hip_yaw",)
    angle_deg: float = 90.0
    radius_m: float = 0.8
    steer_deg: float = 4.0
    ramp_s: float = 0.4
    speed_m_s: float = 0.0  # set by start()

    @property
    def _rate(self) -> float:
        return math.copysign(abs(self.speed_m_s) / self.radius_m, self.angle_deg)

    @property
    def duration_s(self) -> float:
        # ∫ rate = angle with smoothstep ramps: full-rate time = angle / rate, plus one ramp.
        return math.radians(abs(self.angle_deg)) / abs(self._rate) + self.ramp_s

    def start(self, values):
        v = values.get("speed_m_s", 0.0)
        if abs(v) < 0.1:
            raise InvalidInputError(f"skate_turn needs forward speed (>= 0.1 m/s), the command is {v:.2f} m/s")
        if not 0.3 <= self.radius_m <= 10.0 or self.angle_deg == 0.0:
            raise InvalidInputError("skate_turn: expected 0.3 <= radius_m <= 10 and a non-zero angle_deg")
        return SkateTurn(self.angle_deg, self.radius_m, self.steer_deg, self.ramp_s, v)

    def offsets(self, t, values):
        full = self.duration_s - self.ramp_s
        value, _ = plateau(t, self.ramp_s, full - self.ramp_s)
        rate = self._rate * value
        sign = math.copysign(1.0, self.angle_deg)
        lean = math.atan(self.speed_m_s * rate / 9.81)
        return {"yaw_rate_rad_s": rate, "heading_rad": sign * math.radians(self.steer_deg) * value,
                "roll_rad": -lean}


@dataclass(frozen=True)
class KneeSwing(Manoeuvre):
    """Alternating knee flexion for ``duration``: the base rolls ±``roll_deg`` at ``period_s``
    (one leg shortens as the other extends), the legs spread by ``split_m`` meanwhile."""

    name: ClassVar[str] = "knee_swing"
    needs: ClassVar[tuple[str, ...]] = ("hip_roll",)
    roll_deg: float = 7.0
    period_s: float = 1.2
    swing_s: float = 5.0
    split_m: float = 0.08
    ramp_s: float = 0.5

    @property
    def duration_s(self) -> float:
        return self.swing_s + 2.0 * self.ramp_s

    def start(self, values):
        if not 0.0 < self.roll_deg <= 8.5 or self.period_s < 0.4 or self.swing_s <= 0.0:
            raise InvalidInputError("knee_swing: expected 0 < roll_deg <= 8.5, period_s >= 0.4, swing_s > 0")
        return self

    def offsets(self, t, values):
        env, _ = plateau(t, self.ramp_s, self.swing_s)
        swing = math.sin(2.0 * math.pi * max(t - self.ramp_s, 0.0) / self.period_s)
        return {"roll_rad": math.radians(self.roll_deg) * env * swing, "split_m": self.split_m * env}


@dataclass(frozen=True)
class Squat(Manoeuvre):
    """Height from the command's down to ``low_m``, up to ``high_m`` and back, each move over
    ``move_s`` and each level held ``hold_s``."""

    name: ClassVar[str] = "squat"
    low_m: float = 0.36
    high_m: float = 0.56
    move_s: float = 0.8
    hold_s: float = 1.0

    @property
    def duration_s(self) -> float:
        return 3.0 * self.move_s + 2.0 * self.hold_s

    def start(self, values):
        if not 0.3 <= self.low_m < self.high_m <= 0.6 or self.move_s < 0.2:
            raise InvalidInputError("squat: expected 0.3 <= low_m < high_m <= 0.6 and move_s >= 0.2")
        return self

    def offsets(self, t, values):
        h0 = values.get("height_m", 0.52)
        m, k = self.move_s, self.hold_s
        if t < m:
            h = h0 + (self.low_m - h0) * smoothstep(t / m)
        elif t < m + k:
            h = self.low_m
        elif t < 2 * m + k:
            h = self.low_m + (self.high_m - self.low_m) * smoothstep((t - m - k) / m)
        elif t < 2 * m + 2 * k:
            h = self.high_m
        else:
            h = self.high_m + (h0 - self.high_m) * smoothstep((t - 2 * m - 2 * k) / m)
        return {"height_m": h - h0}


MANOEUVRES: dict[str, type[Manoeuvre]] = {m.name: m for m in (Twist, ObstacleAvoidance, SkateTurn, KneeSwing, Squat)}


def make_manoeuvre(name: str, **params) -> Manoeuvre:
    """A manoeuvre by name with its parameters, or a typed error naming the valid ones."""
    cls = MANOEUVRES.get(name)
    if cls is None:
        raise InvalidInputError(f"manoeuvre {name!r}: expected one of {sorted(MANOEUVRES)}")
    allowed = {f for f in cls.__dataclass_fields__ if f != "speed_m_s"}
    unknown = set(params) - allowed
    if unknown:
        raise InvalidInputError(f"{name}: unknown parameter(s) {sorted(unknown)}; parameters are {sorted(allowed)}")
    for k, v in params.items():
        expected = type(getattr(cls, k))
        if expected is bool:
            if not isinstance(v, bool):
                raise InvalidInputError(f"{name}: {k} must be true or false")
        elif expected is str:
            if not isinstance(v, str):
                raise InvalidInputError(f"{name}: {k} must be a string")
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InvalidInputError(f"{name}: {k} must be a finite number")
    return cls(**params)


class ManoeuvreRunner:
    """The manoeuvre in progress (at most one) and its blend-out when stopped early."""

    def __init__(self):
        self.active: Manoeuvre | None = None
        self.t0 = 0.0
        self._stop_t: float | None = None
        self._frozen: dict[str, float] = {}

    def start(self, manoeuvre: Manoeuvre, t_s: float, values: Mapping[str, float], locked=()) -> Manoeuvre:
        if self.active is not None:
            raise InvalidInputError(f"{self.active.name} is running: stop it first")
        manoeuvre.check(locked)
        self.active = manoeuvre.start(values)
        self.t0, self._stop_t, self._frozen = t_s, None, {}
        return self.active

    def stop(self, t_s: float, values: Mapping[str, float]) -> None:
        """Blends the running manoeuvre out from where it is."""
        if self.active is not None and self._stop_t is None:
            self._frozen = self.active.offsets(t_s - self.t0, values)
            self._stop_t = t_s

    def offsets(self, t_s: float, values: Mapping[str, float]) -> dict[str, float] | None:
        """Offsets at ``t_s``, or None when nothing runs (the manoeuvre that ended is dropped)."""
        m = self.active
        if m is None:
            return None
        if self._stop_t is not None:
            fade = 1.0 - smoothstep((t_s - self._stop_t) / BLEND_S)
            if fade <= 0.0:
                self.active = None
                return None
            return {k: fade * v for k, v in self._frozen.items()}
        t = t_s - self.t0
        if t >= m.duration_s:
            self.active = None
            return None
        return m.offsets(t, values)

    @property
    def name(self) -> str:
        return self.active.name if self.active is not None else ""


__all__ = ["Manoeuvre", "Twist", "ObstacleAvoidance", "SkateTurn", "KneeSwing", "Squat", "MANOEUVRES",
           "ManoeuvreRunner", "make_manoeuvre", "FIELDS", "BLEND_S", "plateau", "smoothstep", "twist_profile"]
