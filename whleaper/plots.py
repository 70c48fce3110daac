"""Figures of the control core: the pendulum over the squat, the scheduled gains, LQR responses.

matplotlib is imported here only (with the non-interactive Agg back end), so the rest of the
library does not need it.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from . import wip
from .lqr import GainSchedule, LqrWeights, forward_gain
from .model import RobotModel, nominal_joint_positions
from .pendulum import equivalent_pendulum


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
