"""Impedance motors on a CAN bus, emulated: each answers MIT-layout frames as a motor would.

A motor in motor mode applies ``tau = kp (q_des − q) + kd (dq_des − dq) + tau_ff`` (clamped to its
model's peak torque) to a simple rotor (inertia, viscous friction) between two commands, heats up
with the torque squared and cools towards ambient, and replies to every frame with its position,
velocity, torque, temperature and fault flags. Faults to inject: a motor that stops replying, a
fault flag, a temperature. Runs on python-can's in-process loopback bus (tests, the bridge's ``--emulate``), python-can's
virtual bus, or a real interface.

    with MotorEmulator("whleaper-can", {1: models["hip_18nm"], 2: …}) as emu: …
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field

import can

from services.emulators import EmulatorThread, run_as_process
from services.hardware.canbus import open_bus
from whleaper.devices import mit_can
from whleaper.devices.mit_can import MotorRange

MASTER_ID = 0  # replies go to the master's id, the motor's own id in their first byte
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


class MotorEmulator(EmulatorThread):
    def __init__(self, channel: str, motors: dict[int, MotorRange], interface: str = "loopback", bus=None):
        """``interface``: ``loopback`` (in-process, :mod:`services.hardware.canbus`), or any
        python-can interface (``virtual``, ``socketcan`` on a real or vcan interface); or an open
        ``bus`` (a :class:`~services.hardware.canbus.UdpCanBus` to another process)."""
        self.bus = bus if bus is not None else open_bus(interface, channel)
        self.motors = {i: EmulatedMotor(i, model) for i, model in motors.items()}
        self._order = list(self.motors.values())
        self._row = {m.motor_id: k for k, m in enumerate(self._order)}
        self.table = mit_can.RangeTable([m.model for m in self._order])
        self.frames = 0
        self._burst = hasattr(self.bus, "send_burst")
        self.bad_frames = 0
        self._stop = threading.Event()

    def _release(self) -> None:
        self.bus.shutdown()

    def run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.01)
            if msg is None:
                continue
            # Every frame that has arrived, then every reply: one wake-up per burst of commands
            # (a thread of the bridge's process competes for its interpreter lock).
            batch = [msg]
            while True:
                more = self.bus.recv(0.0)
                if more is None:
                    break
                batch.append(more)
            self.handle_batch(batch, time.monotonic())

    def handle_batch(self, batch: list, now: float) -> None:
        """Applies a burst of frames, then sends every reply (decoded and encoded all at once)."""
        frames, rows, answering = [], [], []
        for msg in batch:
            self.frames += 1
            motor = self.motors.get(msg.arbitration_id)
            if motor is None:
                continue  # another device's frame
            data = bytes(msg.data)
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
        if frames:
            for values, row in zip(self.table.decode_commands(frames, rows).tolist(), rows):
                motor = self._order[row]
                motor.last = tuple(values)
                motor.commands += 1
        if not answering:
            return
        replies = self.table.encode_replies([m.motor_id for m in answering], [m.q for m in answering],
                                            [m.dq for m in answering], [m.tau for m in answering],
                                            [m.temperature_c for m in answering], [m.faults for m in answering],
                                            [self._row[m.motor_id] for m in answering])
        messages = [can.Message(arbitration_id=MASTER_ID, data=data, is_extended_id=False) for data in replies]
        if self._burst:
            try:
                self.bus.send_burst(messages)  # one datagram to the other process (UdpCanBus)
            except can.CanError:
                pass
            return
        for msg in messages:
            try:
                self.bus.send(msg)
            except can.CanError:
                pass


def _command(emulator: MotorEmulator, words: list[str]) -> str | None:
    """A line from standard input: ``silent ID 1|0``, ``temperature ID °C``, ``fault ID FLAGS``,
    ``stats`` (answers ``stats FRAMES COMMANDS``: frames received, command frames applied)."""
    if words == ["stats"]:
        return f"stats {emulator.frames} {sum(m.commands for m in emulator.motors.values())}"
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
    parser.add_argument("--peer", type=int, required=True, help="the bridge's UDP port")
    args = parser.parse_args(argv)
    hw = load_hardware_config(load_whleaper().joint_names, args.config_file)
    bus = UdpCanBus("emulated-can", 0, args.peer)
    emulator = MotorEmulator("emulated-can", dict(zip(hw.can_ids, hw.models)), bus=bus)
    return run_as_process("motor-emulator", str(bus.port), emulator.run, bus.shutdown,
                          lambda words: _command(emulator, words))


if __name__ == "__main__":
    sys.exit(main())
