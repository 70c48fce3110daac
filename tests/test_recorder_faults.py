"""A recorder that cannot write: a full disk (a small tmpfs), a file size limit, a path that cannot
be opened. Each is told as a ``recording_stopped`` event, the stack goes on, and the file keeps
what came before, readable, with its summary."""

import os
import resource
import signal
import subprocess
import sys
import textwrap

import pytest
from conftest import wait_until

from whleaper.net.processes import Stack
from whleaper.wire.recording import SUMMARY_RESERVE_BYTES, read_metadata, summarize

pytestmark = pytest.mark.process

#: Writes synthetic telemetry-sized payloads until the writer stops; prints what it recorded.
_FILL = textwrap.dedent("""
    import json, os, sys, time
    from whleaper.wire.recording import RecordingStopped, RecordingWriter
    w = RecordingWriter(sys.argv[1], "fill", chunk_size=256 << 10)
    rng = os.urandom  # incompressible: the chunks are as large as their payloads
    n = 0
    try:
        for n in range(1, 200_000):
            w.write("whleaper/fill/events", rng(200), time.time_ns())
    except RecordingStopped as exc:
        print(json.dumps({"recorded": n - 1, "stopped": str(exc), "not_recorded": w.not_recorded}))
""")


def _check_finished(path, recorded: int) -> None:
    """The file is a finished recording: its summary counts exactly the messages written."""
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert stats.message_count == recorded == summarize(path)["events"].messages
    assert "stopped" in read_metadata(path)["whleaper/recorder"]


def test_a_file_size_limit_ends_the_recording_finished_before_the_limit():
    """Under RLIMIT_FSIZE = 3 MB the writer stops with room to spare for its summary: the file is
    under the limit, finished, and holds every message written before the stop."""
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "run.mcap")
        limit = 3 << 20

        def limited():
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
        out = subprocess.run([sys.executable, "-c", _FILL, path], capture_output=True, text=True, timeout=120,
                             preexec_fn=limited)
        assert out.returncode == 0, out.stderr
        import json
        got = json.loads(out.stdout)
        size = os.path.getsize(path)
        assert limit - size >= SUMMARY_RESERVE_BYTES // 4 and size > 1 << 20, (size, got)  # stopped near, not at, the limit
        assert "under the file size limit" in got["stopped"] and got["not_recorded"] == 1
        _check_finished(path, got["recorded"])


def test_a_full_tmpfs_ends_the_recording_finished_before_the_disk_is_full(tmp_path):
    """A 4 MB tmpfs of its own (a mount namespace, root mapped in a user namespace: no privilege
    needed): the recording stops before the disk is full, finished and readable after."""
    namespaces = ["unshare", "--user", "--map-root-user", "--mount"]
    probe = subprocess.run([*namespaces, "true"], capture_output=True, text=True, timeout=30)
    if probe.returncode != 0:  # the file size limit test above covers the behaviour without them
        pytest.skip(f"this machine refuses user and mount namespaces ({probe.stderr.strip()})")
    mount = tmp_path / "small"
    mount.mkdir()
    script = f"mount -t tmpfs -o size=4m tmpfs {mount} && {sys.executable} -c '{_FILL}' {mount}/run.mcap " \
             f"&& cp {mount}/run.mcap {tmp_path}/copy.mcap && df -B1 --output=avail {mount} | tail -1"
    out = subprocess.run([*namespaces, "sh", "-c", script],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    import json
    got, free = json.loads(out.stdout.splitlines()[0]), int(out.stdout.splitlines()[-1])
    assert free >= SUMMARY_RESERVE_BYTES // 4, free  # the disk was never filled
    assert "left on the disk" in got["stopped"]
    _check_finished(tmp_path / "copy.mcap", got["recorded"])


def test_the_recorder_of_a_running_stack_tells_a_full_file_and_a_bad_path_and_the_stack_goes_on(tmp_path):
    """``whleaper record`` under a 2.5 MB file size limit beside a balancing stack: it publishes
    ``recording_stopped`` when the file is near the limit, the robot goes on balancing in SLIDE,
    and at Ctrl-C the recorder exits 3 with the file finished. A path it cannot open: the same
    event, exit 2."""
    from whleaper.net.client import StackClient
    with Stack(timing="realtime") as stack, StackClient(stack.robot_id, [stack.connect], telemetry=True,
                                                        events=True) as client:
        client.start_balancing()
        limit = int(2.5 * (1 << 20))

        def limited():
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
        path = tmp_path / "run.mcap"
        rec = subprocess.Popen([sys.executable, "-m", "clients.record", str(path), *stack.common()],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=limited)
        try:
            event = wait_until(lambda: next((e for e in list(client.events) if e.get("kind") == "recording_stopped"),
                                            None), 90, 0.05)
            assert event["source"] == "recorder" and event["path"] == str(path) and "file size limit" in event["reason"]
            ticks = client.sim("stats")["ticks"]
            client.wait_robot_time(1.0)
            assert client.sim("stats")["ticks"] > ticks + 300 and client.mode()["mode"] == "SLIDE"  # the stack goes on
            assert rec.poll() is None  # the recorder too, counting what it no longer records
        finally:
            rec.send_signal(signal.SIGINT)
            out, _ = rec.communicate(timeout=60)
        assert rec.returncode == 3 and "the recording stopped early" in out, out
        assert os.path.getsize(path) < limit
        meta = read_metadata(path)["whleaper/recorder"]
        from mcap.reader import make_reader
        with open(path, "rb") as f:
            assert make_reader(f).get_summary().statistics.message_count == sum(
                c["messages"] for c in meta["channels"].values()) > 1000
        blocked = tmp_path / "a-file"
        blocked.write_text("not a directory")
        before = len(client.events)
        out = subprocess.run([sys.executable, "-m", "clients.record", str(blocked / "run.mcap"), *stack.common()],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and "cannot record to" in out.stdout + out.stderr
        event = wait_until(lambda: next((e for e in list(client.events)[before:] if e.get("kind") == "recording_stopped"),
                                        None), 10, 0.05)
        assert "did not start" in event["message"] and event["path"] == str(blocked / "run.mcap")

