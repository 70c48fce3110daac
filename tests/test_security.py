"""The stack on a network, on loopback: its router takes stations over mutual TLS with the rights per
role (docs/security.md), with certificates made here. The robot's own processes and this test's
robot-side client stay on loopback TCP; the stations connect to the router's TLS endpoint only."""

import json
import time

import numpy as np
import pytest
import zenoh

from whleaper.net.client import StackClient
from whleaper.net.processes import Stack, free_port
from whleaper.net.security import Bundle, make_certificates
from whleaper.wire.messages import Mode, Teleop, encode_command, encode_state, encode_teleop

pytestmark = pytest.mark.process

ROBOT_CLIENT = 5151  # the robot side's own client (loopback)
OPERATOR_CLIENT = 6161
OBSERVER_CLIENT = 7171


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    root = tmp_path_factory.mktemp("certs")
    make_certificates(root, operators=["alice"], observers=["bob"])
    make_certificates(root / "elsewhere", operators=["eve"])  # another authority
    tls = f"tls/127.0.0.1:{free_port()}"
    # Lockstep: the robot waits for its controller's answers, so whether it balances depends on
    # what reaches it, not on how this shared machine schedules the flood of forged messages.
    with Stack(timing="lockstep", certs=root / "robot", tls_listen=[tls]) as stack:
        robot = StackClient(stack.robot_id, [stack.connect], telemetry=True, events=True)
        try:
            yield {"stack": stack, "robot": robot, "root": root, "tls": tls.replace("127.0.0.1", "localhost")}
        finally:
            robot.close()


def _station(secured, name: str, **kwargs) -> StackClient:
    return StackClient(secured["stack"].robot_id, [secured["tls"]], certs=secured["root"] / name, **kwargs)


def _open(endpoint: str, tls: dict | None) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    if tls:
        config.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(config)


def _balancing(secured) -> dict:
    """The robot balancing in SLIDE, held by the robot side's own client; its truth at release."""
    robot = secured["robot"]
    truth = robot.start_balancing(client_id=ROBOT_CLIENT)
    robot.wait_robot_time(1.0)
    return truth


def _tilt_deg(truth: dict) -> float:
    return float(np.degrees(np.hypot(truth["base_rpy_rad"][0], truth["base_rpy_rad"][1])))


def test_a_station_needs_a_certificate_from_the_robots_authority(secured):
    """A client with the robot's authority but no certificate of its own, one whose certificate
    another authority signed, one presenting the robot's own (server-only) certificate, and a
    plain-TCP one cannot open a session on the TLS endpoint; an operator's can."""
    root, endpoint = secured["root"], secured["tls"]
    alice = Bundle(root / "operator-alice")
    attempts = {
        "no certificate": {"root_ca_certificate": str(alice.ca), "enable_mtls": True},
        "another authority": {"root_ca_certificate": str(alice.ca), "connect_certificate": str(root / "elsewhere/operator-eve/cert.pem"),
                              "connect_private_key": str(root / "elsewhere/operator-eve/key.pem"), "enable_mtls": True},
        "the robot's server certificate": {"root_ca_certificate": str(alice.ca), "enable_mtls": True,
                                           "connect_certificate": str(root / "robot/cert.pem"),
                                           "connect_private_key": str(root / "robot/key.pem")},
    }
    for what, tls in attempts.items():
        with pytest.raises(zenoh.ZError):
            _open(endpoint, tls).close()
            pytest.fail(f"{what}: a session opened")
    with pytest.raises(zenoh.ZError):
        _open(endpoint.replace("tls/", "tcp/"), None).close()
    with _station(secured, "operator-alice") as client:  # the same endpoint takes a proper certificate
        assert client.mode()["mode"] in {m.name for m in Mode if m}


def test_an_operators_forged_command_and_state_do_not_reach_the_robot(secured):
    """While the robot balances, an operator subscribes to ``state`` (to answer the robot's states
    with its own commands), and publishes zero-gain commands and forged states blindly. None
    reaches the robot side or the controller: the router gives it no state, and the robot
    keeps balancing with the simulator's command counters as they were. The same stale command put
    from the robot's own side does move the counter (the check can see an arrival)."""
    _balancing(secured)
    robot = secured["robot"]
    sim_before, ctl_before = robot.sim("status"), robot.mode()["counters"]
    z = np.zeros(10)
    with _station(secured, "operator-alice") as op, _station(secured, "operator-alice") as listener:
        got_states = []  # a session of its own: a session hands its own puts to its own subscribers
        sub = listener.session.declare_subscriber(op.keys.state, lambda s: got_states.append(s.payload.to_bytes()))
        command_pub = op.session.declare_publisher(op.keys.command)
        state_pub = op.session.declare_publisher(op.keys.state)
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 2.0:
            n += 1
            for seq in (0, sim_before["seq"] + n, 2 ** 31):  # stale, plausible, future: zero gains, motors off
                command_pub.put(encode_command(n, seq, 0.0, z, z, z, z, z, enable=False))
            state_pub.put(encode_state(n, 1e6 + n, [1, 0, 0, 0], [0, 0, 0], [0, 0, 9.81], z, z, z))
            time.sleep(0.002)
        sub.undeclare()
    assert got_states == []
    sim_after, ctl_after = robot.sim("status"), robot.mode()
    assert sim_after["stale_commands"] == sim_before["stale_commands"]
    assert sim_after["decode_errors"] == sim_before["decode_errors"]
    assert ctl_after["counters"]["stale_states"] == ctl_before["stale_states"]
    assert ctl_after["mode"] == "SLIDE" and not ctl_after["fallen"]
    assert _tilt_deg(sim_after["truth"]) < 10.0
    assert sim_after["truth"]["base_position_m"][2] > 0.3  # on its wheels
    # Control: the robot's own side reaches the same counter with a stale command.
    robot.session.put(robot.keys.command, encode_command(1, 0, 0.0, z, z, z, z, z, enable=False))
    deadline = time.monotonic() + 5.0
    while robot.sim("status")["stale_commands"] == sim_before["stale_commands"]:
        assert time.monotonic() < deadline, "a stale command from the robot side did not count"
        time.sleep(0.05)


def test_an_observer_watches_and_stops_the_robot_but_cannot_drive_or_switch_modes(secured):
    _balancing(secured)
    robot = secured["robot"]
    with _station(secured, "observer-bob", telemetry=True) as obs:
        assert obs.wait_telemetry(lambda t: True, 10.0) is not None  # it may watch
        x0 = robot.sim("status")["truth"]["base_position_m"][0]
        for _ in range(50):  # take control and drive at 1 m/s for 1 s
            obs.send_teleop(Teleop(client_id=OBSERVER_CLIENT, take_control=True, speed_m_s=1.0))
            time.sleep(0.02)
        with pytest.raises(TimeoutError):  # the router tells it of no queryable, and would drop its query
            obs.call(obs.keys.mode, {"mode": "damp"}, timeout_s=1.0)
        with pytest.raises(TimeoutError):
            obs.call(obs.keys.sim, {"op": "push", "force_n": [200.0, 0.0, 0.0]}, timeout_s=1.0)
        status = robot.mode()
        assert status["teleop_holder"] == ROBOT_CLIENT and status["mode"] == "SLIDE"
        assert abs(robot.sim("status")["truth"]["base_position_m"][0] - x0) < 0.2  # it did not drive off
        obs.emergency_stop("observer test")
        deadline = time.monotonic() + 5.0
        while not robot.mode()["estop"]:
            assert time.monotonic() < deadline, "the observer's emergency stop was not obeyed"
            time.sleep(0.02)
    assert robot.mode()["mode"] == "DAMP"
    assert any(e["kind"] == "estop" and "observer test" in e["message"] for e in robot.events)


def test_an_operator_drives_through_the_tls_endpoint(secured):
    """An operator's station does a whole start-up (modes, the simulator's RPC) and drives at
    0.5 m/s for 3 s, watching the robot through telemetry and the ground truth."""
    with _station(secured, "operator-alice", telemetry=True, truth=True) as op:
        op.start_balancing(client_id=OPERATOR_CLIENT)
        op.wait_robot_time(1.0)
        assert op.mode()["teleop_holder"] == OPERATOR_CLIENT
        x0 = op.sim("status")["truth"]["base_position_m"][0]
        t_end = op.robot_time() + 3.0
        while op.robot_time() < t_end:
            op.send_teleop(Teleop(client_id=OPERATOR_CLIENT, speed_m_s=0.5))
            time.sleep(0.02)
        status = op.sim("status")
        assert status["truth"]["base_position_m"][0] - x0 > 0.8  # 0.5 m/s, ramping up at its rate limit
        assert 0.3 < op.truth[-1]["base_velocity_m_s"][0] < 0.7
        assert op.mode()["mode"] == "SLIDE" and _tilt_deg(status["truth"]) < 10.0


def test_replayed_and_stale_teleop_are_dropped_and_counted(secured):
    """The holder's messages replayed (a seq that does not advance) and stamped 5 s away from the
    controller's clock are dropped and counted, and the stale ones told in an event; an
    emergency stop stamped 5 s away is still obeyed."""
    _balancing(secured)
    robot = secured["robot"]
    before = robot.mode()["teleop_dropped"]
    pub = robot.session.declare_publisher(robot.keys.teleop)
    x0 = robot.sim("status")["truth"]["base_position_m"][0]
    sent = robot.send_teleop(Teleop(client_id=ROBOT_CLIENT, speed_m_s=0.0))
    for _ in range(40):  # the same message again and again (its seq does not advance), then old ones
        pub.put(encode_teleop(Teleop(client_id=ROBOT_CLIENT, seq=sent.seq, t_s=time.time(), speed_m_s=1.0)))
        pub.put(encode_teleop(Teleop(client_id=ROBOT_CLIENT, seq=sent.seq - 1, t_s=time.time(), speed_m_s=1.0)))
        time.sleep(0.01)
    for i in range(30):  # an advancing seq stamped 5 s in the past, and in the future
        robot.send_teleop(Teleop(client_id=ROBOT_CLIENT, speed_m_s=0.0))  # the holder's live stream
        for offset in (-5.0, 5.0):
            pub.put(encode_teleop(Teleop(client_id=ROBOT_CLIENT, seq=sent.seq + 10_000 + 2 * i + (offset > 0),
                                         t_s=time.time() + offset, speed_m_s=1.0)))
        time.sleep(0.01)
    robot.wait_robot_time(0.3)
    after = robot.mode()
    assert after["teleop_dropped"]["replayed"] - before["replayed"] == 80
    assert after["teleop_dropped"]["stale"] - before["stale"] == 60
    assert abs(robot.sim("status")["truth"]["base_position_m"][0] - x0) < 0.2  # the 1 m/s never drove it
    assert any(e["kind"] == "teleop_dropped" for e in robot.events)
    pub.put(encode_teleop(Teleop(client_id=OBSERVER_CLIENT, seq=1, t_s=time.time() - 5.0, estop=True)))
    deadline = time.monotonic() + 5.0
    while not robot.mode()["estop"]:
        assert time.monotonic() < deadline, "a stale emergency stop was not obeyed"
        time.sleep(0.02)


def test_a_recorder_on_a_station_records_what_its_role_may_watch(secured, tmp_path):
    """An observer's recorder names the keys it may watch (the router would match no wildcard to
    narrower rights): telemetry and the simulator's ground truth are in the file, state and
    command are not."""
    import subprocess
    import sys

    from whleaper.wire.recording import summarize
    _balancing(secured)
    out = tmp_path / "station.mcap"
    stack = secured["stack"]
    run = subprocess.run([sys.executable, "-m", "clients.record", str(out), "--seconds", "3", "--report-every", "0",
                          "--robot-id", stack.robot_id, "--connect", secured["tls"],
                          "--certs", str(secured["root"] / "observer-bob")], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    topics = summarize(out)
    assert topics.get("telemetry") is not None and topics["telemetry"].messages > 50, topics.keys()
    assert "state" not in topics and "command" not in topics
