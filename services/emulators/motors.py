"""Impedance motors on a CAN bus, emulated: each answers MIT-layout frames as a motor would.

A motor in motor mode applies ``tau = kp (q_des − q) + kd (dq_des − dq) + tau_ff`` (clamped to its
model's peak torque) to a simple rotor (inertia, viscous friction) between two commands, heats up
with the torque squared and cools towards ambient, and replies to every frame with its position,
velocity, torque, temperature and fault flags. Faults to inject: a motor that stops replying, a
fault flag, a temperature; on a wire, a bus-off, an error-frame burst, another device's load.
Runs on the in-process loopback bus (tests), python-can's virtual bus, a real interface, or the
UDP wires of the bridge's ``--emulate`` (a process of its own), where each wire holds the frames
for their time on it (:class:`Wire`), so the bridge sees what the bus allows.

    with MotorEmulator("whleaper-can", {1: models["hip_18nm"], 2: …}) as emu: …
"""

from __future__ import annotations

import heapq
import select
import sys
import threading
import time
from dataclasses import dataclass, field

import can

from services.emulators import EmulatorThread, run_as_process
from services.hardware.canbus import CAN_ERR_BUSOFF, CAN_ERR_FLAG, CAN_ERR_PROT, CAN_ERR_RESTARTED, open_bus
from whleaper.devices import mit_can
from whleaper.devices.can_timing import CanBus, frame_time_s
from whleaper.devices.mit_can import MotorRange

MASTER_ID = 0  # replies go to the master's id, the motor's own id in their first byte
ERROR_FRAME_BITS = 20  # an active error frame: 6 flag bits, up to 6 echoed, 8 delimiter bits
OVER_TEMPERATURE_C = 90.0  # the emulated motor's own protection: it latches a fault flag and stops


@dataclass
class EmulatedMotor:
    motor_id: int
    model: MotorRange
    inertia: float = 0.01  # [kg m²] what the rotor drives (a leg, a wheel), lumped
    friction: float = 0.05  # [N m s/rad]
    ambient_c: float = 25.0
    heating: float = 0.002  # [K/s per (N m)²]
    cooling_s: float = 300.0  # thermal time constant
    q: float = 0.0
    dq: float = 0.0
    tau: float = 0.0
    temperature_c: float = 25.0
    enabled: bool = False
    faults: int = 0
    replying: bool = True
    commands: int = 0  # command frames received (not the special ones)
    last: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)  # the last command as decoded
    _t: float | None = field(default=None, repr=False)

    def advance(self, now: float) -> None:
        dt = 0.0 if self._t is None else min(now - self._t, 0.01)
        self._t = now
        if dt <= 0.0:
            return
        q_des, dq_des, kp, kd, tau_ff = self.last
        if self.enabled and not self.faults & mit_can.FAULT_OVER_TEMPERATURE:
            tau = kp * (q_des - self.q) + kd * (dq_des - self.dq) + tau_ff
            self.tau = min(max(tau, -self.model.torque_nm), self.model.torque_nm)
        else:
            self.tau = 0.0
        self.dq += (self.tau - self.friction * self.dq) / self.inertia * dt
        self.q += self.dq * dt
        self.temperature_c += (self.heating * self.tau ** 2 - (self.temperature_c - self.ambient_c) / self.cooling_s) * dt
        if self.temperature_c >= OVER_TEMPERATURE_C:
            self.faults |= mit_can.FAULT_OVER_TEMPERATURE


@dataclass
class Wire:
    """One emulated CAN wire: its bus end, and, with ``timing``, the frames held for their time
    on it (``whleaper.devices.can_timing``, worst-case stuffing): a burst of commands and the
    replies take the wire one after the other, and the replies are handed over when the last one
    has crossed it. ``foreign_frames``: another device's 8-byte frames on the wire each cycle (a
    bus over its load); ``off``: bus-off, nothing crosses."""

    bus: object
    name: str = "can"
    timing: CanBus | None = None
    foreign_frames: int = 0
    off: bool = False
    free_at: float = 0.0  # when the wire is idle again
    held: int = 0  # reply bursts held for the wire's time
    dropped_frames: int = 0  # commands that found the queue full (never sent)

    #: The sender's queue holds this much wire time at most; a burst that would wait longer is
    #: dropped, as a full SocketCAN transmit queue refuses frames.
    MAX_BACKLOG_S = 0.02

    def admits(self, now: float, frames: int) -> bool:
        """Whether a burst of ``frames`` arriving at ``now`` finds room in the queue (else counted dropped)."""
        if self.timing is None or self.free_at - now <= self.MAX_BACKLOG_S:
            return True
        self.dropped_frames += frames
        return False

    def hold(self, now: float, commands: int, replies: int) -> float:
        """When ``replies`` frames, answering ``commands`` that arrived at ``now``, have crossed."""
        if self.timing is None:
            return now
        frame = frame_time_s(8, self.timing)
        start = max(now, self.free_at)
        self.free_at = start + (commands + replies + self.foreign_frames) * frame
        self.held += 1
        return self.free_at

    @property
    def idle(self) -> bool:
        return time.monotonic() >= self.free_at


class MotorEmulator(EmulatorThread):
    def __init__(self, channel: str, motors: dict[int, MotorRange], interface: str = "loopback", bus=None,
                 wires: list[Wire] | None = None):
        """``interface``: ``loopback`` (in-process, :mod:`services.hardware.canbus`), or any
        python-can interface (``virtual``, ``socketcan`` on a real or vcan interface); or an open
        ``bus`` (a :class:`~services.hardware.canbus.UdpCanBus` to another process); or several
        ``wires`` (UDP buses, each with its timing), the motors answering on whichever their
        command came."""
        self.wires = wires if wires is not None else [Wire(bus if bus is not None else open_bus(interface, channel), channel)]
        self.bus = self.wires[0].bus
        self.motors = {i: EmulatedMotor(i, model) for i, model in motors.items()}
        self._order = list(self.motors.values())
        self._row = {m.motor_id: k for k, m in enumerate(self._order)}
        self.table = mit_can.RangeTable([m.model for m in self._order])
        self.frames = 0
        self.bad_frames = 0
        self._stop = threading.Event()

    def _release(self) -> None:
        for wire in self.wires:
            wire.bus.shutdown()

    def wire(self, name: str) -> Wire:
        for wire in self.wires:
            if wire.name == name:
                return wire
        raise KeyError(name)

    def run(self) -> None:
        if not all(hasattr(w.bus, "recv_frames") for w in self.wires):
            return self._run_python_can()
        held: list = []  # (deliver at, order, wire, frames)
        order = 0
        by_fd = {w.bus.fileno(): w for w in self.wires}
        while not self._stop.is_set():
            timeout = 0.01 if not held else max(0.0, held[0][0] - time.monotonic())
            ready, _, _ = select.select(list(by_fd), [], [], timeout)
            now = time.monotonic()
            for fd in ready:
                wire = by_fd[fd]
                frames = wire.bus.recv_frames()
                if not frames or wire.off or not wire.admits(now, len(frames)):
                    continue  # bus-off: nothing crosses; a full queue: the burst never reaches the wire
                replies = self.handle_frames(frames, now)
                if replies:
                    heapq.heappush(held, (wire.hold(now, len(frames), len(replies)), order, wire, replies))
                    order += 1
            while held and held[0][0] <= time.monotonic():
                _, _, wire, replies = heapq.heappop(held)
                if not wire.off:
                    self._send(wire, replies)

    def _send(self, wire: Wire, frames) -> None:
        try:
            wire.bus.send_frames(frames)  # one datagram to the other process (UdpCanBus)
        except can.CanError:
            pass

    def _run_python_can(self) -> None:
        bus = self.bus
        while not self._stop.is_set():
            msg = bus.recv(0.01)
            if msg is None:
                continue
            # Every frame that has arrived, then every reply: one wake-up per burst of commands
            # (a thread of the bridge's process competes for its interpreter lock).
            batch = [msg]
            while True:
                more = bus.recv(0.0)
                if more is None:
                    break
                batch.append(more)
            self.handle_batch(batch, time.monotonic())

    def handle_batch(self, batch: list, now: float) -> None:
        """Applies a burst of python-can messages, then sends every reply on the first wire."""
        replies = self.handle_frames([(m.arbitration_id, bytes(m.data)) for m in batch if not m.is_error_frame], now)
        for can_id, data in replies:
            try:
                self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            except can.CanError:
                pass

    def handle_frames(self, batch, now: float) -> list[tuple[int, bytes]]:
        """Applies a burst of ``(id, data)`` frames; returns the replies (decoded and encoded all
        at once), ``(MASTER_ID, data)`` each."""
        frames, rows, answering = [], [], []
        for can_id, data in batch:
            self.frames += 1
            motor = self.motors.get(can_id)
            if motor is None:
                continue  # another device's frame
            motor.advance(now)
            special = mit_can.SPECIAL.get(data)
            if special == "enter":  # (re)entering motor mode clears a fault whose cause is gone
                motor.enabled = True
                if motor.temperature_c < OVER_TEMPERATURE_C - 10.0:
                    motor.faults &= ~mit_can.FAULT_OVER_TEMPERATURE
            elif special == "exit":
                motor.enabled = False
            elif special == "zero":
                motor.q = 0.0
            elif len(data) == 8:
                frames.append(data)
                rows.append(self._row[motor.motor_id])
            else:
                self.bad_frames += 1
                continue
            if motor.replying:
                answering.append(motor)
        codec = self.table.compiled()  # the same frames as the Python codec, without numpy's per-call cost
        if frames:
            decoded = codec.decode_commands(b"".join(frames), rows) if codec else self.table.decode_commands(frames, rows).tolist()
            for values, row in zip(decoded, rows):
                motor = self._order[row]
                motor.last = tuple(values)
                motor.commands += 1
        if not answering:
            return []
        fields = ([m.motor_id for m in answering], [m.q for m in answering], [m.dq for m in answering],
                  [m.tau for m in answering], [m.temperature_c for m in answering], [m.faults for m in answering],
                  [self._row[m.motor_id] for m in answering])
        if codec is None:
            return [(MASTER_ID, data) for data in self.table.encode_replies(*fields)]
        block = codec.encode_replies(*fields, 8, MASTER_ID)
        return [(MASTER_ID, block[i:i + 8]) for i in range(0, len(block), 8)]

    def error_frames(self, wire: Wire, count: int, error_class: int = CAN_ERR_PROT) -> None:
        """``count`` error frames on ``wire`` (each also takes its time on the wire)."""
        frame = bytes(8)
        wire.free_at = max(time.monotonic(), wire.free_at) + count * ERROR_FRAME_BITS / (wire.timing.bitrate if wire.timing else 1e6)
        self._send(wire, [(CAN_ERR_FLAG | error_class, frame)] * count)


def _command(emulator: MotorEmulator, words: list[str]) -> str | None:
    """A line from standard input: ``silent ID 1|0``, ``temperature ID °C``, ``fault ID FLAGS``,
    ``busoff CHANNEL 1|0`` (the wire goes off, an error frame says so; 0: restarted),
    ``errors CHANNEL N`` (an error-frame burst), ``load CHANNEL FRAMES`` (another device's frames on
    the wire each cycle), ``stats`` (answers ``stats FRAMES COMMANDS``: frames received, command
    frames applied)."""
    if words == ["stats"]:
        return f"stats {emulator.frames} {sum(m.commands for m in emulator.motors.values())}"
    if words[0] in ("busoff", "errors", "load"):
        wire = emulator.wire(words[1])
        if words[0] == "busoff":
            wire.off = words[2] == "1"
            emulator.error_frames(wire, 1, CAN_ERR_BUSOFF if wire.off else CAN_ERR_RESTARTED)
        elif words[0] == "errors":
            emulator.error_frames(wire, int(words[2]))
        else:
            wire.foreign_frames = int(words[2])
        return None
    motor = emulator.motors[int(words[1])]
    if words[0] == "silent":
        motor.replying = words[2] != "1"
    elif words[0] == "temperature":
        motor.temperature_c = float(words[2])
    elif words[0] == "fault":
        motor.faults = int(words[2], 0)
    else:
        raise ValueError(words)
    return None


def main(argv=None) -> int:
    """The motors of a hardware file, emulated in a process of their own on a UDP CAN wire."""
    import argparse

    from services.hardware.canbus import UdpCanBus
    from whleaper.devices.hardware_config import HARDWARE_FILE, load_hardware_config
    from whleaper.model.robot import load_whleaper
    parser = argparse.ArgumentParser(prog="python -m services.emulators.motors", description=main.__doc__)
    parser.add_argument("--config-file", default=str(HARDWARE_FILE))
    parser.add_argument("--peers", required=True, help="the bridge's UDP port of each CAN channel, in the "
                        "configuration's order (comma-separated)")
    parser.add_argument("--no-wire-time", action="store_true", help="hand the replies over at once (no bus timing)")
    args = parser.parse_args(argv)
    hw = load_hardware_config(load_whleaper().joint_names, args.config_file)
    peers = [int(p) for p in args.peers.split(",")]
    if len(peers) != len(hw.can_buses):
        parser.error(f"--peers: {len(peers)} ports for {len(hw.can_buses)} CAN channels")
    wires = [Wire(UdpCanBus(c.channel, 0, port, fd=c.bus.fd), c.channel, None if args.no_wire_time else c.bus)
             for c, port in zip(hw.can_buses, peers)]
    emulator = MotorEmulator("emulated-can", dict(zip(hw.can_ids, hw.models)), wires=wires)
    return run_as_process("motor-emulator", ",".join(str(w.bus.port) for w in wires), emulator.run, emulator._release,
                          lambda words: _command(emulator, words))


if __name__ == "__main__":
    sys.exit(main())
