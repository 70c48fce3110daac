"""Walking: the training environment's speed and the policy's cost in the controller.

Prints one JSON line:
- ``env_steps_per_s``: policy steps (20 ms of robot time each) per second of one training
  environment in this process, at each physics step of ``--physics-dt`` (zero actions, resets
  included);
- ``inference_us``: one evaluation of the policy (numpy MLP) on an observation {p50, p99, max}
  (target p99 <= 100);
- ``walk_tick_us``: the controller's whole WALK tick (observation, policy, joint targets) on the
  ticks that evaluate the policy (every 20th) {p50, p99, max};
- ``mirrored_tick_us``: the same for the sideways policy (``--sideways-policy``, default
  ``whleaper/policies/walk_10dof_sideways.npz``) walking to the right on the robot's mirror image (the
  observation mirrored, the policy, the action mirrored back), when its file asks for it.

The policy is ``--policy`` (default ``whleaper/policies/walk_10dof.npz``; a random network of the same
shape when there is none, which costs the same).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from common import percentiles, progress

from whleaper.resources import POLICIES_DIR

ROOT = Path(__file__).resolve().parents[1]


def env_speed(physics_dt: float, steps: int) -> float:
    from training.walk_env import WalkEnv
    env = WalkEnv(seed=0, physics_dt=physics_dt)
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=Path, default=POLICIES_DIR / "walk_10dof.npz")
    parser.add_argument("--sideways-policy", type=Path, default=POLICIES_DIR / "walk_10dof_sideways.npz")
    parser.add_argument("--physics-dt", type=float, nargs="+", default=[0.001, 0.002, 0.005])
    parser.add_argument("--env-steps", type=int, default=2000)
    parser.add_argument("--evaluations", type=int, default=20000)
    args = parser.parse_args()
    from whleaper.model.robot import load_whleaper
    from whleaper.walking.policy import ACTION_SIZE, OBS_SIZE, MlpPolicy, stand_pose
    from whleaper.walking.walker import Walker
    if args.policy.is_file():
        policy = MlpPolicy.load(args.policy)
        source = str(args.policy.relative_to(ROOT) if args.policy.is_relative_to(ROOT) else args.policy)
    else:
        rng = np.random.default_rng(0)
        policy = MlpPolicy([(rng.standard_normal((128, OBS_SIZE)), np.zeros(128)), (rng.standard_normal((128, 128)), np.zeros(128)),
                            (rng.standard_normal((ACTION_SIZE, 128)), np.zeros(ACTION_SIZE))], np.zeros(OBS_SIZE), np.ones(OBS_SIZE))
        source = "random 128x128 network (no policy file)"
    progress(f"policy inference ({source}) ...")
    rng = np.random.default_rng(1)
    obs = rng.standard_normal((args.evaluations, OBS_SIZE))
    inference = []
    for o in obs:
        t0 = time.perf_counter()
        policy(o)
        inference.append(1e6 * (time.perf_counter() - t0))
    robot = load_whleaper()
    q = stand_pose(robot)

    def walk_ticks(walker, command, check=None) -> list[float]:
        walker.start_policy(0.0, q)
        ticks = []
        for k in range(args.evaluations):
            t = k * 0.02
            dq = 0.1 * rng.standard_normal(10)
            t0 = time.perf_counter()
            walker.tick(t, (1.0, 0.0, 0.0, 0.0), (0.0, 0.1, 0.0), q, dq, command)
            ticks.append(1e6 * (time.perf_counter() - t0))
            if check is not None and k == 40 and not check(walker):
                raise SystemExit(f"{args.sideways_policy}: not walking on the mirror image")
        return ticks

    ticks = walk_ticks(Walker(robot, policy), (0.3, 0.0, 0.0))
    mirrored = None
    sideways = MlpPolicy.load(args.sideways_policy) if args.sideways_policy.is_file() else None
    if sideways is not None and sideways.meta.get("mirrored_side") == "right" \
            and sideways.meta.get("swing_lift_m") == policy.meta.get("swing_lift_m"):
        progress("WALK tick of the sideways policy on the mirror image ...")
        mirrored = percentiles(walk_ticks(Walker(robot, policy, sideways=sideways), (0.0, -0.1, 0.0),
                                          lambda w: w.active == "sideways" and w.mirrored))
    speeds = {}
    for dt in args.physics_dt:
        progress(f"training environment at {1e3 * dt:g} ms physics ...")
        speeds[f"{1e3 * dt:g}ms"] = round(env_speed(dt, args.env_steps), 1)
    print(json.dumps({"policy": source, "env_steps_per_s": speeds, "inference_us": percentiles(inference),
                      "walk_tick_us": percentiles(ticks), "mirrored_tick_us": mirrored, "targets": {"inference_us.p99": "<= 100"}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
