"""Push recovery: a second forward LQR the balance core hands over to when a disturbance throws
the robot far from the nominal LQR's linear region, and back once it is calm (docs/control.md,
"Push recovery").

The nominal gains weigh the position error heavily (``q_x = 100``): after a hard push the wheels
race back to the reference, the pendulum is thrown past the vertical the other way and the
robot falls although the wheels used a third of their torque. The recovery gains weigh the
position error ten times less and the torque ten times cheaper, with a damped tilt rate: the
wheels catch the pendulum first and the robot rolls off the push, then stops where it comes to
rest. The layer is pure computation on the tick's estimate, the same for the Python and the
compiled tick (it runs on their output):

- it engages when the forward state leaves the nominal region: speed error ``|ẋ − v|``, tilt
  error ``|θ − θ_eq|`` or tilt rate ``|θ̇|`` beyond its thresholds;
- while engaged the forward torque is ``(1 − α) u_nominal + α u_recovery``, ``α`` ramping to 1 in
  ``blend_s``;
- once all three have stayed within ``calm_fraction`` of their thresholds for ``calm_s``, the
  position reference moves to where the robot is (the robot stops there: the nominal LQR would
  drive it back the whole way it was pushed) and ``α`` ramps back to 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from whleaper.control.lqr import GainSchedule, LqrWeights


def _recovery_weights() -> LqrWeights:
    return LqrWeights(q_forward=(10.0, 10.0, 100.0, 10.0), r_forward=0.1)


@dataclass(frozen=True)
class RecoverySettings:
    weights: LqrWeights = field(default_factory=_recovery_weights)  # the recovery LQR's (forward part)
    speed_error_m_s: float = 1.0  # |ẋ − v| that engages it
    tilt_error_rad: float = 0.35  # |θ − θ_eq| that engages it
    tilt_rate_rad_s: float = 2.5  # |θ̇| that engages it
    calm_fraction: float = 0.4  # calm: all three within this fraction of their thresholds …
    calm_s: float = 0.4  # … for this long
    blend_s: float = 0.05  # α from 0 to 1 (and back) in this time


class PushRecovery:
    """The recovery layer of one :class:`~whleaper.control.core.BalanceCore` (``schedule``: its
    nominal gain schedule, whose grid the recovery schedule shares)."""

    def __init__(self, schedule: GainSchedule, settings: RecoverySettings | None = None):
        self.settings = s = settings or RecoverySettings()
        grid = schedule.l_grid, schedule.i_grid, schedule.b_grid
        self.schedule = GainSchedule(schedule.base, (float(grid[0][0]), float(grid[0][-1])),
                                     (float(grid[1][0]), float(grid[1][-1])), (float(grid[2][0]), float(grid[2][-1])),
                                     s.weights, schedule.dt, schedule.slope_rad, n_l=len(grid[0]), n_i=len(grid[1]),
                                     n_b=len(grid[2]))
        self.enabled = True  # the controller turns it off outside SLIDE (a jump's landing, a walk's stance)
        self.engaged = False  # the recovery gains are in use (α > 0 or rising)
        self.alpha = 0.0
        self.engagements = 0  # since start
        self.events: list[tuple[bool, str]] = []  # (engaged, message) for the controller to tell
        self._calm_since: float | None = None
        self._handing_back = False
        self._thresholds = (s.speed_error_m_s, s.tilt_error_rad, s.tilt_rate_rad_s)
        self._b = float(grid[2][0])  # the lookup's yaw argument (the recovery changes the forward gains only)
        self.new_x_ref: float | None = None

    @property
    def active(self) -> bool:
        return self.engaged

    def reset(self) -> None:
        self.engaged, self.alpha, self._calm_since, self._handing_back = False, 0.0, None, False

    def torque(self, t_s: float, dt: float, est, gain, reference) -> float | None:
        """The forward torque's change from the nominal LQR's this tick [N m] (None: none, the
        nominal LQR alone), and the hand-back's position reference move in :attr:`new_x_ref`."""
        self.new_x_ref = None
        if not self.enabled:
            if self.engaged:
                self.reset()
            return None
        e_v = est.x_dot_m_s - float(reference[1])
        e_th = est.theta_rad - gain.theta_eq_rad
        rate = est.theta_dot_rad_s
        v_max, th_max, w_max = self._thresholds
        s = self.settings
        if not self.engaged:
            if abs(e_v) <= v_max and abs(e_th) <= th_max and abs(rate) <= w_max:
                return None
            self.engaged, self._calm_since, self._handing_back = True, None, False
            self.engagements += 1
            self.events.append((True, f"push recovery engaged: speed error {e_v:+.2f} m/s, tilt error "
                                      f"{math.degrees(e_th):+.0f}°, tilt rate {rate:+.1f} rad/s"))
        f = s.calm_fraction
        calm = abs(e_v) <= f * v_max and abs(e_th) <= f * th_max and abs(rate) <= f * w_max
        if not self._handing_back:
            if not calm:
                self._calm_since = None
            elif self._calm_since is None:
                self._calm_since = t_s
            elif t_s - self._calm_since >= s.calm_s:
                self._handing_back = True
                self.new_x_ref = est.x_m  # stop where the robot came to rest
                self.events.append((False, f"push recovery calm: handing back to the nominal LQR at x {est.x_m:.2f} m"))
        elif not calm and (abs(e_v) > v_max or abs(e_th) > th_max or abs(rate) > w_max):
            self._handing_back = False  # thrown out again while handing back
            self._calm_since = None
        step = dt / s.blend_s
        self.alpha = max(self.alpha - step, 0.0) if self._handing_back else min(self.alpha + step, 1.0)
        if self._handing_back and self.alpha == 0.0:
            self.engaged = False
            return None
        p = est.pendulum
        k_rec = self.schedule.lookup(p.l_p, p.I_p, self._b).k_forward
        e_x = est.x_m - float(reference[0]) if self.new_x_ref is None else 0.0
        k_nom = gain.k_forward
        d0, d1, d2, d3 = (k_rec - k_nom).tolist()
        return -self.alpha * (d0 * e_x + d1 * e_v + d2 * e_th + d3 * rate)



@dataclass(frozen=True)
class ReflexSettings:
    lateral_speed_m_s: float = 0.45  # a sideways speed of the base beyond this engages the reflex …
    speed_leak_s: float = 0.2  # (the sideways acceleration integrated, leaking with this time constant)
    roll_rate_rad_s: float = 0.8  # so does a roll rate beyond this
    split_m: float = 0.24  # the legs spread this far …
    height_m: float = 0.36  # … and the base this low
    split_rate_m_s: float = 10.0  # as fast as the IK and the hips follow
    height_rate_m_s: float = 3.0
    calm_roll_rad: float = 0.05  # calm: the roll within this of the pose's …
    calm_roll_rate_rad_s: float = 0.2  # … and turning slower than this …
    calm_s: float = 0.5  # … for this long
    max_s: float = 2.0  # or, calm or not, this long after it engaged (against an obstacle it would hold on)
    return_s: float = 1.0  # back to the teleop's pose in this time (smoothstep)


class SidewaysReflex:
    """The sideways recovery: a push sideways tips the robot over one wheel (the wheels cannot
    drive under a sideways fall), so the hips widen the support under it and lower the body.

    It engages on the sideways speed the base gained (its sideways acceleration, the
    accelerometer less gravity along the heading's left, integrated with a leak: a push's Δv)
    or its roll rate; the pose then spreads the legs to ``split_m`` and lowers
    the base to ``height_m`` at ``split_rate_m_s`` and ``height_rate_m_s``, past the teleop's
    ramps. The track doubles and the centre of mass drops by a fifth: the tip-over threshold
    grows 2.5 times (docs/control.md). Calm again, the pose returns to the teleop's in
    ``return_s`` (or ``max_s`` after it engaged, calm or not). Pure computation on the state's IMU
    fields."""

    def __init__(self, settings: ReflexSettings | None = None, gravity_m_s2: float = 9.81):
        self.settings = settings or ReflexSettings()
        self.g = gravity_m_s2
        self.enabled = True
        self.phase = ""  # "", "engaged", "returning"
        self.engagements = 0
        self.events: list[tuple[bool, str]] = []  # (engaged, message) for the controller to tell
        self.lateral_speed_m_s = 0.0
        self._split = self._height = 0.0
        self._calm_since: float | None = None
        self._return_t = self._engaged_t = 0.0

    @property
    def active(self) -> bool:
        return self.phase != ""

    def reset(self) -> None:
        self.phase, self.lateral_speed_m_s, self._calm_since = "", 0.0, None

    def lateral_accel(self, quat_wxyz, accel) -> float:
        """The base's acceleration along the heading's left [m/s²]: R f − g, on the horizontal
        projection of the base's y axis."""
        w, x, y, z = quat_wxyz.tolist()
        fx, fy, fz = accel.tolist()
        r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        ax, ay = r00 * fx + r01 * fy + r02 * fz, r10 * fx + r11 * fy + r12 * fz  # world horizontal (g is along z)
        ux, uy = r01, r11  # base y in the world, horizontal part
        n = (ux * ux + uy * uy) ** 0.5
        return (ax * ux + ay * uy) / n if n > 1e-6 else 0.0

    def pose(self, t_s: float, dt: float, quat_wxyz, gyro, accel, roll_rad: float, pose, turning_m_s2: float = 0.0):
        """The pose of this tick: ``pose`` (the teleop's), or the reflex's while it acts.
        ``turning_m_s2``: the sideways acceleration of the robot's own turn (``v ψ̇``), no push."""
        if not self.enabled:
            self.reset()
            return pose
        s = self.settings
        lateral = self.lateral_accel(quat_wxyz, accel) - turning_m_s2
        rate = float(gyro[0])
        v = self.lateral_speed_m_s = (self.lateral_speed_m_s + lateral * dt) * (1.0 - dt / s.speed_leak_s)
        triggered = abs(v) > s.lateral_speed_m_s or abs(rate) > s.roll_rate_rad_s
        if triggered and self.phase != "engaged":
            if self.phase == "":
                self._split, self._height = pose.leg_split_m, pose.base_height_m
            self.phase, self._calm_since, self._engaged_t = "engaged", None, t_s
            self.engagements += 1
            self.events.append((True, f"sideways recovery engaged: sideways speed {v:+.2f} m/s, roll rate "
                                      f"{rate:+.2f} rad/s: the legs spread and the base lowers"))
        if self.phase == "":
            return pose
        if self.phase == "engaged":
            step_s, step_h = s.split_rate_m_s * dt, s.height_rate_m_s * dt
            self._split += min(max(s.split_m - self._split, -step_s), step_s)
            self._height += min(max(s.height_m - self._height, -step_h), step_h)
            calm = abs(roll_rad - pose.base_roll_rad) < s.calm_roll_rad and abs(rate) < s.calm_roll_rate_rad_s
            if not calm:
                self._calm_since = None
            elif self._calm_since is None:
                self._calm_since = t_s
            settled = self._calm_since is not None and t_s - self._calm_since >= s.calm_s
            if settled or t_s - self._engaged_t >= s.max_s:
                self.phase, self._return_t = "returning", t_s
                why = "calm" if settled else f"over after {s.max_s:g} s, calm or not"
                self.events.append((False, f"sideways recovery {why}: back to the teleop's pose"))
            return replace(pose, leg_split_m=max(pose.leg_split_m, self._split), base_height_m=min(pose.base_height_m, self._height))
        a = min((t_s - self._return_t) / s.return_s, 1.0)
        if a >= 1.0:
            self.phase = ""
            return pose
        a = a * a * (3.0 - 2.0 * a)
        reflex = replace(pose, leg_split_m=max(pose.leg_split_m, self._split), base_height_m=min(pose.base_height_m, self._height))
        return reflex.towards(pose, a)


@dataclass(frozen=True)
class CurbSettings:
    speed_drop_m_s: float = 0.2  # the speed along the command falls by this …
    window_s: float = 0.01  # … within this: the wheels are blocked
    moving_m_s: float = 0.3  # only while driving (commanded and measured) faster than this
    height_m: float = 0.34  # the base crouches this low …
    down_rate_m_s: float = 3.0  # … this fast …
    hold_s: float = 0.3  # … for this long, then rises back at the teleop's height rate
    up_rate_m_s: float = 0.3


class CurbReflex:
    """Driving into a curb: the wheels stop dead against its edge, the body pitches over them
    and the wheels' torque cannot lift the robot's weight over the edge (for a 0.05 m edge under
    0.09 m wheels it takes twice the load on the wheel pushed at its axle). The reflex crouches
    the moment the wheels are blocked: while the body drops faster than it falls, the wheels carry
    less of it, and their torque climbs the edge. Then the base rises back at the teleop's rate
    (fast, it would throw the robot off the ground).

    Blocked: the estimated speed along the commanded direction fell by ``speed_drop_m_s`` within
    ``window_s`` while driving. Pure computation on the estimate and the command."""

    def __init__(self, settings: CurbSettings | None = None, dt: float = 1e-3):
        self.settings = s = settings or CurbSettings()
        self.enabled = True
        self.engagements = 0
        self.events: list[tuple[bool, str]] = []  # (engaged, message) for the controller to tell
        self._n = max(1, int(round(s.window_s / dt)))
        self._speeds: list[float] = []
        self._since: float | None = None  # when it engaged; None: idle
        self._height = 0.0

    @property
    def active(self) -> bool:
        return self._since is not None

    def reset(self) -> None:
        self._speeds.clear()
        self._since = None

    def pose(self, t_s: float, dt: float, speed_estimate: float | None, speed_command: float, pose):
        if not self.enabled or speed_estimate is None:
            self.reset()
            return pose
        s = self.settings
        sign = 1.0 if speed_command >= 0.0 else -1.0
        along = sign * speed_estimate
        speeds = self._speeds
        speeds.append(along)
        if len(speeds) > self._n + 1:
            del speeds[0]
        if (self._since is None and len(speeds) == self._n + 1 and abs(speed_command) > s.moving_m_s
                and speeds[0] > s.moving_m_s and speeds[0] - along > s.speed_drop_m_s):
            self._since, self._height = t_s, pose.base_height_m
            self.engagements += 1
            self.events.append((True, f"curb: the wheels blocked (speed down {speeds[0] - along:.2f} m/s in "
                                      f"{s.window_s * 1e3:.0f} ms): crouching to unload them"))
        if self._since is None:
            return pose
        target = s.height_m if t_s - self._since < s.hold_s else pose.base_height_m
        h = self._height
        step = (s.down_rate_m_s if target < h else s.up_rate_m_s) * dt
        h = self._height = h + min(max(target - h, -step), step)
        if t_s - self._since >= s.hold_s and abs(h - pose.base_height_m) < 1e-6:
            self._since = None
            return pose
        return replace(pose, base_height_m=min(h, pose.base_height_m) if t_s - self._since < s.hold_s else h)


__all__ = ["CurbReflex", "CurbSettings", "PushRecovery", "RecoverySettings", "ReflexSettings", "SidewaysReflex"]
