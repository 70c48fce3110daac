"""Walking through the processes, over seeds: the figures docs/walking.md quotes.

    python bench/walk_runs.py --scenario walk_sideways --seeds 0,4,6,80-94
    python bench/walk_runs.py --scenario walk_sideways_right --seeds 2,4,6 --policy-dir DIR
    python bench/walk_runs.py --scenario walk_switch --seeds 0-39 --walk-wheels steer

One stack (router, simulator, controller: lockstep, IMU noise as the stack tests' — gyro
0.005 rad/s, accelerometer 0.05 m/s²) plays ``scenarios/NAME.toml`` once per seed through the
scripted teleop client. ``--policy-dir`` gives the controller other policy files (a candidate
sideways policy as ``walk_10dof_sideways.npz`` beside the walking ones), to judge it as the
committed ones are judged. A line on stderr per run; one JSON line on stdout at the end:

- ``runs``, ``falls`` and ``fell_seeds``; ``scenario_passed``: the runs that passed every check
  of the scenario's own;
- ``lateral_m`` and ``forward_m`` {p50, min, max} over the runs that did not fall (to the left
  and forward positive, in the heading the command started from; a sideways scenario to the
  right reads negative; ``walk_forward`` prints no ``lateral_m``), ``abs_forward_m_max``,
  ``ground_speed_m_s`` (``walk_forward``: the mean speed over the ground from 5 s into the command to
  its end), ``lateral_speed_m_s`` (sideways: the mean speed to the left from 2 s into the command,
  past its 1 s ramp, to its end; to the right negative), ``distance_m`` (the wheels' travel over
  the scenario's last window: stopped is near 0),
  ``joint_limit_excess_rad_max``, ``heading_deg_max`` (the largest yaw either way);
- ``per_run``: each run's figures, keyed by seed.

The speed is not asserted here: this is the measurement, the tests hold the bounds.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from common import progress

from whleaper.resources import SCENARIOS_DIR
from whleaper.walking.walker import WALK_WHEELS

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = SCENARIOS_DIR
FIGURES = ("fell", "lateral_m", "forward_m", "ground_speed_m_s", "lateral_speed_m_s", "yaw_max_deg", "yaw_min_deg",
           "distance_m", "joint_limit_excess_rad")


def parse_seeds(text: str) -> list[int]:
    """``"0,4,6,80-94"`` → [0, 4, 6, 80, …, 94]; each seed a non-negative integer."""
    from whleaper.net.processes import parse_ranges
    return parse_ranges(text, "seeds")


def spread(values) -> dict:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"p50": None, "min": None, "max": None}
    return {"p50": round(float(np.median(v)), 3), "min": round(float(v.min()), 3), "max": round(float(v.max()), 3)}


def summary(scenario: str, per_run: dict[int, dict]) -> dict:
    """The summary line's figures from each run's (``fell`` a 0/1 figure as the scenario prints it;
    a figure the scenario does not print is None, and left out of the summary)."""
    fell = [seed for seed, r in per_run.items() if r["fell"]]
    up = [r for r in per_run.values() if not r["fell"]]

    def values(name, runs=up):
        return [r[name] for r in runs if r[name] is not None]

    headings = [max(abs(r["yaw_max_deg"]), abs(r["yaw_min_deg"])) for r in up
                if r["yaw_max_deg"] is not None and r["yaw_min_deg"] is not None]
    return {"scenario": scenario, "runs": len(per_run), "falls": len(fell), "fell_seeds": fell,
            "scenario_passed": sum(r["passed"] for r in per_run.values()),
            "lateral_m": spread(values("lateral_m")), "forward_m": spread(values("forward_m")),
            "abs_forward_m_max": round(max(map(abs, values("forward_m")), default=float("nan")), 3),
            "ground_speed_m_s": spread(values("ground_speed_m_s")),
            "lateral_speed_m_s": spread(values("lateral_speed_m_s")),
            "distance_m": spread(values("distance_m")),
            "joint_limit_excess_rad_max": round(max(values("joint_limit_excess_rad", per_run.values()), default=float("nan")), 5),
            "heading_deg_max": round(max(headings, default=float("nan")), 1),
            "per_run": per_run}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="walk_sideways",
                   choices=("walk_sideways", "walk_sideways_right", "walk_forward", "walk_switch"))
    p.add_argument("--seeds", default="0,4,6", help="e.g. 0,4,6,80-94 (default 0,4,6)")
    p.add_argument("--policy-dir", type=Path, help="the controller's policy files (default whleaper/policies/)")
    p.add_argument("--walk-wheels", choices=WALK_WHEELS,
                   help="the controller's --walk-wheels (default its own: assist)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds one run may take")
    args = p.parse_args(argv)
    script = SCENARIOS / f"{args.scenario}.toml"
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        p.error(str(e))
    if args.policy_dir is not None and not args.policy_dir.is_dir():
        p.error(f"--policy-dir {args.policy_dir}: not a directory")
    from whleaper.net.processes import TEST_IMU_NOISE, Stack
    controller_args = ["--policy-dir", str(args.policy_dir.resolve())] if args.policy_dir else []
    if args.walk_wheels:
        controller_args += ["--walk-wheels", args.walk_wheels]
    per_run: dict[int, dict] = {}
    with Stack(timing="lockstep", sim_args=list(TEST_IMU_NOISE),
               controller_args=controller_args) as stack:
        for k, seed in enumerate(seeds):
            code, figures, text = stack.play_scenario(script, "--seed", str(seed), timeout_s=args.timeout)
            if figures is None:
                raise SystemExit(f"seed {seed}: the scenario printed no figures:\n{text[-2000:]}")
            short = {name.split(" ")[0]: value for name, value in figures.items()}
            run = {"passed": code == 0, **{f: short.get(f) for f in FIGURES}}
            per_run[seed] = run
            moved = ", ".join(f"{f.removesuffix('_m')} {run[f]:+.2f} m" for f in ("lateral_m", "forward_m") if run[f] is not None)
            for f in ("ground_speed_m_s", "lateral_speed_m_s"):
                if run[f] is not None:
                    moved += f" ({run[f]:+.3f} m/s once up to speed)"
            progress(f"[{k + 1}/{len(seeds)}] seed {seed}: " + ("FELL, " if run["fell"] else "") + moved
                     + (f", stopped within {run['distance_m']:.2f} m" if run["distance_m"] is not None else "")
                     + ("" if run["passed"] else " (a scenario check missed)"))
    print(json.dumps(summary(args.scenario, per_run)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
