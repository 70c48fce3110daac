"""The teleop client: a gamepad (pygame), the keyboard of a terminal, or a scripted timeline.

    python -m clients.teleop --script scenarios/course.toml   # what tests and demos use
    python -m clients.teleop --gamepad [--mapping clients/gamepad.toml]
    python -m clients.teleop --keyboard

Every mode sends teleop messages (docs/design.md §2) at about 50 Hz with this client's id. It asks for
control (``take_control``) when it starts and whenever the user presses the take-over button; the
controller follows only the client holding control, except for the emergency stop, which counts
from any client.

The scripted mode runs on robot time: it reads the controller's telemetry clock, so a timeline
plays the same in real time and in lockstep simulation. It exits 0 when the timeline ends, 1 if
the controller never answered or reported a fall, 2 on a bad timeline.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from whleaper.analysis.scenario import Run
from whleaper.analysis.timeline import Entry, Timeline, load_timeline
from whleaper.errors import InvalidInputError
from whleaper.net.client import RpcError, StackClient
from whleaper.net.transport import add_common_arguments, interrupt_on_sigint, log
from whleaper.wire.messages import TELEMETRY_FALLEN, Mode, Teleop

NAME = "teleop"
RESEND_S = 0.05  # scripted mode: the longest wall-clock gap between two teleop messages
STREAM_GAP_S = 0.5  # [s of robot time] a recording missing a 100 Hz stream this long has a gap (Run.gaps)


class TeleopSender:
    """The message this client sends, updated by an input source (StackClient stamps its seq and t_s)."""

    def __init__(self, client: StackClient, client_id: int, take_control: bool = True):
        """``take_control``: the first messages take teleop control (else only after
        ``update(take_control=True)``)."""
        self.client = client
        self.msg = Teleop(client_id=client_id, take_control=True)
        self._take_control_left = 10 if take_control else 0  # repeat the take-over (the first may be lost)

    def update(self, **fields) -> None:
        """Sets teleop values, ``mode_request`` (a :class:`Mode`), ``estop``, ``clear_estop`` or
        ``take_control`` for the next message."""
        if fields.get("take_control"):
            self._take_control_left = 10
        self.msg = replace(self.msg, **{k: v for k, v in fields.items() if k != "take_control"})

    def send(self) -> None:
        take = self._take_control_left > 0
        self._take_control_left -= take
        self.client.send_teleop(replace(self.msg, take_control=take))
        # A mode request is an edge: ask once, then send "no request" so the same mode can be asked again.
        self.msg = replace(self.msg, mode_request=Mode.NONE, clear_estop=False)


def _describe(entry: Entry) -> str:
    parts = [entry.say] if entry.say else []
    if entry.mode != Mode.NONE:
        parts.append(f"mode {entry.mode.name}")
    parts += [f"{k} {v:g}" for k, v in entry.values.items()]
    parts += [f"sim {s['op']}" for s in entry.sim]
    if entry.lock is not None:  # what is locked, also where a variant replaced the script's lock (with_locks)
        parts.append(f"lock {'+'.join(entry.lock) or 'none'}")
    if entry.estop is not None:
        parts.append("EMERGENCY STOP" if entry.estop else "estop released")
    return ", ".join(parts)


def _again_on_timeout(request, what: str):
    """``request()``, asked once more if no answer came in time: for requests that mean the same
    asked twice (a lock, a slope). A scenario once lost a run to one mode RPC that took over 5 s."""
    try:
        return request()
    except TimeoutError as exc:
        log(NAME, f"{what}: {exc}; asking again")
        return request()


def _play_controller(client: StackClient, entry: Entry) -> None:
    """The entry's requests to the controller's mode RPC (a lock, a manoeuvre), said when refused."""
    if entry.lock is not None:
        joints = list(entry.lock)
        _again_on_timeout(lambda: client.sim("lock", joints=joints), "sim lock")
        _again_on_timeout(lambda: client.mode(lock=joints), "controller lock")
    if entry.controller is not None:
        _again_on_timeout(lambda: client.mode(**entry.controller), "controller request")
    if entry.manoeuvre is not None:
        reply = client.mode(manoeuvre=entry.manoeuvre)
        if isinstance(entry.manoeuvre, dict):
            log(NAME, f"manoeuvre {entry.manoeuvre['name']}: {reply.get('manoeuvre_duration_s', 0):.2f} s")


@dataclass
class Played:
    """What :func:`play` returns: the exit code and, for a scenario, its figures."""

    code: int
    t0: float = 0.0
    figures: dict = field(default_factory=dict)  # check description -> (passed, value)
    run: Run | None = None
    gaps: list = field(default_factory=list)  # the recording's gaps (Run.gaps): (stream, start, length)


def play(client: StackClient, timeline: Timeline, client_id: int, wait_s: float = 60.0, quiet: bool = False) -> int:
    """Plays ``timeline`` against the running stack; returns the exit code (1 on a fall or a
    failed check)."""
    return play_recorded(client, timeline, client_id, wait_s, quiet).code


def play_recorded(client: StackClient, timeline: Timeline, client_id: int, wait_s: float = 60.0,
                  quiet: bool = False, limits=None) -> Played:
    """Plays ``timeline``, recording the ground truth and telemetry, and evaluates its checks.
    ``limits``: (lower, upper) joint ranges for the joint-limit metric."""
    sender = TeleopSender(client, client_id)
    first = client.wait_telemetry(lambda tel: True, wait_s)
    if first is None:
        log(NAME, f"no telemetry from the controller within {wait_s:.0f} s")
        return Played(1)
    telemetry_log, truth_log = client.record()
    t0, done, last_seq, sent = first["t_s"], 0, -1, 0
    reset_t = t0  # the last reset the script asked: the recording before it is of the robot before it
    last_sent = time.monotonic()
    log(NAME, f"playing '{timeline.name}' ({timeline.duration_s:.1f} s of robot time), client id {client_id}")
    while True:
        tel = client.telemetry[-1] if client.telemetry else None
        if tel is None or tel["seq"] == last_seq:
            if tel is not None and time.monotonic() - last_sent > RESEND_S:
                # Telemetry is late or lost: keep sending, or the controller's teleop timeout
                # would ramp the script's speeds to zero.
                sender.send()
                last_sent = time.monotonic()
            time.sleep(0.002)
            continue
        last_seq = tel["seq"]
        t = tel["t_s"] - t0
        for entry in timeline.due(t, done):
            done += 1
            if not quiet:
                log(NAME, f"t={entry.t:6.2f} s  {_describe(entry)}")
            fields = dict(entry.values)
            if entry.mode != Mode.NONE:
                fields["mode_request"] = entry.mode
            if entry.estop is not None:
                fields["estop"] = entry.estop
            if entry.clear_estop:
                fields["clear_estop"] = True
            sender.update(**fields)
            if entry.mode == Mode.DAMP:  # at once, before a reset or a lock in the same entry
                try:
                    client.mode("damp")
                except (RpcError, TimeoutError) as exc:
                    log(NAME, f"damp: {exc}")
            for request in entry.sim:
                try:
                    reply = client.sim(**request)
                    if request.get("op") == "reset":
                        reset_t = max(reset_t, float(reply.get("t_s", reset_t)))
                except (RpcError, TimeoutError) as exc:
                    log(NAME, f"sim {request.get('op')}: {exc}")
            try:
                _play_controller(client, entry)
            except (RpcError, TimeoutError) as exc:
                log(NAME, f"t={entry.t:6.2f} s  refused: {exc}")
        sent += 1
        if sent % 2 == 1:  # telemetry is 100 Hz of robot time: teleop at 50 Hz
            sender.send()
            last_sent = time.monotonic()
        if t >= timeline.duration_s:
            sender.send()
            break
    final = client.telemetry[-1]
    client.recording = None
    log(NAME, f"'{timeline.name}' done at t={final['t_s'] - t0:.2f} s, mode {Mode(final['mode']).name}")
    code = 1 if final["flags"] & TELEMETRY_FALLEN else 0
    played = Played(code, t0)
    if timeline.checks:
        lower, upper = limits if limits is not None else (None, None)
        # Samples stamped before the script's reset took effect (still in flight when it was
        # asked) show the robot where the last run left it, not where the script put it.
        run = played.run = Run([m for m in truth_log if m["t_s"] >= reset_t],
                               [m for m in telemetry_log if m["t_s"] >= reset_t], t0, lower, upper)
        played.gaps = run.gaps(STREAM_GAP_S, end_t=timeline.duration_s)
        for what, start, length in played.gaps:
            log(NAME, f"the recording has no {what} for {length:.2f} s from t={start:.2f} s: this client "
                f"stalled or lost the stream, so the checks below judge a run the script did not drive")
        for check in timeline.checks:
            try:
                ok, value = check.evaluate(run)
            except InvalidInputError as exc:
                ok, value = False, float("nan")
                log(NAME, f"check {check.describe()}: {exc}")
            played.figures[check.describe()] = (ok, value)
            log(NAME, f"{'PASS' if ok else 'FAIL'}  {check.describe()}: {value:.4g}")
        passed = sum(ok for ok, _ in played.figures.values())
        log(NAME, f"'{timeline.name}': {passed} of {len(played.figures)} checks passed")
        print(json.dumps({"scenario": timeline.name, "passed": passed == len(played.figures),
                          "figures": {k: round(v, 5) if math.isfinite(v) else None for k, (_, v) in played.figures.items()}}),
              flush=True)
        if passed < len(played.figures):
            played.code = 1
    return played


def parse_locks(text: str) -> tuple[str, ...]:
    """``"hip_roll,hip_yaw"`` → the joint kinds; ``"none"`` or ``""`` → none."""
    kinds = tuple(k.strip() for k in text.split(",") if k.strip() and k.strip() != "none")
    bad = [k for k in kinds if k not in ("hip_roll", "hip_yaw", "hip_pitch")]
    if bad:
        raise InvalidInputError(f"--lock: {bad} are not lockable; lockable are hip_roll, hip_yaw, hip_pitch")
    return kinds


def with_locks(timeline: Timeline, kinds: tuple[str, ...]) -> Timeline:
    """``timeline`` with every lock entry locking ``kinds`` instead (the DOF variants of a scenario)."""
    if not any(e.lock is not None for e in timeline.entries):
        raise InvalidInputError(f"'{timeline.name}' has no lock entry to replace (a scenario locks after its reset)")
    entries = tuple(replace(e, lock=kinds) if e.lock is not None else e for e in timeline.entries)
    return replace(timeline, entries=entries, name=f"{timeline.name} ({', '.join(kinds) or 'no'} locked)")


def with_seed(timeline: Timeline, seed: int) -> Timeline:
    """``timeline`` with ``seed`` in every simulator reset (a seeded run of a scenario)."""
    entries = tuple(replace(e, sim=tuple({**r, "seed": seed} if r.get("op") == "reset" else r for r in e.sim))
                    for e in timeline.entries)
    return replace(timeline, entries=entries, name=f"{timeline.name} (seed {seed})")


def write_csv(path: Path, columns: dict[str, list]) -> None:
    """Columns of equal length to a CSV file with a header row."""
    import csv
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(columns)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for row in zip(*(columns[n] for n in names)):
            w.writerow([f"{v:.6g}" if isinstance(v, float) else v for v in row])


def run_interactive(client: StackClient, source, client_id: int, rate_hz: float = 50.0) -> int:
    """Sends what ``source`` (gamepad or keyboard) reads, ``rate_hz`` times a second, until it
    asks to quit (``poll`` returns None)."""
    sender = TeleopSender(client, client_id)
    period = 1.0 / rate_hz
    next_t = time.monotonic()
    while True:
        fields = source.poll()
        if fields is None:
            break
        request = fields.pop("sim", None)
        if request is not None:  # simulator control (support), not part of the teleop message
            try:
                client.sim(**request)
            except (RpcError, TimeoutError) as exc:
                log(NAME, f"sim {request['op']}: {exc}")
        manoeuvre = fields.pop("manoeuvre", None)
        if manoeuvre is not None:  # started or stopped through the controller's mode RPC
            try:
                client.mode(manoeuvre=manoeuvre)
            except (RpcError, TimeoutError) as exc:
                log(NAME, f"manoeuvre: {exc}")
        if fields:
            sender.update(**fields)
        tel = client.telemetry[-1] if client.telemetry else None
        sender.send()
        if hasattr(source, "show") and tel is not None:
            source.show(tel)
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper teleop", description="Whleaper teleop client")
    add_common_arguments(parser)
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--script", type=Path, help="play a timeline file (TOML)")
    mode.add_argument("--gamepad", action="store_true", help="Xbox-style gamepad through pygame")
    mode.add_argument("--keyboard", action="store_true", help="keys of this terminal")
    parser.add_argument("--mapping", type=Path, help="gamepad axis/button mapping (TOML)")
    parser.add_argument("--client-id", type=int, default=0, help="non-zero id (default: random)")
    parser.add_argument("--wait", type=float, default=60.0, help="seconds to wait for the controller")
    parser.add_argument("--csv", type=Path, help="scenario: write the recorded ground truth to this CSV")
    parser.add_argument("--seed", type=int, help="scenario: seed the simulator's sensor noise at each reset")
    parser.add_argument("--lock", metavar="KINDS", help="replace the script's joint locks by these (comma-separated "
                        "joint kinds, e.g. hip_roll,hip_yaw for a 6-DOF robot; 'none' for none)")
    args = parser.parse_args(argv)
    interrupt_on_sigint()
    client_id = args.client_id or random.Random(os.getpid() ^ time.time_ns()).randrange(1, 2 ** 31)
    if args.script is not None:
        try:
            timeline = load_timeline(args.script)
            if args.lock is not None:
                timeline = with_locks(timeline, parse_locks(args.lock))
            if args.seed is not None:
                timeline = with_seed(timeline, args.seed)
        except InvalidInputError as exc:
            log(NAME, str(exc))
            return 2
    client = StackClient.from_args(args, telemetry=True, truth=args.script is not None and bool(timeline.checks))
    try:
        print(f"READY {NAME}", flush=True)
        if args.script is not None:
            limits = None
            if timeline.checks:
                from whleaper.model.robot import load_whleaper
                robot = load_whleaper()
                limits = (robot.lower_rad, robot.upper_rad)
            played = play_recorded(client, timeline, client_id, args.wait, limits=limits)
            if args.csv is not None and played.run is not None:
                write_csv(args.csv, played.run.table())
                log(NAME, f"wrote {args.csv}")
            return played.code
        try:
            if args.gamepad:
                from clients.gamepad import GamepadNotFoundError, GamepadSource
                try:
                    source = GamepadSource(args.mapping)
                except GamepadNotFoundError as exc:
                    raise InvalidInputError(str(exc)) from None
            else:
                from clients.keyboard import KeyboardSource
                source = KeyboardSource()
        except InvalidInputError as exc:  # no gamepad, a bad mapping file: say so, no traceback
            log(NAME, str(exc))
            return 2
        try:
            return run_interactive(client, source, client_id)
        finally:
            source.close()
    except KeyboardInterrupt:
        return 0
    finally:
        client.close()


if __name__ == "__main__":
    sys.exit(main())
