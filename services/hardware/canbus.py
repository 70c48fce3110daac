"""CAN buses for the emulated motors, behind python-can's bus interface: in-process without copies
(:class:`LoopbackBus`), and between two processes over loopback UDP (:class:`UdpCanBus`).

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


class UdpCanBus(can.BusABC):
    """A CAN wire between two processes on this machine: SocketCAN ``can_frame`` records
    (``<IB3x8s``: id, length, data) in UDP datagrams from ``local_port`` to ``peer_port`` on the
    loopback interface. The emulated motors run as a process of their own over it, so they do not
    compete with the bridge for its interpreter lock.

    :meth:`send` puts one frame in a datagram, as a driver on SocketCAN makes one system call a
    frame. :meth:`send_burst` puts several in one datagram: the emulated motors answer a tick's
    frames with it, one system call instead of ten, since on the robot the motors' replies cost the
    computer nothing to send. A receiver hands the frames of a datagram out one by one, in order."""

    _FRAME = struct.Struct("<IB3x8s")
    BURST_MAX = 64  # frames in a datagram at most (1 KiB)

    def __init__(self, channel: str, local_port: int, peer_port: int, **kwargs):
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"udp-can {local_port}->{peer_port}"
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self._sock.bind(("127.0.0.1", local_port))
        self._sock.setblocking(False)
        self._peer = ("127.0.0.1", peer_port)
        self.port = self._sock.getsockname()[1]
        self._pending: collections.deque = collections.deque()  # the rest of a burst's frames

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._sendto(self._pack(msg))

    def send_burst(self, msgs) -> None:
        """Several frames in one datagram (:attr:`BURST_MAX` at most in each)."""
        frames = [self._pack(msg) for msg in msgs]
        for start in range(0, len(frames), self.BURST_MAX):
            self._sendto(b"".join(frames[start:start + self.BURST_MAX]))

    def _pack(self, msg: can.Message) -> bytes:
        return self._FRAME.pack(msg.arbitration_id, msg.dlc, bytes(msg.data).ljust(8, b"\0"))

    def _sendto(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self._peer)
        except OSError as exc:  # the peer is not there (yet): the frames are lost, as on a wire
            raise can.CanOperationError(str(exc)) from None

    def _recv_internal(self, timeout: float | None):
        if self._pending:
            return self._pending.popleft(), False
        size = self._FRAME.size
        try:
            data = self._sock.recv(size * self.BURST_MAX)
        except BlockingIOError:
            if timeout == 0.0:
                return None, False
            ready, _, _ = select.select([self._sock], [], [], timeout)
            if not ready:
                return None, False
            try:
                data = self._sock.recv(size * self.BURST_MAX)
            except BlockingIOError:
                return None, False
        if not data or len(data) % size:
            return None, False  # not frames: dropped, as a transceiver drops a malformed frame
        for can_id, dlc, payload in self._FRAME.iter_unpack(data):
            self._pending.append(can.Message(arbitration_id=can_id, data=payload[:min(dlc, 8)], is_extended_id=False))
        return self._pending.popleft(), False

    def shutdown(self) -> None:
        self._sock.close()
        super().shutdown()


def open_bus(interface: str, channel: str) -> can.BusABC:
    """A CAN bus by interface name: ``loopback`` (:class:`LoopbackBus`), or any python-can
    interface (``socketcan`` on the robot or a vcan interface, ``virtual``)."""
    if interface == "loopback":
        return LoopbackBus(channel)
    return can.Bus(interface=interface, channel=channel, receive_own_messages=False)
