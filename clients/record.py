"""``whleaper record OUT.mcap``: records every message of one robot into an MCAP file (Foxglove opens it).

    whleaper record run.mcap                          # until Ctrl-C
    whleaper record run.mcap --seconds 30 --robot-id whleaper --connect tcp/127.0.0.1:7447

Subscribes to ``whleaper/<robot id>/**``. The zenoh callback only appends (key, payload, receive
time) to a bounded buffer and returns; when the buffer is full the message is dropped and counted
(zenoh's threads are never blocked). A writer thread drains the buffer into the file
(:class:`whleaper.wire.recording.RecordingWriter`: raw payloads, zstd chunks). Stops on Ctrl-C, SIGTERM
or after ``--seconds``; then prints one line per channel (messages, seq gaps, buffer drops) and
says whether anything was dropped. Exit 0, or 2 when the file cannot be written.

A disk that fills up (or the process's file size limit) ends the recording early, the file
finished with its summary before there is no room for it (``RecordingWriter``); the recorder says
so in a ``recording_stopped`` event and its log, goes on counting what it no longer records, and
exits 3 at the end. A file that cannot be opened is the same event, and exit 2.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections import Counter, deque
from pathlib import Path

from whleaper.errors import InvalidInputError
from whleaper.net.security import Bundle
from whleaper.net.transport import Service, add_common_arguments, log
from whleaper.wire.keys import Keys
from whleaper.wire.recording import RecordingStopped, RecordingWriter, topic_of
from whleaper.wire.rights import RIGHTS

NAME = "recorder"
#: Receive buffer: ~8 s of the stack's traffic at 6000 messages/s (about 2300/s when balancing).
DEFAULT_BUFFER = 50_000


def recorded_keys(keys: Keys, certs: Path | None) -> list[str]:
    """Every key of the robot (``whleaper/<id>/**``); on a station (``certs``), the keys its role
    may watch, named one by one: the robot's router matches no wildcard to narrower rights."""
    if certs is None:
        return [f"{keys.prefix}/**"]
    role = Bundle(Path(certs)).check().common_name()
    return [f"{keys.prefix}/{key}" for right in RIGHTS.get(role, ()) if right.action == "subscribe" for key in right.keys]


class Recorder(Service):
    def __init__(self, args: argparse.Namespace, writer: RecordingWriter):
        super().__init__(NAME, args)
        # A thread that wants the GIL waits at most this long: the zenoh callback is not held up
        # by the writer thread for the default 5 ms.
        sys.setswitchinterval(5e-4)
        self.writer = writer
        self.capacity = args.buffer
        self.buffer: deque[tuple[str, bytes, int]] = deque()
        self.received = 0
        self.dropped: Counter[str] = Counter()  # by key: the buffer was full
        self.high_water = 0  # the most messages waiting at once
        self.duration_s = 0.0
        self.write_errors: Counter[str] = Counter()
        self.stopped: str | None = None  # the recording ended early (the writer thread sets it)
        self._told_stopped = False
        self.keys_recorded = recorded_keys(self.keys, args.certs)
        self.subs = [self.session.declare_subscriber(key, self._on_sample) for key in self.keys_recorded]
        self._closing = threading.Event()  # no more samples come: drain the buffer and end
        self._drained = threading.Event()
        self._thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)

    def _on_sample(self, sample) -> None:
        # zenoh's thread: append and return (no blocking, no zenoh calls).
        t_ns = time.time_ns()
        self.received += 1
        if len(self.buffer) >= self.capacity:
            self.dropped[str(sample.key_expr)] += 1
            return
        self.buffer.append((str(sample.key_expr), sample.payload.to_bytes(), t_ns))

    def _write_loop(self) -> None:
        buf, writer = self.buffer, self.writer
        while True:
            closing = self._closing.is_set()  # read before the buffer: set, nothing more arrives
            if not buf:
                if closing:
                    break
                time.sleep(0.002)
                continue
            self.high_water = max(self.high_water, len(buf))
            while buf:
                key, payload, t_ns = buf.popleft()
                try:
                    writer.write(key, payload, t_ns)
                except RecordingStopped as exc:  # told by the main thread (events are published there)
                    self.write_errors[type(exc).__name__] += 1
                    self.stopped = str(exc)
                except Exception as exc:  # noqa: BLE001 - one bad write is counted, the recording goes on
                    self.write_errors[type(exc).__name__] += 1
        self._drained.set()

    def run(self, seconds: float | None, report_every: float) -> None:
        self._thread.start()
        self.ready()
        t0 = last = time.monotonic()
        last_count = 0
        while not self.stop.wait(0.05):
            now = time.monotonic()
            if self.stopped is not None and not self._told_stopped:
                self._told_stopped = True
                log(NAME, f"RECORDING STOPPED: {self.stopped}; {self.writer.path} keeps what came before")
                self.event("recording_stopped", f"the recording stopped: {self.stopped}", path=str(self.writer.path),
                           reason=self.stopped)
            if seconds is not None and now - t0 >= seconds:
                break
            if report_every > 0 and now - last >= report_every:
                n = self.received
                log(NAME, f"{now - t0:6.1f} s  {n} messages ({(n - last_count) / (now - last):.0f}/s), "
                    f"waiting {len(self.buffer)}, dropped {sum(self.dropped.values())}")
                last, last_count = now, n
        self.duration_s = time.monotonic() - t0

    def finish(self) -> dict:
        """Stops receiving, writes what is buffered, finishes the file; returns the counters."""
        for sub in self.subs:
            sub.undeclare()
        self._closing.set()
        self._drained.wait()
        dropped = {topic_of(k, self.keys.robot_id) or k: n for k, n in self.dropped.items()}
        counters = {"received": self.received, "dropped": dropped, "dropped_total": sum(dropped.values()),
                    "buffer_capacity": self.capacity, "buffer_high_water": self.high_water,
                    "write_errors": dict(self.write_errors), "seconds": round(self.duration_s, 3),
                    "not_recorded": self.writer.not_recorded, "stopped": self.stopped}
        self.writer.finish(counters)
        return counters


def report(writer: RecordingWriter, counters: dict, path: Path) -> list[str]:
    """The end-of-recording lines: one per channel, then the drops, stated either way."""
    lines = []
    dropped = counters["dropped"]
    for topic, c in writer.summary().items():
        seq = (f", seq {c['first_seq']}..{c['last_seq']}, missing {c['missing']}" if "missing" in c else "")
        lines.append(f"{topic}: {c['messages']} messages{seq}, dropped {dropped.get(topic, 0)}")
    for topic in sorted(set(dropped) - set(writer.counts)):
        lines.append(f"{topic}: 0 messages, dropped {dropped[topic]}")
    total = counters["dropped_total"]
    size = path.stat().st_size if path.exists() else 0
    lines.append(f"wrote {path} ({size / 1e6:.2f} MB, {counters['seconds']:.1f} s, {writer.invalid} invalid payloads); "
                 + (f"DROPPED {total} messages (receive buffer of {counters['buffer_capacity']} full)" if total
                    else "no message dropped"))
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper record", description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, metavar="OUT.mcap", help="the file to write (replaced if it exists)")
    add_common_arguments(parser)
    parser.add_argument("--seconds", type=float, help="stop after this long (default: on Ctrl-C/SIGTERM)")
    parser.add_argument("--buffer", type=int, default=DEFAULT_BUFFER, help="receive buffer [messages]")
    parser.add_argument("--report-every", type=float, default=5.0, help="progress line every N s (0: none)")
    args = parser.parse_args(argv)
    if args.buffer < 1:
        parser.error("--buffer: at least 1")
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # over the file size limit: an error to handle, not death
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        writer = RecordingWriter(args.out, args.robot_id, metadata={"started_at_ns": str(time.time_ns())})
    except (OSError, InvalidInputError) as exc:
        log(NAME, f"cannot record to {args.out}: {exc}")
        _tell_not_started(args, f"cannot record to {args.out}: {exc}")
        return 2
    try:
        recorder = Recorder(args, writer)
    except BaseException:
        writer.finish({"error": "the recorder did not start"})
        raise
    try:
        log(NAME, f"recording {', '.join(recorder.keys_recorded)} into {args.out}")
        recorder.run(args.seconds, args.report_every)
        counters = recorder.finish()
    finally:
        recorder.close()
    for line in report(writer, counters, args.out):
        print(f"[{NAME}] {line}", flush=True)
    if counters["stopped"] is not None:
        print(f"[{NAME}] the recording stopped early: {counters['stopped']}; {counters['not_recorded']} messages "
              "after it not recorded", flush=True)
        return 3
    return 0


def _tell_not_started(args: argparse.Namespace, reason: str) -> None:
    """The ``recording_stopped`` event of a recording that could not start (best effort: the
    robot's router may be unreachable too)."""
    try:
        service = Service(NAME, args)
    except Exception:  # noqa: BLE001 - the log line has said it already
        return
    try:
        service.events_heard(2.0)  # a session just opened: the subscribers known first
        service.event("recording_stopped", f"the recording did not start: {reason}", path=str(args.out), reason=reason)
        time.sleep(0.2)  # delivered before the session closes
    finally:
        service.close()


if __name__ == "__main__":
    sys.exit(main())
