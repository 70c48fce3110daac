"""The compiled MIT codec (whleaper/control/native/mit_codec.hpp) against the Python codec
(whleaper.devices.mit_can), which stays the reference: the same bytes for commands and replies over
random values well past every range (the clamps), the same decoded values, SocketCAN records
byte-for-byte as UdpCanBus packs them, the replies decoded into a motor bus's arrays in place, and
the compiled wires (CanWires) sending and receiving those records on the sockets themselves.
It must build here (no skip)."""

import socket
import struct
import time

import numpy as np
import pytest

from services.hardware.canbus import CAN_ERR_BUSOFF, CAN_ERR_FLAG, UdpCanBus
from whleaper.control import native
from whleaper.devices import mit_can


@pytest.fixture(scope="module")
def table(hardware):
    native.load(raise_errors=True)  # a failed build fails here with the compiler's message
    return mit_can.RangeTable(hardware.models)


@pytest.fixture(scope="module")
def hardware(robot):
    from whleaper.devices.hardware_config import load_hardware_config
    return load_hardware_config(robot.joint_names)


def _random_commands(table, rng):
    # 1.3 × each range's bound: a quarter of the values are clamped
    return [rng.uniform(-1.3, 1.3, len(table.models)) * table.hi[:, j] for j in range(5)]


def test_compiled_commands_are_the_python_bytes_and_values(table, hardware):
    codec, rng = table.compiled(), np.random.default_rng(1)
    n, ids, rows = len(table.models), np.array(hardware.can_ids), np.arange(len(table.models))
    for _ in range(500):
        x = _random_commands(table, rng)
        frames = table.encode_commands(*x)
        block = codec.encode_commands(*x, rows, ids, 8)
        assert block == b"".join(frames)
        want = table.decode_commands(frames).tolist()
        got = codec.decode_commands(block, rows)
        assert np.array_equal(np.array(got), np.array(want))
    # the decoded values within half a quantisation step of the clamped command
    clamped = np.clip(np.stack(x, axis=1), table.lo, table.hi)
    assert np.all(np.abs(np.array(got) - clamped) <= 0.5 / table.scale + 1e-12)
    assert len(block) == 8 * n


def test_compiled_replies_are_the_python_bytes(table, hardware):
    codec, rng = table.compiled(), np.random.default_rng(2)
    ids, n = np.array(hardware.can_ids), len(table.models)
    for _ in range(500):
        rows = rng.permutation(n)[:rng.integers(1, n + 1)]
        fields = [rng.uniform(-1.3, 1.3, len(rows)) * table.hi[rows, k] for k in (0, 1, 4)]
        temperature, faults = rng.uniform(-60, 260, len(rows)), rng.integers(0, 256, len(rows))
        want = b"".join(table.encode_replies(ids[rows], *fields, temperature, faults, rows))
        assert codec.encode_replies(ids[rows], *fields, temperature, faults, rows, 8, 0) == want


def test_compiled_records_are_socketcan_frames(table, hardware):
    """Classic and FD records exactly as UdpCanBus packs them (id, length 8, BRS on FD, data)."""
    codec, rng = table.compiled(), np.random.default_rng(3)
    ids, rows = np.array(hardware.can_ids), np.array([4, 0, 2])
    x = _random_commands(table, rng)
    frames = table.encode_commands(*x)
    classic, fd = UdpCanBus("a", 0, 0), UdpCanBus("b", 0, 0, fd=True)
    try:
        assert codec.encode_commands(*x, rows, ids, 16) == b"".join(classic._pack(int(ids[r]), frames[r]) for r in rows)
        assert codec.encode_commands(*x, rows, ids, 72) == b"".join(fd._pack(int(ids[r]), frames[r]) for r in rows)
    finally:
        classic.shutdown()
        fd.shutdown()


def test_compiled_encoding_refuses_a_non_finite_command(table, hardware):
    codec, n = table.compiled(), len(table.models)
    x = [np.zeros(n) for _ in range(5)]
    x[3][7] = np.nan
    assert codec.encode_commands(*x, np.arange(n), np.array(hardware.can_ids), 16) is None
    with pytest.raises(ValueError):
        codec.encode_commands(*x, np.arange(n), np.array(hardware.can_ids), 12)  # no such record


def test_compiled_replies_decode_into_the_bus_arrays(table, hardware):
    """A block of classic records: known motors decoded in place (the later of two replies wins),
    an unknown id and a short frame counted bad, an error frame handed back."""
    codec, rng = table.compiled(), np.random.default_rng(4)
    n, ids = len(table.models), list(hardware.can_ids)
    lut = np.full(256, -1, np.int64)
    lut[ids] = np.arange(n)
    rows = [3, 8, 3]
    pos = [rng.uniform(-1, 1) * table.hi[r, 0] for r in rows]
    replies = [mit_can.encode_reply(table.models[r], ids[r], p, 0.5, -1.0, 61.0, 0x02) for r, p in zip(rows, pos)]
    rec = struct.Struct("<IBBBB8s")
    block = b"".join(rec.pack(0, 8, 0, 0, 0, d) for d in replies)
    block += rec.pack(0, 8, 0, 0, 0, mit_can.encode_reply(table.models[0], 250, 0.0, 0.0, 0.0))  # no such motor
    block += rec.pack(0, 6, 0, 0, 0, replies[0])  # six bytes: not this project's reply
    block += rec.pack(CAN_ERR_FLAG | CAN_ERR_BUSOFF, 8, 0, 0, 0, bytes(8))
    arrays = dict(position=np.zeros(n), velocity=np.zeros(n), torque=np.zeros(n), temperature=np.full(n, np.nan),
                  faults=np.zeros(n, np.int64), replies=np.zeros(n, np.int64), last_reply_t=np.full(n, -np.inf),
                  unanswered_since=np.full(n, 5.0))
    decoded, bad, errors = codec.decode_replies(block, 16, lut, **arrays, now=7.0)
    assert (decoded, bad, errors) == (3, 2, [CAN_ERR_FLAG | CAN_ERR_BUSOFF])
    want = mit_can.decode_reply(table.models[3], replies[2])
    assert arrays["position"][3] == pytest.approx(want.position_rad, abs=1e-12)
    assert abs(arrays["position"][3] - pos[2]) <= table.models[3].step("position")
    assert arrays["velocity"][8] == pytest.approx(mit_can.decode_reply(table.models[8], replies[1]).velocity_rad_s)
    assert arrays["temperature"][8] == 61.0 and arrays["faults"][8] == 0x02
    assert arrays["replies"].tolist() == [0, 0, 0, 2, 0, 0, 0, 0, 1, 0]
    assert arrays["last_reply_t"][3] == 7.0 and arrays["unanswered_since"][3] == np.inf
    assert arrays["unanswered_since"][0] == 5.0  # not replied: untouched
    # a block that is no whole number of records: refused whole
    assert codec.decode_replies(block[:-1], 16, lut, **arrays, now=8.0) == (0, 1, [])
    with pytest.raises(ValueError):  # an array the codec cannot write in place
        codec.decode_replies(block, 16, lut, **{**arrays, "position": np.zeros(n, np.float32)}, now=8.0)


def _wire_pair(fd: bool = False):
    """A bridge-side UdpCanBus and the socket of its peer (the motors' end)."""
    bus = UdpCanBus("wire-test", 0, 0, fd=fd)
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    peer.settimeout(2.0)
    bus._peer = ("127.0.0.1", peer.getsockname()[1])
    return bus, peer


def _bookkeeping(n):
    return dict(last_sent_t=np.full(n, -np.inf), unanswered_since=np.full(n, np.inf),
                late_replies=np.zeros(n, np.int64))


def test_compiled_wires_send_each_channels_commands_in_one_datagram_as_the_python_records(table, hardware):
    """CanWires.send: two wires (a classic and an FD one, the motors split between them) each get
    one datagram holding their motors' records, byte-equal to UdpCanBus's packing of the Python
    codec's frames; every motor is marked sent, and a motor that has not replied since its last
    command counts one late reply (MotorBus.send_all's bookkeeping)."""
    n, ids = len(table.models), np.asarray(hardware.can_ids, np.int64)
    lut = np.full(256, -1, np.int64)
    lut[ids] = np.arange(n)
    (classic, a), (fd, b) = _wire_pair(), _wire_pair(fd=True)
    rows_a, rows_b = [0, 1, 2, 3, 4], [5, 6, 7, 8, 9]
    try:
        wires = native.load().CanWires(table.compiled(), [(*classic.wire(), rows_a), (*fd.wire(), rows_b)], lut, ids)
        x = _random_commands(table, np.random.default_rng(5))
        frames = table.encode_commands(*x)
        book = _bookkeeping(n)
        book["unanswered_since"][[2, 7]] = 1.0  # these two have not replied since their last command
        assert wires.send(*x, **book) == (n, 0)
        assert a.recv(4096) == b"".join(classic._pack(int(ids[r]), frames[r]) for r in rows_a)
        assert b.recv(4096) == b"".join(fd._pack(int(ids[r]), frames[r]) for r in rows_b)
        assert np.isfinite(book["last_sent_t"]).all() and len(set(book["last_sent_t"])) == 1
        assert book["late_replies"].tolist() == [0, 0, 1, 0, 0, 0, 0, 1, 0, 0]
        assert book["unanswered_since"][2] == 1.0 and book["unanswered_since"][0] == book["last_sent_t"][0]
        # a value that is not finite: nothing sent, nothing marked
        x[3][6] = np.nan
        before = {k: v.copy() for k, v in book.items()}
        assert wires.send(*x, **book) is None
        assert all((book[k] == before[k]).all() for k in book)
        a.setblocking(False)
        with pytest.raises(BlockingIOError):
            a.recv(4096)
    finally:
        for bus, peer in ((classic, a), (fd, b)):
            bus.shutdown()
            peer.close()


def test_compiled_wires_receive_every_datagram_decoded_in_place(table, hardware):
    """CanWires.receive: the reply records of two datagrams on a wire decoded into the bus arrays
    as decode_replies does; a datagram that is no whole number of records dropped and counted; an
    error frame handed back with its wire; nothing waiting: nothing decoded, no error."""
    n, ids = len(table.models), np.asarray(hardware.can_ids, np.int64)
    lut = np.full(256, -1, np.int64)
    lut[ids] = np.arange(n)
    bus, peer = _wire_pair()
    try:
        wires = native.load().CanWires(table.compiled(), [(*bus.wire(), list(range(n)))], lut, ids)
        arrays = dict(position=np.zeros(n), velocity=np.zeros(n), torque=np.zeros(n), temperature=np.full(n, np.nan),
                      faults=np.zeros(n, np.int64), replies=np.zeros(n, np.int64), last_reply_t=np.full(n, -np.inf),
                      unanswered_since=np.full(n, 5.0))
        assert wires.receive(**arrays) == (0, 0, 0, [])
        reply = {r: mit_can.encode_reply(table.models[r], int(ids[r]), 0.1 * r, -0.2, 0.3, 45.0, 0) for r in (1, 4, 9)}
        to = ("127.0.0.1", bus.port)
        peer.sendto(bus._pack(0, reply[1]) + bus._pack(0, reply[4]), to)
        peer.sendto(b"\x00" * 20, to)  # not whole records
        peer.sendto(bus._pack(0, reply[9]) + bus._pack(CAN_ERR_FLAG | CAN_ERR_BUSOFF, bytes(8)), to)
        got = (0, 0, 0, [])
        deadline = time.monotonic() + 2.0
        while got[0] < 3 and time.monotonic() < deadline:
            out = wires.receive(**arrays)
            got = (got[0] + out[0], got[1] + out[1], got[2] + out[2], got[3] + out[3])
        assert got == (3, 0, 1, [(0, CAN_ERR_FLAG | CAN_ERR_BUSOFF)])
        for r in (1, 4, 9):
            want = mit_can.decode_reply(table.models[r], reply[r])
            assert arrays["position"][r] == pytest.approx(want.position_rad, abs=1e-12)
            assert arrays["torque"][r] == pytest.approx(want.torque_nm, abs=1e-12)
            assert arrays["unanswered_since"][r] == np.inf and np.isfinite(arrays["last_reply_t"][r])
        assert arrays["replies"].tolist() == [0, 1, 0, 0, 1, 0, 0, 0, 0, 1]
        assert arrays["unanswered_since"][0] == 5.0
    finally:
        bus.shutdown()
        peer.close()
