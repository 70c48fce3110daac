"""``whleaper up``: starts the stack as separate processes and runs it.

    whleaper up                                  # simulator + controller + the scripted demo course
    whleaper up --script scenarios/squat.toml    # another timeline
    whleaper up --scenario twist --timing lockstep   # a scenario by name: runs, prints its figures, passes or fails
    whleaper up --list                           # the scenarios there are
    whleaper up --robot emulated-hardware --keyboard # the hardware bridge on emulated IMU and motors
    whleaper up --robot hardware --gamepad       # the hardware bridge on the robot (whleaper/robots/hardware.toml)
    whleaper up --gamepad | --keyboard           # drive it yourself
    whleaper up --no-teleop --keep               # just the stack; clients connect to tcp/127.0.0.1:7447
    whleaper up --record run.mcap                # also record every message (whleaper plot / replay it)
    whleaper up --dashboard --keyboard           # and the operator's page on http://127.0.0.1:8080

It starts a zenoh router, the simulator and the controller (and the teleop client), waits until
each is live, prints their progress, and shuts every process down cleanly on Ctrl-C or when the
script ends. It exits non-zero if a child dies or the script reports a fall.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from pathlib import Path

from whleaper.net.processes import Stack, format_cpus, other_cpus, parse_cpus
from whleaper.net.supervision import Supervisor, next_recording
from whleaper.net.transport import interrupt_on_sigint
from whleaper.resources import SCENARIOS_DIR
from whleaper.wire.keys import check_robot_id

SCENARIOS = SCENARIOS_DIR


def _summary(stack: Stack) -> None:
    from whleaper.net.client import StackClient
    try:
        with StackClient(stack.robot_id, [stack.connect]) as client:
            status = client.sim("status")
            mode = client.mode(stats=True)
            stats = client.sim("stats")
    except Exception as exc:  # noqa: BLE001 - a summary is best effort
        print(f"[up] no summary: {exc}", flush=True)
        return
    truth = status["truth"]
    x, y, _ = truth["wheel_centre_m"]
    roll, pitch, yaw = truth["base_rpy_rad"]
    print(f"[up] robot at x {x:+.2f} m, y {y:+.2f} m, heading {math.degrees(yaw):+.1f}°, "
          f"pitch {math.degrees(pitch):+.1f}°, controller in {mode['mode']}", flush=True)
    c = mode["compute_us"]
    print(f"[up] {stats['ticks']} ticks simulated ({status['t_s']:.1f} s), state→command latency p50 "
          f"{stats['latency_us']['p50']:.0f} µs p99 {stats['latency_us']['p99']:.0f} µs, controller compute p50 "
          f"{c['p50']:.0f} µs p99 {c['p99']:.0f} µs, decode errors {mode['counters']['decode_errors']}", flush=True)


class _EventPublisher:
    """The launcher's own events on ``events`` (source ``launcher``): a peer session linked, as the
    stack's processes are, to each of them, so an event reaches them while the router is down."""

    def __init__(self, stack: Stack):
        import zenoh

        from whleaper.net.transport import make_config
        from whleaper.wire.keys import Keys
        self.session = zenoh.open(make_config(stack.config, [stack.connect]))
        self.pub = self.session.declare_publisher(Keys(stack.robot_id).events)

    def event(self, kind: str, message: str, **fields) -> None:
        from whleaper.wire.messages import encode_json
        self.pub.put(encode_json({"source": "launcher", "kind": kind, "message": message, **fields}))

    def close(self) -> None:
        self.session.close()


def _first_comment(path: Path) -> str:
    """The first comment line of a scenario file: what it does."""
    for line in path.read_text().splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper up", description=__doc__.splitlines()[0])
    teleop = parser.add_mutually_exclusive_group()
    teleop.add_argument("--script", type=Path, default=SCENARIOS / "course.toml", help="timeline to play (TOML)")
    teleop.add_argument("--scenario", metavar="NAME", help="a scenario of scenarios/ by name (see --list)")
    teleop.add_argument("--list", action="store_true", help="list the scenarios and exit")
    teleop.add_argument("--gamepad", action="store_true")
    teleop.add_argument("--keyboard", action="store_true")
    teleop.add_argument("--no-teleop", action="store_true", help="start no teleop client")
    parser.add_argument("--timing", choices=("realtime", "lockstep"), default="realtime")
    parser.add_argument("--robot", choices=("simulator", "emulated-hardware", "hardware"), default="simulator",
                        help="the robot side: the pybullet simulator, the hardware bridge on emulated devices, "
                        "or the hardware bridge on the robot's devices")
    parser.add_argument("--hardware-config", type=Path, help="the bridge's devices and joints (default whleaper/robots/hardware.toml)")
    parser.add_argument("--gui", action="store_true", help="pybullet GUI")
    parser.add_argument("--robot-id", default="whleaper")
    parser.add_argument("--port", type=int, default=7447, help="router port on loopback")
    parser.add_argument("--router-listen", action="append", metavar="ENDPOINT",
                        help="the router's loopback endpoints (default tcp/127.0.0.1:PORT)")
    parser.add_argument("--tls-listen", action="append", metavar="ENDPOINT", default=[],
                        help="also take operator stations over mutual TLS here, e.g. tls/0.0.0.0:7448 "
                             "(with --certs; docs/security.md)")
    parser.add_argument("--certs", type=Path, metavar="DIR", help="the robot's certificate bundle (whleaper certs)")
    parser.add_argument("--config", type=Path, help="zenoh configuration of the services")
    parser.add_argument("--control-cpus", metavar="LIST", help="pin the router, simulator or bridge and controller to "
                        "these CPUs (e.g. 0, or 2-3) and every other process to the rest, so a dashboard or browser "
                        "cannot take the control loop's core (default: no pinning)")
    parser.add_argument("--cpu-latency-us", default="0", metavar="US|none",
                        help="while the stack runs, keep the CPUs out of idle states slower than this to leave "
                             "(Linux PM QoS, as root; the loop's processes sleep between messages; default 0: idle "
                             "CPUs poll, the fastest wake-up; none: leave the power management alone, as on battery)")
    parser.add_argument("--keep", action="store_true", help="keep the stack running after the script ends")
    parser.add_argument("--quiet", action="store_true", help="do not echo the children's output")
    parser.add_argument("--csv", type=Path, help="scenario: write its recorded ground truth to this CSV")
    parser.add_argument("--dashboard", action="store_true", help="also serve the operator's page (whleaper dashboard)")
    parser.add_argument("--dashboard-host", default="127.0.0.1", help="the page's address (default this machine only: "
                        "open it from elsewhere through an SSH tunnel; any other needs --dashboard-token)")
    parser.add_argument("--dashboard-token", help="the page's access token ('new': make one; docs/security.md)")
    parser.add_argument("--dashboard-port", type=int, default=8080)
    parser.add_argument("--record", type=Path, metavar="FILE.mcap", help="record every message of the run into this "
                        "MCAP file (the recorder starts before the teleop client and stops first)")
    parser.add_argument("--lock", metavar="KINDS", help="scenario: lock these joint kinds instead (e.g. hip_yaw: 8 DOF; "
                        "hip_roll,hip_yaw: 6 DOF)")
    parser.add_argument("--policy-dir", type=Path, help="the controller's walking policies (walk_<config>.npz; default "
                        "whleaper/policies/)")
    args = parser.parse_args(argv)
    if args.list:
        for path in sorted(SCENARIOS.glob("*.toml")):
            print(f"{path.stem:22s} {_first_comment(path)}")
        return 0
    if args.scenario is not None:
        args.script = SCENARIOS / f"{args.scenario}.toml"
        if not args.script.exists():
            names = ", ".join(sorted(p.stem for p in SCENARIOS.glob("*.toml")))
            print(f"[up] no scenario {args.scenario!r}; scenarios are {names}", file=sys.stderr)
            return 2
    check_robot_id(args.robot_id)
    if args.tls_listen and args.certs is None:
        print("[up] --tls-listen needs --certs DIR (the robot's bundle: `whleaper certs DIR`, docs/security.md)", file=sys.stderr)
        return 2
    try:
        control_cpus = parse_cpus(args.control_cpus) if args.control_cpus is not None else None
    except ValueError as exc:
        print(f"[up] --control-cpus: {exc}", file=sys.stderr)
        return 2
    try:
        cpu_latency = None if args.cpu_latency_us == "none" else int(args.cpu_latency_us)
        if cpu_latency is not None and cpu_latency < 0:
            raise ValueError(args.cpu_latency_us)
    except ValueError:
        print(f"[up] --cpu-latency-us {args.cpu_latency_us}: expected microseconds (0 or more) or none", file=sys.stderr)
        return 2
    sim_args = ["--report-every", "5"] + (["--gui"] if args.gui else [])
    hardware = args.robot != "simulator"
    controller_args = ["--policy-dir", str(args.policy_dir)] if args.policy_dir else []
    if hardware:  # the controller runs at the robot side's rate (the hardware configuration's rate_hz)
        from whleaper.devices.hardware_config import HARDWARE_FILE, load_hardware_config
        from whleaper.errors import WhleaperError
        from whleaper.model.robot import load_whleaper
        try:
            rate_hz = load_hardware_config(load_whleaper().joint_names, args.hardware_config or HARDWARE_FILE).rate_hz
        except WhleaperError as exc:
            print(f"[up] {exc}", file=sys.stderr)
            return 2
        controller_args += ["--rate-hz", f"{rate_hz:g}"]
    if hardware and not (args.gamepad or args.keyboard or args.no_teleop):
        args.no_teleop, args.keep = True, True  # the scripts drive the simulator (its support, its terrain)
    stack = Stack(timing=args.timing, robot_id=args.robot_id, port=args.port, sim_args=sim_args, echo=not args.quiet,
                  controller_args=controller_args,
                  config=args.config, router_listen=args.router_listen, certs=args.certs, tls_listen=args.tls_listen,
                  robot_side=args.robot, control_cpus=control_cpus, native_build="background", cpu_latency_us=cpu_latency,
                  bridge_args=["--report-every", "5"] + (
                      ["--config-file", str(args.hardware_config)] if args.hardware_config else []))
    interrupt_on_sigint()
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM shuts down like Ctrl-C
    t0 = time.monotonic()
    code = 0
    events: _EventPublisher | None = None
    try:
        side = {"simulator": f"simulator ({args.timing})", "emulated-hardware": "hardware bridge (emulated devices)",
                "hardware": "hardware bridge (the robot's devices)"}[args.robot]
        tls = f", operator stations on {', '.join(args.tls_listen)} (mutual TLS)" if args.tls_listen else ""
        print(f"[up] starting router (tcp/127.0.0.1:{args.port}{tls}), {side} and controller, "
              f"robot id {args.robot_id!r}", flush=True)
        stack.__enter__()
        print(f"[up] stack live in {time.monotonic() - t0:.1f} s", flush=True)
        if stack.cpu_latency is not None and not stack.cpu_latency.held:
            print(f"[up] --cpu-latency-us {cpu_latency}: not permitted here (root writes /dev/cpu_dma_latency): "
                  "idle CPUs may take longer to wake for the loop", flush=True)
        if control_cpus is not None:
            rest = format_cpus(other_cpus(control_cpus))
            print(f"[up] control processes on CPUs {format_cpus(control_cpus)}, the others on {rest}"
                  f" (a browser on this machine needs a cpuset on {rest}: taskset alone does not hold"
                  " Chromium, whose SwiftShader threads set their own CPUs)", flush=True)
        if hardware:
            devices = "emulated devices" if args.robot == "emulated-hardware" else "the robot's devices"
            print(f"[up] hardware bridge on {devices}; the motors stay out of motor mode until "
                  f"`whleaper query bridge enable --robot-id {args.robot_id} --connect tcp/127.0.0.1:{args.port}`; "
                  "Ctrl-C stops", flush=True)
        if args.dashboard:
            page = stack.start_child("dashboard", "clients.dashboard", stack.common() + [
                "--host", args.dashboard_host, "--port", str(args.dashboard_port)]
                + (["--token", args.dashboard_token] if args.dashboard_token else []))
            url = page.wait_ready(stack.ready_timeout_s).split()[-1]
            print(f"[up] dashboard on {url}", flush=True)
        if args.record is not None:
            stack.start_child("recorder", "clients.record", stack.common() + [str(args.record.resolve())])
            try:
                stack.children["recorder"].wait_ready(stack.ready_timeout_s)
                print(f"[up] recording every message into {args.record}", flush=True)
            except RuntimeError as exc:  # the recorder is not the robot: said (and its event), the stack goes on
                print(f"[up] the recorder did not start: {exc}", flush=True)
        teleop_done = False
        if not args.no_teleop:
            extra = ["--gamepad"] if args.gamepad else ["--keyboard"] if args.keyboard else ["--script", str(args.script)]
            if not (args.gamepad or args.keyboard):
                extra += ["--csv", str(args.csv)] if args.csv is not None else []
                extra += ["--lock", args.lock] if args.lock is not None else []
            interactive = args.gamepad or args.keyboard  # draws its own status line on this terminal
            stack.start_child("teleop", "clients.teleop", stack.common() + extra, capture=not interactive)
        events = _EventPublisher(stack)
        record_path = args.record.resolve() if args.record is not None else None
        supervisor = Supervisor(stack, events.event, interactive_teleop=bool(args.gamepad or args.keyboard),
                                restart_args={"recorder": lambda n: stack.common() + [str(next_recording(record_path, n))]}
                                if record_path is not None else {})
        while True:
            ended = supervisor.check()  # a dead process: restarted, reported or the run's end (POLICIES)
            if ended is not None:
                code = ended
                break
            teleop = stack.children.get("teleop") if not args.no_teleop else None
            if teleop is not None and teleop.popen.poll() is not None and teleop.popen.returncode >= 0 \
                    and not teleop_done:
                teleop_done = True
                code = teleop.popen.returncode
                print(f"[up] teleop finished ({'ok' if code == 0 else f'exit {code}'})", flush=True)
                _summary(stack)
                if not args.keep:
                    break
            time.sleep(0.1)
    except KeyboardInterrupt:
        print("\n[up] interrupted: shutting down", flush=True)
    except (RuntimeError, TimeoutError) as exc:
        print(f"[up] {exc}", flush=True)
        code = 1
    finally:
        if events is not None:
            events.close()
        recorder = stack.children.get("recorder")
        if recorder is not None:
            recorder.stop(grace_s=30.0)  # first (SIGINT): it writes what it holds and finishes the file
        codes = stack.close()
        bad = {n: c for n, c in codes.items() if c not in (0, None, -2, 130)}
        print(f"[up] stopped ({', '.join(f'{n} {c}' for n, c in codes.items())})", flush=True)
        if bad and code == 0 and "teleop" not in bad:
            code = 1
    return code


if __name__ == "__main__":
    sys.exit(main())
