"""Kinematics query tool: a command-line client of the controller's kinematics RPC.

    whleaper query pendulum                        # at the nominal pose
    whleaper query pendulum --joint left_knee=1.2 --joint right_knee=1.2
    whleaper query ik --height 0.40 --split 0.06   # joint angles for a pose command
    whleaper query fk --frames imu left_wheel_center
    whleaper query com | limits | gains [--json]
    whleaper query mode [stand|slide|damp]         # the mode RPC (status without an argument)
    whleaper query bridge [enable|disable|estop|clear_estop|clear_faults|stats]   # the hardware bridge

Angles in radians. ``--q`` takes all 10 joint angles in wire order as a JSON list. Exits 0 on a
reply, 1 on an error reply (printed with its type), 2 when no controller answers.
"""

from __future__ import annotations

import argparse
import json
import sys

from whleaper.net.client import RpcError, StackClient
from whleaper.net.transport import add_common_arguments
from whleaper.wire.keys import KINEMATICS_QUERIES


def _pose(args) -> object | None:
    if args.q is not None:
        return json.loads(args.q)
    if args.joint:
        out = {}
        for item in args.joint:
            name, _, value = item.partition("=")
            out[name] = float(value)
        return out
    return None


def _print_human(query: str, reply: dict) -> None:
    if query == "pendulum":
        print(f"m_p {reply['m_p']:.3f} kg   I_p {reply['I_p']:.4f} kg m²   l_p {reply['l_p']:.4f} m   "
              f"tilt offset {reply['tilt_offset_rad']:+.4f} rad")
        print(f"wheels: radius {reply['wheel_radius']:.3f} m, track {reply['wheel_track']:.3f} m, "
              f"mass {reply['wheel_mass']:.2f} kg, spin inertia {reply['wheel_spin_inertia']:.5f} kg m²")
    elif query == "ik":
        for side in ("left", "right"):
            print(f"{side:5s} reachable {reply['reachable'][side]!s:5s} position error "
                  f"{1e3 * reply['position_error_m'][side]:.3f} mm")
        for name, value in reply["joints"].items():
            print(f"  {name:16s} {value:+.4f} rad")
    elif query == "fk":
        for name, frame in reply["frames"].items():
            x, y, z = frame["position_m"]
            print(f"{name:20s} x {x:+.4f}  y {y:+.4f}  z {z:+.4f} m")
    elif query == "com":
        x, y, z = reply["com_m"]
        print(f"mass {reply['mass_kg']:.3f} kg, CoM x {x:+.4f} y {y:+.4f} z {z:+.4f} m (base frame)")
    elif query == "limits":
        for j in reply["joints"]:
            lo = "-inf" if j["lower_rad"] is None else f"{j['lower_rad']:+.3f}"
            hi = "+inf" if j["upper_rad"] is None else f"{j['upper_rad']:+.3f}"
            print(f"{j['name']:16s} [{lo}, {hi}] rad  {j['velocity_rad_s']:.0f} rad/s  {j['effort_nm']:.0f} N m")
    elif query == "gains":
        print(f"K forward {[round(k, 3) for k in reply['k_forward']]}  K yaw {[round(k, 3) for k in reply['k_yaw']]}"
              f"  ({reply['source']})")
    else:
        print(json.dumps(reply, indent=2))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper query", description="Query the controller's kinematics RPC")
    add_common_arguments(parser)
    parser.add_argument("query", choices=(*KINEMATICS_QUERIES, "mode", "bridge"))
    parser.add_argument("mode", nargs="?", help="mode query: the mode to request; bridge query: the op (default status)")
    parser.add_argument("--q", help="10 joint angles [rad] as a JSON list, wire order")
    parser.add_argument("--joint", action="append", metavar="NAME=RAD", help="one joint angle (others nominal)")
    parser.add_argument("--frames", nargs="+", help="fk: frame names")
    for name in ("height", "roll", "split", "heading", "twist"):
        parser.add_argument(f"--{name}", type=float, help=f"ik: pose {name} [m or rad]")
    parser.add_argument("--json", action="store_true", help="print the raw JSON reply")
    parser.add_argument("--timeout", type=float, default=3.0)
    args = parser.parse_args(argv)
    body: dict = {}
    if args.query in ("fk", "pendulum", "com", "gains"):
        pose = _pose(args)
        if pose is not None:
            body["q"] = pose
    if args.query == "fk" and args.frames:
        body["frames"] = args.frames
    if args.query == "ik":
        units = {"height": "height_m", "roll": "roll_rad", "split": "split_m", "heading": "heading_rad", "twist": "twist_rad"}
        body["pose"] = {field: getattr(args, name) for name, field in units.items() if getattr(args, name) is not None}
    with StackClient.from_args(args) as client:
        try:
            if args.query == "mode":
                reply = client.call(client.keys.mode, {"mode": args.mode} if args.mode else {}, args.timeout)
            elif args.query == "bridge":
                reply = client.call(client.keys.bridge, {"op": args.mode or "status"}, args.timeout)
            else:
                reply = client.call(client.keys.kinematics(args.query), body, args.timeout)
        except RpcError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        except TimeoutError as exc:
            print(f"no {'bridge' if args.query == 'bridge' else 'controller'} answered: {exc}", file=sys.stderr)
            return 2
    if args.json or args.query in ("mode", "bridge"):
        print(json.dumps(reply, indent=None if args.json else 2))
    else:
        _print_human(args.query, reply)
    return 0


if __name__ == "__main__":
    sys.exit(main())
