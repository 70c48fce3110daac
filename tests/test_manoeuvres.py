"""Manoeuvres as units: their profiles start and end at rest, their parameters are checked, the
runner blends a stopped one out, the controller refuses one that needs a locked joint; the
scenario metrics and checks that judge them."""

import math

import numpy as np
import pytest

from whleaper.analysis.scenario import Check, Run, parse_checks
from whleaper.control.ik import PoseCommand
from whleaper.errors import InvalidInputError, UnknownJointError
from whleaper.model.robot import nominal_joint_positions
from whleaper.modes.controller import Controller
from whleaper.modes.manoeuvres import (
    BLEND_S,
    ManoeuvreRunner,
    ObstacleAvoidance,
    SkateTurn,
    Squat,
    Twist,
    make_manoeuvre,
    twist_profile,
)
from whleaper.wire.messages import TELEMETRY_FALLEN, Mode, State

DT = 1e-3


def _integrate(m, field, values, dt=1e-3):
    return sum(m.offsets(k * dt, values).get(field, 0.0) * dt for k in range(int(m.duration_s / dt) + 1))


def test_twist_profile_peaks_plus_and_minus_one_and_starts_and_ends_at_rest():
    assert twist_profile(0.0) == (0.0, 0.0) and twist_profile(1.0) == (0.0, 0.0)
    assert twist_profile(1 / 3)[0] == pytest.approx(1.0) and twist_profile(2 / 3)[0] == pytest.approx(-1.0)
    u = np.linspace(0.0, 1.0, 2001)
    values = np.array([twist_profile(x)[0] for x in u])
    assert values.max() == pytest.approx(1.0, abs=1e-5) and values.min() == pytest.approx(-1.0, abs=1e-5)
    rates = np.array([twist_profile(x)[1] for x in u])
    assert np.allclose(np.gradient(values, u)[5:-5], rates[5:-5], atol=1e-3)  # the rate is the derivative
    assert abs(twist_profile(1e-3)[1]) < 1e-3 and abs(twist_profile(1 - 1e-3)[1]) < 1e-3


def test_twist_by_wheels_turns_the_heading_reference_through_the_same_angles():
    hips, wheels = Twist(4.5, 0.9), Twist(4.5, 0.9, by="wheels")
    assert hips.needs == ("hip_yaw",) and wheels.needs == ()
    heading, dt = 0.0, 1e-4
    for k in range(int(0.9 / dt)):
        heading += wheels.offsets(k * dt, {})["yaw_rate_rad_s"] * dt
        if k * dt == pytest.approx(0.3, abs=dt / 2):
            assert heading == pytest.approx(math.radians(4.5), rel=1e-2)
            assert hips.offsets(k * dt, {})["twist_rad"] == pytest.approx(heading, rel=1e-2)
    assert abs(heading) < 1e-4


def test_obstacle_avoidance_toes_each_wheel_along_its_path_and_ends_closed():
    m = ObstacleAvoidance(split_m=0.2, ramp_s=4.0, hold_s=1.0)
    v = {"speed_m_s": 0.5}
    mid = m.offsets(2.0, v)  # mid-ramp: wheels moving apart at 0.5 * 0.2 * 1.5 / 4 m/s each
    assert mid["split_m"] == pytest.approx(0.1)
    assert mid["toe_rad"] == pytest.approx(math.atan(0.5 * 0.2 * 1.5 / 4.0 / 0.5))
    assert m.offsets(4.5, v) == {"split_m": pytest.approx(0.2), "toe_rad": 0.0}
    assert m.offsets(7.0, v)["toe_rad"] < 0.0  # closing: toe-in
    assert m.offsets(m.duration_s, v)["split_m"] == pytest.approx(0.0)
    assert "toe_rad" not in m.offsets(2.0, {"speed_m_s": 0.0})  # in place no heading helps
    fast = ObstacleAvoidance(split_m=0.2, ramp_s=0.5).offsets(0.25, v)
    assert fast["toe_rad"] == pytest.approx(math.radians(4.5))  # at most the hip-yaw margin


def test_skate_turn_needs_speed_and_turns_through_its_angle_on_its_radius():
    with pytest.raises(InvalidInputError, match="forward speed"):
        SkateTurn().start({"speed_m_s": 0.0})
    m = SkateTurn(angle_deg=90.0, radius_m=0.7).start({"speed_m_s": 0.5})
    assert math.degrees(_integrate(m, "yaw_rate_rad_s", {})) == pytest.approx(90.0, abs=0.2)
    full = m.offsets(0.5 * m.duration_s, {})
    assert full["yaw_rate_rad_s"] == pytest.approx(0.5 / 0.7)
    assert full["heading_rad"] > 0.0 and full["roll_rad"] < 0.0  # steered and leaning into a left turn


def test_squat_visits_both_heights_and_returns():
    m = Squat(low_m=0.36, high_m=0.56, move_s=0.8, hold_s=1.0)
    v = {"height_m": 0.52}
    assert 0.52 + m.offsets(1.2, v)["height_m"] == pytest.approx(0.36)
    assert 0.52 + m.offsets(3.0, v)["height_m"] == pytest.approx(0.56)
    assert m.offsets(m.duration_s, v)["height_m"] == pytest.approx(0.0)


def test_parameters_are_checked_by_name_and_type():
    with pytest.raises(InvalidInputError, match="expected one of"):
        make_manoeuvre("moonwalk")
    with pytest.raises(InvalidInputError, match="unknown parameter"):
        make_manoeuvre("twist", amplitude=4.0)
    with pytest.raises(InvalidInputError, match="finite number"):
        make_manoeuvre("twist", amplitude_deg=float("nan"))
    with pytest.raises(InvalidInputError, match="hip-yaw range"):
        make_manoeuvre("twist", amplitude_deg=9.0).start({})
    assert make_manoeuvre("twist", amplitude_deg=4, by="wheels") == Twist(4, by="wheels")


def test_runner_blends_a_stopped_manoeuvre_out_continuously_and_runs_one_at_a_time():
    r = ManoeuvreRunner()
    r.start(Twist(4.5, 2.0), 10.0, {})
    with pytest.raises(InvalidInputError, match="running"):
        r.start(Twist(), 10.1, {})
    before = r.offsets(10.5, {})["twist_rad"]
    r.stop(10.5, {})
    assert r.offsets(10.5, {})["twist_rad"] == pytest.approx(before)  # no jump at the stop
    assert 0.0 < r.offsets(10.5 + 0.5 * BLEND_S, {})["twist_rad"] < before
    assert r.offsets(10.5 + BLEND_S + 1e-6, {}) is None and r.active is None
    with pytest.raises(InvalidInputError, match="needs hip_yaw"):
        r.start(Twist(), 11.0, {}, locked=("hip_yaw",))


def _state(robot, seq, t):
    q = nominal_joint_positions(robot)
    z = np.zeros(10)
    return State(seq, t, 1, np.array([1.0, 0, 0, 0]), np.zeros(3), np.array([0, 0, 9.81]), q, z, z,
                 np.full(10, 25.0), (0,) * 10)


@pytest.mark.slow
def test_controller_runs_manoeuvres_only_in_slide_and_plans_without_locked_joints(robot):
    ctl = Controller(robot)
    st = _state(robot, 1, DT)
    ctl.accept(st)
    ctl.step(st)
    with pytest.raises(InvalidInputError, match="run in SLIDE"):
        ctl.start_manoeuvre(Twist())
    with pytest.raises(UnknownJointError):
        ctl.lock(["knee"])
    assert ctl.lock(["hip_yaw"]) == ("hip_yaw",)
    assert ctl.request_mode(Mode.STAND)[0] and ctl.request_mode(Mode.SLIDE)[0]
    with pytest.raises(InvalidInputError, match="not while balancing"):
        ctl.lock([])
    with pytest.raises(InvalidInputError, match="needs hip_yaw"):
        ctl.start_manoeuvre(Twist())
    # The locked IK keeps hip yaw where the posture has it, whatever the pose asks.
    yaw = [i for i, n in enumerate(robot.joint_names) if n.endswith("hip_yaw")]
    leg_yaw = [list(ctl.core._leg_idx).index(i) for i in yaw]
    for _ in range(20):
        q = ctl.core.step_ik(PoseCommand(base_twist_rad=0.07))
    assert np.abs(q[leg_yaw] - ctl.core.ik.posture[leg_yaw]).max() < 1e-9
    ctl.damp("test")
    ctl.lock([])
    for _ in range(20):
        q = ctl.core.step_ik(PoseCommand(base_twist_rad=0.07))
    assert np.abs(q[leg_yaw]).min() > math.radians(3.0)  # free again: the twist uses it


@pytest.mark.slow
def test_on_a_slope_the_wheels_add_the_torque_that_holds_the_robot_and_the_pendulum_leans_uphill(robot):
    from whleaper.control import wip
    from whleaper.control.core import BalanceCore
    q = nominal_joint_positions(robot)
    level, slope = BalanceCore(robot), BalanceCore(robot)
    slope.set_slope(math.radians(15.0))
    with pytest.raises(InvalidInputError, match="30"):
        slope.set_slope(math.radians(40.0))
    for core in (level, slope):
        for k in range(3):
            out = core.tick(k * DT, np.array([1.0, 0, 0, 0]), np.zeros(3), q, np.zeros(10), PoseCommand())
        core.out = out
    p = wip.WipParameters.from_pendulum(level.out.state.pendulum)
    x_eq, torque = wip.equilibrium(p, math.radians(15.0))
    assert torque == pytest.approx((p.m_w + p.m_p) * 9.81 * math.sin(math.radians(15.0)) * p.R)
    assert slope.out.gain.theta_eq_rad == pytest.approx(x_eq[2]) and x_eq[2] > 0.05  # leans uphill
    extra = sum(slope.out.wheel_torque_nm) - sum(level.out.wheel_torque_nm)
    assert extra == pytest.approx(torque + level.out.gain.k_forward[2] * x_eq[2], rel=1e-6)


def test_a_twist_on_the_hips_feeds_its_reaction_forward_to_the_wheels(robot):
    """The base's angular acceleration on the hip-yaw joints reacts on the legs; the wheels' torque
    difference cancels it: (M_r − M_l) d / (2R) = I ψ̈, I the base and hip-roll links' yaw inertia."""
    from whleaper.modes.controller import _twist_inertia
    ctl = Controller(robot)
    k = 0
    for k in range(1, 4):
        st = _state(robot, k, k * DT)
        ctl.accept(st)
        ctl.step(st)
        if k == 1:
            assert ctl.request_mode(Mode.STAND)[0] and ctl.request_mode(Mode.SLIDE)[0]
    twist = ctl.start_manoeuvre(Twist(4.5, 0.9))
    assert 0.08 < _twist_inertia(robot) < 0.1  # base 0.071 + two hip-roll links at 0.12 m
    for k in range(4, 54):  # 50 ms in: the base accelerating
        st = _state(robot, k, k * DT)
        ctl.accept(st)
        ctl.step(st)
    acc = twist.offsets(ctl.t_s - ctl.manoeuvre.t0, ctl.teleop.values)["twist_acc_rad_s2"]
    assert acc > 1.0
    track = abs(float(robot.hip_centers["left"][1] - robot.hip_centers["right"][1]))
    assert ctl.core.yaw_torque_ff_nm == pytest.approx(_twist_inertia(robot) * acc * 2 * robot.wheel_radius_m / track)


def _truth(t, x=0.0, yaw=0.0, track=0.24):
    return {"t_s": t, "base_position_m": [x, 0, 0.5], "base_rpy_rad": [0, 0, yaw], "base_angular_velocity_rad_s": [0, 0, 0],
            "forward_speed_m_s": 0.0, "wheel_centre_m": [x, 0, 0.09],
            "wheel_centres_m": [[x, 0.5 * track, 0.09], [x, -0.5 * track, 0.09]],
            "wheel_contacts_m": [[x, 0.5 * track, 0], [x, -0.5 * track, 0]], "obstacle_contacts": 0, "q_rad": [0.0] * 10}


def _tel(t, fallen=False, speed=0.0, yaw_rate=0.0, mode=Mode.SLIDE):
    return {"t_s": t, "flags": TELEMETRY_FALLEN if fallen else 0, "speed_command": np.array([speed, yaw_rate]),
            "mode": mode}


def test_scenario_metrics_measure_the_recorded_run():
    truth = [_truth(10 + 0.01 * k, x=0.005 * k, yaw=math.radians(0.1 * k), track=0.24 + 0.001 * min(k, 50))
             for k in range(101)]
    tel = [_tel(10 + 0.01 * k, speed=0.5) for k in range(101)]
    run = Run(truth, tel, 10.0)
    assert run.metric("yaw_max_deg") == pytest.approx(10.0)
    assert run.metric("yaw_end_deg", 0.0, 0.5) == pytest.approx(5.0)
    assert run.metric("track_gain_m") == pytest.approx(0.05)
    assert run.metric("wheel_travel_m") == pytest.approx(50 * math.hypot(0.005, 0.0005) + 50 * 0.005)
    assert run.metric("path_error_m") == pytest.approx(0.0, abs=1e-9)  # went where 0.5 m/s for 1 s leads
    # 0.5 m/s along x, whichever way the base points (it turns 0.1° a step)
    assert run.metric("ground_speed_m_s", 0.5, 1.0) == pytest.approx(0.5)
    # sideways of the window's first heading: the base turns 0.1° a step, so at 0.5 s it heads 5°
    # left of x, and the 0.5 m/s along x goes sin 5° of it to the right of that heading (negative)
    assert run.metric("lateral_speed_m_s", 0.5, 1.0) == pytest.approx(-0.5 * math.sin(math.radians(5.0)))
    assert run.metric("fell") == 0.0
    # A fall flag still set from an earlier run is no fall; one that rises is.
    assert Run(truth, [_tel(10.0, fallen=True), _tel(10.5)], 10.0).metric("fell") == 0.0
    assert Run(truth, [_tel(10.0), _tel(10.5, fallen=True)], 10.0).metric("fell") == 1.0
    assert Run(truth, [_tel(9.9, mode=Mode.STAND), _tel(10.0), _tel(10.5, mode=Mode.DAMP)], 9.9).metric("fell") == 1.0
    assert Run(truth, [_tel(10.0), _tel(10.5, mode=Mode.DAMP)], 10.0).metric("fell") == 0.0  # an earlier run's SLIDE
    ok, value = Check("drift_m", max=0.4).evaluate(run)
    assert not ok and value == pytest.approx(0.5)
    with pytest.raises(InvalidInputError, match="metric"):
        parse_checks({"check": [{"metric": "speed_of_light", "max": 1}]})
    with pytest.raises(InvalidInputError, match="min, max"):
        parse_checks({"check": [{"metric": "fell"}]})


def test_a_recording_that_misses_a_stream_for_half_a_second_has_a_gap_where_it_missed_it():
    # 100 Hz truth with no sample from 2.3 s to 12.5 s of the script; telemetry whole, to 14 s.
    truth = [_truth(10 + 0.01 * k) for k in range(1401) if not 230 < k < 1250]
    tel = [_tel(10 + 0.01 * k) for k in range(1401)]
    gaps = Run(truth, tel, 10.0).gaps(0.5, end_t=14.0)
    assert [(w, round(start, 2), round(length, 2)) for w, start, length in gaps] == [("truth", 2.3, 10.2)]
    # A stream that stops for good is a gap to the end; one that never starts, from the start.
    stopped = Run(truth[:100], tel, 10.0).gaps(0.5, end_t=14.0)
    assert [(w, round(start, 2), round(length, 2)) for w, start, length in stopped] == [("truth", 0.99, 13.01)]
    assert [w for w, *_ in Run([], tel, 10.0).gaps(0.5, end_t=14.0)] == ["truth"]
    # 100 Hz samples, 20 of them lost in a row (0.21 s), are not a gap.
    full = [_truth(10 + 0.01 * k) for k in range(1401)]
    assert Run([s for k, s in enumerate(full) if not 50 < k < 71], tel, 10.0).gaps(0.5, end_t=14.0) == []


def test_jump_phases_follow_time_leg_length_and_the_touchdown_jolt(robot):
    from whleaper.modes.jump import Jump, JumpPhase, JumpPoses, JumpSettings
    s = JumpSettings()
    poses = JumpPoses(robot, s)
    lengths = {k: float(poses.leg_lengths(q).mean()) for k, q in poses.q.items()}
    assert lengths["tuck"] < lengths["crouch"] < lengths["landing"] < lengths["takeoff"] < lengths["extended"]
    for q in poses.q.values():  # every pose inside the joint ranges
        assert (q >= robot.lower_rad - 1e-9).all() and (q <= robot.upper_rad + 1e-9).all()
    wheels = [robot.legs[side].wheel_idx for side in robot.legs]
    still, rest, free_fall = np.zeros(10), np.array([0.0, 0.0, 9.81]), np.array([0.0, 0.0, 0.3])
    jump = Jump(poses, 10.0, 0.52)
    assert jump.crouch_height(10.0) == pytest.approx(0.52) and jump.crouch_height(10.0 + s.crouch_s) == pytest.approx(0.38)
    assert jump.advance(10.2, poses.q["crouch"], still, rest, wheels) is None and jump.phase == JumpPhase.CROUCH
    jump.advance(10.0 + s.crouch_s + 1e-6, poses.q["crouch"], still, rest, wheels)
    assert jump.phase == JumpPhase.PUSH
    jump.advance(10.5, poses.q["crouch"], still, rest, wheels)  # legs still short: pushing
    assert jump.phase == JumpPhase.PUSH
    jump.advance(10.55, poses.q["extended"], still, rest, wheels)  # extended: take-off
    assert jump.phase == JumpPhase.FLIGHT and jump.takeoff_t == 10.55
    assert jump.flight_pose() is poses.q["tuck"]
    # A jolt while the legs still tuck is their own motion, not the ground.
    assert jump.advance(10.6, poses.q["tuck"], still, 3 * rest, wheels) is None
    assert jump.advance(10.55 + s.tuck_s + s.reach_s + 0.01, poses.q["landing"], still, free_fall, wheels) is None
    assert jump.flight_pose() is poses.q["landing"]
    t = 10.55 + s.tuck_s + s.reach_s + 0.05
    assert jump.advance(t, poses.q["landing"], still, 2 * rest, wheels) == "touchdown" and jump.phase == JumpPhase.LAND
    assert jump.land_height(t, 0.52) == pytest.approx(s.landing_height_m)
    assert jump.advance(t + s.land_s, poses.q["landing"], still, rest, wheels) == "landed"
    never = Jump(poses, 0.0, 0.52)
    never.phase, never.phase_t0 = JumpPhase.FLIGHT, 0.0
    assert never.advance(s.flight_max_s, poses.q["landing"], still, free_fall, wheels) == "timeout"
