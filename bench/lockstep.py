"""Lockstep simulation over zenoh: how many times faster than real time the full loop runs
(simulator and controller as separate processes, the robot balancing and driving).

Prints one JSON line: ``realtime_factor`` (robot seconds per wall second, target >= 2), and the
state→command latency the simulator saw.
"""

from __future__ import annotations

import argparse
import json
import time

from common import balancing_stack, control_cpus, progress

from whleaper.wire.messages import Teleop


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="wall-clock seconds to measure")
    parser.add_argument("--control-cpus", metavar="LIST|none", default="none",
                        help="pin router, simulator and controller to these CPUs (as whleaper up --control-cpus; default: none, unpinned)")
    args = parser.parse_args()
    control = control_cpus(args.control_cpus)
    progress(f"starting the stack (lockstep) for {args.seconds:g} s{f' on CPUs {sorted(control)}' if control else ''} ...")
    with balancing_stack("lockstep", 0.5, control_cpus=control) as client:
        t_robot0, t0 = client.sim("status")["t_s"], time.monotonic()
        while time.monotonic() - t0 < args.seconds:
            client.send_teleop(Teleop(client_id=4242, speed_m_s=0.5, take_control=True))
            time.sleep(0.05)
        t_robot1, t1 = client.sim("status")["t_s"], time.monotonic()
        stats = client.sim("stats")
        mode = client.mode()["mode"]
    factor = (t_robot1 - t_robot0) / (t1 - t0)
    print(json.dumps({"control_cpus": sorted(control) if control else None, "wall_s": round(t1 - t0, 2),
                      "robot_s": round(t_robot1 - t_robot0, 2),
                      "realtime_factor": round(factor, 3), "tick_us": round(1e6 / factor / 1000.0, 1),
                      "latency_us": {k: round(v, 1) for k, v in stats["latency_us"].items()},
                      "controller_mode_at_end": mode, "target": {"realtime_factor": ">= 2"}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
