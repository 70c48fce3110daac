"""The simulator process: the robot side of the stack in pybullet, the clock of the loop.

Each tick it publishes a state message, takes the controller's command (clamped to the joint
limits), runs the emulated motors and steps the physics by 1 ms.

- ``--timing realtime``: ticks paced by the wall clock; the command applied is the latest one that
  arrived (answering this tick's state if it came within the period).
- ``--timing lockstep``: after publishing a state the simulator waits for the command answering
  it, then steps: deterministic and as fast as the loop allows (what tests use). If no answer
  comes within ``--lockstep-wait`` seconds the tick goes on without it.
- Watchdog: no valid command for ``--watchdog-ticks`` ticks (20 = 20 ms), or a command with
  ``enable`` cleared, and the motors damp (kp = 0, kd > 0, tau = 0).

Simulator-control RPC (``whleaper/<id>/rpc/sim``, JSON ``{"op": …}``): ``reset``, ``release``,
``push``, ``terrain``, ``lock``, ``status``, ``stats`` (latency statistics since the last
``stats`` with ``"clear": true``). See docs/protocol.md.

Ground truth (``whleaper/<id>/sim/truth``, JSON, 100 Hz of robot time, only while something
subscribes): base pose and velocity, wheel centres and contact points, joint angles, contacts with
obstacles. Scenarios and experiments measure with it.

    python -m services.simulator [--timing lockstep] [--gui] [--robot-id ID] [--connect …]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import zenoh

from whleaper.control.ik import PoseCommand
from whleaper.errors import InvalidInputError
from whleaper.model.robot import load_whleaper
from whleaper.net.transport import (
    CommandIntake,
    LatencyStats,
    Service,
    Waker,
    add_common_arguments,
    freeze_heap,
    log,
    reply_error,
    reply_json,
)
from whleaper.sim.world import ImuNoise, SimWorld
from whleaper.wire.messages import STATE_DAMPING, STATE_IMU_VALID, STATE_SUPPORTED, decode_json, encode_state
from whleaper.wire.schema import POSE_FIELDS, SIM_RPC, check_op_request

TRUTH_EVERY = 10  # ticks between two ground-truth messages (100 Hz), sent while someone listens


class Simulator(Service):
    def __init__(self, args: argparse.Namespace):
        super().__init__("simulator", args)
        self.robot = load_whleaper()
        noise = ImuNoise(args.gyro_noise, args.accel_noise, tuple(args.gyro_bias), args.attitude_noise)
        self.world = SimWorld(self.robot, dt=args.dt, gui=args.gui, wheel_friction=args.wheel_friction,
                              ground_friction=args.ground_friction, imu_noise=noise, seed=args.seed)
        self.lockstep = args.timing == "lockstep"
        self.dt = args.dt
        self.seq = 0
        self.last_command_t: float | None = None  # robot time of the tick the last command arrived in
        self.stats = LatencyStats(args.dt)
        self._published_at = 0.0
        self.state_pub = self.session.declare_publisher(self.keys.state, express=True)
        self.truth_pub = self.session.declare_publisher(self.keys.truth)
        self._truth_wanted = False  # a subscriber of the ground truth exists (checked once a second)
        # The commands wake the loop blocked between them (no CPU while it waits); the RPC is a
        # channel polled once a tick.
        self.waker = Waker()
        self.cmd_inbox = self.waker.inbox(256)
        self.cmd_sub = self.session.declare_subscriber(self.keys.command, self.cmd_inbox)
        self.intake = CommandIntake(self.cmd_inbox, self.waker, self.world.limits, self.stats, args.watchdog_ticks,
                                    self.count_error)
        self.rpc = self.session.declare_queryable(self.keys.sim, zenoh.handlers.FifoChannel(64))

    @property
    def damping(self) -> bool:
        """Whether the motors damp: the controller disabled them, or the watchdog tripped."""
        return self.intake.damping

    def run(self) -> None:
        args, world = self.args, self.world
        world.set_terrain("flat")
        world.reset(hold=True)
        freeze_heap()
        self.ready()
        next_tick = time.perf_counter()
        last_report = time.monotonic()
        while not self.stop.is_set():
            self._serve_requests()
            sensors = world.read()
            flags = STATE_IMU_VALID | (STATE_DAMPING if self.damping else 0) | (STATE_SUPPORTED if world.hold_cid is not None else 0)
            self.seq += 1
            payload = encode_state(self.seq, world.t, sensors.quat_wxyz, sensors.gyro, sensors.accel, sensors.q,
                                   sensors.dq, world.applied_tau, None, world.faults(), flags)
            self._published_at = time.perf_counter()
            self.intake.new_state(self.seq, self._published_at)
            self.state_pub.put(payload)
            if self.lockstep:
                # Wait for the answer while a controller is answering; with nobody answering, keep
                # a real-time pace (and take an answer as soon as one comes).
                answering = self.intake.ticks_without_command < args.watchdog_ticks
                self.intake.wait(self._published_at + (args.lockstep_wait if answering else self.dt), for_answer=True)
            else:
                self.intake.wait(next_tick + self.dt - args.step_margin, for_answer=True)
            if self.intake.fresh:
                self.last_command_t = world.t
            if self.intake.end_tick():
                self.event("watchdog", f"no valid command for {args.watchdog_ticks} ticks: motors damping",
                           t_s=world.t, last_command_t_s=self.last_command_t)
            world.step(sensors, None if self.damping else self.intake.command)
            if self.seq % TRUTH_EVERY == 0:
                if self.seq % 100 == 0:
                    self._truth_wanted = self.truth_pub.matching_status.matching
                if self._truth_wanted:
                    self.truth_pub.put(json.dumps(world.truth()))
            next_tick += self.dt
            if not self.lockstep:
                self.intake.wait(next_tick)  # late answers still count for the latency
                if time.perf_counter() - next_tick > 0.1:
                    next_tick = time.perf_counter()  # fell far behind (debugger, suspend): do not race
            if time.monotonic() - last_report > args.report_every > 0:
                last_report = time.monotonic()
                s = self.stats.summary()
                log(self.name, f"t={world.t:.1f} s ticks={s['ticks']} on time {100 * s['on_time_ratio']:.1f}% "
                    f"latency p50 {s['latency_us']['p50']:.0f} µs damping={self.damping}")

    # --- simulator-control RPC (served between ticks, in the main thread) ---------------------

    def _serve_requests(self) -> None:
        while True:
            query = self.rpc.try_recv()
            if query is None:
                return
            try:
                payload = query.payload
                request = decode_json(payload.to_bytes() if payload is not None else b"{}", "sim request")
                reply_json(query, self.handle(request))
            except Exception as exc:  # noqa: BLE001 - an RPC never stops the simulator
                self.count_error(exc)
                reply_error(query, exc)

    def handle(self, request: dict) -> dict:
        world = self.world
        op = check_op_request(SIM_RPC, request)  # its fields and their types, before anything is applied
        if op == "reset":
            if "seed" in request:  # the sensor noise's random sequence restarts from this seed
                seed = request["seed"]
                if seed < 0:
                    raise InvalidInputError("seed: expected an integer >= 0")
                world.rng = np.random.default_rng(seed)
            pose = request.get("pose")
            command = None
            if pose is not None:
                command = PoseCommand(**{POSE_FIELDS[k]: float(v) for k, v in pose.items()})
            out = world.reset(q=request.get("q"), pose=command, pitch_rad=request.get("pitch_rad", 0.0),
                              yaw_rad=request.get("yaw_rad", 0.0), x_m=request.get("x_m", 0.0),
                              y_m=request.get("y_m", 0.0), hold=request.get("hold", True))
            self.event("sim_reset", "robot reset", **{k: v for k, v in out.items() if k not in ("q", "t_s")})
            return out
        if op == "release":
            world.release()
            return {"held": False}
        if op == "push":
            world.push(request.get("force_n", [0, 0, 0]), request.get("duration_s", 0.1))
            return {"pushing_until_s": world.t + float(request.get("duration_s", 0.1))}
        if op == "terrain":
            spec = {k: v for k, v in request.items() if k != "op"}
            return world.set_terrain(**spec)
        if op == "lock":
            return {"locked": world.lock(request["joints"])}
        if op == "status":
            return {"t_s": world.t, "seq": self.seq, "timing": self.args.timing,
                    "damping": self.damping,
                    **self.intake.counters(), "last_command_t_s": self.last_command_t,
                    "decode_errors": dict(self.errors), "terrain": world.terrain, "truth": world.truth(),
                    "applied_tau_nm": world.applied_tau.tolist(), "zenoh": self.links()}
        if op == "stats":
            out = self.stats.summary()
            if request.get("clear"):
                self.stats.clear()
            return out
        raise AssertionError(op)  # every op of SIM_RPC is handled above


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper sim", description="Whleaper simulator process (pybullet)")
    add_common_arguments(parser)
    parser.add_argument("--timing", choices=("realtime", "lockstep"), default="realtime")
    parser.add_argument("--gui", action="store_true", help="pybullet GUI instead of DIRECT")
    parser.add_argument("--dt", type=float, default=1e-3, help="physics and control period [s]")
    parser.add_argument("--watchdog-ticks", type=int, default=20, help="ticks without a valid command before damping")
    parser.add_argument("--lockstep-wait", type=float, default=0.1, help="lockstep: longest wait for an answer [s]")
    parser.add_argument("--step-margin", type=float, default=2e-4,
                        help="realtime: time kept at the end of a period for the physics step [s]")
    parser.add_argument("--wheel-friction", type=float, default=1.0)
    parser.add_argument("--ground-friction", type=float, default=1.0)
    parser.add_argument("--gyro-noise", type=float, default=0.0, help="gyro noise std [rad/s]")
    parser.add_argument("--gyro-bias", type=float, nargs=3, default=(0.0, 0.0, 0.0), help="gyro bias [rad/s]")
    parser.add_argument("--accel-noise", type=float, default=0.0, help="accelerometer noise std [m/s²]")
    parser.add_argument("--attitude-noise", type=float, default=0.0, help="orientation noise std [rad]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--report-every", type=float, default=0.0, help="progress line every N s (0: none)")
    args = parser.parse_args(argv)
    sim = Simulator(args)
    try:
        sim.run()
    finally:
        log("simulator", f"stopping after {sim.seq} ticks ({sim.world.t:.2f} s simulated)")
        sim.world.close()
        sim.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
