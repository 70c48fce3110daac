"""The turn posture: hard turns at speed (docs/control.md, "Turning at speed").

With the legs together (track ``d``, centre of mass ``h`` over the ground) the robot tips over its
outer wheel once the sideways acceleration ``a = v ψ̇`` passes ``g (d/2) / h`` (about 2.5 m/s² for
Whleaper), and on the nominal leg gains a coupled roll–yaw sway sets in at speed well before
that (the legs' PD springs let the body roll, the roll shifts the wheels' load, the load the
yaw): the drive envelope holds the legs-together turn to 0.76 m/s². A turn asked beyond it forms
the turn posture first:

- the legs spread to ``split_m`` and the base lowers to ``height_m``: the track doubles and the
  centre of mass drops by a quarter, the tip-over threshold grows almost three times, and the
  outer wheel leans into the turn. The wheels roll apart toed out (and together toed in), by at
  most ``toe_max_rad``: at speed they cannot slide under the robot's weight, the hip roll's
  torque is short of the friction. The posture follows the split the legs have, measured from
  their angles: the toe closes the spread still to go at ``settle_s`` (within the toe's bound,
  ``0.5 split / (v tan toe_max)`` at least: 0.76 s at 2 m/s), the legs are asked at most
  ``lead_m`` past it, and the crouch follows the spread. At a standstill the posture holds where
  it is, and goes on when the robot rolls again;
- the legs' PD gains grow ``stiffness`` times (the damping ``√stiffness`` times) with the
  posture: the body no longer rolls on its legs and the sway is gone;
- once formed, the sideways acceleration allowed is ``sideways_share`` of the formed posture's
  tip-over threshold (from the robot's model at that pose), and the yaw rate rises past the
  legs-together bound at most ``yaw_accel_rad_s2`` (a faster rise tips the robot in the
  transient that the steady turn holds). Until then the legs-together bound holds.

The posture forms while the turn asked is beyond the legs-together bound and closes once it is
below ``release_share`` of it; a turn within the bound changes nothing. Pure computation on the
command and the measured leg angles.

``ControllerSettings.turn_posture`` (on; ``whleaper controller --paper-lqr`` turns it off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from whleaper.control.ik import LegIK, PoseCommand
from whleaper.control.pendulum import contact_point, equivalent_pendulum
from whleaper.control.wip import GRAVITY
from whleaper.errors import ParameterError
from whleaper.model.robot import RobotModel, nominal_joint_positions

_UP = np.array((0.0, 0.0, 1.0))  # the ground's normal, in the base frame (as the IK's targets take it)

@dataclass(frozen=True)
class TurnSettings:
    height_m: float = 0.36  # the base this low …
    split_m: float = 0.24  # … and the legs this far apart when formed
    stiffness: float = 5.0  # the legs' kp times this when formed (kd times its square root)
    sideways_share: float = 0.6  # of the formed posture's tip-over threshold
    release_share: float = 0.8  # a turn asked below this share of the legs-together bound ends it
    yaw_accel_rad_s2: float = 1.0  # the yaw rate's rise past the legs-together bound
    toe_max_rad: float = math.radians(4.5)  # the wheels toed at most this much while they roll apart or together
    settle_s: float = 0.3  # the spread still to go, closed at this time constant (within the toe's bound)
    lead_m: float = 0.01  # the legs asked at most this far past the spread they have
    formed_share: float = 0.9  # formed at this share of the spread …
    unformed_share: float = 0.75  # … and no longer below this one
    formed_tolerance: float = 0.04  # the spread within this share of its target: no toe; closed


@dataclass(frozen=True)
class TurnGeometry:
    """The formed posture's support and centre of mass, from the robot's model."""

    track_m: float  # [m] contact points apart
    com_height_m: float  # [m] centre of mass over the ground

    @classmethod
    def of_pose(cls, robot: RobotModel, pose: PoseCommand) -> TurnGeometry:
        q = nominal_joint_positions(robot)
        legs = np.concatenate([q[leg.pose_idx] for leg in robot.legs.values()])  # from the nominal bend
        for side, res in LegIK(robot, posture=legs).solve_pose(pose, q0=legs).items():
            if not res.reachable:
                raise ParameterError(f"the turn posture {pose}: the {side} leg cannot reach it "
                                     f"({res.position_error_m * 1e3:.0f} mm off)")
            q[robot.legs[side].pose_idx] = res.q
        p = equivalent_pendulum(robot, q, checked=True)
        return cls(p.wheel_track, robot.wheel_radius_m + p.l_p * p.m_p / (p.m_p + p.wheel_mass))

    def tip_m_s2(self, gravity_m_s2: float = GRAVITY) -> float:
        return gravity_m_s2 * 0.5 * self.track_m / self.com_height_m


class TurnPosture:
    """The turn posture of one controller. ``legs_together_m_s2``: the drive envelope's sideways
    bound with the legs together (the level's zero); ``geometry``: the formed posture's (None: from
    ``robot``'s model at ``settings``' height and split)."""

    def __init__(self, robot: RobotModel, legs_together_m_s2: float, settings: TurnSettings | None = None,
                 geometry: TurnGeometry | None = None):
        self.settings = s = settings or TurnSettings()
        self.geometry = geometry or TurnGeometry.of_pose(robot, PoseCommand(base_height_m=s.height_m, leg_split_m=s.split_m))
        self.a0 = legs_together_m_s2
        self.a_max = max(s.sideways_share * self.geometry.tip_m_s2(), self.a0)
        self.level = 0.0  # λ
        self.gain_scale = 1.0  # the legs' kp this tick, times the settings' (kd: its square root)
        self._yaw = 0.0  # the yaw rate allowed last tick
        self._forming = False  # the turn asked is beyond the legs-together bound (λ rises)
        self._formed = False  # and the legs are spread: the posture's bound holds
        self._pose: tuple[PoseCommand, tuple, PoseCommand] | None = None  # (asked, key, formed) of last tick
        self._fk = LegIK(robot)  # forward kinematics of the measured legs (its own: the balance's IK keeps its state)
        self._radius = robot.wheel_radius_m
        self._hips_m = abs(float(robot.hip_centers["left"][1] - robot.hip_centers["right"][1]))

    def reset(self) -> None:
        self.level, self.gain_scale, self._yaw, self._pose = 0.0, 1.0, 0.0, None
        self._forming = self._formed = False

    def sideways_max_m_s2(self) -> float:
        """The sideways acceleration the posture holds now: the legs' until it is formed."""
        return self.a_max if self._formed else self.a0

    def spread_m(self, q_legs) -> float:
        """The wheels' contact points apart at the legs' angles ``q_legs`` (both legs, base to
        wheel), beyond the hips' spacing [m]: the split the legs have."""
        left, right = (contact_point(centre, axle, _UP, self._radius)[1] for centre, axle in self._fk.forward(q_legs).values())
        return abs(float(left - right)) - self._hips_m

    def step(self, dt: float, speed_m_s: float, yaw_rate_rad_s: float, pose: PoseCommand, rolling_m_s: float,
             q_legs) -> tuple[float, PoseCommand, bool]:
        """``(yaw rate, pose, limited)`` of this tick for the turn asked (``speed_m_s``: the
        speed the turn is bounded at, ``yaw_rate_rad_s``: the yaw rate asked; ``rolling_m_s``:
        the speed the wheels roll at now; ``q_legs``: the legs' measured angles, whose
        :meth:`spread_m` it follows), ``limited`` when the yaw rate is held below the one asked."""
        s = self.settings
        v = abs(speed_m_s)
        asked = v * abs(yaw_rate_rad_s)
        if asked > self.a0:
            self._forming = True
        elif asked < s.release_share * self.a0:
            self._forming = False
        if not self._forming and self.level <= 0.0:  # legs together: nothing to measure or move
            self._yaw, self._pose = yaw_rate_rad_s, None
            return yaw_rate_rad_s, pose, False
        spread_m = self.spread_m(q_legs)
        full = max(pose.leg_split_m, s.split_m) - pose.leg_split_m  # the spread of the formed posture
        have = min(max(spread_m - pose.leg_split_m, 0.0), full) if full > 0.0 else 0.0
        target = full if self._forming else 0.0
        lv = have / full if full > 0.0 else (1.0 if self._forming else 0.0)
        # Formed: ``formed_share`` of the spread (the toe's last centimetres are slow: it closes
        # the rest at its time constant), and it stays formed (a loaded leg gives a little in the
        # turn) until the spread falls below ``unformed_share`` or the turn ends.
        if not self._forming or lv < s.unformed_share:
            self._formed = False
        elif lv >= s.formed_share:
            self._formed = True
        if self._formed:
            lv = 1.0
        elif not self._forming and lv <= s.formed_tolerance:
            lv = 0.0
        self.level = lv
        smooth = lv * lv * (3.0 - 2.0 * lv)  # the crouch starts and stops without a jolt
        self.gain_scale = 1.0 + (s.stiffness - 1.0) * (smooth if self._forming else min(1.0, 4.0 * lv))
        bound = self.a_max if self._formed else self.a0  # past the legs' bound once formed
        yaw = yaw_rate_rad_s
        if v > 1e-6 and asked > bound:
            yaw = math.copysign(bound / v, yaw_rate_rad_s)
        legs_together = self.a0 / v if v > 1e-6 else math.inf
        prev = self._yaw
        if abs(yaw) > legs_together and abs(yaw) > abs(prev) and yaw * prev >= 0.0:
            rise = max(abs(prev), legs_together) + s.yaw_accel_rad_s2 * dt
            if abs(yaw) > rise:
                yaw = math.copysign(rise, yaw)
        self._yaw = yaw
        held = abs(yaw) < abs(yaw_rate_rad_s) - 1e-9
        if lv <= 0.0 and target == 0.0:
            self._pose = None
            return yaw, pose, held
        # The wheels roll apart (toed out) or together (toed in): they cannot slide under the
        # robot's weight at speed. Each wheel's sideways speed closes half the spread still to go
        # in ``settle_s``, within |v| tan(toe_max); the legs are asked at most ``lead_m`` past the
        # spread they have, so that the hips never push the wheels against the friction.
        error = target - have
        toe = 0.0
        if abs(rolling_m_s) > 0.05 and abs(error) > s.formed_tolerance * full:
            lateral = 0.5 * error / s.settle_s
            toe = min(max(math.atan(lateral / rolling_m_s), -s.toe_max_rad), s.toe_max_rad)
        split = pose.leg_split_m + have + min(max(error, -s.lead_m), s.lead_m)
        height = pose.base_height_m + (min(pose.base_height_m, s.height_m) - pose.base_height_m) * smooth
        key = (round(split, 4), round(height, 4), round(toe, 3))  # a new pose (IK targets) only when it moved
        cached = self._pose
        if cached is not None and cached[0] is pose and cached[1] == key:
            return yaw, cached[2], held
        formed = replace(pose, base_height_m=height, leg_split_m=split, wheel_toe_rad=pose.wheel_toe_rad + toe)
        self._pose = (pose, key, formed)
        return yaw, formed, held


__all__ = ["TurnGeometry", "TurnPosture", "TurnSettings"]
