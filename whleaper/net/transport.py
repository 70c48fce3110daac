"""zenoh plumbing shared by the services and clients: configuration, sessions, readiness, events.

Every process is its own zenoh session (docs/design.md §2). ``--config`` picks a json5 file (default
``whleaper/net/config/local.json5``: loopback only, multicast scouting off, connect to the stack's
router); ``--connect``/``--listen`` replace its endpoints; ``--robot-id`` picks the key space.
``--certs DIR`` (a bundle from ``whleaper certs``) makes the process a client of a robot's router
over mutual TLS, with ``whleaper/net/config/network.json5`` as its default (docs/security.md).

Readiness: a service prints ``READY <name>`` on stdout (and declares a liveliness token
``whleaper/<id>/alive/<name>``) once everything it serves is declared; the launcher and the tests
wait for that line instead of sleeping.

zenoh rules followed here: callbacks never block and never call zenoh (they hand data to the main
thread), and sessions are closed explicitly (an unclosed session can hang the process at exit).
"""

from __future__ import annotations

import argparse
import gc
import ipaddress
import json
import os
import select
import signal
import sys
import threading
import time
from collections import Counter, deque
from pathlib import Path

import numpy as np
import zenoh

from whleaper.modes.motors import clamp_packed, packed_bounds, packed_views
from whleaper.resources import ZENOH_CONFIG_DIR
from whleaper.wire.error_types import reportable
from whleaper.wire.keys import Keys
from whleaper.wire.messages import COMMAND, COMMAND_ENABLE, VERSION, DecodeError, MessageKind, encode_json, error_reply

CONFIG_DIR = ZENOH_CONFIG_DIR
DEFAULT_CONFIG = CONFIG_DIR / "local.json5"
NETWORK_CONFIG = CONFIG_DIR / "network.json5"  # an operator station: a TLS client of the robot's router
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
#: Timing samples a service keeps for its statistics (the latest 10 min at 1 kHz): bounded, so a
#: service that runs for days does not grow.
STATS_WINDOW = 600_000


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot-id", default=os.environ.get("WHLEAPER_ROBOT_ID", "whleaper"),
                        help="key space whleaper/<robot id>/… (default: $WHLEAPER_ROBOT_ID or 'whleaper')")
    parser.add_argument("--config", type=Path, default=None,
                        help="zenoh json5 configuration (default: local.json5, or network.json5 with --certs)")
    parser.add_argument("--certs", type=Path, default=os.environ.get("WHLEAPER_CERTS") or None, metavar="DIR",
                        help="this station's certificate bundle (ca.pem, cert.pem, key.pem from `whleaper certs`): "
                             "connect to the robot over mutual TLS, e.g. --connect tls/robot.local:7448 "
                             "(default: $WHLEAPER_CERTS)")
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; replaces the config's)")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="zenoh endpoint to listen on (repeatable; replaces the config's)")


def _host(endpoint: str) -> str:
    """``tcp/127.0.0.1:7447`` → ``127.0.0.1``; ``tcp/[::1]:7447`` → ``::1``."""
    address = endpoint.split("/", 1)[-1].split("#", 1)[0].split("?", 1)[0]
    host = address.rsplit(":", 1)[0]
    return host.strip("[]")


def is_loopback(endpoint: str) -> bool:
    """Whether a zenoh endpoint (``tcp/127.0.0.1:7447``) or a bare host (``::1``) is this machine only."""
    host = _host(endpoint) if "/" in endpoint else endpoint.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def make_config(path: Path | None = None, connect: list[str] | None = None, listen: list[str] | None = None,
                mode: str | None = None, certs: Path | None = None) -> zenoh.Config:
    """The zenoh configuration of ``path`` (default: local.json5, network.json5 with ``certs``)
    with these endpoints, and ``certs``' files as this side's TLS identity."""
    if path is None:
        path = NETWORK_CONFIG if certs is not None else DEFAULT_CONFIG
    config = zenoh.Config.from_file(str(path))
    if certs is not None:
        from whleaper.net.security import Bundle, tls_settings
        for name, value in tls_settings(Bundle(Path(certs)), listen=False).items():
            config.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    if mode is not None:
        config.insert_json5("mode", json.dumps(mode))
    if connect is not None:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen is not None:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return config


def open_session(args: argparse.Namespace, mode: str | None = None) -> zenoh.Session:
    return zenoh.open(make_config(args.config, args.connect, args.listen, mode, getattr(args, "certs", None)))


class Service:
    """A running process: its session, keys, stop flag (SIGINT/SIGTERM), events and error counts."""

    def __init__(self, name: str, args: argparse.Namespace):
        self.name, self.args = name, args
        self.keys = Keys(args.robot_id)
        self.session = open_session(args)
        self.stop = threading.Event()
        self.errors: Counter[str] = Counter()  # rejected inputs by error type
        self._events_pub = self.session.declare_publisher(self.keys.events)
        self._token = None
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop.set())

    def ready(self) -> None:
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.name))
        log(self.name, f"ready (robot id {self.keys.robot_id!r})")
        print(f"READY {self.name}", flush=True)

    def event(self, kind: str, message: str, **extra) -> None:
        """Publishes an event (JSON). Call from the main thread, never from a zenoh callback."""
        body = {"source": self.name, "kind": kind, "message": message, **extra}
        self._events_pub.put(encode_json(body))

    def events_heard(self, timeout_s: float) -> bool:
        """Waits until some subscriber of ``events`` is known to this session (a new session learns
        the others' subscriptions a moment after it opens: a put before that goes nowhere), up to
        ``timeout_s``; whether one is."""
        end = time.monotonic() + timeout_s
        while not self._events_pub.matching_status.matching:
            if time.monotonic() >= end:
                return False
            time.sleep(0.01)
        return True

    def links(self) -> dict:
        """This session's zenoh id and the peers and routers it is directly connected to."""
        info = self.session.info
        return {"zid": str(info.zid()), "peers": sorted(str(z) for z in info.peers_zid()),
                "routers": sorted(str(z) for z in info.routers_zid())}

    def count_error(self, exc: BaseException) -> None:
        """Counts a refused input by the type a client is told (whleaper.wire.error_types)."""
        self.errors[type(reportable(exc)).__name__] += 1

    def close(self) -> None:
        try:
            if self._token is not None:
                self._token.undeclare()
        finally:
            self.session.close()


def freeze_heap() -> None:
    """Moves everything allocated at start-up out of the garbage collector's sight: the periodic
    full collections then scan only what the loop allocates (no multi-millisecond pauses)."""
    gc.collect()
    gc.freeze()


def interrupt_on_sigint() -> None:
    """Ctrl-C and SIGINT raise KeyboardInterrupt here, whatever this process inherited: a shell
    without job control starts its background commands with SIGINT ignored, and Python then
    leaves it ignored (``whleaper up &`` in a script would not stop on SIGINT)."""
    signal.signal(signal.SIGINT, signal.default_int_handler)


def log(name: str, message: str) -> None:
    print(f"[{name}] {message}", file=sys.stderr, flush=True)


def reply_json(query: zenoh.Query, body: dict) -> None:
    query.reply(query.key_expr, encode_json(body))


def reply_error(query: zenoh.Query, exc: BaseException) -> None:
    """The error reply for ``exc``, of a type a client may be told (whleaper.wire.error_types)."""
    query.reply_err(encode_json(error_reply(reportable(exc))))


class Waker:
    """What a loop sleeps on between its messages and its deadlines: an eventfd that the
    :class:`Inbox` callbacks write when the loop is waiting for them, and that :meth:`wait` blocks
    on with a timeout (no CPU while it waits, woken by the first message or at the deadline).

    Only a loop that is about to block is signalled: a message arriving while the loop works costs
    no system call, and the loop sees it by polling its inboxes before it waits."""

    def __init__(self):
        self._fd = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        self._inboxes: list[Inbox] = []
        self.waiting = False
        self.wakeups = 0

    def inbox(self, maxlen: int) -> Inbox:
        box = Inbox(self, maxlen)
        self._inboxes.append(box)
        return box

    def signal(self) -> None:
        if self.waiting:  # set before the loop checks its inboxes: no message falls between
            self.waiting = False
            try:
                os.eventfd_write(self._fd, 1)
            except OSError:  # closed at shutdown
                pass

    def wait(self, until: float) -> bool:
        """Blocks until a message is in one of the inboxes or ``time.perf_counter()`` reaches
        ``until``; True if a message is there."""
        self.waiting = True
        try:
            while True:
                if any(box.pending for box in self._inboxes):
                    return True
                timeout = until - time.perf_counter()
                if timeout <= 0.0:
                    return False
                ready, _, _ = select.select([self._fd], [], [], timeout)
                if ready:
                    self.wakeups += 1
                    try:
                        os.eventfd_read(self._fd)
                    except BlockingIOError:
                        pass
                self.waiting = True
        finally:
            self.waiting = False

    def close(self) -> None:
        os.close(self._fd)


class Inbox:
    """A subscriber's or queryable's handler for a loop that waits on a :class:`Waker`: zenoh's
    thread appends each sample (or query) to a bounded deque (the oldest dropped past ``maxlen``,
    as zenoh's ring channel) and wakes the loop if it waits. The loop takes them with
    :meth:`try_recv`, as from a zenoh channel. The callback only appends and writes an eventfd:
    it never blocks and never calls zenoh."""

    def __init__(self, waker: Waker, maxlen: int):
        self._queue: deque = deque(maxlen=maxlen)
        self._waker = waker

    def __call__(self, item) -> None:
        self._queue.append(item)
        self._waker.signal()

    @property
    def pending(self) -> bool:
        return bool(self._queue)

    def try_recv(self):
        try:
            return self._queue.popleft()
        except IndexError:
            return None


class SampleWindow:
    """The latest ``size`` timing samples, in a ring allocated and written once at start: its
    memory is the same from the first sample to the billionth (a deque of Python floats grows by
    32 bytes a sample until it is full, 19 MB over the 10 minutes of :data:`STATS_WINDOW`)."""

    def __init__(self, size: int = STATS_WINDOW):
        self._buf = np.full(size, np.nan)  # every page written now: resident from the start
        self._size, self._n = size, 0

    def append(self, value: float) -> None:
        self._buf[self._n % self._size] = value
        self._n += 1

    def clear(self) -> None:
        self._n = 0

    def __len__(self) -> int:
        return min(self._n, self._size)

    def values(self) -> np.ndarray:
        """The samples held (oldest overwritten first; unordered once the ring has wrapped)."""
        return self._buf[:len(self)]


class LatencyStats:
    """State→command latency of the answers, as the simulator sees them (one clock).

    Every answered state counts once, also when its answer arrives after the next state went out
    (late: in the latency figures, not on time); a state never answered counts against on-time.
    """

    HISTORY = 128  # states remembered for late answers (an answer more than 100 states old is stale)

    def __init__(self, period_s: float):
        self.period_s = period_s
        self.latencies_us = SampleWindow()  # the latest answers
        self.clear()

    def clear(self):
        self.latencies_us.clear()
        self.ticks = 0
        self.answered = 0
        self.on_time = 0
        self._sent_at = np.zeros(self.HISTORY)
        self._open_seq = np.full(self.HISTORY, -1, dtype=np.int64)  # sent, not answered yet (-1: none)

    def sent(self, seq: int, t: float) -> None:
        self.ticks += 1
        self._sent_at[seq % self.HISTORY], self._open_seq[seq % self.HISTORY] = t, seq

    def answer(self, seq: int, t: float) -> None:
        """A command answering state ``seq`` arrived at ``t`` (the first answer counts; an
        unknown, too old or repeated seq is ignored)."""
        slot = seq % self.HISTORY
        if seq >= 0 and self._open_seq[slot] == seq:
            self._open_seq[slot] = -1
            latency = t - float(self._sent_at[slot])
            self.latencies_us.append(1e6 * latency)
            self.answered += 1
            self.on_time += latency <= self.period_s

    def summary(self) -> dict:
        lat = self.latencies_us.values() if len(self.latencies_us) else np.zeros(1)
        return {"ticks": self.ticks, "answered": self.answered, "on_time": self.on_time,
                "on_time_ratio": self.on_time / self.ticks if self.ticks else 0.0,
                "latency_us": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                               "max": float(lat.max())}}


def command_decoder(bounds):
    """The compiled ``CommandDecoder`` for the packed ``bounds``, or None (the module not built)."""
    from whleaper.control.native import compiled_class
    cls = compiled_class("CommandDecoder")
    if cls is None:
        return None
    return cls(bounds[0], bounds[1], VERSION, int(MessageKind.COMMAND), COMMAND.size,
                                 COMMAND.int_offset)


class CommandIntake:
    """The robot side's command bookkeeping, one mechanism for the simulator and the hardware
    bridge: takes every command payload that arrived, counts decode errors and stale commands,
    adopts the newest valid one (clamped to the joint limits; ``enable`` cleared: None, damping),
    and runs the watchdog over ticks without a fresh command.

    Per tick: :meth:`new_state` when a state goes out, :meth:`poll` while waiting, :meth:`end_tick`
    before the command is applied."""

    HISTORY = 100  # a command answering a state older than this is stale

    def __init__(self, sub: Inbox, waker: Waker, limits, stats: LatencyStats, watchdog_ticks: int, count_error):
        self.sub, self.waker, self.limits, self.stats = sub, waker, limits, stats
        self._bounds = packed_bounds(limits)
        #: the compiled decode and clamp of a valid command (whleaper/control/native/command_decoder.hpp),
        #: None while the module is not built; anything it does not take goes the Python way
        self._decoder = command_decoder(self._bounds)
        self.watchdog_ticks, self._count_error = watchdog_ticks, count_error
        self.command = None  # clamped (q_des, dq_des, kp, kd, tau_ff), or None: damping
        self.applied_seq = -1  # state_seq of the command in use
        self.seq = 0  # the state out now
        self.stale_commands = 0
        self.ticks_without_command = 10 ** 9  # start in damping
        self.watchdog_trips = 0
        self.answered = False  # the command answering the current state has arrived
        self.fresh = False  # a new valid command arrived in this tick

    def new_state(self, seq: int, sent_at: float) -> None:
        self.seq, self.answered, self.fresh = seq, False, False
        self.stats.sent(seq, sent_at)

    def poll(self) -> None:
        """Takes every command that has arrived; adopts the newest valid one."""
        while True:
            sample = self.sub.try_recv()
            if sample is None:
                return
            arrival = time.perf_counter()
            payload = sample.payload.to_bytes()
            decoded = self._decoder.decode(payload) if self._decoder is not None else None
            if decoded is not None:  # a valid command, its floats clamped
                flags, seq, clamped = decoded
            else:  # the Python way (the reference): it raises the typed error of a payload that is no command
                try:
                    flags, _seq, _t_s, floats, (seq,) = COMMAND.unpack(payload)
                except DecodeError as exc:
                    self._count_error(exc)
                    continue
                clamped = None
            self.stats.answer(seq, arrival)  # before the staleness check: a late answer is still an answer
            if seq <= self.applied_seq or self.seq - seq > self.HISTORY or seq > self.seq:
                self.stale_commands += 1
                continue
            if seq == self.seq:
                self.answered = True
            if not flags & COMMAND_ENABLE:
                self.command = None
            else:  # the wire's floats clamped as they come (whleaper.wire.messages.decode_command's fields)
                self.command = packed_views(clamped) if clamped is not None else clamp_packed(self._bounds, floats)
            self.applied_seq = seq
            self.fresh = True

    def wait(self, until: float, for_answer: bool = False) -> None:
        """Takes commands as they arrive, blocked in between (:class:`Waker`: no CPU while
        waiting), until ``time.perf_counter()`` reaches ``until`` or, ``for_answer``, the answer
        to the current state has come. The waker is the commands' alone."""
        while True:
            self.poll()
            if (for_answer and self.answered) or time.perf_counter() >= until:
                return
            if not self.waker.wait(until):
                return

    def end_tick(self) -> bool:
        """Counts this tick for the watchdog; True on the tick it trips."""
        self.ticks_without_command = 0 if self.fresh else self.ticks_without_command + 1
        tripped = self.ticks_without_command == self.watchdog_ticks
        self.watchdog_trips += tripped
        return tripped

    @property
    def damping(self) -> bool:
        """No command in use (none yet, or ``enable`` cleared), or the watchdog tripped."""
        return self.command is None or self.ticks_without_command >= self.watchdog_ticks

    def counters(self) -> dict:
        return {"ticks_without_command": min(self.ticks_without_command, 10 ** 6), "watchdog_trips": self.watchdog_trips,
                "stale_commands": self.stale_commands}
