"""``whleaper plot FILE.mcap``: figures and a text summary of a recording.

    whleaper plot run.mcap                 # PNGs and summary.txt into run_plots/
    whleaper plot run.mcap --out figures/

Over the recorder's time (log time, from the first message): tilt (base pitch and roll from the
telemetry, and the pendulum's tilt about its reference), forward speed (the LQR state ẋ against
the commanded speed), yaw against its reference, commanded height, every joint's measured torque
(state ``tau_nm``) against its torque limit, and the state→command latency (each command matched
to the recorded state its ``state_seq`` answers: the difference of their log times, at the
recorder). ``summary.txt`` (also printed): duration, per-channel counts and seq gaps, tilt RMS and
max, the largest |torque| per joint as a share of its limit, latency p50/p99/max.
Exit 0, or 2 when the file cannot be read.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from whleaper.model.joints import JOINT_NAMES
from whleaper.wire.recording import RecordingError, format_summary, read_messages, read_metadata, summarize

NAME = "plot"


@dataclass
class RecordingData:
    """The recording's series as arrays; times in seconds from the first message (log time)."""

    t0_ns: int = 0
    tel_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tel: dict[str, np.ndarray] = field(default_factory=dict)  # telemetry field → (n, …) array
    state_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    state_seq: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    tau_nm: np.ndarray = field(default_factory=lambda: np.zeros((0, len(JOINT_NAMES))))
    cmd_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cmd_state_seq: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    decode_errors: int = 0


TELEMETRY_FIELDS = ("roll_rad", "pitch_rad", "yaw_state", "yaw_reference", "lqr_state", "lqr_reference",
                    "speed_command", "pose_command", "mode")


def load(path: Path) -> RecordingData:
    tel_t, tel = [], {k: [] for k in TELEMETRY_FIELDS}
    state_t, state_seq, tau = [], [], []
    cmd_t, cmd_seq = [], []
    data = RecordingData()
    t0 = None
    for msg in read_messages(path, topics=("state", "command", "telemetry")):
        if t0 is None:
            t0 = msg.log_time_ns
        if msg.error is not None:
            data.decode_errors += 1
            continue
        v = msg.value
        if msg.topic == "state":
            state_t.append(msg.log_time_ns)
            state_seq.append(v.seq)
            tau.append(v.tau_nm)
        elif msg.topic == "command":
            cmd_t.append(msg.log_time_ns)
            cmd_seq.append(v.state_seq)
        else:
            tel_t.append(msg.log_time_ns)
            for k in TELEMETRY_FIELDS:
                tel[k].append(v[k])
    data.t0_ns = t0 or 0

    def rel(ns):
        return (np.array(ns, dtype=np.int64) - data.t0_ns) * 1e-9

    data.tel_t, data.tel = rel(tel_t), {k: np.array(v, dtype=float) for k, v in tel.items()}
    data.state_t, data.state_seq = rel(state_t), np.array(state_seq, dtype=np.int64)
    if tau:
        data.tau_nm = np.array(tau)
    data.cmd_t, data.cmd_state_seq = rel(cmd_t), np.array(cmd_seq, dtype=np.int64)
    return data


def latency_ms(data: RecordingData) -> tuple[np.ndarray, np.ndarray]:
    """(command time, state→command latency [ms]) for every command whose state was recorded."""
    if not len(data.state_seq) or not len(data.cmd_state_seq):
        return np.zeros(0), np.zeros(0)
    order = np.argsort(data.state_seq, kind="stable")
    seqs, times = data.state_seq[order], data.state_t[order]
    i = np.clip(np.searchsorted(seqs, data.cmd_state_seq), 0, len(seqs) - 1)
    found = seqs[i] == data.cmd_state_seq
    return data.cmd_t[found], 1e3 * (data.cmd_t[found] - times[i[found]])


def torque_limits_nm() -> np.ndarray:
    """Each joint's peak torque (wire order): what the robot side clamps to."""
    from whleaper.model.robot import load_whleaper
    from whleaper.modes.motors import CommandLimits
    return CommandLimits.for_robot(load_whleaper()).effort_nm


def figures(data: RecordingData, limits_nm: np.ndarray) -> dict:
    """The summary's numbers (degrees, ms, shares of the limit)."""
    out: dict = {}
    if len(data.tel_t):
        pitch, roll = np.degrees(data.tel["pitch_rad"]), np.degrees(data.tel["roll_rad"])
        tilt = np.degrees(data.tel["lqr_state"][:, 2] - data.tel["lqr_reference"][:, 2])
        out["pitch_rms_deg"], out["pitch_max_deg"] = float(np.sqrt(np.mean(pitch ** 2))), float(np.abs(pitch).max())
        out["roll_rms_deg"], out["roll_max_deg"] = float(np.sqrt(np.mean(roll ** 2))), float(np.abs(roll).max())
        out["pendulum_tilt_error_rms_deg"] = float(np.sqrt(np.mean(tilt ** 2)))
        out["pendulum_tilt_error_max_deg"] = float(np.abs(tilt).max())
        speed_err = data.tel["lqr_state"][:, 1] - data.tel["speed_command"][:, 0]
        out["speed_error_rms_m_s"] = float(np.sqrt(np.mean(speed_err ** 2)))
    if len(data.tau_nm):
        peak = np.abs(data.tau_nm).max(axis=0)
        out["torque_max_share"] = {name: float(p / lim) for name, p, lim in zip(JOINT_NAMES, peak, limits_nm)}
    _, lat = latency_ms(data)
    if len(lat):
        out["latency_ms"] = {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                             "max": float(lat.max()), "matched": len(lat), "commands": len(data.cmd_t)}
    return out


def write_plots(data: RecordingData, limits_nm: np.ndarray, out: Path) -> list[Path]:
    from whleaper.analysis.plots import Panel, Series, plot_panels
    written = []
    t = data.tel_t
    if len(t):
        tel = data.tel
        written.append(plot_panels(out / "tilt.png", [Panel("Tilt", "[°]", [
            Series(t, np.degrees(tel["pitch_rad"]), "base pitch"),
            Series(t, np.degrees(tel["roll_rad"]), "base roll"),
            Series(t, np.degrees(tel["lqr_state"][:, 2] - tel["lqr_reference"][:, 2]), "pendulum tilt − reference",
                   kw={"lw": 0.8})])], figsize=(10, 4)))
        written.append(plot_panels(out / "speed.png", [Panel("Forward speed", "[m/s]", [
            Series(t, tel["lqr_state"][:, 1], "LQR state ẋ"),
            Series(t, tel["speed_command"][:, 0], "speed command", "k--", {"lw": 1})])], figsize=(10, 4)))
        written.append(plot_panels(out / "yaw.png", [Panel("Yaw", "[°]", [
            Series(t, np.degrees(np.unwrap(tel["yaw_state"][:, 0])), "yaw ψ"),
            Series(t, np.degrees(np.unwrap(tel["yaw_reference"][:, 0])), "reference", "k--", {"lw": 1})])],
            figsize=(10, 4)))
        written.append(plot_panels(out / "height.png", [Panel("Height command", "[m]", [
            Series(t, tel["pose_command"][:, 0], "pose_command height")])], figsize=(10, 4)))
    if len(data.tau_nm):
        panels = [Panel(name, "torque [N·m]", [Series(data.state_t, data.tau_nm[:, j], "measured", kw={"lw": 0.7})],
                        hlines=[(limits_nm[j], "limit", "r--"), (-limits_nm[j], None, "r--")])
                  for j, name in enumerate(JOINT_NAMES)]
        written.append(plot_panels(out / "torques.png", panels, ncols=2, figsize=(12, 14), sharex=True,
                                   title="Joint torques (state tau_nm) against their limits"))
    ct, lat = latency_ms(data)
    if len(lat):
        written.append(plot_panels(out / "latency.png", [Panel(
            "State → command latency at the recorder", "[ms]",
            [Series(ct, lat, None, ".", {"ms": 1.5})])], figsize=(10, 4)))
    return written


def summary_lines(path: Path, data: RecordingData, figs: dict, limits_nm: np.ndarray) -> list[str]:
    summaries = summarize(path)
    meta = read_metadata(path)
    rec = meta.get("whleaper/recorder", {})
    duration = max((s.duration_s for s in summaries.values()), default=0.0)
    lines = [f"recording {path} (robot id {meta.get('whleaper', {}).get('robot_id', '?')!r}), "
             f"duration {duration:.2f} s"]
    dropped = rec.get("dropped", {})
    for line, s in zip(format_summary(summaries), summaries.values()):
        lines.append(f"  {line}" + (f", dropped by the recorder {dropped[s.topic]}" if dropped.get(s.topic) else ""))
    if rec:
        lines.append(f"recorder: {rec.get('dropped_total', 0)} dropped, {rec.get('invalid', 0)} invalid payloads")
    if data.decode_errors:
        lines.append(f"{data.decode_errors} recorded payloads rejected by the decoders")
    if "pitch_rms_deg" in figs:
        lines.append(f"tilt: pitch RMS {figs['pitch_rms_deg']:.2f}° max {figs['pitch_max_deg']:.2f}°, "
                     f"roll RMS {figs['roll_rms_deg']:.2f}° max {figs['roll_max_deg']:.2f}°, pendulum tilt about "
                     f"its reference RMS {figs['pendulum_tilt_error_rms_deg']:.2f}° max "
                     f"{figs['pendulum_tilt_error_max_deg']:.2f}°")
        lines.append(f"forward speed against its command: RMS error {figs['speed_error_rms_m_s']:.3f} m/s")
    if "torque_max_share" in figs:
        lines.append("max |torque| / limit: " + ", ".join(
            f"{n} {100 * share:.1f}% of {lim:.0f} N·m" for (n, share), lim in zip(figs["torque_max_share"].items(), limits_nm)))
    if "latency_ms" in figs:
        lat = figs["latency_ms"]
        lines.append(f"state→command latency: p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms, max {lat['max']:.2f} ms "
                     f"({lat['matched']} of {lat['commands']} commands matched to a recorded state)")
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper plot", description=__doc__.splitlines()[0])
    parser.add_argument("file", type=Path, metavar="FILE.mcap")
    parser.add_argument("--out", type=Path, help="directory for the PNGs and summary.txt (default FILE_plots/)")
    args = parser.parse_args(argv)
    out = args.out or args.file.with_name(args.file.stem + "_plots")
    try:
        data = load(args.file)
        limits = torque_limits_nm()
        figs = figures(data, limits)
        lines = summary_lines(args.file, data, figs, limits)
    except (OSError, RecordingError) as exc:
        print(f"[{NAME}] cannot read {args.file}: {exc}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    written = write_plots(data, limits, out)
    (out / "summary.txt").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"[{NAME}] wrote {', '.join(p.name for p in written)} and summary.txt into {out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
