"""The two ends of the operator-link test (tests/test_operator_link.py), each run inside a network
namespace of the test's making:

- ``operator``: a teleop client on the operator's side of the link, in client mode (a remote
  station's), connected to the robot's router through ``--connect``. It puts the robot on its
  support and starts it balancing, takes control, then holds control at 50 Hz with the forward
  speed last read from its standard input (a number a line), as the teleop client does. It
  prints ``READY operator`` once the robot balances, and ``speed V`` as it takes each command.
- ``observer``: on the robot's side, beside the stack, a JSON line every 50 ms: robot time, the
  simulator's forward speed and attitude (ground truth), the telemetry's mode and teleop-timeout
  flag, the control holder.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

from whleaper.net.client import StackClient
from whleaper.wire.messages import TELEMETRY_TELEOP_TIMEOUT, Teleop

CLIENT_ID = 7100


def operator(args: argparse.Namespace) -> int:
    with StackClient(args.robot_id, [args.connect], config=args.config, telemetry=True) as client:
        client.start_balancing(client_id=CLIENT_ID)
        client.wait_robot_time(1.0)
        print("READY operator", flush=True)
        speed = [0.0]

        def read_stdin() -> None:
            for line in sys.stdin:
                try:
                    speed[0] = float(line)
                except ValueError:
                    continue
                print(f"speed {speed[0]}", flush=True)
        threading.Thread(target=read_stdin, daemon=True).start()
        while True:
            client.send_teleop(Teleop(client_id=CLIENT_ID, speed_m_s=speed[0], height_m=0.52))
            time.sleep(0.02)


def observer(args: argparse.Namespace) -> int:
    with StackClient(args.robot_id, [args.connect], telemetry=True, truth=True) as client:
        print("READY observer", flush=True)
        while True:
            time.sleep(0.05)
            if not client.truth or not client.telemetry:
                continue
            truth, tel = client.truth[-1], client.telemetry[-1]
            print(json.dumps({"t_s": truth["t_s"], "speed_m_s": round(truth["forward_speed_m_s"], 4),
                              "rpy_rad": [round(a, 4) for a in truth["base_rpy_rad"]], "mode": int(tel["mode"]),
                              "teleop_timed_out": bool(tel["flags"] & TELEMETRY_TELEOP_TIMEOUT),
                              "holder": int(tel["control_holder"])}), flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("role", choices=("operator", "observer"))
    parser.add_argument("--robot-id", required=True)
    parser.add_argument("--connect", required=True)
    parser.add_argument("--config", help="the zenoh configuration (the operator's: client mode)")
    args = parser.parse_args(argv)
    try:
        return operator(args) if args.role == "operator" else observer(args)
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
