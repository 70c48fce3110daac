"""The benches under bench/ run and print their figures as one JSON line (the timings themselves
are not asserted: the machine is shared; the behaviour behind them is)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.process

BENCH = Path(__file__).resolve().parent.parent / "bench" / "tick.py"


def test_tick_bench_prints_p50_p99_max_as_one_json_line():
    run = subprocess.run([sys.executable, str(BENCH), "--ticks", "400", "--warmup", "20"],
                         capture_output=True, text=True, timeout=300, check=True)
    lines = [line for line in run.stdout.splitlines() if line.strip()]
    assert len(lines) == 1
    figures = json.loads(lines[0])
    tick = figures["tick_us"]
    assert 0.0 < tick["p50"] <= tick["p99"] <= tick["max"]
    assert set(figures["python_stages_p50_us"]) == {"estimate+pendulum", "gain_lookup", "pose_targets", "ik_step", "feedforward"}
    assert figures["held_pose_tick_us"]["p50"] > 0.0 and figures["python_tick_us"]["p50"] > 0.0
    # The turn posture measures the legs (forward kinematics) while it forms, and costs next to
    # nothing while no hard turn is asked.
    assert 0.0 < figures["turn_posture_idle_us"]["p50"] < figures["turn_posture_step_us"]["p50"]
    assert figures["native"]  # the compiled tick builds on this machine


def _bench(name: str, *args: str) -> dict:
    run = subprocess.run([sys.executable, str(BENCH.parent / name), *args], capture_output=True, text=True,
                         timeout=300, check=True)
    lines = [line for line in run.stdout.splitlines() if line.strip()]
    assert len(lines) == 1, run.stdout
    return json.loads(lines[0])


@pytest.mark.slow
def test_stack_benches_print_their_figures_as_one_json_line():
    rpc = _bench("rpc.py", "--queries", "60", "--tls")
    assert 0.0 < rpc["latency_us"]["p50"] <= rpc["latency_us"]["p99"] and rpc["queries_per_s"] > 0
    assert set(rpc["per_query_p50_us"]) == {"pendulum", "fk", "com", "limits", "gains", "ik"}
    for station in ("tcp_client", "tls_client"):  # the same queries through the router, plain and over mutual TLS
        assert set(rpc[station]["per_query_p50_us"]) == set(rpc["per_query_p50_us"]) and rpc[station]["queries_per_s"] > 0
    assert rpc["tls_over_tcp_client"]["p50"] == pytest.approx(rpc["tls_client"]["latency_us"]["p50"]
                                                               / rpc["tcp_client"]["latency_us"]["p50"], abs=0.01)
    assert 0.0 < rpc["ik_new_pose_us"]["p50"] <= rpc["ik_new_pose_us"]["p99"]
    lock = _bench("lockstep.py", "--seconds", "2")
    assert lock["realtime_factor"] > 0.1 and lock["controller_mode_at_end"] == "SLIDE"
    loop = _bench("loop.py", "--seconds", "2", "--tls", "--floor-seconds", "1")
    # Ticks of a 1 kHz clock for 2 s: 2000 alone, fewer on this shared 2-core machine loaded
    # (how many is the benches' figure, not the test's).
    assert loop["ticks"] > 300 and 0.0 <= loop["on_time_ratio"] <= 1.0 and not loop["fell"]
    # the same loop with an operator's station over mutual TLS: it watched and held teleop
    assert loop["tls"]["ticks"] > 300 and not loop["tls"]["fell"] and loop["tls"]["teleop_holder_is_station"]
    assert loop["tls"]["station_telemetry"] > 20 and loop["tls_over_tcp"]["p50"] > 0
    assert loop["latency_us"]["p50"] > 0 and loop["inprocess_latency_us"]["p50"] > 0
    # each process's CPU share (a whole core is 1.0), and the host's on-time floor measured first
    assert set(loop["cpu_share"]) == {"router", "simulator", "controller"} and 0.0 < loop["cpu_share"]["simulator"] < 2.0
    assert 0.0 < loop["floor"]["on_time_floor"] <= 1.0
    assert loop["on_time_minus_floor"] == pytest.approx(loop["on_time_ratio"] - loop["floor"]["on_time_floor"], abs=1e-4)
    bridge = _bench("bridge.py", "--seconds", "2", "--floor-seconds", "1", "--messaging-seconds", "1")
    assert bridge["ticks"] > 300 and 0.0 <= bridge["on_time_ratio"] <= 1.0
    # a frame to each of the 10 motors every tick (the count since start-up: the stand phase too)
    assert bridge["frames_lost"] == 0 and bridge["can_frames_sent"] >= 10 * bridge["ticks"]
    assert bridge["state_reflects_emulator"]["knee_error_rad"] < 0.01
    assert set(bridge["cpu_share"]) == {"router", "bridge", "controller"} and bridge["wire_time"]
    assert {n: b["motors"] for n, b in bridge["buses"].items()} == {"can0": 5, "can1": 5}
    assert 0.0 < bridge["floor"]["on_time_floor"] <= 1.0 and bridge["late_replies"] >= 0
    # the messaging alone in the same run: a period's state and answer of the wire's sizes, 1000 periods
    m = bridge["messaging_floor"]
    assert m["ticks"] == 1000 and (m["state_bytes"], m["command_bytes"]) == (436, 420) and 0.0 <= m["answered"] <= 1.0
    assert 0.0 < m["robot_side_cpu"] < 2.0 and 0.0 < m["round_trip_us"]["p50"] <= m["round_trip_us"]["p99"]
    assert bridge["bridge_cpu_over_messaging"] == pytest.approx(bridge["cpu_share"]["bridge"] / m["robot_side_cpu"], abs=0.01)
    ecat = _bench("bridge.py", "--seconds", "2", "--transport", "ethercat", "--floor-seconds", "0",
                  "--messaging-seconds", "0")
    assert ecat["transport"] == "ethercat" and ecat["frames_lost"] == 0 and ecat["can_frames_sent"] >= 10 * ecat["ticks"] > 3000
    # the emulated slaves and motors run in the bridge's process: their share measured and taken out
    c = ecat["cpu_share"]
    assert 0.0 < c["emulated_ring"] < c["bridge"] and c["bridge_less_emulated_ring"] == pytest.approx(
        c["bridge"] - c["emulated_ring"], abs=0.002)


@pytest.mark.slow
def test_the_soak_bench_drives_the_course_on_a_loop_and_reports_memory_minutes_and_counters():
    """bench/soak.py, 30 s in windows of 10 s, the router SIGKILLed 5 s in: it was restarted as
    the launcher's policy says (a death and a restart), at least one course driven and none
    fallen, each process's memory at the start and end (a process of 100-300 MB that grew by
    less than 5 MB in 30 s; the router, restarted, not compared), a window's ticks at 1 kHz, and
    the counters of both sides."""
    soak = _bench("soak.py", "--seconds", "30", "--minute-s", "10", "--floor-seconds", "1", "--kill-router-at", "5")
    restart = soak["router_restart"]
    assert restart["events"] == ["process_died", "process_restarted"] and 0.0 < restart["restarted_in_s"] < 30.0
    assert restart["minute"] == 1
    assert soak["courses"] >= 1 and soak["falls"] == 0, soak["fall_logs"]
    assert set(soak["memory_mb"]) == {"simulator", "controller"}
    for m in soak["memory_mb"].values():
        assert 50.0 < m["start"] < 500.0 and m["growth"] == pytest.approx(m["end"] - m["start"], abs=0.11)  # rounded to 0.1
        assert m["growth"] < 5.0, soak["memory_mb"]
    assert len(soak["minutes"]) == 3 and all(5000 <= w["ticks"] <= 10_050 for w in soak["minutes"]), soak["minutes"]
    assert soak["worst_minute_minus_floor"] == pytest.approx(
        min(w["on_time_ratio"] for w in soak["minutes"]) - soak["floor"], abs=1e-4)
    assert soak["counters"]["controller"]["decode_errors"] == 0 and soak["counters"]["simulator"]["decode_errors"] == 0


@pytest.mark.slow
def test_the_dashboard_bench_measures_the_loop_with_and_without_the_page_open():
    dash = _bench("dashboard.py", "--seconds", "3")
    assert dash["alone"]["latency_us"]["p50"] > 0 and dash["with_dashboard"]["latency_us"]["p50"] > 0
    # The page's process took every telemetry message zenoh delivered: its backlog never dropped
    # one. The bench's kept_up also asks zenoh to have lost at most 0.5 % on the way; over the 3 s
    # here (200-300 messages) one stall of this shared machine, loaded, can cost a batch of a few
    # at the sender (congestion control "drop"), so the test allows 3 %.
    d = dash["dashboard"]
    assert d["browsers"] == 1 and d["backlog_drops"] == 0 and d["telemetry_received"] >= 0.97 * d["telemetry_seq_span"] > 100, d
    assert dash["dashboard"]["refresh_hz"] > 5 and dash["mode_at_end"] == "SLIDE"


def test_the_stalls_bench_counts_the_gaps_of_a_thread_alone_on_a_cpu():
    """bench/stalls.py: per phase, the gaps nest (over 1 ms within over 0.5 ms within over
    100 µs), the time lost is within the phase, and the longest gap is one of them; the 1 kHz
    periodic thread ticks about once a millisecond."""
    got = _bench("stalls.py", "--seconds", "0.5")
    for phase in ("idle", "busy") if got["other_cpus"] else ("idle",):
        g = got[phase]
        assert 0 <= g["over_1ms"] <= g["over_500us"] <= g["gaps_over_100us"], g
        assert 0.0 <= g["stalled_ms"] <= 500.0 and (g["max_us"] > 100) == (g["gaps_over_100us"] > 0), g
        assert g["involuntary_switches"] >= 0 and g["interrupts"] >= 0, g
    for periodic in got.get("periodic_busy", []):  # a 1 kHz loop for 0.5 s: about 500 ticks
        late = periodic["lateness_us"]
        assert 250 <= periodic["ticks"] <= 501 and 0 <= late["p50"] <= late["p99"] <= late["max"], periodic


@pytest.mark.slow
def test_the_walk_runs_bench_measures_a_sideways_walk_through_the_processes():
    """bench/walk_runs.py plays the sideways scenario through a real stack (one seed here) and
    reports, on one JSON line, how far the robot went: 10 s asked 0.1 m/s to the left, a run that
    did not fall went at least 0.3 m that way (the command makes 0.95 m), at a speed once up to
    speed to the left; its summary is that run's figures."""
    runs = _bench("walk_runs.py", "--scenario", "walk_sideways", "--seeds", "0")
    assert runs["runs"] == 1 and set(runs["per_run"]) == {"0"}
    run = runs["per_run"]["0"]
    if runs["falls"]:
        assert runs["fell_seeds"] == [0] and run["fell"] == 1.0
    else:
        assert run["lateral_m"] >= 0.3 and runs["lateral_m"]["p50"] == round(run["lateral_m"], 3), runs
        # once up to speed, to the left, and a speed, not the 0.5-1.2 m distance (at most 0.147 m/s in 98 runs)
        assert 0.0 < run["lateral_speed_m_s"] <= 0.25 and runs["lateral_speed_m_s"]["p50"] == round(
            run["lateral_speed_m_s"], 3), runs
        assert runs["abs_forward_m_max"] == round(abs(run["forward_m"]), 3)
        assert runs["heading_deg_max"] < 90.0 and run["distance_m"] >= 0.0


def test_the_walk_runs_bench_reads_seed_ranges_and_refuses_bad_ones():
    sys.path.insert(0, str(BENCH.parent))
    from walk_runs import parse_seeds
    assert parse_seeds("0,4,6,80-83") == [0, 4, 6, 80, 81, 82, 83] and parse_seeds("7") == [7]
    for bad in ("0-x", "5-2", "-1", ""):
        with pytest.raises(ValueError, match="seeds"):
            parse_seeds(bad)
    run = subprocess.run([sys.executable, str(BENCH.parent / "walk_runs.py"), "--seeds", "3-1"],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "'3-1' is not a range of non-negative seeds" in run.stderr and not run.stdout


@pytest.mark.slow
def test_the_startup_bench_times_a_first_run_and_a_cached_run_of_up():
    """bench/startup.py: `whleaper up` with an empty compiled-tick cache goes live while the
    compiled tick builds in the background (it does not wait for the compiler), and both kinds of
    run report a live time; the figures themselves are the bench's."""
    got = _bench("startup.py", "--runs", "1")
    assert got["first_run_built_in_background"] is True, got
    for kind in ("first_run_live_s", "cached_run_live_s"):
        s = got[kind]
        assert 0.0 < s["min"] <= s["median"] <= s["max"] < 120.0, got


@pytest.mark.slow
def test_the_scenario_bench_runs_a_scenario_through_up_and_reports_its_checks():
    """bench/scenario_runs.py plays a scenario through `whleaper up --scenario` and reports it
    passed, with its checks' figures (the twist yaws the base at least 4° each way)."""
    got = _bench("scenario_runs.py", "--only", "twist")
    assert got["scenarios"] == 1 and got["passed"] == 1, got
    figures = got["results"]["twist"]["figures"]
    yaw_max = [v for k, v in figures.items() if k.startswith("yaw_max_deg")]
    assert yaw_max and yaw_max[0] >= 4.0, figures


@pytest.mark.slow
def test_the_hard_cases_bench_runs_seeded_scenarios_on_one_stack_and_against_the_paper_lqr():
    """bench/beyond.py plays a push of Δv 2 m/s over seeds on one noisy lockstep stack: held as
    built (peak tilt under the 34° fall threshold, stopped within 1.5 m), a fall for the paper's
    controller in the same run."""
    got = _bench("beyond.py", "--seeds", "1", "--only", "push_forward", "--compare")
    row, paper = got["rows"]["push_forward"], got["paper_lqr"]["push_forward"]
    assert row["runs"] == 1 and row["falls"] == 0 and row["passed"] == 1, row
    assert row["peak_tilt_deg"]["max"] < 34.0 and row["distance_m"]["max"] < 1.5, row
    assert paper["falls"] == 1, paper
