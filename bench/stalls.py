"""How often this machine takes a CPU away from a thread that wants it: the floor under every
timing target of the stack (bench/loop.py's on-time share, bench/bridge.py's).

One thread, alone on the first CPU (or ``--cpu``), reads the clock in a tight loop for
``--seconds`` per phase and keeps every gap between two readings longer than 100 µs: there it did
not run. Phases, the other CPUs:

- ``idle``: nothing of this script on them;
- ``busy``: one busy-looping process on each;
- ``browser`` (with ``--browser``): a headless Chromium rendering a WebGL page on them, every
  thread kept there (:func:`clients.browser.headless_chromium`), as ``bench/dashboard.py``'s.

For each phase the gaps over 100 µs, 0.5 ms and 1 ms, the longest, the thread's involuntary
context switches (another task of this system took the CPU) and the interrupts its CPU took:
gaps that neither explains were taken by the hypervisor or the hardware, which a program on the
machine cannot change. At 1 kHz, every gap over 1 ms is at least one tick late.

Then, with the other CPUs busy, a 1 kHz periodic thread (sleep to the next millisecond, 0.1 ms of
work), as an ordinary thread and, where permitted (root or an ``rtprio`` limit), under
``SCHED_FIFO``: its wake-up lateness (p50, p99, max, over 0.5 ms). Under ``SCHED_FIFO`` no
ordinary task can take its CPU: if its lateness stays short, the stalls of the ordinary thread
came from this system's own tasks, not from the hypervisor.

Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager, nullcontext
from pathlib import Path

import numpy as np
from common import progress

PAGE = """<html><body><canvas id=c width=1400 height=1000></canvas><script>
const gl = document.getElementById('c').getContext('webgl'); let t = 0;
function frame() { t += 0.01; gl.clearColor(0.5 + 0.5 * Math.sin(t), 0.3, 0.6, 1); gl.clear(gl.COLOR_BUFFER_BIT);
  const a = []; for (let i = 0; i < 20000; i++) a.push({x: i * Math.random()}); document.title = a.length + t;
  requestAnimationFrame(frame); }
frame();
</script></body></html>"""


def _switches() -> int:
    with open("/proc/thread-self/status") as f:
        return next(int(line.split(":")[1]) for line in f if line.startswith("nonvoluntary_ctxt_switches"))


def _interrupts(cpu: int) -> int:
    """The interrupts CPU ``cpu`` has taken, of every kind (``/proc/interrupts``)."""
    total = 0
    with open("/proc/interrupts") as f:
        cpus = f.readline().split()
        column = cpus.index(f"CPU{cpu}") + 1
        for line in f:
            fields = line.split()
            if len(fields) > column and fields[column].isdigit():
                total += int(fields[column])
    return total


def measure(seconds: float, cpu: int, gaps: list | None = None) -> dict:
    """The gaps of a clock-reading loop on ``cpu`` over ``seconds`` (each gap appended to ``gaps``)."""
    irq0, sw0 = _interrupts(cpu), _switches()
    gaps = [] if gaps is None else gaps
    clock = time.perf_counter
    last = clock()
    end = last + seconds
    while last < end:
        now = clock()
        if now - last > 100e-6:
            gaps.append(now - last)
        last = now
    return {"gaps_over_100us": len(gaps), "over_500us": sum(g > 5e-4 for g in gaps),
            "over_1ms": sum(g > 1e-3 for g in gaps), "max_us": round(1e6 * max(gaps, default=0.0)),
            "stalled_ms": round(1e3 * sum(gaps), 1), "involuntary_switches": _switches() - sw0,
            "interrupts": _interrupts(cpu) - irq0}


def on_time_floor(seconds: float, period_s: float = 1e-3) -> dict:
    """The share of ``period_s`` ticks that this host lets a loop hold, measured now: a thread on
    the first CPU this process may use reads the clock for ``seconds``, and every gap over half a
    period (the CPU taken away for longer than a tick's slack) costs the ticks it spans, at least
    one. What a loop on this host cannot beat; the benches quote their on-time share against it."""
    cpu = sorted(os.sched_getaffinity(0))[0]
    allowed = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cpu})
    gaps: list[float] = []
    try:
        stalls = measure(seconds, cpu, gaps)
    finally:
        os.sched_setaffinity(0, allowed)
    lost = sum(max(1, round(g / period_s)) for g in gaps if g > period_s / 2)
    ticks = seconds / period_s
    return {"on_time_floor": round(max(0.0, 1.0 - lost / ticks), 5), "seconds": seconds,
            "gaps_over_half_period": sum(g > period_s / 2 for g in gaps), "max_gap_us": stalls["max_us"]}


@contextmanager
def _fifo(priority: int = 50):
    """This thread under ``SCHED_FIFO`` at ``priority`` for the block, then back to its own
    policy (PermissionError where it may not)."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    try:
        yield
    finally:
        os.sched_setscheduler(0, policy, param)


def measure_cyclic(seconds: float, fifo: bool) -> dict:
    """Wake-up lateness [µs] of a 1 kHz periodic loop on this thread (``fifo``: under
    ``SCHED_FIFO`` at priority 50 for the time of it)."""
    late, period = [], 1e-3
    with _fifo() if fifo else nullcontext():
        t = time.perf_counter() + period
        end = t + seconds
        while t < end:
            d = t - time.perf_counter()
            if d > 0:
                time.sleep(d)
            now = time.perf_counter()
            late.append(now - t)
            x = 0
            for i in range(3000):  # about 0.1 ms of work
                x += i
            t += period
            if now - t > period:
                t = now + period  # far behind: do not race
    v = np.sort(np.asarray(late)) * 1e6
    return {"scheduling": "SCHED_FIFO" if fifo else "ordinary", "ticks": len(v),
            "lateness_us": {"p50": round(float(np.percentile(v, 50))), "p99": round(float(np.percentile(v, 99))),
                            "max": round(float(v[-1]))}, "over_500us": int(np.sum(v > 500))}


def _fifo_permitted() -> bool:
    """Whether this thread may run under ``SCHED_FIFO`` (tried, then put back)."""
    if not hasattr(os, "SCHED_FIFO"):
        return False
    try:
        with _fifo():
            return True
    except PermissionError:
        return False


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="per phase")
    parser.add_argument("--cpu", type=int, help="the measured CPU (default: the first this process may use)")
    parser.add_argument("--browser", action="store_true", help="also a phase with a headless Chromium on the other CPUs")
    args = parser.parse_args()
    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[0] if args.cpu is None else args.cpu
    if cpu not in allowed:
        parser.error(f"--cpu {cpu}: this process may run on CPUs {allowed} only")
    others = [c for c in allowed if c != cpu]
    os.sched_setaffinity(0, {cpu})
    result = {"seconds": args.seconds, "cpu": cpu, "other_cpus": others}
    fifo = _fifo_permitted()
    progress(f"CPU {cpu}, the others idle, {args.seconds:g} s ...")
    result["idle"] = measure(args.seconds, cpu)
    if others:
        progress(f"CPU {cpu}, a busy loop on each of CPUs {others}, {args.seconds:g} s ...")
        loops = [subprocess.Popen(["taskset", "-c", str(c), sys.executable, "-c", "while True: pass"]) for c in others]
        try:
            time.sleep(0.5)
            result["busy"] = measure(args.seconds, cpu)
            progress(f"  and a 1 kHz periodic thread on CPU {cpu}, ordinary{', then SCHED_FIFO' if fifo else ''} ...")
            result["periodic_busy"] = [measure_cyclic(args.seconds, False)] + ([measure_cyclic(args.seconds, True)] if fifo else [])
        finally:
            for p in loops:
                p.kill()
                p.wait()
    if args.browser and others:
        progress(f"CPU {cpu}, a headless Chromium rendering WebGL on CPUs {others}, {args.seconds:g} s ...")
        with tempfile.TemporaryDirectory(prefix="whleaper-stalls-") as tmp:
            page = Path(tmp) / "page.html"
            page.write_text(PAGE)
            # The browser in a process of its own: its CPU keeper thread must not share this one's GIL.
            code = ("import sys, time; sys.path.insert(0, sys.argv[1])\n"
                    "from clients.browser import headless_chromium\n"
                    "with headless_chromium(sys.argv[2], cpus=frozenset(map(int, sys.argv[3].split(',')))):\n"
                    "    print('up', flush=True); sys.stdin.read()\n")
            root = str(Path(__file__).resolve().parents[1])
            browser = subprocess.Popen([sys.executable, "-c", code, root, page.as_uri(), ",".join(map(str, others))],
                                       stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                       preexec_fn=lambda: os.sched_setaffinity(0, others))
            try:
                if browser.stdout.readline().strip() != "up":
                    raise RuntimeError("the browser did not start")
                time.sleep(3.0)  # the page loaded and rendering
                result["browser"] = measure(args.seconds, cpu)
            finally:
                browser.stdin.close()  # the browser quits
                try:
                    browser.wait(30)
                except subprocess.TimeoutExpired:
                    browser.kill()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
