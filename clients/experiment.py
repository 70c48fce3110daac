"""``whleaper experiment``: the paper's DOF comparison (§IV-B), over the real processes.

    whleaper experiment                       # both experiments, CSVs and PNGs into experiments/
    whleaper experiment --only twist --out DIR

- **twist** (10 and 8 DOF): the same twist command, a ±4.5° base-yaw cycle in 0.9 s, in place.
  The 10-DOF robot makes it with its hip-yaw joints; with hip yaw locked (8 DOF) the twist is
  refused by the controller, and the 8-DOF robot does what it can: the same yaw profile by wheel
  differential. Figures: yaw reached each way, yaw back at the end, tracking error against the
  commanded profile, smoothness (RMS yaw jerk, and per degree of yaw range), wheel travel.
- **stability** (6, 8 and 10 DOF): RMS of base roll and pitch (about their means) and of their
  rates while sliding at 0.5 m/s over the obstacle course of ``scenarios/obstacle_avoidance.toml``:
  10 DOF spreads its legs with hip roll and toes the wheels with hip yaw; 8 DOF (hip yaw locked)
  spreads them with the wheels dragged sideways; 6 DOF (hip roll and yaw locked) cannot spread them
  and steers around the box (``scenarios/obstacle_detour.toml``).

Each run is a scenario played by the scripted teleop client code against a lockstep stack (so
runs are repeatable); each writes its ground-truth CSV, each experiment a figures CSV and a PNG.
- **stability, walking** (``--gait walk``): the same RMS figures while walking forward at 0.3 m/s
  (``scenarios/walk_forward.toml``, the window from 5 s to 25 s) for each configuration that has a
  walking policy in ``whleaper/policies/`` (``walk_10dof.npz``, ``walk_8dof.npz``, ``walk_6dof.npz``: one
  policy per configuration, the locks are not an input of the policy); a configuration without
  one is left out and said so, and none at all is an error.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from clients.teleop import play_recorded, with_locks, write_csv
from whleaper.analysis.scenario import Run
from whleaper.analysis.timeline import Timeline, load_timeline
from whleaper.errors import InvalidInputError
from whleaper.model.robot import load_whleaper
from whleaper.modes.manoeuvres import twist_profile
from whleaper.net.client import StackClient
from whleaper.net.processes import Stack
from whleaper.net.transport import log
from whleaper.resources import POLICIES_DIR, SCENARIOS_DIR

NAME = "experiment"
SCENARIOS = SCENARIOS_DIR
TWIST_START_S = 3.0  # when twist.toml starts its twist
STABILITY_WINDOW_S = (2.3, 12.5)  # the obstacle course: spreading/steering begins → stop
WALK_WINDOW_S = (5.0, 25.0)  # walk_forward.toml: 0.3 m/s forward
POLICIES = POLICIES_DIR
WALK_CONFIGS = {"10 DOF": ("10dof", ()), "8 DOF": ("8dof", ("hip_yaw",)), "6 DOF": ("6dof", ("hip_roll", "hip_yaw"))}


def _with_manoeuvre(timeline: Timeline, **params) -> Timeline:
    entries = tuple(replace(e, manoeuvre={**e.manoeuvre, **params}) if isinstance(e.manoeuvre, dict) else e
                    for e in timeline.entries)
    return replace(timeline, entries=entries)


def twist_runs() -> dict[str, Timeline]:
    twist = load_timeline(SCENARIOS / "twist.toml")
    return {"10 DOF": twist, "8 DOF": _with_manoeuvre(with_locks(twist, ("hip_yaw",)), by="wheels")}


def walk_stability_runs(policies: Path = POLICIES) -> dict[str, Timeline]:
    """Forward walking per DOF, for the configurations with a policy file in ``policies``."""
    walk = load_timeline(SCENARIOS / "walk_forward.toml")
    runs, missing = {}, []
    for config, (name, locks) in WALK_CONFIGS.items():
        if (policies / f"walk_{name}.npz").is_file():
            runs[config] = with_locks(walk, locks) if locks else walk
        else:
            missing.append(f"{config} (no {policies.name}/walk_{name}.npz)")
    if not runs:
        raise InvalidInputError(f"the walking stability experiment needs a walking policy in {policies}: none found")
    if missing:
        log(NAME, "walking stability: left out " + ", ".join(missing) + "; train one with python -m "
            "training.train_walk --lock …")
    return runs


def stability_runs(gait: str = "slide", policies: Path = POLICIES) -> dict[str, Timeline]:
    """The stability course per DOF for ``gait`` (``slide``: the obstacle course; ``walk``:
    :func:`walk_stability_runs`)."""
    if gait == "walk":
        return walk_stability_runs(policies)
    if gait != "slide":
        raise InvalidInputError(f"gait {gait!r}: expected slide or walk")
    course = load_timeline(SCENARIOS / "obstacle_avoidance.toml")
    return {"10 DOF": course, "8 DOF": _with_manoeuvre(with_locks(course, ("hip_yaw",)), toe=False),
            "6 DOF": load_timeline(SCENARIOS / "obstacle_detour.toml")}


def _play(client: StackClient, timeline: Timeline, limits, play=play_recorded, attempts: int = 2) -> Run:
    """The run of ``timeline``; one whose recording has a gap (this client stalled or lost a
    stream: the script was not driven as written, and its figures would describe another run) is
    played again, up to ``attempts`` in all, and said in the log."""
    for attempt in range(1, attempts + 1):
        played = play(client, timeline, client_id=7, limits=limits)
        if played.run is None:
            raise RuntimeError(f"'{timeline.name}': nothing recorded (exit {played.code})")
        if not played.gaps:
            return played.run
        gaps = ", ".join(f"no {what} for {length:.2f} s from t={start:.2f} s" for what, start, length in played.gaps)
        log(NAME, f"'{timeline.name}': the recording has gaps ({gaps})"
            + ("; playing it again" if attempt < attempts else ""))
    raise RuntimeError(f"'{timeline.name}': every one of {attempts} recordings had gaps ({gaps}): "
                       "is the stack's host overloaded, or the simulator not publishing sim/truth?")


def twist_figures(run: Run, amplitude_deg: float = 4.5, period_s: float = 0.9) -> dict[str, float]:
    t0, t1 = TWIST_START_S, TWIST_START_S + 1.0
    table = run.table()
    t = np.array(table["t_s"])
    yaw = np.array(table["yaw_deg"])
    yaw = yaw - yaw[np.searchsorted(t, t0)]
    within = (t >= t0) & (t <= t0 + period_s + 0.3)
    commanded = np.array([amplitude_deg * twist_profile((x - t0) / period_s)[0] for x in t[within]])
    reached = t[(t >= t0) & (np.abs(yaw) >= 4.0)]
    return {"yaw_max_deg": run.metric("yaw_max_deg", t0, t1), "yaw_min_deg": run.metric("yaw_min_deg", t0, t1),
            "yaw_end_deg": run.metric("yaw_end_deg", t0, t1),
            "time_to_4deg_s": float(reached[0] - t0) if len(reached) else math.nan,
            "tracking_rms_deg": float(np.sqrt(np.mean((yaw[within] - commanded) ** 2))),
            "yaw_jerk_rms_deg_s3": run.metric("yaw_jerk_rms_deg_s3", t0, t1),
            "jerk_per_degree_s3": run.metric("yaw_jerk_rms_deg_s3", t0, t1) / max(
                run.metric("yaw_max_deg", t0, t1) - run.metric("yaw_min_deg", t0, t1), 1e-6),
            "wheel_travel_m": run.metric("wheel_travel_m", t0, t0 + 2.0), "fell": run.metric("fell")}


def stability_figures(run: Run) -> dict[str, float]:
    a, b = STABILITY_WINDOW_S
    return {name: run.metric(name, a, b) for name in
            ("roll_rms_deg", "pitch_rms_deg", "roll_rate_rms_deg_s", "pitch_rate_rms_deg_s", "obstacle_contacts",
             "max_x_m", "fell")}


def walk_stability_figures(run: Run) -> dict[str, float]:
    a, b = WALK_WINDOW_S
    return {name: run.metric(name, a, b) for name in
            ("roll_rms_deg", "pitch_rms_deg", "roll_rate_rms_deg_s", "pitch_rate_rms_deg_s", "forward_m",
             "walk_s", "fell")}


def _write_figures(path: Path, figures: dict[str, dict[str, float]]) -> None:
    names = list(next(iter(figures.values())))
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["configuration", *names])
        for config, row in figures.items():
            w.writerow([config, *(f"{row[n]:.6g}" for n in names)])


def _plot_twist(path: Path, runs: dict[str, Run], figures) -> None:
    from whleaper.analysis.plots import Panel, Series, plot_panels
    xlabel = "time from the twist command [s]"
    yaw_panel = Panel("Twist: base yaw", "base yaw [°]", [], xlabel)
    rate_panel = Panel("Twist: yaw rate", "base yaw rate [°/s]", [], xlabel)
    for config, run in runs.items():
        tab = run.table()
        t = np.array(tab["t_s"]) - TWIST_START_S
        keep = (t >= -0.3) & (t <= 1.7)
        yaw = np.array(tab["yaw_deg"])
        yaw -= yaw[np.searchsorted(t, 0.0)]
        yaw_panel.series.append(Series(t[keep], yaw[keep],
                                       f"{config} (tracking RMS {figures[config]['tracking_rms_deg']:.2f}°)"))
        rate_panel.series.append(Series(t[keep], np.array(tab["yaw_rate_deg_s"])[keep], config))
    u = np.linspace(-0.3, 1.7, 400)
    yaw_panel.series.append(Series(u, [4.5 * twist_profile(x / 0.9)[0] for x in u], "commanded", "k--", {"lw": 1}))
    plot_panels(path, [yaw_panel, rate_panel], ncols=2, figsize=(11, 4))


def _plot_stability(path: Path, runs: dict[str, Run], figures, walking: bool = False) -> None:
    from whleaper.analysis.plots import Panel, Series, draw_panel, pyplot, save_figure
    fig, (ax, bx) = pyplot().subplots(1, 2, figsize=(12, 4.2))
    names = ("roll_rms_deg", "pitch_rms_deg", "roll_rate_rms_deg_s", "pitch_rate_rms_deg_s")
    labels = ("roll [°]", "pitch [°]", "roll rate [°/s]", "pitch rate [°/s]")
    configs = list(runs)
    width = 0.8 / len(configs)
    for i, config in enumerate(configs):
        ax.bar(np.arange(len(names)) + i * width, [figures[config][n] for n in names], width, label=config)
    ax.set_xticks(np.arange(len(names)) + 0.4 - width / 2, labels)
    ax.set(ylabel="RMS", title="Base stability walking forward (0.3 m/s)" if walking else
           "Base stability over the obstacle course (sliding, 0.5 m/s)")
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    a, b = WALK_WINDOW_S if walking else STABILITY_WINDOW_S
    roll = Panel("Base roll over the course", "base roll [°]", [])
    for config, run in runs.items():
        tab = run.table()
        t = np.array(tab["t_s"])
        keep = (t >= a) & (t <= b)
        roll.series.append(Series(t[keep], np.array(tab["roll_deg"])[keep], f"{config} roll"))
    draw_panel(bx, roll)
    save_figure(fig, path)


def run_experiments(out: Path, only: str | None = None, gait: str = "slide", timing: str = "lockstep",
                    policies: Path = POLICIES) -> dict:
    """Runs the experiments into ``out``; returns {experiment: {configuration: figures}}.
    ``policies``: the walking policies' directory (the controller's ``--policy-dir``)."""
    out.mkdir(parents=True, exist_ok=True)
    plans = {}
    if only in (None, "twist"):
        plans["twist"] = (twist_runs(), twist_figures, _plot_twist)
    if only in (None, "stability"):
        if gait == "walk":
            plans["stability_walk"] = (stability_runs(gait, policies), walk_stability_figures,
                                       lambda path, runs, figures: _plot_stability(path, runs, figures, walking=True))
        else:
            plans["stability"] = (stability_runs(gait), stability_figures, _plot_stability)
    robot = load_whleaper()
    limits = (robot.lower_rad, robot.upper_rad)
    results = {}
    with Stack(timing=timing, controller_args=["--policy-dir", str(policies)]) as stack, \
            StackClient(stack.robot_id, [stack.connect], telemetry=True,
                                                     truth=True) as client:
        for name, (timelines, figures_of, plot) in plans.items():
            runs, figures = {}, {}
            for config, timeline in timelines.items():
                log(NAME, f"{name}: {config} ({timeline.name})")
                run = runs[config] = _play(client, timeline, limits)
                figures[config] = figures_of(run)
                slug = config.replace(" ", "").lower()
                write_csv(out / f"{name}_{slug}.csv", run.table())
                log(NAME, f"{name} {config}: " + ", ".join(f"{k} {v:.3g}" for k, v in figures[config].items()))
            _write_figures(out / f"{name}_figures.csv", figures)
            plot(out / f"{name}.png", runs, figures)
            log(NAME, f"wrote {out / f'{name}_figures.csv'} and {out / f'{name}.png'}")
            results[name] = figures
    return results


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper experiment", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("experiments"), help="directory for the CSVs and PNGs")
    parser.add_argument("--only", choices=("twist", "stability"))
    parser.add_argument("--gait", choices=("slide", "walk"), default="slide", help="stability experiment's gait")
    parser.add_argument("--policy-dir", type=Path, default=POLICIES, help="walking policies (walk_<config>.npz)")
    args = parser.parse_args(argv)
    try:
        results = run_experiments(args.out, args.only, args.gait, policies=args.policy_dir)
    except InvalidInputError as exc:
        log(NAME, str(exc))
        return 2
    import json
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
