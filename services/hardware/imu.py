"""The IMU driver: a MicroStrain 3DM-GX5 on a serial port, through ``whleaper.devices.mip``.

    imu = MipImu("/dev/ttyACM0")   # DeviceNotFoundError if there is no such port
    imu.configure()                # idle, select accel/gyro/quaternion/timestamp at 1 kHz, stream
    while …:
        imu.poll()                 # non-blocking: reads what arrived, keeps the newest sample
        imu.latest, imu.age_s()    # the newest sample and how long ago it came

Bad bytes never raise: the parser skips and counts them (:attr:`counters`). Where the compiled
module is built, the port is read and parsed in one call (``MipStream``, the same packets and
counters as the Python parser, which stays the reference). A device that does not
answer a configuration command raises :class:`ImuNotRespondingError`.
"""

from __future__ import annotations

import dataclasses
import os
import time

import serial

from services.hardware import DeviceNotFoundError
from whleaper.devices import mip
from whleaper.errors import WhleaperError

#: The data fields streamed, each at the base rate (decimation 1: 1 kHz on a GX5-AHRS).
STREAM_FIELDS = [(mip.SENSOR_ACCEL, 1), (mip.SENSOR_GYRO, 1), (mip.SENSOR_QUATERNION, 1), (mip.SENSOR_TIMESTAMP, 1)]


class ImuNotRespondingError(WhleaperError):
    """The IMU did not acknowledge a command in time."""


class PythonMipStream:
    """The MIP stream parsed in Python (:class:`whleaper.devices.mip.MipParser` and
    :func:`~whleaper.devices.mip.imu_sample`), with the compiled ``MipStream``'s interface
    (whleaper/control/native/mip_stream.hpp): the reference that one is tested against."""

    def __init__(self, max_buffer: int = 64 * 1024):
        self.parser = mip.MipParser(max_buffer)
        self.field_errors = 0  # checksum-valid data packets with a field of the wrong size

    def read(self, fd: int) -> tuple[int, list, tuple | None]:
        """Reads what the (non-blocking) descriptor holds and parses it: see :meth:`feed`."""
        try:  # one system call (pyserial's read is several)
            data = os.read(fd, 65536)
        except OSError:  # nothing there (BlockingIOError), or the port gone: the age tells it
            return 0, [], None
        return self.feed(data)

    def feed(self, data: bytes) -> tuple[int, list, tuple | None]:
        """``(new samples, acks, newest sample)``: the data packets decoded (one with a field of the
        wrong size counted, not kept); each other packet's ack ``(descriptor set, command,
        error)``; the newest sample's :class:`~whleaper.devices.mip.ImuSample` fields in order
        (None if no new sample)."""
        new, acks, latest = 0, [], None
        for packet in self.parser.feed(data):
            if packet.descriptor_set in (mip.SENSOR_DATA, mip.FILTER_DATA):
                try:
                    latest = mip.imu_sample(packet)
                except mip.MipError:
                    self.field_errors += 1
                    continue
                new += 1
            elif (reply := mip.ack(packet)) is not None:
                acks.append((packet.descriptor_set, *reply))
        return new, acks, (tuple(getattr(latest, f.name) for f in dataclasses.fields(latest)) if new else None)

    @property
    def counters(self) -> tuple[int, ...]:
        """packets, garbage_bytes, checksum_errors, truncated, malformed, overflow_bytes, field_errors"""
        c = self.parser.counters
        return (c.packets, c.garbage_bytes, c.checksum_errors, c.truncated, c.malformed, c.overflow_bytes,
                self.field_errors)


def open_stream(compiled: bool | None):
    """The MIP stream parser: the compiled ``MipStream`` where the module is built (``compiled``
    None) or required (True), else :class:`PythonMipStream`."""
    if compiled is not False:
        from whleaper.control.native import compiled_class
        cls = compiled_class("MipStream")
        if cls is not None:
            return cls()
        if compiled:
            raise RuntimeError("the compiled MIP stream: the module is not built")
    return PythonMipStream()


class MipImu:
    def __init__(self, port: str, baudrate: int = 921600, compiled: bool | None = None):
        """``compiled``: the stream parsed by the compiled module (None: where it is built;
        False: in Python, :class:`whleaper.devices.mip.MipParser`; True: required)."""
        #: the parser: compiled (whleaper/control/native/mip_stream.hpp, the port read and parsed
        #: in one call) where the module is built, else :class:`PythonMipStream`
        self._stream = open_stream(compiled)
        try:
            self.serial = serial.Serial(port, baudrate, timeout=0)
        except (serial.SerialException, OSError) as exc:
            raise DeviceNotFoundError(f"IMU port {port}: {exc}") from None
        self.port = port
        self._fd = self.serial.fileno()
        os.set_blocking(self._fd, False)
        self.latest: mip.ImuSample | None = None
        self.latest_t: float | None = None  # monotonic time the newest sample arrived
        self.samples = 0
        self._acks: list[tuple[int, int, int]] = []

    @property
    def compiled(self) -> bool:
        """Whether the stream is parsed by the compiled module."""
        return not isinstance(self._stream, PythonMipStream)

    @property
    def counters(self) -> dict[str, int]:
        _packets, garbage, checksum, truncated, malformed, overflow, field_errors = self._stream.counters
        return {"samples": self.samples, "garbage_bytes": garbage, "checksum_errors": checksum, "truncated": truncated,
                "malformed": malformed + field_errors, "overflow_bytes": overflow}

    def close(self) -> None:
        self.serial.close()

    def poll(self) -> int:
        """Reads what has arrived; returns the number of new data samples."""
        new, acks, sample = self._stream.read(self._fd)
        if new:
            self.latest = mip.ImuSample(*sample)
            self.latest_t = time.monotonic()
            self.samples += new
        if acks:
            self._acks.extend(acks)
        return new

    def age_s(self) -> float:
        """Seconds since the newest sample (inf before the first)."""
        return float("inf") if self.latest_t is None else time.monotonic() - self.latest_t

    def command(self, frame: bytes, timeout_s: float = 0.5) -> None:
        """Sends a command frame and waits for its acknowledgement."""
        descriptor_set, command = frame[2], frame[5]
        self._acks.clear()
        self.serial.write(frame)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.poll()
            for s, c, err in self._acks:
                if s == descriptor_set and c == command:
                    if err:
                        raise ImuNotRespondingError(f"IMU refused command 0x{descriptor_set:02X}/0x{command:02X}: error {err}")
                    return
            time.sleep(0.001)
        raise ImuNotRespondingError(f"IMU on {self.port}: no answer to command 0x{descriptor_set:02X}/0x{command:02X} "
                                    f"within {timeout_s:.1f} s")

    def configure(self) -> None:
        """Idle, the data fields at the base rate, the sensor stream enabled, resume."""
        self.command(mip.set_idle())
        self.command(mip.message_format(mip.SENSOR_DATA, STREAM_FIELDS))
        self.command(mip.enable_stream(mip.SENSOR_DATA))
        self.command(mip.resume())
