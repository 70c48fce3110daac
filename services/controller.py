"""The controller process: answers every state with a command, at the robot side's pace.

It subscribes ``state``, ``teleop`` and ``estop``, publishes ``command`` (one per state), ``telemetry``
(100 Hz) and ``events``, and serves ``rpc/mode`` and the kinematics RPC ``rpc/kinematics/<query>``.
The logic is :class:`whleaper.modes.controller.Controller`; this file only moves bytes:

- zenoh callbacks only hand payloads over (a slot for the latest state, queues for the rest);
- the main thread decodes, runs the tick, publishes the command, then telemetry and events, then
  serves mode requests (they change the controller, so they run between ticks);
- kinematics queries run in a worker thread with their own model data, beside the loop.

Every payload that fails to decode is counted (telemetry ``decode_errors``, ``rpc/mode`` status)
and dropped; the service keeps running. Teleop messages pass :class:`TeleopGate` first (replayed
and stale ones are dropped and counted); a sample on ``estop`` latches the emergency stop, whatever
its payload. It starts in DAMP, whatever it was doing before a restart.

    python -m services.controller [--robot-id ID] [--connect …]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from whleaper.control.lqr import GainSchedule
from whleaper.errors import InvalidInputError
from whleaper.model.robot import load_whleaper
from whleaper.modes.controller import Controller, ControllerSettings
from whleaper.modes.manoeuvres import make_manoeuvre
from whleaper.modes.teleop import TeleopGate, parse_mode
from whleaper.net.transport import (
    SampleWindow,
    Service,
    Waker,
    add_common_arguments,
    freeze_heap,
    log,
    reply_error,
    reply_json,
)
from whleaper.resources import POLICIES_DIR
from whleaper.walking.policy import load_walk_policies
from whleaper.walking.walker import WALK_WHEELS, WALK_WHEELS_DEFAULT, WalkSettings, walk_settings
from whleaper.wire.messages import DecodeError, Mode, decode_json, decode_state, decode_teleop, encode_command
from whleaper.wire.rpc import KinematicsService
from whleaper.wire.schema import ESTOP_MESSAGE, MODE_RPC, check_members, check_request

WALK_RATE_HZ = 1000.0  # the rate the walking policies were trained at (their decimation counts its ticks)
IDLE_CHECK_S = 0.05  # with no state coming, the loop checks for a lost robot side this often
RPC_SPIN_S = 0.002  # kinematics worker: poll this long after a reply before blocking again


class ControllerService(Service):
    def __init__(self, args: argparse.Namespace):
        super().__init__("controller", args)
        # A thread that wants the GIL waits at most this long: keeps the RPC worker from delaying
        # the 1 kHz loop by the default 5 ms.
        sys.setswitchinterval(2e-4)
        t0 = time.perf_counter()
        robot = load_whleaper()
        # The robot side's rate: the LQR gains are discretised at its period, each state answered.
        dt = 1.0 / args.rate_hz
        schedule = GainSchedule.for_robot(robot, dt=dt)
        settings = ControllerSettings(dt=dt, walk=walk_settings(args.walk_wheels), drive_envelope=not args.paper_lqr,
                                      push_recovery=not args.paper_lqr, turn_posture=not args.paper_lqr)
        walking = args.rate_hz == WALK_RATE_HZ  # the policies step every POLICY_DECIMATION ticks of 1 ms
        self.ctl = Controller(robot, settings, schedule=schedule,
                              walk_policies=load_walk_policies(args.walk_policy, args.policy_dir,
                                                                 skipped=lambda msg: log("controller", msg))
                              if walking else {})
        if not walking:
            log(self.name, f"at {args.rate_hz:g} Hz: the walking policies run on {WALK_RATE_HZ:g} Hz ticks, WALK refused")
        elif self.ctl.walk_policies:
            log(self.name, "walking policies: " + ", ".join(f"{k} ({p.meta.get('steps', '?')} training steps)"
                                                           for k, p in sorted(self.ctl.walk_policies.items())))
        else:
            log(self.name, "no walking policy found: WALK will be refused")
        # The RPC has its own model (and data): it runs beside the loop.
        self.kinematics = KinematicsService(load_whleaper(), schedule, self._current_gain)
        log(self.name, f"model and gain schedule ready in {time.perf_counter() - t0:.1f} s; balance tick "
                       + ("compiled" if self.ctl.core.compiled else "in Python (the compiled tick is not built)"))
        self.dropped_states = 0  # states superseded before the loop took them
        self.compute_us = SampleWindow()
        self.command_seq = 0
        self.rpc_served = 0
        k = self.keys
        self.cmd_pub = self.session.declare_publisher(k.command, express=True)
        self.telemetry_pub = self.session.declare_publisher(k.telemetry)
        # Inboxes on one waker: the loop sleeps blocked until a state, a teleop message, an
        # emergency stop or a mode request comes (no CPU while it waits, docs/design.md §2).
        self.waker = Waker()
        self.state_sub = self.waker.inbox(256)
        self.teleop_sub = self.waker.inbox(1024)
        self.estop_sub = self.waker.inbox(64)
        self.mode_rpc = self.waker.inbox(64)
        self._subscribers = [self.session.declare_subscriber(k.state, self.state_sub),
                             self.session.declare_subscriber(k.teleop, self.teleop_sub),
                             self.session.declare_subscriber(k.estop, self.estop_sub),
                             self.session.declare_queryable(k.mode, self.mode_rpc)]
        self.teleop_gate = TeleopGate()
        self.kinematics_rpc = self.session.declare_queryable(k.kinematics("*"), zenoh.handlers.FifoChannel(256))
        self.worker = threading.Thread(target=self._serve_kinematics, name="kinematics-rpc", daemon=True)

    def close(self) -> None:
        """Closes the session, then waits for the RPC thread: closing ends its blocked ``recv``.
        A daemon thread still inside zenoh when the interpreter finalises is unwound by
        ``pthread_exit`` through zenoh's frames, which aborts the process ("FATAL: exception not
        rethrown", seen once on Ctrl-C)."""
        self.stop.set()
        try:
            super().close()
        finally:
            if self.worker.is_alive():
                self.worker.join(timeout=2.0)
            if self.worker.is_alive():
                log("controller", "kinematics RPC thread still in zenoh after the session closed")

    def _current_gain(self):
        last = self.ctl.last
        return last.gain if last is not None else None

    def _count(self, exc: BaseException) -> None:
        self.count_error(exc)
        if isinstance(exc, DecodeError):
            self.ctl.counters["decode_errors"] += 1

    # --- main loop ----------------------------------------------------------------------------

    def _next_state(self):
        """The newest valid state (by robot time) that has arrived, or None. Every payload is
        decoded (a flood of junk cannot hide a real state); the others are counted as dropped, so
        an old state arriving after a new one (a replay, a second publisher) cannot displace it."""
        newest = None
        while True:
            sample = self.state_sub.try_recv()
            if sample is None:
                return newest
            try:
                state = decode_state(sample.payload.to_bytes())
            except DecodeError as exc:
                self._count(exc)
                continue
            if newest is not None:
                self.dropped_states += 1
                if state.t_s < newest.t_s:
                    continue
            newest = state

    def run(self) -> None:
        ctl = self.ctl
        self.worker.start()
        freeze_heap()
        self.ready()
        last_state = time.monotonic()
        while not self.stop.is_set():
            state = self._next_state()
            if state is None:
                self._drain_teleop()  # with no state coming, teleop (an emergency stop) still counts
                self._after_tick()
                idle = time.monotonic() - last_state
                if idle > 0.5 and ctl.mode != Mode.DAMP:
                    ctl.damp("no state for 0.5 s: robot side lost")
                # Blocked until a message comes; at the latest every IDLE_CHECK_S (the loss check).
                self.waker.wait(time.perf_counter() + IDLE_CHECK_S)
                continue
            t0 = time.perf_counter()
            last_state = time.monotonic()
            self._drain_teleop()
            if not ctl.accept(state):
                self._after_tick()  # a flood of stale states must not starve the RPC (an estop, a mode)
                continue
            cmd = ctl.step(state)
            self.command_seq += 1
            self.cmd_pub.put(encode_command(self.command_seq, state.seq, state.t_s, cmd.q_des, cmd.dq_des, cmd.kp,
                                            cmd.kd, cmd.tau_ff, cmd.enable))
            compute = 1e6 * (time.perf_counter() - t0)
            self.compute_us.append(compute)
            telemetry = ctl.record_compute(compute)
            if telemetry is not None:
                self.telemetry_pub.put(telemetry)
            self._after_tick()

    def _drain_teleop(self) -> None:
        while (sample := self.estop_sub.try_recv()) is not None:
            payload = sample.payload.to_bytes()
            try:
                body = decode_json(payload, "emergency stop")
                check_members(ESTOP_MESSAGE, body, "emergency stop")
                source = body.get("source", "")
            except InvalidInputError as exc:  # counted, and obeyed all the same: stopping is always safe
                self._count(exc)
                source = "a malformed message"
            self.ctl.emergency_stop(f"the estop key ({source or 'no source given'})")
        gate = self.teleop_gate
        while True:
            sample = self.teleop_sub.try_recv()
            if sample is None:
                break
            try:
                msg = decode_teleop(sample.payload.to_bytes())
            except DecodeError as exc:
                self._count(exc)
                continue
            if gate.admit(msg, time.time()):
                self.ctl.on_teleop(msg)
        if gate.stale_report_due():
            self.ctl.report_stale_teleop(gate.stale, gate.replayed, gate.last_offset_s, gate.bound_s)

    def _after_tick(self) -> None:
        ctl = self.ctl
        while ctl.events:
            ev = ctl.events.pop(0)
            log(self.name, ev["message"])
            self.event(ev.pop("kind"), ev.pop("message"), **ev)
        while True:
            query = self.mode_rpc.try_recv()
            if query is None:
                break
            try:
                payload = query.payload
                reply_json(query, self.handle_mode(decode_json(payload.to_bytes() if payload is not None else b"{}",
                                                               "mode request")))
            except Exception as exc:  # noqa: BLE001 - a bad query gets an error reply, the loop goes on
                self._count(exc)
                reply_error(query, exc)

    # --- RPC ----------------------------------------------------------------------------------

    def handle_mode(self, request: dict) -> dict:
        """One ``rpc/mode`` request (whleaper.wire.schema.MODE_RPC: its fields, types and reply)."""
        ctl = self.ctl
        check_request(MODE_RPC, "", request, "mode request")  # before anything is applied
        out = {"ok": True}
        if "lock" in request:
            ctl.lock(request["lock"])
        if request.get("estop"):
            ctl.emergency_stop("mode RPC")
        if request.get("clear_estop"):
            ctl.clear_emergency_stop("mode RPC")
        if "mode" in request:
            ok, reason = ctl.request_mode(parse_mode(request["mode"]), "mode RPC")
            out.update(ok=ok, reason=reason)
        if "slope_deg" in request:
            ctl.set_slope(request["slope_deg"])
        if "manoeuvre" in request:
            spec = request["manoeuvre"]
            if spec == "stop":
                ctl.stop_manoeuvre()
            else:
                if not isinstance(spec.get("name"), str):
                    raise InvalidInputError('manoeuvre: expected {"name": …, parameters…} or "stop"')
                params = {k: v for k, v in spec.items() if k != "name"}
                started = ctl.start_manoeuvre(make_manoeuvre(spec["name"], **params))
                out["manoeuvre_duration_s"] = started.duration_s
        out.update(mode=ctl.mode.name, estop=ctl.estop, manoeuvre=ctl.manoeuvre.name, locked=list(ctl.locked),
                   slope_deg=math.degrees(ctl.core.slope_rad), fallen=ctl.fallen,
                   counters={**ctl.counters, "wheel_slip_ticks": ctl.core.estimator.slip_ticks},
                   errors=dict(self.errors), dropped_states=self.dropped_states, teleop_holder=ctl.teleop.holder,
                   teleop_timed_out=ctl.teleop.timed_out, teleop_dropped=self.teleop_gate.counters(),
                   t_s=ctl.t_s, rpc_served=self.rpc_served,
                   zenoh=self.links())
        if request.get("stats"):
            lat = self.compute_us.values() if len(self.compute_us) else np.zeros(1)
            out["compute_us"] = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                 "max": float(lat.max()), "ticks": len(self.compute_us)}
            if request.get("clear"):
                self.compute_us.clear()
        return out

    def _serve_kinematics(self) -> None:
        """Serves kinematics queries. Waits blocked (no CPU, no GIL) until a query comes, then
        polls for ``RPC_SPIN_S`` after each reply: a client's next query is answered without a
        blocked thread's wake-up (~0.4 ms here), at the price of sharing the GIL while queries
        keep coming."""
        spin_until = 0.0
        while not self.stop.is_set():
            try:
                query = self.kinematics_rpc.try_recv() if time.perf_counter() < spin_until else \
                    self.kinematics_rpc.recv()
            except Exception:  # noqa: BLE001 - the channel closes with the session
                return
            if query is None:
                os.sched_yield()
                continue
            name = str(query.key_expr).rsplit("/", 1)[-1]
            try:
                payload = query.payload
                request = decode_json(payload.to_bytes() if payload is not None else b"{}", name)
                reply_json(query, self.kinematics.handle(name, request))
            except Exception as exc:  # noqa: BLE001 - never stop serving
                self.count_error(exc)
                reply_error(query, exc)
            del query  # the query completes (its final reply goes out) when released
            self.rpc_served += 1
            spin_until = time.perf_counter() + RPC_SPIN_S


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper controller", description="Whleaper controller service")
    add_common_arguments(parser)
    parser.add_argument("--walk-policy", type=Path, action="append",
                        help="a walking policy (.npz, repeatable: one per joint-lock configuration); "
                             "default: every walk_*.npz of --policy-dir")
    parser.add_argument("--policy-dir", type=Path, default=POLICIES_DIR,
                        help="where the walking policies are found (default: the package's whleaper/policies/)")
    parser.add_argument("--walk-wheels", choices=WALK_WHEELS, default=WALK_WHEELS_DEFAULT,
                        help="the braked wheels around the walking policy: walking forward they hold its heading "
                             f"and roll forward, at most {WalkSettings().wheels.speed_m_s:g} m/s, where it walks "
                             "slower than asked, stopped after walking they roll back against its drift ('assist', "
                             "the default); 'steer' does not roll them forward; 'braked' leaves them braked, as in "
                             "training")
    parser.add_argument("--paper-lqr", action="store_true",
                        help="the paper's controller: no push recovery and no turn posture, the protocol's constant "
                             "speed and yaw-rate ranges instead of the drive envelope (to compare, docs/control.md)")
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="the robot side's loop rate (the hardware "
                        "configuration's rate_hz; default 1000): the LQR gains are discretised at its period")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.rate_hz) and 50.0 <= args.rate_hz <= 4000.0):
        parser.error(f"--rate-hz {args.rate_hz:g}: expected 50 to 4000 Hz")
    service = ControllerService(args)
    try:
        service.run()
    finally:
        log("controller", f"stopping; {service.ctl.counters['states']} states handled")
        service.stop.set()
        service.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
