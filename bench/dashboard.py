"""The closed loop with the operator dashboard open: the real-time balancing loop of bench/loop.py
(simulator and controller processes at 1 kHz), first alone, then with the dashboard process and
no browser, then with the dashboard serving its page to a headless Chromium that renders it (3D view in software, the browser niced
below the loop as an operator's browser on the robot's computer should be), for ``--seconds``
each (default 20), in one run on one machine.

``--control-cpus`` (default: the first CPU, where there are two or more) pins the router,
simulator and controller to those CPUs and the dashboard and the browser to the others, as
``whleaper up --control-cpus`` does, and keeps every browser thread there (SwiftShader's workers pin
themselves one to each CPU: left alone, one rendered on the control CPU and 3-23 % of the states went
unanswered; ``browser_threads_put_back`` counts them); ``--control-cpus none`` runs everything
unpinned (on 2 cores the browser then took the loop's p99 from 0.7 to 3.8 ms).

Prints one JSON line: per phase the simulator's state→command latency (p50, p99, max) and on-time
ratio, states sent and answered and the states the controller found superseded, and each CPU's
busy share (user, system, interrupts, steal, from /proc/stat); the with/without ratios of the p50 and p99;
and what the dashboard kept up with: the
telemetry it received against the span of telemetry sequence numbers it saw in that time (target:
all of it, at 100 Hz) and its page refreshes.
"""

from __future__ import annotations

import argparse
import json
import re
import time

from common import balancing_stack, control_cpus, progress


def _phase(client, seconds: float) -> dict:
    """The loop's figures over ``seconds``: on-time share and latency of the answers at the
    simulator, the states it sent and got answers to, and the states the controller found
    superseded by a newer one (taken together, never answered)."""
    client.sim("stats", clear=True)
    superseded = client.mode()["dropped_states"]
    cpu0 = _cpu_times()
    time.sleep(seconds)
    cpu1 = _cpu_times()
    stats = client.sim("stats")
    superseded = client.mode()["dropped_states"] - superseded
    return {"cpu_busy": _cpu_busy(cpu0, cpu1), "on_time_ratio": round(stats["on_time_ratio"], 5),
            "latency_us": {k: round(v, 1) for k, v in stats["latency_us"].items()},
            "states": stats["ticks"], "answered": stats["answered"], "superseded_at_controller": superseded}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--window", type=int, nargs=2, default=(1400, 1000), metavar=("W", "H"),
                        help="the browser window [px] (its 3D view renders in software: cost grows with the pixels)")
    parser.add_argument("--control-cpus", metavar="LIST|none",
                        help="CPUs of the control processes (default: the first one, with two or more CPUs)")
    args = parser.parse_args()
    from clients.browser import headless_chromium
    from whleaper.net.processes import free_port, other_cpus
    control = control_cpus(args.control_cpus)
    pinned = f"control processes on CPUs {sorted(control)}, the rest on {sorted(other_cpus(control))}" if control else "no pinning"
    progress(f"balancing loop alone for {args.seconds:g} s ({pinned}) ...")
    with balancing_stack("realtime", 1.0, with_stack=True, control_cpus=control) as (stack, client):
        alone = _phase(client, args.seconds)
        port = free_port()
        dash = stack.start_child("dashboard", "clients.dashboard", stack.common() + ["--port", str(port), "--report-every", "1"])
        dash.wait_ready(60.0)
        progress(f"with the dashboard process, no browser, for {args.seconds:g} s ...")
        served = _phase(client, args.seconds)
        with headless_chromium(f"http://127.0.0.1:{port}", args.window[0], args.window[1], cpus=other_cpus(control)) as driver:
            _wait_for_browser(dash, 90.0)  # the page connected (slow on a loaded machine), then rendering
            time.sleep(2.0)
            progress(f"with the dashboard and a browser on it for {args.seconds:g} s ...")
            before = _dash_counters(dash)
            opened = _phase(client, args.seconds)
            after = _dash_counters(dash)
            moved = driver.cpu_keeper.moved if control else None
        mode = client.mode()["mode"]
    received, published = after["received"] - before["received"], after["seq"] - before["seq"]
    lat = {name: phase["latency_us"] for name, phase in (("alone", alone), ("served", served), ("opened", opened))}
    result = {
        "seconds": args.seconds, "window_px": list(args.window),
        "control_cpus": sorted(control) if control else None, "other_cpus": sorted(other_cpus(control)) if control else None,
        "alone": alone, "dashboard_no_browser": served, "with_dashboard": opened,
        "p50_ratio": round(lat["opened"]["p50"] / lat["alone"]["p50"], 2),
        "p99_ratio": round(lat["opened"]["p99"] / lat["alone"]["p99"], 2),
        "no_browser_p99_ratio": round(lat["served"]["p99"] / lat["alone"]["p99"], 2),
        "dashboard": {"telemetry_received": received, "telemetry_seq_span": published,
                      "backlog_drops": after["backlog"] - before["backlog"],
                      # every message zenoh delivered was taken (zenoh itself may lose one under load)
                      "kept_up": after["backlog"] == before["backlog"] and received >= 0.995 * published,
                      "refresh_hz": round((after["refreshes"] - before["refreshes"]) / args.seconds, 1),
                      "browsers": after["browsers"]},
        "browser_threads_put_back": moved,
        "mode_at_end": mode, "targets": {"with_dashboard.latency_us.p99": "<= 1000", "dashboard.kept_up": True},
    }
    print(json.dumps(result))
    return 0


_CPU_FIELDS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")


def _cpu_times() -> dict[str, list[int]]:
    """Each CPU's time counters from /proc/stat (user, nice, system, idle, iowait, irq, softirq,
    steal), in clock ticks."""
    out = {}
    with open("/proc/stat") as f:
        for line in f:
            name, *values = line.split()
            if re.fullmatch(r"cpu\d+", name):
                out[name] = [int(v) for v in values[:len(_CPU_FIELDS)]]
    return out


def _cpu_busy(before: dict, after: dict) -> dict:
    """Per CPU, the share of the interval spent out of idle, and in which kind of work
    (user and nice together, system, irq and softirq together, steal)."""
    out = {}
    for name, b in before.items():
        d = dict(zip(_CPU_FIELDS, (x - y for x, y in zip(after[name], b))))
        total = sum(d.values()) or 1
        out[name] = {"busy": round(1.0 - (d["idle"] + d["iowait"]) / total, 3),
                     "user": round((d["user"] + d["nice"]) / total, 3), "system": round(d["system"] / total, 3),
                     "irq": round((d["irq"] + d["softirq"]) / total, 3), "steal": round(d["steal"] / total, 3)}
    return out


def _wait_for_browser(dash, timeout_s: float) -> None:
    """Returns once the dashboard reports a browser on its page; RuntimeError after ``timeout_s``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            if _dash_counters(dash)["browsers"] >= 1:
                return
        except RuntimeError:  # no report yet
            pass
    raise RuntimeError(f"no browser reached the dashboard's page within {timeout_s:g} s")


def _dash_counters(dash) -> dict:
    """The dashboard's latest report line (it logs one a second)."""
    time.sleep(1.1)
    for line in reversed(list(dash.lines)):
        m = re.search(r"telemetry received (\d+) \(last seq (\d+)\), undecodable \d+, backlog drops (\d+), "
                      r"page refreshes (\d+), browsers (\d+)", line)
        if m:
            return {"received": int(m.group(1)), "seq": int(m.group(2)), "backlog": int(m.group(3)),
                    "refreshes": int(m.group(4)), "browsers": int(m.group(5))}
    raise RuntimeError("the dashboard reported nothing")


if __name__ == "__main__":
    raise SystemExit(main())
