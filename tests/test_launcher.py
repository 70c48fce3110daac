"""The commands a user types: `whleaper up` runs the stack and the demo course and shuts down
cleanly (Ctrl-C too), exits non-zero when a child dies; `whleaper query` asks the RPC."""

import json
import math
import os
import signal
import subprocess
import sys
import time
import uuid

import pytest
from conftest import wait_until

from whleaper.net.processes import Stack, free_port

pytestmark = pytest.mark.process


def _whleaper(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "whleaper.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kw)


def _pids(robot_id: str) -> list[int]:
    out = subprocess.run(["pgrep", "-f", "--", f"--robot-id {robot_id}"], capture_output=True, text=True).stdout
    return [int(p) for p in out.split() if int(p) != os.getpid()]


def _wait_line(proc, text: str, timeout_s: float) -> list[str]:
    lines, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            return lines
    raise AssertionError(f"{text!r} not printed:\n{''.join(lines[-30:])}")


def _assert_course_driven(out: str, robot_id: str) -> None:
    """The demo course ended where it goes (2 m forward, a quarter turn left, 2 m back: x 2 m,
    y -2 m, heading 90°) within 10 cm and 5°, and no process of the robot is left."""
    summary = next(line for line in out.splitlines() if line.startswith("[up] robot at"))
    x = float(summary.split("x ")[1].split(" m")[0])
    y = float(summary.split("y ")[1].split(" m")[0])
    heading = float(summary.split("heading ")[1].split("°")[0])
    assert math.hypot(x - 2.0, y + 2.0) < 0.1 and abs(heading - 90.0) < 5.0, out
    assert _pids(robot_id) == []


def test_up_drives_the_demo_course_and_stops_every_process():
    """The README's main job, in lockstep (deterministic). Real time on this shared 2-core machine
    depends on what else runs: a stall can end the course a metre short, so the real-time
    course is a demo here, not a test (the skipped-tick tracking it relies on is tested in
    test_controller)."""
    robot_id = f"up-{uuid.uuid4().hex[:6]}"
    proc = _whleaper("up", "--timing", "lockstep", "--port", str(free_port()), "--robot-id", robot_id)
    try:
        out, _ = proc.communicate(timeout=180)
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    assert "stack live" in out and "t= 10.50 s  backward" in out and "'drive course' done" in out
    _assert_course_driven(out, robot_id)


@pytest.mark.slow
def test_a_first_run_drives_the_course_on_the_python_tick_while_the_compiled_tick_builds(tmp_path):
    """A fresh machine: no compiled balance tick in the cache. `whleaper up` does not wait for the
    compiler: it starts the build in the background, and the stack goes live at once and drives
    the whole course on the Python tick (lockstep: the same course, the same end point). The
    build was still under way when the stack went live; it is stopped at the end."""
    from whleaper.control import native
    cache = tmp_path / "cache"
    robot_id = f"up-{uuid.uuid4().hex[:6]}"
    proc = _whleaper("up", "--timing", "lockstep", "--port", str(free_port()), "--robot-id", robot_id,
                     env={**os.environ, "WHLEAPER_NATIVE_CACHE": str(cache)})
    try:
        lines = _wait_line(proc, "stack live", 120)
        assert native.building(cache), (list(cache.iterdir()) if cache.exists() else "no cache folder", "".join(lines))
        out, _ = proc.communicate(timeout=300)
        out = "".join(lines) + out
    finally:
        proc.kill()
        native.stop_background_build(cache)
    assert "building in the background" in out and "this run uses the Python tick" in out, out
    assert "balance tick in Python" in out, out  # the controller said which tick it runs
    assert proc.returncode == 0, out
    _assert_course_driven(out, robot_id)


def _sigint_ignored():
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def test_ctrl_c_shuts_the_stack_down_cleanly_and_a_dead_child_fails_the_launcher():
    """Started with SIGINT ignored, as a shell without job control starts a background command
    (`whleaper up &` in a script): SIGINT still shuts it down."""
    robot_id = f"up-{uuid.uuid4().hex[:6]}"
    proc = _whleaper("up", "--no-teleop", "--port", str(free_port()), "--robot-id", robot_id,
                     preexec_fn=_sigint_ignored)
    try:
        _wait_line(proc, "stack live", 90)
        assert len(_pids(robot_id)) >= 2
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, out
        assert "interrupted: shutting down" in out and "simulator 0" in out and "controller 0" in out
        assert _pids(robot_id) == []
    finally:
        proc.kill()
    robot_id = f"up-{uuid.uuid4().hex[:6]}"
    proc = _whleaper("up", "--no-teleop", "--port", str(free_port()), "--robot-id", robot_id)
    try:
        _wait_line(proc, "stack live", 90)
        sim = [p for p in _pids(robot_id) if "services.simulator" in open(f"/proc/{p}/cmdline").read()]
        os.kill(sim[0], signal.SIGKILL)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 1 and "simulator died" in out
        assert _pids(robot_id) == []
    finally:
        proc.kill()


@pytest.fixture(scope="module")
def controller_only():
    with Stack(simulator=False) as stack:
        yield stack


def test_query_tool_prints_the_pendulum_and_ik_and_reports_errors(controller_only, robot):
    from whleaper.control.pendulum import equivalent_pendulum
    from whleaper.model.robot import nominal_joint_positions
    common = ["--robot-id", controller_only.robot_id, "--connect", controller_only.connect]
    out = subprocess.run([sys.executable, "-m", "whleaper.cli", "query", "pendulum", "--json", *common],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["l_p"] == pytest.approx(equivalent_pendulum(robot, nominal_joint_positions(robot)).l_p)
    out = subprocess.run([sys.executable, "-m", "whleaper.cli", "query", "ik", "--height", "0.40", "--split", "0.06", *common],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "left  reachable True" in out.stdout and "left_knee" in out.stdout
    out = subprocess.run([sys.executable, "-m", "whleaper.cli", "query", "pendulum", "--joint", "left_elbow=1", *common],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1 and "UnknownJointError" in out.stderr
    out = subprocess.run([sys.executable, "-m", "whleaper.cli", "query", "com", "--robot-id", "nobody", "--connect",
                          controller_only.connect, "--timeout", "1"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "no controller answered" in out.stderr


def test_teleop_without_a_gamepad_says_what_to_check_and_exits_2():
    out = subprocess.run([sys.executable, "-m", "whleaper.cli", "teleop", "--gamepad", "--robot-id", "nobody",
                          "--connect", f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "SDL_JOYSTICK_DEVICE": "/nonexistent"})
    assert out.returncode == 2, out.stderr
    assert "no gamepad found" in out.stderr and "--keyboard" in out.stderr and "Traceback" not in out.stderr


def test_up_runs_the_stack_on_the_emulated_hardware_and_the_motors_wait_for_an_explicit_enable():
    robot_id, port = f"hw-{uuid.uuid4().hex[:6]}", free_port()
    proc = _whleaper("up", "--robot", "emulated-hardware", "--port", str(port), "--robot-id", robot_id)
    try:
        lines = _wait_line(proc, "stack live", 120)
        assert any("hardware bridge (emulated devices)" in line for line in lines)
        common = ["--robot-id", robot_id, "--connect", f"tcp/127.0.0.1:{port}"]
        status = subprocess.run([sys.executable, "-m", "whleaper.cli", "query", "bridge", *common],
                                capture_output=True, text=True, timeout=60)
        assert status.returncode == 0 and json.loads(status.stdout)["enabled"] is False, status.stderr
        enable = subprocess.run([sys.executable, "-m", "whleaper.cli", "query", "bridge", "enable", *common],
                                capture_output=True, text=True, timeout=60)
        assert enable.returncode == 0 and json.loads(enable.stdout)["enabled"] is True, enable.stderr
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out
        assert "motors out of motor mode" in out
    finally:
        proc.kill()
    assert _pids(robot_id) == []


def test_up_on_the_robot_without_its_devices_names_the_missing_one_and_exits_non_zero(tmp_path):
    """``--robot hardware`` opens the real devices: where there are none (this machine), the bridge
    says which one and the launcher stops everything it started."""
    from whleaper.devices.hardware_config import HARDWARE_FILE
    config = tmp_path / "hardware.toml"
    config.write_text(HARDWARE_FILE.read_text().replace("/dev/ttyACM0", str(tmp_path / "no-imu")).replace(
        'motors_file = "motors.toml"', f'motors_file = "{HARDWARE_FILE.parent / "motors.toml"}"'))
    robot_id = f"hw-{uuid.uuid4().hex[:6]}"
    proc = _whleaper("up", "--robot", "hardware", "--hardware-config", str(config), "--port", str(free_port()),
                     "--robot-id", robot_id, "--no-teleop")
    try:
        out, _ = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode != 0, out
    assert f"IMU port {tmp_path / 'no-imu'}" in out and "bridge exited with code 2" in out
    assert _pids(robot_id) == []


def _affinities(pid: int) -> set[frozenset[int]]:
    """The CPU sets of every thread of a process."""
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out.add(frozenset(os.sched_getaffinity(int(tid))))
        except OSError:
            pass  # a thread that just ended
    return out


def test_up_with_the_dashboard_serves_the_page_and_stops_it_with_the_stack():
    """With ``--control-cpus``, every thread of the simulator and the controller (zenoh's and
    pybullet's too) runs on those CPUs and the dashboard's on the others."""
    import urllib.request
    allowed = sorted(os.sched_getaffinity(0))
    control = frozenset(allowed[:1])
    others = frozenset(allowed[1:]) or control
    robot_id, port, page_port = f"dash-{uuid.uuid4().hex[:6]}", free_port(), free_port()
    proc = _whleaper("up", "--no-teleop", "--keep", "--dashboard", "--dashboard-port", str(page_port), "--port", str(port),
                     "--robot-id", robot_id, "--control-cpus", str(allowed[0]))
    try:
        lines = _wait_line(proc, "dashboard on http://", 120)
        assert f"http://127.0.0.1:{page_port}" in lines[-1]
        assert any(f"control processes on CPUs {allowed[0]}," in line for line in lines)
        with urllib.request.urlopen(f"http://127.0.0.1:{page_port}", timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
        seen = {}
        for pid in _pids(robot_id):
            cmdline = open(f"/proc/{pid}/cmdline").read()
            for module in ("services.simulator", "services.controller", "clients.dashboard"):
                if module in cmdline:
                    seen[module] = _affinities(pid)
        assert seen["services.simulator"] == seen["services.controller"] == {control}, seen
        assert seen["clients.dashboard"] == {others}, seen
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out
    finally:
        proc.kill()
    assert _pids(robot_id) == []


def test_up_refuses_a_cpu_list_it_cannot_use():
    bad = max(os.sched_getaffinity(0)) + 1
    for cpus in (str(bad), "zero"):
        out = subprocess.run([sys.executable, "-m", "whleaper.cli", "up", "--control-cpus", cpus],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and "--control-cpus" in out.stderr, (cpus, out.stderr)


def test_up_refuses_a_network_endpoint_without_tls_and_tls_without_certificates():
    """Plain TCP off loopback would let anyone on the network drive the robot: the router refuses
    it (the launcher then exits non-zero); a TLS endpoint needs the robot's certificates."""
    out = subprocess.run([sys.executable, "-m", "whleaper.cli", "up", "--tls-listen", "tls/127.0.0.1:7448", "--quiet"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--certs" in out.stderr
    out = subprocess.run([sys.executable, "-m", "services.router", "--listen", "tcp/0.0.0.0:7447"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "tls/" in out.stderr and "docs/security.md" in out.stderr


def test_the_browser_cpu_keeper_puts_back_a_thread_that_widened_its_own_cpu_set():
    """A child pinned to one CPU starts a thread that sets itself on every CPU (as SwiftShader's
    workers do in a Chromium under ``taskset``): the keeper puts that thread back."""
    from clients.browser import CpuKeeper
    allowed = sorted(os.sched_getaffinity(0))
    if len(allowed) < 2:
        pytest.skip("one CPU: there is no other CPU to keep a thread off")
    keep = frozenset(allowed[-1:])
    code = ("import os, sys, threading, time\n"
            "def widen():\n    os.sched_setaffinity(0, set(map(int, sys.argv[1].split(','))))\n    time.sleep(60)\n"
            "threading.Thread(target=widen, daemon=True).start()\nprint('ok', flush=True)\ntime.sleep(60)\n")
    child = subprocess.Popen(["taskset", "-c", str(allowed[-1]), sys.executable, "-c", code, ",".join(map(str, allowed))],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ok"
        wait_until(lambda: len(_affinities(child.pid)) == 2, 10.0)  # the widened thread is running
        keeper = CpuKeeper(child.pid, keep)
        keeper.apply()
        assert _affinities(child.pid) == {keep} and keeper.moved == 1
    finally:
        child.kill()
        child.wait()
