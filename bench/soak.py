"""A soak: the stack in real time for ``--seconds`` (default 600), the demo course driven on a loop
(the robot put back on its support, then ``scenarios/course.toml`` played by the scripted teleop
client, a process of its own, again and again).

Prints one JSON line:
- ``memory_mb``: each process's resident memory at the start (after the first course) and at
  the end, and the growth (target <= 5 MB each);
- ``minutes``: per minute of the run, the ticks on time (``on_time_ratio``) and the state→command
  latency p50 / p99, from the simulator's statistics cleared at each minute, and each process's
  resident memory at its end (the trend);
- ``floor``: the on-time share this host leaves a loop (``bench/stalls.py``), measured first;
  ``worst_minute_minus_floor`` (target >= -0.001);
- ``courses`` and ``falls`` (a course the teleop client ended non-zero: it reports a fall);
- ``counters``: the controller's (decode errors, stale states, tick errors, overruns) and the
  simulator's (watchdog trips, stale commands, decode errors);
- ``passed``: memory, falls and minutes all within their targets.

``--kill-router-at S``: the router is SIGKILLed S seconds into the run, and restarted as ``whleaper
up`` does (:class:`~whleaper.net.supervision.Supervisor`): ``router_restart`` has the time it took
and the minute it fell in shows what the loop lost meanwhile.
"""

from __future__ import annotations

import argparse
import json
import threading
import time

from common import progress
from stalls import on_time_floor

MEMORY_GROWTH_MB = 5.0


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:")) / 1024.0
    except (FileNotFoundError, StopIteration):
        return None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=600.0)
    parser.add_argument("--minute-s", type=float, default=60.0, help="the statistics' window")
    parser.add_argument("--floor-seconds", type=float, default=10.0)
    parser.add_argument("--kill-router-at", type=float, metavar="S", help="SIGKILL the router this far into the run "
                        "(the launcher's policy restarts it)")
    args = parser.parse_args()
    from whleaper.net.client import StackClient
    from whleaper.net.processes import Stack
    from whleaper.resources import SCENARIOS_DIR
    floor = on_time_floor(args.floor_seconds)["on_time_floor"] if args.floor_seconds > 0 else None
    progress(f"soak: the stack in real time for {args.seconds:g} s, the course on a loop ...")
    courses, falls = [], []
    stop = threading.Event()
    with Stack(timing="realtime") as stack, StackClient(stack.robot_id, [stack.connect], telemetry=True) as client:
        first_done = threading.Event()

        def drive() -> None:
            with StackClient(stack.robot_id, [stack.connect], telemetry=True) as driver:
                while not stop.is_set():
                    driver.start_balancing()
                    code, _, out = stack.play_scenario(SCENARIOS_DIR / "course.toml", timeout_s=300)
                    courses.append(code)
                    if code != 0:
                        falls.append(out[-400:])
                    first_done.set()
        driver = threading.Thread(target=drive, daemon=True)
        driver.start()
        first_done.wait(300)
        pids = {name: child.popen.pid for name, child in stack.children.items() if name != "router" or
                args.kill_router_at is None}  # a restarted router is another process: its memory not compared
        start_mb = {name: rss_mb(pid) for name, pid in pids.items()}
        client.sim("stats", clear=True)
        minutes = []
        from whleaper.net.supervision import Supervisor
        restarts: list[dict] = []
        supervisor = Supervisor(stack, lambda kind, message, **f: restarts.append({"kind": kind, **f}),
                                log=progress)
        t0 = time.monotonic()
        next_minute = t0 + args.minute_s
        kill_at = t0 + args.kill_router_at if args.kill_router_at is not None else None
        router_restart = None
        while (now := time.monotonic()) < t0 + args.seconds:
            if kill_at is not None and now >= kill_at:
                kill_at = None
                t_kill = time.monotonic()
                stack.children["router"].kill()
                supervisor.check()  # restarted, waited for
                router_restart = {"at_s": round(t_kill - t0, 1), "minute": int((t_kill - t0) // args.minute_s) + 1,
                                  "restarted_in_s": round(time.monotonic() - t_kill, 2),
                                  "events": [e["kind"] for e in restarts]}
                continue
            if supervisor.check() is not None:
                raise RuntimeError(f"a process of the stack died: {restarts}")
            wake = min(next_minute, t0 + args.seconds, kill_at if kill_at is not None else float("inf"))
            time.sleep(max(0.0, min(wake - now, 0.5)))
            if time.monotonic() >= next_minute - 1e-3 or time.monotonic() >= t0 + args.seconds:
                s = client.sim("stats", clear=True)
                minutes.append({"minute": len(minutes) + 1, "ticks": s["ticks"], "on_time_ratio": round(s["on_time_ratio"], 5),
                                "latency_us": {k: round(s["latency_us"][k], 1) for k in ("p50", "p99")},
                                "memory_mb": {name: round(rss_mb(pid) or 0.0, 1) for name, pid in pids.items()}})
                progress(f"  minute {len(minutes)}: on time {s['on_time_ratio']:.4f}, p99 {s['latency_us']['p99']:.0f} µs, "
                         f"courses {len(courses)}, falls {len(falls)}")
                next_minute += args.minute_s
        end_mb = {name: rss_mb(pid) for name, pid in pids.items()}
        stop.set()
        ctl = client.mode(stats=True)
        sim = client.sim("status")
        driver.join(120)
    memory = {name: {"start": round(start_mb[name], 1), "end": round(end_mb[name], 1),
                     "growth": round(end_mb[name] - start_mb[name], 2)}
              for name in pids if start_mb[name] is not None and end_mb[name] is not None}
    worst = min((m["on_time_ratio"] for m in minutes), default=None)
    counters = {"controller": ctl["counters"],
                "simulator": {"watchdog_trips": sim["watchdog_trips"], "stale_commands": sim["stale_commands"],
                              "decode_errors": sum(sim["decode_errors"].values())}}
    result = {"seconds": args.seconds, "memory_mb": memory, "minutes": minutes, "floor": floor,
              "worst_minute_minus_floor": round(worst - floor, 5) if worst is not None and floor is not None else None,
              "router_restart": router_restart, "courses": len(courses), "falls": len(falls), "fall_logs": falls[:3], "counters": counters,
              "targets": {"memory_mb.growth": f"<= {MEMORY_GROWTH_MB}", "falls": "0",
                          "worst_minute_minus_floor": ">= -0.001"}}
    result["passed"] = bool(memory and all(m["growth"] <= MEMORY_GROWTH_MB for m in memory.values()) and not falls
                            and result["worst_minute_minus_floor"] is not None and result["worst_minute_minus_floor"] >= -0.001)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
