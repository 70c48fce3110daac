"""The controller's logic, without any transport: one :class:`Controller` answers each decoded
state with a motor command, runs the mode machine and keeps the counters its telemetry reports.

Modes (docs/design.md §3)::

    DAMP ──stand──▶ STAND ──slide──▶ SLIDE
      ▲               │  ◀──stand──    │
      └──damp, emergency stop, fall, stale state, tick error (from any mode)

- DAMP is the start state and the safe state: the command is sent with ``enable`` cleared, and the
  robot side damps every motor (kp = 0, kd > 0, tau = 0).
- STAND position-controls the legs to the teleop pose (targets move at most ``stand_joint_rate``
  from the pose STAND began in), the wheels damped. Whleaper cannot stand still on its wheels by
  itself: STAND is for a robot on its support (the simulator's ``hold``), or a short transient.
- SLIDE balances with :class:`~whleaper.control.core.BalanceCore` (estimate → pendulum → scheduled LQR →
  leg IK → gravity feed-forward) and drives with the teleop speeds.
- JUMP (from SLIDE only, :mod:`whleaper.modes.jump`): crouch, push at full torque, tuck and reach down in
  flight, land, back to SLIDE.
- WALK (from SLIDE only, :mod:`whleaper.walking.walker`): to the walking stance at standstill under the LQR,
  wheels braked, then the trained policy at 50 Hz on the teleop's forward and lateral speed and yaw
  rate; a SLIDE request walks back (the policy stands, the stance, the LQR, which starts at the
  height and roll the legs are in, moves to the teleop's pose over ``walk_return_s`` and ramps the
  speeds from zero at their rate limits). Refused with a reason when the controller has no policy
  for the robot's joint locks.
- In SLIDE a manoeuvre (:mod:`whleaper.modes.manoeuvres`) may run: its offsets are added to the teleop
  command, clamped to the teleop ranges; leaving SLIDE drops it. :meth:`Controller.lock` plans the
  legs without locked joint kinds (a 6- or 8-DOF robot), and manoeuvres that need them are refused.
- An emergency stop (any teleop client, or the mode RPC) latches DAMP; only ``clear_estop`` from
  the control holder or the mode RPC clears it, and the controller stays in DAMP.

Every input is decoded and checked before it gets here; errors inside a tick are caught, counted,
and answered with DAMP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from whleaper.control.core import BalanceCore, CoreOutput
from whleaper.control.envelope import LIMITED_SIDEWAYS, DriveEnvelope, describe
from whleaper.control.ik import LegIK, PoseCommand
from whleaper.control.lqr import GainSchedule
from whleaper.control.recovery import CurbReflex, SidewaysReflex
from whleaper.control.turn import TurnPosture
from whleaper.errors import InvalidInputError
from whleaper.model.robot import RobotModel
from whleaper.modes.jump import Jump, JumpPhase, JumpPoses, JumpSettings
from whleaper.modes.manoeuvres import Manoeuvre, ManoeuvreRunner
from whleaper.modes.teleop import TeleopFilter, TeleopLimits
from whleaper.rotations import roll_pitch_of
from whleaper.walking.policy import MlpPolicy, policy_key, robot_config
from whleaper.walking.walker import Walker, WalkPhase, WalkSettings, stance_pose
from whleaper.wire.messages import (
    STATE_SUPPORTED,
    TELEMETRY,
    TELEMETRY_ESTOP,
    TELEMETRY_FALLEN,
    TELEMETRY_LIMITED,
    TELEMETRY_RECOVERING,
    TELEMETRY_TELEOP_TIMEOUT,
    Limit,
    Mode,
    State,
    Teleop,
)


def _default_kp() -> dict[str, float]:
    return {"hip_roll": 80.0, "hip_yaw": 40.0, "hip_pitch": 80.0, "knee": 120.0}


def _default_kd() -> dict[str, float]:
    return {"hip_roll": 1.5, "hip_yaw": 0.8, "hip_pitch": 2.0, "knee": 2.5}


@dataclass(frozen=True)
class ControllerSettings:
    dt: float = 1e-3  # [s] control period (the robot side's tick)
    leg_kp: dict[str, float] = field(default_factory=_default_kp)  # [N m/rad] per joint kind
    leg_kd: dict[str, float] = field(default_factory=_default_kd)  # [N m s/rad]
    stand_wheel_kd: float = 0.3  # [N m s/rad] wheels in STAND
    stand_joint_rate: float = 1.0  # [rad/s] leg targets move at most this fast in STAND
    fall_tilt_rad: float = 0.6  # pendulum tilt (from its equilibrium) or base roll beyond which SLIDE falls
    max_state_gap_s: float = 0.05  # robot-time gap between states that invalidates the estimate
    telemetry_period_s: float = 0.01
    walk_return_s: float = 1.0  # [s] after WALK, SLIDE's pose from the legs' measured one to the teleop's
    limits: TeleopLimits = field(default_factory=TeleopLimits)
    drive_envelope: bool = True  # speed and yaw rate within the robot's (whleaper.control.envelope), not limits'
    push_recovery: bool = True  # the balance core's recovery layer (whleaper.control.recovery)
    turn_posture: bool = True  # hard turns spread, lower and stiffen the legs first (whleaper.control.turn; with the envelope)
    jump: JumpSettings = field(default_factory=JumpSettings)
    walk: WalkSettings = field(default_factory=WalkSettings)


@dataclass(slots=True)
class MotorCommand:
    enable: bool
    q_des: np.ndarray
    dq_des: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff: np.ndarray


class Controller:
    def __init__(self, robot: RobotModel, settings: ControllerSettings | None = None,
                 schedule: GainSchedule | None = None, walk_policies: dict[str, MlpPolicy] | None = None):
        """``walk_policies``: the walking policies by robot configuration (``10dof``, ``8dof``:
        hip yaw locked, ``6dof``: hip roll and yaw locked), a configuration's sideways policy
        under ``<config>/sideways`` (:func:`whleaper.walking.policy.policy_key`)."""
        self.robot, self.settings = robot, settings or ControllerSettings()
        self.walk_policies = dict(walk_policies or {})
        self.walker: Walker | None = None
        # Set up once (an IK problem), not in the tick that accepts a WALK request.
        self._walk_stance = stance_pose(robot) if self.walk_policies else None
        self._legs_fk = LegIK(robot) if self.walk_policies else None  # the measured pose at the hand-back
        self._return: tuple[float, PoseCommand] | None = None  # (start time, pose) of SLIDE after WALK
        s = self.settings
        self.core = BalanceCore(robot, schedule=schedule, dt=s.dt, recovery=s.push_recovery)
        self.envelope = DriveEnvelope.for_robot(robot) if s.drive_envelope else None
        self.turn = TurnPosture(robot, self.envelope.sideways_max_m_s2()) if self.envelope is not None and s.turn_posture else None
        self._turn_free = True  # hip roll and hip yaw unlocked (the turn posture needs both)
        self.reflex = SidewaysReflex() if s.push_recovery else None  # the sideways push recovery
        self.curb = CurbReflex(dt=s.dt) if s.push_recovery else None  # the crouch at a curb
        self._recovery_layers = tuple(x for x in (self.core.recovery, self.reflex, self.curb) if x is not None)
        self.teleop = TeleopFilter(self._limits(s.limits))
        self.limited = 0  # the envelope's bounds acting on the holder's command this tick (LIMITED_* bits)
        n = robot.num_joints
        self._zeros = np.zeros(n)
        self._leg_idx = self.core._leg_idx
        self._wheel_idx = np.array([leg.wheel_idx for leg in robot.legs.values()])
        kinds = [name.split("_", 1)[1] if name.split("_", 1)[0] in robot.legs else name for name in robot.joint_names]
        self._kp = np.array([s.leg_kp.get(k, 0.0) for k in kinds])
        self._kd = np.array([s.leg_kd.get(k, 0.0) for k in kinds])
        self._kp[self._wheel_idx] = 0.0
        self._kd_slide = self._kd.copy()
        self._kd_slide[self._wheel_idx] = 0.0
        self._kd_stand = self._kd.copy()
        self._kd_stand[self._wheel_idx] = s.stand_wheel_kd
        self.mode = Mode.DAMP
        self.estop = False
        self.fallen = False
        self.events: list[dict] = []  # drained by the service
        self.t_s: float | None = None  # robot time of the last state
        self.state_seq = 0
        self.last: CoreOutput | None = None
        self.counters = {"states": 0, "decode_errors": 0, "stale_states": 0, "tick_errors": 0, "overruns": 0}
        self._stand_q: np.ndarray | None = None
        self._next_telemetry = 0.0
        self._compute_us: list[float] = []
        self._telemetry_seq = 0
        self._last_tau = np.zeros(n)
        self._q_last: np.ndarray | None = None
        self.manoeuvre = ManoeuvreRunner()
        self._command = dict(self.teleop.values)  # the command of the last tick, manoeuvre included
        self._pose = self.teleop.pose
        self._toe_limit = math.radians(5.0)
        self._jump_poses = JumpPoses(robot, s.jump)
        self.jump: Jump | None = None
        self.jumps = 0  # landed jumps
        self._pitch_knee = np.array([k in ("hip_pitch", "knee") for k in kinds])
        self._knee = np.array([k == "knee" for k in kinds])
        self._twist_inertia = _twist_inertia(robot)
        hips = robot.hip_centers
        self._track = abs(float(hips["left"][1] - hips["right"][1]))  # [kg m²] what the hip-yaw joints turn in a twist

    def _limits(self, limits: TeleopLimits) -> TeleopLimits:
        """``limits`` with the speed and yaw-rate ranges of the drive envelope."""
        env = self.envelope
        if env is None:
            return limits
        fields = dict(limits.fields)
        for name, bound in (("speed_m_s", env.speed_max_m_s), ("yaw_rate_rad_s", env.yaw_rate_max_rad_s)):
            fields[name] = Limit(-bound, bound, fields[name].rate)
        return replace(limits, fields=fields)

    # --- configuration and manoeuvres ---------------------------------------------------------

    @property
    def locked(self) -> tuple[str, ...]:
        return self.core.locked

    def lock(self, kinds) -> tuple[str, ...]:
        """Plans without the joint kinds ``kinds`` from now on (see :meth:`BalanceCore.lock`).
        Only in DAMP or STAND: the legs' plan would change under a balancing, walking or jumping
        robot otherwise."""
        if self.mode not in (Mode.DAMP, Mode.STAND):
            raise InvalidInputError(f"lock: only in DAMP or STAND, not while balancing, walking or jumping (the "
                                    f"controller is in {self.mode.name}; go to STAND or DAMP first)")
        kinds = self.core.lock(kinds)
        self._event("lock", f"joints locked: {', '.join(kinds) or 'none'}", locked=list(kinds))
        # The turn posture spreads the legs by hip roll and rolls the wheels apart by hip yaw:
        # without either, the envelope's legs-together bound holds.
        self._turn_free = not {"hip_roll", "hip_yaw"} & set(kinds)
        if self.turn is not None:
            self.turn.reset()
        return kinds

    def set_slope(self, slope_deg: float) -> float:
        """The ground slope along the heading the robot balances on (uphill forward positive) [°];
        any mode (a robot may be put down on a slope)."""
        slope = math.degrees(self.core.set_slope(math.radians(slope_deg)))
        self._event("slope", f"balancing for a {slope:.1f}° slope", slope_deg=slope)
        return slope

    def start_manoeuvre(self, manoeuvre: Manoeuvre) -> Manoeuvre:
        """Starts ``manoeuvre`` now (SLIDE only); a typed error says why it cannot run."""
        if self.mode != Mode.SLIDE or self.t_s is None:
            raise InvalidInputError(f"{manoeuvre.name}: manoeuvres run in SLIDE, the controller is in {self.mode.name}")
        started = self.manoeuvre.start(manoeuvre, self.t_s, self.teleop.values, self.locked)
        self._event("manoeuvre", f"{started.name} started ({started.duration_s:.1f} s)", name=started.name,
                    duration_s=started.duration_s)
        return started

    def stop_manoeuvre(self) -> None:
        if self.manoeuvre.active is not None and self.t_s is not None:
            self.manoeuvre.stop(self.t_s, self.teleop.values)

    def _command_now(self, q_rad=None) -> tuple[dict, PoseCommand]:
        """The command of this tick: the teleop values plus the manoeuvre's offsets, clamped, and
        the speed and yaw rate within the drive envelope (``q_rad``: the measured joints, which
        the turn posture follows)."""
        values, pose = self._manoeuvre_command()
        env = self.envelope
        if env is None:
            return values, pose
        asked = self.teleop.latest
        if asked is None or self.teleop.timed_out:
            asked = None
        # The turn is bounded at the faster of the speed now and the speed asked: a turn asked
        # with a speed still ramping up is held to the curve the final speed allows, from its start.
        speed = values["speed_m_s"]
        at = speed if asked is None or abs(speed) >= abs(asked.speed_m_s) else asked.speed_m_s
        turn = self._free_turn
        _, yaw_rate, bits = env.limit(at, values["yaw_rate_rad_s"], values["split_m"],
                                      None if turn is None else math.inf)
        if turn is not None:
            last = self.last
            yaw_rate, pose, held = turn.step(self.settings.dt, at, yaw_rate, pose,
                                             last.state.x_dot_m_s if last is not None else speed,
                                             q_rad[self._leg_idx] if q_rad is not None else self.core.ik.q)
            bits |= LIMITED_SIDEWAYS if held else 0
        speed, _, speed_bits = env.limit(speed, 0.0)
        bits |= speed_bits
        if bits or (turn is not None and turn.level > 0.0):
            values = dict(values)
            values["speed_m_s"], values["yaw_rate_rad_s"] = speed, yaw_rate
            values["split_m"], values["height_m"] = pose.leg_split_m, pose.base_height_m
        if asked is not None:  # what the holder asks, beyond the ramps
            bits |= env.limit(asked.speed_m_s, asked.yaw_rate_rad_s, values["split_m"],
                              None if turn is None else turn.a_max)[2]
        if bits != self.limited:
            if bits:
                self._event("limited", f"command limited to the drive envelope ({describe(bits)}): "
                            f"asked {asked.speed_m_s if asked else values['speed_m_s']:.2f} m/s, "
                            f"{asked.yaw_rate_rad_s if asked else values['yaw_rate_rad_s']:.2f} rad/s; held within "
                            f"{env.speed_max_m_s:.2f} m/s, {env.yaw_rate_max_rad_s:.2f} rad/s and "
                            f"{self._sideways_max(values['split_m']):.2f} m/s² sideways", bits=bits)
            else:
                self._event("limited", "command within the drive envelope again", bits=0)
            self.limited = bits
        return values, pose

    @property
    def _free_turn(self) -> TurnPosture | None:
        """The turn posture, where the robot has the hip roll and hip yaw it needs."""
        return self.turn if self._turn_free else None

    def _sideways_max(self, split_m: float) -> float:
        """The sideways acceleration held now: the turn posture's, else the legs'."""
        turn = self._free_turn
        return turn.sideways_max_m_s2() if turn is not None else self.envelope.sideways_max_m_s2(split_m)

    def _manoeuvre_command(self) -> tuple[dict, PoseCommand]:
        values = self.teleop.values
        running = self.manoeuvre.name
        offsets = self.manoeuvre.offsets(self.t_s, values)
        if offsets is None:
            if running:
                self._event("manoeuvre", f"{running} finished", name=running, finished=True)
            return values, self.teleop.pose
        cmd = dict(values)
        cmd["toe_rad"] = 0.0
        fields = self.teleop.limits.fields
        for k, v in offsets.items():
            cmd[k] = cmd.get(k, 0.0) + v
            lim = fields.get(k)
            if lim is not None:
                cmd[k] = min(max(cmd[k], lim.lower), lim.upper)
        cmd["toe_rad"] = min(max(cmd["toe_rad"], -self._toe_limit), self._toe_limit)
        pose = PoseCommand(base_height_m=cmd["height_m"], base_roll_rad=cmd["roll_rad"], leg_split_m=cmd["split_m"],
                           wheel_heading_rad=cmd["heading_rad"], base_twist_rad=cmd["twist_rad"],
                           wheel_toe_rad=cmd["toe_rad"])
        return cmd, pose

    # --- requests -----------------------------------------------------------------------------

    def request_mode(self, mode: Mode, source: str = "rpc") -> tuple[bool, str]:
        """Asks for ``mode``; returns (accepted, reason)."""
        mode = Mode(mode)
        if mode == Mode.NONE:
            return False, "no mode requested"
        if mode == self.mode:
            return True, f"already in {mode.name}"
        if mode == Mode.DAMP:
            self._enter(Mode.DAMP, f"requested by {source}")
            return True, "DAMP"
        if self.estop:
            return False, "emergency stop latched: clear it first (the controller stays in DAMP)"
        if mode == Mode.WALK:
            if self.mode != Mode.SLIDE:
                return False, f"WALK starts from SLIDE, not from {self.mode.name}"
            config = robot_config(self.locked)
            policy = self.walk_policies.get(config)
            if policy is None:
                return False, (f"WALK needs a walking policy for the {config} robot (loaded: "
                               f"{', '.join(sorted(self.walk_policies)) or 'none'}); "
                               "train one with 'python -m training.train_walk' and give it with --walk-policy")
            self.walker = Walker(self.robot, policy, stance=self._walk_stance, settings=self.settings.walk,
                                 sideways=self.walk_policies.get(policy_key(config, "sideways")))
            self.walker.begin(self.t_s, self._pose, self._command["speed_m_s"], self._command["yaw_rate_rad_s"])
            self._enter(Mode.WALK, f"requested by {source}: to the stance, then the {config} policy")
            return True, "WALK"
        if mode == Mode.JUMP:
            if self.mode != Mode.SLIDE:
                return False, f"JUMP starts from SLIDE, not from {self.mode.name}"
            self.jump = Jump(self._jump_poses, self.t_s, self._command["height_m"])
            if self._q_last is not None and self.last is not None:
                self.jump.pitch_ref = self.last.state.pitch_rad
            self._enter(Mode.JUMP, f"requested by {source}")
            return True, "JUMP"
        if self.t_s is None:
            return False, f"no state received yet: {mode.name} needs the robot's state"
        if mode == Mode.STAND:
            self._enter(Mode.STAND, f"requested by {source}")
            return True, "STAND (Whleaper cannot stand still on its wheels: keep it on its support or go on to SLIDE)"
        if mode == Mode.SLIDE:
            if self.mode == Mode.WALK and self.walker is not None:
                if self.walker.phase == WalkPhase.SETTLE:
                    self._enter(Mode.SLIDE, f"requested by {source} before the policy started", keep_core=True)
                    return True, "SLIDE"
                self.walker.stop(self.t_s)
                return True, "SLIDE after the walk ends (the policy stands, then the LQR takes over)"
            if self.mode != Mode.STAND:
                return False, f"SLIDE is entered from STAND, not from {self.mode.name}"
            self._enter(Mode.SLIDE, f"requested by {source}")
            return True, "SLIDE"
        return False, f"unknown mode {mode!r}"

    def emergency_stop(self, source: str) -> None:
        if not self.estop:
            self.estop = True
            self._event("estop", f"emergency stop from {source}")
        if self.mode != Mode.DAMP:
            self._enter(Mode.DAMP, f"emergency stop from {source}")

    def report_stale_teleop(self, stale: int, replayed: int, offset_s: float, bound_s: float) -> None:
        """An event: teleop messages were dropped as stale (the service's TeleopGate), the latest
        stamped ``offset_s`` from this computer's clock."""
        self._event("teleop_dropped", f"{stale} teleop message(s) dropped as stale: the latest stamped {offset_s:+.2f} s "
                    f"from the controller's clock (bound ±{bound_s:g} s); synchronise the clocks (chrony)",
                    stale=stale, replayed=replayed)

    def damp(self, reason: str) -> None:
        """Goes to DAMP (from any mode) for ``reason``."""
        if self.mode != Mode.DAMP:
            self._enter(Mode.DAMP, reason)

    def clear_emergency_stop(self, source: str) -> None:
        if self.estop:
            self.estop = False
            self._event("estop_cleared", f"emergency stop cleared by {source}; staying in DAMP")

    def on_teleop(self, msg: Teleop) -> None:
        """One decoded teleop message, at the robot time of the latest state."""
        estop, clear, mode = self.teleop.receive(msg, self.t_s if self.t_s is not None else 0.0)
        if estop:
            self.emergency_stop(f"teleop client {msg.client_id}")
        elif clear:
            self.clear_emergency_stop(f"teleop client {msg.client_id}")
        if mode != Mode.NONE:
            ok, reason = self.request_mode(mode, f"teleop client {msg.client_id}")
            if not ok:
                self._event("mode_refused", f"{mode.name} refused: {reason}")

    # --- the tick -----------------------------------------------------------------------------

    def accept(self, state: State) -> bool:
        """Whether ``state`` is newer than the last one (else it is counted as stale and dropped).
        A gap longer than ``max_state_gap_s`` is accepted but ends SLIDE/STAND (the estimate is
        no longer valid)."""
        if self.t_s is not None and state.t_s <= self.t_s:
            self.counters["stale_states"] += 1
            return False
        if self.t_s is not None and state.t_s - self.t_s > self.settings.max_state_gap_s:
            self.counters["stale_states"] += 1
            if self.mode != Mode.DAMP:
                self._enter(Mode.DAMP, f"state gap of {1e3 * (state.t_s - self.t_s):.0f} ms")
        return True

    def step(self, state: State) -> MotorCommand:
        """The command answering ``state`` (already accepted)."""
        dt = self.settings.dt if self.t_s is None else min(state.t_s - self.t_s, self.settings.max_state_gap_s)
        self.t_s, self.state_seq, self._q_last = state.t_s, state.seq, state.q_rad
        self.counters["states"] += 1
        self.teleop.update(state.t_s, dt)  # ramps by the robot time that passed, skipped states included
        try:
            if self.mode == Mode.SLIDE:
                return self._slide(state)
            if self.mode == Mode.JUMP:
                return self._jump(state)
            if self.mode == Mode.WALK:
                return self._walk(state)
            if self.mode == Mode.STAND:
                return self._stand(state)
        except Exception as exc:  # noqa: BLE001 - any failure in a tick is answered by damping
            self.counters["tick_errors"] += 1
            self._enter(Mode.DAMP, f"tick error: {type(exc).__name__}: {exc}")
        return self._damp(state)

    def _damp(self, state: State) -> MotorCommand:
        self._last_tau = self._zeros
        return MotorCommand(False, state.q_rad.copy(), self._zeros, self._zeros, self._kd_stand, self._zeros)

    def _stand(self, state: State) -> MotorCommand:
        core, s = self.core, self.settings
        q = state.q_rad
        roll, pitch = roll_pitch_of(state.imu_quat_wxyz)
        if max(abs(roll), abs(pitch)) > s.fall_tilt_rad:
            self.fallen = True
            self._enter(Mode.DAMP, f"fall in STAND: roll {math.degrees(roll):.0f}°, pitch {math.degrees(pitch):.0f}°")
            return self._damp(state)
        if self._stand_q is None:
            self._stand_q = q[self._leg_idx].copy()
        target = core.step_ik(self.teleop.pose)
        step = s.stand_joint_rate * s.dt
        self._stand_q += np.clip(target - self._stand_q, -step, step)
        q_des = q.copy()
        q_des[self._leg_idx] = self._stand_q
        tau = self._zeros.copy()
        self._last_tau = tau
        return MotorCommand(True, q_des, self._zeros, self._kp, self._kd_stand, tau)

    def _slide(self, state: State, values: dict | None = None, pose: PoseCommand | None = None) -> MotorCommand:
        """The LQR tick; ``values`` and ``pose`` replace the teleop's (WALK's stance)."""
        core, s = self.core, self.settings
        if values is None:
            values, pose = self._command_now(state.q_rad)
            if self._return is not None:
                values, pose = self._returning(values, pose)
            # The recovery layers wait for the hand-back from WALK to end: the walk's last step
            # rolls the base and leaves the wheels moving, which is no push.
            settled = self._return is None
            if core.recovery is not None:
                core.recovery.enabled = self.mode == Mode.SLIDE and settled
            if settled and self.reflex is not None:
                roll = roll_pitch_of(state.imu_quat_wxyz)[0]
                last = self.last  # with the turn posture, a turn's own sideways acceleration v ψ̇ is no push
                turning = last.state.x_dot_m_s * float(state.gyro_rad_s[2]) if last is not None and self._free_turn is not None else 0.0
                pose = self.reflex.pose(state.t_s, s.dt, state.imu_quat_wxyz, state.gyro_rad_s, state.accel_m_s2,
                                        roll, pose, turning)
            if settled and self.curb is not None:
                last = self.last
                pose = self.curb.pose(state.t_s, s.dt, last.state.x_dot_m_s if last is not None else None,
                                      values["speed_m_s"], pose)
        self._command, self._pose = values, pose
        # A twist's reaction on the legs turns the wheels the other way: the wheels' torque
        # difference cancels it, (M_r − M_l) d / (2R) = I_twist ψ̈_twist.
        acc = values.get("twist_acc_rad_s2", 0.0)
        core.yaw_torque_ff_nm = self._twist_inertia * acc * 2.0 * self.robot.wheel_radius_m / self._track if acc else 0.0
        out = core.tick(state.t_s, state.imu_quat_wxyz, state.gyro_rad_s, state.q_rad, state.dq_rad_s,
                        pose, values["speed_m_s"], values["yaw_rate_rad_s"])
        self.last = out
        est = out.state
        for layer in self._recovery_layers:
            for engaged, message in layer.events:
                self._event("recovery", message, engaged=engaged)
            layer.events.clear()
        if state.flags & STATE_SUPPORTED:
            # On its support (simulator) the wheels turn without moving the robot: the references
            # follow the estimate, so that no position or heading error builds up before release.
            core.x_ref, core.psi_ref = est.x_m, est.psi_rad
            for layer in self._recovery_layers:
                layer.reset()
        if abs(est.theta_rad - out.gain.theta_eq_rad) > s.fall_tilt_rad or abs(est.roll_rad) > s.fall_tilt_rad:
            self.fallen = True
            self._enter(Mode.DAMP, f"fall: tilt {math.degrees(est.theta_rad):.0f}°, roll {math.degrees(est.roll_rad):.0f}°")
            return self._damp(state)
        self._last_tau = out.tau_ff
        turn = self._free_turn
        if turn is not None and turn.gain_scale != 1.0:  # the turn posture's stiffer legs
            k = turn.gain_scale
            return MotorCommand(True, out.q_des, self._zeros, self._kp * k, self._kd_slide * math.sqrt(k), out.tau_ff)
        return MotorCommand(True, out.q_des, self._zeros, self._kp, self._kd_slide, out.tau_ff)

    def _walk(self, state: State) -> MotorCommand:
        walker = self.walker
        if walker.phase == WalkPhase.SETTLE:
            pose, speed, yaw_rate = walker.settle_command(state.t_s)
            values = dict(self.teleop.values, speed_m_s=speed, yaw_rate_rad_s=yaw_rate)
            cmd = self._slide(state, values, pose)
            if self.mode != Mode.WALK:  # fell while settling
                return cmd
            est = self.last.state
            ready = walker.settled(state.t_s, est.theta_dot_rad_s, est.x_dot_m_s)
            if ready is None:
                return cmd
            if not ready:
                self._enter(Mode.SLIDE, "WALK given up: the robot did not come to rest in the stance", keep_core=True)
                return cmd
            walker.start_policy(state.t_s, state.q_rad)
            self._event("walk", "walking policy started", phase="WALK")
        roll, pitch = roll_pitch_of(state.imu_quat_wxyz)
        if max(abs(roll), abs(pitch)) > walker.settings.stop.fall_tilt_rad:
            self.fallen = True
            self._enter(Mode.DAMP, f"fall in WALK at t={state.t_s:.2f} s: roll {math.degrees(roll):.0f}°, "
                        f"pitch {math.degrees(pitch):.0f}°")
            return self._damp(state)
        v = self.teleop.values
        handovers = walker.handovers
        q_des, kp, kd = walker.tick(state.t_s, state.imu_quat_wxyz, state.gyro_rad_s, state.q_rad, state.dq_rad_s,
                                    (v["speed_m_s"], v.get("lateral_speed_m_s", 0.0), v["yaw_rate_rad_s"]))
        if walker.handovers != handovers:  # said with the robot time: a fall is then placed before or after it
            side = " on the mirror image" if walker.mirrored else ""
            self._event("handover", f"the {walker.active} policy takes over{side} at t={state.t_s:.2f} s",
                        policy=walker.active, mirrored=walker.mirrored)
        if walker.handed_back(state.t_s):
            start = self._measured_pose(state.q_rad)
            self._enter(Mode.SLIDE, f"walk ended: the LQR takes over at the legs' height {start.base_height_m:.3f} m "
                        f"and roll {math.degrees(start.base_roll_rad):.1f}°, to the teleop's pose in "
                        f"{self.settings.walk_return_s:.1f} s")
            self._return = (state.t_s, start)
        self._last_tau = self._zeros
        return MotorCommand(True, q_des, self._zeros, kp, kd, self._zeros)

    def _measured_pose(self, q: np.ndarray) -> PoseCommand:
        """The SLIDE pose the legs are in (height and roll over the ground; the rest at the
        stance): the walking legs sag under their PD gains (centimetres at the hand-back), and a
        SLIDE pose at the stance's height would straighten them within 0.1 s, throwing the base up;
        a wheel would leave the ground and spin up under the LQR's torque, its speed estimate
        running away while the robot stands."""
        legs = np.concatenate([q[leg.pose_idx] for leg in self.robot.legs.values()])
        c = self._legs_fk.forward(legs)
        (cl, _), (cr, _) = c["left"], c["right"]
        height = self.robot.wheel_radius_m - 0.5 * (cl[2] + cr[2])
        roll = math.atan2(cr[2] - cl[2], cl[1] - cr[1])
        lim = self.teleop.limits.fields
        return PoseCommand(base_height_m=min(max(height, lim["height_m"].lower), lim["height_m"].upper),
                           base_roll_rad=min(max(roll, lim["roll_rad"].lower), lim["roll_rad"].upper))

    def _returning(self, values: dict, pose: PoseCommand) -> tuple[dict, PoseCommand]:
        """SLIDE after WALK: the pose from the measured one at the hand-back to ``pose`` (the
        teleop's), smoothly over ``walk_return_s``; the speeds from zero at their rate limits (a
        speed asked while walking is not a step for the LQR)."""
        t0, start = self._return
        elapsed = max(0.0, self.t_s - t0)
        a = elapsed / self.settings.walk_return_s
        if a >= 1.0:
            self._return = None
            return values, pose
        values = dict(values)
        for key in ("speed_m_s", "yaw_rate_rad_s"):
            bound = self.teleop.limits.fields[key].rate * elapsed
            values[key] = min(max(values[key], -bound), bound)
        return values, start.towards(pose, a * a * (3.0 - 2.0 * a))  # smoothstep

    def _jump(self, state: State) -> MotorCommand:
        jump, s = self.jump, self.settings
        roll, pitch = roll_pitch_of(state.imu_quat_wxyz)
        if abs(roll) > s.fall_tilt_rad or abs(pitch) > 1.0:
            self.fallen = True
            self._enter(Mode.DAMP, f"fall in JUMP ({jump.phase.name}): roll {math.degrees(roll):.0f}°, "
                        f"pitch {math.degrees(pitch):.0f}°")
            return self._damp(state)
        outcome = jump.advance(state.t_s, state.q_rad, state.dq_rad_s, state.accel_m_s2, self._wheel_idx)
        if outcome == "touchdown":
            self.core.reset(0.0, None)  # the estimate restarts on the ground (odometry meant nothing in the air)
            flight = state.t_s - jump.takeoff_t if jump.takeoff_t is not None else 0.0
            self._event("jump", f"touchdown after {flight:.2f} s of flight", flight_s=flight)
        elif outcome == "landed":
            self.jumps += 1
            self._enter(Mode.SLIDE, "landed")
            return self._slide(state)
        if outcome == "timeout":
            self._enter(Mode.DAMP, f"jump: no touchdown {s.jump.flight_max_s:.1f} s after take-off")
            return self._damp(state)
        core, values = self.core, self.teleop.values
        if jump.phase == JumpPhase.FLIGHT:
            # Legs tucked, then reaching down; the wheels' torque holds the base's pitch: forward
            # torque spins them forward and turns the base nose up.
            q_des = state.q_rad.copy()
            q_des[self._leg_idx] = jump.flight_pose()[self._leg_idx]
            kp = np.where(self._pitch_knee, s.jump.flight_kp, self._kp)
            kd = np.where(self._pitch_knee, s.jump.flight_kd, self._kd)
            kd[self._wheel_idx] = 0.0
            w = state.gyro_rad_s  # base rates in the IMU (base) frame: y is pitch
            u = s.jump.pitch_kp * (pitch - jump.pitch_ref) + s.jump.pitch_kd * float(w[1])
            tau = self._zeros.copy()
            for leg, k in zip(self.robot.legs.values(), self._wheel_idx):
                tau[k] = leg.wheel_forward_sign * min(max(0.5 * u, -self.robot.effort_nm[k]), self.robot.effort_nm[k])
            self._last_tau = tau
            return MotorCommand(True, q_des, self._zeros, kp, kd, tau)
        base = self.teleop.pose
        if jump.phase == JumpPhase.CROUCH:
            height = jump.crouch_height(state.t_s)
        elif jump.phase == JumpPhase.LAND:
            height = jump.land_height(state.t_s, base.base_height_m)
        else:
            height = s.jump.extended_height_m
        pose = PoseCommand(height, base.base_roll_rad, base.leg_split_m, base.wheel_heading_rad, base.base_twist_rad)
        self._pose = pose
        out = core.tick(state.t_s, state.imu_quat_wxyz, state.gyro_rad_s, state.q_rad, state.dq_rad_s,
                        pose, values["speed_m_s"], values["yaw_rate_rad_s"])
        self.last = out
        if jump.phase == JumpPhase.CROUCH:
            self._last_tau = out.tau_ff
            return MotorCommand(True, out.q_des, self._zeros, self._kp, self._kd_slide, out.tau_ff)
        if jump.phase == JumpPhase.LAND:
            self._last_tau = out.tau_ff
            return MotorCommand(True, out.q_des, self._zeros, self._kp, self._kd_slide * s.jump.land_kd_scale, out.tau_ff)
        # PUSH: the knees extend with gains that saturate their motors (full torque), the hips
        # follow at their usual gains (keeping the wheels under the base). The wheels roll free:
        # the estimate is not to be trusted while the legs shoot out, and a wheel torque now would
        # be a horizontal push and a pitching moment the flight could not undo.
        q_des = out.q_des.copy()
        q_des[self._leg_idx] = self._jump_poses.q["extended"][self._leg_idx]
        kp = np.where(self._knee, s.jump.push_kp, self._kp)
        kd = np.where(self._knee, s.jump.push_kd, self._kd_slide)
        tau = out.tau_ff.copy()
        tau[self._wheel_idx] = 0.0
        self._last_tau = tau
        return MotorCommand(True, q_des, self._zeros, kp, kd, tau)

    # --- mode changes, events, telemetry ------------------------------------------------------

    def _enter(self, mode: Mode, reason: str, keep_core: bool = False) -> None:
        """``keep_core``: SLIDE goes on with the LQR's state (from WALK's settling, still sliding)."""
        previous = self.mode
        self._return = None
        if mode == Mode.STAND and previous != Mode.STAND:
            self._stand_q = None  # start from the measured pose
        for layer in self._recovery_layers:  # SLIDE's alone, each mode change a fresh start
            layer.enabled = mode == Mode.SLIDE
            layer.reset()
        if self.turn is not None:
            self.turn.reset()
        if mode == Mode.SLIDE and not keep_core:
            self.core.reset(0.0, None)  # position and heading references from the first estimate
            self.fallen = False
        if mode != Mode.WALK:
            self.walker = None
        if mode != Mode.JUMP:
            self.jump = None
        if mode == Mode.DAMP:
            self.last = None
        if mode not in (Mode.SLIDE,) and self.manoeuvre.active is not None:
            self._event("manoeuvre", f"{self.manoeuvre.name} dropped: leaving SLIDE", name=self.manoeuvre.name)
            self.manoeuvre.active = None
        if mode != Mode.SLIDE:
            self._command, self._pose = self.teleop.values, self.teleop.pose
        self.mode = mode
        self._event("mode", f"{previous.name} → {mode.name}: {reason}", mode=mode.name, previous=previous.name)

    def _event(self, kind: str, message: str, **extra) -> None:
        self.events.append({"t_s": self.t_s, "kind": kind, "message": message, **extra})

    def record_compute(self, compute_us: float) -> bytes | None:
        """Records one tick's compute time; returns a telemetry payload when one is due."""
        self._compute_us.append(compute_us)
        if compute_us > 1e6 * self.settings.dt:
            self.counters["overruns"] += 1
        if self.t_s is None or self.t_s < self._next_telemetry:
            return None
        self._next_telemetry = self.t_s + self.settings.telemetry_period_s - 1e-9
        return self.telemetry()

    def telemetry(self) -> bytes:
        samples = sorted(self._compute_us) or [0.0]
        self._compute_us = []
        n = len(samples)
        stats = (samples[n // 2], samples[min(n - 1, int(0.99 * n))], samples[-1])
        f = np.zeros(TELEMETRY.num_floats)
        sl = TELEMETRY.slices
        out = self.last
        if out is not None:
            est, gain, ep = out.state, out.gain, out.state.pendulum
            f[sl["roll_rad"]], f[sl["pitch_rad"]], f[sl["yaw_rad"]] = est.roll_rad, est.pitch_rad, est.yaw_rad
            f[sl["lqr_state"]] = (est.x_m, est.x_dot_m_s, est.theta_rad, est.theta_dot_rad_s)
            f[sl["lqr_reference"]] = out.reference
            f[sl["yaw_state"]] = (est.psi_rad, est.psi_dot_rad_s)
            f[sl["yaw_reference"]] = (self.core.psi_ref or 0.0, self._command["yaw_rate_rad_s"])
            f[sl["pendulum"]] = (ep.m_p, ep.I_p, ep.l_p, ep.tilt_offset_rad)
            f[sl["k_forward"]] = gain.k_forward
            f[sl["k_yaw"]] = gain.k_yaw
            f[sl["wheel_torque_nm"]] = out.wheel_torque_nm
        if self._q_last is not None:
            f[sl["q_rad"]] = self._q_last
        pose = self._pose if self.mode == Mode.SLIDE else self.teleop.pose
        f[sl["pose_command"]] = (pose.base_height_m, pose.base_roll_rad, pose.leg_split_m,
                                 pose.wheel_heading_rad, pose.base_twist_rad)
        v = self._command if self.mode == Mode.SLIDE else self.teleop.values
        f[sl["speed_command"]] = (v["speed_m_s"], v["yaw_rate_rad_s"])
        f[sl["tau_cmd_nm"]] = self._last_tau
        f[sl["compute_us"]] = stats
        flags = (TELEMETRY_ESTOP if self.estop else 0) | (TELEMETRY_TELEOP_TIMEOUT if self.teleop.timed_out else 0) | (
            TELEMETRY_FALLEN if self.fallen else 0) | (TELEMETRY_LIMITED if self.limited else 0) | (
            TELEMETRY_RECOVERING if any(layer.active for layer in self._recovery_layers) else 0)
        c = self.counters
        self._telemetry_seq += 1
        return TELEMETRY.pack(flags, self._telemetry_seq, self.t_s or 0.0, f, (
            int(self.mode), self.teleop.holder, self.state_seq & 0xFFFFFFFF, c["states"] & 0xFFFFFFFF,
            c["decode_errors"] & 0xFFFFFFFF, c["stale_states"], c["tick_errors"], c["overruns"]))

def _twist_inertia(robot: RobotModel) -> float:
    """Yaw inertia about the base's vertical axis of the bodies the hip-yaw joints turn against
    the legs: the base and the hip-roll links (at the neutral pose)."""
    import pinocchio as pin
    model = robot.model
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    total = 0.0
    for j in range(1, model.njoints):
        name = model.names[j]
        if j == 1 or name.endswith("hip_roll"):
            inertia = data.oMi[j].act(model.inertias[j])
            c = inertia.lever
            total += float(inertia.inertia[2, 2]) + inertia.mass * float(c[0] ** 2 + c[1] ** 2)
    return total
