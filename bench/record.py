"""Recording a real-time balancing run at 1 kHz: the recorder (``whleaper record``) as a child
process beside the simulator and the controller, for ``--seconds`` (default 60).

Prints one JSON line:
- ``channels``: per topic, messages in the file, ``missing`` (seq gaps in the file) and
  ``dropped`` (by the recorder's receive buffer);
- ``publishers``: the simulator's ticks and the controller's states handled (= commands sent),
  against the last seq of each in the file;
- ``file_mb``, ``bytes_per_message``; ``recorder_cpu_share``: the recorder's CPU time over the
  recording's wall time (1.0 = one core);
- ``ok``: true only if nothing is missing or dropped (exit status 1 otherwise).

``--busy N`` runs N busy-looping processes beside the stack for the whole run (the stalls of a
shared machine, made on purpose): with zenoh's default transmit queue, one of them on 2 cores made
the simulator's zenoh drop states at the sender.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import progress


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def _logged(lines, pattern: str) -> int | None:
    for line in lines:
        found = re.search(pattern, line)
        if found:
            return int(found.group(1))
    return None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--busy", type=int, default=0, metavar="N",
                        help="busy-looping processes beside the stack (default 0)")
    parser.add_argument("--out", type=Path, help="keep the recording here (default: a temporary file)")
    args = parser.parse_args()
    tmp = tempfile.TemporaryDirectory()
    path = args.out or Path(tmp.name) / "bench.mcap"
    progress(f"starting the stack (real time), recording {args.seconds:g} s of balancing into {path}"
             f"{f', {args.busy} busy processes beside it' if args.busy else ''} ...")
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    try:
        return _run(args, path)
    finally:
        for p in busy:
            p.kill()
            p.wait()
        tmp.cleanup()


def _run(args, path: Path) -> int:
    from whleaper.net.client import StackClient
    from whleaper.net.processes import Stack
    from whleaper.wire.recording import BINARY_TOPICS, read_metadata, summarize

    with Stack(timing="realtime") as stack:
        with StackClient(stack.robot_id, [stack.connect], telemetry=True) as client:
            client.start_balancing()
            recorder = stack.start_child("recorder", "clients.record", stack.common() + [str(path), "--report-every", "0"])
            recorder.wait_ready(60)
            cpu0, t0 = _cpu_s(recorder.popen.pid), time.monotonic()
            while time.monotonic() - t0 < args.seconds:
                time.sleep(min(5.0, max(0.0, args.seconds - (time.monotonic() - t0))))
                progress(f"  {time.monotonic() - t0:5.1f} s")
            cpu_share = (_cpu_s(recorder.popen.pid) - cpu0) / (time.monotonic() - t0)
            mode = client.mode()["mode"]
        # Publishers first, so the file ends with the last message each of them sent.
        stack.children["simulator"].stop()
        stack.children["controller"].stop()
        recorder_code = recorder.stop(grace_s=30.0)
        ticks = _logged(stack.children["simulator"].lines, r"stopping after (\d+) ticks")
        states = _logged(stack.children["controller"].lines, r"stopping; (\d+) states handled")
    summaries = summarize(path)
    rec = read_metadata(path).get("whleaper/recorder", {})
    dropped = rec.get("dropped", {})
    channels = {t: {"messages": s.messages, "missing": s.missing, "dropped": dropped.get(t, 0),
                    **({"first_seq": s.first_seq, "last_seq": s.last_seq} if s.missing is not None else {})}
                for t, s in summaries.items()}
    size = path.stat().st_size
    total = sum(s.messages for s in summaries.values())
    state, command = summaries.get("state"), summaries.get("command")
    complete = (state is not None and command is not None and state.last_seq == ticks and command.last_seq == states)
    missing = sum(summaries[t].missing or 0 for t in BINARY_TOPICS if t in summaries)
    ok = bool(recorder_code == 0 and rec.get("dropped_total", 1) == 0 and missing == 0 and complete)
    result = {"seconds": args.seconds, "busy_processes": args.busy, "channels": channels,
              "publishers": {"simulator_ticks": ticks, "controller_states": states,
                             "state_last_seq": state.last_seq if state else None,
                             "command_last_seq": command.last_seq if command else None},
              "received": rec.get("received"), "dropped_total": rec.get("dropped_total"),
              "buffer_high_water": rec.get("buffer_high_water"), "missing_total": missing,
              "file_mb": round(size / 1e6, 2), "bytes_per_message": round(size / max(total, 1), 1),
              "recorder_cpu_share": round(cpu_share, 3), "controller_mode_at_end": mode, "ok": ok}
    print(json.dumps(result))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
