"""The hardware bridge end to end at 1 kHz: controller ↔ bridge ↔ emulated motors and IMU (each
emulator a process of its own speaking the real bytes), the controller holding the legs in STAND,
for ``--seconds`` (default 30).

Prints one JSON line:
- ``on_time_ratio``: share of ticks whose command arrived within the period (target >= 0.99);
- ``latency_us``: state published → answering command received, at the bridge;
- ``work_us``: the bridge's own work per tick (devices read, state out, motor commands sent);
- ``can_frames_sent`` / ``emulator_frames``: every motor frame the bridge sent since it started,
  and how many the motor emulator received, counted at one moment with the frames in flight
  landed (the bridge holds its loop meanwhile; ``frames_lost`` the difference, target 0);
- ``state_reflects_emulator``: the state's knee angles against the emulated motors' (|error| max).
"""

from __future__ import annotations

import argparse
import json
import time

from common import percentiles, progress  # noqa: F401 (percentiles kept for symmetry with the others)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--transport", choices=("can", "ethercat"), default="can",
                        help="the motors' transport (ethercat: a fake master in the bridge, the motors behind it)")
    parser.add_argument("--control-cpus", metavar="LIST",
                        help="pin router, bridge and controller to these CPUs and the emulators to the others "
                             "(as whleaper up --control-cpus; default: unpinned)")
    args = parser.parse_args()
    from whleaper.net.client import StackClient
    from whleaper.net.processes import Stack, parse_cpus
    control = parse_cpus(args.control_cpus) if args.control_cpus else None
    from whleaper.wire.messages import decode_state
    progress(f"starting controller + bridge on emulated devices ({args.transport}) for {args.seconds:g} s ...")
    # The emulated motors answer from a process that this 2-core machine sometimes leaves waiting
    # for tens of milliseconds: their reply timeout here is 50 ms (the robot's is 10 ms).
    with Stack(robot_side="emulated-hardware", bridge_args=["--reply-timeout", "0.05", "--transport", args.transport],
               control_cpus=control) as stack, StackClient(stack.robot_id, [stack.connect]) as client:
        def bridge(op, **fields):
            return client.call(client.keys.bridge, {"op": op, **fields})
        bridge("enable")
        client.mode("stand")
        time.sleep(2.0)  # the legs at the pose
        bridge("stats", clear=True)
        t0 = time.monotonic()
        while time.monotonic() - t0 < args.seconds:
            time.sleep(min(5.0, max(0.0, args.seconds - (time.monotonic() - t0))))
            progress(f"  {time.monotonic() - t0:5.1f} s")
        stats = bridge("stats")
        end = bridge("emulate", stats=True)
        states = []
        sub = client.session.declare_subscriber(client.keys.state, lambda s: states.append(decode_state(s.payload.to_bytes())))
        time.sleep(0.2)
        sub.undeclare()
        status = bridge("status")
    sent = end["can_frames_sent"]  # every frame since the start, the enable frames included
    received = end["emulator_frames"]
    knee_err = max(abs(states[-1].q_rad[3] - status["motors"]["left_knee"]["position_rad"]),
                   abs(states[-1].q_rad[8] + status["motors"]["right_knee"]["position_rad"])) if states else None
    result = {"transport": args.transport, "seconds": args.seconds, "control_cpus": sorted(control) if control else None,
              "ticks": stats["ticks"], "answered": stats["answered"],
              "on_time_ratio": round(stats["on_time_ratio"], 5),
              "latency_us": {k: round(v, 1) for k, v in stats["latency_us"].items()},
              "work_us": {k: round(v, 1) for k, v in stats["work_us"].items()},
              "can_frames_sent": sent, "emulator_frames": received, "frames_lost": sent - received,
              "state_reflects_emulator": {"knee_error_rad": knee_err}, "faults": status["faults"],
              "watchdog_trips": status["watchdog_trips"], "targets": {"on_time_ratio": ">= 0.99", "frames_lost": "0"}}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
