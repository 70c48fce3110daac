"""CAN buses for the emulated motors, behind python-can's bus interface: in-process without copies
(:class:`LoopbackBus`), and between two processes over loopback UDP (:class:`UdpCanBus`, classic
or FD, error frames included).

python-can's own ``virtual`` interface deep-copies every message for every receiver (about 15 µs a
frame here, 20 frames a tick at 1 kHz); frames are immutable bytes, so this bus hands the same
message object to the other ends. Every bus opened on one channel name in one process receives
what the others send, as on a wire. The driver code is the same as on a real interface.
"""

from __future__ import annotations

import collections
import select
import socket
import struct
import threading

import can


class LoopbackBus(can.BusABC):
    _channels: dict[str, list[LoopbackBus]] = {}
    _lock = threading.Lock()

    def __init__(self, channel: str, **kwargs):
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"loopback {channel}"
        self._channel = channel
        self._queue: collections.deque = collections.deque(maxlen=100_000)
        self._ready = threading.Condition()
        with self._lock:
            self._channels.setdefault(channel, []).append(self)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        for bus in self._channels.get(self._channel, ()):
            if bus is not self:
                bus._queue.append(msg)
                if bus._waiting:
                    with bus._ready:
                        bus._ready.notify()

    _waiting = False

    def _recv_internal(self, timeout: float | None):
        q = self._queue
        if q:
            return q.popleft(), False
        if timeout == 0.0:
            return None, False
        with self._ready:
            self._waiting = True
            try:
                self._ready.wait_for(lambda: bool(q), timeout)
            finally:
                self._waiting = False
        return (q.popleft(), False) if q else (None, False)

    def shutdown(self) -> None:
        with self._lock:
            peers = self._channels.get(self._channel, [])
            if self in peers:
                peers.remove(self)
        super().shutdown()


CAN_EFF_FLAG = 0x8000_0000  # SocketCAN's can_id flags: a 29-bit identifier
CAN_ERR_FLAG = 0x2000_0000  # an error frame (its class in the low bits, details in the data)
CAN_ERR_MASK = 0x1FFF_FFFF
CAN_ERR_CRTL = 0x0000_0004  # error classes (linux/can/error.h)
CAN_ERR_PROT = 0x0000_0008
CAN_ERR_BUSOFF = 0x0000_0040
CAN_ERR_RESTARTED = 0x0000_0100
CANFD_BRS = 0x01  # canfd_frame.flags: bit rate switch


class UdpCanBus(can.BusABC):
    """A CAN wire between two processes on this machine: SocketCAN frame records in UDP datagrams
    from ``local_port`` to ``peer_port`` on the loopback interface, ``can_frame`` (``<IBBBB8s``,
    16 bytes: id and flags, length, pad, res0, len8_dlc, data) or, on a CAN FD wire (``fd``),
    ``canfd_frame`` (``<IBBBB64s``, 72 bytes: id and flags, length, flags (BRS), res0, res1,
    data). The id carries SocketCAN's flags: :data:`CAN_ERR_FLAG` marks an error frame, as a
    SocketCAN socket with an error filter receives them. The emulated motors run as a process of
    their own over it, so they do not compete with the bridge for its interpreter lock.

    :meth:`send` puts one frame in a datagram. :meth:`send_frames` puts a tick's frames in one
    datagram, one system call for all (SocketCAN's ``sendmmsg`` does the same on the robot);
    :meth:`recv_frames` takes every frame that has arrived as ``(id, data)``, without python-can's
    message objects. A receiver hands the frames of a datagram out in order."""

    CLASSIC = struct.Struct("<IBBBB8s")
    FD = struct.Struct("<IBBBB64s")
    BURST_MAX = 64  # frames in a datagram at most

    def __init__(self, channel: str, local_port: int, peer_port: int, fd: bool = False, **kwargs):
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"udp-can{'-fd' if fd else ''} {local_port}->{peer_port}"
        self.fd = fd
        self._record = self.FD if fd else self.CLASSIC
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self._sock.bind(("127.0.0.1", local_port))
        self._sock.setblocking(False)
        self._peer = ("127.0.0.1", peer_port)
        self.port = self._sock.getsockname()[1]
        self._pending: collections.deque = collections.deque()  # the rest of a burst's frames
        self.dropped_datagrams = 0  # not whole frame records

    def fileno(self) -> int:
        return self._sock.fileno()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._sendto(self._pack(self._id_of(msg), bytes(msg.data)))

    def send_burst(self, msgs) -> None:
        """Several python-can messages in datagrams of :attr:`BURST_MAX` frames at most."""
        self.send_frames([(self._id_of(m), bytes(m.data)) for m in msgs])

    def wire(self) -> tuple[int, int, int]:
        """``(file descriptor, peer port, record size)``: what the compiled wires
        (``CanWires``, whleaper/control/native/mit_codec.hpp) send and receive this wire's
        records with, a burst of at most :attr:`BURST_MAX` a datagram."""
        return self._sock.fileno(), self._peer[1], self._record.size

    def send_frames(self, frames) -> None:
        """``(id, data)`` frames (the id with SocketCAN's flags) in as few datagrams as fit."""
        records = [self._pack(can_id, data) for can_id, data in frames]
        for start in range(0, len(records), self.BURST_MAX):
            self._sendto(b"".join(records[start:start + self.BURST_MAX]))

    @staticmethod
    def _id_of(msg: can.Message) -> int:
        return msg.arbitration_id | (CAN_EFF_FLAG if msg.is_extended_id else 0) | (CAN_ERR_FLAG if msg.is_error_frame else 0)

    def _pack(self, can_id: int, data: bytes) -> bytes:
        if self.fd:
            return self.FD.pack(can_id, len(data), CANFD_BRS, 0, 0, data)
        return self.CLASSIC.pack(can_id, len(data), 0, 0, 0, data)

    def _sendto(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self._peer)
        except OSError as exc:  # the peer is not there (yet): the frames are lost, as on a wire
            raise can.CanOperationError(str(exc)) from None

    def recv_frames(self, max_datagrams: int = 16) -> list[tuple[int, bytes]]:
        """The frames that have arrived, ``(id with flags, data)``, in order (non-blocking), from
        ``max_datagrams`` datagrams at most: a reader that shares its interpreter with a busy
        thread waits for the lock after each system call, and must not chase a sender forever."""
        out = [self._pending.popleft() for _ in range(len(self._pending))]
        size, record = self._record.size, self._record
        for _ in range(max_datagrams):
            try:
                data = self._sock.recv(size * self.BURST_MAX)
            except (BlockingIOError, InterruptedError):
                return out
            if not data or len(data) % size:
                self.dropped_datagrams += 1  # not frames: dropped, as a transceiver drops a malformed frame
                continue
            limit = 64 if self.fd else 8
            out.extend((can_id, payload[:min(length, limit)]) for can_id, length, _f, _r0, _r1, payload in record.iter_unpack(data))
        return out

    def _recv_internal(self, timeout: float | None):
        if not self._pending:
            self._pending.extend(self.recv_frames())
        if not self._pending and timeout != 0.0:
            ready, _, _ = select.select([self._sock], [], [], timeout)
            if ready:
                self._pending.extend(self.recv_frames())
        if not self._pending:
            return None, False
        can_id, data = self._pending.popleft()
        return can.Message(arbitration_id=can_id & CAN_ERR_MASK, data=data, is_extended_id=bool(can_id & CAN_EFF_FLAG),
                           is_error_frame=bool(can_id & CAN_ERR_FLAG), is_fd=self.fd, bitrate_switch=self.fd), False

    def shutdown(self) -> None:
        self._sock.close()
        super().shutdown()


def open_bus(interface: str, channel: str, fd: bool = False) -> can.BusABC:
    """A CAN bus by interface name: ``loopback`` (:class:`LoopbackBus`), or any python-can
    interface (``socketcan`` on the robot or a vcan interface, ``virtual``); ``fd``: CAN FD frames
    (the interface's bit rates are set on the interface, ``ip link set can0 type can bitrate 1000000
    dbitrate 5000000 fd on``). On SocketCAN the error frames are received too (bus-off, error bursts)."""
    if interface == "loopback":
        return LoopbackBus(channel)
    extra = {"fd": True} if fd else {}
    if interface == "socketcan":
        extra["can_filters"] = None
        extra["receive_own_messages"] = False
        bus = can.Bus(interface=interface, channel=channel, **extra)
        try:  # every error class (linux/can/raw.h: CAN_RAW_ERR_FILTER)
            bus.socket.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_ERR_FILTER, struct.pack("=I", CAN_ERR_MASK))
        except (AttributeError, OSError):
            pass
        return bus
    return can.Bus(interface=interface, channel=channel, receive_own_messages=False, **extra)
