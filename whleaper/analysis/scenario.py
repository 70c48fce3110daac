"""Scenario figures and pass criteria, from a recorded run (pure: lists of samples in, numbers out).

A scenario is a timeline (:mod:`whleaper.analysis.timeline`) with ``[[check]]`` entries::

    [[check]]
    metric = "yaw_max_deg"     # one of METRICS
    min = 4.0                  # and/or max = …
    from_t = 3.0               # window of the script's time [s] (default: the whole run)
    to_t = 4.0

The run is recorded as the simulator's ground truth (``sim/truth``, 100 Hz: base pose and rates,
wheel centres and contact points, joint angles, obstacle contacts) and the controller's telemetry
(100 Hz: mode, flags, the command after limits and manoeuvres). Each metric is computed over its
window; times are the script's (robot time since the script started).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from whleaper.errors import InvalidInputError
from whleaper.wire.messages import TELEMETRY_FALLEN, TELEMETRY_LIMITED, TELEMETRY_RECOVERING, Mode

KNEES = (3, 8)  # indices of left_knee and right_knee in the wire's joint order (docs/design.md §1)


def _unwrap_deg(angles_rad) -> np.ndarray:
    return np.degrees(np.unwrap(np.asarray(angles_rad, float)))


def _track(contacts) -> float:
    (lx, ly, _), (rx, ry, _) = contacts
    return math.hypot(lx - rx, ly - ry)


class Run:
    """One recorded run: truth and telemetry samples, times relative to the script's start."""

    def __init__(self, truth: list[dict], telemetry: list[dict], t0: float, lower=None, upper=None):
        self.truth = [s for s in truth if s["t_s"] >= t0]
        self.telemetry = [s for s in telemetry if s["t_s"] >= t0]
        self.t0 = t0
        self.lower = None if lower is None else np.asarray(lower, float)
        self.upper = None if upper is None else np.asarray(upper, float)

    def window(self, from_t: float | None, to_t: float | None) -> tuple[list[dict], list[dict]]:
        lo = -math.inf if from_t is None else self.t0 + from_t
        hi = math.inf if to_t is None else self.t0 + to_t
        return ([s for s in self.truth if lo <= s["t_s"] <= hi], [s for s in self.telemetry if lo <= s["t_s"] <= hi])

    def metric(self, name: str, from_t: float | None = None, to_t: float | None = None) -> float:
        if name not in METRICS:
            raise InvalidInputError(f"metric {name!r}: expected one of {sorted(METRICS)}")
        truth, tel = self.window(from_t, to_t)
        if name != "fell" and len(truth) < 2:
            raise InvalidInputError(f"metric {name}: fewer than 2 ground-truth samples in the window "
                                    f"({from_t}, {to_t}): is the simulator publishing sim/truth?")
        return float(METRICS[name][0](self, truth, tel))

    def gaps(self, min_s: float, end_t: float | None = None) -> list[tuple[str, float, float]]:
        """Where the recording misses a stream: (``"truth"`` or ``"telemetry"``, start [s of the
        script], length [s]) for every stretch longer than ``min_s`` without a sample of that stream,
        from the script's start to ``end_t`` (default: the last sample of either). Both streams are
        100 Hz of robot time, so a gap is a client that stalled or lost its subscription, not the
        robot: the figures of such a run do not describe the script that was asked."""
        ends = [s["t_s"] for s in (self.truth[-1:] + self.telemetry[-1:])]
        end = self.t0 + end_t if end_t is not None else max(ends, default=self.t0)
        out = []
        for what, samples in (("truth", self.truth), ("telemetry", self.telemetry)):
            times = np.array([self.t0] + [s["t_s"] for s in samples] + [end])
            dt = np.diff(times)
            for i in np.flatnonzero(dt > min_s):
                out.append((what, float(times[i] - self.t0), float(dt[i])))
        return out

    def table(self) -> dict[str, list]:
        """The truth samples as columns (for a CSV), times relative to the start."""
        cols: dict[str, list] = {"t_s": [s["t_s"] - self.t0 for s in self.truth]}
        for i, axis in enumerate("xyz"):
            cols[f"base_{axis}_m"] = [s["base_position_m"][i] for s in self.truth]
        for i, axis in enumerate(("roll", "pitch", "yaw")):
            cols[f"{axis}_deg"] = list(_unwrap_deg([s["base_rpy_rad"][i] for s in self.truth]))
        w = np.array([s["base_angular_velocity_rad_s"] for s in self.truth])
        body = _yaw_frame_rates(self.truth, w)
        for i, axis in enumerate(("roll", "pitch", "yaw")):
            cols[f"{axis}_rate_deg_s"] = list(np.degrees(body[:, i]))
        cols["forward_speed_m_s"] = [s["forward_speed_m_s"] for s in self.truth]
        cols["track_m"] = [_track(s["wheel_contacts_m"]) for s in self.truth]
        for side, k in (("left", 0), ("right", 1)):
            cols[f"{side}_wheel_x_m"] = [s["wheel_centres_m"][k][0] for s in self.truth]
            cols[f"{side}_wheel_y_m"] = [s["wheel_centres_m"][k][1] for s in self.truth]
            cols[f"{side}_wheel_z_m"] = [s["wheel_centres_m"][k][2] for s in self.truth]
        cols["obstacle_contacts"] = [s["obstacle_contacts"] for s in self.truth]
        return cols


def _yaw_frame_rates(truth, w) -> np.ndarray:
    """World angular velocities in the heading frame: x ≈ roll rate, y ≈ pitch rate, z yaw rate."""
    yaw = np.array([s["base_rpy_rad"][2] for s in truth])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack((c * w[:, 0] + s * w[:, 1], -s * w[:, 0] + c * w[:, 1], w[:, 2]), axis=1)


def _yaw_rel(truth) -> np.ndarray:
    y = _unwrap_deg([s["base_rpy_rad"][2] for s in truth])
    return y - y[0]


def _rms_dev(values) -> float:
    v = np.asarray(values, float)
    return float(np.sqrt(np.mean((v - v.mean()) ** 2)))


def _wheel_travel(truth) -> float:
    out = 0.0
    for k in (0, 1):
        p = np.array([s["wheel_centres_m"][k][:2] for s in truth])
        out = max(out, float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()))
    return out


def _midpoints(truth) -> np.ndarray:
    return np.array([s["wheel_centre_m"][:2] for s in truth])


def _displacement(truth, axis: int) -> float:
    """The wheel midpoint's displacement in the window along the base's first heading: its x
    (``axis`` 0, forward) or y (1, left) axis [m]."""
    mid = _midpoints(truth)
    yaw = truth[0]["base_rpy_rad"][2]
    d = mid[-1] - mid[0]
    fwd = d[0] * math.cos(yaw) + d[1] * math.sin(yaw)
    return float(fwd if axis == 0 else -d[0] * math.sin(yaw) + d[1] * math.cos(yaw))


def _span_s(truth) -> float:
    """The window's length [s] (at least 1 ns: a speed over it is finite)."""
    return max(truth[-1]["t_s"] - truth[0]["t_s"], 1e-9)


def _time_in(tel, mode: Mode) -> float:
    return float(sum(b["t_s"] - a["t_s"] for a, b in zip(tel, tel[1:]) if a["mode"] == mode))


def _path_error(run, truth, tel) -> float:
    """Distance from the final wheel midpoint to where the commanded speed and yaw rate (telemetry,
    after limits and manoeuvres) lead from the window's first pose: the script's path."""
    if len(tel) < 2:
        raise InvalidInputError("path_error_m: no telemetry in the window")
    x, y = _midpoints(truth)[0]
    psi = truth[0]["base_rpy_rad"][2]
    for a, b in zip(tel, tel[1:]):
        dt = b["t_s"] - a["t_s"]
        v, r = a["speed_command"]
        x += v * math.cos(psi + 0.5 * r * dt) * dt
        y += v * math.sin(psi + 0.5 * r * dt) * dt
        psi += r * dt
    end = _midpoints(truth)[-1]
    return math.hypot(end[0] - x, end[1] - y)


def _turn_radius(run, truth, tel) -> float:
    """Median of |forward speed / yaw rate| over the samples that turn (|yaw rate| > 0.05 rad/s)."""
    w = np.array([s["base_angular_velocity_rad_s"] for s in truth])
    rate = _yaw_frame_rates(truth, w)[:, 2]
    speed = np.array([s["forward_speed_m_s"] for s in truth])
    turning = np.abs(rate) > 0.05
    return float(np.median(np.abs(speed[turning] / rate[turning]))) if turning.any() else math.inf


def _joint_excess(run, truth, tel) -> float:
    if run.lower is None:
        raise InvalidInputError("joint_limit_excess_rad: the run has no joint limits")
    q = np.array([s["q_rad"] for s in truth])
    finite = np.isfinite(run.lower) & np.isfinite(run.upper)
    over = np.maximum(q[:, finite] - run.upper[finite], run.lower[finite] - q[:, finite])
    return max(0.0, float(over.max()))


def _fell(run, truth, tel) -> float:
    """1 if balance was lost in the window: the fall flag rose (a flag still set from an earlier
    run is not a fall), or the controller, having entered SLIDE in the window, left SLIDE, JUMP or WALK for DAMP
    (a tick error, a lost state; a script asking for DAMP after balancing would count too)."""
    seen_up = entered = False
    for a, b in zip(tel, tel[1:]):
        if not a["flags"] & TELEMETRY_FALLEN:
            seen_up = True
        if b["mode"] == Mode.SLIDE and a["mode"] != Mode.SLIDE:
            entered = True
        if (seen_up and b["flags"] & TELEMETRY_FALLEN) or (
                entered and a["mode"] in (Mode.SLIDE, Mode.JUMP, Mode.WALK) and b["mode"] == Mode.DAMP):
            return 1.0
    return 0.0


METRICS = {
    "fell": (_fell, "1 if balance was lost (a fall, or SLIDE left for DAMP), else 0"),
    "yaw_max_deg": (lambda r, t, _: _yaw_rel(t).max(), "largest base yaw from the window's start [°]"),
    "yaw_min_deg": (lambda r, t, _: _yaw_rel(t).min(), "smallest base yaw from the window's start [°]"),
    "yaw_end_deg": (lambda r, t, _: _yaw_rel(t)[-1], "base yaw at the window's end from its start [°]"),
    "yaw_rate_rms_deg_s": (lambda r, t, _: float(np.sqrt(np.mean(np.degrees(
        _yaw_frame_rates(t, np.array([s["base_angular_velocity_rad_s"] for s in t]))[:, 2]) ** 2))),
        "RMS base yaw rate [°/s]"),
    "yaw_jerk_rms_deg_s3": (lambda r, t, _: _jerk_rms(t), "RMS third derivative of the base yaw [°/s³]: "
                            "smoothness, lower is smoother"),
    "wheel_travel_m": (lambda r, t, _: _wheel_travel(t), "longer of the two wheel centres' paths [m]"),
    "track_gain_m": (lambda r, t, _: max(_track(s["wheel_contacts_m"]) for s in t) - _track(t[0]["wheel_contacts_m"]),
                     "widest wheel track (contact points) minus the track at the window's start [m]"),
    "track_end_gain_m": (lambda r, t, _: _track(t[-1]["wheel_contacts_m"]) - _track(t[0]["wheel_contacts_m"]),
                         "wheel track at the window's end minus at its start [m]"),
    "drift_m": (lambda r, t, _: float(np.linalg.norm(_midpoints(t) - _midpoints(t)[0], axis=1).max()),
                "farthest the wheel midpoint got from its start [m]"),
    "distance_m": (lambda r, t, _: float(np.linalg.norm(_midpoints(t)[-1] - _midpoints(t)[0])),
                   "straight distance the wheel midpoint moved [m]"),
    "forward_m": (lambda r, t, _: _displacement(t, 0), "wheel midpoint's displacement along the first heading [m]"),
    "lateral_m": (lambda r, t, _: _displacement(t, 1), "wheel midpoint's displacement to the left of the first heading [m]"),
    "ground_speed_m_s": (lambda r, t, _: float(np.linalg.norm(_midpoints(t)[-1] - _midpoints(t)[0]))
                         / _span_s(t),
                         "wheel midpoint's straight displacement over the window per second [m/s]: its mean speed "
                         "over the ground, whichever way (not along the heading at one instant, which a stepping "
                         "gait rocks)"),
    "lateral_speed_m_s": (lambda r, t, _: _displacement(t, 1) / _span_s(t),
                          "wheel midpoint's displacement to the left of the first heading per second [m/s]: "
                          "its mean sideways speed over the window (to the right negative)"),
    "walk_s": (lambda r, t, tel: _time_in(tel, Mode.WALK), "robot time the controller spent in WALK [s]"),
    "final_mode": (lambda r, t, tel: float(tel[-1]["mode"]) if tel else 0.0,
                   "the controller's mode at the window's end (1 DAMP, 2 STAND, 3 SLIDE, 4 WALK, 5 JUMP)"),
    "peak_tilt_deg": (lambda r, t, _: float(np.degrees(max(max(abs(s["base_rpy_rad"][0]), abs(s["base_rpy_rad"][1]))
                                                            for s in t))),
                      "largest base roll or pitch [°]"),
    "max_speed_m_s": (lambda r, t, _: max(abs(s["forward_speed_m_s"]) for s in t),
                      "largest forward speed of the wheel midpoint, either way [m/s]"),
    "max_yaw_rate_rad_s": (lambda r, t, _: max(abs(s["base_angular_velocity_rad_s"][2]) for s in t),
                           "largest base yaw rate, either way [rad/s]"),
    "limited": (lambda r, t, tel: float(any(m["flags"] & TELEMETRY_LIMITED for m in tel)),
                "1 if the controller limited the command to its drive envelope (telemetry bit 3), else 0"),
    "recovered": (lambda r, t, tel: float(any(m["flags"] & TELEMETRY_RECOVERING for m in tel)),
                  "1 if a recovery layer acted (push, sideways or curb; telemetry bit 4), else 0"),
    "min_x_m": (lambda r, t, _: float(_midpoints(t)[:, 0].min()), "smallest x of the wheel midpoint [m]"),
    "max_x_m": (lambda r, t, _: float(_midpoints(t)[:, 0].max()), "largest x of the wheel midpoint [m]"),
    "max_abs_y_m": (lambda r, t, _: float(np.abs(_midpoints(t)[:, 1]).max()), "largest |y| of the wheel midpoint [m]"),
    "path_error_m": (_path_error, "final wheel midpoint from the commanded path's end [m]"),
    "turn_radius_m": (_turn_radius, "turning radius: median |forward speed / yaw rate| while turning [m]"),
    "obstacle_contacts": (lambda r, t, _: max(s["obstacle_contacts"] for s in t), "most contact points with obstacles"),
    "joint_limit_excess_rad": (_joint_excess, "largest excursion of a joint beyond its range [rad]"),
    "roll_rms_deg": (lambda r, t, _: _rms_dev(np.degrees([s["base_rpy_rad"][0] for s in t])),
                     "RMS base roll about its mean [°]"),
    "pitch_rms_deg": (lambda r, t, _: _rms_dev(np.degrees([s["base_rpy_rad"][1] for s in t])),
                      "RMS base pitch about its mean [°]"),
    "roll_rate_rms_deg_s": (lambda r, t, _: _rate_rms(t, 0), "RMS base roll rate [°/s]"),
    "pitch_rate_rms_deg_s": (lambda r, t, _: _rate_rms(t, 1), "RMS base pitch rate [°/s]"),
    "base_z_min_m": (lambda r, t, _: min(s["base_position_m"][2] for s in t), "lowest base origin (hips) above z = 0 [m]"),
    "base_z_max_m": (lambda r, t, _: max(s["base_position_m"][2] for s in t), "highest base origin (hips) above z = 0 [m]"),
    "knee_difference_deg": (lambda r, t, _: float(np.degrees(max(abs(s["q_rad"][KNEES[0]] - s["q_rad"][KNEES[1]]) for s in t))),
                            "largest difference between the two knee angles [°]"),
    "wheel_clearance_m": (lambda r, t, _: max(min(c[2] for c in s["wheel_contacts_m"]) for s in t),
                          "highest both wheels' lowest points got above z = 0 together (flat ground) [m]"),
    "min_wheel_height_m": (lambda r, t, _: min(min(c[2] for c in s["wheel_contacts_m"]) for s in t),
                           "lowest wheel contact point height [m]"),
}


def _rate_rms(truth, axis: int) -> float:
    w = np.array([s["base_angular_velocity_rad_s"] for s in truth])
    return float(np.sqrt(np.mean(np.degrees(_yaw_frame_rates(truth, w)[:, axis]) ** 2)))


def _jerk_rms(truth) -> float:
    t = np.array([s["t_s"] for s in truth])
    rate = np.degrees(_yaw_frame_rates(truth, np.array([s["base_angular_velocity_rad_s"] for s in truth]))[:, 2])
    if len(t) < 4:
        return 0.0
    jerk = np.gradient(np.gradient(rate, t), t)
    return float(np.sqrt(np.mean(jerk ** 2)))


@dataclass(frozen=True)
class Check:
    metric: str
    min: float | None = None
    max: float | None = None
    from_t: float | None = None
    to_t: float | None = None

    def evaluate(self, run: Run) -> tuple[bool, float]:
        value = run.metric(self.metric, self.from_t, self.to_t)
        ok = (self.min is None or value >= self.min) and (self.max is None or value <= self.max)
        return ok, value

    def describe(self) -> str:
        bounds = " and ".join(([f">= {self.min:g}"] if self.min is not None else [])
                              + ([f"<= {self.max:g}"] if self.max is not None else []))
        span = "" if self.from_t is None and self.to_t is None else \
            f" over t {self.from_t if self.from_t is not None else 0:g}–{self.to_t if self.to_t is not None else 'end'} s"
        return f"{self.metric} {bounds}{span}"


def parse_checks(doc: dict, name: str = "scenario") -> tuple[Check, ...]:
    raw = doc.get("check", [])
    if not isinstance(raw, list):
        raise InvalidInputError(f"{name}: [[check]] entries expected")
    out = []
    for i, item in enumerate(raw):
        where = f"{name}: check {i + 1}"
        if not isinstance(item, dict) or item.get("metric") not in METRICS:
            raise InvalidInputError(f"{where}: 'metric' must be one of {sorted(METRICS)}")
        unknown = set(item) - {"metric", "min", "max", "from_t", "to_t"}
        if unknown:
            raise InvalidInputError(f"{where}: unknown field(s) {sorted(unknown)}")
        vals = {}
        for k in ("min", "max", "from_t", "to_t"):
            if k in item:
                v = item[k]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise InvalidInputError(f"{where}: {k} must be a finite number")
                vals[k] = float(v)
        if "min" not in vals and "max" not in vals:
            raise InvalidInputError(f"{where}: give min, max or both")
        out.append(Check(item["metric"], **vals))
    return tuple(out)


__all__ = ["Run", "Check", "METRICS", "parse_checks"]
