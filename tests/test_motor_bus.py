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
from whleaper.devices.can_timing import CanBus, cycle_time_s

MODELS = mit_can.load_motor_models()
JOINTS = {"left_hip_pitch": (3, MODELS["hip_18nm"]), "left_knee": (4, MODELS["knee_50nm"]),
          "left_wheel": (5, MODELS["wheel_18nm"])}


def _udp_pair() -> tuple[UdpCanBus, UdpCanBus]:
    a = UdpCanBus("test-a", 0, 0)
    b = UdpCanBus("test-b", 0, a.port)
    a._peer = ("127.0.0.1", b.port)
    return a, b


@pytest.fixture(params=["loopback", "virtual", "udp", "udp-python"])
def rig(request):
    """The same driver on the in-process loopback bus, on python-can's virtual bus, and on the UDP
    wire (the emulator answering each burst of frames in one datagram), there with the frames
    coded by the compiled codec (records straight to the wire) and by the Python one."""
    channel = f"test-{uuid.uuid4().hex[:8]}"
    models = {i: m for i, m in JOINTS.values()}
    if request.param.startswith("udp"):
        driver_end, motor_end = _udp_pair()
        emu = MotorEmulator(channel, models, bus=motor_end).start()
        compiled = request.param == "udp"
        bus = CanMotorBus(JOINTS, channel, bus=driver_end, compiled=compiled)
        assert bus.compiled == compiled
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
        # Sleep, not spin: the emulator is a thread of this process, and a spinning thread that
        # keeps releasing the interpreter lock for its system calls starves it.
        time.sleep(max(0.0, t - time.perf_counter()))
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


# --- the wire's physics (the UDP wires of the bridge's --emulate) ----------------------------

def _wired(timing, channel="w"):
    """The driver and the emulated motors on a UDP wire that holds frames for their time on ``timing``."""
    from services.emulators.motors import Wire
    driver_end, motor_end = _udp_pair()
    wire = Wire(motor_end, channel, timing)
    emu = MotorEmulator(channel, {i: m for i, m in JOINTS.values()}, wires=[wire]).start()
    bus = CanMotorBus(JOINTS, channel, bus=driver_end)
    return emu, wire, bus


def _round_trip_s(bus) -> float:
    """Seconds from a command to every motor until all three replies are in."""
    before = bus.replies.copy()
    t0 = time.perf_counter()
    bus.send_all([0.0] * 3, [0.0] * 3, [0.0] * 3, [1.0] * 3, [0.0] * 3)
    while (bus.replies <= before).any():
        assert time.perf_counter() - t0 < 2.0, "no replies"
        bus.poll()
    return time.perf_counter() - t0


@pytest.mark.parametrize("timing", [CanBus(1_000_000), CanBus(1_000_000, 5_000_000)], ids=["classic", "fd-5m"])
def test_the_emulated_wire_holds_the_replies_until_every_frame_has_crossed_it(timing):
    """Three commands and three replies, 8 bytes each, on one wire: at worst-case stuffing 6 × 135
    bits at 1 Mbit/s (0.81 ms) classic, 6 × 57 µs (0.34 ms) CAN FD at 1/5 Mbit/s; the replies are
    handed over no sooner."""
    emu, wire, bus = _wired(timing)
    try:
        bus.enable()
        wire_s = cycle_time_s([8] * 6, timing)
        assert wire_s == pytest.approx(0.81e-3 if not timing.fd else 0.341e-3, rel=0.01)
        trips = sorted(_round_trip_s(bus) for _ in range(20))
        assert trips[0] >= wire_s - 20e-6, (trips[0], wire_s)
        assert wire.held >= 20
    finally:
        bus.close()
        emu.close()


def test_a_wire_over_its_load_makes_the_replies_late_and_each_is_counted():
    """Another device's 20 frames a cycle on the classic wire (2.7 ms more, 3.5 ms in all) for 25
    commands at 1 kHz: the replies fall behind, one every 3.5 ms for a command every 1 ms (every
    1.5 ms on a slow host), so over half the commands go out with no reply since the one before:
    each counted late per motor, and none silent (the backlog, under 90 ms, stays within this test's
    0.2 s reply timeout and sender's queue). With the wire's own traffic alone (0.81 ms) at 500 Hz,
    once the backlog has drained: hardly any."""
    emu, wire, bus = _wired(CanBus(1_000_000))
    bus.reply_timeout_s = 0.2
    wire.MAX_BACKLOG_S = 0.2
    try:
        bus.enable()
        wire.foreign_frames = 20
        _run(bus, {j: (0.0, 0.0, 0.0, 1.0, 0.0) for j in JOINTS}, 0.025)
        loaded = bus.late_replies.copy()
        assert (loaded >= 6).all(), loaded  # of 25 commands each: about 18 at 1 kHz
        assert bus.silent() == [] and wire.dropped_frames == 0  # late replies still come
        wire.foreign_frames = 0
        wait_until(lambda: wire.idle, 1.0)
        time.sleep(0.01)
        bus.poll()
        before = bus.late_replies.copy()
        _run(bus, {j: (0.0, 0.0, 0.0, 1.0, 0.0) for j in JOINTS}, 0.2, rate_hz=500.0)
        assert ((bus.late_replies - before) <= 10).all(), bus.late_replies - before  # of 100 each (a stalled host)
    finally:
        bus.close()
        emu.close()


def test_error_frames_are_counted_and_a_bus_off_is_a_link_fault_until_the_bus_restarts():
    """An error-frame burst of 7 on the wire: 7 counted, no fault. A bus-off: an error frame with
    the bus-off class, the wire carries nothing (the motors fall silent), ``link_faults`` names the
    channel; restarted, the fault goes and the replies come back."""
    from services.emulators.motors import _command
    emu, wire, bus = _wired(CanBus(1_000_000, 5_000_000), channel="can7")
    bus.reply_timeout_s = 0.05
    try:
        bus.enable()
        assert _command(emu, ["errors", "can7", "7"]) is None
        wait_until(lambda: (bus.poll(), bus.error_frames["can7"])[1] >= 7, 2.0)
        assert bus.error_frames["can7"] == 7 and bus.link_faults() == {}
        _command(emu, ["busoff", "can7", "1"])
        wait_until(lambda: (bus.poll(), bus.link_faults())[1], 2.0)
        assert list(bus.link_faults()) == ["busoff:can7"] and bus.channel_counters()["can7"]["bus_off"]
        replies = bus.replies.copy()
        _run(bus, {j: (0.0, 0.0, 0.0, 1.0, 0.0) for j in JOINTS}, 0.1)
        assert (bus.replies == replies).all() and sorted(bus.silent()) == sorted(JOINTS)
        _command(emu, ["busoff", "can7", "0"])
        wait_until(lambda: (bus.poll(), not bus.link_faults())[1], 2.0)
        _run(bus, {j: (0.0, 0.0, 0.0, 1.0, 0.0) for j in JOINTS}, 0.05)
        assert (bus.replies > replies).all() and bus.silent() == []
        assert bus.error_frames["can7"] == 9  # the burst, the bus-off, the restart
    finally:
        bus.close()
        emu.close()


def test_the_fd_wire_carries_fd_records_and_the_mit_frames_in_them():
    """On a CAN FD wire each frame is a 72-byte ``canfd_frame`` with the bit-rate-switch flag,
    the 8 MIT bytes its data; python-can sees an FD message."""
    a = UdpCanBus("fd-a", 0, 0, fd=True)
    b = UdpCanBus("fd-b", 0, a.port, fd=True)
    a._peer = ("127.0.0.1", b.port)
    try:
        a.send_frames([(3, b"\x01\x02\x03\x04\x05\x06\x07\x08")])
        msg = b.recv(1.0)
        assert msg.is_fd and msg.bitrate_switch and msg.arbitration_id == 3 and bytes(msg.data) == bytes(range(1, 9))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.bind(("127.0.0.1", 0))
            a._peer = raw.getsockname()
            a.send_frames([(0x1FF, b"\xaa" * 8)])
            record = raw.recv(256)
        assert len(record) == 72 and record[:8] == bytes.fromhex("ff010000" "08010000") and record[8:16] == b"\xaa" * 8
    finally:
        a.shutdown()
        b.shutdown()
