"""`whleaper up` follows one policy per process when one dies (whleaper/net/supervision.py, the
table in docs/operating.md): tried here by killing each process of a running stack, the robot
balancing, its state read from the simulator's ground truth."""

import contextlib
import math
import os
import signal
import subprocess
import sys
import time
import urllib.request
import uuid

import pytest
from conftest import DrainedProcess, wait_until

from whleaper.net import supervision
from whleaper.net.processes import free_port
from whleaper.net.supervision import END, POLICIES, REPORT, RESTART, Supervisor


class _Popen:
    def __init__(self, pid: int):
        self.pid, self.returncode = pid, None

    def poll(self):
        return self.returncode


class _Child:
    def __init__(self, name: str, pid: int):
        self.name, self.popen = name, _Popen(pid)

    @property
    def alive(self) -> bool:
        return self.popen.returncode is None


class _Stack:
    """A stand-in for Stack: children whose deaths the test decides, restarts that only count
    (``fail``: the names whose restart fails, as a child exiting before it is ready)."""

    def __init__(self, *names: str):
        self.children = {n: _Child(n, 100 + k) for k, n in enumerate(names)}
        self.restarted: list[tuple[str, list | None]] = []
        self.fail: set[str] = set()

    def restart(self, name: str, args=None):
        self.restarted.append((name, args))
        if name in self.fail:
            raise RuntimeError(f"{name} exited with code 2 before it was ready")
        child = self.children[name] = _Child(name, 1000 + len(self.restarted))
        return child


def test_the_policy_restarts_reports_or_ends_as_its_table_says_and_gives_up_after_three_restarts():
    """A killed router or controller is restarted (each restart an event with the exit code); a
    dead simulator ends the run with 1; a scripted teleop that finished (exit 0) is no death, one
    killed ends the run; an interactive teleop killed is restarted; a fourth death within 60 s of
    a process restarted three times is not restarted again (the controller: the run ends; the
    dashboard: reported, the stack goes on); a recorder restarts into its next file."""
    events, now = [], [0.0]
    stack = _Stack("router", "simulator", "controller", "teleop", "dashboard", "recorder")
    sup = Supervisor(stack, lambda kind, message, **f: events.append((kind, f)), restart_args={
        "recorder": lambda n: [f"run.{n}.mcap"]}, log=lambda *_: None, clock=lambda: now[0])
    assert sup.check() is None and events == []
    stack.children["router"].popen.returncode = -9
    assert sup.check() is None
    assert events == [("process_died", {"process": "router", "exit_code": -9, "action": RESTART}),
                      ("process_restarted", {"process": "router", "pid": 1001, "restarts": 1, "exit_code": -9})]
    stack.children["teleop"].popen.returncode = 0  # the script is done: its own finish, for the launcher
    stack.children["recorder"].popen.returncode = -9
    assert sup.check() is None and stack.restarted[-1] == ("recorder", ["run.2.mcap"])
    for _ in range(3):
        now[0] += 1.0
        stack.children["controller"].popen.returncode = -9
        assert sup.check() is None and stack.restarted[-1] == ("controller", None)
        stack.children["dashboard"].popen.returncode = 1
        assert sup.check() is None and stack.restarted[-1] == ("dashboard", None)
    stack.children["dashboard"].popen.returncode = 1  # a fourth time within 60 s: reported, not restarted
    assert sup.check() is None and events[-1] == ("process_died", {"process": "dashboard", "exit_code": 1, "action": REPORT})
    assert sup.check() is None and len(events) == 2 + 2 + 3 * 4 + 1  # reported once, not at every check
    now[0] += 61.0  # the restarts long ago: the controller may restart again
    stack.children["controller"].popen.returncode = -15
    assert sup.check() is None and events[-1][0] == "process_restarted"
    for _ in range(3):
        stack.children["controller"].popen.returncode = -9
        sup.check()
    assert events[-1] == ("process_died", {"process": "controller", "exit_code": -9, "action": END})
    stack = _Stack("simulator", "teleop")
    sup = Supervisor(stack, lambda kind, message, **f: events.append((kind, f)), log=lambda *_: None)
    stack.children["teleop"].popen.returncode = -9  # a scripted teleop killed: the run ends
    assert sup.check() == 1 and events[-1][1]["action"] == END
    stack = _Stack("simulator", "teleop")
    sup = Supervisor(stack, lambda kind, message, **f: events.append((kind, f)), interactive_teleop=True,
                     log=lambda *_: None)
    stack.children["teleop"].popen.returncode = -9
    assert sup.check() is None and stack.restarted == [("teleop", None)]
    stack.children["simulator"].popen.returncode = -9
    assert sup.check() == 1 and events[-1] == ("process_died", {"process": "simulator", "exit_code": -9, "action": END})
    # A restart that fails (the recorder's disk gone): reported, the stack goes on; the router's: the run ends.
    stack = _Stack("router", "recorder")
    stack.fail = {"router", "recorder"}
    sup = Supervisor(stack, lambda kind, message, **f: events.append((kind, f)), log=lambda *_: None)
    stack.children["recorder"].popen.returncode = 2
    assert sup.check() is None and events[-1] == ("process_died", {"process": "recorder", "exit_code": None,
                                                                   "action": REPORT})
    stack.children["router"].popen.returncode = -9
    assert sup.check() == 1 and events[-1] == ("process_died", {"process": "router", "exit_code": None, "action": END})


def test_the_docs_give_the_policy_table_the_launcher_follows():
    from whleaper.resources import REPO_ROOT
    assert supervision.policy_table() in (REPO_ROOT / "docs" / "operating.md").read_text()
    assert set(POLICIES) == {"router", "simulator", "bridge", "controller", "teleop", "dashboard", "recorder"}


# --- the real launcher, each process killed in turn ---------------------------------------------

HOLD_SCRIPT = """# balance in place for a long while
name = "hold"
[[at]]
t = 0.0
mode = "stand"
height_m = 0.52
[[at]]
t = 1.0
mode = "slide"
[[at]]
t = 1.2
sim = { op = "release" }
[[at]]
t = 900.0
say = "end"
"""


class _Launcher(DrainedProcess):
    """``whleaper up`` as a process."""

    def __init__(self, *args: str):
        super().__init__([sys.executable, "-m", "whleaper.cli", "up", *args])

    def child_pid(self, module: str) -> int:
        """The pid of the launcher's child running ``module``."""
        for task in os.listdir(f"/proc/{self.proc.pid}/task"):
            with open(f"/proc/{self.proc.pid}/task/{task}/children") as f:
                for pid in f.read().split():
                    try:
                        with open(f"/proc/{pid}/cmdline") as c:
                            if module in c.read().split("\0"):
                                return int(pid)
                    except FileNotFoundError:
                        continue
        raise AssertionError(f"no child runs {module}:\n{self.tail()}")


def _upright(client) -> bool:
    roll, pitch, _ = client.sim("status")["truth"]["base_rpy_rad"]
    return abs(roll) < math.radians(20) and abs(pitch) < math.radians(20)


@pytest.mark.process
def test_each_process_killed_in_turn_under_a_balancing_robot_gets_the_launchers_policy(tmp_path):
    """Under ``whleaper up`` with a dashboard and a recorder, the robot balancing: a SIGKILLed
    router is restarted (an event each, with the exit code), the loop ticked on meanwhile at
    half its rate or more, the robot stayed up, and a new client reaches the controller through
    the new router; a killed dashboard comes back on its address, a killed recorder goes on into
    run.2.mcap; a killed controller leaves the simulator damping and comes back in DAMP; a killed
    scripted teleop ends the run with exit code 1, the recorder's second file finished and
    readable, and no process of the robot left."""
    from mcap.reader import make_reader

    from whleaper.net.client import StackClient
    (tmp_path / "hold.toml").write_text(HOLD_SCRIPT)
    robot_id, port, page_port = f"sv-{uuid.uuid4().hex[:6]}", free_port(), free_port()
    connect = [f"tcp/127.0.0.1:{port}"]
    up = _Launcher("--script", str(tmp_path / "hold.toml"), "--dashboard", "--dashboard-port", str(page_port),
                   "--record", str(tmp_path / "run.mcap"), "--port", str(port), "--robot-id", robot_id)
    client = None
    stations = contextlib.ExitStack()
    try:
        up.wait_printed("stack live", 120)
        client = StackClient(robot_id, connect, telemetry=True, events=True)
        wait_until(lambda: client.mode()["mode"] == "SLIDE" and client.robot_time() > 2.5, 60, 0.1)
        assert _upright(client)

        def killed(module: str, name: str) -> dict:
            """SIGKILLs the child running ``module``; the launcher's last event about it."""
            before = len(client.events)
            os.kill(up.child_pid(module), signal.SIGKILL)
            return wait_until(lambda: next((e for e in list(client.events)[before:] if e.get("source") == "launcher"
                                            and e.get("process") == name and (e["kind"] == "process_restarted"
                                                                              or e.get("action") != "restart")), None), 60, 0.05)

        # A station in client mode (as a remote operator's): it reaches the robot only through the router.
        station_config = tmp_path / "station.json5"
        station_config.write_text('{ mode: "client", listen: { endpoints: [] }, scouting: { multicast: { enabled: false } } }')
        station = stations.enter_context(StackClient(robot_id, connect, config=station_config))
        assert station.mode()["mode"] == "SLIDE"
        ticks0, t0 = client.sim("stats")["ticks"], time.monotonic()
        event = killed("services.router", "router")
        ticks1, t1 = client.sim("stats")["ticks"], time.monotonic()
        assert event["kind"] == "process_restarted" and event["exit_code"] == -signal.SIGKILL, event
        died = next(e for e in client.events if e.get("kind") == "process_died" and e["process"] == "router")
        assert (died["exit_code"], died["action"]) == (-signal.SIGKILL, "restart")
        assert ticks1 - ticks0 >= 0.5 * 1000 * (t1 - t0), (ticks1 - ticks0, t1 - t0)  # the loop went on
        assert _upright(client)
        with StackClient(robot_id, connect) as newcomer:  # through the new router
            assert newcomer.mode()["mode"] == "SLIDE"

        def station_answered():
            try:
                return station.call(station.keys.mode, {}, timeout_s=1.0)["mode"] == "SLIDE"
            except (TimeoutError, RuntimeError):
                return False
        wait_until(station_answered, 30, 0.2)  # the station reconnected to the new router by itself

        assert killed("clients.dashboard", "dashboard")["kind"] == "process_restarted"
        with urllib.request.urlopen(f"http://127.0.0.1:{page_port}/", timeout=10) as page:
            assert page.status == 200
        assert killed("clients.record", "recorder")["kind"] == "process_restarted"
        assert (tmp_path / "run.2.mcap").exists() and (tmp_path / "run.mcap").stat().st_size > 0
        assert _upright(client)

        assert killed("services.controller", "controller")["kind"] == "process_restarted"
        assert client.sim("status")["damping"]  # the robot side's watchdog, while no controller commands
        assert client.mode()["mode"] == "DAMP"

        event = killed("clients.teleop", "teleop")
        assert (event["kind"], event["action"], event["exit_code"]) == ("process_died", "end", -signal.SIGKILL)
        up.proc.wait(60)
        assert up.proc.returncode == 1, up.tail()
    finally:
        stations.close()
        if client is not None:
            client.close()
        up.stop()
    with open(tmp_path / "run.2.mcap", "rb") as f:  # finished at the end of the run: its summary is there
        assert make_reader(f).get_summary().statistics.message_count > 100
    out = subprocess.run(["pgrep", "-f", "--", f"--robot-id {robot_id}"], capture_output=True, text=True).stdout
    assert out.split() == [], up.tail()


@pytest.mark.process
def test_a_killed_bridge_ends_the_run_with_exit_code_1_and_an_event():
    """The robot side on emulated hardware: the bridge SIGKILLed, the launcher tells it as a
    ``process_died`` event whose action is ``end``, stops every process and exits 1."""
    from whleaper.net.client import StackClient
    robot_id, port = f"sv-{uuid.uuid4().hex[:6]}", free_port()
    up = _Launcher("--robot", "emulated-hardware", "--port", str(port), "--robot-id", robot_id)
    client = None
    try:
        up.wait_printed("stack live", 120)
        client = StackClient(robot_id, [f"tcp/127.0.0.1:{port}"], events=True)
        assert client.call(client.keys.bridge, {"op": "status"})["emulated"]
        os.kill(up.child_pid("services.bridge"), signal.SIGKILL)
        event = wait_until(lambda: next((e for e in list(client.events) if e.get("source") == "launcher"), None), 30, 0.05)
        assert (event["kind"], event["process"], event["action"], event["exit_code"]) == (
            "process_died", "bridge", "end", -signal.SIGKILL)
        up.proc.wait(60)
        assert up.proc.returncode == 1 and up.printed("bridge died"), up.tail()
    finally:
        if client is not None:
            client.close()
        up.stop()
    out = subprocess.run(["pgrep", "-f", "--", f"--robot-id {robot_id}"], capture_output=True, text=True).stdout
    assert out.split() == [], up.tail()
