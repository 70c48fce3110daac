"""The drive envelope: the speeds and turns the balance can hold, from the robot's parameters
(docs/control.md, "The drive envelope").

- **Speed** ``|v| ≤ s_v ω_w R``: a share ``s_v`` of the wheels' top ground speed (the wheel
  joints' velocity limit ``ω_w`` times the radius ``R``). The rest is the balance's reserve: to
  catch the pendulum the wheels must run faster than the body (the LQR overshoots a speed step by
  about 20 %, and a push adds its Δv).
- **Yaw rate** ``|ψ̇| ≤ √(g / l)``: spinning at ``ψ̇`` pulls the pendulum's centre of mass,
  ``l θ`` ahead of the axle when it tilts by ``θ``, outward with ``ψ̇² l θ``; below the
  pendulum's natural frequency that pull stays under gravity's restoring share ``g θ`` and the
  forward LQR, designed for ``g``, holds it. ``l`` is the pendulum length of the tallest pose
  (the longest, the slowest).
- **Sideways acceleration** ``|v ψ̇| ≤ s_a g (d/2) / h``: turning at speed, the centrifugal
  force tips the robot over its outer wheel once ``a h > g d/2`` (``d`` the wheel track, ``h``
  the centre of mass's height over the ground); ``s_a`` is the margin kept. Spreading the legs
  (``split_m``) widens ``d`` and the envelope with it. A turn beyond it keeps its speed and
  turns at the yaw rate the envelope allows (a wider curve); with the turn posture
  (:mod:`whleaper.control.turn`) the legs spread and stiffen first and the bound grows with it.

A command beyond the envelope is limited, never silently: :meth:`DriveEnvelope.limit` says which
bound acted, and the controller flags its telemetry and tells an event.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from whleaper.control.pendulum import equivalent_pendulum
from whleaper.control.wip import GRAVITY
from whleaper.errors import UnknownJointError
from whleaper.model.robot import RobotModel, nominal_joint_positions

#: Which bound limited a command (:meth:`DriveEnvelope.limit`).
LIMITED_SPEED, LIMITED_YAW_RATE, LIMITED_SIDEWAYS = 1, 2, 4


@dataclass(frozen=True)
class DriveEnvelope:
    speed_max_m_s: float
    yaw_rate_max_rad_s: float
    track_m: float  # [m] wheel track with the legs together
    com_height_m: float  # [m] centre of mass over the ground, nominal pose
    sideways_share: float  # s_a
    gravity_m_s2: float = GRAVITY

    @classmethod
    def for_robot(cls, robot: RobotModel, speed_share: float = 0.6, sideways_share: float = 0.3) -> DriveEnvelope:
        wheels = [leg.wheel_idx for leg in robot.legs.values()]
        top = float(np.min(robot.velocity_limit_rad_s[wheels])) * robot.wheel_radius_m
        tallest = np.where(np.isfinite(robot.lower_rad) & np.isfinite(robot.upper_rad),
                           np.clip(0.0, robot.lower_rad, robot.upper_rad), 0.0)  # legs straight: the longest
        longest = equivalent_pendulum(robot, tallest, checked=True)
        nominal = equivalent_pendulum(robot, _nominal(robot), checked=True)
        mass = nominal.m_p + nominal.wheel_mass
        height = robot.wheel_radius_m + nominal.l_p * nominal.m_p / mass
        return cls(speed_share * top, math.sqrt(GRAVITY / longest.l_p), nominal.wheel_track, height, sideways_share)

    def sideways_max_m_s2(self, split_m: float = 0.0) -> float:
        """The sideways acceleration held with the legs spread by ``split_m`` [m/s²]."""
        return self.sideways_share * self.gravity_m_s2 * 0.5 * (self.track_m + max(split_m, 0.0)) / self.com_height_m

    def limit(self, speed_m_s: float, yaw_rate_rad_s: float, split_m: float = 0.0,
              sideways_m_s2: float | None = None) -> tuple[float, float, int]:
        """``(speed, yaw rate, bits)``: the command within the envelope and which bounds acted
        (``LIMITED_*``; 0: none, the command as asked). ``sideways_m_s2``: the sideways bound
        in place of the legs' (:class:`~whleaper.control.turn.TurnPosture`'s)."""
        bits = 0
        v_max, w_max = self.speed_max_m_s, self.yaw_rate_max_rad_s
        if abs(speed_m_s) > v_max:
            speed_m_s, bits = math.copysign(v_max, speed_m_s), LIMITED_SPEED
        if abs(yaw_rate_rad_s) > w_max:
            yaw_rate_rad_s, bits = math.copysign(w_max, yaw_rate_rad_s), bits | LIMITED_YAW_RATE
        a_max = self.sideways_max_m_s2(split_m) if sideways_m_s2 is None else sideways_m_s2
        if abs(speed_m_s * yaw_rate_rad_s) > a_max:
            yaw_rate_rad_s, bits = math.copysign(a_max / abs(speed_m_s), yaw_rate_rad_s), bits | LIMITED_SIDEWAYS
        return speed_m_s, yaw_rate_rad_s, bits


def _nominal(robot: RobotModel) -> np.ndarray:
    try:
        return nominal_joint_positions(robot)
    except UnknownJointError:
        finite = np.isfinite(robot.lower_rad) & np.isfinite(robot.upper_rad)
        return np.where(finite, 0.5 * (np.nan_to_num(robot.lower_rad) + np.nan_to_num(robot.upper_rad)), 0.0)


def describe(bits: int) -> str:
    names = [n for b, n in ((LIMITED_SPEED, "speed"), (LIMITED_YAW_RATE, "yaw rate"),
                            (LIMITED_SIDEWAYS, "sideways acceleration")) if bits & b]
    return ", ".join(names)


__all__ = ["DriveEnvelope", "LIMITED_SPEED", "LIMITED_YAW_RATE", "LIMITED_SIDEWAYS", "describe"]
