"""The EtherCAT process data between the computer and each leg's microcontroller. Bytes only.

Each XMC4300 microcontroller is one EtherCAT slave bridging the computer to the five motors of one
leg on its CAN bus. It is a forwarder: the process data carries the motors' own 8-byte MIT frames
(:mod:`whleaper.devices.mit_can`), so the command and reply fields, ranges and quantisation are exactly
the CAN bus's, and the microcontroller needs no motor model. The full layout, with the objects
written in PRE-OP and the firmware's duties, is in ``docs/ethercat.md``; in short (little-endian
header fields, frames as on CAN):

Outputs (RxPDO 0x1600, master → slave), 44 bytes::

    0  uint16  sequence      incremented by the master on every cycle that carries frames
    2  uint8   send_mask     bit k: forward slot k's frame to its motor this cycle
    3  uint8   control       bit 0: CAN enabled (0: the microcontroller sends nothing)
    4  5 × 8   frame[k]      slot k's CAN frame (a command or a special frame)

Inputs (TxPDO 0x1A00, slave → master), 51 bytes::

    0  uint16  sequence      the last output sequence the microcontroller forwarded
    2  uint8   status        bit 0: CAN running, bit 1: CAN bus-off, bit 2: process-data watchdog tripped
    3  uint8   reserved
    4  uint16  can_errors    CAN error frames seen (wraps)
    6  5 × 9   slot k: uint8 reply_count (one more per reply from the motor, wraps), 8-byte reply

Slot ``k`` is the motor whose CAN id the master wrote into object 0x2000:k+1 in PRE-OP.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from whleaper.errors import InvalidInputError

MOTORS_PER_SLAVE = 5
FRAME_BYTES = 8

_OUT_HEADER = struct.Struct("<HBB")
_IN_HEADER = struct.Struct("<HBBH")
OUTPUT_BYTES = _OUT_HEADER.size + MOTORS_PER_SLAVE * FRAME_BYTES  # 44
SLOT_IN_BYTES = 1 + FRAME_BYTES
INPUT_BYTES = _IN_HEADER.size + MOTORS_PER_SLAVE * SLOT_IN_BYTES  # 51

CONTROL_CAN_ENABLED = 0x01
STATUS_CAN_RUNNING = 0x01
STATUS_CAN_BUS_OFF = 0x02
STATUS_WATCHDOG = 0x04

#: CoE objects of the microcontroller's firmware, written by the master in PRE-OP
OBJ_CAN_IDS = 0x2000  # subindex 1–5: uint16 CAN id of slot 1–5 (0: slot unused)
OBJ_CAN_BITRATE = 0x2001  # subindex 0: uint32 bit/s
RXPDO_INDEX = 0x1600
TXPDO_INDEX = 0x1A00

_ZERO_FRAME = bytes(FRAME_BYTES)


def pack_outputs(sequence: int, send_mask: int, frames, control: int = CONTROL_CAN_ENABLED) -> bytes:
    """The master's output image of one slave: ``frames`` is five 8-byte frames (``None``: zeros)."""
    frames = list(frames)
    if len(frames) != MOTORS_PER_SLAVE:
        raise InvalidInputError(f"EtherCAT outputs: {MOTORS_PER_SLAVE} frames, got {len(frames)}")
    body = []
    for k, frame in enumerate(frames):
        frame = _ZERO_FRAME if frame is None else bytes(frame)
        if len(frame) != FRAME_BYTES:
            raise InvalidInputError(f"EtherCAT outputs: slot {k} frame has {len(frame)} bytes, expected 8")
        body.append(frame)
    return _OUT_HEADER.pack(sequence & 0xFFFF, send_mask & 0x1F, control & 0xFF) + b"".join(body)


@dataclass(frozen=True)
class Outputs:
    sequence: int
    send_mask: int
    control: int
    frames: tuple[bytes, ...]


def unpack_outputs(data: bytes) -> Outputs:
    """The slave's view of an output image (what the firmware reads)."""
    if len(data) != OUTPUT_BYTES:
        raise InvalidInputError(f"EtherCAT outputs: expected {OUTPUT_BYTES} bytes, got {len(data)}")
    seq, mask, control = _OUT_HEADER.unpack_from(data)
    o = _OUT_HEADER.size
    return Outputs(seq, mask, control, tuple(bytes(data[o + 8 * k:o + 8 * k + 8]) for k in range(MOTORS_PER_SLAVE)))


@dataclass(frozen=True)
class Inputs:
    sequence: int
    status: int
    can_errors: int
    reply_counts: tuple[int, ...]
    replies: tuple[bytes, ...]


def pack_inputs(sequence: int, status: int, can_errors: int, reply_counts, replies) -> bytes:
    """A slave's input image (what the firmware writes; the fake slave in the tests)."""
    parts = [_IN_HEADER.pack(sequence & 0xFFFF, status & 0xFF, 0, can_errors & 0xFFFF)]
    for count, reply in zip(reply_counts, replies, strict=True):
        reply = _ZERO_FRAME if reply is None else bytes(reply)
        if len(reply) != FRAME_BYTES:
            raise InvalidInputError(f"EtherCAT inputs: a reply has {len(reply)} bytes, expected 8")
        parts.append(bytes((count & 0xFF,)) + reply)
    data = b"".join(parts)
    if len(data) != INPUT_BYTES:
        raise InvalidInputError(f"EtherCAT inputs: {MOTORS_PER_SLAVE} slots expected")
    return data


def unpack_inputs(data: bytes) -> Inputs:
    """The master's view of a slave's input image."""
    if len(data) != INPUT_BYTES:
        raise InvalidInputError(f"EtherCAT inputs: expected {INPUT_BYTES} bytes, got {len(data)}")
    seq, status, _, can_errors = _IN_HEADER.unpack_from(data)
    o = _IN_HEADER.size
    slots = [data[o + SLOT_IN_BYTES * k:o + SLOT_IN_BYTES * (k + 1)] for k in range(MOTORS_PER_SLAVE)]
    return Inputs(seq, status, can_errors, tuple(s[0] for s in slots), tuple(bytes(s[1:]) for s in slots))


def status_names(status: int) -> list[str]:
    names = {STATUS_CAN_BUS_OFF: "CAN bus-off", STATUS_WATCHDOG: "process-data watchdog tripped"}
    out = [name for bit, name in names.items() if status & bit]
    if not status & STATUS_CAN_RUNNING:
        out.append("CAN not running")
    return out


__all__ = ["MOTORS_PER_SLAVE", "OUTPUT_BYTES", "INPUT_BYTES", "Outputs", "Inputs", "pack_outputs",
           "unpack_outputs", "pack_inputs", "unpack_inputs", "status_names", "OBJ_CAN_IDS", "OBJ_CAN_BITRATE",
           "CONTROL_CAN_ENABLED", "STATUS_CAN_RUNNING", "STATUS_CAN_BUS_OFF", "STATUS_WATCHDOG"]
