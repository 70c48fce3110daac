"""Evaluates a walking policy file in the training environment (in-process, no services): for
each command and seed, how long it stays up, how far it goes and whether it steps.

    python -m training.evaluate_walk                                  # whleaper/policies/walk_10dof.npz
    python -m training.evaluate_walk --policy FILE --command 0.3,0,0 --command 0,0.1,0 --seeds 5

Prints one JSON line per run and a summary line: ``survived_s`` (of ``--seconds``), ``forward_m``
and ``lateral_m`` (base displacement in the start heading), ``turned_deg`` (heading change, to the
left positive, whole turns counted), ``touchdowns`` (a wheel back on the
ground after at least 0.1 s in the air, both feet together), ``max_lift_m`` (highest wheel
bottom above the ground). The policy's metadata gives its reference gait and joint locks. This is
the quick check between training stages; the acceptance runs go through the processes
(``scenarios/walk_*.toml``).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from whleaper.resources import POLICIES_DIR

ROOT = Path(__file__).resolve().parents[1]


def evaluate(policy, command, seed: int, seconds: float = 20.0, randomize: bool = False) -> dict:
    import pybullet

    from training.walk_env import WalkEnv
    from whleaper.walking.policy import POLICY_DT_S, gait_period, lateral_stride_gain
    env = WalkEnv(seed=seed, locked=tuple(policy.meta.get("locked", ())), randomize=randomize, command=command,
                  episode_s=seconds + 1.0, reference_lift_m=float(policy.meta.get("swing_lift_m", 0.0)),
                  reference_stride=bool(policy.meta.get("stride", False)),
                  lateral_stride_gain=lateral_stride_gain(policy.meta), gait_period_s=gait_period(policy.meta),
                  leg_gains={k: policy.meta[k] for k in ("leg_kp", "leg_kd") if k in policy.meta},
                  wheel_heading_hold=bool(policy.meta.get("wheel_heading_hold", False)),
                  wheel_speed_hold=bool(policy.meta.get("wheel_speed_hold", False)))
    try:
        obs, _ = env.reset(seed=seed)
        w = env.world

        def base():
            pos, orn = pybullet.getBasePositionAndOrientation(w.body, physicsClientId=w.client)
            return np.array(pos), pybullet.getEulerFromQuaternion(orn)[2]

        p0, yaw0 = base()
        air = np.zeros(2)
        touchdowns, max_lift, steps = 0, 0.0, int(round(seconds / POLICY_DT_S))
        survived, turned, yaw_prev = seconds, 0.0, yaw0
        for k in range(steps):
            obs, _, fallen, _, _ = env.step(policy(obs.astype(float)))
            yaw = base()[1]
            turned += math.remainder(yaw - yaw_prev, 2.0 * math.pi)  # unwrapped: a whole turn counts 360°
            yaw_prev = yaw
            for link in w.wheel_links:
                z = pybullet.getLinkState(w.body, link, physicsClientId=w.client)[0][2] - env.robot.wheel_radius_m
                max_lift = max(max_lift, z)
            foot = env.in_contact
            touchdowns += int(np.sum(foot & (air >= 0.1)))
            air = np.where(foot, 0.0, air + POLICY_DT_S)
            if fallen:
                survived = (k + 1) * POLICY_DT_S
                break
        p1, _ = base()
        d = p1 - p0
        c, s = math.cos(yaw0), math.sin(yaw0)
        return {"command": list(map(float, command)), "seed": seed, "survived_s": round(survived, 2),
                "forward_m": round(float(c * d[0] + s * d[1]), 3), "lateral_m": round(float(-s * d[0] + c * d[1]), 3),
                "turned_deg": round(math.degrees(turned), 1), "touchdowns": touchdowns, "max_lift_m": round(max_lift, 3)}
    finally:
        env.close()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", type=Path, default=POLICIES_DIR / "walk_10dof.npz")
    p.add_argument("--command", action="append", default=[], metavar="VX,VY,WZ",
                   help="forward m/s, lateral m/s, yaw rate rad/s (repeatable; default 0.3,0,0 and 0,0.1,0)")
    p.add_argument("--seeds", type=int, default=3, help="runs per command (with --randomize; without, one: "
                   "the unrandomised environment does not depend on the seed)")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--randomize", action="store_true", help="friction, mass and pushes as in training")
    args = p.parse_args(argv)
    from whleaper.walking.policy import MlpPolicy
    policy = MlpPolicy.load(args.policy)
    commands = [tuple(float(v) for v in c.split(",")) for c in args.command] or [(0.3, 0.0, 0.0), (0.0, 0.1, 0.0)]
    results = []
    for command in commands:
        for seed in range(args.seeds if args.randomize else 1):
            r = evaluate(policy, command, seed, args.seconds, args.randomize)
            results.append(r)
            print(json.dumps(r), flush=True)
    full = sum(r["survived_s"] >= args.seconds for r in results)
    print(json.dumps({"policy": str(args.policy), "steps": policy.meta.get("steps"),
                      "swing_lift_m": policy.meta.get("swing_lift_m", 0.0), "runs": len(results), "survived": full,
                      "mean_survived_s": round(float(np.mean([r["survived_s"] for r in results])), 2)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
