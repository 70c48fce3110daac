"""MicroStrain MIP: the packet protocol of the robot's 3DM-GX5-AHRS IMU (docs/design.md §5). Bytes only.

A packet::

    0x75 0x65 | descriptor set | payload length | fields … | checksum MSB LSB

each field ``length (counting its own 2 header bytes) | descriptor | data``; big-endian, IEEE-754
floats. The checksum is a two-byte Fletcher sum over every byte from the first sync byte to the
end of the payload (``a += byte; b += a``, mod 256; ``a`` is sent first). The ping command is
``75 65 01 02 02 01 E0 C6``.

:class:`MipParser` turns a byte stream into packets: it resynchronises on the sync bytes after
garbage, and counts what it drops (garbage bytes, checksum errors, truncated packets, packets whose
fields do not add up) without ever raising. :func:`imu_sample` decodes the sensor (0x80) and filter
(0x82) data fields the bridge uses. The command builders make the frames that configure the device
(idle, message formats, data streams, resume) and :func:`ack` reads its replies.
"""

from __future__ import annotations

import itertools
import struct
from dataclasses import dataclass, field

from whleaper.errors import InvalidInputError

SYNC1, SYNC2 = 0x75, 0x65
HEADER = 4  # sync, sync, descriptor set, payload length
MAX_PACKET = HEADER + 255 + 2
_SYNC = bytes((SYNC1, SYNC2))
G = 9.80665  # [m/s²] per g (the scaled accelerometer reports g)

# Descriptor sets and fields (the ones this project uses).
BASE_COMMAND = 0x01
CMD_PING, CMD_IDLE, CMD_RESUME = 0x01, 0x02, 0x06
DEVICE_3DM = 0x0C
CMD_IMU_FORMAT, CMD_FILTER_FORMAT, CMD_STREAM = 0x08, 0x0A, 0x11
FIELD_ACK = 0xF1
SENSOR_DATA = 0x80
SENSOR_ACCEL, SENSOR_GYRO, SENSOR_QUATERNION, SENSOR_EULER, SENSOR_TIMESTAMP = 0x04, 0x05, 0x0A, 0x0C, 0x0E
FILTER_DATA = 0x82
FILTER_QUATERNION, FILTER_EULER, FILTER_RATE = 0x03, 0x05, 0x0E
FUNCTION_APPLY = 0x01


class MipError(InvalidInputError):
    """A MIP frame that cannot be built or a field that cannot be decoded."""


def fletcher(data: bytes) -> bytes:
    """The two checksum bytes (``a`` then ``b``) of ``data``."""
    # a = Σ bytes, b = Σ of the running a's, both mod 256 (mod commutes with the sums): the loop
    # ``a = (a + byte) & 0xFF; b = (b + a) & 0xFF`` of the manual, run at C speed
    return bytes((sum(data) & 0xFF, sum(itertools.accumulate(data)) & 0xFF))


def build_packet(descriptor_set: int, fields: list[tuple[int, bytes]]) -> bytes:
    """A complete packet of ``fields`` ``(descriptor, data)`` in ``descriptor_set``."""
    payload = bytearray()
    for descriptor, data in fields:
        if len(data) + 2 > 255:
            raise MipError(f"field 0x{descriptor:02X}: {len(data)} data bytes do not fit a field")
        payload += bytes((len(data) + 2, descriptor)) + data
    if len(payload) > 255:
        raise MipError(f"payload of {len(payload)} bytes does not fit a packet")
    head = bytes((SYNC1, SYNC2, descriptor_set, len(payload))) + payload
    return head + fletcher(head)


@dataclass(frozen=True)
class MipPacket:
    descriptor_set: int
    fields: tuple[tuple[int, bytes], ...]

    def field(self, descriptor: int) -> bytes | None:
        for d, data in self.fields:
            if d == descriptor:
                return data
        return None


@dataclass
class ParserCounters:
    packets: int = 0
    garbage_bytes: int = 0  # skipped while looking for a sync
    checksum_errors: int = 0
    truncated: int = 0  # a packet cut short by the next one (its checksum failed, the next parsed)
    malformed: int = 0  # a checksum-valid packet whose field lengths do not add up
    overflow_bytes: int = 0  # dropped because more arrived than the parser holds


@dataclass
class MipParser:
    """Byte stream → packets, resynchronising after anything bad; never raises on input."""

    max_buffer: int = 64 * 1024
    counters: ParserCounters = field(default_factory=ParserCounters)

    def __post_init__(self):
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[MipPacket]:
        """Takes the bytes that arrived; returns the complete, valid packets among them."""
        buf = self._buf
        buf += data
        if len(buf) > self.max_buffer:
            drop = len(buf) - self.max_buffer
            del buf[:drop]
            self.counters.overflow_bytes += drop
        out = []
        while True:
            start = self._find_sync(0)
            if start < 0:  # keep a trailing first sync byte: its partner may come next
                keep = 1 if buf and buf[-1] == SYNC1 else 0
                self.counters.garbage_bytes += len(buf) - keep
                del buf[:len(buf) - keep]
                return out
            if start:
                self.counters.garbage_bytes += start
                del buf[:start]
            if len(buf) < HEADER:
                return out
            total = HEADER + buf[3] + 2
            if len(buf) < total:
                return out
            if fletcher(bytes(buf[:total - 2])) != bytes(buf[total - 2:total]):
                # Bad: resynchronise from the next sync inside it. If a valid packet starts
                # there, this one was cut short (truncated); otherwise corrupted.
                nxt = self._find_sync(2)
                if 0 < nxt < total and self._valid_at(nxt):
                    self.counters.truncated += 1
                else:
                    self.counters.checksum_errors += 1
                del buf[:nxt if 0 < nxt < total else 2]
                continue
            packet = _split_fields(buf[2], bytes(buf[HEADER:total - 2]))
            del buf[:total]
            if packet is None:
                self.counters.malformed += 1
                continue
            self.counters.packets += 1
            out.append(packet)

    def _find_sync(self, start: int) -> int:
        return self._buf.find(_SYNC, start)

    def _valid_at(self, i: int) -> bool:
        buf = self._buf
        if len(buf) < i + HEADER:
            return False
        total = HEADER + buf[i + 3] + 2
        if len(buf) < i + total:
            return False
        return fletcher(bytes(buf[i:i + total - 2])) == bytes(buf[i + total - 2:i + total])


def _split_fields(descriptor_set: int, payload: bytes) -> MipPacket | None:
    fields, i = [], 0
    while i < len(payload):
        length = payload[i]
        if length < 2 or i + length > len(payload):
            return None
        fields.append((payload[i + 1], payload[i + 2:i + length]))
        i += length
    return MipPacket(descriptor_set, tuple(fields))


# --- data -------------------------------------------------------------------------------------

@dataclass
class ImuSample:
    """What one data packet carried (None: not in it). SI units: m/s², rad/s, rad."""

    accel_m_s2: tuple[float, float, float] | None = None
    gyro_rad_s: tuple[float, float, float] | None = None
    quat_wxyz: tuple[float, float, float, float] | None = None
    euler_rad: tuple[float, float, float] | None = None
    timestamp_ticks: int | None = None
    filter_quat_wxyz: tuple[float, float, float, float] | None = None
    filter_quat_valid: bool = False
    filter_rate_rad_s: tuple[float, float, float] | None = None
    filter_rate_valid: bool = False


_F3, _F4, _U32 = struct.Struct(">3f"), struct.Struct(">4f"), struct.Struct(">I")
_F3V, _F4V = struct.Struct(">3fH"), struct.Struct(">4fH")


def imu_sample(packet: MipPacket, into: ImuSample | None = None) -> ImuSample:
    """Decodes the sensor (0x80) or filter (0x82) fields of ``packet``; a field of the wrong size
    raises :class:`MipError` (the caller counts it); unknown fields are ignored."""
    s = into if into is not None else ImuSample()
    try:
        if packet.descriptor_set == SENSOR_DATA:
            for d, data in packet.fields:
                if d == SENSOR_ACCEL:
                    s.accel_m_s2 = tuple(G * v for v in _F3.unpack(data))
                elif d == SENSOR_GYRO:
                    s.gyro_rad_s = _F3.unpack(data)
                elif d == SENSOR_QUATERNION:
                    s.quat_wxyz = _F4.unpack(data)
                elif d == SENSOR_EULER:
                    s.euler_rad = _F3.unpack(data)
                elif d == SENSOR_TIMESTAMP:
                    (s.timestamp_ticks,) = _U32.unpack(data)
        elif packet.descriptor_set == FILTER_DATA:
            for d, data in packet.fields:
                if d == FILTER_QUATERNION:
                    *q, valid = _F4V.unpack(data)
                    s.filter_quat_wxyz, s.filter_quat_valid = tuple(q), bool(valid)
                elif d == FILTER_RATE:
                    *w, valid = _F3V.unpack(data)
                    s.filter_rate_rad_s, s.filter_rate_valid = tuple(w), bool(valid)
    except struct.error as exc:
        raise MipError(f"data set 0x{packet.descriptor_set:02X}: a field of the wrong size ({exc})") from None
    return s


def sensor_packet(accel_m_s2, gyro_rad_s, quat_wxyz, timestamp_ticks: int) -> bytes:
    """A 0x80 data packet (what the emulator streams): accelerometer [m/s², sent in g], gyro,
    quaternion and timestamp."""
    return build_packet(SENSOR_DATA, [
        (SENSOR_ACCEL, _F3.pack(*(v / G for v in accel_m_s2))),
        (SENSOR_GYRO, _F3.pack(*gyro_rad_s)),
        (SENSOR_QUATERNION, _F4.pack(*quat_wxyz)),
        (SENSOR_TIMESTAMP, _U32.pack(timestamp_ticks & 0xFFFFFFFF)),
    ])


# --- commands and replies ---------------------------------------------------------------------

def ping() -> bytes:
    return build_packet(BASE_COMMAND, [(CMD_PING, b"")])


def set_idle() -> bytes:
    return build_packet(BASE_COMMAND, [(CMD_IDLE, b"")])


def resume() -> bytes:
    return build_packet(BASE_COMMAND, [(CMD_RESUME, b"")])


def message_format(descriptor_set: int, fields: list[tuple[int, int]]) -> bytes:
    """Selects the data fields ``(descriptor, rate decimation)`` of the sensor (0x80) or filter
    (0x82) data set (3DM commands 0x08 / 0x0A, function "apply")."""
    command = {SENSOR_DATA: CMD_IMU_FORMAT, FILTER_DATA: CMD_FILTER_FORMAT}.get(descriptor_set)
    if command is None:
        raise MipError(f"message format: data set 0x{descriptor_set:02X} is not 0x80 or 0x82")
    data = bytes((FUNCTION_APPLY, len(fields))) + b"".join(struct.pack(">BH", d, dec) for d, dec in fields)
    return build_packet(DEVICE_3DM, [(command, data)])


def enable_stream(descriptor_set: int, enable: bool = True) -> bytes:
    return build_packet(DEVICE_3DM, [(CMD_STREAM, bytes((FUNCTION_APPLY, descriptor_set, int(enable))))])


def ack(packet: MipPacket) -> tuple[int, int] | None:
    """``(command descriptor, error code)`` of a reply packet (0: accepted), or None."""
    for d, data in packet.fields:
        if d == FIELD_ACK and len(data) >= 2:
            return data[0], data[1]
    return None


def ack_packet(descriptor_set: int, command: int, error: int = 0) -> bytes:
    """The device's reply to a command (what the emulator sends)."""
    return build_packet(descriptor_set, [(FIELD_ACK, bytes((command, error)))])


__all__ = ["MipParser", "MipPacket", "ParserCounters", "ImuSample", "MipError", "fletcher", "build_packet",
           "imu_sample", "sensor_packet", "ping", "set_idle", "resume", "message_format", "enable_stream", "ack",
           "ack_packet"]
