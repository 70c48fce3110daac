"""The stack as a user runs it: router, simulator (pybullet, lockstep) and controller as separate
processes over zenoh, driven through teleop and the RPCs. Every test starts from the robot on its
support at the origin, then STAND → SLIDE → support released."""

import math
import threading
import time

import numpy as np
import pytest

from clients.teleop import play
from whleaper.analysis.timeline import load_timeline, parse_timeline
from whleaper.modes.teleop import TeleopFilter
from whleaper.net.client import RpcError, StackClient
from whleaper.net.processes import Stack
from whleaper.resources import SCENARIOS_DIR
from whleaper.wire.messages import Mode, Teleop

pytestmark = pytest.mark.process

TEST_CLIENT = 4242


class Run:
    """One stack and a client of it."""

    def __init__(self, stack: Stack):
        self.stack = stack
        self.client = StackClient(stack.robot_id, [stack.connect], telemetry=True, events=True)

    def robot_time(self) -> float:
        return self.client.robot_time()

    def wait(self, seconds: float) -> None:
        """Waits ``seconds`` of robot time."""
        self.client.wait_robot_time(seconds)

    def truth(self) -> dict:
        return self.client.sim("status")["truth"]

    def teleop(self, **values) -> None:
        self.client.send_teleop(Teleop(client_id=TEST_CLIENT, take_control=True, **values))

    def start_balancing(self, pose: dict | None = None, pitch_rad: float = 0.0) -> dict:
        return self.client.start_balancing(pose, pitch_rad, TEST_CLIENT)

    def mode(self) -> Mode:
        return Mode(self.client.telemetry[-1]["mode"])

    def sample(self, seconds: float, every_s: float = 0.02) -> list[tuple[dict, dict]]:
        """(telemetry, truth) pairs every ``every_s`` of robot time for ``seconds``."""
        out, end = [], self.robot_time() + seconds
        next_t = self.robot_time()
        while True:
            tel = self.client.wait_telemetry(lambda t, after=next_t: t["t_s"] >= after, 10.0)
            assert tel is not None
            if tel["t_s"] >= end:
                return out
            out.append((tel, self.truth()))
            next_t = tel["t_s"] + every_s

    def close(self) -> None:
        self.client.close()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    # No walking policy here (an empty policy directory): WALK is refused with its reason.
    empty = tmp_path_factory.mktemp("no_policies")
    with Stack(timing="lockstep", controller_args=["--policy-dir", str(empty)]) as stack:
        r = Run(stack)
        try:
            yield r
        finally:
            r.close()


def _yaw_unwrapped(yaws):
    return np.unwrap(np.array(yaws))


@pytest.mark.slow
def test_balances_30_s_at_nominal_height(run):
    start = run.start_balancing()
    run.wait(1.0)  # settling
    slips = run.client.mode()["counters"]["wheel_slip_ticks"]
    samples = run.sample(29.0, every_s=0.05)
    # both wheels rolled: the speed estimate discounted neither (its slip guard stayed out)
    assert run.client.mode()["counters"]["wheel_slip_ticks"] == slips
    tilt = np.array([tel["lqr_state"][2] - tel["lqr_reference"][2] for tel, _ in samples])
    pitch = np.array([tr["base_rpy_rad"][1] for _, tr in samples])
    end = samples[-1][1]
    drift = math.dist(end["wheel_centre_m"][:2], start["wheel_centre_m"][:2])
    assert all(tel["mode"] == Mode.SLIDE for tel, _ in samples)
    assert math.degrees(math.sqrt(np.mean(tilt ** 2))) < 0.5  # estimated pendulum tilt about equilibrium
    assert math.degrees(np.std(pitch)) < 0.5  # ground truth: the base does not rock
    assert drift < 0.05
    assert len(samples) > 500  # 29 s really ran
    (first, _), (last, _) = samples[0], samples[-1]
    rate = (last["seq"] - first["seq"]) / (last["t_s"] - first["t_s"])
    assert rate == pytest.approx(100.0, rel=0.02)  # telemetry at 100 Hz of robot time


def _expected_pose(timeline, t_slide: float):
    """Where the script says the robot ends: the controller's own limits and ramps, integrated."""
    filt, dt = TeleopFilter(), 1e-3
    x = y = psi = 0.0
    entries, i, t = timeline.entries, 0, 0.0
    while t < timeline.duration_s:
        while i < len(entries) and entries[i].t <= t + 1e-9:
            if entries[i].values:
                filt.receive(Teleop(client_id=1, take_control=True, **{**filt.values, **entries[i].values}), t)
            i += 1
        filt.latest_t = t  # the scripted client keeps sending: no timeout
        filt.update(t, dt)
        if t >= t_slide:
            v, w = filt.values["speed_m_s"], filt.values["yaw_rate_rad_s"]
            x += v * math.cos(psi) * dt
            y += v * math.sin(psi) * dt
            psi += w * dt
        t += dt
    return x, y, psi


def test_drives_the_scripted_course_to_where_the_script_says(run):
    timeline = load_timeline(SCENARIOS_DIR / "course.toml")
    c = run.client
    c.mode("damp")
    c.sim("reset", hold=True)
    start = run.truth()
    assert play(c, timeline, client_id=TEST_CLIENT, quiet=True) == 0
    end = run.truth()
    x, y, psi = _expected_pose(timeline, t_slide=1.0)
    assert (x, y) == pytest.approx((2.0, -2.0), abs=0.02)  # the course: 2 m forward, 90° left, 2 m back
    dx = end["wheel_centre_m"][0] - start["wheel_centre_m"][0]
    dy = end["wheel_centre_m"][1] - start["wheel_centre_m"][1]
    dyaw = end["base_rpy_rad"][2] - start["base_rpy_rad"][2]
    assert math.hypot(dx - x, dy - y) < 0.10
    assert abs(math.degrees(math.remainder(dyaw - psi, 2 * math.pi))) < 5.0
    assert run.mode() == Mode.SLIDE


def _timeline(*entries):
    return parse_timeline({"at": [dict(e) for e in entries]})


def test_reaches_2_m_s_in_a_straight_run(run):
    run.start_balancing()
    run.wait(0.5)
    speeds = []
    timeline = _timeline({"t": 0.0, "speed_m_s": 2.0}, {"t": 3.0, "speed_m_s": 0.0}, {"t": 5.0, "end": True})
    player = threading.Thread(target=play, args=(run.client, timeline, TEST_CLIENT, 10.0, True))
    player.start()
    try:
        for _ in range(110):  # 5.5 s
            speeds.append(run.truth()["forward_speed_m_s"])
            run.wait(0.05)
    finally:
        player.join(30)
    assert max(speeds) > 1.95
    assert run.mode() == Mode.SLIDE
    assert abs(speeds[-1]) < 0.3  # and stopped again


def test_tracks_a_yaw_rate_of_2_rad_s(run):
    run.start_balancing()
    run.wait(0.5)
    timeline = _timeline({"t": 0.0, "yaw_rate_rad_s": 2.0}, {"t": 3.0, "yaw_rate_rad_s": 0.0}, {"t": 3.5, "end": True})
    player = threading.Thread(target=play, args=(run.client, timeline, TEST_CLIENT, 10.0, True))
    player.start()
    try:
        run.wait(1.2)
        t0, yaw0 = run.truth()["t_s"], run.truth()["base_rpy_rad"][2]
        yaws, times = [yaw0], [t0]
        for _ in range(15):
            run.wait(0.1)
            tr = run.truth()
            yaws.append(tr["base_rpy_rad"][2])
            times.append(tr["t_s"])
    finally:
        player.join(30)
    rate = (_yaw_unwrapped(yaws)[-1] - yaws[0]) / (times[-1] - times[0])
    assert rate == pytest.approx(2.0, rel=0.15)
    assert run.mode() == Mode.SLIDE


def test_squats_while_balancing(run):
    run.start_balancing()
    run.wait(0.5)
    for height in (0.36, 0.56):
        run.teleop(height_m=height)
        t_cmd = run.robot_time()
        settled_at = None
        while run.robot_time() - t_cmd < 2.0:
            run.teleop(height_m=height)
            run.wait(0.05)
            z = run.truth()["base_position_m"][2]
            if abs(z - height) < 0.01 and settled_at is None:
                settled_at = run.robot_time() - t_cmd
            elif abs(z - height) >= 0.01:
                settled_at = None
        assert settled_at is not None and settled_at < 1.0, f"height {height}: not settled within 1 s"
        assert run.mode() == Mode.SLIDE


def test_recovers_from_a_push_of_1_m_s(run):
    start = run.start_balancing()
    run.wait(1.0)
    mass = 12.8
    duration = 0.05
    run.client.sim("push", force_n=[mass * 1.0 / duration, 0.0, 0.0], duration_s=duration)
    run.wait(duration + 0.002)
    dv = run.truth()["base_velocity_m_s"][0]
    assert dv > 0.9  # the push really changed the base velocity by about 1 m/s
    far = 0.0
    for _ in range(40):
        run.wait(0.1)
        far = max(far, run.truth()["wheel_centre_m"][0] - start["wheel_centre_m"][0])
    end = run.truth()
    assert run.mode() == Mode.SLIDE
    assert abs(end["wheel_centre_m"][0] - start["wheel_centre_m"][0]) < 1.0
    assert far > 0.05  # it was pushed away, then came back


def test_recovers_from_a_10_degree_tilt(run):
    run.start_balancing(pitch_rad=math.radians(10.0))
    run.wait(3.0)
    tel = run.client.telemetry[-1]
    assert run.mode() == Mode.SLIDE
    assert abs(math.degrees(tel["lqr_state"][2] - tel["lqr_reference"][2])) < 1.0


def test_every_kinematics_query_answers_like_the_library_and_errors_get_error_replies(run, robot):
    from whleaper.control.ik import LegIK, PoseCommand
    from whleaper.control.pendulum import equivalent_pendulum
    from whleaper.model.robot import nominal_joint_positions
    c = run.client
    q = nominal_joint_positions(robot)
    q[robot.joint_index("left_hip_roll")] = -0.1
    ep = equivalent_pendulum(robot, q)
    reply = c.kinematics("pendulum", q=q.tolist())
    assert reply["m_p"] == pytest.approx(ep.m_p, rel=1e-12)
    assert reply["l_p"] == pytest.approx(ep.l_p, rel=1e-12)
    assert reply["I_p"] == pytest.approx(ep.I_p, rel=1e-12)
    com = c.kinematics("com", q=q.tolist())
    assert com["mass_kg"] == pytest.approx(robot.total_mass_kg)
    fk = c.kinematics("fk", q=q.tolist(), frames=["left_wheel_center"])
    assert fk["frames"]["left_wheel_center"]["position_m"] == pytest.approx(ep.wheel_centers[0].tolist(), abs=1e-12)
    ik = c.kinematics("ik", pose={"height_m": 0.45, "split_m": 0.05})
    nominal = nominal_joint_positions(robot)
    ref = LegIK(robot, posture=np.concatenate([nominal[leg.pose_idx] for leg in robot.legs.values()])
                ).solve_pose(PoseCommand(base_height_m=0.45, leg_split_m=0.05))
    assert all(ik["reachable"].values())
    assert ik["q"][0:4] == pytest.approx(ref["left"].q.tolist(), abs=1e-6)
    limits = c.kinematics("limits")["joints"]
    assert [j["name"] for j in limits] == list(robot.joint_names)
    assert limits[3]["effort_nm"] == 50.0 and limits[4]["upper_rad"] is None
    gains = c.kinematics("gains", q=q.tolist())
    assert len(gains["k_forward"]) == 4 and gains["in_range"]
    bad = [("pendulum", {"q": [1, 2]}, "ShapeMismatchError"),
           ("pendulum", {"q": {"left_elbow": 0.1}}, "UnknownJointError"),
           ("fk", {"frames": ["no_such_frame"]}, "UnknownFrameError"),
           ("ik", {"pose": {"height_m": "high"}}, "ShapeMismatchError"),
           ("com", {"q": [math.pi] * 10}, "InvalidInputError"),
           ("limits", {"extra": 1}, "InvalidInputError")]
    for query, body, error in bad:
        with pytest.raises(RpcError) as info:
            c.kinematics(query, **body)
        assert info.value.type == error, (query, body, info.value)
    replies = c.session.get(c.keys.kinematics("pendulum"), payload=b"{not json", timeout=5.0)
    errs = [r.err for r in replies if r.err is not None]
    assert errs and b"DecodeError" in errs[0].payload.to_bytes()
    # Still serving after the errors.
    assert c.kinematics("com")["mass_kg"] == pytest.approx(robot.total_mass_kg)


def test_simulator_rpc_refuses_unknown_ops_and_misnamed_fields_with_a_typed_error_and_keeps_running(run):
    """A misnamed field is refused, never ignored (the scenario player's lock request once named its
    field ``kinds`` and the simulator, reading ``joints``, locked nothing)."""
    c = run.client
    before = c.sim("status")["decode_errors"].get("InvalidInputError", 0)
    bad = [("push", {"force": [10.0, 0.0, 0.0]}), ("terrain", {"kind": "slope", "angle": 5.0}),
           ("reset", {"hold_support": True}), ("stats", {"reset": True}), ("release", {"now": True}),
           ("status", {"verbose": True}), ("lock", {"joints": ["hip_yaw"], "kinds": ["hip_yaw"]})]
    for op, fields in bad:
        with pytest.raises(RpcError, match=rf"{op}: unknown fields") as info:
            c.sim(op, **fields)
        assert info.value.type == "InvalidInputError", (op, info.value)
    with pytest.raises(RpcError, match="op 'fly': expected reset, release, push"):
        c.sim("fly")
    status = c.sim("status")
    assert status["decode_errors"]["InvalidInputError"] == before + len(bad) + 1
    assert status["terrain"]["kind"] == "flat" and c.sim("lock", joints=[])["locked"] == []  # nothing applied


def test_mode_rpc_refuses_walk_with_a_reason(run):
    run.start_balancing()
    reply = run.client.mode("walk")
    assert not reply["ok"] and "WALK needs a walking policy for the 10dof robot (loaded: none)" in reply["reason"]
    assert reply["mode"] == "SLIDE"
    with pytest.raises(RpcError) as info:
        run.client.mode("fly")
    assert info.value.type == "InvalidInputError"


def test_emergency_stop_from_a_client_without_control_latches_damp(run):
    run.start_balancing()
    other = 777
    run.client.send_teleop(Teleop(client_id=other, speed_m_s=1.0))  # not holding control: ignored
    run.wait(0.2)
    assert run.client.telemetry[-1]["speed_command"][0] == 0.0
    run.client.send_teleop(Teleop(client_id=other, estop=True))
    run.wait(0.1)
    assert run.mode() == Mode.DAMP
    assert not run.client.mode("stand")["ok"]  # latched
    assert run.client.mode("stand", clear_estop=True)["ok"]
    run.client.mode("damp")


def _garbage(rng, valid: bytes, n: int):
    """Random, truncated, extended, wrong-version and NaN-carrying payloads."""
    out = []
    for i in range(n):
        kind = i % 5
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(0, 1000))))
        elif kind == 1:
            out.append(valid[: int(rng.integers(0, len(valid)))])
        elif kind == 2:
            out.append(valid + rng.bytes(int(rng.integers(1, 64))))
        elif kind == 3:
            out.append(bytes([int(rng.integers(2, 256))]) + valid[1:])
        else:
            b = bytearray(valid)
            off = 16 + 8 * int(rng.integers(0, (len(valid) - 16) // 8 - 2))
            b[off:off + 8] = np.float64(np.nan if rng.random() < 0.5 else np.inf).tobytes()
            out.append(bytes(b))
    return out


def test_10000_bad_payloads_on_each_key_stop_no_service(run, rng):
    from whleaper.wire.messages import encode_command, encode_state, encode_teleop
    start = run.start_balancing()
    run.wait(0.5)
    c = run.client
    before = c.mode()["counters"]["decode_errors"]
    sim_before = sum(c.sim("status")["decode_errors"].values())
    z = np.zeros(10)
    valid = {c.keys.state: encode_state(1, 0.0, [1, 0, 0, 0], [0, 0, 0], [0, 0, 9.81], z, z, z),
             c.keys.command: encode_command(1, 1, 0.0, z, z, z, z, z),
             c.keys.teleop: encode_teleop(Teleop(client_id=9))}
    pubs = {key: c.session.declare_publisher(key) for key in valid}
    for key, payload in valid.items():
        for i, junk in enumerate(_garbage(rng, payload, 10_000)):
            pubs[key].put(junk)
            if i % 50 == 49:
                time.sleep(0.002)  # about 20 kHz: more than the services' rates, less than their queues
    run.wait(1.0)
    assert run.stack.dead() == []
    after = c.mode()["counters"]["decode_errors"]
    sim_after = sum(c.sim("status")["decode_errors"].values())
    assert after - before >= 19_000  # state and teleop junk counted by the controller
    assert sim_after - sim_before >= 9_500  # command junk counted by the simulator
    assert run.mode() == Mode.SLIDE  # and the robot is still balancing
    assert math.dist(run.truth()["wheel_centre_m"][:2], start["wheel_centre_m"][:2]) < 0.2


def test_a_flood_of_stale_states_neither_displaces_the_real_ones_nor_starves_the_mode_rpc(run):
    """A replayed or second publisher of old states (valid payloads, t = 0.5 s) at a few kHz:
    each is counted and dropped, the real states keep being answered (lockstep runs at least half
    as fast as just before; when an old state could displace a newer one it ran 5-9x slower), the
    robot keeps balancing where it was, and the mode RPC (the way an emergency stop comes in)
    keeps answering within 0.5 s."""
    from whleaper.wire.messages import encode_state
    start = run.start_balancing()
    run.wait(0.2)
    t0 = time.monotonic()
    run.wait(1.0)
    rate_before = 1.0 / (time.monotonic() - t0)  # robot seconds per second
    c = run.client
    before = c.mode()
    z = np.zeros(10)
    old = encode_state(1, 0.5, [1, 0, 0, 0], [0, 0, 0], [0, 0, 9.81], z, z, z)
    pub = c.session.declare_publisher(c.keys.state)
    stop, sent = threading.Event(), [0]

    def flood():
        while not stop.is_set():
            for _ in range(10):
                pub.put(old)
            sent[0] += 10
            time.sleep(0.002)
    thread = threading.Thread(target=flood, daemon=True)
    rpc_s = []
    thread.start()
    try:
        started, t_end = time.monotonic(), run.robot_time() + 2.0
        while run.robot_time() < t_end:
            asked = time.monotonic()
            c.mode()
            rpc_s.append(time.monotonic() - asked)
            time.sleep(0.05)
        rate_during = 2.0 / (time.monotonic() - started)
    finally:
        stop.set()
        thread.join()
        pub.undeclare()
    after = c.mode()
    assert sent[0] > 2000
    dropped = (after["counters"]["stale_states"] - before["counters"]["stale_states"]
               + after["dropped_states"] - before["dropped_states"])
    assert dropped >= 0.5 * sent[0]  # every old state is counted (dropped in a batch or refused as stale)
    assert max(rpc_s) < 0.5
    assert rate_during >= 0.5 * rate_before, (rate_during, rate_before)
    assert after["mode"] == "SLIDE" and not after["fallen"]
    assert math.dist(run.truth()["wheel_centre_m"][:2], start["wheel_centre_m"][:2]) < 0.2


def test_simulator_and_controller_are_linked_directly_not_only_through_the_router(run):
    sim, ctl = run.client.sim("status")["zenoh"], run.client.mode()["zenoh"]
    assert ctl["zid"] in sim["peers"] and sim["zid"] in ctl["peers"]  # gossip through the router made the link
    assert sim["routers"] == ctl["routers"] and len(sim["routers"]) == 1


def test_killed_controller_leaves_the_motors_damping_within_20_ms_and_a_restart_stays_in_damp(run):
    run.start_balancing()
    run.wait(0.5)
    ctl = run.stack.children["controller"]
    ctl.kill()
    deadline = time.monotonic() + 10
    event = None
    while time.monotonic() < deadline and event is None:
        event = next((e for e in list(run.client.events) if e.get("kind") == "watchdog"), None)
        time.sleep(0.01)
    assert event is not None, "no watchdog event"
    assert event["t_s"] - event["last_command_t_s"] <= 0.020 + 1e-9
    assert run.client.sim("status")["damping"]
    run.stack.start_controller()
    run.client.telemetry.clear()
    run.wait(1.0)
    assert run.mode() == Mode.DAMP
    status = run.client.sim("status")
    assert status["damping"]  # the new controller sends disabled commands until asked
    assert run.client.mode("stand")["ok"]
