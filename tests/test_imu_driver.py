"""The IMU driver against the emulator on a pseudo-terminal (real MIP bytes both ways): it
configures the device, receives the 1 kHz stream, survives garbage, dropped packets and 1 MB of
random bytes, notices a stall, and a missing port is a typed error: each with the stream parsed by
the compiled module and by the Python parser."""

import time

import numpy as np
import pytest

from services.emulators.imu import ImuEmulator
from services.hardware.imu import DeviceNotFoundError, MipImu


@pytest.fixture(params=["compiled", "python"])
def compiled(request):
    return request.param == "compiled"


def _poll_for(imu, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        imu.poll()
        time.sleep(0.0005)


def test_configures_and_receives_the_1khz_stream(compiled):
    with ImuEmulator(gyro_noise=0.0) as emu:
        emu.gyro, emu.accel = (0.1, -0.2, 0.3), (0.5, 0.0, 9.7)
        imu = MipImu(emu.path, compiled=compiled)
        assert imu.compiled == compiled
        try:
            imu.configure()
            assert emu.streaming and emu.commands == 4
            n0, sent0 = imu.samples, emu.sent
            _poll_for(imu, 1.0)
            imu.poll()
            received, sent = imu.samples - n0, emu.sent - sent0
            # Every packet the emulator streamed in that second reached the driver (a few may be
            # in flight), at a rate near 1 kHz: at least half of it on this shared machine, whose
            # scheduling slows the emulator's thread when it is loaded.
            assert received >= sent - 5 and sent >= 500, (received, sent)
            s = imu.latest
            assert s.gyro_rad_s == pytest.approx((0.1, -0.2, 0.3), abs=1e-6)
            assert s.accel_m_s2 == pytest.approx((0.5, 0.0, 9.7), abs=1e-5)
            assert imu.counters["checksum_errors"] == 0 and imu.age_s() < 0.05
        finally:
            imu.close()


def test_garbage_drops_and_random_bytes_are_counted_and_the_stream_goes_on(compiled):
    with ImuEmulator(garbage_probability=0.05, drop_probability=0.02, seed=4) as emu:
        imu = MipImu(emu.path, compiled=compiled)
        assert imu.compiled == compiled
        try:
            imu.configure()
            _poll_for(imu, 0.5)
            rng = np.random.default_rng(0)
            injected = 0
            for _ in range(1024):  # 1 MB of random bytes into the stream
                injected += emu.inject(rng.integers(0, 256, 1024, dtype=np.uint8).tobytes())
                imu.poll()
            assert injected == 1024 * 1024
            n0 = imu.samples
            _poll_for(imu, 0.5)
            assert imu.samples - n0 >= 400  # good packets still parse after the junk
            assert imu.counters["garbage_bytes"] > 0.9 * injected and emu.dropped > 0
        finally:
            imu.close()


def test_a_stall_shows_as_the_sample_age(compiled):
    with ImuEmulator() as emu:
        imu = MipImu(emu.path, compiled=compiled)
        assert imu.compiled == compiled
        try:
            imu.configure()
            _poll_for(imu, 0.2)
            assert imu.age_s() < 0.05
            emu.stall()
            _poll_for(imu, 0.1)
            assert imu.age_s() >= 0.08
            emu.stall(False)
            _poll_for(imu, 0.1)
            assert imu.age_s() < 0.05
        finally:
            imu.close()


def test_a_missing_port_is_a_typed_error():
    with pytest.raises(DeviceNotFoundError, match="no-such-port"):
        MipImu("/dev/no-such-port")
