"""Times the per-tick balance core (estimate + pendulum + gain lookup + LQR + leg IK + feed-forward).

Runs BalanceCore.tick over a synthetic 10 s trajectory at 1 kHz (a squat between 0.40 m and
0.56 m, the body rocking +-3 deg, the pose command changing every tick so the IK works each tick)
and prints one JSON line: {"tick_us": {"p50": ..., "p99": ..., "max": ...}, "stages_p50_us": ...}.
``held_pose_tick_us`` is the same tick while the pose command is held (the converged IK is skipped).
``recovery_engaged_tick_us`` is the compiled tick with the push recovery engaged every tick (its
second gain lookup and torque), ``paper_lqr_tick_us`` the compiled tick without the recovery layer.
``turn_posture_step_us`` is the controller's turn posture (whleaper/control/turn.py) ahead of the
tick, while it forms (the legs' forward kinematics and a new pose every tick), and
``turn_posture_idle_us`` while no hard turn is asked.
The tick is the compiled one (``whleaper.control.native``) where it builds, as in the controller; the same
ticks are then timed on the Python tick (``python_tick_us``), whose stages a last pass times each on
its own over the same inputs (where the time goes).

The machine is shared and its speed drifts between runs (here by up to 1.7x), so a fixed reference
workload (Python arithmetic, small numpy operations and one Pinocchio call, like the tick's own
mix) is timed just before and just after the ticks, and the line also gives
``tick_p50 / reference_p50``: that ratio is what to compare across runs and machines.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np
import pinocchio as pin

from whleaper.control.core import BalanceCore
from whleaper.control.envelope import DriveEnvelope
from whleaper.control.ik import PoseCommand
from whleaper.control.recovery import RecoverySettings
from whleaper.control.synthetic import synthetic_inputs
from whleaper.control.turn import TurnPosture
from whleaper.model.robot import load_whleaper

_A = np.arange(4.0)


def reference_work(model, data, q) -> float:
    """A fixed workload with the tick's kind of operations (timing reference, not robot code)."""
    acc = 0.0
    for k in range(40):
        v = _A * (k + 1.0) + _A
        acc += float(v @ _A) + math.sqrt(k + 1.0)
    pin.crba(model, data, q)
    return acc


def stage_times(robot, core, inputs) -> dict[str, float]:
    """Median time of each stage of the tick, each timed on its own over the same inputs."""
    from whleaper.control.ik import leg_targets_for_pose
    from whleaper.control.wip import yaw_input_gain
    clock = time.perf_counter_ns
    core.reset()
    stages = {k: [] for k in ("estimate+pendulum", "gain_lookup", "pose_targets", "ik_step", "feedforward")}
    for t, quat, gyro, qj, dqj, pose in inputs:
        t0 = clock()
        est = core.estimator.update(t, quat, gyro, qj, dqj)
        t1 = clock()
        ep = est.pendulum
        core.schedule.lookup(ep.l_p, ep.I_p, yaw_input_gain(ep))
        t2 = clock()
        targets = leg_targets_for_pose(robot, pose)
        t3 = clock()
        core.ik.step(targets)
        t4 = clock()
        core.feedforward.torques(qj, ep)
        t5 = clock()
        for key, a, b in zip(stages, (t0, t1, t2, t3, t4), (t1, t2, t3, t4, t5)):
            stages[key].append((b - a) * 1e-3)
    return {k: round(float(np.median(v)), 1) for k, v in stages.items()}


def time_core(core, inputs, warmup: int) -> tuple[np.ndarray, np.ndarray]:
    """Tick times [µs] with the pose command changing every tick, then with it held (the same
    command object every tick, so once converged the IK step is skipped)."""
    samples = np.zeros(len(inputs) - warmup)
    for k, (t, quat, gyro, qj, dqj, pose) in enumerate(inputs):
        t0 = time.perf_counter_ns()
        core.tick(t, quat, gyro, qj, dqj, pose, speed_m_s=0.3, yaw_rate_rad_s=0.1)
        t1 = time.perf_counter_ns()
        if k >= warmup:
            samples[k - warmup] = (t1 - t0) * 1e-3
        if k % 2000 == 0:
            print(f"tick {k}/{len(inputs)}", file=sys.stderr)
    held = PoseCommand(base_height_m=0.48)
    steady = np.zeros(min(len(samples), 3000))
    core.reset()  # the held-pose pass replays the first inputs: restart the estimator's clock
    for k, (t, quat, gyro, qj, dqj, _) in enumerate(inputs[: steady.size]):
        t0 = time.perf_counter_ns()
        core.tick(t, quat, gyro, qj, dqj, held, speed_m_s=0.3, yaw_rate_rad_s=0.1)
        steady[k] = (time.perf_counter_ns() - t0) * 1e-3
    return samples, steady[100:]


def time_turn_posture(robot, inputs, legs) -> tuple[np.ndarray, np.ndarray]:
    """The turn posture's step [µs]: asked 2 m/s with 2 rad/s (forming on the inputs' legs, which
    never spread), then 2 m/s straight with the legs together (idle)."""
    posture = TurnPosture(robot, DriveEnvelope.for_robot(robot).sideways_max_m_s2())
    pose = PoseCommand()
    out = []
    for yaw in (2.0, 0.0):
        posture.reset()
        samples = np.zeros(len(inputs))
        for k, (_, _, _, qj, _, _) in enumerate(inputs):
            q_legs = qj[legs]
            t0 = time.perf_counter_ns()
            posture.step(1e-3, 2.0, yaw, pose, 2.0, q_legs)
            samples[k] = (time.perf_counter_ns() - t0) * 1e-3
        out.append(samples)
    return out[0], out[1]


def _figures(samples: np.ndarray, steady: np.ndarray) -> tuple[dict, dict]:
    return ({"p50": round(float(np.percentile(samples, 50)), 1), "p99": round(float(np.percentile(samples, 99)), 1),
             "max": round(float(samples.max()), 1)},
            {"p50": round(float(np.median(steady)), 1), "p99": round(float(np.percentile(steady, 99)), 1)})


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=10_000)
    parser.add_argument("--warmup", type=int, default=500)
    args = parser.parse_args(argv)
    robot = load_whleaper()
    core = BalanceCore(robot)  # the compiled tick where it builds (what the controller runs)
    python_core = BalanceCore(robot, schedule=core.schedule, native=False)
    always = RecoverySettings(speed_error_m_s=0.0, tilt_error_rad=0.0, tilt_rate_rad_s=0.0)  # engaged every tick
    engaged_core = BalanceCore(robot, schedule=core.schedule, recovery=always)
    paper_core = BalanceCore(robot, schedule=core.schedule, recovery=False)
    inputs = list(synthetic_inputs(robot, args.ticks + args.warmup, 1e-3))
    ref_data, ref_q = robot.model.createData(), robot.configuration(inputs[0][3])

    def time_reference(n: int = 1000) -> list[float]:
        out = []
        for _ in range(n):
            t0 = time.perf_counter_ns()
            reference_work(robot.model, ref_data, ref_q)
            out.append((time.perf_counter_ns() - t0) * 1e-3)
        return out

    reference = time_reference()
    tick, held = _figures(*time_core(core, inputs, args.warmup))
    python_tick, python_held = _figures(*time_core(python_core, inputs, args.warmup))
    engaged, _ = _figures(*time_core(engaged_core, inputs, args.warmup))
    paper, _ = _figures(*time_core(paper_core, inputs, args.warmup))
    turn, turn_idle = _figures(*time_turn_posture(robot, inputs[:3000], core._leg_idx))
    reference += time_reference()
    print(json.dumps({"native": core._native is not None, "tick_us": tick, "ticks": args.ticks, "target_p99_us": 150,
                      "held_pose_tick_us": held, "recovery_engaged_tick_us": engaged,
                      "paper_lqr_tick_us": paper, "turn_posture_step_us": turn, "turn_posture_idle_us": turn_idle,
                      "python_tick_us": python_tick, "python_held_pose_tick_us": python_held,
                      "python_over_tick_p50": round(python_tick["p50"] / tick["p50"], 2),
                      "reference_p50_us": round(float(np.median(reference)), 1),
                      "tick_over_reference_p50": round(float(tick["p50"] / np.median(reference)), 2),
                      "python_stages_p50_us": stage_times(robot, python_core, inputs[:3000])}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
