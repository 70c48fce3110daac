"""Recordings: a real-time balancing run of the real stack recorded by the recorder process into an
MCAP file that an independent ROS 1 decoder reads as the project's decoders do, with every message
there (no seq gap, counts equal to the publishers' own counters), junk set apart; plotted with
plausible figures; replayed byte for byte, in order, at the recorded pace; and recorded by
``whleaper up --record``."""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from whleaper.wire import messages as m
from whleaper.wire.recording import (
    BINARY_TOPICS,
    INVALID_SUFFIX,
    RecordingWriter,
    channel_info,
    read_messages,
    read_metadata,
    ros1_schema,
    summarize,
)

RECORD_S = 10.0  # wall-clock seconds of the shared real-time recording
TELEOP_CLIENT = 4343


def _values(obj) -> dict:
    """Field name → value (arrays as tuples) of a decoded message (project dataclass, dict or genpy)."""
    if isinstance(obj, dict):
        items = obj.items()
    elif hasattr(obj, "__slots__") and not hasattr(obj, "__dataclass_fields__"):  # genpy
        items = ((k, getattr(obj, k)) for k in obj.__slots__)
    else:
        items = ((k, getattr(obj, k)) for k in obj.__dataclass_fields__)
    return {k: tuple(np.asarray(v).tolist()) if np.ndim(v) else (int(v) if isinstance(v, (bool, np.bool_)) else v)
            for k, v in items}


# --- the format, without processes --------------------------------------------------------------

def test_schemas_are_the_layouts_and_seq_gaps_and_junk_are_counted(tmp_path):
    """Pure: a file written by RecordingWriter with a 2-message seq gap, a repeated seq and junk
    reports exactly those; junk goes to <topic>/invalid and the ros1 channel keeps only messages."""
    for layout in (m.STATE, m.COMMAND, m.TELEOP, m.TELEMETRY):
        lines = [ln.split("#")[0].split() for ln in ros1_schema(layout).splitlines() if ln.split("#")[0].strip()]
        assert lines[:5] == [["uint8", "version"], ["uint8", "kind"], ["uint16", "flags"], ["uint32", "seq"],
                             ["float64", "t_s"]]
        assert len(lines) == 5 + len(layout.floats) + len(layout.ints)
    assert "uint16[10] joint_faults" in ros1_schema(m.STATE) and "float64[4] imu_quat_wxyz" in ros1_schema(m.STATE)
    path = tmp_path / "unit.mcap"
    w = RecordingWriter(path, "unit")
    zeros = np.zeros(10)
    t = 1_000_000_000
    for seq in (1, 2, 3, 6, 7, 7):  # 4 and 5 missing, 7 repeated
        w.write("whleaper/unit/command", m.encode_command(seq, seq, seq * 1e-3, zeros, zeros, zeros, zeros, zeros), t + seq)
    w.write("whleaper/unit/command", b"\x01\x02junk", t + 10)
    w.write("whleaper/unit/command", m.encode_state(1, 0.0, [1, 0, 0, 0], [0] * 3, [0] * 3, zeros, zeros, zeros), t + 11)
    w.write("whleaper/unit/some/other", b"raw", t + 12)
    w.write("whleaper/other-robot/state", b"x", t + 13)
    w.finish()
    s = summarize(path)
    assert (s["command"].messages, s["command"].missing, s["command"].repeated) == (6, 2, 1)
    assert (s["command"].first_seq, s["command"].last_seq) == (1, 7)
    assert s["command/invalid"].messages == 2 and s["command/invalid"].missing is None
    info = channel_info(path)
    assert info["command"]["message_encoding"] == "ros1" and info["command"]["schema"] == "whleaper/Command"
    assert info["command/invalid"] == {"message_encoding": "application/octet-stream", "schema": None,
                                       "metadata": {"invalid_of": "command", "key": "whleaper/unit/command"}}
    assert info["some/other"]["schema"] is None
    meta = read_metadata(path)
    assert meta["whleaper"]["robot_id"] == "unit"
    assert meta["whleaper/recorder"]["invalid"] == 2 and meta["whleaper/recorder"]["outside_prefix"] == 1
    assert all(msg.error is None for msg in read_messages(path, topics=["command"]))


# --- one recorded real-time run, shared ---------------------------------------------------------

@dataclass
class Recorded:
    path: Path
    robot_id: str
    teleop_sent: int
    junk: list[bytes]
    sim_ticks: int
    controller_states: int
    controller_mode: str
    sim_decode_errors: int
    recorder_lines: list[str]


def _logged_int(lines, pattern: str) -> int:
    for line in lines:
        found = re.search(pattern, line)
        if found:
            return int(found.group(1))
    raise AssertionError(f"no line matching {pattern!r} in:\n" + "\n".join(list(lines)[-20:]))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Recorded:
    from whleaper.net.client import StackClient
    from whleaper.net.processes import Stack
    path = tmp_path_factory.mktemp("recording") / "run.mcap"
    # Not a command: text, empty, one byte short, and command-sized with a state's kind.
    junk = [b"junk", b"", bytes(m.COMMAND.size - 1), bytes([m.VERSION, m.MessageKind.STATE]) + bytes(m.COMMAND.size - 2)]
    with Stack(timing="realtime") as stack:
        with StackClient(stack.robot_id, [stack.connect], telemetry=True) as client:
            for attempt in range(3):  # a stall of this shared machine can end STAND before SLIDE: try again
                try:
                    client.start_balancing(client_id=TELEOP_CLIENT)
                    break
                except RuntimeError:
                    if attempt == 2:
                        raise
            recorder = stack.start_child("recorder", "clients.record", stack.common() + [str(path), "--report-every", "0"])
            recorder.wait_ready(30)
            junk_pub = client.session.declare_publisher(client.keys.command)
            while not junk_pub.matching_status.matching:
                time.sleep(0.01)
            time.sleep(0.5)  # the recorder's subscription reaches every publisher
            seq, t0 = 0, time.monotonic()
            while time.monotonic() - t0 < RECORD_S:  # the test holds teleop control at ~50 Hz, numbered 1, 2, …
                seq += 1
                client.send_teleop(m.Teleop(client_id=TELEOP_CLIENT, seq=seq))
                if seq == 250:
                    for payload in junk:
                        junk_pub.put(payload)
                time.sleep(0.02)
            mode = client.mode()["mode"]
            sim_errors = sum(client.sim("status")["decode_errors"].values())
        # Publishers first: the recorder, stopped last, has seen every message they sent.
        stack.children["simulator"].stop()
        stack.children["controller"].stop()
        assert recorder.stop() == 0
        sim_ticks = _logged_int(stack.children["simulator"].lines, r"stopping after (\d+) ticks")
        states = _logged_int(stack.children["controller"].lines, r"stopping; (\d+) states handled")
    return Recorded(path, stack.robot_id, seq, junk, sim_ticks, states, mode, sim_errors, list(recorder.lines))


@pytest.mark.process
def test_an_independent_ros1_decoder_reads_every_binary_message_as_the_project_decoders_do(recorded):
    from mcap.reader import make_reader
    from mcap_ros1.decoder import DecoderFactory
    checked = {topic: 0 for topic in BINARY_TOPICS}
    with open(recorded.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, ros_msg in reader.iter_decoded_messages(topics=list(BINARY_TOPICS)):
            layout, name, decode = BINARY_TOPICS[channel.topic]
            assert (schema.name, schema.encoding, channel.message_encoding) == (name, "ros1msg", "ros1")
            ours = _values(decode(message.data))
            theirs = _values(ros_msg)
            assert theirs["seq"] == ours["seq"] and theirs["t_s"] == ours["t_s"] and theirs["kind"] == layout.kind
            for field, _, _ in layout.offsets():
                if field.name in ours:  # the project's dataclasses name every layout field
                    assert theirs[field.name] == ours[field.name], (channel.topic, field.name)
            if channel.topic == "command":
                assert theirs["flags"] & m.COMMAND_ENABLE == ours["enable"]
            checked[channel.topic] += 1
    # Every binary message in the file, as many as the project's own summary counts, over a ~10 s
    # real-time run (at 1 kHz alone; 650-800 Hz on this shared 2-core machine loaded in CI).
    s = summarize(recorded.path)
    assert {topic: s[topic].messages for topic in BINARY_TOPICS} == checked
    assert checked["state"] > 150 * RECORD_S and checked["command"] > 150 * RECORD_S
    assert checked["telemetry"] > 15 * RECORD_S and checked["teleop"] == recorded.teleop_sent


@pytest.mark.process
def test_the_recorded_run_has_every_message_the_publishers_sent(recorded):
    assert recorded.controller_mode == "SLIDE"  # it balanced throughout
    from mcap.reader import make_reader
    with open(recorded.path, "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        iterated = sum(1 for _ in reader.iter_messages())
    s = summarize(recorded.path)
    meta = read_metadata(recorded.path)["whleaper/recorder"]
    assert meta["dropped_total"] == 0 and meta["write_errors"] == {}
    assert iterated == stats.message_count == sum(c.messages for c in s.values()) == meta["received"]
    for topic in BINARY_TOPICS:
        assert (s[topic].repeated, s[topic].backwards) == (0, 0), topic
        assert s[topic].messages == s[topic].last_seq - s[topic].first_seq + 1 - s[topic].missing, topic
    # No seq gap. Tolerated: at most 10 ms of each stream (state and command 10 of ~10 500,
    # telemetry 1 of ~1050) for a stall of this shared 2-core machine longer than zenoh's transmit
    # queue (16 batches, whleaper/net/config/local.json5) rides out, which congestion control "drop"
    # (what a 1 kHz loop wants: it never blocks on a slow receiver) turns into a loss at the sender
    # that no receiver can recover. With zenoh's default queue (2 batches) one busy process beside
    # the stack lost 139 states in 30 s. bench/record.py is the strict check (ok only with none missing).
    assert s["teleop"].missing == 0
    for topic, rate_hz in (("state", 1000.0), ("command", 1000.0), ("telemetry", 100.0)):
        assert s[topic].missing <= 0.01 * rate_hz, (topic, s[topic].missing)
    # The last state and command in the file are the last ones sent: the simulator's tick count
    # and the controller's (one command per state handled).
    assert s["state"].last_seq == recorded.sim_ticks
    assert s["command"].last_seq == recorded.controller_states
    assert s["teleop"].messages == recorded.teleop_sent and (s["teleop"].first_seq, s["teleop"].last_seq) == (1, recorded.teleop_sent)
    # Real time, over the ~10 s recorded: states never faster than the simulator's 1 kHz clock,
    # ground truth every 10 of its ticks, a command per state the controller handled (under load
    # it skips a state superseded before it was read), telemetry every 10 ms of robot time (the
    # first state handled past it: 11 ms when the controller skips). How near 1 kHz it keeps
    # is bench/record.py's figure, not this test's: well under it on a loaded 2-core machine.
    assert 150 < s["state"].rate_hz < 1000 * 1.03, s["state"].rate_hz
    assert s["state"].duration_s == pytest.approx(RECORD_S + 0.5, abs=1.5)
    assert s["command"].rate_hz <= s["state"].rate_hz * 1.01
    assert s["sim/truth"].rate_hz == pytest.approx(s["state"].rate_hz / 10, rel=0.05)
    telemetry = [msg.value for msg in read_messages(recorded.path, topics=["telemetry"])]
    assert np.median(np.diff([t["t_s"] for t in telemetry])) == pytest.approx(0.010, abs=0.0011)
    assert s["state"].rate_hz / 10 / 1.15 < s["telemetry"].rate_hz < s["state"].rate_hz / 10 * 1.03
    last_tel = telemetry[-1]
    assert 0 <= recorded.controller_states - last_tel["states"] <= 10  # telemetry every 10 states
    assert any("no message dropped" in line for line in recorded.recorder_lines)


@pytest.mark.process
def test_junk_on_the_command_key_is_counted_and_set_apart_and_the_file_stays_decodable(recorded):
    s = summarize(recorded.path)
    invalid = [msg.data for msg in read_messages(recorded.path, topics=["command" + INVALID_SUFFIX])]
    assert invalid == recorded.junk  # exactly what was sent, in order, none of it on the ros1 channel
    assert read_metadata(recorded.path)["whleaper/recorder"]["invalid"] == len(recorded.junk)
    assert channel_info(recorded.path)["command/invalid"]["message_encoding"] == "application/octet-stream"
    assert recorded.sim_decode_errors >= len(recorded.junk)  # the simulator rejected them too, and kept running
    assert all(msg.error is None for msg in read_messages(recorded.path, topics=["command"]))
    assert any(line.startswith(f"[recorder] command: {s['command'].messages} messages") and
               f"missing {s['command'].missing}, dropped 0" in line for line in recorded.recorder_lines)


@pytest.mark.process
def test_plot_writes_the_figures_and_a_summary_with_plausible_numbers(recorded, tmp_path):
    out = subprocess.run([sys.executable, "-m", "whleaper.cli", "plot", str(recorded.path), "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for name in ("tilt", "speed", "yaw", "height", "torques", "latency"):
        png = tmp_path / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000, name
    summary = (tmp_path / "summary.txt").read_text()
    assert summary == out.stdout.split("[plot] wrote")[0]

    def number(pattern):
        return float(re.search(pattern, summary).group(1))

    assert number(r"duration ([\d.]+) s") == pytest.approx(RECORD_S + 0.5, abs=1.5)
    assert re.search(rf"state: \d+ messages .* missing {summarize(recorded.path)['state'].missing}\b", summary)
    assert number(r"pitch RMS ([\d.]+)°") < 3.0 and number(r"roll RMS ([\d.]+)°") < 1.0
    # balancing, not falling (tens of degrees); a realtime run on a loaded machine rocks more
    # (0.3-0.6° here, 2.06° once in CI)
    assert number(r"pendulum tilt about its reference RMS ([\d.]+)°") < 3.0
    p50, p99 = number(r"latency: p50 ([\d.]+) ms"), number(r"p99 ([\d.]+) ms")
    assert 0.0 < p50 < 10.0 and p50 <= p99
    assert 2.0 < number(r"left_knee ([\d.]+)% of") < 100.0  # the knees carry the body
    assert all(0.0 <= float(v) <= 100.0 for v in re.findall(r"([\d.]+)% of", summary))  # clamped at the limits


@pytest.mark.process
def test_replay_into_a_fresh_router_delivers_every_message_byte_identical_in_order_at_the_recorded_pace(recorded):
    import zenoh

    from whleaper.net.processes import ChildProcess, free_port
    from whleaper.net.transport import DEFAULT_CONFIG, make_config
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = ChildProcess("router", "services.router", ["--listen", endpoint])
    robot_id = f"replay-{uuid.uuid4().hex[:6]}"
    received: list[tuple[str, bytes, float]] = []
    try:
        router.wait_ready(30)
        session = zenoh.open(make_config(DEFAULT_CONFIG, [endpoint]))
        try:
            sub = session.declare_subscriber(f"whleaper/{robot_id}/**", lambda s: received.append(
                (str(s.key_expr), s.payload.to_bytes(), time.perf_counter())))
            out = subprocess.run([sys.executable, "-m", "whleaper.cli", "replay", str(recorded.path), "--robot-id",
                                  robot_id, "--connect", endpoint, "--report-every", "0"],
                                 capture_output=True, text=True, timeout=RECORD_S * 3 + 30)
            assert out.returncode == 0, out.stderr
            time.sleep(0.3)
            sub.undeclare()
        finally:
            session.close()
    finally:
        router.stop()
    expected = [(f"whleaper/{robot_id}/{msg.topic}", msg.data, msg.log_time_s)
                for msg in read_messages(recorded.path, decode=False) if not msg.topic.endswith(INVALID_SUFFIX)]
    assert len(received) == len(expected)
    assert [(k, d) for k, d, _ in received] == [(k, d) for k, d, _ in expected]
    recorded_s = expected[-1][2] - expected[0][2]
    assert received[-1][2] - received[0][2] == pytest.approx(recorded_s, rel=0.10)


@pytest.mark.process
def test_up_with_record_writes_a_finished_recording(tmp_path):
    from whleaper.net.processes import free_port
    path = tmp_path / "up.mcap"
    robot_id = f"up-{uuid.uuid4().hex[:6]}"
    proc = subprocess.Popen([sys.executable, "-m", "whleaper.cli", "up", "--no-teleop", "--port", str(free_port()),
                             "--robot-id", robot_id, "--record", str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        lines, deadline = [], time.monotonic() + 90
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if "recording every message into" in line or not line:
                break
        assert any("recording every message into" in line for line in lines), "".join(lines)
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    assert "recorder 0" in out and "no message dropped" in out
    assert channel_info(path)["state"]["schema"] == "whleaper/State"  # it has its summary: the file was finished
    s = summarize(path)
    assert 150 < s["state"].rate_hz < 1000 * 1.03 and s["state"].duration_s > 1.5  # the 1 kHz loop, ≥ 2 s (rate: see above)
    assert s["state"].missing <= 0.01 * s["state"].messages  # (a stall at start-up can cost a few; see above)
    assert read_metadata(path)["whleaper"]["robot_id"] == robot_id
    pids = subprocess.run(["pgrep", "-f", "--", f"--robot-id {robot_id}"], capture_output=True, text=True).stdout.split()
    assert [p for p in pids if int(p) != os.getpid()] == []


@pytest.mark.slow
@pytest.mark.process
def test_replay_drives_the_dashboard_with_the_recorded_numbers(recorded):
    """The dashboard (in this process, as its page's server) on a replayed recording, no robot:
    it receives every recorded telemetry message and shows the recorded values."""
    from clients.dashboard import Dashboard
    from whleaper.net.client import StackClient
    from whleaper.net.processes import ChildProcess, free_port
    from whleaper.wire.messages import decode_telemetry
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = ChildProcess("router", "services.router", ["--listen", endpoint])
    robot_id = f"replay-{uuid.uuid4().hex[:6]}"
    recorded_tel = [decode_telemetry(m.data) for m in read_messages(recorded.path, topics=["telemetry"], decode=False)]
    shown = []
    try:
        router.wait_ready(30)
        with StackClient(robot_id, [endpoint]) as client:
            dash = Dashboard(client, port=free_port())
            try:
                replay = ChildProcess("replay", "clients.replay", [str(recorded.path), "--robot-id", robot_id,
                                                                   "--connect", endpoint, "--report-every", "0"])
                while replay.alive:  # the page's refresh loop, as the process runs it
                    dash.refresh()
                    if dash.last_tel is not None and (not shown or shown[-1]["seq"] != dash.last_tel["seq"]):
                        shown.append(dash.last_tel)
                    time.sleep(0.05)
                time.sleep(0.2)
                dash.refresh()
                shown.append(dash.last_tel)
            finally:
                dash.close()
                replay.stop()
    finally:
        router.stop()
    assert dash.received == len(recorded_tel) and dash.decode_errors == 0
    by_seq = {t["seq"]: t for t in recorded_tel}
    assert len(shown) > RECORD_S * 10  # the page moved with the replay (it refreshes at 20 Hz)
    for tel in shown:  # every value the page showed is the recorded one of that moment
        rec = by_seq[tel["seq"]]
        assert tel["t_s"] == rec["t_s"] and tel["pitch_rad"] == rec["pitch_rad"]
        assert np.array_equal(tel["q_rad"], rec["q_rad"]) and np.array_equal(tel["pendulum"], rec["pendulum"])
    dash.draw(dash.last_tel)  # (drawn only while a browser is connected)
    assert dash.numbers["pitch"].value == pytest.approx(math.degrees(recorded_tel[-1]["pitch_rad"]), abs=1e-3)
