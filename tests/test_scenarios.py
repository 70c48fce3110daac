"""The manoeuvres of the paper, run as scenarios over the real processes (simulator and controller
over zenoh, lockstep so the physics does not depend on the machine's load; the script's commands
still reach the controller on a tick that varies by a few ms), each judged by its own pass checks on the
simulator's ground truth; and the locked-joint variants, which must fail where the paper says a
robot with fewer hip DOF cannot do the manoeuvre."""


import pytest

from whleaper.net.processes import TEST_IMU_NOISE, Stack
from whleaper.resources import SCENARIOS_DIR

pytestmark = pytest.mark.process

SCENARIOS = SCENARIOS_DIR


@pytest.fixture(scope="module")
def stack():
    with Stack(timing="lockstep") as s:
        yield s


def run_scenario(stack, name: str, *extra: str, timeout_s: float = 240.0) -> tuple[int, dict, str]:
    """Plays scenarios/NAME.toml through the scripted teleop client; returns its exit code, the
    figures it printed ({check: value}) and its output."""
    code, figures, text = stack.play_scenario(SCENARIOS / f"{name}.toml", *extra, timeout_s=timeout_s)
    assert figures is not None, f"no figures printed:\n{text[-3000:]}"
    return code, figures, text


def figure(figures: dict, metric: str) -> float:
    (value,) = [v for k, v in figures.items() if k.split(" ")[0] == metric]
    return value


def test_twist_yaws_the_base_4_degrees_each_way_and_back_within_a_second_on_the_hips(stack):
    code, fig, out = run_scenario(stack, "twist")
    assert code == 0, out
    assert figure(fig, "yaw_max_deg") >= 4.0 and figure(fig, "yaw_min_deg") <= -4.0
    assert abs(figure(fig, "yaw_end_deg")) <= 1.0 and figure(fig, "wheel_travel_m") < 0.05


def test_twist_with_hip_yaw_locked_is_refused_and_the_base_does_not_yaw(stack):
    code, fig, out = run_scenario(stack, "twist", "--lock", "hip_yaw")
    assert code == 1 and "twist needs hip_yaw, which this robot has locked" in out, out
    assert figure(fig, "fell") == 0.0 and figure(fig, "yaw_max_deg") < 1.0
    # The script locked the simulated joints too, not only told the controller (a lock request
    # with a misnamed field once left the simulator's robot whole): both hip yaws still at zero.
    from whleaper.model.robot import load_whleaper
    from whleaper.net.client import RpcError, StackClient
    with StackClient(stack.robot_id, [stack.connect]) as client:
        truth = client.sim("status")["truth"]
        assert truth["locked"] == ["hip_yaw"], truth["locked"]
        names = load_whleaper().joint_names
        yaws = [truth["q_rad"][names.index(f"{side}_hip_yaw")] for side in ("left", "right")]
        assert max(abs(a) for a in yaws) < 1e-3, yaws
        with pytest.raises(RpcError, match=r"InvalidInputError: lock: unknown fields \['kinds'\]"):
            client.sim("lock", kinds=["hip_yaw"])  # the old misnamed field: refused, not an unlock


def test_obstacle_avoidance_spreads_the_wheels_either_side_of_the_box_and_closes_them(stack):
    code, fig, out = run_scenario(stack, "obstacle_avoidance")
    assert code == 0, out
    assert figure(fig, "track_gain_m") >= 0.15 and abs(figure(fig, "track_end_gain_m")) <= 0.02
    assert figure(fig, "obstacle_contacts") == 0 and figure(fig, "max_x_m") > 3.5  # past the box at 2.6 m
    assert figure(fig, "joint_limit_excess_rad") <= 0.002


def test_obstacle_avoidance_with_hip_roll_locked_runs_into_the_box(stack):
    code, fig, out = run_scenario(stack, "obstacle_avoidance", "--lock", "hip_roll")
    assert code == 1 and "obstacle_avoidance needs hip_roll" in out, out
    assert figure(fig, "track_gain_m") < 0.02 and figure(fig, "obstacle_contacts") > 0
    # The wheel hits the box: it stops the robot short of it, or (when the impact lifts the
    # wheel over, which a few ms of command timing decides) the robot falls.
    assert figure(fig, "max_x_m") < 3.0 or figure(fig, "fell") == 1.0, fig


def test_skate_turn_turns_90_degrees_at_half_a_metre_per_second_inside_a_metre(stack):
    code, fig, out = run_scenario(stack, "skate_turn")
    assert code == 0, out
    assert 85.0 <= figure(fig, "yaw_end_deg") <= 95.0 and figure(fig, "turn_radius_m") < 1.0


def test_knee_swing_alternates_the_knees_for_5_s_while_sliding(stack):
    code, fig, out = run_scenario(stack, "knee_swing")
    assert code == 0, out
    assert figure(fig, "knee_difference_deg") >= 5.0 and figure(fig, "distance_m") >= 1.5


def test_s_path_of_two_1_m_arcs_ends_within_15_cm_of_the_script(stack):
    code, fig, out = run_scenario(stack, "s_path")
    assert code == 0, out
    assert figure(fig, "path_error_m") <= 0.15 and 80.0 <= figure(fig, "yaw_max_deg") <= 100.0


def test_squat_at_1_m_s_goes_down_to_036_and_up_to_056_without_a_fall(stack):
    code, fig, out = run_scenario(stack, "squat")
    assert code == 0, out
    assert figure(fig, "base_z_min_m") <= 0.38 and figure(fig, "base_z_max_m") >= 0.54


def test_every_scenario_file_parses_has_checks_and_sets_up_what_an_earlier_run_may_have_changed():
    """Scenarios share a stack (here and in the experiments): each resets the terrain, the robot,
    the joint locks and the controller's slope in its first entry."""
    from whleaper.analysis.timeline import load_timeline
    for path in SCENARIOS.glob("*.toml"):
        timeline = load_timeline(path)
        if path.stem == "course":
            continue
        first = timeline.entries[0]
        assert timeline.checks and first.t == 0.0, path
        assert {r["op"] for r in first.sim} >= {"terrain", "reset"}, path
        assert first.lock is not None and "slope_deg" in (first.controller or {}), path


def test_slope_of_15_degrees_holds_within_10_cm_for_10_s_and_drives_up_and_down(stack):
    code, fig, out = run_scenario(stack, "slope")
    assert code == 0, out
    assert figure(fig, "drift_m") < 0.1 and figure(fig, "max_x_m") >= 1.0
    assert figure(fig, "path_error_m") <= 0.15


def test_jump_in_place_clears_the_ground_by_15_cm_lands_and_balances_again(stack):
    code, fig, out = run_scenario(stack, "jump")
    assert code == 0, out
    assert figure(fig, "wheel_clearance_m") >= 0.15 and figure(fig, "drift_m") < 0.5


@pytest.mark.slow
def test_crossing_a_010_m_barrier_at_half_a_metre_per_second_succeeds_in_9_of_10_seeded_runs():
    """Ten runs with IMU noise (gyro 0.005 rad/s, accelerometer 0.05 m/s² std), each seeded."""
    passed, figures = 0, []
    with Stack(timing="lockstep", sim_args=list(TEST_IMU_NOISE)) as noisy:
        for seed in range(10):
            code, fig, out = run_scenario(noisy, "barrier", "--seed", str(seed))
            passed += code == 0
            figures.append((seed, code, fig))
    assert passed >= 9, figures


def test_a_push_of_2_m_s_forward_is_held_stopped_within_15_m_through_the_processes(stack):
    """The push recovery through the processes (docs/control.md); ten seeds in bench/beyond.py."""
    code, fig, out = run_scenario(stack, "push_forward")
    assert code == 0, out
    assert figure(fig, "fell") == 0 and figure(fig, "peak_tilt_deg") < 34.0 and figure(fig, "distance_m") < 1.5


def test_top_speed_of_3_m_s_and_a_stop_and_a_spin_at_4_rad_s_stand_within_the_envelope(stack):
    for name in ("top_speed", "spin"):
        code, fig, out = run_scenario(stack, name)
        assert code == 0, out
        assert figure(fig, "limited") == 0 and figure(fig, "peak_tilt_deg") < 25.0, (name, fig)


def test_a_turn_at_2_m_s_asking_2_rad_s_is_held_on_the_turn_posture_through_the_processes(stack):
    """Limited (the telemetry's flag, over the wire) while the turn posture forms, then the 2 rad/s
    asked on a 1 m radius, and the legs back together after it."""
    code, fig, out = run_scenario(stack, "fast_turn")
    assert code == 0, out
    assert figure(fig, "limited") == 1 and figure(fig, "fell") == 0
    assert figure(fig, "max_yaw_rate_rad_s") >= 1.9 and figure(fig, "turn_radius_m") <= 1.1
    assert figure(fig, "track_gain_m") >= 0.2 and abs(figure(fig, "track_end_gain_m")) <= 0.02


def test_a_sideways_push_of_1_m_s_and_a_005_m_curb_at_1_m_s_are_held_through_the_processes(stack):
    """The sideways recovery (legs spread, base lowered) and the crouch at a curb (docs/control.md)."""
    code, fig, out = run_scenario(stack, "push_sideways")
    assert code == 0, out
    assert figure(fig, "fell") == 0 and figure(fig, "peak_tilt_deg") < 34.0
    code, fig, out = run_scenario(stack, "curb")
    assert code == 0, out
    assert figure(fig, "min_x_m") >= 1.7


def test_a_010_m_curb_at_1_m_s_is_hopped_on_the_move_and_the_robot_drives_on_on_top(stack):
    """JUMP asked about 0.85 m before the edge at 1 m/s: it lands on the curb (the hips 0.10 m
    higher than on the ground) and balances on."""
    code, fig, out = run_scenario(stack, "curb_hop")
    assert code == 0, out
    assert figure(fig, "fell") == 0 and figure(fig, "base_z_min_m") >= 0.58 and figure(fig, "min_x_m") >= 2.2
