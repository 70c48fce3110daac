"""Evaluates walking through the controller (``whleaper.modes.controller.Controller``: WALK mode, the
handover to a sideways policy, the loops and holds around the policies) on the simulator's world,
in one process without zenoh (:class:`whleaper.sim.inprocess.InProcessLoop`): the check between
training runs that the acceptance runs through the processes (``scenarios/walk_*.toml``) make
slower.

    python -m training.evaluate_controller --lateral 0.1 --seeds 4            # whleaper/policies/, seeds 0-3
    python -m training.evaluate_controller --lateral -0.1 --seeds 3 --first-seed 4   # seeds 4-6
    python -m training.evaluate_controller --policy whleaper/policies/walk_10dof.npz --policy RUN/walk_10dof_sideways.npz

Each run: balance on the LQR, WALK, ``--stand`` seconds stepping in place, then the command for
``--seconds``. IMU noise as the stack tests' (gyro 0.005 rad/s, accelerometer 0.05 m/s²), seeded;
seed k > 0 also sets the ground's friction to 0.7 + 0.1 k. One JSON line per run: ``lateral_m``
and ``forward_m`` (the wheel midpoint's displacement in the heading the command started from),
``turned_deg`` (to the left positive, whole turns counted), ``fell`` (tilt past 45°, or WALK
left) and ``fell_after_s`` (when, from the command's start), ``policy`` (who acted at the end:
``walk`` or ``sideways``), ``handovers_after_s`` (each change between the walking and the sideways
policy: [seconds from the command's start, the policy taking over]); then a summary line with
the medians and the falls."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from whleaper.resources import POLICIES_DIR
from whleaper.walking.walker import WALK_WHEELS, WALK_WHEELS_DEFAULT

ROOT = Path(__file__).resolve().parents[1]


def evaluate(robot, policies: dict, command, seed: int, seconds: float = 10.0, stand_s: float = 3.0,
             walk_wheels: str = WALK_WHEELS_DEFAULT) -> dict:
    """One run (see the module's docstring); ``walk_wheels``: the controller's ``--walk-wheels``."""
    from whleaper.modes.controller import ControllerSettings
    from whleaper.sim.inprocess import InProcessLoop
    from whleaper.sim.world import ImuNoise, SimWorld
    from whleaper.walking.walker import walk_settings
    from whleaper.wire.messages import Mode
    world = SimWorld(robot, imu_noise=ImuNoise(0.005, 0.05), seed=seed,
                     ground_friction=1.0 if seed == 0 else 0.7 + 0.1 * seed)
    try:
        loop = InProcessLoop(robot, policies, world, ControllerSettings(walk=walk_settings(walk_wheels)))
        loop.balance()
        ok, reason = loop.ctl.request_mode(Mode.WALK)
        if not ok:
            raise RuntimeError(f"WALK refused: {reason}")
        loop.run(stand_s, speed_m_s=0.0)
        truth = world.truth()
        start, heading0 = np.array(truth["wheel_centre_m"][:2]), truth["base_rpy_rad"][2]
        heading, turned, fell, t_command = heading0, 0.0, False, world.t
        speed, lateral, yaw_rate = (float(v) for v in command)
        for _ in range(int(round(seconds / 0.1))):
            loop.run(0.1, speed_m_s=speed, lateral_speed_m_s=lateral, yaw_rate_rad_s=yaw_rate)
            truth = world.truth()
            turned += math.remainder(truth["base_rpy_rad"][2] - heading, 2.0 * math.pi)
            heading = truth["base_rpy_rad"][2]
            roll, pitch = truth["base_rpy_rad"][:2]
            if max(abs(roll), abs(pitch)) > math.radians(45.0) or loop.ctl.mode != Mode.WALK:
                fell = True
                break
        d = np.array(truth["wheel_centre_m"][:2]) - start
        c, s = math.cos(heading0), math.sin(heading0)
        walker = loop.ctl.walker
        return {"command": [speed, lateral, yaw_rate], "seed": seed, "lateral_m": round(float(-s * d[0] + c * d[1]), 3),
                "forward_m": round(float(c * d[0] + s * d[1]), 3), "turned_deg": round(math.degrees(turned), 1),
                "fell": fell, "fell_after_s": round(world.t - t_command, 2) if fell else None,
                "policy": walker.active if walker is not None else None,
                "handovers_after_s": [[round(t - t_command, 2), who] for t, who in loop.handovers]}
    finally:
        world.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", type=Path, action="append", default=[],
                   help="a policy file (repeatable: a walking policy and its sideways one); default every "
                        "walk_*.npz of --policy-dir")
    p.add_argument("--policy-dir", type=Path, default=POLICIES_DIR)
    p.add_argument("--speed", type=float, default=0.0, help="forward speed [m/s]")
    p.add_argument("--lateral", type=float, default=0.1, help="lateral speed [m/s], to the left positive")
    p.add_argument("--yaw-rate", type=float, default=0.0, help="[rad/s]")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--stand", type=float, default=3.0, help="seconds stepping in place before the command")
    p.add_argument("--seeds", type=int, default=4, help="how many seeded runs (seeds --first-seed onwards)")
    p.add_argument("--walk-wheels", choices=WALK_WHEELS, default=WALK_WHEELS_DEFAULT,
                   help="the controller's --walk-wheels (assist, its default; steer; braked)")
    p.add_argument("--first-seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error(f"--seeds must be at least 1, got {args.seeds}")
    if args.first_seed < 0:
        p.error(f"--first-seed must be at least 0, got {args.first_seed}")
    from whleaper.model.robot import load_whleaper
    from whleaper.walking import load_walk_policies
    robot = load_whleaper()
    policies = load_walk_policies(args.policy or None, args.policy_dir)
    runs = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        r = evaluate(robot, policies, (args.speed, args.lateral, args.yaw_rate), seed, args.seconds, args.stand,
                     args.walk_wheels)
        runs.append(r)
        print(json.dumps(r), flush=True)
    print(json.dumps({"policies": sorted(policies), "runs": len(runs), "falls": sum(r["fell"] for r in runs),
                      **{f"median_{k}": float(np.median([r[k] for r in runs])) for k in ("lateral_m", "forward_m", "turned_deg")}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
