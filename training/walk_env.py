"""A gymnasium environment for learning to walk, over the same simulated robot as the simulator
process (:class:`whleaper.sim.world.SimWorld`: the URDF, the emulated motors' impedance law, torque
and velocity limits, the IMU and the joint locks), stepped in-process for speed.

The policy acts at 50 Hz (:data:`whleaper.walking.policy.POLICY_DT_S`) on joint-position targets about
the standing pose, the wheels' about the angle they were braked at (ankles, not drive); the physics runs at ``physics_dt`` (5 ms by default:
1 ms physics is about four times slower, and the legs' PD is stable at 5 ms).
It sees what the controller can build on the real robot (:func:`whleaper.walking.policy.observation`).

Rewards (per policy step), after the robot's paper (§III-B) and legged_gym:
large negative terms for termination (a fall: tilt beyond 50°, base low, or a link other than a
wheel on the ground) and for joint-limit violation; command tracking (forward and lateral speed,
yaw rate; also, off by default, their means over the last gait period, where a stepping base's
sway averages out); feet air time; base height; gait phase (the stance foot on the ground, the swing foot
off it, and following a half sine of 6 cm clearance); penalties on vertical speed, base rotation, roll/pitch rate, torque and action
rate, and
on a foot that rolls or slides while on the ground (which keeps the wheels from shuffling the
robot along instead of stepping).
Domain randomisation: ground and wheel friction, base mass, pushes (sudden changes of base velocity).
"""

from __future__ import annotations

import math
from collections import deque

import gymnasium as gym
import numpy as np
import pybullet

from whleaper.model.robot import load_whleaper
from whleaper.sim.world import Sensors, SimWorld
from whleaper.walking.policy import (
    ACTION_SIZE,
    COMMAND_RANGE,
    GAIT_PERIOD_S,
    OBS_SIZE,
    POLICY_DT_S,
    SWING_LIFT_M,
    LegJoints,
    WheelHeadingHold,
    WheelSpeedHold,
    check_lateral_speed,
    gait_period,
    gravity_in_base,
    joint_targets,
    observation,
    reference_offsets,
    stand_pose,
    walk_gains,
)
from whleaper.walking.policy import lateral_stride_gain as check_stride_gain  # the name is the argument's below

#: Reward weights (per policy step).
WEIGHTS = {
    "track_lin": 1.5, "track_yaw": 0.5, "air_time": 0.5, "gait": 0.2, "alive": 1.0,
    "lin_vel_z": -1.0, "ang_vel_xy": -0.05, "orientation": -5.0, "base_height": -20.0,
    "torque": -2e-5, "action_rate": -0.02, "joint_limit": -10.0, "termination": -20.0,
    "foot_slip": 0.0, "swing_height": 0.0, "track_lat": 0.0, "heading": 0.0,
    "imitation": 0.0, "track_mean": 0.0, "track_mean_yaw": 0.0,
}
#: ``track_lat`` (off by default): the lateral speed alone, on a kernel five times narrower than
#: ``track_lin``'s (0.1 m/s short of a sideways command keeps 37 % of it, against 82 % in
#: ``track_lin``, where sideways errors drown in the forward ones).
#: ``heading`` (off by default): the heading against one turned at the commanded yaw rate from
#: where the base pointed when the command was drawn (0.3 rad off keeps 17 %); the yaw-rate
#: kernel alone lets a slow turn through (0.3 rad/s off keeps 70 % of ``track_yaw``).
#: ``track_mean`` (off by default): the commanded planar velocity against the base's mean over the
#: last gait period (:func:`period_mean_velocity`), by default on ``track_lat``'s narrow kernel
#: (``mean_kernel_m_s``, :func:`mean_tracking`). A stepping
#: base sways sideways at the step rate (e.g. 0.135 m/s std about a 0.03 m/s mean): on the
#: instantaneous kernels that sway costs more than the mean speed earns
#: (its 0.03 → 0.1 m/s mean gains ``track_lat`` 10 %, halving the sway 50 %), so they teach a
#: policy to sway less, not to go sideways. Over a period the sway averages out; the forward creep
#: of a sideways gait is penalised too.
#: ``track_mean_yaw`` (off by default): the commanded yaw rate against the base's mean over the
#: last gait period, on a kernel of 0.1 rad/s (a turn of 40° in 10 s keeps 61 %). ``heading``'s
#: kernel is spent once the base is 0.5 rad off (a sideways gait that turns as it goes gets there), and
#: ``track_yaw``'s instantaneous one, wide for the gait's yaw sway, barely sees a slow turn.
#: ``imitation`` (off by default): the leg joints against the standing pose plus the reference gait
#: the step's targets were built on (0.08 rad off on each of the eight keeps 36 %): a policy that
#: cancels the reference's lift and stride with its residuals loses it.


#: the width of the swing foot's height kernel (``swing_height``) [m], by default
SWING_KERNEL_M = 0.05
#: the width of ``track_mean``'s kernel [m/s], by default (its 0.01 (m/s)² variance: a sideways gait
#: going 0.08 m/s of 0.1 keeps 96 % of the term, so the last fifth of the speed earns little)
MEAN_KERNEL_M_S = 0.1
#: the sideways commands' speed range [m/s] (``lateral_share``), either way
LATERAL_SPEED_M_S = (0.05, 0.15)
#: the ways the sideways commands go (``lateral_side``): their signs
LATERAL_SIDES = {"both": (-1.0, 1.0), "left": (1.0,), "right": (-1.0,)}


def _check_width(name: str, value, low: float, high: float, unit: str, low_open: bool = False) -> float:
    """``value`` as a float, or ValueError naming ``name`` unless within [low, high] (low excluded
    when ``low_open``): a reward kernel's width."""
    width = float(value)
    if not ((low < width) if low_open else (low <= width)) or not width <= high:
        span = f"({low:g}, {high:g}]" if low_open else f"[{low:g}, {high:g}]"
        raise ValueError(f"{name} {value}: expected a width in {span} {unit}")
    return width


def check_swing_kernel(width_m) -> float:
    """``width_m`` [m] as a float, or ValueError unless in (0, 0.2] (``swing_height``'s kernel)."""
    return _check_width("swing_kernel_m", width_m, 0.0, 0.2, "m", low_open=True)


def check_mean_kernel(width_m_s) -> float:
    """``width_m_s`` [m/s] as a float, or ValueError unless in [0.02, 0.5] (``track_mean``'s kernel)."""
    return _check_width("mean_kernel_m_s", width_m_s, 0.02, 0.5, "m/s")


def mean_tracking(command, mean_v, width_m_s: float = MEAN_KERNEL_M_S) -> float:
    """``track_mean``: exp(-|command - mean_v|² / width²), the commanded (forward, lateral) [m/s]
    against the base's mean over the last gait period."""
    err = np.asarray(command, float)[:2] - np.asarray(mean_v, float)[:2]
    return math.exp(-float(err @ err) / width_m_s ** 2)


def period_mean_velocity(positions, yaw_rad: float, dt_s: float) -> np.ndarray:
    """(forward, lateral) [m/s]: the base's mean planar velocity over ``positions`` (its (x, y)
    [m] every ``dt_s``, oldest first; zero for fewer than two), in the frame of heading ``yaw_rad``."""
    if len(positions) < 2:
        return np.zeros(2)
    d = (np.asarray(positions[-1], float) - np.asarray(positions[0], float)) / ((len(positions) - 1) * dt_s)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


class WalkEnv(gym.Env):
    """Walking on flat ground at commanded (forward, lateral, yaw rate) velocities.

    ``locked``: joint kinds held fixed (``hip_roll``, ``hip_yaw``: the 8- and 6-DOF robots);
    ``command``: a fixed command, else one drawn every ``command_every_s`` from
    :data:`whleaper.walking.policy.COMMAND_RANGE` (a fifth of them zero: standing still, stepping);
    ``randomize``: friction, mass and pushes; ``episode_s``: the time limit; ``weights``: reward
    weights other than :data:`WEIGHTS`'s; ``reference_lift_m``: the reference gait's swing-foot
    lift the actions are residuals about (:func:`whleaper.walking.policy.reference_offsets`; 0: none),
    ``reference_stride``: whether the reference also strides with the command; ``lateral_share``:
    the share of the drawn commands that are pure sideways walking (``lateral_speed_m_s``, by
    default 0.05-0.15 m/s, either way, no forward speed, no turning), a curriculum for the sideways gait;
    ``lateral_side``: ``both`` ways (the default), or only ``left`` or ``right`` (a policy for the
    controller to run on the robot's mirror image the other way: ``mirrored_side``); ``leg_gains``: ``leg_kp``,
    ``leg_kd`` (hip roll, yaw, pitch, knee) other than :data:`whleaper.walking.policy.WALK_KP`'s; ``lateral_yaw_rad_s``: those
    commands also turn, at a yaw rate drawn within ± this (the policy cannot see its heading, only
    its yaw rate: a heading hold outside it needs a policy that follows a yaw-rate command);
    ``wheel_heading_hold``: the heading held by the wheels outside the policy
    (:class:`whleaper.walking.policy.WheelHeadingHold`, from each drawn command's start, turned at its yaw
    rate), as the controller holds it for a policy trained so (``wheel_heading_hold`` in its metadata);
    ``wheel_speed_hold``: the forward speed held by the wheels too (:class:`whleaper.walking.policy.WheelSpeedHold`
    on :class:`whleaper.walking.walker.LegOdometry`'s speed, from each command's start); ``lateral_stride_gain``:
    the reference's sideways stride scaled by this (:func:`whleaper.walking.policy.reference_offsets`);
    ``swing_kernel_m``: the width of ``swing_height``'s kernel [m] (the default 5 cm pays a wheel
    left on the ground 53 % of the term at the top of a 4 cm swing; 2 cm pays it 2 %);
    ``mean_kernel_m_s``: the width of ``track_mean``'s kernel [m/s] (:func:`mean_tracking`; the default
    0.1 keeps 96 % of it at 0.08 m/s of 0.1, 0.05 keeps 85 %); ``gait_period_s``: the gait clock's
    period [s] (:func:`whleaper.walking.policy.gait_period`; the phase, the reference, the gait and swing
    rewards, the period the mean speeds are taken over, and the air time a swing must pass,
    0.25 s at 0.6 s, scaled with it)."""

    metadata = {"render_modes": []}

    def __init__(self, seed: int = 0, locked=(), physics_dt: float = 0.005, randomize: bool = True,
                 command=None, command_every_s: float = 5.0, episode_s: float = 20.0, weights: dict | None = None,
                 reference_lift_m: float = 0.0, reference_stride: bool = False, lateral_share: float = 0.0,
                 lateral_yaw_rad_s: float = 0.0, leg_gains: dict | None = None, wheel_heading_hold: bool = False,
                 wheel_speed_hold: bool = False, lateral_speed_m_s: tuple[float, float] = LATERAL_SPEED_M_S,
                 lateral_side: str = "both", lateral_stride_gain: float = 1.0, swing_kernel_m: float = SWING_KERNEL_M,
                 mean_kernel_m_s: float = MEAN_KERNEL_M_S, gait_period_s: float = GAIT_PERIOD_S):
        self.weights = {**WEIGHTS, **(weights or {})}
        self.period_s = gait_period({"gait_period_s": gait_period_s})
        self.swing_kernel_m = check_swing_kernel(swing_kernel_m)
        self.mean_kernel_m_s = check_mean_kernel(mean_kernel_m_s)
        if lateral_side not in LATERAL_SIDES:
            raise ValueError(f"lateral_side {lateral_side!r}: expected one of {sorted(LATERAL_SIDES)}")
        self._lateral_signs = LATERAL_SIDES[lateral_side]
        if not 0.0 <= lateral_share <= 1.0:
            raise ValueError(f"lateral_share {lateral_share}: expected a share in [0, 1]")
        self.lateral_speed_m_s = check_lateral_speed(lateral_speed_m_s)
        self.lateral_share = float(lateral_share)
        self.lateral_yaw_rad_s = float(lateral_yaw_rad_s)
        self.reference_lift_m = float(reference_lift_m)
        self.reference_stride = bool(reference_stride)
        self.lateral_stride_gain = check_stride_gain({"lateral_stride_gain": lateral_stride_gain})
        self.robot = load_whleaper()
        self.world = SimWorld(self.robot, dt=physics_dt, seed=seed)
        self.substeps = max(1, round(POLICY_DT_S / physics_dt))
        self.joints = LegJoints.for_robot(self.robot)
        self.q_stand = stand_pose(self.robot)
        self.kp, self.kd = walk_gains(self.robot, self.joints, leg_gains)
        self.heading_hold = WheelHeadingHold(self.robot) if wheel_heading_hold else None
        self.speed_hold = WheelSpeedHold(self.robot) if wheel_speed_hold else None
        if self.speed_hold is not None:
            from whleaper.walking.walker import LegOdometry
            self.odometry = LegOdometry(self.robot)
        self.lower, self.upper = self.world.limits.lower_rad, self.world.limits.upper_rad
        span = self.upper - self.lower
        finite = np.isfinite(span)
        self.soft_lower = np.where(finite, self.lower + 0.05 * np.where(finite, span, 0), -np.inf)
        self.soft_upper = np.where(finite, self.upper - 0.05 * np.where(finite, span, 0), np.inf)
        self.locked = tuple(locked)
        self.fixed_command = None if command is None else np.asarray(command, float)
        self.command_every = int(round(command_every_s / POLICY_DT_S))
        self.max_steps = int(round(episode_s / POLICY_DT_S))
        self.randomize = randomize
        self.rng = np.random.default_rng(seed)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_SIZE,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_SIZE,), np.float32)
        c, body = self.world.client, self.world.body
        self._base_mass = pybullet.getDynamicsInfo(body, -1, physicsClientId=c)[0]
        self._wheel_links = set(self.world.wheel_links)
        self._zero = np.zeros(self.robot.num_joints)
        self.reward_terms: dict[str, float] = {}

    # --- gymnasium ----------------------------------------------------------------------------

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        w, c, rng = self.world, self.world.client, self.rng
        if self.randomize:
            friction = float(rng.uniform(0.6, 1.2))
            for link in w.wheel_links:
                pybullet.changeDynamics(w.body, link, lateralFriction=friction, physicsClientId=c)
            pybullet.changeDynamics(w.ground, -1, lateralFriction=float(rng.uniform(0.6, 1.2)), physicsClientId=c)
            pybullet.changeDynamics(w.body, -1, mass=self._base_mass + float(rng.uniform(-1.0, 1.0)), physicsClientId=c)
        q0 = self.q_stand.copy()
        if self.randomize:
            q0[self.joints.legs] += rng.uniform(-0.05, 0.05, len(self.joints.legs))
        w.reset(q=q0, hold=False)
        w.lock(list(self.locked))
        self.wheel_hold = np.array([s[0] for s in pybullet.getJointStates(w.body, [w.idx[i] for i in self.joints.wheels],
                                                                          physicsClientId=c)])
        self.t_steps = 0
        self.phase_t = float(rng.uniform(0, self.period_s)) if self.randomize else 0.0
        self.last_action = np.zeros(ACTION_SIZE)
        self.air_time = np.zeros(2)
        self.in_contact = np.ones(2, bool)
        self.command = self._draw_command()
        self.heading_ref: float | None = None  # set from the base's heading at the first reward
        self.positions = deque(maxlen=round(self.period_s / POLICY_DT_S) + 1)  # the base's (x, y), a gait period
        self.headings = deque(maxlen=self.positions.maxlen)  # and its heading, unwrapped
        self._reset_holds()
        self.next_push = self._draw_push_step()
        self.h0 = self._base_height()
        self.sensors = w.read()
        return self._obs().astype(np.float32), {}

    def step(self, action):
        w, c = self.world, self.world.client
        action = np.clip(np.asarray(action, float), -1.0, 1.0)
        if self.heading_hold is not None:  # the observation saw the brake angles before this step's
            self.wheel_hold = self.wheel_hold + self.heading_hold.update(self.sensors.quat_wxyz, self.command[2],
                                                                         POLICY_DT_S)
        if self.speed_hold is not None:
            sensed = self.sensors
            v = self.odometry.update(sensed.quat_wxyz, sensed.gyro, sensed.q, sensed.dq)
            if self.odometry.full:
                self.wheel_hold = self.wheel_hold + self.speed_hold.update(float(v[0]), self.command[0], POLICY_DT_S)
        self.reference = reference_offsets(self.joints, self.phase_t, self.reference_lift_m,
                                           self.command if self.reference_stride else None, self.lateral_stride_gain,
                                           self.period_s)
        q_des = joint_targets(self.joints, self.q_stand, self.wheel_hold, self.lower, self.upper, action, self.reference)
        command = (q_des, self._zero, self.kp, self.kd, self._zero)
        tau_sq = 0.0
        for _ in range(self.substeps):
            states = pybullet.getJointStates(w.body, w.idx, physicsClientId=c)
            q = np.array([s[0] for s in states])
            dq = np.array([s[1] for s in states])
            w.step(Sensors(None, None, None, q, dq), command)
            tau_sq += float(w.applied_tau @ w.applied_tau)
        self.t_steps += 1
        self.phase_t += POLICY_DT_S
        if self.randomize and self.t_steps == self.next_push:
            lin, ang = pybullet.getBaseVelocity(w.body, physicsClientId=c)
            kick = self.rng.uniform(-0.3, 0.3, 2)
            pybullet.resetBaseVelocity(w.body, [lin[0] + kick[0], lin[1] + kick[1], lin[2]], ang, physicsClientId=c)
            self.next_push = self.t_steps + self._draw_push_step()
        if self.fixed_command is None and self.t_steps % self.command_every == 0:
            self.command = self._draw_command()
            self.heading_ref = None
            self._reset_holds()
        self.sensors = w.read()
        reward, fallen = self._reward(action, tau_sq / self.substeps)
        self.last_action = action
        truncated = self.t_steps >= self.max_steps
        return self._obs().astype(np.float32), reward, fallen, truncated and not fallen, {"fallen": fallen}

    def close(self):
        self.world.close()

    def set_weights(self, weights: dict) -> None:
        """Reward weights from now on: :data:`WEIGHTS` updated with ``weights`` (a curriculum stage)."""
        self.weights = {**WEIGHTS, **weights}

    def set_stage(self, weights: dict, reference_lift_m: float, reference_stride: bool = False) -> None:
        """A curriculum stage: reward weights (as :meth:`set_weights`) and the reference gait."""
        self.set_weights(weights)
        self.reference_lift_m = float(reference_lift_m)
        self.reference_stride = bool(reference_stride)

    # --- pieces -------------------------------------------------------------------------------

    def _reset_holds(self) -> None:
        """The wheels' holds start afresh (a new command, a new episode)."""
        if self.heading_hold is not None:
            self.heading_hold.reset()
        if self.speed_hold is not None:
            self.speed_hold.reset()
            self.odometry.reset()

    def _draw_command(self) -> np.ndarray:
        if self.fixed_command is not None:
            return self.fixed_command.copy()
        if self.rng.random() < 0.2:
            return np.zeros(3)
        if self.lateral_share > 0.0 and "hip_roll" not in self.locked and self.rng.random() < self.lateral_share:
            yaw = self.rng.uniform(-self.lateral_yaw_rad_s, self.lateral_yaw_rad_s) if self.lateral_yaw_rad_s else 0.0
            return np.array([0.0, self.rng.choice(self._lateral_signs) * self.rng.uniform(*self.lateral_speed_m_s), yaw])
        cmd = self.rng.uniform(COMMAND_RANGE[:, 0], COMMAND_RANGE[:, 1])
        if "hip_roll" in self.locked:
            cmd[1] = 0.0  # lateral walking needs hip roll
        return cmd

    def _draw_push_step(self) -> int:
        return int(self.rng.integers(150, 300))  # every 3-6 s

    def _base_height(self) -> float:
        pos, _ = pybullet.getBasePositionAndOrientation(self.world.body, physicsClientId=self.world.client)
        return float(pos[2])

    def _obs(self) -> np.ndarray:
        s = self.sensors
        return observation(self.joints, self.q_stand, self.wheel_hold, s.quat_wxyz, s.gyro, s.q, s.dq, self.last_action,
                           self.command, self.phase_t, self.period_s)

    def _reward(self, action: np.ndarray, tau_sq: float) -> tuple[float, bool]:
        w, c, s = self.world, self.world.client, self.sensors
        pos, orn = pybullet.getBasePositionAndOrientation(w.body, physicsClientId=c)
        lin, ang = pybullet.getBaseVelocity(w.body, physicsClientId=c)
        yaw = pybullet.getEulerFromQuaternion(orn)[2]
        cy, sy = math.cos(yaw), math.sin(yaw)
        v_fwd, v_lat = cy * lin[0] + sy * lin[1], -sy * lin[0] + cy * lin[1]
        g = gravity_in_base(s.quat_wxyz)
        contacts = pybullet.getContactPoints(w.body, w.ground, physicsClientId=c)
        links = {p[3] for p in contacts if p[8] <= 1e-3}  # touching (Bullet also reports points up to 2 cm apart)
        foot = np.array([w.wheel_links[0] in links, w.wheel_links[1] in links])
        other = bool(links - self._wheel_links)
        slip = 0.0  # a foot on the ground should stand: its wheel centre's horizontal speed
        if self.weights["foot_slip"]:
            for on, link in zip(foot, w.wheel_links):
                if on:
                    v = pybullet.getLinkState(w.body, link, computeLinkVelocity=1, physicsClientId=c)[6]
                    slip += v[0] ** 2 + v[1] ** 2
        fallen = other or g[2] > -math.cos(math.radians(50)) or pos[2] < 0.6 * self.h0
        cmd = self.command
        self.heading_ref = (yaw if self.heading_ref is None else self.heading_ref) + cmd[2] * POLICY_DT_S
        heading_error = math.remainder(yaw - self.heading_ref, 2.0 * math.pi)
        moving = float(np.linalg.norm(cmd) > 0.05)
        self.positions.append(pos[:2])
        mean_v = period_mean_velocity(self.positions, yaw, POLICY_DT_S)
        self.headings.append(yaw if not self.headings else
                             self.headings[-1] + math.remainder(yaw - self.headings[-1], 2.0 * math.pi))
        mean_yaw_rate = (self.headings[-1] - self.headings[0]) / (max(1, len(self.headings) - 1) * POLICY_DT_S)
        # Feet air time: on touch-down, the time in the air less 0.25 s at the 0.6 s period (short
        # shuffles cost).
        first = foot & ~self.in_contact
        self.air_time += POLICY_DT_S
        air = float(np.sum((self.air_time - 0.25 * self.period_s / GAIT_PERIOD_S) * first)) * moving
        self.air_time[foot] = 0.0
        self.in_contact = foot
        # Gait: the left foot stands in the first half period, the right in the second.
        left_stance = math.sin(2 * math.pi * self.phase_t / self.period_s) >= 0.0
        expected = np.array([left_stance, not left_stance])
        gait = float(np.mean(foot == expected))
        swing_height = 0.0  # the swing foot's wheel off the ground as a half sine of the lift
        if self.weights["swing_height"]:
            swing = 1 if left_stance else 0
            z = pybullet.getLinkState(w.body, w.wheel_links[swing], physicsClientId=c)[0][2] - self.robot.wheel_radius_m
            lift = self.reference_lift_m or SWING_LIFT_M  # the reference's own lift where there is one
            ref = lift * abs(math.sin(2 * math.pi * self.phase_t / self.period_s))
            swing_height = math.exp(-((z - ref) / self.swing_kernel_m) ** 2)
        q = s.q
        legs = self.joints.legs
        off_reference = float(np.sum((q[legs] - self.q_stand[legs] - self.reference) ** 2))
        excess = float(np.sum(np.maximum(self.soft_lower - q, 0) + np.maximum(q - self.soft_upper, 0)))
        terms = {
            "track_lin": math.exp(-((cmd[0] - v_fwd) ** 2 + (cmd[1] - v_lat) ** 2) / 0.05),
            "track_yaw": math.exp(-(cmd[2] - ang[2]) ** 2 / 0.25),
            "track_lat": math.exp(-(cmd[1] - v_lat) ** 2 / 0.01),
            "heading": math.exp(-heading_error ** 2 / 0.05),
            "imitation": math.exp(-off_reference / 0.05),
            "track_mean": mean_tracking(cmd, mean_v, self.mean_kernel_m_s),
            "track_mean_yaw": math.exp(-(cmd[2] - mean_yaw_rate) ** 2 / 0.01),
            "air_time": air, "gait": gait, "alive": 1.0,
            "lin_vel_z": lin[2] ** 2, "ang_vel_xy": ang[0] ** 2 + ang[1] ** 2,
            "orientation": g[0] ** 2 + g[1] ** 2, "base_height": (pos[2] - self.h0) ** 2,
            "torque": tau_sq, "action_rate": float(np.sum((action - self.last_action) ** 2)),
            "joint_limit": excess, "termination": float(fallen), "foot_slip": slip, "swing_height": swing_height,
        }
        self.reward_terms = terms
        return float(sum(self.weights[k] * v for k, v in terms.items())), fallen


def monitored_env(seed: int, locked=(), physics_dt: float = 0.005, weights: dict | None = None,
                  reference_lift_m: float = 0.0, lateral_share: float = 0.0, lateral_yaw_rad_s: float = 0.0,
                  leg_gains: dict | None = None, wheel_heading_hold: bool = False, wheel_speed_hold: bool = False,
                  lateral_speed_m_s: tuple[float, float] = LATERAL_SPEED_M_S, lateral_side: str = "both",
                  lateral_stride_gain: float = 1.0, swing_kernel_m: float = SWING_KERNEL_M,
                  mean_kernel_m_s: float = MEAN_KERNEL_M_S, gait_period_s: float = GAIT_PERIOD_S):
    """A :class:`WalkEnv` under stable-baselines3's episode monitor (what training steps)."""
    from stable_baselines3.common.monitor import Monitor
    return Monitor(WalkEnv(seed=seed, locked=locked, physics_dt=physics_dt, weights=weights,
                           reference_lift_m=reference_lift_m, lateral_share=lateral_share,
                           lateral_yaw_rad_s=lateral_yaw_rad_s, leg_gains=leg_gains,
                           wheel_heading_hold=wheel_heading_hold, wheel_speed_hold=wheel_speed_hold,
                           lateral_speed_m_s=lateral_speed_m_s, lateral_side=lateral_side,
                           lateral_stride_gain=lateral_stride_gain, swing_kernel_m=swing_kernel_m,
                           mean_kernel_m_s=mean_kernel_m_s, gait_period_s=gait_period_s))
