"""The CAN wire-time model (whleaper/devices/can_timing.py) against the frame lengths of ISO 11898-1."""

import pytest

from whleaper.devices.can_timing import CanBus, budget_table, bus_load, cycle_time_s, fd_length, frame_bits, frame_time_s, max_rate_hz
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
    single bus carries at most about 300 Hz at 80 % load; an FD bus per leg at 5 Mbit/s fits."""
    frames = [8] * 20
    assert cycle_time_s(frames, worst_case=False) == pytest.approx(2.22e-3)
    assert cycle_time_s(frames) == pytest.approx(2.70e-3)
    assert bus_load(frames, 1000.0) == pytest.approx(2.70)
    assert max_rate_hz(frames) == pytest.approx(0.8 / 2.70e-3)
    per_leg_fd = [8] * 10
    assert bus_load(per_leg_fd, 1000.0, CanBus(1_000_000, 5_000_000)) < 0.6
    table = budget_table()
    assert "2.22–2.70 ms" in table and "296 Hz" in table


def test_the_hardware_doc_shows_the_current_budget_table():
    from whleaper.resources import REPO_ROOT
    assert budget_table() in (REPO_ROOT / "docs" / "hardware.md").read_text(), \
        "docs/hardware.md's bus budget is stale: paste `python -m whleaper.devices.can_timing`"
