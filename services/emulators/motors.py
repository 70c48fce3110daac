"""Impedance motors on a CAN bus, emulated: each answers MIT-layout frames as a motor would.

A motor in motor mode applies ``tau = kp (q_des − q) + kd (dq_des − dq) + tau_ff`` (clamped to its
model's peak torque) to a simple rotor (inertia, viscous friction) between two commands, heats up
with the torque squared and cools towards ambient, and replies to every frame with its position,
velocity, torque, temperature and fault flags. Faults to inject: a motor that stops replying, a
fault flag, a temperature. Runs on python-can's virtual bus (tests) or a real interface.

    with MotorEmulator("whleaper-can", {1: models["hip_18nm"], 2: …}) as emu: …
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import can

from whleaper import mit_can
from whleaper.mit_can import MotorRange

MASTER_ID = 0  # replies go to the master's id, the motor's own id in their first byte
OVER_TEMPERATURE_C = 90.0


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


class MotorEmulator:
    def __init__(self, channel: str, motors: dict[int, MotorRange], interface: str = "virtual"):
        self.bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False)
        self.motors = {i: EmulatedMotor(i, model) for i, model in motors.items()}
        self.frames = 0
        self.bad_frames = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "MotorEmulator":
        self._thread = threading.Thread(target=self.run, name="motor-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.bus.shutdown()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.01)
            if msg is None:
                continue
            self.frames += 1
            motor = self.motors.get(msg.arbitration_id)
            if motor is None:
                continue  # another device's frame
            data = bytes(msg.data)
            now = time.monotonic()
            motor.advance(now)
            special = mit_can.SPECIAL.get(data)
            if special == "enter":
                motor.enabled = True
            elif special == "exit":
                motor.enabled = False
            elif special == "zero":
                motor.q = 0.0
            else:
                try:
                    motor.last = mit_can.decode_command(motor.model, data)
                except ValueError:
                    self.bad_frames += 1
                    continue
                motor.commands += 1
            if motor.replying:
                reply = mit_can.encode_reply(motor.model, motor.motor_id, motor.q, motor.dq, motor.tau,
                                             motor.temperature_c, motor.faults)
                try:
                    self.bus.send(can.Message(arbitration_id=MASTER_ID, data=reply, is_extended_id=False))
                except can.CanError:
                    pass
