"""The CAN impedance command, bit by bit: round trips within one quantisation step over every
field's full range, out-of-range values clamped, frames equal to ones built independently here
from the bit layout, replies with temperature and faults, the special frames, bad input typed."""

import numpy as np
import pytest

from whleaper.devices import mit_can
from whleaper.errors import InvalidInputError, NonFiniteInputError

MODELS = mit_can.load_motor_models()
FIELDS = ("position", "velocity", "kp", "kd", "torque")


def _independent_frame(r, values):
    """The 64-bit big-endian word p(16) v(12) kp(12) kd(12) t(12), from the spec, not the codec."""
    bits = (16, 12, 12, 12, 12)
    spans = ((-r.position_rad, r.position_rad), (-r.velocity_rad_s, r.velocity_rad_s), (0.0, r.kp_max),
             (0.0, r.kd_max), (-r.torque_nm, r.torque_nm))
    word = 0
    for x, n, (lo, hi) in zip(values, bits, spans):
        x = min(max(x, lo), hi)
        word = (word << n) | int(round((x - lo) / (hi - lo) * (2 ** n - 1)))
    return word.to_bytes(8, "big")


def test_models_come_from_the_configuration_with_the_robots_peak_torques():
    assert set(MODELS) == {"hip_18nm", "knee_50nm", "wheel_18nm"}
    assert MODELS["hip_18nm"].torque_nm == 18.0 and MODELS["knee_50nm"].torque_nm == 50.0
    assert MODELS["wheel_18nm"].velocity_rad_s > 60.0  # covers the wheel's velocity limit


@pytest.mark.parametrize("model", sorted(MODELS))
def test_every_field_round_trips_within_one_step_over_its_full_range(model):
    r = MODELS[model]
    for i, f in enumerate(FIELDS):
        lo, hi, _ = r._span(f)
        for x in np.linspace(lo, hi, 997):
            values = [0.0, 0.0, 1.0, 0.5, 0.0]
            values[i] = float(x)
            back = mit_can.decode_command(r, mit_can.encode_command(r, *values))
            assert abs(back[i] - x) <= r.step(f) / 2 + 1e-12, (f, x)  # rounding: within half a step


@pytest.mark.parametrize("model", sorted(MODELS))
def test_frames_match_the_bit_layout_built_independently(model):
    r = MODELS[model]
    rng = np.random.default_rng(3)
    for _ in range(500):
        values = [float(rng.uniform(-1.2, 1.2) * hi) if lo < 0 else float(rng.uniform(0, 1.0) * hi)
                  for lo, hi, _ in (r._span(f) for f in FIELDS)]
        assert mit_can.encode_command(r, *values) == _independent_frame(r, values)


def test_out_of_range_values_are_clamped_to_the_ends():
    r = MODELS["knee_50nm"]
    frame = mit_can.encode_command(r, 100.0, -1e6, 9999.0, -3.0, 80.0)
    p, v, kp, kd, t = mit_can.decode_command(r, frame)
    assert (p, v, kp, kd, t) == pytest.approx((12.5, -30.0, 500.0, 0.0, 50.0))
    assert frame == _independent_frame(r, [12.5, -30.0, 500.0, 0.0, 50.0])
    with pytest.raises(NonFiniteInputError):
        mit_can.encode_command(r, float("nan"), 0, 0, 0, 0)


def test_replies_carry_position_velocity_torque_temperature_and_faults():
    r = MODELS["hip_18nm"]
    data = mit_can.encode_reply(r, 7, 1.234, -5.6, 9.87, temperature_c=71.0, faults=mit_can.FAULT_OVER_TEMPERATURE)
    rep = mit_can.decode_reply(r, data)
    assert rep.motor_id == 7 and rep.temperature_c == 71.0 and mit_can.fault_names(rep.faults) == ["over-temperature"]
    assert rep.position_rad == pytest.approx(1.234, abs=r.step("position"))
    assert rep.velocity_rad_s == pytest.approx(-5.6, abs=r.step("velocity"))
    assert rep.torque_nm == pytest.approx(9.87, abs=r.step("torque"))
    assert np.isnan(mit_can.decode_reply(r, data[:6]).temperature_c)  # the common 6-byte reply
    with pytest.raises(InvalidInputError):
        mit_can.decode_reply(r, data[:5])


def test_special_frames():
    assert mit_can.ENTER_MOTOR_MODE.hex() == "fffffffffffffffc"
    assert mit_can.EXIT_MOTOR_MODE.hex() == "fffffffffffffffd"
    assert mit_can.SET_ZERO.hex() == "fffffffffffffffe"


def test_a_bad_motors_file_names_the_entry(tmp_path):
    bad = tmp_path / "m.toml"
    bad.write_text("[models.x]\nposition_rad = 1\n")
    with pytest.raises(InvalidInputError, match="model 'x'"):
        mit_can.load_motor_models(bad)


def test_the_table_codec_makes_the_same_frames_as_the_per_motor_one():
    models = [MODELS[m] for m in ("hip_18nm", "knee_50nm", "wheel_18nm", "hip_18nm")]
    table = mit_can.RangeTable(models)
    rng = np.random.default_rng(5)
    for _ in range(200):
        x = [rng.uniform(-1.3, 1.3, 4) * [m._span(f)[1] for m in models] for f in FIELDS]
        frames = table.encode_commands(*x)
        assert frames == [mit_can.encode_command(m, *(float(v[i]) for v in x)) for i, m in enumerate(models)]
        back = table.decode_commands(frames)
        for i, m in enumerate(models):
            assert back[i] == pytest.approx(mit_can.decode_command(m, frames[i]))
        replies = table.encode_replies([1, 2, 3, 4], x[0], x[1], x[4], [30, 40, 50, 200], [0, 1, 2, 0])
        decoded = table.decode_replies(replies[::-1], [3, 2, 1, 0])  # any order, each with its row
        for (mid, q, dq, tau, temp, faults), i in zip(decoded, [3, 2, 1, 0]):
            rep = mit_can.decode_reply(models[i], replies[i])
            assert (mid, temp, faults) == (rep.motor_id, rep.temperature_c, rep.faults)
            assert (q, dq, tau) == pytest.approx((rep.position_rad, rep.velocity_rad_s, rep.torque_nm))
        assert replies == [mit_can.encode_reply(m, i + 1, float(x[0][i]), float(x[1][i]), float(x[4][i]),
                                                [30, 40, 50, 200][i], [0, 1, 2, 0][i]) for i, m in enumerate(models)]
    with pytest.raises(NonFiniteInputError):
        table.encode_commands([np.nan] * 4, [0] * 4, [0] * 4, [0] * 4, [0] * 4)
