"""JUMP: a model-based jump from SLIDE, back to SLIDE on landing (docs/design.md §3, paper §IV).

Phases, on robot time:

1. **crouch**: the legs lower the base to ``crouch_height_m`` (smooth, ``crouch_s``) while the LQR
   keeps the balance, as in SLIDE;
2. **push**: the knees are driven to the extended pose with gains so high that their motors run at
   the torque limit (the impedance law saturates): full torque; the hips follow at their usual
   gains and the wheels roll free (a wheel torque now would pitch the robot for the whole flight);
   it ends at take-off, when the legs are nearly extended (or after ``push_max_s``);
3. **flight**: the legs pull the wheels up to the tucked pose for ``tuck_s``, then reach down to
   the landing pose; the wheels' torque holds the base's pitch at its take-off value (spinning a
   wheel one way turns the base the other);
4. **land**: touchdown is the accelerometer's specific force rising above ``touchdown_g`` (in
   flight it is near zero) once the wheels reach down, or a leg pushed shorter than it reached
   down. The balance restarts from the estimate at once (LQR on), the legs damped harder for
   ``land_s`` while the height ramps from the landing pose back to the commanded one (a stiff leg
   would throw the robot up again); then SLIDE. No touchdown within ``flight_max_s``: DAMP.

The leg poses are solved once (:class:`JumpPoses`, at the controller's start), not in the tick.
The figures (lockstep simulation): the wheels clear the ground by 0.38 m in place, the flight
lasts about 0.45 s, and at 0.5 m/s the robot leaps a 0.10 m barrier (see ``scenarios/``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from whleaper.control.ik import LegIK, PoseCommand
from whleaper.model.robot import RobotModel, nominal_joint_positions
from whleaper.modes.manoeuvres import smoothstep


class JumpPhase(enum.IntEnum):
    CROUCH = 1
    PUSH = 2
    FLIGHT = 3
    LAND = 4


@dataclass(frozen=True)
class JumpSettings:
    crouch_height_m: float = 0.38
    crouch_s: float = 0.45  # lowering (0.35 s) and a short hold
    extended_height_m: float = 0.585  # push target: 5 mm short of the straight leg
    takeoff_height_m: float = 0.555  # the legs this long: take-off
    tuck_height_m: float = 0.36  # legs pulled up in flight to this length
    landing_height_m: float = 0.46  # legs reach down to this length for the landing
    push_max_s: float = 0.30
    tuck_s: float = 0.22
    flight_max_s: float = 1.0
    land_s: float = 0.5
    land_kd_scale: float = 3.0  # leg damping × this while landing
    touchdown_g: float = 1.6  # specific force at touchdown [g]
    reach_s: float = 0.08  # after the tuck, the legs take this long to reach down (touchdown not sought)
    touchdown_compression_m: float = 0.02  # or a leg this much shorter than reached down: touchdown
    push_kp: float = 400.0  # [N m/rad] knees (the robot side's largest): saturates the motors
    push_kd: float = 0.5
    flight_kp: float = 150.0
    flight_kd: float = 3.0
    pitch_kp: float = 30.0  # [N m/rad] in flight the wheels' spin holds the base's pitch: total wheel
    pitch_kd: float = 4.0  # torque from the pitch error and rate (its reaction turns the base)


class JumpPoses:
    """Joint vectors (all joints, wheels 0) of the jump's leg poses."""

    def __init__(self, robot: RobotModel, settings: JumpSettings):
        self.robot, self.settings = robot, settings
        posture = nominal_joint_positions(robot)
        legs = list(robot.legs.values())
        ik = LegIK(robot, tuple(robot.legs), posture=np.concatenate([posture[leg.pose_idx] for leg in legs]))
        self._ik, self._leg_idx = ik, np.concatenate([leg.pose_idx for leg in legs])
        self._hips = [np.asarray(robot.hip_centers[side], float) for side in ik.sides]
        self.q: dict[str, np.ndarray] = {}
        for name, h in (("crouch", settings.crouch_height_m), ("extended", settings.extended_height_m),
                        ("tuck", settings.tuck_height_m), ("landing", settings.landing_height_m),
                        ("takeoff", settings.takeoff_height_m)):
            q = posture.copy()
            for side, res in ik.solve_pose(PoseCommand(base_height_m=h)).items():
                q[robot.legs[side].pose_idx] = res.q
            self.q[name] = q
        self.takeoff_length_m = float(self.leg_lengths(self.q["takeoff"]).min())
        self.landing_length_m = float(self.leg_lengths(self.q["landing"]).min())

    def leg_lengths(self, q: np.ndarray) -> np.ndarray:
        """Each leg's hip-centre to wheel-centre distance [m] at the joint vector ``q``."""
        centres = self._ik.forward(q[self._leg_idx])
        return np.array([float(np.linalg.norm(centres[side][0] - hip)) for side, hip in zip(self._ik.sides, self._hips)])


class Jump:
    """One jump in progress: which phase, since when, and the commands of each phase."""

    def __init__(self, poses: JumpPoses, t0: float, height_m: float):
        self.poses, self.settings = poses, poses.settings
        self.phase = JumpPhase.CROUCH
        self.t0 = self.phase_t0 = t0
        self.start_height_m = height_m
        self.takeoff_t: float | None = None
        self.touchdown_t: float | None = None
        self.pitch_ref = 0.0  # [rad] base pitch held in flight (the one before the jump)
        self.reached_down = False

    def crouch_height(self, t: float) -> float:
        u = (t - self.phase_t0) / (0.78 * self.settings.crouch_s)
        return self.start_height_m + (self.settings.crouch_height_m - self.start_height_m) * smoothstep(u)

    def advance(self, t: float, q: np.ndarray, dq: np.ndarray, accel: np.ndarray, wheel_idx) -> str | None:
        """Moves to the next phase when its condition holds; returns ``"touchdown"`` when the wheels
        meet the ground, ``"landed"`` when the landing is over, ``"timeout"`` if the flight never
        ends, else None."""
        s = self.settings
        if self.phase == JumpPhase.CROUCH and t - self.phase_t0 >= s.crouch_s:
            self.phase, self.phase_t0 = JumpPhase.PUSH, t
        elif self.phase == JumpPhase.PUSH:
            if float(np.min(self.poses.leg_lengths(q))) >= self.poses.takeoff_length_m or t - self.phase_t0 >= s.push_max_s:
                self.phase, self.phase_t0, self.takeoff_t = JumpPhase.FLIGHT, t, t

        elif self.phase == JumpPhase.FLIGHT:
            since = t - self.phase_t0
            self.reached_down = since >= s.tuck_s
            if since >= s.tuck_s + s.reach_s:
                # In flight the specific force is near zero (but the legs' own motion shakes the
                # base while they tuck and reach): touchdown is a jolt once they hang still, or a
                # leg pushed shorter than it reached down.
                compressed = float(np.min(self.poses.leg_lengths(q))) < self.poses.landing_length_m - s.touchdown_compression_m
                if compressed or float(np.linalg.norm(accel)) > s.touchdown_g * 9.81:
                    self.phase, self.phase_t0, self.touchdown_t = JumpPhase.LAND, t, t
                    return "touchdown"
            if since >= s.flight_max_s:
                return "timeout"
        elif self.phase == JumpPhase.LAND and t - self.phase_t0 >= s.land_s:
            return "landed"
        return None

    def land_height(self, t: float, commanded: float) -> float:
        """Base height while landing: from the landing pose to ``commanded``, smoothly."""
        u = (t - self.phase_t0) / self.settings.land_s
        return self.settings.landing_height_m + (commanded - self.settings.landing_height_m) * smoothstep(u)

    def flight_pose(self) -> np.ndarray:
        return self.poses.q["landing" if self.reached_down else "tuck"]


__all__ = ["Jump", "JumpPhase", "JumpPoses", "JumpSettings"]
