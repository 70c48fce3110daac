"""The JSON side of the protocol, defined once: every RPC's request fields and reply keys, the
events, and the generated parts of ``docs/protocol.md`` that come from them.

Each RPC (``rpc/mode``, ``rpc/sim``, ``rpc/bridge``, ``rpc/kinematics/<query>``) is a list of
:class:`Operation`: its request's fields and its reply's keys, each a :class:`Member` (name, JSON
type, unit, meaning; an object's members, an array's items, a map's values). From them:

- the services check requests (:func:`check_request`: unknown fields, missing ones, JSON types,
  choices; an :class:`~whleaper.errors.InvalidInputError` naming what is wrong);
- the tests check every reply's keys and types (:func:`reply_problems`);
- ``python -m whleaper.wire`` renders them into ``docs/protocol.md`` (:func:`sections`),
  with the binary layouts (:mod:`whleaper.wire.messages`) and the error types
  (:mod:`whleaper.wire.error_types`).

JSON types: ``boolean``, ``integer`` (a JSON number without fraction or exponent), ``number``,
``string``, ``array``, ``object``, ``null``; ``a|b`` is either. An ``object`` with ``members`` has
exactly those keys (the optional ones aside); one with ``items`` is a map: any keys (joint names,
error types…), each value as ``items`` says; one with neither is free-form (checked by its handler).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from dataclasses import dataclass

from whleaper.control.ik import PoseCommand
from whleaper.errors import InvalidInputError, NonFiniteInputError, ShapeMismatchError
from whleaper.model.joints import NUM_JOINTS
from whleaper.model.robot import nominal_joint_positions
from whleaper.wire import error_types
from whleaper.wire.keys import KINEMATICS_QUERIES
from whleaper.wire.messages import Mode


@dataclass(frozen=True)
class Member:
    """One field of a request or key of a reply."""

    name: str
    type: str  # JSON type(s), "|"-separated
    unit: str = ""
    meaning: str = ""
    optional: bool = False  # request: may be left out; reply: present only ``when``
    when: str = ""  # reply: when an optional key is present
    default: str = ""  # request: what leaving it out means
    members: tuple[Member, ...] = ()  # object: its keys
    items: Member | None = None  # array: its elements; object: a map's values (``items.name``: the keys)
    choices: tuple[str, ...] = ()  # string: the values it takes
    length: int | None = None  # array: its length
    shape: str = ""  # the type as the document says it, where the type alone says too little


def _m(name, type_, unit="", meaning="", **kw) -> Member:
    return Member(name, type_, unit, meaning, **kw)


def _opt(name, type_, unit="", meaning="", **kw) -> Member:
    return Member(name, type_, unit, meaning, optional=True, **kw)


def _vec(name, n, unit, meaning, **kw) -> Member:
    return Member(name, "array", unit, meaning, items=Member("", "number"), length=n, **kw)


def _strings(name, meaning, choices=(), **kw) -> Member:
    return Member(name, "array", "", meaning, items=Member("", "string", choices=tuple(choices)), **kw)


def _obj(name, meaning, *members, **kw) -> Member:
    return Member(name, "object", "", meaning, members=tuple(members), **kw)


def _map(name, key, meaning, value: Member, **kw) -> Member:
    """An object keyed by ``key`` (joint names, error types…), each value as ``value``."""
    unit = value.unit if not value.members else ""
    return Member(name, "object", unit, meaning, items=dataclasses.replace(value, name=f"<{key}>"), **kw)


@dataclass(frozen=True)
class Operation:
    """One request kind of an RPC: ``op`` is the request's ``op`` value (``rpc/sim``,
    ``rpc/bridge``), the query (``rpc/kinematics/<query>``), or "" (``rpc/mode``)."""

    op: str
    summary: str
    request: tuple[Member, ...] = ()
    reply: tuple[Member, ...] = ()
    reply_like: str = ""  # the reply is this op's, plus the keys of ``reply`` not in it

    def reply_members(self, rpc: Rpc) -> tuple[Member, ...]:
        if not self.reply_like:
            return self.reply
        base = rpc.op(self.reply_like).reply_members(rpc)
        names = {m.name for m in base}
        return base + tuple(m for m in self.reply if m.name not in names)


@dataclass(frozen=True)
class Rpc:
    key: str  # under whleaper/<robot id>/
    operations: tuple[Operation, ...]
    by_op: bool  # the request carries "op"

    def op(self, name: str) -> Operation:
        for o in self.operations:
            if o.op == name:
                return o
        raise KeyError(name)

    def op_fields(self) -> dict[str, set[str]]:
        """The fields each op takes besides ``op``."""
        return {o.op: {m.name for m in o.request} for o in self.operations}


# --- shared pieces ----------------------------------------------------------------------------

MODE_NAMES = tuple(m.name.lower() for m in Mode if m)  # what rpc/mode's "mode" takes
#: The joint kinds the controller and the simulator lock (whleaper.sim.world.LOCKABLE).
LOCKABLE_KINDS = ("hip_roll", "hip_yaw", "hip_pitch")
#: Kinematics ``ik`` pose fields → PoseCommand fields (also the simulator's ``reset`` pose).
POSE_FIELDS = {"height_m": "base_height_m", "roll_rad": "base_roll_rad", "split_m": "leg_split_m",
               "heading_rad": "wheel_heading_rad", "twist_rad": "base_twist_rad", "forward_m": "wheel_forward_m"}
_POSE_MEANINGS = {"height_m": ("m", "base origin (hip centres) above the ground"),
                  "roll_rad": ("rad", "base roll, positive left side up"),
                  "split_m": ("m", "extra lateral spread of the wheels beyond the hip spacing"),
                  "heading_rad": ("rad", "both wheels' heading, positive left"),
                  "twist_rad": ("rad", "base yaw relative to the wheels (hip yaw), positive left"),
                  "forward_m": ("m", "wheel centres ahead of the base origin")}
_POSE_DEFAULTS = {f.name: f.default for f in dataclasses.fields(PoseCommand)}
POSE = tuple(_opt(k, "number", unit, meaning, default=f"{_POSE_DEFAULTS[POSE_FIELDS[k]]:g}")
             for k, (unit, meaning) in _POSE_MEANINGS.items())


def default_pose_text() -> str:
    """The pose of a kinematics query without ``q`` (``nominal_joint_positions``' defaults)."""
    params = inspect.signature(nominal_joint_positions).parameters
    pitch, knee = params["hip_pitch_rad"].default, params["knee_rad"].default
    return (f"hip pitch {pitch:.4f} rad ({math.degrees(pitch):.0f}°) and knee {knee:.4f} rad "
            f"({math.degrees(knee):.0f}°) on both legs, every other joint 0")


_Q = _opt("q", "array|object", "rad", "the pose: the 10 joint angles in wire order, or {joint: angle} (the joints left out "
          "at the default pose); each within its joint's range", default="the default pose",
          shape="array[10] of number, or object {<joint>: number}")
_ZENOH = _obj("zenoh", "this service's zenoh session",
              _m("zid", "string", "", "its zenoh id"),
              _strings("peers", "the zenoh ids of the peers it is connected to"),
              _strings("routers", "the zenoh ids of the routers it is connected to"))
_ERRORS = _map("errors", "type", "rejected inputs since start by error type (the error table's): binary payloads and "
               "RPC requests alike", _m("", "integer"))
_PCT = (_m("p50", "number", "µs", "median"), _m("p99", "number", "µs", "99th percentile"),
        _m("max", "number", "µs", "largest"))
_LATENCY = (
    _m("ticks", "integer", "", "states sent since the last clear"),
    _m("answered", "integer", "", "of them, answered by a command (late ones too)"),
    _m("on_time", "integer", "", "of them, answered within one period (1 ms)"),
    _m("on_time_ratio", "number", "1", "on_time / ticks (0 with no ticks)"),
    _obj("latency_us", "state sent → its command received, on the robot side's clock, over the latest 600000 "
         "answers (all 0 with none)", *_PCT),
)
_INTAKE = (
    _m("ticks_without_command", "integer", "", "ticks since the last fresh valid command (at most 10⁶; at start 10⁶)"),
    _m("watchdog_trips", "integer", "", "times the watchdog tripped (20 ticks without a valid command)"),
    _m("stale_commands", "integer", "", "commands dropped as stale (state_seq not newer than the one in use, more than "
                                        "100 states old, or ahead of the state sent)"),
)


# --- rpc/mode ---------------------------------------------------------------------------------

MODE_RPC = Rpc("rpc/mode", by_op=False, operations=(Operation(
    "", "The controller's mode, emergency stop, joint locks, slope, manoeuvres and statistics. `{}` (or a query "
        "without a payload) is a status query. The parts of a request are applied in this order: `lock`, `estop`, "
        "`clear_estop`, `mode`, `slope_deg`, `manoeuvre`; a request that fails the table below applies nothing, "
        "and a part refused on its merits (a lock outside DAMP and STAND, a manoeuvre that cannot run) is an error "
        "reply, the parts before it staying applied.",
    request=(
        _opt("mode", "string", "", "the mode to enter (a refusal is `\"ok\": false` with the reason)", choices=MODE_NAMES),
        _opt("estop", "boolean", "", "true: latch an emergency stop (DAMP until cleared); false: nothing"),
        _opt("clear_estop", "boolean", "", "true: clear a latched emergency stop (the controller stays in DAMP)"),
        _strings("lock", "plan the legs without these joint kinds from now on, as for a 6-DOF (hip roll and yaw) or "
                 "8-DOF (hip yaw) robot; `[]` frees them; only in DAMP or STAND (InvalidInputError otherwise)",
                 LOCKABLE_KINDS, optional=True),
        _opt("slope_deg", "number", "°", "the ground's slope along the heading, uphill forward positive, within ±30: "
             "balancing is about the slope's equilibrium; any mode"),
        _opt("manoeuvre", "object|string", "", "`{\"name\": …, parameter: value…}` starts a manoeuvre (SLIDE only; "
             "`twist`, `obstacle_avoidance`, `skate_turn`, `knee_swing`, `squat`; parameters and defaults: the "
             "dataclasses of `whleaper/modes/manoeuvres.py`); `\"stop\"` blends the running one out", choices=("stop",),
             shape="object {name, parameters…} or \"stop\""),
        _opt("stats", "boolean", "", "true: add `compute_us` to the reply"),
        _opt("clear", "boolean", "", "with `stats`: clear the compute statistics after this reply's"),
    ),
    reply=(
        _m("ok", "boolean", "", "false only when the requested `mode` was refused"),
        _opt("reason", "string", "", "why the mode was entered or refused", when="the request has `mode`"),
        _opt("manoeuvre_duration_s", "number", "s", "the started manoeuvre's duration",
             when="the request started a manoeuvre"),
        _m("mode", "string", "", "the mode after the request", choices=tuple(m.name for m in Mode if m)),
        _m("estop", "boolean", "", "an emergency stop is latched"),
        _m("manoeuvre", "string", "", "the running manoeuvre's name, \"\" none"),
        _strings("locked", "the joint kinds the legs are planned without", LOCKABLE_KINDS),
        _m("slope_deg", "number", "°", "the slope balanced for"),
        _m("fallen", "boolean", "", "the last DAMP came from a fall (telemetry flag bit 2); cleared on entering SLIDE"),
        _obj("counters", "as telemetry's counters",
             _m("states", "integer", "", "states handled since start"),
             _m("decode_errors", "integer", "", "as telemetry's decode_errors"),
             _m("stale_states", "integer", "", "as telemetry's stale_states"),
             _m("tick_errors", "integer", "", "ticks whose computation raised (answered by damping)"),
             _m("overruns", "integer", "", "ticks whose compute exceeded 1 ms"),
             _m("wheel_slip_ticks", "integer", "", "balance ticks whose speed estimate discounted a slipping wheel "
                                                  "(`whleaper.control.estimation.SLIP_DEADBAND_M_S`)")),
        _ERRORS,
        _m("dropped_states", "integer", "", "states superseded by a newer one before the loop took them"),
        _m("teleop_holder", "integer", "", "client_id holding teleop control, 0 none"),
        _m("teleop_timed_out", "boolean", "", "the holder has sent nothing for 0.5 s of robot time"),
        _obj("teleop_dropped", "teleop messages dropped before use, since start (an emergency stop is never dropped)",
             _m("replayed", "integer", "", "its `seq` did not advance past the client's last"),
             _m("stale", "integer", "", "its `t_s` was further than TELEOP_CLOCK_BOUND_S from the controller's clock")),
        _m("t_s", "number|null", "s", "robot time of the last state (null before the first)"),
        _m("rpc_served", "integer", "", "kinematics queries answered since start (error replies included)"),
        _ZENOH,
        _obj("compute_us", "the controller's compute per tick (state in → command out) over the latest 600000 ticks "
             "(all 0 with none)", *_PCT, _m("ticks", "integer", "", "ticks in the figures"),
             optional=True, when="the request has `\"stats\": true`"),
    )),))


# --- rpc/sim ----------------------------------------------------------------------------------

_TERRAIN_KINDS = ("flat", "slope", "step", "barrier", "obstacles")
_TERRAIN = (
    _m("kind", "string", "", "the terrain", choices=_TERRAIN_KINDS),
    _m("angle_deg", "number", "°", "the slope (0 unless `slope`)"),
    _m("height_m", "number", "m", "step or barrier height (as asked, whatever the kind)"),
    _m("distance_m", "number", "m", "where the step or barrier begins, ahead of the origin (as asked)"),
    _m("obstacles", "integer", "", "the number of obstacle boxes"),
)
_TRUTH = (
    _m("t_s", "number", "s", "simulated time"),
    _vec("base_position_m", 3, "m", "base origin (midpoint of the hip centres), world"),
    _vec("base_rpy_rad", 3, "rad", "base roll, pitch, yaw (world, as pybullet's Euler angles)"),
    _vec("base_velocity_m_s", 3, "m/s", "base body's centre-of-mass velocity, world"),
    _vec("base_angular_velocity_rad_s", 3, "rad/s", "base angular velocity, world"),
    _m("forward_speed_m_s", "number", "m/s", "the wheel centres' midpoint velocity along the base's x"),
    _vec("wheel_centre_m", 3, "m", "midpoint of the wheel centres, world"),
    _vec("wheel_centre_velocity_m_s", 3, "m/s", "its velocity, world"),
    Member("wheel_centres_m", "array", "m", "left and right wheel centres, world", length=2,
           items=Member("", "array", items=Member("", "number"), length=3)),
    Member("wheel_contacts_m", "array", "m", "each wheel's lowest point (left, right), world", length=2,
           items=Member("", "array", items=Member("", "number"), length=3)),
    _m("obstacle_contacts", "integer", "", "contact points between the robot and obstacle boxes now"),
    _vec("q_rad", NUM_JOINTS, "rad", "joint positions, wire order"),
    _m("held", "boolean", "", "the base is on its support"),
    _strings("locked", "the joint kinds the simulator locks", LOCKABLE_KINDS),
)
#: The simulator's ground truth: ``status``'s ``truth`` and the payload of ``sim/truth``.
TRUTH = _obj("truth", "ground truth now (also published on `sim/truth`)", *_TRUTH)

SIM_RPC = Rpc("rpc/sim", by_op=True, operations=(
    Operation("reset", "Places the robot, wheels on the ground, its pendulum upright plus `pitch_rad`; `hold` keeps "
                       "the base on its support (the simulator starts so, at the nominal pose).", request=(
        _opt("pose", "object", "", "the legs at this pose (fields as `ik`'s `pose`)", members=POSE,
             default="the nominal pose"),
        _vec("q", NUM_JOINTS, "rad", "the legs at these joint angles (wire order), clamped into the joint ranges; "
             "instead of `pose` (`q` wins when both are given)", optional=True),
        _opt("pitch_rad", "number", "rad", "extra pitch of the whole robot from balanced", default="0"),
        _opt("yaw_rad", "number", "rad", "heading", default="0"),
        _opt("x_m", "number", "m", "position on the ground", default="0"),
        _opt("y_m", "number", "m", "position on the ground", default="0"),
        _opt("hold", "boolean", "", "keep the base on its support until `release`", default="true"),
        _opt("seed", "integer", "", "restart the sensor noise's random sequence from this seed (≥ 0)",
             default="the sequence goes on"),
    ), reply=(
        _vec("q", NUM_JOINTS, "rad", "the joint angles placed"),
        _vec("base_position_m", 3, "m", "the base origin placed, world"),
        _m("hold", "boolean", "", "the base is on its support"),
        _m("t_s", "number", "s", "simulated time of the reset: ground truth stamped earlier is of the robot before it"),
    )),
    Operation("release", "Removes the support (the base falls free: balance first).", reply=(
        _m("held", "boolean", "", "false"),)),
    Operation("push", "A force at the base's centre of mass.", request=(
        _vec("force_n", 3, "N", "the force, world axes, at most 2000 N", optional=True, default="[0, 0, 0]"),
        _opt("duration_s", "number", "s", "for this long, 0 < duration ≤ 2", default="0.1"),
    ), reply=(_m("pushing_until_s", "number", "s", "simulated time the push ends"),)),
    Operation("terrain", "Replaces the terrain (the robot stays where it is).", request=(
        _opt("kind", "string", "", "the terrain", choices=_TERRAIN_KINDS, default="flat"),
        _opt("angle_deg", "number", "°", "`slope`: its angle, uphill forward positive, within ±30", default="0"),
        _opt("height_m", "number", "m", "`step`, `barrier`: its height, 0 < height ≤ 0.5", default="0.05"),
        _opt("distance_m", "number", "m", "`step`, `barrier`: where it begins, ahead of the origin", default="1"),
        _opt("depth_m", "number", "m", "`barrier`: its depth along x", default="0.05"),
        Member("obstacles", "array", "", "`obstacles`: boxes on flat ground", optional=True, default="none",
               items=_obj("", "a box", _m("x_m", "number", "m", "its centre, world x"),
                          _m("y_m", "number", "m", "its centre, world y"),
                          _vec("size_m", 3, "m", "its size x, y, z", optional=True, default="[0.2, 0.2, 0.3]"))),
    ), reply=_TERRAIN),
    Operation("lock", "Locks those joint kinds of both legs where they are (6-DOF: hip roll and yaw; 8-DOF: hip yaw): "
                      "the command no longer reaches them and their motors hold the angle at 400 N·m/rad within their "
                      "torque limits. Lock the controller's plan too (`rpc/mode` `lock`).", request=(
        _strings("joints", "the joint kinds to lock; `[]` unlocks", LOCKABLE_KINDS),
    ), reply=(_strings("locked", "the joint kinds locked now", LOCKABLE_KINDS),)),
    Operation("status", "The simulator's state.", reply=(
        _m("t_s", "number", "s", "simulated time"),
        _m("seq", "integer", "", "seq of the last state sent"),
        _m("timing", "string", "", "`--timing`", choices=("realtime", "lockstep")),
        _m("damping", "boolean", "", "the motors damp (no command yet, `enable` clear, or the watchdog tripped)"),
        *_INTAKE,
        _m("last_command_t_s", "number|null", "s", "simulated time of the tick the last fresh command arrived in"),
        _map("decode_errors", "type", "rejected inputs since start by error type (the error table's): command "
             "payloads and rpc/sim requests alike", _m("", "integer")),
        _obj("terrain", "the terrain (as `terrain`'s reply)", *_TERRAIN),
        TRUTH,
        _vec("applied_tau_nm", NUM_JOINTS, "N·m", "the torques the motors applied in the last tick, wire order"),
        _ZENOH,
    )),
    Operation("stats", "State→command latency as the simulator sees it.", request=(
        _opt("clear", "boolean", "", "true: clear the statistics after this reply's"),
    ), reply=_LATENCY),
))


# --- rpc/bridge -------------------------------------------------------------------------------

_BRIDGE_STATUS = (
    _m("enabled", "boolean", "", "the motors are in motor mode"),
    _m("damping", "boolean", "", "the motors damp: no valid command, `enable` clear, emergency stop or a fault latched"),
    _m("estop", "boolean", "", "the bridge's emergency stop is latched"),
    _map("faults", "fault", "latched faults, key → description; keys `imu`, `silent:<joint>`, `flags:<joint>`, "
         "`hot:<joint>`, `ethercat:<slave>`, `busoff:<channel>`", _m("", "string")),
    _m("seq", "integer", "", "seq of the last state sent"),
    *_INTAKE,
    _m("can_frames_sent", "integer", "", "motor frames sent since start (either transport)"),
    _m("transport", "string", "", "the motors' transport", choices=("can", "ethercat")),
    _m("rate_hz", "number", "Hz", "the loop's rate (the configuration's `rate_hz`)"),
    _m("compiled_codec", "boolean", "", "the motor frames are coded, and the CAN wires driven, by the compiled "
                                        "module (else in Python: the module not built yet, or a bus that is no "
                                        "datagram wire)"),
    _m("late_replies", "integer", "", "commands sent to a motor whose reply to the one before had not come: a bus "
                                      "over its load at run time, a slow motor (each also in `buses`)"),
    _map("buses", "bus", "each CAN wire (a channel, or an EtherCAT slave's CAN node) with its budget",
         _obj("", "", _m("motors", "integer", "", "motors on it"),
              _m("load", "number", "", "share of the wire its frames take at `rate_hz`, worst-case stuffing"),
              _m("max_rate_hz", "number", "Hz", "the highest rate it carries under the configured load limit"),
              _m("late_replies", "integer", "", "its motors' late replies"),
              _m("error_frames", "integer", "", "error frames received on it (CAN transport)"),
              _m("bus_off", "boolean", "", "its controller is bus-off (CAN transport)"))),
    _obj("ethercat", "the EtherCAT master's counters", _m("exchanges", "integer", "", "process-data exchanges"),
         _m("lost_exchanges", "integer", "", "exchanges whose frame did not come back"),
         _m("recoveries", "integer", "", "slaves brought back to OP"),
         _strings("slave_states", "each slave's state (`OP`, `SAFE_OP`…)"),
         optional=True, when="`transport` is `ethercat`"),
    _m("emulated_ring_cpu_s", "number", "s", "CPU time the emulated EtherCAT slaves and their motors took in the "
                                             "bridge's process", optional=True,
       when="`--emulate` over `ethercat` (a fake master)"),
    _obj("imu", "the IMU driver's counters",
         _m("samples", "integer", "", "data samples received"),
         _m("garbage_bytes", "integer", "", "bytes skipped outside packets"),
         _m("checksum_errors", "integer", "", "packets with a bad checksum"),
         _m("truncated", "integer", "", "packets cut short"),
         _m("malformed", "integer", "", "packets with bad fields"),
         _m("overflow_bytes", "integer", "", "bytes dropped from a full buffer"),
         _m("age_s", "number", "s", "since the last sample (at most 10⁶)"),
         _m("timeout_s", "number", "s", "silent this long is a fault")),
    _ERRORS,
    _map("motors", "joint", "each motor's latest reply", _obj("", "", _m(
        "position_rad", "number", "rad", "the motor's position (its own frame: before the joint's direction and zero "
                                         "offset)"),
        _m("temperature_c", "number|null", "°C", "its temperature (null before its first reply)"),
        _m("faults", "integer", "bits", "its fault byte (1 over-temperature, 2 over-current, 4 under-voltage, 8 encoder)"),
        _m("replies", "integer", "", "replies received"))),
    _m("emulated", "boolean", "", "the devices are emulated (`--emulate`)"),
)
BRIDGE_RPC = Rpc("rpc/bridge", by_op=True, operations=(
    Operation("enable", "Enters motor mode: every motor must answer within 0.2 s, else a `MotorTimeoutError` naming the "
                        "silent ones; refused while the bridge's emergency stop is latched.", reply_like="status"),
    Operation("disable", "Leaves motor mode (also done when the bridge stops).", reply_like="status"),
    Operation("estop", "Latches the bridge's emergency stop: the motors damp until `clear_estop`.", reply_like="status"),
    Operation("clear_estop", "Clears it.", reply_like="status"),
    Operation("clear_faults", "Clears the latched faults that are gone (one still present latches again at once).",
              reply_like="status"),
    Operation("status", "The bridge's state.", reply=_BRIDGE_STATUS),
    Operation("stats", "State→command latency as the bridge sees it, and its own work per tick.", request=(
        _opt("clear", "boolean", "", "true: clear the statistics after this reply's"),
    ), reply=_LATENCY + (_obj("work_us", "per tick: devices read, state out, motors sent, over the latest 600000 ticks",
                              *_PCT),)),
    Operation("emulate", "Fault injection into the emulated devices (`--emulate` only).", request=(
        _opt("imu_stall", "boolean", "", "true: the IMU stops sending; false: it resumes"),
        _opt("imu_garbage_bytes", "integer", "", "the IMU sends this many random bytes"),
        _map("motor_silent", "joint", "true: that motor stops replying; false: it replies again", _m("", "boolean"),
             optional=True),
        _map("motor_temperature_c", "joint", "that motor reports this temperature [°C]", _m("", "number"), optional=True),
        _opt("stats", "boolean", "", "true: add what the motor emulator received (counted once the frames in flight "
                                     "have landed, the bridge's loop held 0.3 s at most)"),
        _map("bus_off", "channel", "true: that CAN wire goes bus-off (an error frame says so); false: restarted",
             _m("", "boolean"), optional=True),
        _map("bus_errors", "channel", "an error-frame burst of this many frames on that CAN wire", _m("", "integer"),
             optional=True),
        _map("bus_foreign_frames", "channel", "another device's frames on that CAN wire each cycle (0: none): the bus "
             "over its load", _m("", "integer"), optional=True),
    ), reply=(
        _opt("emulator_frames", "integer", "", "frames the motor emulator received; compares exactly with the same "
             "reply's `can_frames_sent`", when="the request has `\"stats\": true`"),
        _opt("emulator_commands", "integer", "", "of them, command frames", when="the request has `\"stats\": true`"),
    ), reply_like="status"),
))


# --- rpc/kinematics/<query> -------------------------------------------------------------------

def _left_right(name, unit, meaning) -> Member:
    return _obj(name, meaning, _m("left", "number", unit, "left leg"), _m("right", "number", unit, "right leg"))


def _pair(name, unit, meaning) -> Member:
    """Two 3-vectors (left, right)."""
    return Member(name, "array", unit, meaning, length=2, items=Member("", "array", items=Member("", "number"), length=3))


_GAIN = (
    _m("source", "string", "", "`pose`: the gain at the given `q`; `current`: the one in use", choices=("pose", "current")),
    _vec("k_forward", 4, "SI", "forward LQR gain on x, ẋ, θ, θ̇"),
    _vec("k_yaw", 2, "SI", "yaw LQR gain on ψ, ψ̇"),
    _m("theta_eq_rad", "number", "rad", "the pendulum's equilibrium tilt (0 on level ground)"),
    _m("torque_eq_nm", "number", "N·m", "the wheel torque at that equilibrium"),
    _m("in_range", "boolean", "", "the pose is inside the gain schedule's range"),
)
KINEMATICS_RPC = Rpc("rpc/kinematics/<query>", by_op=False, operations=(
    Operation("fk", "Frame placements in the base frame.", request=(
        _Q, _strings("frames", "frame names", optional=True, default="`imu`, `left_wheel_center`, `right_wheel_center`"),
    ), reply=(_map("frames", "frame", "each frame asked for", _obj(
        "", "", _vec("position_m", 3, "m", "its origin, base frame"),
        Member("rotation", "array", "1", "its rotation in the base frame, row-major 3 × 3", length=3,
               items=Member("", "array", items=Member("", "number"), length=3)))),)),
    Operation("ik", "The legs' joint angles for a pose.", request=(
        _opt("pose", "object", "", "the pose", members=POSE, default="every field at its default"),
    ), reply=(
        _vec("q", NUM_JOINTS, "rad", "the joint angles, wire order (the wheels 0)"),
        _map("joints", "joint", "the same by joint name", _m("", "number", "rad")),
        _obj("reachable", "each leg reached the pose", _m("left", "boolean", "", "left leg"),
             _m("right", "boolean", "", "right leg")),
        _left_right("position_error_m", "m", "each wheel centre's distance from its target"),
        _left_right("heading_error_rad", "rad", "each wheel's heading error"),
        _left_right("camber_error_rad", "rad", "each wheel's camber error"),
    )),
    Operation("pendulum", "The equivalent pendulum of a pose (the paper's equation 1), evaluated with the base's z axis "
                          "as the ground normal. Vectors in the base frame.", request=(_Q,), reply=(
        _m("m_p", "number", "kg", "mass above the wheels"),
        _m("I_p", "number", "kg·m²", "its inertia about the axle-parallel axis through its centre of mass"),
        _m("l_p", "number", "m", "axle midpoint to its centre of mass, perpendicular to the axle"),
        _m("tilt_offset_rad", "number", "rad", "its tilt (axle midpoint → centre of mass) from the base's z axis, about "
           "the axle, positive forward: the controller's θ (telemetry lqr_state[2] and pendulum[3]) is this plus the "
           "base's pitch about the axle, so θ − pitch on level ground with both legs alike"),
        _vec("com", 3, "m", "its centre of mass"),
        _vec("axle_midpoint", 3, "m", "midpoint of the wheel centres"),
        _vec("axle_axis", 3, "1", "unit, right wheel centre → left"),
        _vec("forward_axis", 3, "1", "unit, x of the axle frame (axle_axis × normal_axis)"),
        _vec("normal_axis", 3, "1", "unit, the ground normal made perpendicular to the axle"),
        _m("wheel_mass", "number", "kg", "both wheels together"),
        _m("wheel_spin_inertia", "number", "kg·m²", "both wheels together, each about its own axle"),
        _m("wheel_radius", "number", "m", "wheel radius"),
        _m("wheel_track", "number", "m", "distance between the contact points along the axle"),
        _m("yaw_inertia", "number", "kg·m²", "whole robot about the normal through the axle midpoint"),
        _pair("wheel_centers", "m", "left, right wheel centres"),
        _pair("wheel_axles", "1", "left, right unit wheel axles, pointing left"),
        _pair("contact_points", "m", "left, right contact points"),
    )),
    Operation("com", "Total mass and centre of mass of a pose.", request=(_Q,), reply=(
        _m("mass_kg", "number", "kg", "the whole robot"),
        _vec("com_m", 3, "m", "its centre of mass, base frame"),
    )),
    Operation("limits", "Every joint's limits.", reply=(Member("joints", "array", "", "wire order", items=_obj(
        "", "", _m("name", "string", "", "the joint"),
        _m("lower_rad", "number|null", "rad", "range lower end (null: unbounded, the wheels)"),
        _m("upper_rad", "number|null", "rad", "range upper end (null: unbounded)"),
        _m("velocity_rad_s", "number", "rad/s", "velocity limit"),
        _m("effort_nm", "number", "N·m", "peak torque"))),)),
    Operation("gains", "The scheduled LQR gain at a pose; without `q`, the gain the controller uses now (an "
                       "InvalidInputError when it is not balancing).", request=(
        _opt("q", "array|object", "rad", "the pose, as above", default="the gain in use",
             shape="array[10] of number, or object {<joint>: number}"),
    ), reply=_GAIN),
))

RPCS: tuple[Rpc, ...] = (MODE_RPC, SIM_RPC, BRIDGE_RPC, KINEMATICS_RPC)

#: The emergency stop message (key ``estop``, JSON): any sample on that key latches the stop, and
#: one that is not this object is counted as an error and obeyed all the same.
ESTOP_MESSAGE: tuple[Member, ...] = (
    _opt("source", "string", "", "who or what stops the robot (it goes into the `estop` event)"),
)
assert tuple(o.op for o in KINEMATICS_RPC.operations) == KINEMATICS_QUERIES


# --- events -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Event:
    source: str
    kind: str
    meaning: str
    members: tuple[Member, ...] = ()  # besides source, kind, message (and t_s where ``stamped``)
    stamped: bool = False  # carries ``t_s``


EVENT_COMMON = (_m("source", "string", "", "the service: `controller`, `simulator`, `bridge`, `recorder`, `launcher`"),
                _m("kind", "string", "", "as below"), _m("message", "string", "", "what happened, for people"))
_T = "robot time of the last state, null before the first"
EVENTS: tuple[Event, ...] = (
    Event("controller", "mode", "a mode change (`message` says why)",
          (_m("mode", "string", "", "the new mode"), _m("previous", "string", "", "the one left")), True),
    Event("controller", "mode_refused", "a teleop `mode_request` refused (`message` says why)", stamped=True),
    Event("controller", "estop", "an emergency stop latched", stamped=True),
    Event("controller", "estop_cleared", "it was cleared (the controller stays in DAMP)", stamped=True),
    Event("controller", "teleop_dropped", "teleop messages were dropped as stale (told at the 1st, 2nd, 4th, 8th … "
                                          "one): `message` gives the latest one's clock offset",
          (_m("stale", "integer", "", "stale messages so far"), _m("replayed", "integer", "", "replayed ones so far")), True),
    Event("controller", "lock", "the legs' plan changed", (_strings("locked", "the joint kinds locked now"),), True),
    Event("controller", "slope", "the slope balanced for changed", (_m("slope_deg", "number", "°", "the slope"),), True),
    Event("controller", "manoeuvre", "a manoeuvre started (with `duration_s`), finished (with `finished`: true) or was "
                                     "dropped on leaving SLIDE (neither)",
          (_m("name", "string", "", "the manoeuvre"), _opt("duration_s", "number", "s", "", when="started"),
           _opt("finished", "boolean", "", "true", when="finished")), True),
    Event("controller", "walk", "in WALK, the walking policy started after the stance",
          (_m("phase", "string", "", "`WALK`"),), True),
    Event("controller", "handover", "in WALK, the walking or the sideways policy takes over",
          (_m("policy", "string", "", "", choices=("walk", "sideways")),
           _m("mirrored", "boolean", "", "it acts on the robot's mirror image")), True),
    Event("controller", "jump", "in JUMP, touchdown", (_m("flight_s", "number", "s", "time in the air"),), True),
    Event("controller", "recovery", "the push recovery engaged (a disturbance beyond the nominal LQR's region) or, "
                                    "calm again, hands back to the nominal LQR where the robot came to rest",
          (_m("engaged", "boolean", "", "true: engaged, false: handing back"),), True),
    Event("controller", "limited", "the holder's speed or yaw rate went beyond the drive envelope (limited to it; "
                                   "telemetry bit 3 while it lasts) or came back within it",
          (_m("bits", "integer", "", "the bounds acting: 1 speed, 2 yaw rate, 4 sideways acceleration; 0 within again"),),
          True),
    Event("simulator", "watchdog", "no valid command for 20 ticks: the motors damp",
          (_m("t_s", "number", "s", "simulated time"),
           _m("last_command_t_s", "number|null", "s", "simulated time the last fresh command arrived")), False),
    Event("simulator", "sim_reset", "the robot was reset (`rpc/sim` `reset`)",
          (_vec("base_position_m", 3, "m", "the base origin placed"), _m("hold", "boolean", "", "on its support")), False),
    Event("bridge", "fault", "a fault latched (the motors damp until `clear_faults` finds it gone)",
          (_m("fault", "string", "", "its key, as in `status.faults`"),)),
    Event("bridge", "enabled", "the motors entered motor mode"),
    Event("bridge", "disabled", "the motors left motor mode"),
    Event("bridge", "estop", "the bridge's emergency stop latched"),
    Event("bridge", "watchdog", "no valid command for the watchdog's ticks: the motors damp"),
    Event("bridge", "bus_late", "motors' replies came later than a period, over 1 % of the commands of a second (at most "
                                "one event a second, with the count; every late reply is counted in `status`)",
          (_m("late_replies", "integer", "", "late replies since the last such event"),
           _strings("buses", "the buses they were on"))),
    Event("bridge", "bus_errors", "error frames on a CAN wire (at most one event a second, with the count)",
          (_m("error_frames", "integer", "", "error frames since the last such event"),
           _strings("buses", "the buses they were on"))),
    Event("recorder", "recording_stopped", "the recording ended early (the disk full or the file size limit near: the "
                                           "file finished with its summary; a failed write: cut at its last whole record) or "
                                           "did not start; the stack goes on",
          (_m("path", "string", "", "the file"), _m("reason", "string", "", "why, for people"))),
    Event("launcher", "process_died", "a process of the stack died; `action` is what `whleaper up` does about it "
                                      "(docs/operating.md, when a process dies)",
          (_m("process", "string", "", "its name: `router`, `simulator`, `bridge`, `controller`, `teleop`, `dashboard`, "
                                       "`recorder`"),
           _m("exit_code", "integer|null", "", "its exit code (negative: the signal that ended it); null: it did not "
                                              "come back from a restart"),
           _m("action", "string", "", "", choices=("restart", "end", "report")))),
    Event("launcher", "process_restarted", "a dead process is running again",
          (_m("process", "string", "", "its name"), _m("pid", "integer", "", "the new process"),
           _m("restarts", "integer", "", "its restarts within the last 60 s"),
           _m("exit_code", "integer", "", "the exit code of the one that died"))),
)


# --- checking requests and replies --------------------------------------------------------------

def _kind(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "object"
    return type(value).__name__


def _matches(types: list[str], kind: str) -> str | None:
    """The alternative of ``types`` a value of JSON ``kind`` is, or None."""
    for t in types:
        if t == kind or (t == "number" and kind == "integer"):
            return t
    return None


def type_text(m: Member) -> str:
    """The member's type in words (the document's type column)."""
    if m.shape:
        return m.shape
    out = []
    for t in m.type.split("|"):
        if t == "array":
            n = f"[{m.length}]" if m.length is not None else ""
            out.append(f"array{n} of {type_text(m.items)}" if m.items is not None else f"array{n}")
        elif t == "object" and m.items is not None:
            out.append(f"object {{{m.items.name}: {type_text(m.items)}}}")
        elif t == "string" and m.choices:
            out.append("string: " + ", ".join(f"`{c}`" for c in m.choices))
        else:
            out.append(t)
    return " or ".join(out)


def _check_value(m: Member, value, what: str, path: str) -> None:
    kind = _kind(value)
    t = _matches(m.type.split("|"), kind)
    if t is None:
        raise InvalidInputError(f"{what}: {path}: expected {type_text(m)}, got {kind} {value!r:.40}")
    if kind == "number" and not math.isfinite(value):
        raise NonFiniteInputError(f"{what}: {path}: non-finite value {value}")
    if kind == "string" and m.choices and value not in m.choices:
        raise InvalidInputError(f"{what}: {path}: {value!r} is not one of {', '.join(m.choices)}")
    if t == "array":
        if m.length is not None and len(value) != m.length:
            raise ShapeMismatchError(f"{what}: {path}: expected {m.length} elements, got {len(value)}")
        if m.items is not None:
            for i, v in enumerate(value):
                _check_value(m.items, v, what, f"{path}[{i}]")
    elif t == "object":
        if m.members:
            check_members(m.members, value, what, f"{path}.")
        elif m.items is not None:
            for k, v in value.items():
                _check_value(m.items, v, what, f"{path}.{k}")


def check_members(members: tuple[Member, ...], obj: dict, what: str, prefix: str = "") -> None:
    """``obj`` has only ``members``' keys, all the required ones, each of its type: an
    InvalidInputError saying what is wrong otherwise (ShapeMismatchError for an array of the wrong
    length, NonFiniteInputError for a number that is not finite)."""
    names = [m.name for m in members]
    unknown = set(obj) - set(names)
    if unknown:
        where = f"{what}: {prefix[:-1]}" if prefix else what
        raise InvalidInputError(f"{where}: unknown field(s) {sorted(unknown)}; fields are {sorted(names) or 'none'}")
    for m in members:
        if m.name in obj:
            _check_value(m, obj[m.name], what, f"{prefix}{m.name}")
        elif not m.optional:
            raise InvalidInputError(f"{what}: {prefix}{m.name} is required")


def check_request(rpc: Rpc, op: str, request: dict, what: str) -> None:
    """``request`` (without its ``op``) is as ``rpc``'s ``op`` takes it (see :func:`check_members`)."""
    body = {k: v for k, v in request.items() if not (rpc.by_op and k == "op")}
    check_members(rpc.op(op).request, body, what)


def check_op_request(rpc: Rpc, request: dict) -> str:
    """The ``op`` of a request to an RPC that takes one (``rpc/sim``, ``rpc/bridge``), after
    checking that it is one of ``rpc``'s and that the request is as that op takes it: no field the
    op does not take (a misnamed field is refused, never ignored), every required one, each of its
    type. InvalidInputError otherwise, before anything is applied."""
    op = request.get("op")
    ops = [o.op for o in rpc.operations]
    if op not in ops:
        raise InvalidInputError(f"op {op!r}: expected {', '.join(ops)}")
    names = {m.name for m in rpc.op(op).request}
    unknown = set(request) - names - {"op"}
    if unknown:
        raise InvalidInputError(f"{op}: unknown fields {sorted(unknown)}; it takes {sorted(names) or 'none'}")
    check_request(rpc, op, request, op)
    return op


def _problems(m: Member, value, path: str, present: frozenset[str], out: list[str]) -> None:
    kind = _kind(value)
    t = _matches(m.type.split("|"), kind)
    if t is None:
        out.append(f"{path}: {kind}, the schema says {m.type}")
        return
    if kind == "string" and m.choices and value not in m.choices:
        out.append(f"{path}: {value!r} not among {m.choices}")
    if t == "array":
        if m.length is not None and len(value) != m.length:
            out.append(f"{path}: {len(value)} elements, the schema says {m.length}")
        if m.items is not None:
            for v in value:
                _problems(m.items, v, f"{path}[]", present, out)
    elif t == "object":
        if m.members:
            _object_problems(m.members, value, path, present, out)
        elif m.items is not None:
            for v in value.values():
                _problems(m.items, v, f"{path}.{m.items.name}", present, out)


def _object_problems(members, obj: dict, path: str, present: frozenset[str], out: list[str]) -> None:
    prefix = f"{path}." if path else ""
    expected = {m.name for m in members if not m.optional or f"{prefix}{m.name}" in present}
    allowed = {m.name for m in members}
    for k in sorted(set(obj) - allowed):
        out.append(f"{prefix}{k}: not in the schema")
    for k in sorted(expected - set(obj)):
        out.append(f"{prefix}{k}: missing")
    for m in members:
        if m.name in obj and m.name not in expected:
            out.append(f"{prefix}{m.name}: present, but the schema has it only when {m.when}")
        if m.name in obj:
            _problems(m, obj[m.name], f"{prefix}{m.name}", present, out)


def reply_problems(rpc: Rpc, op: str, reply: dict, present=()) -> list[str]:
    """How ``reply`` differs from the schema of ``rpc``'s ``op``: keys missing or not in it, at any
    depth, and values of another type. ``present``: the optional keys (dotted paths) this reply
    should carry; every other optional key must be absent. [] when it matches exactly."""
    out: list[str] = []
    _object_problems(rpc.op(op).reply_members(rpc), reply, "", frozenset(present), out)
    return out


# --- the document -----------------------------------------------------------------------------

def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _rows(m: Member, path: str, request: bool) -> list[str]:
    if request:
        need = "no" + (f" ({m.default})" if m.default else "") if m.optional else "yes"
        row = [f"`{path}`", _cell(type_text(m)), m.unit, _cell(need), _cell(m.meaning)]
    else:
        meaning = m.meaning + (f" — only when {m.when}" if m.optional else "")
        row = [f"`{path}`", _cell(type_text(m)), m.unit, _cell(meaning)]
    lines = ["| " + " | ".join(row) + " |"]
    children: tuple[Member, ...] = ()
    if m.members:
        children, sub = m.members, path
    elif m.items is not None and m.items.members:
        children = m.items.members
        sub = f"{path}[]" if m.type == "array" else f"{path}.{m.items.name}"
    for c in children:
        lines += _rows(c, f"{sub}.{c.name}", request)
    return lines


def _table(members, request: bool) -> list[str]:
    head = ["| field | type | unit | required | meaning |", "| --- | --- | --- | --- | --- |"] if request else \
        ["| key | type | unit | meaning |", "| --- | --- | --- | --- |"]
    return head + [line for m in members for line in _rows(m, m.name, request)]


def rpc_tables(rpc: Rpc) -> str:
    """The request and reply tables of every op of ``rpc``."""
    lines: list[str] = []
    for o in rpc.operations:
        if rpc.by_op:
            lines += [f"#### `{o.op}`", ""]
        elif o.op:
            lines += [f"#### `{rpc.key.replace('<query>', o.op)}`", ""]
        lines += [o.summary, ""]
        if o.request:
            lines += ["Request" + (f" (besides `\"op\": \"{o.op}\"`)" if rpc.by_op else "") + ":", ""]
            lines += _table(o.request, True) + [""]
        else:
            lines += [f"Request: `{{\"op\": \"{o.op}\"}}`, no other field." if rpc.by_op else "Request: `{}`, no field.", ""]
        if o.reply_like and not o.reply:
            lines += [f"Reply: as `{o.reply_like}`.", ""]
        elif o.reply_like:
            lines += [f"Reply: as `{o.reply_like}`, plus:", ""] + _table(o.reply, False) + [""]
        else:
            lines += ["Reply:", ""] + _table(o.reply, False) + [""]
    return "\n".join(lines).rstrip()


def events_table() -> str:
    lines = ["Every event has " + ", ".join(f"`{m.name}` ({m.meaning})" for m in EVENT_COMMON) + "; the "
             f"controller's also `t_s` ({_T}). The other keys:", "",
             "| source | kind | meaning | other keys |", "| --- | --- | --- | --- |"]
    for e in EVENTS:
        keys = "; ".join(f"`{m.name}` ({type_text(m)}{', ' + m.unit if m.unit else ''}"
                         f"{': ' + m.meaning if m.meaning else ''}{', when ' + m.when if m.when else ''})"
                         for m in e.members)
        lines.append(f"| {e.source} | `{e.kind}` | {_cell(e.meaning)} | {_cell(keys) or '—'} |")
    return "\n".join(lines)


def errors_table() -> str:
    lines = ["| type | a kind of | reaches the client as | causes |", "| --- | --- | --- | --- |"]
    for e in error_types.ERROR_TYPES:
        lines.append(f"| `{e.name}` | {f'`{e.parent}`' if e.parent else '—'} | {' and '.join(e.delivery)} | "
                     f"{_cell(e.causes)} |")
    return "\n".join(lines)


def sections() -> dict[str, str]:
    """The generated sections of docs/protocol.md, by marker name (the binary layouts' aside)."""
    return {"errors": errors_table(), "events": events_table(),
            "default pose": f"A kinematics query without `q` takes the default pose, and a `q` given as an object "
                            f"takes it for the joints it leaves out: {default_pose_text()}.",
            **{rpc.key: rpc_tables(rpc) for rpc in RPCS}}
