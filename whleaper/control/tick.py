"""What crosses the balance tick's boundary: the state one tick hands the next
(:class:`TickState`) and what a tick gives the controller (:class:`CoreOutput`). Both the Python
tick (:class:`whleaper.control.core.BalanceCore`) and the compiled tick
(:mod:`whleaper.control.native`) read and write these, and import them from here, so neither
imports the other's module for them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from whleaper.control.estimation import EstimatedState, EstimatorMemory
from whleaper.control.ik import LegTargets
from whleaper.control.lqr import ScheduledGain


@dataclass(slots=True)
class CoreOutput:
    q_des: np.ndarray  # [rad] (num_joints,) leg targets (wheels: measured angle, unused)
    tau_ff: np.ndarray  # [N m] (num_joints,) gravity feed-forward on the legs, LQR torque on the wheels
    wheel_torque_nm: tuple[float, float]  # left, right, positive forward, after the effort clamp
    state: EstimatedState
    gain: ScheduledGain
    reference: np.ndarray  # [x, ẋ, θ, θ̇] reference of the forward LQR
    ik_targets: dict[str, LegTargets]


@dataclass
class TickState:
    """The state one balance tick hands the next: the one record that both the Python tick and the
    compiled tick (:mod:`whleaper.control.native`) read and write, so that either may run any tick
    and a reset, a lock or the controller's own IK steps (STAND) act on both. The IK's angles and
    axles (``LegIK.q``, ``LegIK.axles``) and its counters are the IK's own public state."""

    estimator: EstimatorMemory  # the estimator's distance, heading, last time and speed
    x_ref_m: float = 0.0  # the forward LQR's position reference (integrates the commanded speed)
    psi_ref_rad: float | None = 0.0  # the heading reference (None: the next estimate's heading)
    ik_converged: bool = False  # the IK has converged on unchanged targets: skip the QP
    refresh_targets: bool = False  # the wheels' camber moved: remake the targets before the next step


__all__ = ["CoreOutput", "TickState"]
