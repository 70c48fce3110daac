"""The CAN wire-time model (whleaper/devices/can_timing.py) against the frame lengths of ISO 11898-1."""

import pytest

from whleaper.devices.can_timing import (
    MAX_BUS_LOAD,
    CanBus,
    budget_table,
    bus_load,
    cycle_time_s,
    fd_length,
    frame_bits,
    frame_time_s,
    max_rate_hz,
)
from whleaper.errors import InvalidInputError


def test_a_classic_frame_is_47_plus_8n_bits_and_at_worst_a_stuff_bit_every_four():
    assert frame_bits(8, worst_case=False) == (111, 0)
    assert frame_bits(8) == (135, 0)  # 24 stuff bits over the 98 bits from SOF to the CRC's end
    assert frame_bits(0, worst_case=False) == (47, 0) and frame_bits(0) == (55, 0)
    assert frame_bits(8, CanBus(extended_id=True), worst_case=False) == (131, 0)
    assert frame_time_s(8) == pytest.approx(135e-6)  # at 1 Mbit/s
    assert frame_time_s(8, CanBus(500_000)) == pytest.approx(270e-6)
    with pytest.raises(InvalidInputError):
        frame_bits(9)


def test_a_can_fd_frame_sends_its_data_phase_at_the_data_rate():
    fd = CanBus(1_000_000, 5_000_000)
    nominal, fast = frame_bits(8, fd, worst_case=False)
    assert nominal == 30  # SOF..BRS 17, CRC delimiter, ACK, EOF, IFS 13
    assert fast == 5 + 64 + 4 + 17 + 6  # ESI, DLC, data, stuff count, CRC-17, fixed stuff bits
    assert frame_time_s(8, fd) < 0.45 * frame_time_s(8)  # under half the classic frame
    # A 64-byte frame uses CRC-21, and a 10-byte payload is padded to 12.
    assert frame_bits(64, fd, worst_case=False)[1] == 5 + 512 + 4 + 21 + 7
    assert fd_length(10) == 12 and fd_length(64) == 64
    with pytest.raises(InvalidInputError):
        fd_length(65)
    # With the data rate equal to the nominal rate, the FD frame of 8 bytes is longer than the classic one.
    assert frame_time_s(8, CanBus(1_000_000, 1_000_000)) > frame_time_s(8)
    with pytest.raises(InvalidInputError):
        CanBus(1_000_000, 500_000)


def test_ten_motors_on_one_classic_bus_cannot_run_at_1khz():
    """A command and a reply a motor each cycle: 20 frames, 2.2-2.7 ms of wire time, so the
    single bus carries at most about 315 Hz at the 85 % limit; an FD bus per leg at 5 Mbit/s fits."""
    frames = [8] * 20
    assert cycle_time_s(frames, worst_case=False) == pytest.approx(2.22e-3)
    assert cycle_time_s(frames) == pytest.approx(2.70e-3)
    assert bus_load(frames, 1000.0) == pytest.approx(2.70)
    assert MAX_BUS_LOAD == 0.85
    assert max_rate_hz(frames) == pytest.approx(0.85 / 2.70e-3)
    per_leg_fd = [8] * 10
    assert bus_load(per_leg_fd, 1000.0, CanBus(1_000_000, 5_000_000)) < 0.6
    table = budget_table()
    assert "2.22–2.70 ms" in table and "315 Hz" in table


def _buses_block() -> str:
    from whleaper.devices.hardware_config import HARDWARE_FILE
    text = HARDWARE_FILE.read_text()
    start = text.index("[[can.buses]]")
    return text[start:text.index("\n[ethercat]")]


HW_BUSES = _buses_block()


def test_the_hardware_doc_shows_the_current_budget_table():
    from whleaper.resources import REPO_ROOT
    assert budget_table() in (REPO_ROOT / "docs" / "hardware.md").read_text(), \
        "docs/hardware.md's bus budget is stale: paste `python -m whleaper.devices.can_timing`"


def _hw(tmp_path, text=None, **edits):
    """The shipped hardware file, or it with ``text`` replaced (old → new pairs in ``edits``)."""
    from whleaper.devices.hardware_config import HARDWARE_FILE, load_hardware_config
    from whleaper.model.robot import load_whleaper
    body = HARDWARE_FILE.read_text()
    for old, new in edits.values():
        assert old in body
        body = body.replace(old, new)
    path = tmp_path / "hardware.toml"
    path.write_text(body)
    (tmp_path / "motors.toml").write_text((HARDWARE_FILE.parent / "motors.toml").read_text())
    return load_hardware_config(load_whleaper().joint_names, path)


def test_the_shipped_layouts_fit_their_buses_at_their_rate(tmp_path):
    """transport can: one CAN FD bus per leg (1/5 Mbit/s), 5 motors each, 57 % at 1 kHz;
    transport ethercat: each microcontroller's two CAN nodes, 3 motors on the busier, 81 %."""
    import dataclasses

    from whleaper.devices.hardware_config import check_bus_budget
    hw = _hw(tmp_path)
    assert hw.rate_hz == 1000.0 and hw.max_bus_load == 0.85
    rows = check_bus_budget(hw.bus_layout(), hw.rate_hz, hw.max_bus_load)
    assert [(r["name"], r["motors"], r["fd"]) for r in rows] == [("can0", 5, True), ("can1", 5, True)]
    assert all(0.55 < r["load"] < 0.58 and r["max_rate_hz"] > 1400 for r in rows)
    ecat = dataclasses.replace(hw, transport="ethercat")
    rows = check_bus_budget(ecat.bus_layout(), ecat.rate_hz)
    assert sorted(r["motors"] for r in rows) == [2, 2, 3, 3]
    assert max(r["load"] for r in rows) == pytest.approx(0.81)


def test_a_layout_over_its_wire_is_refused_naming_the_bus_its_load_and_its_highest_rate(tmp_path):
    """All 10 motors on one classic bus at 1 kHz: 270 % at worst, at most 315 Hz. Each EtherCAT
    microcontroller with one CAN node for its 5 motors: 135 %, at most 630 Hz. A rate the bus
    carries passes."""
    import dataclasses

    from whleaper.devices.hardware_config import BusBudgetError, check_bus_budget
    one_bus = _hw(tmp_path, buses=(HW_BUSES, 'channel = "can0"\n'))
    assert [c.channel for c in one_bus.can_buses] == ["can0"] and not one_bus.can_buses[0].bus.fd
    with pytest.raises(BusBudgetError) as err:
        check_bus_budget(one_bus.bus_layout(), 1000.0)
    assert "can0" in str(err.value) and "270 %" in str(err.value) and "315 Hz" in str(err.value)
    assert check_bus_budget(one_bus.bus_layout(), 300.0)[0]["load"] == pytest.approx(0.81)
    ecat = dataclasses.replace(one_bus, transport="ethercat", ethercat_can_nodes=1)
    with pytest.raises(BusBudgetError, match="ethercat slave 2 CAN node 0 .*135 %.*630 Hz"):
        check_bus_budget(ecat.bus_layout(), 1000.0)


def test_bad_bus_layouts_are_typed_errors_naming_the_problem(tmp_path):
    from whleaper.errors import InvalidInputError
    with pytest.raises(InvalidInputError, match="every joint on one bus.*missing \\['left_wheel'\\]"):
        _hw(tmp_path, drop=('"left_knee", "left_wheel"]', '"left_knee"]'))
    with pytest.raises(InvalidInputError, match="channels must be distinct"):
        _hw(tmp_path, same=('channel = "can1"', 'channel = "can0"'))
    with pytest.raises(InvalidInputError, match="data bit rate"):
        _hw(tmp_path, slow=("data_bitrate = 5000000", "data_bitrate = 500000"))
    with pytest.raises(InvalidInputError, match="rate_hz 10: expected 50 to 4000"):
        _hw(tmp_path, rate=("rate_hz = 1000", "rate_hz = 10"))
    with pytest.raises(InvalidInputError, match="can_nodes 3"):
        _hw(tmp_path, nodes=("can_nodes = 2", "can_nodes = 3"))
