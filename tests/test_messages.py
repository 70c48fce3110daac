"""Wire messages: round trips, strict decoding, the protocol document in sync with the layouts."""

import numpy as np
import pytest

from whleaper.errors import InvalidInputError
from whleaper.wire import messages as m
from whleaper.wire.keys import Keys


def _state(rng):
    q = rng.normal(size=10)
    return m.encode_state(7, 1.234, [1, 0, 0, 0], [0.1, 0.2, 0.3], [0, 0, 9.81], q, 2 * q, 3 * q,
                          np.full(10, 30.0), [0, 1, 2, 4, 8, 16, 0, 0, 0, 3]), q


def test_state_round_trip_keeps_every_field_at_its_documented_offset(rng):
    payload, q = _state(rng)
    assert len(payload) == m.STATE.size == 436
    s = m.decode_state(payload)
    assert (s.seq, s.t_s, s.flags) == (7, 1.234, m.STATE_IMU_VALID)
    assert np.array_equal(s.q_rad, q) and np.array_equal(s.tau_nm, 3 * q)
    assert s.gyro_rad_s.tolist() == [0.1, 0.2, 0.3] and s.temperature_c[0] == 30.0
    assert s.joint_faults == (0, 1, 2, 4, 8, 16, 0, 0, 0, 3)
    offsets = {f.name: off for f, _, off in m.STATE.offsets()}
    assert np.frombuffer(payload, "<f8", 10, offsets["q_rad"]).tolist() == q.tolist()
    assert payload[0] == 1 and payload[1] == m.MessageKind.STATE


def test_command_and_teleop_round_trip():
    z = np.arange(10.0)
    c = m.decode_command(m.encode_command(3, 99, 0.5, z, z + 1, z + 2, z + 3, z + 4, enable=False))
    assert (c.seq, c.state_seq, c.enable) == (3, 99, False)
    assert c.tau_ff_nm.tolist() == (z + 4).tolist()
    t = m.Teleop(client_id=5, seq=2, speed_m_s=0.7, height_m=0.4, mode_request=m.Mode.SLIDE, estop=True, take_control=True)
    assert m.decode_teleop(m.encode_teleop(t)) == t


@pytest.mark.parametrize("mutate, error", [
    (lambda p: p[:-1], m.PayloadSizeError),
    (lambda p: p + b"\0", m.PayloadSizeError),
    (lambda p: b"", m.PayloadSizeError),
    (lambda p: bytes([2]) + p[1:], m.VersionError),
    (lambda p: p[:1] + bytes([m.MessageKind.COMMAND]) + p[2:], m.MessageKindError),
    (lambda p: p[:96] + np.float64(np.nan).tobytes() + p[104:], m.NonFinitePayloadError),
    (lambda p: p[:8] + np.float64(np.inf).tobytes() + p[16:], m.NonFinitePayloadError),
    (lambda p: "text", m.DecodeError),
])
def test_decoding_rejects_bad_payloads_with_typed_errors(rng, mutate, error):
    payload, _ = _state(rng)
    with pytest.raises(error):
        m.decode_state(mutate(payload))


def test_non_finite_error_names_the_field(rng):
    payload, _ = _state(rng)
    off = dict((f.name, o) for f, _, o in m.STATE.offsets())["dq_rad_s"]
    bad = payload[:off] + np.float64(np.nan).tobytes() + payload[off + 8:]
    with pytest.raises(m.NonFinitePayloadError, match="dq_rad_s"):
        m.decode_state(bad)


def test_teleop_rejects_client_zero_and_unknown_modes():
    with pytest.raises(m.DecodeError, match="client_id"):
        m.decode_teleop(m.encode_teleop(m.Teleop(client_id=0)))
    payload = bytearray(m.encode_teleop(m.Teleop(client_id=1)))
    payload[-1] = 42
    with pytest.raises(m.DecodeError, match="mode_request"):
        m.decode_teleop(bytes(payload))


def test_telemetry_decodes_to_named_fields():
    f = np.arange(m.TELEMETRY.num_floats, dtype=float)
    ints = (int(m.Mode.SLIDE), 7, 8, 9, 10, 11, 12, 13)
    tel = m.decode_telemetry(m.TELEMETRY.pack(m.TELEMETRY_ESTOP, 5, 2.0, f, ints))
    assert tel["mode"] == m.Mode.SLIDE and tel["control_holder"] == 7 and tel["overruns"] == 13
    assert tel["roll_rad"] == 0.0 and tel["lqr_state"].tolist() == [3.0, 4.0, 5.0, 6.0]


def test_json_decoding_rejects_non_json_numbers_and_non_objects():
    assert m.decode_json(b'{"a": 1}') == {"a": 1}
    for bad in (b'{"a": NaN}', b"[1, 2]", b"\xff", b"{"):
        with pytest.raises(m.DecodeError):
            m.decode_json(bad)
    assert m.error_reply(InvalidInputError("x")) == {"error": {"type": "InvalidInputError", "message": "x"}}


def test_keys_live_under_the_robot_id_and_bad_ids_are_refused():
    k = Keys("bot-1")
    assert k.state == "whleaper/bot-1/state" and k.kinematics("ik") == "whleaper/bot-1/rpc/kinematics/ik"
    for bad in ("", "a/b", "x" * 65, "*", "a b"):
        with pytest.raises(InvalidInputError):
            Keys(bad)


def test_protocol_document_matches_the_layouts():
    text = m.PROTOCOL_DOC.read_text()
    assert m.render_protocol_doc(text) == text, "docs/protocol.md is stale: run python -m whleaper.wire"
    assert f"state (kind 1, {m.STATE.size} bytes)" in text
