"""The hard cases past the paper's LQR, through the processes: each scenario of the table
(pushes, top speed, spin, turning at speed, a curb driven over and one hopped) over ``--seeds`` seeded runs with IMU noise
(gyro 0.005 rad/s, accelerometer 0.05 m/s² std), in lockstep (router, simulator, controller, the
scripted teleop: ``whleaper up --scenario NAME`` as a stack that stays up between runs).

Prints one JSON line: per scenario the runs, falls, runs that passed all their checks, and the
peak base tilt and the distance from the push (or the start) to where the robot ended, as
p50/p99/max over the runs; with ``--compare`` the same for the paper's controller
(``--paper-lqr``: no push recovery, the protocol's constant speed limits) in the same run. A
Markdown table of the figures goes to stderr (docs/control.md shows it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from common import percentiles, progress

from whleaper.net.processes import TEST_IMU_NOISE, Stack
from whleaper.resources import SCENARIOS_DIR

#: (scenario, the table's row)
ROWS = (
    ("push_forward", "push forward, Δv 2.0 m/s"),
    ("push_backward", "push backward, Δv 2.0 m/s"),
    ("push_sideways", "push sideways, Δv 1.0 m/s"),
    ("top_speed", "top speed 3.0 m/s, then stop"),
    ("spin", "yaw rate 4.0 rad/s on the spot"),
    ("fast_turn", "2 m/s with 2 rad/s asked"),
    ("curb", "curb 0.05 m at 1 m/s"),
    ("curb_hop", "curb 0.10 m at 1 m/s, hopped"),
)


def _figure(figures: dict, metric: str):
    values = [v for k, v in figures.items() if k.split(" ")[0] == metric]
    return values[0] if values else None


def run_rows(controller_args: list[str], seeds: int, names) -> dict:
    out = {}
    with Stack(timing="lockstep", sim_args=list(TEST_IMU_NOISE), controller_args=controller_args) as stack:
        for name, row in ROWS:
            if names and name not in names:
                continue
            falls = passed = 0
            tilt, dist, wall = [], [], []
            for seed in range(seeds):
                t0 = time.monotonic()
                code, fig, _ = stack.play_scenario(SCENARIOS_DIR / f"{name}.toml", "--seed", str(seed), timeout_s=300)
                wall.append(time.monotonic() - t0)
                fell = fig is None or _figure(fig, "fell") != 0
                falls += fell
                passed += code == 0
                if fig is not None:
                    tilt.append(_figure(fig, "peak_tilt_deg"))
                    if _figure(fig, "distance_m") is not None:  # the pushes: from the push to the end
                        dist.append(_figure(fig, "distance_m"))
            out[name] = {"row": row, "runs": seeds, "falls": falls, "passed": passed,
                         "peak_tilt_deg": percentiles(tilt), "distance_m": percentiles(dist),
                         "wall_s": round(sum(wall), 1)}
            progress(f"  {row:36s} falls {falls}/{seeds}, passed {passed}/{seeds}, peak tilt p50 "
                     f"{out[name]['peak_tilt_deg']['p50']}°, distance p50 {out[name]['distance_m']['p50']} m")
    return out


def table(result: dict, compare: dict | None) -> str:
    head = "| test | falls | passed | peak tilt p50 / max [°] | distance p50 [m] |"
    lines = [head + (" paper's LQR: falls |" if compare else ""), "| --- | ---: | ---: | ---: | ---: |" + (
        " ---: |" if compare else "")]
    for name, r in result.items():
        line = (f"| {r['row']} | {r['falls']}/{r['runs']} | {r['passed']}/{r['runs']} | "
                f"{r['peak_tilt_deg']['p50']} / {r['peak_tilt_deg']['max']} | {r['distance_m']['p50']} |")
        if compare:
            c = compare[name]
            line += f" {c['falls']}/{c['runs']} |"
        lines.append(line)
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--only", nargs="+", metavar="NAME", help="these scenarios only")
    parser.add_argument("--compare", action="store_true", help="the paper's controller too (--paper-lqr)")
    args = parser.parse_args()
    progress(f"controller as built, {args.seeds} seeds each")
    result = run_rows([], args.seeds, args.only)
    compare = None
    if args.compare:
        progress("the paper's controller (--paper-lqr)")
        compare = run_rows(["--paper-lqr"], args.seeds, args.only)
    progress(table(result, compare))
    print(json.dumps({"seeds": args.seeds, "imu_noise": " ".join(TEST_IMU_NOISE), "rows": result,
                      **({"paper_lqr": compare} if compare else {})}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
