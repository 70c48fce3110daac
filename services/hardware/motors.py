"""The motor bus: impedance commands over CAN to each joint's motor, replies back (``whleaper.mit_can``).

    bus = CanMotorBus({"left_knee": (4, models["knee_50nm"]), …}, channel="can0", interface="socketcan")
    bus.enable()                     # enter motor mode; MotorTimeoutError names the silent ones
    bus.send({"left_knee": (q, dq, kp, kd, tau)}, …)
    bus.poll()                       # non-blocking: takes the replies that arrived
    bus.status["left_knee"]          # position, velocity, torque, temperature, faults, reply age

Every value goes through the model's clamps on the way out (the codec clamps). A motor that has not
answered for ``reply_timeout_s`` of commands is reported (:meth:`silent`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import can

from whleaper import mit_can
from whleaper.errors import WhleaperError
from whleaper.mit_can import MotorRange

from . import DeviceNotFoundError


class MotorTimeoutError(WhleaperError):
    """Motors did not reply in time."""


@dataclass
class MotorStatus:
    position_rad: float = 0.0
    velocity_rad_s: float = 0.0
    torque_nm: float = 0.0
    temperature_c: float = float("nan")
    faults: int = 0
    last_reply_t: float | None = None
    last_sent_t: float | None = None
    replies: int = 0


class CanMotorBus:
    def __init__(self, motors: dict[str, tuple[int, MotorRange]], channel: str, interface: str = "virtual",
                 reply_timeout_s: float = 0.01):
        try:
            self.bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False)
        except (can.CanError, OSError, ValueError) as exc:
            raise DeviceNotFoundError(f"CAN {interface} {channel}: {exc}") from None
        self.motors = dict(motors)
        self.by_id = {can_id: joint for joint, (can_id, _) in self.motors.items()}
        self.status = {joint: MotorStatus() for joint in self.motors}
        self.reply_timeout_s = reply_timeout_s
        self.sent = 0
        self.send_errors = 0
        self.bad_replies = 0

    def close(self) -> None:
        self.bus.shutdown()

    def _send(self, can_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
            self.sent += 1
        except can.CanError:
            self.send_errors += 1
        self.status[self.by_id[can_id]].last_sent_t = time.monotonic()

    def special(self, frame: bytes, joints=None) -> None:
        for joint in joints or self.motors:
            self._send(self.motors[joint][0], frame)

    def enable(self, timeout_s: float = 0.2) -> None:
        """Enter motor mode on every motor and wait for each one's reply."""
        t0 = time.monotonic()
        self.special(mit_can.ENTER_MOTOR_MODE)
        while time.monotonic() - t0 < timeout_s:
            self.poll()
            if all(s.last_reply_t is not None and s.last_reply_t >= t0 for s in self.status.values()):
                return
            time.sleep(0.001)
        silent = [j for j, s in self.status.items() if s.last_reply_t is None or s.last_reply_t < t0]
        raise MotorTimeoutError(f"no reply to 'enter motor mode' from {', '.join(silent)}")

    def disable(self) -> None:
        self.special(mit_can.EXIT_MOTOR_MODE)

    def send(self, commands: dict[str, tuple[float, float, float, float, float]]) -> None:
        """One impedance command ``(q, dq, kp, kd, tau)`` per joint named."""
        for joint, (q, dq, kp, kd, tau) in commands.items():
            can_id, model = self.motors[joint]
            self._send(can_id, mit_can.encode_command(model, q, dq, kp, kd, tau))

    def poll(self) -> int:
        """Takes every reply that has arrived; returns how many."""
        n = 0
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                return n
            data = bytes(msg.data)
            joint = self.by_id.get(data[0]) if data else None
            if joint is None:
                self.bad_replies += 1
                continue
            try:
                rep = mit_can.decode_reply(self.motors[joint][1], data)
            except ValueError:
                self.bad_replies += 1
                continue
            s = self.status[joint]
            s.position_rad, s.velocity_rad_s, s.torque_nm = rep.position_rad, rep.velocity_rad_s, rep.torque_nm
            s.temperature_c, s.faults = rep.temperature_c, rep.faults
            s.last_reply_t = time.monotonic()
            s.replies += 1
            n += 1

    def silent(self) -> list[str]:
        """The joints whose motor has not answered what was sent to it more than
        ``reply_timeout_s`` ago (a bus with nothing sent has no silent motor)."""
        out = []
        for joint, s in self.status.items():
            if s.last_sent_t is None:
                continue
            last = s.last_reply_t if s.last_reply_t is not None else -float("inf")
            if s.last_sent_t - last > self.reply_timeout_s:
                out.append(joint)
        return out
