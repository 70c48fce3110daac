"""Every scenario, once, through the processes: ``whleaper up --scenario NAME --timing lockstep``
(router, simulator, controller and the scripted teleop, deterministic physics), each judged by its
own checks on the simulator's ground truth.

Prints one JSON line: per scenario, whether it passed (its checks, or for a script without
checks such as the demo course, a clean exit), its figures (one per check), where the robot ended
(x, y, heading) and the wall time it took; and the count passed. ``--tree DIR`` runs the scenarios of another checkout of the
project with its own code (to compare a change with the code before it, in one run of this
machine); ``--only`` names some. The walking scenarios are left out unless ``--walking`` (they
take minutes each).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
import uuid
from pathlib import Path

from common import progress

from whleaper.net.processes import free_port

WALKING = ("walk_forward", "walk_sideways", "walk_sideways_right", "walk_switch")


def _scenario_names(tree: Path) -> list[str]:
    return sorted(p.stem for p in (tree / "scenarios").glob("*.toml"))


def run(tree: Path, name: str, timeout_s: float = 600.0) -> dict:
    """One scenario through ``tree``'s own ``whleaper up``."""
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "whleaper.cli", "up", "--scenario", name, "--timing", "lockstep",
                          "--port", str(free_port()), "--robot-id", f"scn-{uuid.uuid4().hex[:6]}"],
                         cwd=tree, env={**os.environ, "PYTHONPATH": str(tree)}, capture_output=True, text=True,
                         timeout=timeout_s)
    lines = [line[line.index('{"scenario"'):] for line in out.stdout.splitlines() if '{"scenario"' in line]
    figures = json.loads(lines[-1])["figures"] if lines else None  # None: a script without checks
    end = re.search(r"\[up\] robot at x ([-+\d.]+) m, y ([-+\d.]+) m, heading ([-+\d.]+)°", out.stdout)
    passed = out.returncode == 0 and (figures is not None or end is not None)
    return {"passed": passed, "figures": figures,
            "end": {"x_m": float(end[1]), "y_m": float(end[2]), "heading_deg": float(end[3])} if end else None,
            "wall_s": round(time.monotonic() - t0, 1), **({} if passed else {"output": out.stdout[-2000:] + out.stderr[-2000:]})}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", type=Path, default=Path(__file__).resolve().parents[1],
                        help="the checkout whose code and scenarios run (default: this one)")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="these scenarios only")
    parser.add_argument("--walking", action="store_true", help="the walking scenarios too")
    args = parser.parse_args()
    tree = args.tree.resolve()
    names = args.only or [n for n in _scenario_names(tree) if args.walking or n not in WALKING]
    results = {}
    for k, name in enumerate(names):
        progress(f"[{k + 1}/{len(names)}] {name} ...")
        results[name] = run(tree, name)
        progress(f"    {'PASS' if results[name]['passed'] else 'FAIL'} in {results[name]['wall_s']} s")
    print(json.dumps({"tree": tree.name, "passed": sum(r["passed"] for r in results.values()), "scenarios": len(results),
                      "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
