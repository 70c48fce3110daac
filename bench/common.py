"""Shared by the stack benchmarks: percentiles as the JSON figures, a balancing stack."""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def percentiles(values) -> dict:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": round(float(np.percentile(v, 50)), 1), "p99": round(float(np.percentile(v, 99)), 1),
            "max": round(float(v.max()), 1)}


def control_cpus(arg: str | None):
    """The ``--control-cpus`` of a real-time bench: ``None`` (the default) is the first CPU this
    process may use, where it may use two or more; ``"none"`` leaves them unpinned; else a list
    as ``whleaper up --control-cpus`` takes it."""
    import os

    from whleaper.net.processes import parse_cpus
    if arg is None:
        allowed = sorted(os.sched_getaffinity(0))
        return frozenset(allowed[:1]) if len(allowed) > 1 else None
    return None if arg == "none" else parse_cpus(arg)


def progress(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


@contextmanager
def balancing_stack(timing: str, settle_s: float, with_stack: bool = False, control_cpus=None, **stack_kwargs):
    """A stack (simulator and controller processes) with the robot balancing for ``settle_s`` of
    robot time, and the simulator's latency statistics cleared: yields a telemetry client (and
    first the :class:`~whleaper.net.processes.Stack`, ``with_stack``). ``control_cpus``: see
    :class:`~whleaper.net.processes.Stack`, as the other ``stack_kwargs``."""
    from whleaper.net.client import StackClient
    from whleaper.net.processes import Stack
    with Stack(timing=timing, control_cpus=control_cpus, **stack_kwargs) as stack:
        with StackClient(stack.robot_id, [stack.connect], telemetry=True) as client:
            client.start_balancing()
            client.wait_robot_time(settle_s)
            client.sim("stats", clear=True)
            yield (stack, client) if with_stack else client
