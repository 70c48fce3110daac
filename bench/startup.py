"""How long ``whleaper up`` takes until the stack is live: on a first run (no compiled balance tick
in the cache: the Python tick serves while the compiled one builds in the background) and on a
later run (the compiled tick cached).

Each run starts ``whleaper up --no-teleop`` (router, simulator, controller as processes) on a free
port and measures the wall time from the command's start to its ``[up] stack live`` line, then
stops it with Ctrl-C. The first run uses an empty cache folder (``WHLEAPER_NATIVE_CACHE``) and
reports whether the background build was running when the stack went live; that build is then
stopped (it would take the CPUs for minutes). Prints one JSON line: ``first_run_live_s`` (target
<= 20), ``cached_run_live_s``, each the median over ``--runs`` with its range.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

from common import progress

from whleaper.control import native
from whleaper.net.processes import free_port


def _live_s(cache: Path | None, timeout_s: float = 180.0) -> tuple[float, bool]:
    """Wall seconds until ``whleaper up --no-teleop`` says the stack is live, and whether a
    background build of the compiled tick was under way then."""
    env = dict(os.environ)
    if cache is not None:
        env["WHLEAPER_NATIVE_CACHE"] = str(cache)
    robot_id = f"startup-{uuid.uuid4().hex[:6]}"
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "whleaper.cli", "up", "--no-teleop", "--port", str(free_port()),
                             "--robot-id", robot_id], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)
    live, building = None, False
    try:
        for line in proc.stdout:
            if "[up] stack live" in line:
                live = time.monotonic() - t0
                building = native.building(cache)
                break
            if time.monotonic() - t0 > timeout_s:
                break
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=30.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
    if live is None:
        raise RuntimeError(f"the stack was not live within {timeout_s:g} s")
    return live, building


def _summary(values: list[float]) -> dict:
    return {"median": round(statistics.median(values), 2), "min": round(min(values), 2), "max": round(max(values), 2)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="runs of each kind")
    args = parser.parse_args()
    if native.load(background=False) is None:
        print(json.dumps({"error": "the compiled tick does not build here: nothing to compare"}))
        return 1
    first, cached, building = [], [], []
    for k in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="whleaper-cache-") as tmp:
            progress(f"first run {k + 1}/{args.runs} (empty cache) ...")
            try:
                live, built = _live_s(Path(tmp))
            finally:
                native.stop_background_build(Path(tmp))
            first.append(live)
            building.append(built)
        progress(f"cached run {k + 1}/{args.runs} ...")
        cached.append(_live_s(None)[0])
    print(json.dumps({"first_run_live_s": _summary(first), "cached_run_live_s": _summary(cached),
                      "first_run_built_in_background": all(building), "runs": args.runs,
                      "targets": {"first_run_live_s.median": "<= 20"}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
