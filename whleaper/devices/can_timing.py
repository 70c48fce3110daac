"""How long a CAN frame holds the wire: classic CAN and CAN FD, with worst-case bit stuffing.

One definition for every question about a bus's budget: how much of each period a layout's frames
take (:func:`bus_load`) and the highest loop rate a bus carries under a load limit
(:func:`max_rate_hz`). ``python -m whleaper.devices.can_timing`` prints the budget of the robot's
layouts (docs/hardware.md).

Frame lengths follow ISO 11898-1, data frames with the 11-bit identifier (29-bit with
``extended``), interframe space included:

- **Classic CAN**: 47 + 8n bits for n data bytes (111 for 8). Bit stuffing applies from the start
  of frame to the end of the CRC (34 + 8n bits); at worst it adds one bit after every four, the
  first one included: ⌊(34 + 8n − 1) / 4⌋ more (24 for 8 bytes: 135 bits).
- **CAN FD** (bit rate switch on): the arbitration phase (start of frame to BRS, 17 bits with the
  11-bit identifier, up to 4 stuff bits) and the end (CRC delimiter, ACK, EOF and interframe space,
  13 bits) at the nominal rate. The data phase (ESI, DLC, the data, the 4-bit stuff count, a CRC
  of 17 bits up to 16 data bytes or 21 above, its fixed stuff bits, one every four bits, and at
  worst one dynamic stuff bit every four bits of ESI to the data's end) at the data rate. The
  data length is rounded up to a valid CAN FD length (0–8, 12, 16, 20, 24, 32, 48, 64).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from whleaper.errors import InvalidInputError

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

#: The highest share of a wire a layout may take at worst-case stuffing (the bridge refuses more at
#: start). Typical MIT frames stuff about 10 %, so at this bound the wire is about 70 % busy, the
#: rest for error frames and their retransmissions.
MAX_BUS_LOAD = 0.85


@dataclass(frozen=True)
class CanBus:
    """A bus's bit rates: ``data_bitrate`` set is CAN FD with bit rate switching."""

    bitrate: int = 1_000_000
    data_bitrate: int | None = None
    extended_id: bool = False

    def __post_init__(self):
        if not 10_000 <= self.bitrate <= 1_000_000:
            raise InvalidInputError(f"CAN bit rate {self.bitrate}: expected 10 kbit/s to 1 Mbit/s")
        if self.data_bitrate is not None and not self.bitrate <= self.data_bitrate <= 8_000_000:
            raise InvalidInputError(f"CAN FD data bit rate {self.data_bitrate}: expected the nominal rate to 8 Mbit/s")

    @property
    def fd(self) -> bool:
        return self.data_bitrate is not None


def fd_length(data_bytes: int) -> int:
    """The CAN FD frame length that carries ``data_bytes`` (padded up)."""
    for n in FD_LENGTHS:
        if n >= data_bytes:
            return n
    raise InvalidInputError(f"{data_bytes} bytes: a CAN FD frame carries at most 64")


def frame_bits(data_bytes: int, bus: CanBus = CanBus(), worst_case: bool = True) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of one data frame, interframe space
    included; ``worst_case``: with the most stuff bits the frame can carry, else none."""
    if bus.fd:
        n = fd_length(data_bytes)
        arbitration = 17 + (18 if bus.extended_id else 0)  # SOF, id, RRS, IDE, FDF, res, BRS (+ SRR, id ext.)
        crc = 17 if n <= 16 else 21
        data_phase = 1 + 4 + 8 * n  # ESI, DLC, data
        fixed_stuff = math.ceil((4 + crc) / 4)  # before the stuff count and every 4 bits of the CRC field
        nominal = arbitration + 13  # CRC delimiter, ACK slot and delimiter, EOF 7, IFS 3
        fast = data_phase + 4 + crc + fixed_stuff
        if worst_case:
            nominal += (arbitration - 1) // 4
            fast += math.ceil(data_phase / 4)
        return nominal, fast
    if not 0 <= data_bytes <= 8:
        raise InvalidInputError(f"{data_bytes} bytes: a classic CAN frame carries 0 to 8")
    stuffed_region = (54 if bus.extended_id else 34) + 8 * data_bytes  # SOF to the CRC's end
    bits = stuffed_region + 13  # CRC delimiter, ACK slot and delimiter, EOF 7, IFS 3
    return bits + ((stuffed_region - 1) // 4 if worst_case else 0), 0


def frame_time_s(data_bytes: int, bus: CanBus = CanBus(), worst_case: bool = True) -> float:
    """Seconds one data frame holds the wire (interframe space included)."""
    nominal, fast = frame_bits(data_bytes, bus, worst_case)
    return nominal / bus.bitrate + (fast / bus.data_bitrate if fast else 0.0)


def cycle_time_s(frame_lengths, bus: CanBus = CanBus(), worst_case: bool = True) -> float:
    """Seconds of wire time the frames of one cycle take (``frame_lengths``: data bytes of each)."""
    return sum(frame_time_s(n, bus, worst_case) for n in frame_lengths)


def bus_load(frame_lengths, rate_hz: float, bus: CanBus = CanBus(), worst_case: bool = True) -> float:
    """The share of the wire that these frames, every cycle at ``rate_hz``, take (1.0: all of it)."""
    return cycle_time_s(frame_lengths, bus, worst_case) * rate_hz


def max_rate_hz(frame_lengths, bus: CanBus = CanBus(), max_load: float = MAX_BUS_LOAD, worst_case: bool = True) -> float:
    """The highest cycle rate at which these frames keep the bus at or under ``max_load``."""
    return max_load / cycle_time_s(frame_lengths, bus, worst_case)


#: The motors' traffic each cycle: a command and a reply per motor (the MIT layout: 8 bytes each).
MOTOR_FRAMES = (8, 8)


def budget_rows(rate_hz: float = 1000.0) -> list[tuple[str, int, CanBus]]:
    """The robot's layouts: (what, motors on the busiest bus, its bus)."""
    return [
        ("one classic bus for all 10 motors", 10, CanBus(1_000_000)),
        ("an EtherCAT microcontroller's one CAN node, 5 motors", 5, CanBus(1_000_000)),
        ("an EtherCAT microcontroller's two CAN nodes, 3 motors on the busier (shipped, transport ethercat)", 3,
         CanBus(1_000_000)),
        ("one classic bus per leg, 5 motors", 5, CanBus(1_000_000)),
        ("two classic buses per leg, 3 motors on the busier", 3, CanBus(1_000_000)),
        ("one CAN FD bus per leg, 1 / 5 Mbit/s, 5 motors (shipped, transport can)", 5, CanBus(1_000_000, 5_000_000)),
        ("one CAN FD bus per leg, 1 / 2 Mbit/s, 5 motors", 5, CanBus(1_000_000, 2_000_000)),
    ]


def budget_table(rate_hz: float = 1000.0) -> str:
    """The bus budget of each layout at ``rate_hz`` (Markdown): frames, bits and load of the
    busiest bus, without stuffing and at worst."""
    out = [f"| layout | frames a cycle | bits a frame (none / worst stuffing) | wire time a cycle | load at {rate_hz:g} Hz "
           f"| highest rate at {100 * MAX_BUS_LOAD:.0f} % load |", "| --- | --- | --- | --- | --- | --- |"]
    for what, motors, bus in budget_rows(rate_hz):
        frames = [n for _ in range(motors) for n in MOTOR_FRAMES]
        best, worst = (sum(frame_bits(8, bus, w)) for w in (False, True))
        t_best, t_worst = (cycle_time_s(frames, bus, w) for w in (False, True))
        out.append(f"| {what} | {len(frames)} | {best} / {worst} | {1e3 * t_best:.2f}–{1e3 * t_worst:.2f} ms "
                   f"| {100 * t_best * rate_hz:.0f}–{100 * t_worst * rate_hz:.0f} % | {max_rate_hz(frames, bus):.0f} Hz |")
    return "\n".join(out)


if __name__ == "__main__":
    print(budget_table())
