"""Figures: time-series panels (recordings, experiments) and the control core (the pendulum over
the squat, the scheduled gains, LQR responses).

matplotlib is imported here only (with the non-interactive Agg back end), so the rest of the
library does not need it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from whleaper.control import wip
from whleaper.control.lqr import GainSchedule, LqrWeights, forward_gain
from whleaper.control.pendulum import equivalent_pendulum
from whleaper.model.robot import RobotModel, nominal_joint_positions


@dataclass
class Series:
    """One line of a panel: ``y`` over ``t``; ``style`` a matplotlib format string ("k--"), ``kw``
    further line properties (lw, color, …)."""

    t: np.ndarray
    y: np.ndarray
    label: str | None = None
    style: str = ""
    kw: dict = field(default_factory=dict)


@dataclass
class Panel:
    """One axes of time series, with a grid and (when a series has a label) a legend.
    ``hlines``: (y, label, style) horizontal reference lines (limits)."""

    title: str
    ylabel: str
    series: list[Series]
    xlabel: str = "time [s]"
    hlines: list[tuple[float, str | None, str]] = field(default_factory=list)
    legend_fontsize: float = 8
    legend_ncol: int = 1


def draw_panel(ax, panel: Panel) -> None:
    """Draws ``panel`` on the matplotlib axes ``ax``."""
    for s in panel.series:
        ax.plot(np.asarray(s.t), np.asarray(s.y), *((s.style,) if s.style else ()), label=s.label, **s.kw)
    for y, label, style in panel.hlines:
        ax.axhline(y, label=label, **_line_style(style))
    ax.set(xlabel=panel.xlabel, ylabel=panel.ylabel, title=panel.title)
    ax.grid(alpha=0.3)
    if any(s.label for s in panel.series) or any(label for _, label, _ in panel.hlines):
        ax.legend(fontsize=panel.legend_fontsize, ncol=panel.legend_ncol)


def _line_style(fmt: str) -> dict:
    """axhline takes no format string: "k--" → color k, linestyle --."""
    out = {"lw": 1}
    for style in ("--", "-.", ":", "-"):
        if style in fmt:
            out["linestyle"] = style
            fmt = fmt.replace(style, "")
            break
    if fmt:
        out["color"] = fmt
    return out


def pyplot():
    """matplotlib's pyplot on the non-interactive Agg back end."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path


def plot_panels(path: str | Path, panels: list[Panel], ncols: int = 1, figsize: tuple[float, float] | None = None,
                title: str | None = None, sharex: bool = False, dpi: int = 110) -> Path:
    """Writes a PNG of ``panels`` (time series) in a grid of ``ncols`` columns; returns its path."""
    plt = pyplot()
    nrows = math.ceil(len(panels) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=figsize or (6.0 * ncols, 3.2 * nrows), sharex=sharex,
                             squeeze=False)
    for ax, panel in zip(axes.flat, panels):
        draw_panel(ax, panel)
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path, dpi)


def squat_poses(robot: RobotModel, n: int = 25) -> tuple[np.ndarray, list[np.ndarray]]:
    """Hip heights [m] and joint vectors of the symmetric squat, wheel under the hip."""
    knees = np.linspace(0.0, math.radians(120.0), n)
    poses = [nominal_joint_positions(robot, -k / 2, k) for k in knees]
    heights = np.array([-float(equivalent_pendulum(robot, q).axle_midpoint[2]) + robot.wheel_radius_m for q in poses])
    return heights, poses


def plot_control_core(robot: RobotModel, path: str | Path, dt: float = 1e-3, weights: LqrWeights | None = None,
                      schedule: GainSchedule | None = None) -> Path:
    """Write a three-panel PNG: pendulum vs hip height, scheduled vs exact gains, LQR responses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    weights = weights or LqrWeights()
    schedule = schedule or GainSchedule.for_robot(robot, weights, dt)
    heights, poses = squat_poses(robot)
    eps = [equivalent_pendulum(robot, q) for q in poses]
    params = [wip.WipParameters.from_pendulum(ep) for ep in eps]
    exact = np.array([forward_gain(p, weights, dt) for p in params])
    sched = np.array([schedule.lookup(p.l_p, p.I_p, p.yaw_input_gain).k_forward for p in params])

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    ax.plot(heights, [ep.l_p for ep in eps], "C0-", label="$l_p$ [m]")
    ax.plot(heights, [10 * ep.I_p for ep in eps], "C1-", label="$10\\,I_p$ [kg m²]")
    ax.plot(heights, [math.degrees(ep.tilt_offset_rad) / 10 for ep in eps], "C2-", label="tilt offset / 10 [deg]")
    ax.set_xlabel("hip height above ground [m]")
    ax.set_title(f"Equivalent pendulum over the squat ($m_p$ = {eps[0].m_p:.1f} kg)")
    ax.legend()
    ax.grid(alpha=0.3)

    ax = axes[1]
    names = ["k_x", "k_xdot", "k_theta", "k_thetadot"]
    for j in range(4):
        ax.plot(heights, -exact[:, j], f"C{j}-", label=f"{names[j]} exact")
        ax.plot(heights, -sched[:, j], f"C{j}o", ms=3)
    err = np.max(np.abs(sched - exact) / np.abs(exact))
    ax.set_xlabel("hip height above ground [m]")
    ax.set_ylabel("−K [N m per unit]")
    ax.set_title(f"LQR gains: exact (lines), schedule (dots), max error {100 * err:.2f} %")
    ax.legend(ncol=2, fontsize=8)
    ax.grid(alpha=0.3)

    ax = axes[2]
    for (label, idx), style in zip((("extended", 0), ("nominal", len(poses) // 2), ("deepest", -1)), ("-", "--", ":")):
        p = params[idx]
        k = forward_gain(p, weights, dt)
        traj = wip.simulate(p, [0.0, 0.0, 0.3, 0.0], lambda t, s, k=k: -float(k @ s), 3.0, dt, torque_limit=36.0)
        ax.plot(traj.t, np.degrees(traj.state[:, 2]), "C0" + style, label=f"θ from 0.3 rad, {label}")
        traj = wip.simulate(p, [1.0, 0.0, 0.0, 0.0], lambda t, s, k=k: -float(k @ s), 3.0, dt, torque_limit=36.0)
        ax.plot(traj.t, 100 * traj.state[:, 0], "C3" + style, label=f"x [cm] from 1 m, {label}")
    ax.axvline(3.0, color="k", lw=0.5)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("tilt [deg] / position [cm]")
    ax.set_title("LQR on the nonlinear WIP")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
