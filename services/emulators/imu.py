"""A MicroStrain IMU emulator on a pseudo-terminal: answers MIP commands and streams real MIP data
packets at 1000 Hz, with faults to inject (noise, garbage bytes, dropped packets, a stall).

    python -m services.emulators.imu [--rate 1000] [--gyro-noise 0.002] [--garbage 0.01]

prints ``READY imu-emulator <pty path>``; the bridge opens that path as it would the device.
Faults are injected through its standard input, one command a line: ``stall``, ``resume``,
``garbage N`` (N random bytes into the stream). In tests, :class:`ImuEmulator` runs as a thread.
"""

from __future__ import annotations

import argparse
import os
import select
import sys
import threading
import time
import tty

import numpy as np

from services.emulators import EmulatorThread, run_as_process
from whleaper.devices import mip


class ImuEmulator(EmulatorThread):
    """One emulated device: a pty whose other end is :attr:`path`."""

    def __init__(self, rate_hz: float = 1000.0, gyro_noise: float = 0.0, accel_noise: float = 0.0,
                 garbage_probability: float = 0.0, drop_probability: float = 0.0, seed: int = 0):
        self.rate_hz = rate_hz
        self.gyro_noise, self.accel_noise = gyro_noise, accel_noise
        self.garbage_probability, self.drop_probability = garbage_probability, drop_probability
        self.rng = np.random.default_rng(seed)
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave = slave  # kept open so the pty lives while no client has it open
        os.set_blocking(self.master, False)
        self.streaming = False
        self.stalled = False
        self.sent = self.dropped = self.garbage_bytes = self.commands = 0
        #: what the emulated body does: quaternion w x y z, gyro [rad/s], specific force [m/s²]
        self.quat = (1.0, 0.0, 0.0, 0.0)
        self.gyro = (0.0, 0.0, 0.0)
        self.accel = (0.0, 0.0, 9.80665)
        self._parser = mip.MipParser()
        self._stop = threading.Event()

    # --- faults -------------------------------------------------------------------------------

    def stall(self, stalled: bool = True) -> None:
        """Stops (or resumes) the data stream, as a device that hangs."""
        self.stalled = stalled

    def inject(self, data: bytes, timeout_s: float = 1.0) -> int:
        """Writes raw bytes into the stream (garbage of the caller's choice), waiting up to
        ``timeout_s`` for room in the line; returns the bytes written."""
        view, written = memoryview(data), 0
        deadline = time.monotonic() + timeout_s
        while written < len(data) and time.monotonic() < deadline:
            try:
                written += os.write(self.master, view[written:])
            except BlockingIOError:
                time.sleep(0.0005)
        return written

    # --- running ------------------------------------------------------------------------------

    def _release(self) -> None:
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def _write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except (BlockingIOError, OSError):
            self.dropped += 1  # nobody reads: the bytes are lost, as on a serial line

    def _serve_commands(self) -> None:
        try:
            data = os.read(self.master, 4096)
        except (BlockingIOError, OSError):
            return
        for packet in self._parser.feed(data):
            self.commands += 1
            for descriptor, _ in packet.fields:
                if packet.descriptor_set == mip.BASE_COMMAND and descriptor == mip.CMD_IDLE:
                    self.streaming = False
                elif packet.descriptor_set == mip.BASE_COMMAND and descriptor == mip.CMD_RESUME:
                    self.streaming = True
                elif packet.descriptor_set == mip.DEVICE_3DM and descriptor == mip.CMD_STREAM:
                    pass  # enabling a stream: streaming starts on resume
                self._write(mip.ack_packet(packet.descriptor_set, descriptor))

    def _packet(self, k: int) -> bytes:
        g, a = self.gyro, self.accel
        if self.gyro_noise:
            g = (np.asarray(g) + self.gyro_noise * self.rng.standard_normal(3)).tolist()
        if self.accel_noise:
            a = (np.asarray(a) + self.accel_noise * self.rng.standard_normal(3)).tolist()
        return mip.sensor_packet(a, g, self.quat, k)

    def run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.perf_counter()
        k = 0
        while not self._stop.is_set():
            now = time.perf_counter()
            if now < next_t:
                # Asleep until the next sample is due, woken early by a command from the client
                # (the pty's other end stays open in this process: no hang-up to spin on).
                if select.select([self.master], [], [], next_t - now)[0]:
                    self._serve_commands()
                continue
            next_t += period
            if now - next_t > 0.1:
                next_t = now  # fell far behind: do not burst
            k += 1
            if not self.streaming or self.stalled:
                continue
            if self.drop_probability and self.rng.random() < self.drop_probability:
                self.dropped += 1
                continue
            out = self._packet(k)
            if self.garbage_probability and self.rng.random() < self.garbage_probability:
                junk = self.rng.integers(0, 256, int(self.rng.integers(1, 16)), dtype=np.uint8).tobytes()
                self.garbage_bytes += len(junk)
                out = junk + out
            self._write(out)
            self.sent += 1


def _command(emulator: ImuEmulator, rng, words: list[str]) -> None:
    """A fault from standard input: ``stall``, ``resume``, ``garbage N``."""
    if words == ["stall"]:
        emulator.stall(True)
    elif words == ["resume"]:
        emulator.stall(False)
    elif words[0] == "garbage":
        left = int(words[1])
        while left > 0:
            n = min(left, 4096)
            emulator.inject(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
            left -= n
    else:
        raise ValueError(words)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.emulators.imu", description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--gyro-noise", type=float, default=0.0)
    parser.add_argument("--accel-noise", type=float, default=0.0)
    parser.add_argument("--garbage", type=float, default=0.0, help="probability of garbage before a packet")
    parser.add_argument("--drop", type=float, default=0.0, help="probability of dropping a packet")
    args = parser.parse_args(argv)
    emulator = ImuEmulator(args.rate, args.gyro_noise, args.accel_noise, args.garbage, args.drop)
    rng = np.random.default_rng(0)
    return run_as_process("imu-emulator", emulator.path, emulator.run, emulator.close,
                          lambda words: _command(emulator, rng, words))


if __name__ == "__main__":
    sys.exit(main())
