"""MIP, byte by byte: the documented ping frame, the Fletcher checksum, a parser that skips and
counts corrupted, truncated and garbage-surrounded packets while the good ones still parse, and
the data fields the bridge reads."""

import math
import struct

import numpy as np
import pytest

from whleaper.devices import mip


def test_ping_frame_is_the_documented_one():
    assert mip.ping() == bytes.fromhex("75 65 01 02 02 01 E0 C6")
    assert mip.fletcher(bytes.fromhex("75 65 01 02 02 01")) == b"\xE0\xC6"


def _sample_packet(k):
    return mip.sensor_packet((0.1 * k, -0.2, 9.81), (0.01, 0.02 * k, -0.03), (1.0, 0.0, 0.0, 0.0), 1000 + k)


def test_parser_returns_every_good_packet_split_anyhow():
    stream = b"".join(_sample_packet(k) for k in range(50))
    parser = mip.MipParser()
    got = []
    rng = np.random.default_rng(1)
    i = 0
    while i < len(stream):  # arbitrary chunking, down to single bytes
        n = int(rng.integers(1, 40))
        got += parser.feed(stream[i:i + n])
        i += n
    assert len(got) == 50 and parser.counters.packets == 50
    assert parser.counters.garbage_bytes == parser.counters.checksum_errors == parser.counters.truncated == 0
    s = mip.imu_sample(got[7])
    assert s.accel_m_s2 == pytest.approx((0.7, -0.2, 9.81), abs=1e-5)  # sent in g, read back in m/s²
    assert s.gyro_rad_s == pytest.approx((0.01, 0.14, -0.03), abs=1e-6) and s.timestamp_ticks == 1007


def test_corrupted_truncated_and_garbage_are_skipped_and_counted():
    good = [_sample_packet(k) for k in range(4)]
    corrupted = bytearray(_sample_packet(99))
    corrupted[10] ^= 0xFF  # a data byte flipped: the checksum fails
    truncated = _sample_packet(98)[:20]  # cut off: the next packet follows at once
    garbage = bytes(range(7)) + b"\x75\x00\x65"  # including a lone sync byte
    stream = good[0] + bytes(corrupted) + good[1] + truncated + good[2] + garbage + good[3]
    parser = mip.MipParser()
    got = parser.feed(stream)
    assert [mip.imu_sample(p).timestamp_ticks for p in got] == [1000, 1001, 1002, 1003]
    c = parser.counters
    assert c.checksum_errors == 1 and c.truncated == 1
    assert c.garbage_bytes >= len(garbage)


def test_a_packet_whose_fields_do_not_add_up_is_counted_malformed():
    payload = bytes((10, 0x05)) + b"\x00" * 4  # the field claims 10 bytes, 6 are there
    head = bytes((0x75, 0x65, 0x80, len(payload))) + payload
    parser = mip.MipParser()
    assert parser.feed(head + mip.fletcher(head) + _sample_packet(1)) != []
    assert parser.counters.malformed == 1 and parser.counters.packets == 1
    with pytest.raises(mip.MipError):  # a known field of the wrong size
        mip.imu_sample(mip.MipPacket(0x80, ((0x05, b"\x00" * 5),)))


def test_random_bytes_never_raise_and_never_yield_a_bad_packet():
    rng = np.random.default_rng(7)
    parser = mip.MipParser()
    noise = rng.integers(0, 256, 200_000, dtype=np.uint8).tobytes()
    packets = parser.feed(noise + _sample_packet(5))
    for p in packets:  # anything that parses passed its checksum
        assert isinstance(p, mip.MipPacket)
    assert packets[-1].field(mip.SENSOR_TIMESTAMP) == struct.pack(">I", 1005)


def test_filter_fields_and_commands():
    q = (math.cos(0.1), 0.0, math.sin(0.1), 0.0)
    pkt = mip.build_packet(0x82, [(0x03, struct.pack(">4fH", *q, 1)), (0x0E, struct.pack(">3fH", 0.1, 0.2, 0.3, 0))])
    (p,) = mip.MipParser().feed(pkt)
    s = mip.imu_sample(p)
    assert s.filter_quat_wxyz == pytest.approx(q, abs=1e-7) and s.filter_quat_valid
    assert s.filter_rate_rad_s == pytest.approx((0.1, 0.2, 0.3)) and not s.filter_rate_valid
    fmt = mip.message_format(0x80, [(0x04, 1), (0x05, 1)])
    assert fmt[:6] == bytes((0x75, 0x65, 0x0C, 10, 10, 0x08)) and fmt[6:8] == b"\x01\x02"
    assert mip.enable_stream(0x80)[4:9] == bytes((5, 0x11, 0x01, 0x80, 0x01))
    (reply,) = mip.MipParser().feed(mip.ack_packet(0x01, 0x01))
    assert mip.ack(reply) == (0x01, 0)


def test_the_checksum_is_the_manuals_fletcher_loop():
    """``fletcher`` (sums at C speed) gives the manual's byte loop's two bytes on any data, from
    empty to longer than a MIP packet."""
    import random
    rng = random.Random(7)

    def manual(data):
        a = b = 0
        for byte in data:
            a = (a + byte) & 0xFF
            b = (b + a) & 0xFF
        return bytes((a, b))
    for n in (0, 1, 2, 61, 255, 300):
        for _ in range(20):
            data = bytes(rng.randrange(256) for _ in range(n))
            assert mip.fletcher(data) == manual(data)
    assert mip.fletcher(bytes([0xFF] * 300)) == manual(bytes([0xFF] * 300))


def _mixed_stream(rng, pieces):
    """Good sensor and filter packets, acks, and every kind of bad: garbage with lone sync bytes,
    a flipped byte, a packet cut short, fields that do not add up, a field of the wrong size."""
    out = []
    for k in range(pieces):
        kind = int(rng.integers(0, 9))
        if kind <= 2:
            out.append(_sample_packet(k))
        elif kind == 3:
            out.append(mip.build_packet(mip.FILTER_DATA, [
                (mip.FILTER_QUATERNION, struct.pack(">4fH", *rng.normal(size=4), int(rng.integers(0, 2)))),
                (mip.FILTER_RATE, struct.pack(">3fH", *rng.normal(size=3), 1))]))
        elif kind == 4:
            out.append(mip.ack_packet(mip.DEVICE_3DM, int(rng.integers(0, 256)), int(rng.integers(0, 3))))
        elif kind == 5:
            out.append(bytes(rng.integers(0, 256, int(rng.integers(1, 30)), dtype=np.uint8)) + b"\x75")
        elif kind == 6:
            bad = bytearray(_sample_packet(k))
            bad[int(rng.integers(4, len(bad)))] ^= 0x5A
            out.append(bytes(bad))
        elif kind == 7:
            out.append(_sample_packet(k)[:int(rng.integers(3, 40))])
        else:
            head = bytes((mip.SYNC1, mip.SYNC2, mip.SENSOR_DATA, 7)) + bytes((9, mip.SENSOR_GYRO, 1, 2, 3, 4, 5))
            wrong = mip.build_packet(mip.SENSOR_DATA, [(mip.SENSOR_GYRO, b"\x00" * 8)])
            out.append((head + mip.fletcher(head)) if rng.random() < 0.5 else wrong)
    return b"".join(out)


def test_the_compiled_stream_gives_the_python_parsers_samples_acks_and_counters():
    """MipStream (whleaper/control/native/mip_stream.hpp) against the Python stream (MipParser and
    imu_sample, services/hardware/imu.py PythonMipStream) over a random stream of good and bad
    packets, fed in random chunks (single bytes to kilobytes), and through a parser holding only
    300 bytes (the overflow drop): after every chunk the same number of new samples, the same
    newest sample (bit for bit), the same acks and the same counters."""
    from services.hardware.imu import PythonMipStream
    from whleaper.control import native
    module = native.load(raise_errors=True)
    rng = np.random.default_rng(11)
    for max_buffer in (64 * 1024, 300):
        stream = _mixed_stream(rng, 3000)
        ref, compiled = PythonMipStream(max_buffer), module.MipStream(max_buffer)
        acks, ref_acks, samples, i = [], [], 0, 0
        while i < len(stream):
            n = int(rng.choice([1, 7, 40, 300, 2000]))
            data = stream[i:i + n]
            i += n
            new, got_acks, sample = compiled.feed(data)
            want_new, want_acks, want_sample = ref.feed(data)
            assert new == want_new and sample == want_sample  # (the floats bit for bit)
            acks, ref_acks, samples = acks + got_acks, ref_acks + want_acks, samples + new
            assert compiled.counters == ref.counters
        assert acks == ref_acks
        c = ref.counters
        # every kind of packet and of bad was exercised (the small parser: its overflow drop too)
        assert samples > 200 and len(acks) > 50 and min(c[2], c[3], c[4], c[6]) > 10 and c[1] > 1000
        assert (c[5] > 0) == (max_buffer == 300)
