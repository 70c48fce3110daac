"""``whleaper replay FILE.mcap``: publishes a recording again, at its recorded pace, so a dashboard or
any client can be developed without a robot.

    whleaper replay run.mcap --robot-id replay --connect tcp/127.0.0.1:7447
    whleaper replay run.mcap --speed 2 --loop

Every message goes out on its key (the topic under ``whleaper/<robot id>/``, the target robot id
by default the recorded one), byte for byte as recorded, at the recorded log times (divided by
``--speed``). ``<topic>/invalid`` channels (junk the recorder set apart) are skipped unless
``--with-invalid`` (then they go out on their original key). Before the first message it waits
(up to ``--wait`` s) until a subscriber matches every key, so nothing goes nowhere. With
``--loop`` the file plays again from the start until Ctrl-C (the seqs then start over).

Do not replay into a running stack's robot id: the controller would take the recorded states as
its robot's.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from whleaper.errors import InvalidInputError
from whleaper.net.transport import add_common_arguments, log, open_session
from whleaper.wire.keys import check_robot_id
from whleaper.wire.recording import RecordingError, channel_info, key_of, read_messages, read_metadata

NAME = "replay"
COARSE_SLEEP_S = 0.002  # ahead of the schedule by more than this: sleep; else publish at once


def plan(path: Path, with_invalid: bool) -> tuple[str | None, dict[str, str]]:
    """The recorded robot id and topic → key suffix of every channel to replay."""
    meta = read_metadata(path).get("whleaper", {})
    topics = {}
    for topic, info in channel_info(path).items():
        base = info["metadata"].get("invalid_of")
        if base is not None:
            if with_invalid:
                topics[topic] = base
            continue
        topics[topic] = topic
    return meta.get("robot_id"), topics


def wait_matching(publishers: dict, stop: threading.Event, timeout_s: float) -> list[str]:
    """Waits until every publisher has a matching subscriber; returns the keys still unmatched."""
    deadline = time.monotonic() + timeout_s
    while True:
        unmatched = [k for k, p in publishers.items() if not p.matching_status.matching]
        if not unmatched or time.monotonic() >= deadline or stop.is_set():
            return unmatched
        time.sleep(0.01)


def play_once(path: Path, publishers: dict, topics: dict[str, str], speed: float, stop: threading.Event,
              report_every: float) -> tuple[int, float]:
    """Publishes the file once at its pace; returns (messages, seconds)."""
    t0 = first_ns = None
    sent = 0
    last_report = time.monotonic()
    for msg in read_messages(path, topics=list(topics), decode=False):
        if stop.is_set():
            break
        if first_ns is None:
            first_ns, t0 = msg.log_time_ns, time.perf_counter()
        due = t0 + (msg.log_time_ns - first_ns) * 1e-9 / speed
        ahead = due - time.perf_counter()
        if ahead > COARSE_SLEEP_S:
            time.sleep(ahead - COARSE_SLEEP_S / 2)
        publishers[topics[msg.topic]].put(msg.data)
        sent += 1
        if report_every > 0 and time.monotonic() - last_report >= report_every:
            last_report = time.monotonic()
            log(NAME, f"{(msg.log_time_ns - first_ns) * 1e-9:6.1f} s of the recording, {sent} messages")
    return sent, (time.perf_counter() - t0) if t0 is not None else 0.0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper replay", description=__doc__.splitlines()[0])
    parser.add_argument("file", type=Path, metavar="FILE.mcap")
    add_common_arguments(parser)
    parser.set_defaults(robot_id=None)
    parser.add_argument("--speed", type=float, default=1.0, help="pace relative to the recording (2: twice as fast)")
    parser.add_argument("--loop", action="store_true", help="play again from the start until Ctrl-C")
    parser.add_argument("--with-invalid", action="store_true", help="also publish the junk the recorder set apart")
    parser.add_argument("--wait", type=float, default=10.0, help="longest wait for subscribers before the first message [s]")
    parser.add_argument("--report-every", type=float, default=5.0, help="progress line every N s (0: none)")
    args = parser.parse_args(argv)
    if not args.speed > 0:
        parser.error("--speed: must be > 0")
    try:
        recorded_id, topics = plan(args.file, args.with_invalid)
        args.robot_id = check_robot_id(args.robot_id or recorded_id or "whleaper")
    except (OSError, RecordingError, InvalidInputError) as exc:
        log(NAME, f"cannot replay {args.file}: {exc}")
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_session(args)
    try:
        suffixes = sorted(set(topics.values()))
        # Blocking, not dropping: a slow subscriber delays the replay instead of losing messages.
        pubs = {s: session.declare_publisher(key_of(s, args.robot_id), congestion_control=zenoh.CongestionControl.BLOCK)
                for s in suffixes}
        unmatched = wait_matching(pubs, stop, args.wait)
        if unmatched:
            log(NAME, f"no subscriber of {', '.join(unmatched)} after {args.wait:g} s: publishing anyway")
        log(NAME, f"replaying {args.file} ({', '.join(sorted(topics))}) as robot {args.robot_id!r} at {args.speed:g}x")
        print(f"READY {NAME}", flush=True)
        passes = 0
        while not stop.is_set():
            sent, seconds = play_once(args.file, pubs, topics, args.speed, stop, args.report_every)
            passes += 1
            log(NAME, f"pass {passes}: {sent} messages in {seconds:.2f} s")
            if not args.loop:
                break
        time.sleep(0.2)  # the last batch leaves before the session closes
        for p in pubs.values():
            p.undeclare()
    except RecordingError as exc:
        log(NAME, str(exc))
        return 2
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
