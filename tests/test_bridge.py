"""The hardware bridge end to end: controller ↔ bridge ↔ emulated motors and IMU (processes speaking
MIP over a pseudo-terminal and MIT frames on a CAN wire; or the motors behind a fake EtherCAT master
holding the legs' process images), over zenoh: the 1 kHz loop, commands reaching the motors, the
state carrying the motors' values, the watchdog, faults (IMU stall, silent motor, over-temperature)
into damping, and bad input survived. Every test runs over both transports: the bridge chooses by
configuration and behaves the same."""

import math
import time

import numpy as np
import pytest
from conftest import wait_until

from whleaper.net.client import RpcError, StackClient
from whleaper.net.processes import Stack
from whleaper.wire.messages import STATE_IMU_VALID, decode_state

pytestmark = pytest.mark.process


@pytest.fixture(scope="module", params=["can", "ethercat"])
def rig(request):
    # The devices' timeouts at 200 ms (the robot's: IMU 20 ms, motors 10 ms): this shared machine,
    # loaded, can stall the emulated devices tens of milliseconds (over 50 ms would latch a
    # silent-motor fault on a leg) in tests that are not about stalls.
    args = ["--reply-timeout", "0.2", "--imu-timeout", "0.2", "--transport", request.param]
    with Stack(robot_side="emulated-hardware", bridge_args=args) as stack, StackClient(stack.robot_id, [stack.connect]) as client:
        st = bridge(client, "status")
        assert st["transport"] == request.param and st["imu"]["timeout_s"] == 0.2
        yield stack, client


def bridge(client, op, **fields):
    return client.call(client.keys.bridge, {"op": op, **fields})




def test_the_bridge_starts_damping_with_the_motors_out_of_motor_mode(rig):
    stack, client = rig
    st = bridge(client, "status")
    assert st["emulated"] and not st["enabled"] and st["damping"] and st["faults"] == {}
    # The IMU streams (its first 100 samples may still be on their way when the rig is ready).
    st = wait_until(lambda: (s := bridge(client, "status"))["imu"]["samples"] > 100 and s, 5.0)
    assert st and st["imu"]["checksum_errors"] == 0, st


def test_controller_commands_reach_the_motors_and_the_state_reflects_them(rig):
    stack, client = rig
    bridge(client, "enable")
    client.mode("stand")  # legs position-controlled to the pose (at most 1 rad/s): kp > 0
    target = math.radians(61.4)  # the nominal knee
    try:  # (a safety trip on the way, see _standing, is put back: the knee then goes on)
        st = wait_until(lambda: (s := _standing(client)) and s["motors"]["left_knee"]["position_rad"] > target - 0.1 and s, 20.0)
    except AssertionError:
        s, mode = bridge(client, "status"), client.mode()
        raise AssertionError(f"knee at {s['motors']['left_knee']['position_rad']:.3f} rad: controller {mode['mode']} "
                             f"({mode.get('reason', '')}), bridge damping {s['damping']}, faults {s['faults']}") from None
    assert st["enabled"] and st["faults"] == {}, st
    knee = st["motors"]["left_knee"]["position_rad"]
    assert knee == pytest.approx(target, abs=0.1)  # the emulated knee went where STAND sent it
    time.sleep(1.5)  # settled
    states = []
    sub = client.session.declare_subscriber(client.keys.state, lambda s: states.append(decode_state(s.payload.to_bytes())))
    time.sleep(1.0)  # (a window long enough that one stall of this shared machine does not decide the rate)
    sub.undeclare()
    st = bridge(client, "status")
    last = states[-1]
    assert last.flags & STATE_IMU_VALID
    raw_left, raw_right = st["motors"]["left_knee"]["position_rad"], st["motors"]["right_knee"]["position_rad"]
    # The state is the motors' values in joint space: the right leg's motors turn the other way.
    assert last.q_rad[3] == pytest.approx(raw_left, abs=0.01) and last.q_rad[8] == pytest.approx(-raw_right, abs=0.01)
    assert last.q_rad[3] == pytest.approx(target, abs=0.05) and last.q_rad[8] == pytest.approx(target, abs=0.05)
    assert last.imu_quat_wxyz == pytest.approx((1, 0, 0, 0)) and last.accel_m_s2[2] == pytest.approx(9.80665, abs=1e-3)
    # A state each tick of the bridge's clock, every one of them delivered: none missing between
    # the first and the last seen (zenoh's "drop" under a stall of this shared machine may cost one
    # in a hundred, as tests/test_recording.py tolerates).
    seqs = [s.seq for s in states]
    assert seqs == sorted(seqs) and len(states) >= 0.99 * (seqs[-1] - seqs[0] + 1), (len(states), seqs[0], seqs[-1])
    # Clocked, not free-running on the controller's answers: never faster than 1 kHz (up to 10 %
    # over in a window the loop spends catching up a lag under 0.1 s). How near 1 kHz it keeps is
    # bench/bridge.py's figure, not this test's: a shared 2-core machine, loaded, keeps well under
    # it; the floor only says the loop runs (the 100 Hz of telemetry is not it).
    rate = (states[-1].seq - states[0].seq) / (states[-1].t_s - states[0].t_s)
    assert len(states) > 100 and 150 < rate < 1100, rate


def test_bad_input_on_the_command_key_and_the_imu_port_does_not_stop_the_bridge(rig):
    stack, client = rig
    rng = np.random.default_rng(1)
    pub = client.session.declare_publisher(client.keys.command)
    wait_until(lambda: pub.matching_status.matching)  # the bridge's subscriber known: no put goes nowhere
    for k in range(10_000):
        pub.put(rng.integers(0, 256, int(rng.integers(0, 600)), dtype=np.uint8).tobytes())
        if k % 100 == 99:
            time.sleep(0.01)  # the bridge keeps the newest 256 unread payloads: pace the flood
    bridge(client, "emulate", imu_garbage_bytes=1_000_000)
    last = {}

    def counted():
        s = last["s"] = bridge(client, "status")
        return s if sum(s["errors"].values()) >= 9_000 and s["imu"]["garbage_bytes"] >= 900_000 else None
    try:
        st = wait_until(counted, 15.0)
    except AssertionError:
        raise AssertionError(f"not all counted: errors {last['s']['errors']}, imu {last['s']['imu']}") from None
    seq = st["seq"]
    wait_until(lambda: bridge(client, "status")["seq"] > seq + 100, 5.0)  # still ticking (0.1 s at 1 kHz)
    assert "bridge" not in stack.dead()


def test_the_bridge_rpc_refuses_unknown_ops_and_fields_and_applies_nothing(rig):
    """``{"op": "enable", "joints": [...]}`` must not enable every motor: a field an op does not
    take is refused (typed, counted), as is an unknown op, and the motors stay as they were."""
    stack, client = rig
    before = bridge(client, "status")
    for op, fields in (("enable", {"joints": ["left_knee"]}), ("stats", {"reset": True}),
                       ("emulate", {"imu_stal": True}), ("disable", {"now": True})):
        with pytest.raises(RpcError, match=rf"{op}: unknown fields") as info:
            bridge(client, op, **fields)
        assert info.value.type == "InvalidInputError"
    with pytest.raises(RpcError, match="op 'arm': expected enable"):
        bridge(client, "arm")
    after = bridge(client, "status")
    assert after["enabled"] == before["enabled"] and after["faults"] == before["faults"]
    assert after["errors"]["InvalidInputError"] == before["errors"].get("InvalidInputError", 0) + 5


def _standing(client) -> dict | None:
    """One step back to the motors in motor mode, undamped, under a standing controller: the
    bridge's status once there, else None after putting back what is not. A test before, or this
    shared machine loaded, may have left a safety trip, each counted and reported as on the robot:
    a stall over the emulated motors' reply timeout is a silent-motor fault (latched until
    cleared), one over the EtherCAT slaves' watchdog a link fault, a state gap over 50 ms ends
    STAND in the controller (its estimate invalid: DAMP), and ``enable`` is refused (typed) when
    the motors' replies are not all back within its 0.2 s."""
    s = bridge(client, "status")
    if s["faults"] == {} and not s["damping"] and s["enabled"]:
        return s
    if client.mode()["mode"] != "STAND":
        client.mode("stand")
    if not s["enabled"] or s["faults"]:
        try:
            bridge(client, "enable")  # a motor clears its own latched fault in motor mode
        except RpcError as exc:  # the motors' replies to it not all back within 0.2 s: again at the next poll
            if exc.type != "MotorTimeoutError":
                raise
        bridge(client, "clear_faults")  # (the emulator takes its fault commands a moment after they are sent)
    return None


def _cleared(client, timeout_s: float = 15.0) -> dict:
    """:func:`_standing`, waited for; an error saying what is left when it does not come."""
    try:
        return wait_until(lambda: _standing(client), timeout_s)
    except AssertionError:
        s = bridge(client, "status")
        raise AssertionError(f"not cleared in {timeout_s} s: controller {client.mode()['mode']}, faults {s['faults']}, "
                             f"damping {s['damping']}, enabled {s['enabled']}, estop {s['estop']}, "
                             f"watchdog trips {s['watchdog_trips']}") from None


def test_faults_put_the_bridge_in_damping_until_cleared(rig):
    stack, client = rig
    _cleared(client)
    for inject, key, undo in ((dict(imu_stall=True), "imu", dict(imu_stall=False)),
                              (dict(motor_silent={"left_knee": True}), "silent:left_knee", dict(motor_silent={"left_knee": False})),
                              (dict(motor_temperature_c={"right_hip_pitch": 95.0}), "hot:right_hip_pitch",
                               dict(motor_temperature_c={"right_hip_pitch": 40.0}))):
        bridge(client, "emulate", **inject)
        st = wait_until(lambda key=key: key in (s := bridge(client, "status"))["faults"] and s)
        assert st["damping"], st
        bridge(client, "emulate", **undo)
        time.sleep(0.1)
        _cleared(client)


def test_killing_the_controller_damps_every_motor_within_20_ticks(rig):
    stack, client = rig
    _cleared(client)
    stack.children["controller"].kill()
    st = wait_until(lambda: (s := bridge(client, "status"))["damping"] and s)
    assert st["watchdog_trips"] >= 1 and st["ticks_without_command"] >= 20
    stack.start_controller()  # for any test after this one


def test_every_motor_frame_the_bridge_sends_reaches_the_emulated_motors(rig):
    """Counted from the start, at one moment (the frames in flight landed): the emulated motors
    received exactly the frames the bridge sent, a frame to each motor every tick."""
    stack, client = rig
    first = bridge(client, "emulate", stats=True)
    time.sleep(1.0)
    then = bridge(client, "emulate", stats=True)
    sent = then["can_frames_sent"]
    # A frame to each of the 10 motors every tick (the requests are served between ticks, so the
    # counts are whole ticks), over the hundreds of ticks of a second at any load of this machine.
    ticks = then["seq"] - first["seq"]
    assert ticks > 100 and sent - first["can_frames_sent"] >= 10 * ticks, (ticks, sent - first["can_frames_sent"])
    assert first["emulator_frames"] == first["can_frames_sent"] and then["emulator_frames"] == sent  # none lost


def test_each_bus_reports_its_budget_and_bus_faults_are_counted_reported_and_a_bus_off_damps(rig):
    """Every wire's budget is on ``rpc/bridge`` (CAN: each leg's FD bus, 5 motors, 57 % at 1 kHz;
    EtherCAT: each microcontroller's two CAN nodes, 3 and 2 motors, 81 % and 54 %). On the CAN
    wires: another device's frames filling ``can1`` (20 more a cycle: 1.7 ms of wire a 1 ms cycle) make
    its motors answer later than a period, counted per bus and told in a ``bus_late`` event, before
    any motor is silent; an error-frame burst on ``can0`` is counted (``bus_errors`` event); a
    bus-off of ``can1`` latches ``busoff:can1`` and damps until the bus restarts and the faults are
    cleared. (Over EtherCAT, a microcontroller's bus-off is tests/test_ethercat.py's.)"""
    stack, client = rig
    st = _cleared(client)
    if st["transport"] == "ethercat":
        nodes = st["buses"]
        assert sorted((b["motors"], round(b["load"], 2)) for b in nodes.values()) == [(2, 0.54), (2, 0.54), (3, 0.81), (3, 0.81)]
        assert all(b["late_replies"] == 0 for b in nodes.values()) or st["watchdog_trips"] > 0, nodes
        return
    assert {n: (b["motors"], round(b["load"], 2)) for n, b in st["buses"].items()} == {"can0": (5, 0.57), "can1": (5, 0.57)}
    with StackClient(stack.robot_id, [stack.connect], events=True) as watcher:
        time.sleep(0.3)  # the events subscription reaches the router
        before = bridge(client, "status")["buses"]
        bridge(client, "emulate", bus_foreign_frames={"can1": 20})
        late = wait_until(lambda: (s := bridge(client, "status"))["buses"]["can1"]["late_replies"]
                          - before["can1"]["late_replies"] > 100 and s, 10.0)
        bridge(client, "emulate", bus_foreign_frames={"can1": 0})
        assert late["late_replies"] >= late["buses"]["can1"]["late_replies"] > 100
        assert not any(k.startswith("silent:") for k in late["faults"]), late["faults"]  # late, not silent
        wait_until(lambda: any(e["kind"] == "bus_late" and "can1" in e["buses"] for e in watcher.events), 5.0)
        bridge(client, "emulate", bus_errors={"can0": 25})
        errors = wait_until(lambda: (s := bridge(client, "status"))["buses"]["can0"]["error_frames"]
                            - before["can0"]["error_frames"] >= 25 and s, 5.0)
        assert errors["buses"]["can1"]["error_frames"] == before["can1"]["error_frames"]
        wait_until(lambda: any(e["kind"] == "bus_errors" and e["buses"] == ["can0"] for e in watcher.events), 5.0)
    bridge(client, "emulate", bus_off={"can1": True})
    off = wait_until(lambda: "busoff:can1" in (s := bridge(client, "status"))["faults"] and s, 5.0)
    assert off["damping"] and off["buses"]["can1"]["bus_off"] and not off["buses"]["can0"]["bus_off"]
    bridge(client, "clear_faults")
    assert "busoff:can1" in bridge(client, "status")["faults"]  # still off: latched again at once
    bridge(client, "emulate", bus_off={"can1": False})
    wait_until(lambda: not bridge(client, "status")["buses"]["can1"]["bus_off"], 5.0)
    _cleared(client)


def test_a_layout_its_buses_cannot_carry_is_refused_at_start_naming_the_bus(tmp_path):
    """All 10 motors on one classic 1 Mbit/s bus at 1 kHz: the bridge exits 2 before opening a
    device, saying which bus, its load (270 %) and the highest rate it carries (315 Hz)."""
    import subprocess
    import sys

    from whleaper.devices.hardware_config import HARDWARE_FILE
    text = HARDWARE_FILE.read_text()
    start, end = text.index("[[can.buses]]"), text.index("\n[ethercat]")
    (tmp_path / "hardware.toml").write_text(text[:start] + 'channel = "can0"\n' + text[end:])
    (tmp_path / "motors.toml").write_text((HARDWARE_FILE.parent / "motors.toml").read_text())
    out = subprocess.run([sys.executable, "-m", "services.bridge", "--emulate", "--config-file", str(tmp_path / "hardware.toml"),
                          "--robot-id", "test-budget", "--connect", "tcp/127.0.0.1:1"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2, out.stderr
    assert "CAN bus can0 (10 motors, classic CAN 1 Mbit/s) would be 270 % loaded at 1000 Hz" in out.stderr
    assert "at most 315 Hz" in out.stderr and "emulated devices" not in out.stderr
