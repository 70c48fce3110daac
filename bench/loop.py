"""Closed loop in real time at 1 kHz: simulator and controller as separate processes over zenoh,
the robot balancing, for ``--seconds`` (default 60); then the same loop in one process without
zenoh, so the cost of the network shows as a ratio. Router, simulator and controller run pinned to
the first CPU where there are two or more, as ``whleaper up --control-cpus 0`` runs them
(``--control-cpus none``: unpinned; on this project's 2-core machine, in each of 6 alternating
pairs pinned was on time more often: 0.997-0.9999 against 0.991-0.998).

Prints one JSON line:
- ``on_time_ratio``: share of ticks whose command arrived within the period (target >= 0.999, or
  within 0.001 of the floor);
- ``latency_us``: state published → answering command received, at the simulator (one clock;
  target p99 <= 1000);
- ``compute_us``: the controller's compute per tick, decode to publish (target p99 <= 250);
- ``cpu_share``: each process's CPU time over the run's wall time (1.0: a whole core; targets:
  the controller <= 0.30, and no process near 1.0 while it waits);
- ``floor``: the on-time share this host leaves a loop, measured first in the same run
  (``bench/stalls.py``'s :func:`on_time_floor`), and ``on_time_minus_floor``;
- ``inprocess_latency_us``: sensors read → command ready with both in one process (message
  encode/decode included, no transport); ``network_over_inprocess_p50``: the ratio of the p50s.

``--tls``: then the same loop again, for as long, on a stack whose router also takes stations over
mutual TLS with the rights per role (docs/security.md), with an operator's station connected over
TLS watching the telemetry and holding teleop at 50 Hz: ``tls`` has its figures, and
``tls_over_tcp`` the ratios of its latency p50 and p99 and on-time ratio to the plain run's. The
1 kHz path stays on loopback TCP in both, so the ratios should be 1 within the machine's noise.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from common import balancing_stack, control_cpus, percentiles, progress
from stalls import on_time_floor

from whleaper.net.processes import CpuMeter, free_port


def inprocess(ticks: int) -> list[float]:
    """Simulator and controller in one process: the same work minus zenoh."""
    from whleaper.model.robot import load_whleaper
    from whleaper.modes.controller import Controller
    from whleaper.modes.motors import clamp_command
    from whleaper.sim.world import SimWorld
    from whleaper.wire.messages import Mode, decode_command, decode_state, encode_command, encode_state

    robot = load_whleaper()
    world, ctl = SimWorld(robot), Controller(robot)
    world.reset(hold=True)
    latencies, seq = [], 0
    for k in range(ticks + 700):
        if k == 1:
            ctl.request_mode(Mode.STAND)
        elif k == 500:
            ctl.request_mode(Mode.SLIDE)
        elif k == 550:
            world.release()
        t0 = time.perf_counter()
        s = world.read()
        seq += 1
        state = decode_state(encode_state(seq, world.t, s.quat_wxyz, s.gyro, s.accel, s.q, s.dq, world.applied_tau,
                                          None, world.faults()))
        ctl.accept(state)
        cmd = ctl.step(state)
        c = decode_command(encode_command(seq, seq, state.t_s, cmd.q_des, cmd.dq_des, cmd.kp, cmd.kd, cmd.tau_ff, cmd.enable))
        if k >= 700:
            latencies.append(1e6 * (time.perf_counter() - t0))
        world.step(s, clamp_command(world.limits, c.q_des_rad, c.dq_des_rad_s, c.kp_nm_rad, c.kd_nms_rad, c.tau_ff_nm)
                   if c.enable else None)
    world.close()
    return latencies


def run_loop(seconds: float, control, tls: bool = False) -> dict:
    """The loop's figures over ``seconds`` of real time; ``tls``: on a secured stack, with an
    operator's station connected over mutual TLS."""
    with contextlib.ExitStack() as exits:
        kwargs, station = {}, None
        if tls:
            from whleaper.net.security import make_certificates
            tmp = Path(exits.enter_context(tempfile.TemporaryDirectory(prefix="whleaper-bench-certs-")))
            make_certificates(tmp, operators=["bench"])
            endpoint = f"tls/127.0.0.1:{free_port()}"
            kwargs = {"certs": tmp / "robot", "tls_listen": [endpoint]}
        stack, client = exits.enter_context(balancing_stack("realtime", 1.0, with_stack=True, control_cpus=control, **kwargs))
        if tls:
            from whleaper.net.client import StackClient
            from whleaper.wire.messages import Teleop
            station = exits.enter_context(StackClient(stack.robot_id, [endpoint.replace("127.0.0.1", "localhost")],
                                                      certs=tmp / "operator-bench", telemetry=True))
            station.wait_telemetry(lambda t: True, 10.0)
            station.send_teleop(Teleop(client_id=777, take_control=True))
        client.mode(stats=True, clear=True)
        client.sim("stats", clear=True)
        meter = CpuMeter(stack.children)
        t0 = last = time.monotonic()
        while (now := time.monotonic()) - t0 < seconds:
            if station is not None:
                station.send_teleop(Teleop(client_id=777))  # the operator holds control at 50 Hz
                time.sleep(0.02)
            else:
                time.sleep(min(0.5, seconds - (now - t0)))
            if now - last >= 5.0:
                progress(f"  {now - t0:5.1f} s")
                last = now
        cpu = meter.shares()
        sim = client.sim("stats")
        ctl = client.mode(stats=True)
        held = stack.cpu_latency.us if stack.cpu_latency.held else None
        out = {"cpu_share": cpu, "cpu_latency_held_us": held,
               "ticks": sim["ticks"], "answered": sim["answered"], "on_time_ratio": round(sim["on_time_ratio"], 5),
               "latency_us": {k: round(v, 1) for k, v in sim["latency_us"].items()},
               "compute_us": {k: round(ctl["compute_us"][k], 1) for k in ("p50", "p99", "max")},
               "controller_mode_at_end": ctl["mode"], "fell": ctl["mode"] != "SLIDE"}
        if station is not None:
            out["station_telemetry"] = len(station.telemetry)
            out["teleop_holder_is_station"] = ctl["teleop_holder"] == 777
        return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--control-cpus", metavar="LIST|none",
                        help="pin router, simulator and controller to these CPUs (as whleaper up --control-cpus; "
                             "default: the first one, with two or more CPUs; none: unpinned)")
    parser.add_argument("--floor-seconds", type=float, default=10.0, help="first, this long measuring the on-time "
                        "floor this host leaves (bench/stalls.py; 0: skip)")
    parser.add_argument("--tls", action="store_true", help="then the same loop on a stack taking a station over mutual "
                        "TLS, with the ratios")
    args = parser.parse_args()
    control = control_cpus(args.control_cpus)
    floor = None
    if args.floor_seconds > 0:
        progress(f"the on-time floor this host leaves, {args.floor_seconds:g} s ...")
        floor = on_time_floor(args.floor_seconds)
    progress(f"starting the stack (real time) for {args.seconds:g} s of balancing"
             f"{f' on CPUs {sorted(control)}' if control else ''} ...")
    plain = run_loop(args.seconds, control)
    progress("in-process loop ...")
    local = inprocess(10_000)
    result = {
        "seconds": args.seconds, "control_cpus": sorted(control) if control else None, **plain,
        "inprocess_latency_us": percentiles(local),
        "network_over_inprocess_p50": round(plain["latency_us"]["p50"] / float(np.percentile(local, 50)), 2),
        "floor": floor,
        "on_time_minus_floor": round(plain["on_time_ratio"] - floor["on_time_floor"], 5) if floor else None,
        "on_time_over_floor": round(plain["on_time_ratio"] / max(floor["on_time_floor"], 1e-9), 5) if floor else None,
        "targets": {"on_time_ratio": ">= 0.999 or on_time_minus_floor >= -0.001", "latency_us.p99": "<= 1000",
                    "compute_us.p99": "<= 250", "cpu_share.controller": "<= 0.30"},
    }
    if args.tls:
        progress(f"the same loop with an operator's station over mutual TLS, {args.seconds:g} s ...")
        tls = result["tls"] = run_loop(args.seconds, control, tls=True)
        result["tls_over_tcp"] = {**{k: round(tls["latency_us"][k] / plain["latency_us"][k], 2) for k in ("p50", "p99")},
                                  "on_time_ratio": round(tls["on_time_ratio"] / max(plain["on_time_ratio"], 1e-9), 4)}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
