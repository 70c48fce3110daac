"""The EtherCAT transport (pysoem's master interface) against a fake master holding the legs'
process images, each microcontroller's firmware modelled behind it with emulated motors: the
process-data layout byte for byte, the AL state machine on the way up (and its refusals, named),
1 kHz commands that all reach their motors with the replies carrying the motors' values, a slave
lost and recovered, the firmware's watchdog, a CAN bus-off, and a clean shutdown to INIT; the
process images built and read by the compiled module and in Python, byte for byte the same."""

import struct
import time

import numpy as np
import pytest
from conftest import wait_until

from services.emulators.ethercat import AL_SM_WATCHDOG, FIRMWARE_DAMPING, FakeMaster, FakeSlave, fake_ring
from services.hardware import DeviceNotFoundError
from services.hardware.ethercat import ERROR, INIT, OP, SAFEOP, EthercatError, EthercatMotorBus
from whleaper.devices import ethercat_pdo as pdo
from whleaper.devices import mit_can
from whleaper.devices.hardware_config import load_hardware_config
from whleaper.errors import InvalidInputError
from whleaper.model.robot import load_whleaper

HW = load_hardware_config(load_whleaper().joint_names)
SLAVES = [list(s) for s in HW.ethercat_slaves]
N = len(HW.joint_names)


def _bus(master, **kw):
    return EthercatMotorBus(HW.motors(), "fake0", SLAVES, master=master, **(HW.ethercat_options | kw))


@pytest.fixture(params=["compiled", "python"])
def rig(request):
    """The bus on a fake ring, its process images built and read by the compiled module, and in
    Python (the reference)."""
    master = fake_ring(HW)
    bus = _bus(master, reply_timeout_s=0.02, compiled=request.param == "compiled")
    assert (bus._images is not None) == (request.param == "compiled")
    bus.start()
    yield master, bus
    bus.close()


def _cycle(bus, q, kp, kd, ticks, period_s=1e-3):
    z = np.zeros(N)
    t = time.perf_counter()
    for _ in range(ticks):
        bus.poll()
        bus.send_all(q, z, kp, kd, z)
        t += period_s
        while time.perf_counter() < t:
            pass


# --- the layout ------------------------------------------------------------------------------

def test_the_output_image_matches_bytes_built_from_the_documented_layout():
    frames = [bytes(range(8 * k, 8 * k + 8)) for k in range(5)]
    image = pdo.pack_outputs(0x1234, 0b10101, frames)
    # docs/ethercat.md: uint16 LE sequence, uint8 send mask, uint8 control (bit 0 CAN enabled), 5 × 8-byte frames
    assert image == b"\x34\x12" + bytes((0b10101, 0x01)) + b"".join(frames)
    assert len(image) == pdo.OUTPUT_BYTES == 44
    out = pdo.unpack_outputs(image)
    assert (out.sequence, out.send_mask, out.control, out.frames) == (0x1234, 0b10101, 1, tuple(frames))
    assert pdo.pack_outputs(0x1_0005, 0xFF, [None] * 5)[:3] == b"\x05\x00\x1f"  # wraps, 5 slots only


def test_the_input_image_is_unpacked_from_bytes_built_from_the_documented_layout():
    replies = [mit_can.encode_reply(mit_can.load_motor_models()["knee_50nm"], k + 1, 0.1 * k, -1.0, 2.0, 30 + k, k)
               for k in range(5)]
    # uint16 LE sequence echo, uint8 status, uint8 reserved, uint16 LE CAN errors, 5 × (uint8 count, 8-byte reply)
    raw = struct.pack("<HBBH", 77, pdo.STATUS_CAN_RUNNING | pdo.STATUS_CAN_BUS_OFF, 0, 513)
    raw += b"".join(bytes((200 + k,)) + r for k, r in enumerate(replies))
    assert len(raw) == pdo.INPUT_BYTES == 51
    inputs = pdo.unpack_inputs(raw)
    assert (inputs.sequence, inputs.can_errors, inputs.reply_counts) == (77, 513, (200, 201, 202, 203, 204))
    assert inputs.replies == tuple(replies)
    assert pdo.status_names(inputs.status) == ["CAN bus-off"]
    assert pdo.pack_inputs(77, inputs.status, 513, inputs.reply_counts, replies) == raw


@pytest.mark.parametrize("bad", [b"", bytes(43), bytes(45)])
def test_an_image_of_the_wrong_size_is_a_typed_error(bad):
    with pytest.raises(InvalidInputError, match="expected 44 bytes"):
        pdo.unpack_outputs(bad)
    with pytest.raises(InvalidInputError, match="expected 51 bytes"):
        pdo.unpack_inputs(bad + bytes(7))
    with pytest.raises(InvalidInputError):
        pdo.pack_outputs(0, 1, [bytes(7)] + [None] * 4)


# --- bring-up: the state machine -------------------------------------------------------------

def test_the_compiled_process_images_are_the_python_ones_byte_for_byte():
    """The same commands, over 50 ticks of random values (a quarter past the ranges), through a
    compiled and a Python bus, each on its own fake ring: every output image byte-equal, and both
    buses decoding every motor's replies (what they carry: the rig's tests, on both paths)."""
    rings = [fake_ring(HW), fake_ring(HW)]
    buses = [_bus(rings[0], compiled=True), _bus(rings[1], compiled=False)]
    rng = np.random.default_rng(5)
    try:
        for bus in buses:
            bus.start()
        hi = mit_can.RangeTable(HW.models).hi
        t = time.perf_counter()
        for _ in range(50):  # at 1 kHz: the fake ring holds each frame for its time on the legs' CAN
            x = [rng.uniform(-1.25, 1.25, N) * hi[:, j] for j in range(5)]
            for bus in buses:
                bus.poll()
                bus.send_all(*x)
            t += 1e-3
            while time.perf_counter() < t:
                pass
            assert [bytes(s.output) for s in rings[0].slaves] == [bytes(s.output) for s in rings[1].slaves]
        for bus in buses:
            bus.poll()
        a, b = buses
        assert a.replies.min() >= 40 and b.replies.min() >= 40 and a.sent == b.sent == 50 * N
    finally:
        for bus in buses:
            bus.close()


def test_bring_up_reaches_op_with_each_slot_configured_in_preop(rig):
    master, bus = rig
    if any(s.watchdog_trips for s in master.slaves):
        # The host stalled this process past the 50 ms process-data watchdog between two of
        # start()'s exchanges (a loaded machine can leave both slaves in SAFE-OP here): the slaves
        # dropped out of OP as the firmware does, and the master brings them back, as in the
        # watchdog test below. Without a trip the states are checked as start() left them.
        z = np.zeros(N)
        _cycle(bus, z, z, z, 200)
    assert [s.state for s in master.slaves] == [OP, OP] and bus.link_faults() == {}
    for slave, joints in zip(master.slaves, SLAVES):
        ids = [HW.can_ids[HW.joint_names.index(j)] for j in joints]
        assert slave.can_ids == ids  # object 0x2000:1-5 written in PRE-OP
        assert struct.unpack("<I", slave.objects[(pdo.OBJ_CAN_BITRATE, 0)])[0] == 1_000_000
        assert slave.watchdog_ms == 50.0


def test_a_missing_interface_or_ring_is_device_not_found():
    with pytest.raises(DeviceNotFoundError, match="interface 'eth7'"):
        EthercatMotorBus(HW.motors(), "eth7", SLAVES, master=fake_ring(HW))
    with pytest.raises(DeviceNotFoundError, match="no slave answers"):
        _bus(FakeMaster([]))


def test_a_ring_that_is_not_the_configured_one_is_refused_with_what_differs():
    one_leg = fake_ring(HW)
    one_leg.ring[1].unplug()
    with pytest.raises(EthercatError, match="1 slave\\(s\\), the configuration has 2"):
        _bus(one_leg)
    wrong_layout = fake_ring(HW)
    models = dict(zip(HW.can_ids, HW.models))
    wrong_layout.ring[0] = FakeSlave("old firmware", {i: models[i] for i in range(1, 6)}, output_bytes=40)
    with pytest.raises(EthercatError, match="maps 40 output and 51 input bytes; the layout .* has 44 and 51"):
        _bus(wrong_layout)
    with pytest.raises(EthercatError, match="product 0x574[0-9a-f]+; expected"):
        _bus(fake_ring(HW), product_code=0x1234)


def test_a_slave_refusing_op_is_named_with_its_al_status():
    master = fake_ring(HW)
    master.ring[1].refuse(OP, 0x001D)
    bus = _bus(master, state_timeout_s=0.1)
    assert [s.state for s in master.slaves] == [SAFEOP, SAFEOP]  # configured; OP when the cycle starts
    with pytest.raises(EthercatError, match="slave 2 .*right_knee.* in SAFE-OP\\+ERROR, AL 0x001d Invalid output configuration"):
        bus.start()
    bus.close()
    assert master.closed  # the interface is not left open


def test_a_slave_refusing_safe_op_fails_the_bring_up_and_closes_the_interface():
    master = fake_ring(HW)
    master.ring[0].refuse(SAFEOP, 0x0017)
    with pytest.raises(EthercatError, match="slave 1 .* in PRE-OP\\+ERROR, AL 0x0017 Invalid sync manager configuration"):
        _bus(master)
    assert master.closed


def test_the_first_exchange_starts_the_cycle_when_start_was_not_called():
    master = fake_ring(HW)
    bus = _bus(master)
    bus.poll()
    assert [s.state for s in master.slaves] == [OP, OP] and bus.link_faults() == {}
    bus.close()


# --- the cycle -------------------------------------------------------------------------------

def test_commands_at_1khz_all_reach_the_motors_and_the_replies_carry_their_state(rig):
    master, bus = rig
    bus.enable()
    motors = {m.motor_id: m for s in master.slaves for m in s.motors.values()}
    assert all(m.enabled for m in motors.values())
    q = np.linspace(-0.4, 0.4, N)
    ticks = 500
    _cycle(bus, q, np.full(N, 30.0), np.full(N, 1.0), ticks)
    # The last replies cross their CAN node (0.81 ms for 3 motors, after any backlog a stalled
    # host's catch-up left), each coming with an exchange. A slot's inputs hold its latest reply:
    # two landing between two exchanges (the catch-up after a stall) count once.
    wait_until(lambda: (bus.poll(), (bus.replies >= 0.95 * ticks).all() and master.slaves[0].exchanges > 0)[1], 2.0)
    time.sleep(0.01)
    bus.poll()
    for row, can_id in enumerate(HW.can_ids):
        motor = motors[can_id]
        assert motor.commands == ticks  # every command crossed the process data and the leg's CAN bus
        assert motor.last[0] == pytest.approx(q[row], abs=HW.models[row].step("position"))
        assert motor.q == pytest.approx(q[row], abs=0.02)  # and drove the rotor there
        # the reply came back through the inputs: one cycle behind, within a quantisation step
        assert bus.position[row] == pytest.approx(motor.q, abs=2 * HW.models[row].step("position") + 1e-3)
    assert (bus.replies >= 0.95 * ticks).all() and bus.silent() == [] and bus.lost_exchanges == 0
    assert bus.temperature == pytest.approx(np.full(N, 25.0), abs=1.0)


def test_a_lost_slave_is_a_link_fault_its_motors_go_silent_and_it_is_recovered(rig):
    master, bus = rig
    bus.enable()
    q, kp, kd = np.zeros(N), np.full(N, 20.0), np.ones(N)
    _cycle(bus, q, kp, kd, 50)
    master.ring[1].unplug()
    _cycle(bus, q, kp, kd, 40)
    assert bus.lost_exchanges >= 40
    assert "ethercat:2" in bus.link_faults() and "NONE (lost)" in bus.link_faults()["ethercat:2"]
    assert set(bus.silent()) >= set(SLAVES[1])  # no replies through a lost slave
    master.ring[1].plug()  # back, power-cycled: INIT, unconfigured
    _cycle(bus, q, kp, kd, 100)
    assert bus.link_faults() == {} and bus.recoveries >= 1 and master.ring[1].state == OP
    assert master.ring[1].can_ids == [6, 7, 8, 9, 10]  # reconfigured in PRE-OP again
    bus.enable()  # its motors were power-cycled too
    _cycle(bus, q, kp, kd, 50)
    assert bus.silent() == []


def test_the_firmware_watchdog_damps_its_motors_and_the_master_brings_the_slave_back(rig):
    master, bus = rig
    bus.enable()
    _cycle(bus, np.full(N, 0.2), np.full(N, 20.0), np.ones(N), 50)
    time.sleep(0.08)  # the master stalls past the 50 ms process-data watchdog
    bus.poll()
    slave = master.slaves[0]
    assert all(m.last == FIRMWARE_DAMPING for m in slave.motors.values())  # the firmware's own damping
    assert bus.lost_exchanges >= 1 and "ethercat:1" in bus.link_faults()
    assert "SAFE-OP+ERROR" in bus.link_faults()["ethercat:1"]
    _cycle(bus, np.full(N, 0.2), np.full(N, 20.0), np.ones(N), 50)  # acknowledged, back to OP
    assert bus.link_faults() == {} and slave.state == OP and slave.al_status != AL_SM_WATCHDOG


def test_a_can_bus_off_behind_a_slave_is_a_link_fault(rig):
    master, bus = rig
    bus.enable()
    master.ring[0].bus_off()
    _cycle(bus, np.zeros(N), np.zeros(N), np.ones(N), 30)
    assert bus.link_faults() == {"ethercat:1": "EtherCAT slave 1 (left_hip_roll, left_hip_yaw, left_hip_pitch, "
                                               "left_knee, left_wheel): CAN bus-off, CAN not running"}
    assert set(bus.silent()) == set(SLAVES[0])
    master.ring[0].bus_off(False)
    _cycle(bus, np.zeros(N), np.zeros(N), np.ones(N), 30)
    assert bus.link_faults() == {} and bus.silent() == []


def test_closing_returns_the_slaves_to_init_and_closes_the_interface():
    master = fake_ring(HW)
    bus = _bus(master)
    bus.start()
    bus.close()
    assert [s.state for s in master.slaves] == [INIT, INIT] and master.closed


def test_the_layout_of_the_slots_must_place_every_joint_once():
    with pytest.raises(EthercatError, match="exactly one slot"):
        EthercatMotorBus(HW.motors(), "fake0", [SLAVES[0], SLAVES[1][:4]], master=fake_ring(HW))
    with pytest.raises(EthercatError, match="at most 5"):
        EthercatMotorBus(HW.motors(), "fake0", [SLAVES[0] + SLAVES[1][:1], SLAVES[1][1:]], master=fake_ring(HW))


def test_state_bits_are_pysoem_s():
    import pysoem  # a dependency of the project
    assert (INIT, SAFEOP, OP, ERROR) == (pysoem.INIT_STATE, pysoem.SAFEOP_STATE, pysoem.OP_STATE, pysoem.STATE_ERROR)


# --- configuration ---------------------------------------------------------------------------

def _variant(tmp_path, old, new):
    from whleaper.devices.hardware_config import HARDWARE_FILE
    text = HARDWARE_FILE.read_text().replace('motors_file = "motors.toml"', f'motors_file = "{HARDWARE_FILE.parent / "motors.toml"}"')
    assert old in text
    path = tmp_path / "hardware.toml"
    path.write_text(text.replace(old, new, 1))
    return load_hardware_config(HW.joint_names, path)


def test_the_configuration_puts_one_leg_on_each_slave_and_checks_the_transport(tmp_path):
    assert HW.transport == "can" and HW.ethercat_slaves == (tuple(HW.joint_names[:5]), tuple(HW.joint_names[5:]))
    assert _variant(tmp_path, 'transport = "can"', 'transport = "ethercat"').transport == "ethercat"
    with pytest.raises(InvalidInputError, match="transport 'udp'"):
        _variant(tmp_path, 'transport = "can"', 'transport = "udp"')
    with pytest.raises(InvalidInputError, match="every joint on one slot"):
        _variant(tmp_path, '"right_knee", "right_wheel"],\n]', '"right_knee"],\n]')
    with pytest.raises(InvalidInputError, match="unknown key\\(s\\) \\['watchdog_s'\\]"):
        _variant(tmp_path, "watchdog_ms = 50", "watchdog_s = 0.05")
