"""The bridge's state message and fault bits built by the compiled module (BridgeState,
whleaper/control/native/bridge_state.hpp) against the bridge's Python path, which stays the
reference: the same bytes over random replies (unknown temperatures, both motor directions, an
IMU valid, stale or without a gyro, damping and estop flags, fault bits), the same fault bits and
the same latched faults for a motor hot, one reporting a flag and one not replying, and nothing to
latch on a clean tick. It must build here (no skip)."""

import dataclasses
import time
import types
import uuid

import numpy as np
import pytest

from services import bridge as bridge_mod
from services.hardware.motors import CanMotorBus
from whleaper.control import native
from whleaper.devices import mip
from whleaper.devices.hardware_config import load_hardware_config
from whleaper.wire.messages import FAULT_HOT, FAULT_SILENT, decode_state


@pytest.fixture(scope="module")
def hardware(robot):
    native.load(raise_errors=True)  # a failed build fails here with the compiler's message
    return load_hardware_config(robot.joint_names)


@pytest.fixture
def bus(hardware):
    bus = CanMotorBus(hardware.motors(), f"state-{uuid.uuid4().hex[:8]}", interface="loopback", reply_timeout_s=0.01)
    yield bus
    bus.close()


class _Imu:
    def __init__(self, sample, age):
        self.latest, self._age = sample, age

    def age_s(self):
        return self._age


def _bridge(hardware, bus, imu, compiled: bool):
    """A bridge with only what _state and _check_faults read (no session, no devices)."""
    b = bridge_mod.Bridge.__new__(bridge_mod.Bridge)
    n = len(hardware.joint_names)
    b.hw, b.bus, b.imu, b.joints = hardware, bus, imu, hardware.joint_names
    b.intake, b.estop, b.faults, b.seq, b._t0 = types.SimpleNamespace(damping=False), False, {}, 0, 0.0
    b.events = []
    b.name = "bridge"
    b.event = lambda kind, message, **fields: b.events.append((kind, fields.get("fault")))
    b._floats = np.zeros(10 + 4 * n)
    b._joint_views = tuple(b._floats[10 + k * n:10 + (k + 1) * n] for k in range(4))
    b._zero_bits = np.zeros(n, np.int64)
    b._compiled_state = bridge_mod.compiled_state(hardware) if compiled else None
    assert (b._compiled_state is not None) == compiled
    return b


def _random_replies(bus, rng):
    n = len(bus.joints)
    bus.position[:] = rng.uniform(-3, 3, n)
    bus.velocity[:] = rng.uniform(-30, 30, n)
    bus.torque[:] = rng.uniform(-40, 40, n)
    bus.temperature[:] = np.where(rng.random(n) < 0.3, np.nan, rng.uniform(20, 60, n))


def test_the_compiled_state_message_is_the_python_paths_bytes(hardware, bus, monkeypatch):
    """200 random ticks: the compiled message equals the Python path's byte for byte, and decodes
    to the replies in the joints' frame (direction and zero offset applied, no NaN)."""
    monkeypatch.setattr(bridge_mod.time, "monotonic", lambda: 12.5)
    rng = np.random.default_rng(7)
    n = len(hardware.joint_names)  # both motor directions and calibrated zeros, as a robot has them
    hardware = dataclasses.replace(hardware, direction=np.where(np.arange(n) % 2, -1.0, 1.0),
                                   zero_offset_rad=rng.uniform(-0.5, 0.5, n))
    for k in range(200):
        _random_replies(bus, rng)
        sample = mip.ImuSample(accel_m_s2=tuple(rng.normal(size=3)), gyro_rad_s=None if k % 5 == 0 else tuple(rng.normal(size=3)),
                               quat_wxyz=tuple(rng.normal(size=4)) if k % 7 else None)
        imu = _Imu(sample if k % 11 else None, 0.001 if k % 13 else 1.0)  # none yet; stale
        py_b, c_b = _bridge(hardware, bus, imu, False), _bridge(hardware, bus, imu, True)
        for b in (py_b, c_b):
            b.seq, b.estop, b.intake.damping = 1000 + k, bool(k % 3 == 0), bool(k % 4 == 0)
        bits = rng.integers(0, 256, len(bus.joints)) if k % 2 else None
        if bits is not None:
            c_b._compiled_state.set_bits(bits)
        want, got = py_b._state(bits), c_b._state(bits)
        assert got == want, f"tick {k}"
    state = decode_state(got)
    assert state.q_rad == pytest.approx(hardware.direction * (bus.position - hardware.zero_offset_rad), abs=0)
    assert not np.isnan(state.temperature_c).any()


def test_the_compiled_fault_bits_latch_what_the_python_path_latches(hardware, bus):
    """A clean tick: nothing latched, the compiled check hands back no bits (the state's are 0).
    Then a motor hot, one reporting over-current and one not replying for 50 ms: the same bits
    (FAULT_HOT, the motor's flag, FAULT_SILENT) and the same faults latched on both paths."""
    imu = _Imu(mip.ImuSample(quat_wxyz=(1.0, 0.0, 0.0, 0.0)), 0.001)
    py_b, c_b = _bridge(hardware, bus, imu, False), _bridge(hardware, bus, imu, True)
    bus.temperature[:] = 40.0
    assert c_b._check_faults() is None and not c_b.faults
    assert not py_b._check_faults().any() and not py_b.faults
    assert list(decode_state(c_b._state(None)).joint_faults) == [0] * len(bus.joints)
    bus.temperature[2] = hardware.over_temperature_c + 1.0
    bus.faults[5] = 0x02
    bus._unanswered_since[7] = time.monotonic() - 0.05
    want, got = py_b._check_faults(), c_b._check_faults()
    assert got.tolist() == want.tolist()
    assert want[2] & FAULT_HOT and want[5] == 0x02 and want[7] & FAULT_SILENT
    assert sorted(c_b.faults) == sorted(py_b.faults) == sorted(
        [f"hot:{bus.joints[2]}", f"flags:{bus.joints[5]}", f"silent:{bus.joints[7]}"])
    assert list(decode_state(c_b._state(got)).joint_faults) == want.tolist()
    # the flags gone: the compiled check is clean again, the latched faults stay (cleared by RPC)
    bus.temperature[2], bus.faults[5], bus._unanswered_since[7] = 40.0, 0, np.inf
    assert c_b._check_faults() is None and len(c_b.faults) == 3
