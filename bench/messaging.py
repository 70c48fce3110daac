"""What the robot side's messaging alone costs at 1 kHz, on this host: the floor under the
bridge's CPU share and its latency (bench/bridge.py quotes its figures against it).

Two processes on loopback zenoh, linked peer to peer as the stack's are: a robot side that
publishes a state of the wire's size every period and waits for the answer as the bridge does (the
same :class:`~whleaper.net.transport.Waker`, blocked until the message or the deadline), and an
answerer that replies to each state with a command of the wire's size, as a controller with no
work. No device, no codec, no control: what is left is zenoh's put and delivery, the interpreter
and the wake-ups, which every Python process of the loop pays.

    python bench/messaging.py [--seconds 10] [--rate-hz 1000]

Prints one JSON line: ``robot_side_cpu`` and ``answerer_cpu`` (CPU time over wall time while
exchanging; 1.0 a whole core), ``round_trip_us`` (state put → answer taken, at the robot side),
``answered`` (share of the periods answered within the period).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

from common import percentiles, progress

SETTLE_S = 1.5  # the link up and the subscriptions matched before the exchange


def _side(session, sends: str, takes: str):
    """One end of the exchange: a publisher on ``sends``, and the :class:`Waker` an inbox of
    ``takes`` wakes, as the stack's services have them."""
    from whleaper.net.transport import Waker
    waker = Waker()
    inbox = waker.inbox(4096)
    pub = session.declare_publisher(f"bench/messaging/{sends}", express=True)
    session.declare_subscriber(f"bench/messaging/{takes}", inbox)
    return waker, inbox, pub


def _robot_side(port: int, seconds: float, rate_hz: float) -> dict:
    import zenoh

    from whleaper.net.transport import make_config
    from whleaper.wire.messages import encode_state
    zeros = [0.0] * 10
    payload = encode_state(1, 0.0, (1.0, 0.0, 0.0, 0.0), (0.0,) * 3, (0.0, 0.0, 9.81), zeros, zeros, zeros, zeros,
                           [0] * 10, 0)
    session = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{port}"], connect=[], mode="peer"))
    try:
        waker, inbox, pub = _side(session, "state", "command")
        time.sleep(SETTLE_S)
        period = 1.0 / rate_hz
        round_trips, answered = [], 0
        t0, c0 = time.perf_counter(), time.process_time()
        next_tick, ticks = t0, int(seconds * rate_hz)
        for _ in range(ticks):
            t_put = time.perf_counter()
            pub.put(payload)
            if waker.wait(next_tick + period) and inbox.try_recv() is not None:
                round_trips.append(1e6 * (time.perf_counter() - t_put))
                answered += 1
            while inbox.try_recv() is not None:
                pass
            next_tick += period
            waker.wait(next_tick)
            while inbox.try_recv() is not None:
                pass
        cpu = (time.process_time() - c0) / (time.perf_counter() - t0)
        waker.close()
        return {"robot_side_cpu": round(cpu, 3), "round_trip_us": percentiles(round_trips),
                "answered": round(answered / ticks, 5), "ticks": ticks, "state_bytes": len(payload)}
    finally:
        session.close()


def _answerer(port: int, seconds: float) -> dict:
    import zenoh

    from whleaper.net.transport import make_config
    from whleaper.wire.messages import encode_command
    zeros = [0.0] * 10
    payload = encode_command(1, 1, 0.0, zeros, zeros, zeros, zeros, zeros)
    session = zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{port}"], listen=[], mode="peer"))
    try:
        waker, inbox, pub = _side(session, "command", "state")
        first = None
        end = time.perf_counter() + SETTLE_S + seconds + 5.0
        c0 = 0.0
        last = time.perf_counter()
        while time.perf_counter() < end and (first is None or time.perf_counter() - last < 0.5):
            if not waker.wait(time.perf_counter() + 0.1):
                continue
            while inbox.try_recv() is not None:
                if first is None:
                    first, c0 = time.perf_counter(), time.process_time()
                last = time.perf_counter()
                pub.put(payload)
        cpu = (time.process_time() - c0) / max(last - first, 1e-9) if first is not None else None
        return {"answerer_cpu": round(cpu, 3) if cpu is not None else None, "command_bytes": len(payload)}
    finally:
        session.close()


def messaging_floor(seconds: float = 10.0, rate_hz: float = 1000.0) -> dict:
    """Runs the two processes (this script in each role) and merges their figures."""
    from whleaper.net.processes import free_port
    port = free_port()
    here = [sys.executable, __file__, "--seconds", str(seconds), "--rate-hz", str(rate_hz), "--port", str(port)]
    robot = subprocess.Popen(here + ["--role", "robot"], stdout=subprocess.PIPE, text=True)
    try:
        time.sleep(0.3)  # its listener up before the answerer connects (the answerer retries anyway)
        answerer = subprocess.Popen(here + ["--role", "answerer"], stdout=subprocess.PIPE, text=True)
        try:
            out_robot, _ = robot.communicate(timeout=seconds + 60)
            out_answerer, _ = answerer.communicate(timeout=30)
        finally:
            answerer.kill()
    finally:
        robot.kill()
    if robot.returncode or answerer.returncode:
        raise RuntimeError(f"messaging floor: a side failed (robot {robot.returncode}, answerer {answerer.returncode})")
    return {"seconds": seconds, "rate_hz": rate_hz, **json.loads(out_robot.splitlines()[-1]),
            **json.loads(out_answerer.splitlines()[-1])}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    parser.add_argument("--role", choices=("robot", "answerer"), help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "robot":
        print(json.dumps(_robot_side(args.port, args.seconds, args.rate_hz)), flush=True)
    elif args.role == "answerer":
        print(json.dumps(_answerer(args.port, args.seconds)), flush=True)
    else:
        progress(f"the messaging alone, robot side and answerer over zenoh at {args.rate_hz:g} Hz, {args.seconds:g} s ...")
        print(json.dumps(messaging_floor(args.seconds, args.rate_hz)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
