"""The controller's logic without transport: modes, emergency stop, teleop arbitration, limits,
rate limits and timeout, stale states, tick errors, falls; the robot side's motor law; timelines."""

import math

import numpy as np
import pytest

from whleaper.analysis.timeline import parse_timeline
from whleaper.errors import InvalidInputError
from whleaper.model.robot import nominal_joint_positions
from whleaper.modes.controller import Controller
from whleaper.modes.motors import CommandLimits, clamp_command, clamp_packed, damping_torque, impedance_torque, packed_bounds
from whleaper.modes.teleop import TeleopFilter, parse_mode
from whleaper.wire.messages import Mode, State, Teleop, decode_telemetry

DT = 1e-3


def _state(robot, seq, t, pitch=0.0, quat=None):
    q = nominal_joint_positions(robot)
    quat = np.array(quat) if quat is not None else np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
    z = np.zeros(10)
    return State(seq, t, 1, quat, np.zeros(3), np.array([0, 0, 9.81]), q, z, z, np.full(10, 25.0), (0,) * 10)


@pytest.fixture
def ctl(robot):
    return Controller(robot)


def _tick(ctl, robot, k, **kw):
    st = _state(robot, k, k * DT, **kw)
    assert ctl.accept(st)
    return ctl.step(st)


def test_starts_in_damp_with_the_motors_disabled_and_needs_a_state_to_stand(ctl, robot):
    assert ctl.mode == Mode.DAMP
    ok, reason = ctl.request_mode(Mode.STAND)
    assert not ok and "state" in reason
    cmd = _tick(ctl, robot, 1)
    assert not cmd.enable and not cmd.kp.any() and not cmd.tau_ff.any()


def test_mode_machine_orders_and_refusals(ctl, robot):
    _tick(ctl, robot, 1)
    assert ctl.request_mode(Mode.SLIDE) == (False, "SLIDE is entered from STAND, not from DAMP")
    for mode in (Mode.WALK, Mode.JUMP):  # no walking policy; a jump starts from SLIDE
        ok, reason = ctl.request_mode(mode)
        assert not ok and mode.name in reason
    assert "from SLIDE" in ctl.request_mode(Mode.JUMP)[1]
    assert ctl.request_mode(Mode.STAND)[0] and ctl.mode == Mode.STAND
    cmd = _tick(ctl, robot, 2)
    assert cmd.enable and cmd.kp[robot.joint_index("left_knee")] > 0 and cmd.kp[robot.joint_index("left_wheel")] == 0
    assert ctl.request_mode(Mode.SLIDE)[0] and ctl.mode == Mode.SLIDE
    assert ctl.request_mode(Mode.DAMP)[0] and ctl.mode == Mode.DAMP
    assert [e["mode"] for e in ctl.events if e["kind"] == "mode"] == ["STAND", "SLIDE", "DAMP"]


def test_emergency_stop_latches_until_cleared_and_clearing_stays_in_damp(ctl, robot):
    _tick(ctl, robot, 1)
    ctl.request_mode(Mode.STAND)
    ctl.on_teleop(Teleop(client_id=9, estop=True))  # any client, holding control or not
    assert ctl.mode == Mode.DAMP and ctl.estop
    ok, reason = ctl.request_mode(Mode.STAND)
    assert not ok and "emergency stop" in reason
    ctl.clear_emergency_stop("test")
    assert ctl.mode == Mode.DAMP and not ctl.estop
    assert ctl.request_mode(Mode.STAND)[0]


def test_only_the_holder_drives_and_a_take_over_is_explicit(robot):
    f = TeleopFilter()
    f.receive(Teleop(client_id=1, speed_m_s=1.0), 0.0)  # nobody holds control: ignored
    f.update(0.0, DT)
    assert f.values["speed_m_s"] == 0.0 and f.ignored == 1
    f.receive(Teleop(client_id=1, speed_m_s=1.0, take_control=True), 0.0)
    f.receive(Teleop(client_id=2, speed_m_s=-1.0), 0.0)  # not the holder
    for k in range(100):
        f.update(k * DT, DT)
    assert f.holder == 1 and f.values["speed_m_s"] == pytest.approx(0.2)  # 2 m/s² for 0.1 s
    f.receive(Teleop(client_id=2, speed_m_s=-1.0, take_control=True), 0.1)
    assert f.holder == 2


def test_limits_rate_limits_and_the_teleop_timeout(robot):
    f = TeleopFilter()
    f.receive(Teleop(client_id=1, speed_m_s=10.0, height_m=0.1, roll_rad=1.0, take_control=True), 0.0)
    t = 0.0
    for _ in range(2000):
        t += DT
        f.update(t, DT)
        if t < 0.4:
            f.latest_t = t  # the client keeps sending until 0.4 s
    # Speed clamped to 2.5 m/s at most, then ramped back to zero after the 0.5 s timeout (at 2 m/s²).
    assert f.timed_out and f.values["speed_m_s"] == 0.0
    assert f.values["height_m"] == 0.34 and f.values["roll_rad"] == 0.15  # clamped; the pose holds
    f2 = TeleopFilter()
    f2.receive(Teleop(client_id=1, speed_m_s=10.0, take_control=True), 0.0)
    for k in range(3000):
        f2.latest_t = k * DT
        f2.update(k * DT, DT)
    assert f2.values["speed_m_s"] == 2.5


def test_pose_object_is_unchanged_while_the_pose_holds():
    f = TeleopFilter()
    pose = f.pose
    f.update(0.0, DT)
    assert f.pose is pose
    f.receive(Teleop(client_id=1, height_m=0.5, take_control=True), 0.0)
    f.update(0.001, DT)
    assert f.pose is not pose and f.pose.base_height_m == pytest.approx(0.52 - 0.3 * DT)


def test_mode_requests_act_on_their_rising_edge(ctl, robot):
    _tick(ctl, robot, 1)
    msg = Teleop(client_id=3, take_control=True, mode_request=Mode.STAND)
    ctl.on_teleop(msg)
    assert ctl.mode == Mode.STAND
    ctl.request_mode(Mode.DAMP)
    ctl.on_teleop(msg)  # the same request repeated: not a new request
    assert ctl.mode == Mode.DAMP
    ctl.on_teleop(Teleop(client_id=3))
    ctl.on_teleop(msg)
    assert ctl.mode == Mode.STAND


def test_stale_states_are_dropped_and_a_gap_ends_balancing(ctl, robot):
    _tick(ctl, robot, 1)
    ctl.request_mode(Mode.STAND)
    assert not ctl.accept(_state(robot, 2, 1 * DT))  # same time again
    assert ctl.counters["stale_states"] == 1
    assert ctl.accept(_state(robot, 3, 0.2))  # 199 ms later
    assert ctl.mode == Mode.DAMP and ctl.counters["stale_states"] == 2


def test_a_failing_tick_is_answered_by_damping_and_counted(ctl, robot):
    _tick(ctl, robot, 1)
    ctl.request_mode(Mode.STAND)
    ctl.request_mode(Mode.SLIDE)
    cmd = _tick(ctl, robot, 2, quat=[3.0, 0.0, 0.0, 0.0])  # not a unit quaternion: the estimator refuses it
    assert not cmd.enable and ctl.mode == Mode.DAMP and ctl.counters["tick_errors"] == 1


def test_a_fall_goes_to_damp(ctl, robot):
    _tick(ctl, robot, 1)
    ctl.request_mode(Mode.STAND)
    ctl.request_mode(Mode.SLIDE)
    assert _tick(ctl, robot, 2, pitch=0.1).enable
    cmd = _tick(ctl, robot, 3, pitch=0.9)
    assert not cmd.enable and ctl.mode == Mode.DAMP and ctl.fallen


def test_slide_commands_stay_inside_the_torque_limits(ctl, robot):
    _tick(ctl, robot, 1)
    ctl.request_mode(Mode.STAND)
    ctl.request_mode(Mode.SLIDE)
    ctl.on_teleop(Teleop(client_id=1, speed_m_s=2.5, take_control=True))
    for k in range(2, 200):
        cmd = _tick(ctl, robot, k, pitch=0.3 * math.sin(k / 10))
        assert np.all(np.abs(cmd.tau_ff) <= robot.effort_nm + 1e-12)
    tel = decode_telemetry(ctl.telemetry())
    assert tel["mode"] == Mode.SLIDE and tel["control_holder"] == 1
    assert 0.0 < tel["speed_command"][0] <= 2.5 and tel["states"] == 199


def test_robot_side_clamps_any_command_and_the_motor_law_respects_peak_torque_and_speed(robot, rng):
    lim = CommandLimits.for_robot(robot)
    junk = [rng.normal(0, 1e3, 10) for _ in range(5)]
    q_des, dq_des, kp, kd, tau = clamp_command(lim, *junk)
    # the robot side clamps the wire's 50 floats at once: the same five arrays, to the bit
    for a, b in zip(clamp_packed(packed_bounds(lim), np.concatenate(junk)), (q_des, dq_des, kp, kd, tau)):
        assert np.array_equal(a, b)
    finite = np.isfinite(robot.upper_rad)
    assert np.all(q_des[finite] <= robot.upper_rad[finite]) and np.all(q_des[finite] >= robot.lower_rad[finite])
    assert np.all(kp >= 0) and np.all(kp <= 400) and np.all(np.abs(tau) <= robot.effort_nm)
    torque, _ = impedance_torque(lim, np.zeros(10), np.zeros(10), q_des, dq_des, kp, kd, tau)
    assert np.all(np.abs(torque) <= robot.effort_nm + 1e-12)
    # At the velocity limit a motor cannot push the joint faster, but brakes with full torque.
    v = robot.velocity_limit_rad_s
    push, derated = impedance_torque(lim, np.zeros(10), v, np.zeros(10), np.zeros(10), np.zeros(10), np.zeros(10), robot.effort_nm)
    brake, _ = impedance_torque(lim, np.zeros(10), v, np.zeros(10), np.zeros(10), np.zeros(10), np.zeros(10), -robot.effort_nm)
    assert np.all(push == 0.0) and derated.all()
    assert np.allclose(brake, -robot.effort_nm)
    half, _ = impedance_torque(lim, np.zeros(10), 0.9 * v, *([np.zeros(10)] * 4), robot.effort_nm)
    assert np.allclose(half, 0.5 * robot.effort_nm)  # linear between 80 % and 100 % of the limit
    assert np.allclose(damping_torque(lim, np.ones(10)), -lim.damping_kd)


def test_timelines_parse_strictly():
    tl = parse_timeline({"name": "x", "at": [{"t": 0, "mode": "stand"}, {"t": 1.5, "speed_m_s": 0.5, "sim": {"op": "release"}},
                                             {"t": 3, "end": True}]})
    assert tl.duration_s == 3 and tl.entries[0].mode == Mode.STAND and tl.entries[1].sim[0]["op"] == "release"
    assert [e.t for e in tl.due(1.5, 0)] == [0, 1.5] and tl.due(1.5, 2) == []
    for bad in ({"at": [{"t": 1}, {"t": 0.5}]}, {"at": [{"t": 0, "speed": 1}]}, {"at": [{"t": 0, "mode": "fly"}]},
                {"at": [{"t": -1}]}, {"at": [{"t": 0, "speed_m_s": float("nan")}]}, {"at": []},
                {"at": [{"t": 0, "sim": {"no_op": 1}}]}):
        with pytest.raises(InvalidInputError):
            parse_timeline(bad)
    assert parse_mode("Slide") == Mode.SLIDE and parse_mode(3) == Mode.SLIDE
    with pytest.raises(InvalidInputError):
        parse_mode(True)


def test_references_and_ramps_follow_robot_time_when_states_are_skipped(ctl, robot):
    """A controller that misses states (a late answer) must not slow the commanded motion down."""
    _tick(ctl, robot, 1)
    ctl.request_mode(Mode.STAND)
    ctl.request_mode(Mode.SLIDE)
    msg = Teleop(client_id=1, speed_m_s=0.5, yaw_rate_rad_s=1.0, take_control=True)
    t = 0.001
    for k in range(2, 202):  # 200 states, 3 ms apart: 0.6 s of robot time
        if k % 10 == 2:
            ctl.on_teleop(msg)
        t += 0.003
        st = _state(robot, k, t)
        assert ctl.accept(st)
        ctl.step(st)
    v = ctl.teleop.values
    assert v["speed_m_s"] == pytest.approx(0.5) and v["yaw_rate_rad_s"] == pytest.approx(1.0)  # ramps done
    # x_ref integrates the ramped speed over 0.6 s: 0.5 m/s after a 0.25 s ramp at 2 m/s².
    expected = 0.5 * (0.6 - 0.001) - 0.5 * 0.5 * 0.25
    assert ctl.core.x_ref == pytest.approx(expected, abs=0.01)


def test_references_follow_the_estimate_while_the_robot_is_on_its_support(ctl, robot):
    """Held by the simulator's support, the wheels turn without moving the robot: no position or
    heading error may build up to be caught up at release."""
    from whleaper.wire.messages import STATE_SUPPORTED
    _tick(ctl, robot, 1)
    ctl.request_mode(Mode.STAND)
    ctl.request_mode(Mode.SLIDE)
    for k in range(2, 400):
        if k % 20 == 2:
            ctl.on_teleop(Teleop(client_id=1, speed_m_s=0.5, yaw_rate_rad_s=1.0, take_control=True))
        st = _state(robot, k, k * DT)
        st.flags |= STATE_SUPPORTED
        assert ctl.accept(st)
        ctl.step(st)
    est = ctl.last.state
    assert ctl.core.x_ref == pytest.approx(est.x_m, abs=1e-12) and ctl.core.psi_ref == pytest.approx(est.psi_rad, abs=1e-12)
    st = _state(robot, 400, 0.4)  # released: the references integrate the commands again
    assert ctl.accept(st)
    ctl.step(st)
    assert ctl.core.x_ref > ctl.last.state.x_m


def test_the_compiled_command_intake_decodes_and_clamps_as_the_python_path(robot):
    """CommandDecoder (whleaper/control/native/command_decoder.hpp), the robot side's decode and
    clamp of a command in one call, against COMMAND.unpack then clamp_packed: over 300 random
    commands (values far past every limit, signed zeros on the bounds, both enable flags) the same
    flags, state_seq and floats to the bit; every payload that is no valid command (a byte short,
    another version or kind, a NaN, an infinity, a value past 1e300) is left to the Python path,
    which raises its typed error."""
    from whleaper.control import native
    from whleaper.net.transport import command_decoder
    from whleaper.wire.messages import COMMAND, DecodeError, encode_command
    native.load(raise_errors=True)
    bounds = packed_bounds(CommandLimits.for_robot(robot))
    decoder = command_decoder(bounds)
    rng = np.random.default_rng(3)
    for k in range(300):
        parts = [rng.normal(0, 10.0 ** rng.integers(0, 4), 10) for _ in range(5)]
        for part in parts:
            part[rng.random(10) < 0.2] = -0.0
            part[rng.random(10) < 0.1] = 0.0
        payload = encode_command(k, 7 * k, 0.001 * k, *parts, enable=bool(k % 3))
        flags, seq, clamped = decoder.decode(payload)
        want_flags, _seq, _t, floats, (want_seq,) = COMMAND.unpack(payload)
        assert (flags, seq) == (want_flags, want_seq)
        want = np.concatenate(clamp_packed(bounds, floats))
        assert clamped.tobytes() == want.tobytes(), f"command {k}"  # bit for bit, signed zeros included
    good = bytearray(encode_command(1, 1, 0.0, *([np.zeros(10)] * 5)))
    bad = [bytes(good[:-1]), bytes([2]) + bytes(good[1:]), bytes(good[:1]) + bytes([1]) + bytes(good[2:])]
    for value in (np.nan, np.inf, 1e301):
        parts = [np.zeros(10) for _ in range(5)]
        parts[2][4] = value
        bad.append(encode_command(1, 1, 0.0, *parts))
    bad.append(encode_command(1, 1, math.nan, *([np.zeros(10)] * 5)))  # the header's time not finite
    for payload in bad:
        assert decoder.decode(payload) is None
    for k, payload in enumerate(bad):
        if k == 5:  # 1e301 is finite and so is the sum: the Python path takes it, clamped
            continue
        with pytest.raises(DecodeError):
            COMMAND.unpack(payload)
    assert np.concatenate(clamp_packed(bounds, COMMAND.unpack(bad[5])[3]))[24] == bounds[1][24]
