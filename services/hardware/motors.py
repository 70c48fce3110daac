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
from services.hardware.canbus import CAN_ERR_BUSOFF, CAN_ERR_FLAG, CAN_ERR_RESTARTED, open_bus
from whleaper.devices import mit_can
from whleaper.devices.mit_can import MotorRange
from whleaper.errors import NonFiniteInputError, WhleaperError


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
        self._row_lut = np.full(256, -1, np.int64)  # the same, as the compiled pieces look it up
        for row, can_id in enumerate(self._ids):
            if 0 <= can_id < 256:
                self._row_lut[can_id] = row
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
        #: commands sent to a motor that had not replied since the one before (the MIT replies carry
        #: no sequence): its replies come later than a period, a bus over its load or a slow motor,
        #: counted before it is silent
        self.late_replies = np.zeros(n, dtype=np.int64)
        self.reply_timeout_s = reply_timeout_s
        #: the compiled codec (whleaper/control/native/mit_codec.hpp) where the module is built: a
        #: tick's commands coded in one call (a transport may use it further, CanMotorBus does)
        self._codec = self.table.compiled()
        self._all_rows = np.arange(n, dtype=np.int64)
        self._id_array = np.asarray(self._ids, np.int64)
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
        else:
            self.late_replies[row] += 1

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
        """One command per motor, arrays in the order the motors were given (one encoding call).
        The replies that arrived meanwhile are taken first: a reply is late only if it has not come
        when the next command goes."""
        if self.receive_before_send:
            self._take_arrivals()
        count, accepted = self._encode_transmit(q, dq, kp, kd, tau)
        now = time.monotonic()
        self.sent += accepted
        self.send_errors += count - accepted
        if not self.receive_before_send:  # the exchange that carries the commands brings the replies
            self._flush()
            self._take_arrivals(self._collected())
        self.last_sent_t[:] = now
        waiting = self._unanswered_since != np.inf  # not replied since the command before: late
        self.late_replies += waiting
        self._unanswered_since[~waiting] = now
        if self.receive_before_send:
            self._flush()

    def _encode_transmit(self, q, dq, kp, kd, tau) -> tuple[int, int]:
        """Encodes one command per motor and queues them; (frames, how many the transport took)."""
        if self._codec is None:
            frames = self.table.encode_commands(q, dq, kp, kd, tau)
        else:
            block = self._codec.encode_commands(q, dq, kp, kd, tau, self._all_rows, self._id_array, 8)
            if block is None:
                raise NonFiniteInputError("CAN commands: a value is not finite")
            frames = [block[i:i + 8] for i in range(0, len(block), 8)]
        return len(frames), self._transmit_all(frames)

    @property
    def compiled(self) -> bool:
        """Whether the frames are coded by the compiled codec."""
        return self._codec is not None

    def _transmit_all(self, frames: list[bytes]) -> int:
        """Queues one frame per motor (in the motors' order); how many the transport took."""
        return sum(self._transmit(row, frame) for row, frame in enumerate(frames))

    _arrived: list | None = None  # replies taken by :meth:`_take_arrivals`, not decoded yet
    receive_before_send = True  # a transport whose receiving costs an exchange of its own says False

    def _collected(self) -> list[bytes]:
        """Replies the transport already holds (taken in an exchange of its own), without new I/O."""
        return []

    def _take_arrivals(self, replies: list[bytes] | None = None) -> None:
        """Takes the replies that arrived (``replies``, else :meth:`_receive`) and marks their
        motors answered, decoding them later (:meth:`poll`): before a command goes, only whether
        each motor replied matters."""
        arrived = self._arrived if self._arrived is not None else []
        now = time.monotonic()
        for data in self._receive() if replies is None else replies:
            row = self._row_of_id.get(data[0]) if len(data) == 8 else None
            if row is None:
                self.bad_replies += 1
                continue
            arrived.append((data, row))
            self._unanswered_since[row] = np.inf
            self.last_reply_t[row] = now
        self._arrived = arrived

    _decoded = None  # replies a compiled transport decoded as they arrived, since the last poll (None: none does)

    def poll(self) -> int:
        """Takes every reply that has arrived; returns how many."""
        self._take_arrivals()
        if self._decoded is not None:  # decoded already, on arrival
            decoded, self._decoded = self._decoded, 0
            return decoded
        arrived, self._arrived = self._arrived, None
        if not arrived:
            return 0
        rows = [r for _, r in arrived]
        position, velocity, torque, temperature, faults, replies = (self.position, self.velocity, self.torque,
                                                                    self.temperature, self.faults, self.replies)
        # a motor replying twice: the later reply wins (assignment order)
        for (_, q, dq, tau, temp, flags), row in zip(self.table.decode_reply_rows([d for d, _ in arrived], rows), rows):
            position[row], velocity[row], torque[row], temperature[row], faults[row] = q, dq, tau, temp, flags
            replies[row] += 1
        return len(rows)

    def silent(self) -> list[str]:
        """The joints whose motor has not answered what was sent to it more than
        ``reply_timeout_s`` ago (a bus with nothing sent has no silent motor)."""
        late = time.monotonic() - self._unanswered_since > self.reply_timeout_s
        return [self.joints[i] for i in np.flatnonzero(late)] if np.count_nonzero(late) else []


class CanMotorBus(MotorBus):
    """The motors on one or several CAN channels (python-can), classic or FD. A tick's frames go
    out channel by channel, in one system call a channel where the bus takes a batch
    (:meth:`~services.hardware.canbus.UdpCanBus.send_frames`), else one a frame; on datagram
    wires with the compiled module built, the whole exchange is compiled (``CanWires``). Error frames are
    counted per channel (:attr:`error_frames`); a bus-off latches a link fault until the
    controller reports it restarted."""

    def __init__(self, motors: dict[str, tuple[int, MotorRange]], channel: str = "can0", interface: str = "socketcan",
                 reply_timeout_s: float = 0.01, bus=None, *, channels: dict[str, list[str]] | None = None,
                 buses: dict | None = None, fd: frozenset[str] = frozenset(), compiled: bool | None = None):
        """``interface``: a python-can interface (``socketcan`` on the robot), or ``loopback`` for
        in-process emulated motors (:mod:`services.hardware.canbus`); or an open ``bus``.
        ``channels``: channel → its joints (default: every motor on ``channel``); ``buses``: the
        open bus of each channel; ``fd``: the channels that carry CAN FD frames; ``compiled``: the
        frames coded by the compiled codec (None: where the buses and the module allow, see below;
        False: in Python)."""
        channels = dict(channels) if channels is not None else {channel: list(motors)}
        opened = dict(buses or ({channel: bus} if bus is not None else {}))
        self.buses: dict[str, can.BusABC] = {}
        try:
            for name in channels:
                self.buses[name] = opened[name] if name in opened else open_bus(interface, name, fd=name in fd)
        except (can.CanError, OSError, ValueError) as exc:
            for b in self.buses.values():
                b.shutdown()
            raise DeviceNotFoundError(f"CAN {interface} {name}: {exc}") from None
        super().__init__(motors, reply_timeout_s)
        self.fd = frozenset(fd)
        self.bus = next(iter(self.buses.values()))  # the first channel's (one-channel callers)
        self._channel_of_row = [""] * len(self.joints)
        for name, joints in channels.items():
            for joint in joints:
                self._channel_of_row[self.joints.index(joint)] = name
        self._rows_of = {name: [r for r, c in enumerate(self._channel_of_row) if c == name] for name in self.buses}
        self._queued: dict[str, list] = {name: [] for name in self.buses}
        self.error_frames = {name: 0 for name in self.buses}
        self.bus_off: dict[str, bool] = {name: False for name in self.buses}
        # The compiled path: where every bus is a datagram wire (UdpCanBus) and the compiled module
        # is built, a tick's commands are coded and sent, and each wire's replies received and
        # decoded, in one call each (CanWires, whleaper/control/native/mit_codec.hpp): no Python
        # object a frame, no system call from Python. Else frame by frame in Python.
        from whleaper.control.native import compiled_class  # here: a driver's import stays light
        wires = all(hasattr(b, "wire") for b in self.buses.values())
        self._wires_class = compiled_class("CanWires") if wires and self._codec is not None else None
        compiled_wires = self._wires_class is not None
        if compiled is False:
            self._codec = None
        elif compiled and not compiled_wires:
            raise RuntimeError("the compiled codec: " + ("not built" if wires else "a bus is no datagram wire"))
        self._records = compiled_wires and self._codec is not None
        self._wire_names = list(self.buses)
        self._wires = None  # the CanWires, made at the first exchange (the wires' peers known by then)
        self._decoded = 0 if self._records else None

    def close(self) -> None:
        for bus in self.buses.values():
            bus.shutdown()

    def _transmit(self, row: int, data: bytes) -> bool:
        self._queued[self._channel_of_row[row]].append((self._ids[row], data))
        return True

    def _transmit_all(self, frames: list[bytes]) -> int:
        for name, rows in self._rows_of.items():
            self._queued[name].extend((self._ids[r], frames[r]) for r in rows)
        return len(frames)

    def _wire_set(self):
        """The compiled wires (made once, at the first exchange)."""
        if self._wires is None:
            self._wires = self._wires_class(self._codec, [(*self.buses[name].wire(), self._rows_of[name])
                                               for name in self._wire_names], self._row_lut, self._id_array)
        return self._wires

    def send_all(self, q, dq, kp, kd, tau) -> None:
        if not self._records:
            return super().send_all(q, dq, kp, kd, tau)
        wires = self._wire_set()
        self._take_arrivals()  # a reply is late only if it has not come when the next command goes
        out = wires.send(q, dq, kp, kd, tau, self.last_sent_t, self._unanswered_since, self.late_replies)
        if out is None:
            raise NonFiniteInputError("CAN commands: a value is not finite")
        sent, lost = out
        self.sent += sent
        self.send_errors += lost

    def _flush(self) -> None:
        for name, frames in self._queued.items():
            if not frames:
                continue
            bus, fd = self.buses[name], name in self.fd
            try:
                if hasattr(bus, "send_frames"):
                    bus.send_frames(frames)
                else:
                    for can_id, data in frames:
                        bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_fd=fd,
                                             bitrate_switch=fd))
            except can.CanError:
                self.send_errors += len(frames)
                self.sent -= len(frames)
            frames.clear()

    def _receive(self) -> list[bytes]:
        out = []
        for name, bus in self.buses.items():
            if hasattr(bus, "recv_frames"):
                frames = bus.recv_frames()
            else:
                frames = []
                while (msg := bus.recv(0.0)) is not None:
                    frames.append((msg.arbitration_id | (CAN_ERR_FLAG if msg.is_error_frame else 0), bytes(msg.data)))
            for can_id, data in frames:
                if can_id & CAN_ERR_FLAG:
                    self._error_frame(name, can_id)
                else:
                    out.append(data)
        return out

    def _take_arrivals(self, replies: list[bytes] | None = None) -> None:
        if not self._records or replies is not None:
            return super()._take_arrivals(replies)
        decoded, bad, dropped, errors = self._wire_set().receive(
            self.position, self.velocity, self.torque, self.temperature, self.faults, self.replies, self.last_reply_t,
            self._unanswered_since)
        self._decoded += decoded
        self.bad_replies += bad + dropped  # a datagram that is no whole records: dropped, as a bad reply
        for wire, can_id in errors:
            self._error_frame(self._wire_names[wire], can_id)

    def _error_frame(self, channel: str, can_id: int) -> None:
        self.error_frames[channel] += 1
        if can_id & CAN_ERR_BUSOFF:
            self.bus_off[channel] = True
        elif can_id & CAN_ERR_RESTARTED:
            self.bus_off[channel] = False

    def link_faults(self) -> dict[str, str]:
        return {f"busoff:{name}": f"CAN bus {name} off (its controller saw too many errors): its motors unreachable"
                for name, off in self.bus_off.items() if off}

    def channel_counters(self) -> dict[str, dict]:
        """Per channel: its motors' late replies, the error frames seen, whether it is off."""
        return {name: {"late_replies": int(self.late_replies[rows].sum()) if rows else 0,
                       "error_frames": self.error_frames[name], "bus_off": self.bus_off[name], "fd": name in self.fd,
                       "joints": [self.joints[r] for r in rows]} for name, rows in self._rows_of.items()}
