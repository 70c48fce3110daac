"""The motor bus against emulated motors on an in-process bus, on python-can's virtual bus and on
the UDP wire the bridge's emulator process uses (real MIT frames both ways):
motor mode, 1 kHz commands that all reach their motors, replies that carry the emulators' values,
a silent motor and an over-temperature fault noticed, a missing interface a typed error."""

import socket
import time
import uuid

import can
import pytest
from conftest import wait_until

from services.emulators.motors import MotorEmulator
from services.hardware import DeviceNotFoundError
from services.hardware.canbus import UdpCanBus
from services.hardware.motors import CanMotorBus, MotorTimeoutError
from whleaper.devices import mit_can

MODELS = mit_can.load_motor_models()
JOINTS = {"left_hip_pitch": (3, MODELS["hip_18nm"]), "left_knee": (4, MODELS["knee_50nm"]),
          "left_wheel": (5, MODELS["wheel_18nm"])}


def _udp_pair() -> tuple[UdpCanBus, UdpCanBus]:
    a = UdpCanBus("test-a", 0, 0)
    b = UdpCanBus("test-b", 0, a.port)
    a._peer = ("127.0.0.1", b.port)
    return a, b


@pytest.fixture(params=["loopback", "virtual", "udp"])
def rig(request):
    """The same driver on the in-process loopback bus, on python-can's virtual bus, and on the UDP
    wire (the emulator answering each burst of frames in one datagram)."""
    channel = f"test-{uuid.uuid4().hex[:8]}"
    models = {i: m for i, m in JOINTS.values()}
    if request.param == "udp":
        driver_end, motor_end = _udp_pair()
        emu = MotorEmulator(channel, models, bus=motor_end).start()
        bus = CanMotorBus(JOINTS, channel, bus=driver_end)
    else:
        emu = MotorEmulator(channel, models, interface=request.param).start()
        bus = CanMotorBus(JOINTS, channel, interface=request.param)
    yield emu, bus
    bus.close()
    emu.close()


def test_the_udp_wire_hands_out_a_bursts_frames_in_order_and_drops_what_is_not_frames():
    """A burst of 100 frames (sent as datagrams of at most 64) arrives as 100 frames in the order
    sent, ids and data intact; a datagram that is not whole frames is dropped, the frames after it
    still arrive."""
    a, b = _udp_pair()
    try:
        sent = [can.Message(arbitration_id=k, data=bytes([k % 256] * (k % 9)), is_extended_id=False) for k in range(100)]
        a.send_burst(sent)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as junk:
            junk.sendto(b"\x01" * 20, ("127.0.0.1", b.port))  # 20 bytes: not a 16-byte frame
        a.send(sent[7])
        got = []
        deadline = time.monotonic() + 2.0
        while len(got) < 101 and time.monotonic() < deadline:
            msg = b.recv(0.05)
            if msg is not None:
                got.append(msg)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == \
            [(m.arbitration_id, bytes(m.data)) for m in sent + [sent[7]]]
        assert b.recv(0.05) is None
    finally:
        a.shutdown()
        b.shutdown()


def _run(bus, commands, seconds, rate_hz=1000.0):
    period, n = 1.0 / rate_hz, int(seconds * rate_hz)
    t = time.perf_counter()
    for _ in range(n):
        bus.send(commands)
        bus.poll()
        t += period
        while time.perf_counter() < t:
            pass
    time.sleep(0.02)
    bus.poll()
    return n


def test_commands_at_1khz_all_reach_the_motors_and_the_replies_carry_their_state(rig):
    emu, bus = rig
    bus.enable()
    assert all(m.enabled for m in emu.motors.values())
    n = _run(bus, {"left_hip_pitch": (0.5, 0.0, 40.0, 1.0, 0.0), "left_knee": (1.0, 0.0, 60.0, 1.5, 0.0),
                   "left_wheel": (0.0, 10.0, 0.0, 0.5, 0.0)}, 0.5)
    # The emulator runs in a thread of this process: on a loaded machine its last frames may land
    # after _run's 20 ms; wait (bounded) for them and their replies rather than for a fixed time.
    def landed():
        bus.poll()
        return all(emu.motors[can_id].commands >= n and bus.status[joint].replies >= n
                   for joint, (can_id, _) in JOINTS.items())
    wait_until(landed, 5.0)
    for joint, (can_id, model) in JOINTS.items():
        motor, status = emu.motors[can_id], bus.status[joint]
        assert motor.commands == n, joint  # every command frame arrived
        assert status.replies >= n  # and was answered (plus the enter-motor-mode reply)
        assert status.position_rad == pytest.approx(motor.q, abs=2 * model.step("position") + 0.05 * abs(motor.dq) * 1e-3 + 1e-3)
    assert emu.motors[3].q == pytest.approx(0.5, abs=0.05) and emu.motors[4].q == pytest.approx(1.0, abs=0.05)
    assert bus.status["left_wheel"].velocity_rad_s == pytest.approx(10.0, rel=0.1)  # damping drives it to dq_des
    assert bus.silent() == [] and bus.send_errors == 0


def test_a_motor_that_stops_replying_and_one_over_temperature_are_noticed(rig):
    emu, bus = rig
    bus.enable()
    emu.motors[4].replying = False
    emu.motors[3].temperature_c = 95.0
    _run(bus, {j: (0.0, 0.0, 10.0, 1.0, 0.0) for j in JOINTS}, 0.1)
    time.sleep(0.03)
    assert bus.silent() == ["left_knee"]
    assert mit_can.fault_names(bus.status["left_hip_pitch"].faults) == ["over-temperature"]
    assert bus.status["left_hip_pitch"].torque_nm == pytest.approx(0.0, abs=MODELS["hip_18nm"].step("torque"))


def test_enable_names_the_motors_that_do_not_answer(rig):
    emu, bus = rig
    emu.motors[5].replying = False
    with pytest.raises(MotorTimeoutError, match="left_wheel"):
        bus.enable(timeout_s=0.05)


def test_a_missing_can_interface_is_a_typed_error():
    with pytest.raises(DeviceNotFoundError):
        CanMotorBus(JOINTS, channel="no-such-can", interface="socketcan")
