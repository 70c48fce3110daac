"""The ``whleaper`` command.

- ``whleaper up`` (the default): the whole stack in simulation, driving the demo course
  (``services.launcher``); ``whleaper sim``, ``controller``, ``router``, ``teleop``, ``query``
  run one process each (``--help`` on each); ``whleaper experiment`` runs the DOF experiments;
  ``whleaper record``, ``plot`` and ``replay`` record a robot's traffic into an MCAP file, plot it
  and publish it again.
- ``whleaper pendulum``: loads the model and prints, at a few poses, the equivalent pendulum and
  the LQR gains the controller would use there.
- ``whleaper urdf``: regenerates the URDF from the parameter file.
- ``whleaper certs DIR``: the robot's certificate authority and the certificates of the robot,
  its operators and observers, for running on a network (docs/security.md).

The process commands are imported only when used: the library itself never imports zenoh or
pybullet.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from whleaper.control.lqr import GainSchedule, LqrWeights, forward_gain, yaw_gain
from whleaper.control.pendulum import equivalent_pendulum
from whleaper.control.wip import WipParameters
from whleaper.model import description
from whleaper.model.robot import load_whleaper

#: Named poses: (hip roll, hip yaw, hip pitch, knee) in degrees, same on both legs unless a pair.
POSES_DEG = {
    "extended": (0.0, 0.0, 0.0, 0.0),
    "nominal": (0.0, 0.0, -30.0, 60.0),
    "deepest squat": (0.0, 0.0, -60.0, 120.0),
    "legs split": (-15.0, 0.0, -30.0, 60.0),
    "hip yaw 5 deg": (0.0, 5.0, -30.0, 60.0),
    "one leg shorter": ((0.0, 0.0, -30.0, 60.0), (0.0, 0.0, -45.0, 90.0)),
}


def _pose_vector(robot, spec) -> np.ndarray:
    left, right = (spec, spec) if not isinstance(spec[0], tuple) else spec
    values = {}
    for side, angles in (("left", left), ("right", right)):
        for joint, deg in zip(robot.legs[side].pose_joints, angles):
            values[joint] = math.radians(deg)
    return robot.joint_vector(values)


def cmd_pendulum(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    robot = load_whleaper()
    print(f"Whleaper model: {robot.num_joints} joints, {robot.total_mass_kg:.2f} kg, "
          f"wheel radius {robot.wheel_radius_m:.3f} m ({robot.config.urdf_path.name})")
    weights = LqrWeights()
    print(f"LQR weights: Q = diag{weights.q_forward}, R = {weights.r_forward}; "
          f"yaw Q = diag{weights.q_yaw}, R = {weights.r_yaw}; dt = {args.dt * 1e3:g} ms")
    header = (f"{'pose':<17} {'height':>7} {'m_p':>6} {'l_p':>7} {'I_p':>8} {'tilt0':>7} {'track':>6}"
              f"  {'K [x, xd, th, thd]':<34} {'K_yaw':<14}")
    print(header)
    print("-" * len(header))
    for name, spec in POSES_DEG.items():
        qj = _pose_vector(robot, spec)
        ep = equivalent_pendulum(robot, qj)
        p = WipParameters.from_pendulum(ep)
        k = forward_gain(p, weights, args.dt)
        ky = yaw_gain(p.yaw_input_gain, weights, args.dt)
        height = float(ep.axle_midpoint @ -ep.normal_axis) + ep.wheel_radius
        print(f"{name:<17} {height:6.3f}m {ep.m_p:5.2f}kg {ep.l_p:6.3f}m {ep.I_p:7.4f} "
              f"{math.degrees(ep.tilt_offset_rad):6.2f}° {ep.wheel_track:5.3f}m"
              f"  [{', '.join(f'{v:7.2f}' for v in k)}]  [{', '.join(f'{v:5.2f}' for v in ky)}]")
    print("units: height of the hip centres above the ground, I_p in kg m², K in N m per state unit")
    print("building the gain schedule over the whole joint range ...", flush=True)
    schedule = GainSchedule.for_robot(robot, weights, args.dt)
    rng = np.random.default_rng(0)
    errors = [schedule.relative_error(WipParameters.from_pendulum(equivalent_pendulum(robot, robot.random_positions(rng))))
              for _ in range(args.check)]
    print(f"gain schedule: l_p {schedule.l_grid[0]:.3f}..{schedule.l_grid[-1]:.3f} m x "
          f"I_p {schedule.i_grid[0]:.3f}..{schedule.i_grid[-1]:.3f} kg m² ({len(schedule.l_grid)}x{len(schedule.i_grid)}); "
          f"largest gain error against exact Riccati solves at {args.check} random poses: {100 * max(errors):.3f} %")
    if args.plot:
        from whleaper.analysis.plots import plot_control_core
        print(f"plot: {plot_control_core(robot, args.plot, args.dt, weights, schedule)}")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_certs(args: argparse.Namespace) -> int:
    from whleaper.errors import InvalidInputError
    from whleaper.net.security import make_certificates
    try:
        bundles = make_certificates(args.dir, args.host, args.operator, args.observer, args.days)
    except InvalidInputError as exc:
        print(f"whleaper certs: {exc}", file=sys.stderr)
        return 2
    print(f"authority: {args.dir / 'ca'} (ca.key signs new certificates: keep it off the operator stations)")
    for bundle in bundles:
        print(f"{bundle.common_name():>8}: {bundle.directory} (ca.pem, cert.pem, key.pem)")
    if not bundles:
        print("nothing new: give --operator NAME, --observer NAME or --host to make more")
    return 0


def cmd_urdf(args: argparse.Namespace) -> int:
    return description.main(["--params", str(args.params), "--out", str(args.out)])


#: Commands that run one of the stack's processes: name -> (module, help).
PROCESSES = {
    "up": ("services.launcher", "start simulator, controller and teleop; drive the demo course"),
    "sim": ("services.simulator", "the pybullet simulator process"),
    "controller": ("services.controller", "the controller service"),
    "router": ("services.router", "the stack's zenoh router"),
    "bridge": ("services.bridge", "the hardware bridge (IMU over serial, motors over CAN; --emulate for emulated devices)"),
    "teleop": ("clients.teleop", "teleop client: --script FILE, --gamepad or --keyboard"),
    "query": ("clients.query", "query the kinematics RPC (pendulum, ik, fk, com, limits, gains, mode)"),
    "experiment": ("clients.experiment", "the paper's DOF experiments (twist, base stability): CSVs and PNGs"),
    "record": ("clients.record", "record every message of a robot into an MCAP file (Foxglove opens it)"),
    "plot": ("clients.plot", "plots and a summary of a recording (tilt, speed, yaw, torques, latency)"),
    "replay": ("clients.replay", "publish a recording again at its recorded pace (develop clients without a robot)"),
    "dashboard": ("clients.dashboard", "the operator's web page (viser): the robot in 3D, telemetry, plots, controls, emergency stop"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in PROCESSES:
        import importlib
        name, rest = (argv[0], argv[1:]) if argv else ("up", [])
        return importlib.import_module(PROCESSES[name][0]).main(rest)
    parser = argparse.ArgumentParser(prog="whleaper", description="Whleaper control stack", epilog="processes: " + "; ".join(
        f"{name}: {h}" for name, (_, h) in PROCESSES.items()))
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser("pendulum", help="print the equivalent pendulum and LQR gains at a few poses")
    p.add_argument("--dt", type=float, default=1e-3, help="control period [s]")
    p.add_argument("--check", type=int, default=200, help="random poses to check the gain schedule at")
    p.add_argument("--plot", metavar="PNG", help="also write a figure: pendulum over the squat, gains, LQR responses")
    p.set_defaults(func=cmd_pendulum)
    u = sub.add_parser("urdf", help="regenerate whleaper/robots/urdf/whleaper.urdf from whleaper/robots/whleaper.toml")
    u.add_argument("--params", default=description.DEFAULT_PARAMETER_FILE)
    u.add_argument("--out", default=description.DEFAULT_URDF_FILE)
    u.set_defaults(func=cmd_urdf)
    c = sub.add_parser("certs", help="make the certificates for running on a network (docs/security.md)",
                       description="Makes (once) a certificate authority in DIR/ca, the robot's bundle in DIR/robot "
                       "(its router's TLS certificate) and a bundle per operator and observer "
                       "(DIR/operator-NAME, DIR/observer-NAME): copy each bundle to its machine.")
    c.add_argument("dir", type=Path, help="where the authority and the bundles go")
    c.add_argument("--host", action="append", default=[], help="a name or address operators reach the robot by "
                   "(repeatable; the robot's certificate is made again with them)")
    c.add_argument("--operator", action="append", default=[], metavar="NAME", help="an operator's bundle (repeatable)")
    c.add_argument("--observer", action="append", default=[], metavar="NAME", help="an observer's bundle (repeatable)")
    c.add_argument("--days", type=int, default=3650, help="validity of new certificates")
    c.set_defaults(func=cmd_certs)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
