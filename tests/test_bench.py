"""bench/tick.py runs and prints its figures as one JSON line (the timings themselves are not
asserted: the machine is shared)."""

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parent.parent / "bench" / "tick.py"


def test_tick_bench_prints_p50_p99_max_as_one_json_line():
    run = subprocess.run([sys.executable, str(BENCH), "--ticks", "400", "--warmup", "20"],
                         capture_output=True, text=True, timeout=300, check=True)
    lines = [line for line in run.stdout.splitlines() if line.strip()]
    assert len(lines) == 1
    figures = json.loads(lines[0])
    tick = figures["tick_us"]
    assert 0.0 < tick["p50"] <= tick["p99"] <= tick["max"]
    assert set(figures["stages_p50_us"]) == {"estimate+pendulum", "gain_lookup", "pose_targets", "ik_step", "feedforward"}
    assert figures["held_pose_tick_us"]["p50"] > 0.0
