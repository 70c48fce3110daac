"""The hardware bridge end to end at 1 kHz: controller ↔ bridge ↔ emulated motors and IMU (each
emulator a process of its own speaking the real bytes, the motors on the shipped layout's CAN
wires, each frame held for its time on the bus), the controller holding the legs in STAND, for
``--seconds`` (default 60).

Prints one JSON line:
- ``on_time_ratio``: share of ticks whose command arrived within the period (target >= 0.999, or
  within 0.001 of ``floor``: the on-time share this host leaves a loop, measured first in the same
  run, ``bench/stalls.py``; ``on_time_minus_floor`` the difference);
- ``late_replies``: commands sent to a motor whose reply to the one before had not come (the
  emulated wires hold each frame for its time on the bus, ``--no-wire-time`` not), and ``buses``
  each wire's motors, load at 1 kHz (worst-case stuffing) and late replies;
- ``latency_us``: state published → answering command received, at the bridge;
- ``work_us``: the bridge's own work per tick (devices read, state out, motor commands sent);
- ``can_frames_sent`` / ``emulator_frames``: every motor frame the bridge sent since it started,
  and how many the motor emulator received, counted at one moment with the frames in flight
  landed (the bridge holds its loop meanwhile; ``frames_lost`` the difference, target 0);
- ``cpu_share``: each process's CPU time over the run's wall time (1.0: a whole core; targets:
  the bridge <= 0.25, the controller <= 0.30); over EtherCAT the emulated slaves and their motors
  run inside the bridge's process (a fake master), so ``emulated_ring`` is their share, measured
  by the fake master's thread time in the exchanges, and ``bridge_less_emulated_ring`` the
  bridge's own;
- ``messaging_floor``: the same exchange with nothing but the messaging, measured in the same run
  (``bench/messaging.py``: a robot side putting a state each period and waiting for the answer, a
  process answering each): its CPU share, round trip and share answered within the period, what
  any Python process of this loop pays on this host; ``bridge_cpu_over_messaging`` and
  ``on_time_minus_messaging`` the bridge's figures against it;
- ``state_reflects_emulator``: the state's knee angles against the emulated motors' (|error| max).
"""

from __future__ import annotations

import argparse
import json
import time

from common import percentiles, progress  # noqa: F401 (percentiles kept for symmetry with the others)
from messaging import messaging_floor
from stalls import on_time_floor


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--floor-seconds", type=float, default=10.0, help="first, this long measuring the on-time "
                        "floor this host leaves (bench/stalls.py; 0: skip)")
    parser.add_argument("--messaging-seconds", type=float, default=10.0, help="then this long measuring the "
                        "messaging alone (bench/messaging.py; 0: skip)")
    parser.add_argument("--no-wire-time", action="store_true", help="the emulated CAN wires hand the frames over at "
                        "once (default: each held for its time on the bus)")
    parser.add_argument("--transport", choices=("can", "ethercat"), default="can",
                        help="the motors' transport (ethercat: a fake master in the bridge, the motors behind it)")
    parser.add_argument("--control-cpus", metavar="LIST",
                        help="pin router, bridge and controller to these CPUs and the emulators to the others "
                             "(as whleaper up --control-cpus; default: unpinned)")
    args = parser.parse_args()
    from whleaper.net.client import StackClient
    from whleaper.net.processes import CpuMeter, Stack, parse_cpus
    control = parse_cpus(args.control_cpus) if args.control_cpus else None
    from whleaper.wire.messages import decode_state
    floor = None
    if args.floor_seconds > 0:
        progress(f"the on-time floor this host leaves, {args.floor_seconds:g} s ...")
        floor = on_time_floor(args.floor_seconds)
    messaging = None
    if args.messaging_seconds > 0:
        progress(f"the messaging alone (bench/messaging.py), {args.messaging_seconds:g} s ...")
        messaging = messaging_floor(args.messaging_seconds)
    progress(f"starting controller + bridge on emulated devices ({args.transport}) for {args.seconds:g} s ...")
    # The emulated motors answer from a process that this 2-core machine sometimes leaves waiting
    # for tens of milliseconds: their reply timeout here is 50 ms (the robot's is 10 ms).
    with Stack(robot_side="emulated-hardware", bridge_args=["--reply-timeout", "0.05", "--transport", args.transport]
               + (["--no-wire-time"] if args.no_wire_time else []),
               control_cpus=control) as stack, StackClient(stack.robot_id, [stack.connect]) as client:
        def bridge(op, **fields):
            return client.call(client.keys.bridge, {"op": op, **fields})
        bridge("enable")
        client.mode("stand")
        time.sleep(2.0)  # the legs at the pose
        bridge("stats", clear=True)
        start = bridge("status")
        meter = CpuMeter(stack.children)
        t0 = time.monotonic()
        while time.monotonic() - t0 < args.seconds:
            time.sleep(min(5.0, max(0.0, args.seconds - (time.monotonic() - t0))))
            progress(f"  {time.monotonic() - t0:5.1f} s")
        cpu = meter.shares()
        wall = time.monotonic() - t0
        held = stack.cpu_latency.us if stack.cpu_latency.held else None
        stats = bridge("stats")
        end = bridge("emulate", stats=True)
        states = []
        sub = client.session.declare_subscriber(client.keys.state, lambda s: states.append(decode_state(s.payload.to_bytes())))
        time.sleep(0.2)
        sub.undeclare()
        status = bridge("status")
    if "emulated_ring_cpu_s" in start:  # EtherCAT: the emulated slaves and motors run in the bridge's process
        ring = (end["emulated_ring_cpu_s"] - start["emulated_ring_cpu_s"]) / wall
        cpu["emulated_ring"] = round(ring, 3)
        cpu["bridge_less_emulated_ring"] = round(cpu["bridge"] - ring, 3)
    sent = end["can_frames_sent"]  # every frame since the start, the enable frames included
    received = end["emulator_frames"]
    knee_err = max(abs(states[-1].q_rad[3] - status["motors"]["left_knee"]["position_rad"]),
                   abs(states[-1].q_rad[8] + status["motors"]["right_knee"]["position_rad"])) if states else None
    result = {"transport": args.transport, "seconds": args.seconds, "control_cpus": sorted(control) if control else None,
              "cpu_share": cpu, "cpu_latency_held_us": held, "ticks": stats["ticks"], "answered": stats["answered"],
              "on_time_ratio": round(stats["on_time_ratio"], 5),
              "latency_us": {k: round(v, 1) for k, v in stats["latency_us"].items()},
              "work_us": {k: round(v, 1) for k, v in stats["work_us"].items()},
              "can_frames_sent": sent, "emulator_frames": received, "frames_lost": sent - received,
              "state_reflects_emulator": {"knee_error_rad": knee_err}, "faults": status["faults"],
              "watchdog_trips": status["watchdog_trips"], "wire_time": not args.no_wire_time,
              "late_replies": status["late_replies"] - start["late_replies"],
              "buses": {n: {"motors": b["motors"], "load": b["load"], "late_replies": b["late_replies"]}
                        for n, b in status["buses"].items()},
              "floor": floor,
              "on_time_minus_floor": round(stats["on_time_ratio"] - floor["on_time_floor"], 5) if floor else None,
              "on_time_over_floor": round(stats["on_time_ratio"] / max(floor["on_time_floor"], 1e-9), 5) if floor else None,
              "messaging_floor": messaging,
              "bridge_cpu_over_messaging": round(cpu["bridge"] / max(messaging["robot_side_cpu"], 1e-9), 2) if messaging else None,
              "on_time_minus_messaging": round(stats["on_time_ratio"] - messaging["answered"], 5) if messaging else None,
              "targets": {"on_time_ratio": ">= 0.999 or on_time_minus_floor >= -0.001", "frames_lost": "0",
                          "cpu_share.bridge": "<= 0.25", "cpu_share.controller": "<= 0.30"}}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
