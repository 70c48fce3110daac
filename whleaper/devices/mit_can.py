"""Impedance motor commands over CAN: the MIT mini-cheetah layout (docs/design.md §5). Bytes only.

Command, 8 bytes, big-endian and MSB-first::

    position 16 bits | velocity 12 | kp 12 | kd 12 | torque 12

each value clamped to its motor model's range, then mapped linearly onto the unsigned integer range
(``0 … 2^bits − 1``, rounded). Reply, 8 bytes::

    motor id 8 | position 16 | velocity 12 | torque 12 | temperature 8 | fault flags 8

(the first six bytes are the common reply; this project's motors append the winding temperature,
°C + 40, and a fault byte). Special frames ``FF FF FF FF FF FF FF FC`` enter motor mode, ``…FD``
exit it, ``…FE`` set the current position as zero.

Ranges are per motor model and come from configuration (``whleaper/robots/motors.toml``), not from code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from whleaper.errors import InvalidInputError, NonFiniteInputError
from whleaper.model.params import read_toml
from whleaper.resources import ROBOTS_DIR

ENTER_MOTOR_MODE = bytes((0xFF,) * 7 + (0xFC,))
EXIT_MOTOR_MODE = bytes((0xFF,) * 7 + (0xFD,))
SET_ZERO = bytes((0xFF,) * 7 + (0xFE,))
SPECIAL = {ENTER_MOTOR_MODE: "enter", EXIT_MOTOR_MODE: "exit", SET_ZERO: "zero"}
TEMPERATURE_OFFSET_C = 40

FAULT_OVER_TEMPERATURE = 0x01
FAULT_OVER_CURRENT = 0x02
FAULT_UNDER_VOLTAGE = 0x04
FAULT_ENCODER = 0x08
FAULT_NAMES = {FAULT_OVER_TEMPERATURE: "over-temperature", FAULT_OVER_CURRENT: "over-current",
               FAULT_UNDER_VOLTAGE: "under-voltage", FAULT_ENCODER: "encoder"}

MOTORS_FILE = ROBOTS_DIR / "motors.toml"


@dataclass(frozen=True)
class MotorRange:
    """The value ranges a motor model maps onto its integer fields."""

    name: str
    position_rad: float  # ± [rad]
    velocity_rad_s: float  # ± [rad/s]
    kp_max: float  # [N m/rad], 0 … max
    kd_max: float  # [N m s/rad], 0 … max
    torque_nm: float  # ± [N m]

    def step(self, field: str) -> float:
        """One quantisation step of ``field`` (``position``, ``velocity``, ``kp``, ``kd``, ``torque``)."""
        lo, hi, bits = self._span(field)
        return (hi - lo) / ((1 << bits) - 1)

    def _span(self, field: str) -> tuple[float, float, int]:
        if field == "position":
            return -self.position_rad, self.position_rad, 16
        if field == "velocity":
            return -self.velocity_rad_s, self.velocity_rad_s, 12
        if field == "kp":
            return 0.0, self.kp_max, 12
        if field == "kd":
            return 0.0, self.kd_max, 12
        if field == "torque":
            return -self.torque_nm, self.torque_nm, 12
        raise InvalidInputError(f"field {field!r}: expected position, velocity, kp, kd or torque")


def to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """``x`` clamped to [lo, hi] and mapped onto 0 … 2^bits − 1 (rounded)."""
    if not math.isfinite(x):
        raise NonFiniteInputError(f"CAN field value {x!r} is not finite")
    top = (1 << bits) - 1
    return int(round((min(max(x, lo), hi) - lo) * top / (hi - lo)))


def from_uint(u: int, lo: float, hi: float, bits: int) -> float:
    return lo + u * (hi - lo) / ((1 << bits) - 1)


def encode_command(r: MotorRange, position: float, velocity: float, kp: float, kd: float, torque: float) -> bytes:
    p = to_uint(position, *r._span("position"))
    v = to_uint(velocity, *r._span("velocity"))
    k = to_uint(kp, *r._span("kp"))
    d = to_uint(kd, *r._span("kd"))
    t = to_uint(torque, *r._span("torque"))
    return bytes((p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (k >> 8), k & 0xFF, d >> 4,
                  ((d & 0xF) << 4) | (t >> 8), t & 0xFF))


def decode_command(r: MotorRange, data: bytes) -> tuple[float, float, float, float, float]:
    """``(position, velocity, kp, kd, torque)`` of a command frame (what a motor reads)."""
    if len(data) != 8:
        raise InvalidInputError(f"CAN command: expected 8 bytes, got {len(data)}")
    p = (data[0] << 8) | data[1]
    v = (data[2] << 4) | (data[3] >> 4)
    k = ((data[3] & 0xF) << 8) | data[4]
    d = (data[5] << 4) | (data[6] >> 4)
    t = ((data[6] & 0xF) << 8) | data[7]
    return (from_uint(p, *r._span("position")), from_uint(v, *r._span("velocity")), from_uint(k, *r._span("kp")),
            from_uint(d, *r._span("kd")), from_uint(t, *r._span("torque")))


class RangeTable:
    """The ranges of several motors side by side: encodes or decodes all their frames in one call
    (one call per tick for the whole robot instead of one per motor): the commands with numpy,
    the replies (:meth:`decode_reply_rows`) in plain Python over precomputed ranges, which for
    ten 8-byte frames is about 4 times faster than numpy's per-call overhead."""

    _BITS = np.array((16, 12, 12, 12, 12))
    _FIELDS = ("position", "velocity", "kp", "kd", "torque")

    def __init__(self, models):
        self.models = tuple(models)
        spans = np.array([[m._span(f)[:2] for f in self._FIELDS] for m in self.models])
        self.lo, self.hi = spans[:, :, 0], spans[:, :, 1]  # (n, 5)
        self.top = (1 << self._BITS) - 1  # (5,)
        self.scale = self.top / (self.hi - self.lo)
        # per motor: (lo, step) of the reply's position, velocity and torque
        self._spans = [[m._span(f) for f in self._FIELDS] for m in self.models]
        self._reply_spans = [tuple((row[k][0], (row[k][1] - row[k][0]) / ((1 << row[k][2]) - 1)) for k in (0, 1, 4))
                             for row in self._spans]

    _codec = False  # not looked for yet

    def compiled(self):
        """The compiled codec over these ranges (``MitCodec``, ``whleaper/control/native/mit_codec.hpp``:
        several motors' frames, in the records that go on the wire, in one call), or None while the
        compiled module is not built (it then builds in the background). This table's methods stay
        the reference it is tested against."""
        if self._codec is False:
            from whleaper.control.native import compiled_class
            cls = compiled_class("MitCodec")
            self._codec = cls(self.lo, self.hi) if cls is not None else None
        return self._codec

    def encode_commands(self, position, velocity, kp, kd, torque) -> list[bytes]:
        """One 8-byte command frame per motor (same clamps and rounding as :func:`encode_command`)."""
        x = np.stack((position, velocity, kp, kd, torque), axis=1).astype(float)
        if not np.isfinite(x).all():
            raise NonFiniteInputError("CAN commands: a value is not finite")
        u = np.rint((np.clip(x, self.lo, self.hi) - self.lo) * self.scale).astype(np.uint64)
        words = (u[:, 0] << 48) | (u[:, 1] << 36) | (u[:, 2] << 24) | (u[:, 3] << 12) | u[:, 4]
        raw = words.astype(">u8").tobytes()
        return [raw[8 * i:8 * i + 8] for i in range(len(self.models))]

    def decode_commands(self, frames, rows=None) -> np.ndarray:
        """``(n, 5)`` position, velocity, kp, kd, torque of command frames, frame ``i`` with motor
        ``rows[i]``'s ranges (default: one frame per motor, in order)."""
        words = np.frombuffer(b"".join(frames), dtype=">u8").astype(np.uint64)
        u = np.stack(((words >> 48) & 0xFFFF, (words >> 36) & 0xFFF, (words >> 24) & 0xFFF, (words >> 12) & 0xFFF,
                      words & 0xFFF), axis=1).astype(float)
        rows = slice(None) if rows is None else np.asarray(rows, int)
        return self.lo[rows] + u / self.scale[rows]

    def decode_reply_rows(self, frames, rows) -> list[tuple[int, float, float, float, float, int]]:
        """8-byte reply frames, each decoded with motor ``rows[i]``'s ranges: per frame its motor
        id, position, velocity, torque, temperature [°C], faults (the values of :func:`decode_reply`)."""
        out = []
        spans = self._reply_spans
        for data, row in zip(frames, rows):
            w = int.from_bytes(data, "big")
            (lp, sp), (lv, sv), (lt, st) = spans[row]
            out.append((w >> 56, lp + ((w >> 40) & 0xFFFF) * sp, lv + ((w >> 28) & 0xFFF) * sv,
                        lt + ((w >> 16) & 0xFFF) * st, float(((w >> 8) & 0xFF) - TEMPERATURE_OFFSET_C), w & 0xFF))
        return out

    def decode_replies(self, frames, rows) -> np.ndarray:
        """8-byte reply frames, each decoded with motor ``rows[i]``'s ranges: ``(n, 6)`` motor id,
        position, velocity, torque, temperature [°C], faults."""
        words = np.frombuffer(b"".join(frames), dtype=">u8").astype(np.uint64)
        rows = np.asarray(rows, int)
        lo, scale = self.lo[rows][:, [0, 1, 4]], self.scale[rows][:, [0, 1, 4]]
        u = np.stack(((words >> 40) & 0xFFFF, (words >> 28) & 0xFFF, (words >> 16) & 0xFFF), axis=1).astype(float)
        out = np.empty((len(words), 6))
        out[:, 0] = (words >> 56) & 0xFF
        out[:, 1:4] = lo + u / scale
        out[:, 4] = ((words >> 8) & 0xFF).astype(float) - TEMPERATURE_OFFSET_C
        out[:, 5] = words & 0xFF
        return out

    def encode_replies(self, motor_ids, position, velocity, torque, temperature_c, faults, rows=None) -> list[bytes]:
        """Reply frames, ``i`` with motor ``rows[i]``'s ranges (default: one per motor, in order)."""
        fields = np.stack((position, velocity, torque), axis=1).astype(float)
        rows = slice(None) if rows is None else np.asarray(rows, int)
        lo, hi, scale = self.lo[rows][:, [0, 1, 4]], self.hi[rows][:, [0, 1, 4]], self.scale[rows][:, [0, 1, 4]]
        u = np.rint((np.clip(np.nan_to_num(fields), lo, hi) - lo) * scale).astype(np.uint64)
        temp = np.clip(np.rint(np.asarray(temperature_c, float) + TEMPERATURE_OFFSET_C), 0, 255).astype(np.uint64)
        words = ((np.asarray(motor_ids, np.uint64) & 0xFF) << 56) | (u[:, 0] << 40) | (u[:, 1] << 28) | (u[:, 2] << 16) \
            | (temp << 8) | (np.asarray(faults, np.uint64) & 0xFF)
        raw = words.astype(">u8").tobytes()
        return [raw[8 * i:8 * i + 8] for i in range(len(words))]


@dataclass(frozen=True)
class MotorReply:
    motor_id: int
    position_rad: float
    velocity_rad_s: float
    torque_nm: float
    temperature_c: float
    faults: int


def encode_reply(r: MotorRange, motor_id: int, position: float, velocity: float, torque: float,
                 temperature_c: float = 25.0, faults: int = 0) -> bytes:
    """A motor's reply frame (what the emulator sends)."""
    p = to_uint(position, *r._span("position"))
    v = to_uint(velocity, *r._span("velocity"))
    t = to_uint(torque, *r._span("torque"))
    temp = int(min(max(round(temperature_c + TEMPERATURE_OFFSET_C), 0), 255))
    return bytes((motor_id & 0xFF, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF, temp,
                  faults & 0xFF))


def decode_reply(r: MotorRange, data: bytes) -> MotorReply:
    if len(data) not in (6, 8):
        raise InvalidInputError(f"CAN reply: expected 6 or 8 bytes, got {len(data)}")
    p = (data[1] << 8) | data[2]
    v = (data[3] << 4) | (data[4] >> 4)
    t = ((data[4] & 0xF) << 8) | data[5]
    temp, faults = (data[6] - TEMPERATURE_OFFSET_C, data[7]) if len(data) == 8 else (math.nan, 0)
    return MotorReply(data[0], from_uint(p, *r._span("position")), from_uint(v, *r._span("velocity")),
                      from_uint(t, *r._span("torque")), float(temp), faults)


def fault_names(faults: int) -> list[str]:
    return [name for bit, name in FAULT_NAMES.items() if faults & bit] + (
        [f"unknown 0x{faults & ~sum(FAULT_NAMES):02X}"] if faults & ~sum(FAULT_NAMES) else [])


def load_motor_models(path: Path | str = MOTORS_FILE) -> dict[str, MotorRange]:
    """The ``[models.NAME]`` tables of a motors file as ranges (typed errors name the bad entry)."""
    path = Path(path)
    doc = read_toml(path, "motors file")
    out = {}
    for name, m in doc.get("models", {}).items():
        try:
            r = MotorRange(name, float(m["position_rad"]), float(m["velocity_rad_s"]), float(m["kp_max"]),
                           float(m["kd_max"]), float(m["torque_nm"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInputError(f"motors file {path}: model {name!r}: {exc}") from None
        if min(r.position_rad, r.velocity_rad_s, r.kp_max, r.kd_max, r.torque_nm) <= 0:
            raise InvalidInputError(f"motors file {path}: model {name!r}: every range must be positive")
        out[name] = r
    if not out:
        raise InvalidInputError(f"motors file {path}: no [models.*] tables")
    return out


__all__ = ["MotorRange", "MotorReply", "encode_command", "decode_command", "encode_reply", "decode_reply",
           "to_uint", "from_uint", "ENTER_MOTOR_MODE", "EXIT_MOTOR_MODE", "SET_ZERO", "SPECIAL", "fault_names",
           "load_motor_models", "FAULT_OVER_TEMPERATURE"]
