"""An operator on a slow and broken network link, for real: the stack in a network namespace of its
own, the operator's teleop client in another, a veth pair between them (addresses only inside the
two namespaces), and a TCP relay on the robot's side of the link (tests/lossy_relay.py: 50 ms each
way, a 200 ms stall every second; this kernel has no netem). The operator drives through it; with
the link cut (``ip link set … down``) the teleop timeout holds the robot; with the link back,
control resumes without a restart. Ground truth from an observer beside the stack."""

import json
import os
import shutil
import subprocess
import sys
import uuid

import pytest
from conftest import DrainedProcess, wait_until

from whleaper.net.processes import free_port
from whleaper.wire.messages import Mode

pytestmark = pytest.mark.process

HERE = os.path.dirname(os.path.abspath(__file__))
ROBOT_ADDR, OPERATOR_ADDR = "10.77.0.1", "10.77.0.2"
SPEED = 0.5  # [m/s] what the operator asks
#: Tracking under 50 ms each way and 200 ms stalls every second: the forward speed averaged over
#: 4 s of driving within this of the speed asked.
SPEED_TOLERANCE = 0.15


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)


@pytest.fixture
def namespaces():
    """Two fresh network namespaces joined by a veth pair: (robot ns, operator ns, operator's link)."""
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2) on this machine: it cannot make network namespaces")
    tag = uuid.uuid4().hex[:6]
    robot, operator, veth_r, veth_o = f"wr{tag}", f"wo{tag}", f"vr{tag}", f"vo{tag}"
    try:
        _ip("netns", "add", robot)
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"this machine cannot make network namespaces ({exc.stderr.strip()}): it needs root or CAP_SYS_ADMIN")
    try:
        _ip("netns", "add", operator)
        _ip("link", "add", veth_r, "type", "veth", "peer", "name", veth_o)
        _ip("link", "set", veth_r, "netns", robot)
        _ip("link", "set", veth_o, "netns", operator)
        for ns, dev, addr in ((robot, veth_r, ROBOT_ADDR), (operator, veth_o, OPERATOR_ADDR)):
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", dev, "up")
        yield robot, operator, veth_o
    finally:
        for ns in (robot, operator):  # deleting a namespace deletes its end of the pair, and so the pair
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)


def _in(ns: str, *argv: str, **kwargs) -> DrainedProcess:
    return DrainedProcess(["ip", "netns", "exec", ns, *argv], **kwargs)


class _Observer:
    def __init__(self, proc: DrainedProcess):
        self.proc = proc

    def samples(self, since_s: float = 0.0) -> list[dict]:
        out = []
        for line in list(self.proc.lines):
            if line.startswith("{"):
                s = json.loads(line)
                if s["t_s"] >= since_s:
                    out.append(s)
        return out

    def now(self) -> float:
        return wait_until(lambda: self.samples(), 10)[-1]["t_s"]


def test_the_operator_drives_over_a_slow_link_is_held_when_it_is_cut_and_resumes_when_it_is_back(namespaces, tmp_path):
    robot_ns, operator_ns, operator_link = namespaces
    port, robot_id = free_port(), f"link-{uuid.uuid4().hex[:6]}"
    config = tmp_path / "operator.json5"  # a remote station's zenoh: a client of the robot's router
    config.write_text('{ mode: "client", listen: { endpoints: [] }, scouting: { multicast: { enabled: false } } }')
    procs: list[DrainedProcess] = []
    try:
        up = _in(robot_ns, sys.executable, "-m", "whleaper.cli", "up", "--no-teleop", "--keep", "--quiet",
                 "--port", str(port), "--robot-id", robot_id)
        procs.append(up)
        up.wait_printed("stack live", 120)
        relay = _in(robot_ns, sys.executable, os.path.join(HERE, "lossy_relay.py"), "--listen", f"{ROBOT_ADDR}:0",
                    "--to", f"127.0.0.1:{port}", "--delay-ms", "50", "--stall-ms", "200", "--stall-every-s", "1")
        procs.append(relay)
        relay_port = relay.wait_printed("READY relay", 30).split(":")[-1].strip()
        observer = _Observer(_in(robot_ns, sys.executable, os.path.join(HERE, "operator_link.py"), "observer",
                                 "--robot-id", robot_id, "--connect", f"tcp/127.0.0.1:{port}"))
        procs.append(observer.proc)
        operator = _in(operator_ns, sys.executable, os.path.join(HERE, "operator_link.py"), "operator",
                       "--robot-id", robot_id, "--connect", f"tcp/{ROBOT_ADDR}:{relay_port}", "--config", str(config),
                       stdin=True)
        procs.append(operator)
        operator.wait_printed("READY operator", 120)  # the robot balancing, through the slow link
        pid = operator.proc.pid

        # 1. Under 50 ms each way and a 200 ms stall every second, the operator drives.
        operator.send(str(SPEED))
        t0 = observer.now()
        wait_until(lambda: observer.now() >= t0 + 8.0, 60, 0.1)
        driving = observer.samples(t0 + 4.0)
        mean = sum(s["speed_m_s"] for s in driving) / len(driving)
        assert abs(mean - SPEED) <= SPEED_TOLERANCE, (mean, len(driving))
        assert not any(s["teleop_timed_out"] for s in driving)  # the stalls never reach the 0.5 s timeout
        assert all(s["mode"] == Mode.SLIDE for s in driving) and all(abs(s["rpy_rad"][1]) < 0.35 for s in driving)

        # 2. The link cut: the teleop timeout holds the robot (speeds ramp to zero), it stays up.
        _ip("-n", operator_ns, "link", "set", operator_link, "down")
        t_cut = observer.now()
        wait_until(lambda: observer.now() >= t_cut + 4.0, 60, 0.1)
        cut = observer.samples(t_cut)
        timed_out_at = next(s["t_s"] for s in cut if s["teleop_timed_out"])
        assert timed_out_at - t_cut <= 1.0, timed_out_at - t_cut
        held = observer.samples(t_cut + 3.0)
        assert max(abs(s["speed_m_s"]) for s in held) < 0.1, held[-1]
        assert all(s["mode"] == Mode.SLIDE for s in cut) and all(abs(s["rpy_rad"][1]) < 0.35 for s in cut)

        # 3. The link back: the same client, never restarted, drives again.
        _ip("-n", operator_ns, "link", "set", operator_link, "up")
        t_back = observer.now()
        resumed = wait_until(lambda: next((s for s in observer.samples(t_back) if not s["teleop_timed_out"]
                                           and s["speed_m_s"] > SPEED - SPEED_TOLERANCE), None), 60, 0.1)
        assert operator.proc.poll() is None and operator.proc.pid == pid
        assert resumed["mode"] == Mode.SLIDE, resumed
        print(f"driving mean {mean:.3f} m/s; timeout {timed_out_at - t_cut:.2f} s after the cut; "
              f"resumed {resumed['t_s'] - t_back:.2f} s after the link came back")
    finally:
        for proc in reversed(procs):
            proc.stop(grace_s=20)
