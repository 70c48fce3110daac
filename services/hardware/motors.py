"""The motor bus: impedance commands to each joint's motor, replies back, as MIT frames
(``whleaper.devices.mit_can``), over CAN (:class:`CanMotorBus`) or through the legs' EtherCAT
microcontrollers (:class:`services.hardware.ethercat.EthercatMotorBus`), one interface for both:

    bus = CanMotorBus({"left_knee": (4, models["knee_50nm"]), …}, channel="can0", interface="socketcan")
    bus.enable()                     # enter motor mode; MotorTimeoutError names the silent ones
    bus.send({"left_knee": (q, dq, kp, kd, tau)}, …)
    bus.poll()                       # non-blocking: takes the replies that arrived
    bus.status["left_knee"]          # position, velocity, torque, temperature, faults, reply age

Every value goes through the model's clamps on the way out (the codec clamps). A motor that has not
answered for ``reply_timeout_s`` of commands is reported (:meth:`silent`); a transport's own faults
(an EtherCAT slave out of OP, a CAN bus-off) are reported by :meth:`link_faults`.
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass

import can
import numpy as np

from services.hardware import DeviceNotFoundError
from services.hardware.canbus import open_bus
from whleaper.devices import mit_can
from whleaper.devices.mit_can import MotorRange
from whleaper.errors import WhleaperError


class MotorTimeoutError(WhleaperError):
    """Motors did not reply in time."""


@dataclass
class MotorStatus:
    """One motor's latest reply (a copy: :class:`CanMotorBus` keeps them as arrays)."""

    position_rad: float = 0.0
    velocity_rad_s: float = 0.0
    torque_nm: float = 0.0
    temperature_c: float = float("nan")
    faults: int = 0
    last_reply_t: float | None = None
    last_sent_t: float | None = None
    replies: int = 0


class MotorBus(abc.ABC):
    """What the bridge needs of a motor transport. A subclass moves frames: :meth:`_transmit` queues
    one frame for a motor, :meth:`_flush` sends what was queued, :meth:`_receive` returns the
    8-byte replies that arrived. The bookkeeping (latest values, reply ages, silence) is here."""

    def __init__(self, motors: dict[str, tuple[int, MotorRange]], reply_timeout_s: float):
        self.motors = dict(motors)
        self.joints = list(self.motors)
        self._ids = [can_id for can_id, _ in self.motors.values()]
        self._row_of_id = {can_id: i for i, can_id in enumerate(self._ids)}
        self.table = mit_can.RangeTable([model for _, model in self.motors.values()])
        n = len(self.joints)
        #: the latest reply of each motor, in the order the motors were given
        self.position = np.zeros(n)
        self.velocity = np.zeros(n)
        self.torque = np.zeros(n)
        self.temperature = np.full(n, np.nan)
        self.faults = np.zeros(n, dtype=np.int64)
        self.last_reply_t = np.full(n, -np.inf)
        self.last_sent_t = np.full(n, -np.inf)
        self._unanswered_since = np.full(n, np.inf)  # the first command sent after the last reply
        self.replies = np.zeros(n, dtype=np.int64)
        self.reply_timeout_s = reply_timeout_s
        self.sent = 0
        self.send_errors = 0
        self.bad_replies = 0

    # --- the transport ------------------------------------------------------------------------

    @abc.abstractmethod
    def _transmit(self, row: int, data: bytes) -> bool:
        """Queues (or sends) one frame to motor ``row``; False if the transport refused it."""

    def _flush(self) -> None:  # noqa: B027  (a hook: most transports send at once)
        """Sends what :meth:`_transmit` queued (a transport that sends at once has nothing to do)."""

    @abc.abstractmethod
    def _receive(self) -> list[bytes]:
        """The 8-byte replies that arrived since the last call (non-blocking)."""

    @abc.abstractmethod
    def close(self) -> None: ...

    def start(self) -> None:  # noqa: B027  (a hook: most transports need no start)
        """The cycle begins now (a transport whose devices watch the cycle's regularity starts it)."""

    def link_faults(self) -> dict[str, str]:
        """The transport's own faults now, key → description (none on a plain CAN bus)."""
        return {}

    # --- the interface ------------------------------------------------------------------------

    @property
    def status(self) -> dict[str, MotorStatus]:
        def t(v):
            return None if not np.isfinite(v) else float(v)
        return {j: MotorStatus(float(self.position[i]), float(self.velocity[i]), float(self.torque[i]),
                               float(self.temperature[i]), int(self.faults[i]), t(self.last_reply_t[i]),
                               t(self.last_sent_t[i]), int(self.replies[i])) for i, j in enumerate(self.joints)}

    def _send(self, row: int, data: bytes, now: float) -> None:
        if self._transmit(row, data):
            self.sent += 1
        else:
            self.send_errors += 1
        self.last_sent_t[row] = now
        if self._unanswered_since[row] == np.inf:
            self._unanswered_since[row] = now

    def special(self, frame: bytes, joints=None) -> None:
        now = time.monotonic()
        for joint in joints or self.joints:
            self._send(self.joints.index(joint), frame, now)
        self._flush()

    def enable(self, timeout_s: float = 0.2) -> None:
        """Enter motor mode on every motor and wait for each one's reply."""
        t0 = time.monotonic()
        self.special(mit_can.ENTER_MOTOR_MODE)
        while time.monotonic() - t0 < timeout_s:
            self.poll()
            if (self.last_reply_t >= t0).all():
                return
            time.sleep(0.001)
        silent = [j for i, j in enumerate(self.joints) if self.last_reply_t[i] < t0]
        raise MotorTimeoutError(f"no reply to 'enter motor mode' from {', '.join(silent)}")

    def disable(self) -> None:
        self.special(mit_can.EXIT_MOTOR_MODE)

    def send(self, commands: dict[str, tuple[float, float, float, float, float]]) -> None:
        """One impedance command ``(q, dq, kp, kd, tau)`` per joint named."""
        now = time.monotonic()
        for joint, (q, dq, kp, kd, tau) in commands.items():
            row = self.joints.index(joint)
            self._send(row, mit_can.encode_command(self.table.models[row], q, dq, kp, kd, tau), now)
        self._flush()

    def send_all(self, q, dq, kp, kd, tau) -> None:
        """One command per motor, arrays in the order the motors were given (one encoding call)."""
        now = time.monotonic()
        for row, frame in enumerate(self.table.encode_commands(q, dq, kp, kd, tau)):
            self._send(row, frame, now)
        self._flush()

    def poll(self) -> int:
        """Takes every reply that has arrived; returns how many."""
        frames, rows = [], []
        for data in self._receive():
            row = self._row_of_id.get(data[0]) if len(data) == 8 else None
            if row is None:
                self.bad_replies += 1
                continue
            frames.append(data)
            rows.append(row)
        if not frames:
            return 0
        decoded = self.table.decode_replies(frames, rows)
        idx = np.asarray(rows)  # a motor replying twice: the later reply wins (assignment order)
        self.position[idx], self.velocity[idx], self.torque[idx] = decoded[:, 1], decoded[:, 2], decoded[:, 3]
        self.temperature[idx], self.faults[idx] = decoded[:, 4], decoded[:, 5].astype(np.int64)
        self.last_reply_t[idx] = time.monotonic()
        self._unanswered_since[idx] = np.inf
        np.add.at(self.replies, idx, 1)
        return len(frames)

    def silent(self) -> list[str]:
        """The joints whose motor has not answered what was sent to it more than
        ``reply_timeout_s`` ago (a bus with nothing sent has no silent motor)."""
        late = time.monotonic() - self._unanswered_since > self.reply_timeout_s
        return [self.joints[i] for i in np.flatnonzero(late)] if late.any() else []


class CanMotorBus(MotorBus):
    """The motors on one CAN bus (python-can), each frame sent as it is given."""

    def __init__(self, motors: dict[str, tuple[int, MotorRange]], channel: str, interface: str = "socketcan",
                 reply_timeout_s: float = 0.01, bus=None):
        """``interface``: a python-can interface (``socketcan`` on the robot), or ``loopback`` for
        in-process emulated motors (:mod:`services.hardware.canbus`); or an open ``bus``."""
        try:
            self.bus = bus if bus is not None else open_bus(interface, channel)
        except (can.CanError, OSError, ValueError) as exc:
            raise DeviceNotFoundError(f"CAN {interface} {channel}: {exc}") from None
        super().__init__(motors, reply_timeout_s)

    def close(self) -> None:
        self.bus.shutdown()

    def _transmit(self, row: int, data: bytes) -> bool:
        try:
            self.bus.send(can.Message(arbitration_id=self._ids[row], data=data, is_extended_id=False))
            return True
        except can.CanError:
            return False

    def _receive(self) -> list[bytes]:
        out = []
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                return out
            out.append(bytes(msg.data))
