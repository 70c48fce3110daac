"""docs/protocol.md as a client in another language reads it: every RPC's request fields and reply
keys, the events and the error types come from one definition each (whleaper/wire/schema.py,
whleaper/wire/error_types.py), the code does what those say, and the running stack's replies have
exactly the keys of their tables."""

import ast
import importlib
import inspect
import math

import numpy as np
import pytest
from conftest import wait_until

from whleaper.errors import InternalError, InvalidInputError, NonFiniteInputError, ShapeMismatchError, WhleaperError
from whleaper.modes.controller import Controller
from whleaper.modes.teleop import TeleopFilter, TeleopLimits
from whleaper.net.client import RpcError, StackClient
from whleaper.net.processes import Stack
from whleaper.resources import REPO_ROOT
from whleaper.wire import error_types, schema
from whleaper.wire import messages as m
from whleaper.wire.error_types import ERROR_TYPES, reportable
from whleaper.wire.schema import BRIDGE_RPC, EVENTS, KINEMATICS_RPC, MODE_RPC, SIM_RPC, check_request, reply_problems

TABLE = {e.name: e for e in ERROR_TYPES}


def _class(e: error_types.ErrorType) -> type:
    return getattr(importlib.import_module(e.module), e.name)


# --- error types ------------------------------------------------------------------------------

def test_every_error_type_of_the_table_exists_where_it_says_and_derives_from_its_parent():
    for e in ERROR_TYPES:
        cls = _class(e)
        assert isinstance(cls, type) and issubclass(cls, WhleaperError), e
        if e.parent:
            assert issubclass(cls, _class(TABLE[e.parent])), e
        assert e.delivery and set(e.delivery) <= {error_types.REPLY, error_types.DROPPED}, e
        assert reportable(cls("x")).__class__ is cls  # told as itself
    # every decoder error is in the table (they are what a binary payload is dropped for)
    for cls in (m.DecodeError, *m.DecodeError.__subclasses__()):
        assert cls.__name__ in TABLE


#: The modules a request or a payload goes through on its way in: the decoders, the RPC handlers
#: and what they call.
REQUEST_PATH = ["whleaper.wire.messages", "whleaper.wire.rpc", "whleaper.wire.schema", "whleaper.wire.keys",
                "whleaper.net.transport", "whleaper.modes.controller", "whleaper.modes.teleop",
                "whleaper.modes.manoeuvres", "whleaper.modes.jump", "whleaper.control.core", "whleaper.control.ik",
                "whleaper.control.pendulum", "whleaper.control.lqr", "whleaper.control.wip", "whleaper.model.robot",
                "whleaper.sim.world", "whleaper.walking.walker", "services.controller", "services.simulator",
                "services.bridge", "services.hardware.motors", "services.hardware.ethercat", "services.hardware.imu"]
#: Raised only while a service starts (it then exits), never to a client.
START_UP_ONLY = {"ModelConfigurationError": "loading the robot description",
                 "MissingWheelJointError": "loading the robot description",
                 "ParameterError": "loading the robot parameters",
                 "PolicyFileError": "loading a walking policy",
                 "DeviceNotFoundError": "opening the bridge's devices",
                 "EthercatError": "bringing the EtherCAT slaves to OP",
                 "ImuNotRespondingError": "configuring the IMU"}


def _raised_classes(module) -> set[type]:
    """The exception classes ``raise X(…)`` / ``raise X`` names in ``module``'s source."""
    tree = ast.parse(inspect.getsource(module))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Raise) and node.exc is not None:
            target = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
            if isinstance(target, ast.Name) and isinstance(getattr(module, target.id, None), type):
                out.add(getattr(module, target.id))
    return out


def test_every_error_the_decoders_and_rpc_handlers_raise_is_in_the_table():
    seen = set()
    for name in REQUEST_PATH:
        for cls in _raised_classes(importlib.import_module(name)):
            if not issubclass(cls, BaseException):
                continue
            seen.add(cls.__name__)
            if issubclass(cls, WhleaperError) and cls.__name__ not in START_UP_ONLY:
                assert cls.__name__ in TABLE, f"{name} raises {cls.__name__}, which docs/protocol.md's error table lacks"
            elif not issubclass(cls, WhleaperError):  # a service's own fault: told as InternalError
                assert type(reportable(cls("x"))) is InternalError, cls
    # the scan sees what it must (a scan that finds nothing checks nothing)
    assert {"InvalidInputError", "DecodeError", "PayloadSizeError", "ShapeMismatchError", "UnknownJointError",
            "UnknownFrameError", "MotorTimeoutError"} <= seen
    # a subclass not in the table is told as its nearest documented ancestor
    from whleaper.walking.policy import PolicyFileError
    told = reportable(PolicyFileError("bad file"))
    assert type(told) is InvalidInputError and str(told) == "bad file"


# --- events -----------------------------------------------------------------------------------

_EMITTERS = {"controller": ("whleaper/modes/controller.py", "_event"), "simulator": ("services/simulator.py", "event"),
             "bridge": ("services/bridge.py", "event"), "launcher": ("whleaper/net/supervision.py", "event"),
             "recorder": ("clients/record.py", "event")}


def _emitted() -> dict[tuple[str, str], set[str]]:
    """(source, kind) → the keyword names of every call that publishes such an event."""
    out: dict[tuple[str, str], set[str]] = {}
    for source, (path, method) in _EMITTERS.items():
        tree = ast.parse((REPO_ROOT / path).read_text())
        for node in ast.walk(tree):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == method
                    and node.args and isinstance(node.args[0], ast.Constant)):
                keys = out.setdefault((source, node.args[0].value), set())
                keys.update(k.arg if k.arg is not None else "**" for k in node.keywords)
    return out


def test_the_events_the_code_publishes_are_the_documented_ones_with_their_keys():
    emitted = _emitted()
    documented = {(e.source, e.kind): e for e in EVENTS}
    assert set(emitted) == set(documented)
    for key, keys in emitted.items():
        names = {mm.name for mm in documented[key].members}
        if "**" in keys:  # sim_reset: the reset reply's keys but q and t_s (the reply's time is no part of the event)
            assert key == ("simulator", "sim_reset")
            keys = (keys - {"**"}) | {mm.name for mm in SIM_RPC.op("reset").reply if mm.name not in ("q", "t_s")}
        assert keys == names, key
    assert all(e.stamped == (e.source == "controller") for e in EVENTS)  # the controller's _event adds t_s


# --- what the schema says against the code ------------------------------------------------------

def test_the_schema_describes_the_code_it_stands_for():
    from whleaper.control.ik import PoseCommand
    from whleaper.control.pendulum import EquivalentPendulum
    from whleaper.devices import mit_can
    from whleaper.sim import world
    from whleaper.wire.recording import JSON_TOPICS
    terrain = set(inspect.signature(world.SimWorld.set_terrain).parameters) - {"self"}
    assert {mm.name for mm in SIM_RPC.op("terrain").request} == terrain
    assert schema.LOCKABLE_KINDS == world.LOCKABLE
    assert set(schema.POSE_FIELDS.values()) <= set(PoseCommand.__dataclass_fields__)
    assert [mm.name for mm in KINEMATICS_RPC.op("pendulum").reply] == list(EquivalentPendulum.__slots__)
    assert set(JSON_TOPICS["sim/truth"][1]["properties"]) == {mm.name for mm in schema.TRUTH.members}
    doc = dict((f.name, f.doc) for f, _ in m.STATE.ints)["joint_faults"]
    for bit, name in mit_can.FAULT_NAMES.items():
        assert f"{bit} {name}" in doc or f"{bit} {name} as the motor reports it" in doc, name
    for bit in (m.FAULT_LOCKED, m.FAULT_VELOCITY_LIMIT, m.FAULT_HOT, m.FAULT_SILENT):
        assert f"{bit} (" in doc


def test_the_teleop_limits_of_the_document_are_the_controllers():
    limits = TeleopLimits()
    assert limits.fields == m.TELEOP_LIMITS and limits.timeout_s == m.TELEOP_TIMEOUT_S
    assert set(limits.fields) == set(m.TELEOP_VALUES)
    table = m.teleop_limits_table()
    for name, lim in limits.fields.items():
        assert f"| {name} |" in table and f"{lim.lower:.4g} … {lim.upper:.4g}" in table
    # the nominal column is what the controller holds before any message: the Teleop defaults
    f = TeleopFilter()
    assert f.values["height_m"] == m.Teleop(client_id=1).height_m == 0.52 and "| height_m | m | 0.52 |" in table


def test_the_telemetry_pendulum_tilt_is_the_tilt_offset_plus_the_pitch(robot):
    """Telemetry's pendulum[3] is the pendulum evaluated with the world's up axis as the ground
    normal (θ); the kinematics RPC's tilt_offset_rad with the base's z axis: θ − pitch."""
    from whleaper.control.pendulum import equivalent_pendulum
    from whleaper.model.robot import nominal_joint_positions
    q = nominal_joint_positions(robot)
    offset = equivalent_pendulum(robot, q).tilt_offset_rad
    for pitch in (-0.3, 0.0, 0.2):
        up_in_base = np.array([-math.sin(pitch), 0.0, math.cos(pitch)])  # rot_y(pitch)ᵀ z
        theta = equivalent_pendulum(robot, q, up_in_base).tilt_offset_rad
        assert theta == pytest.approx(offset + pitch, abs=1e-9)


# --- requests ---------------------------------------------------------------------------------

@pytest.mark.parametrize("body", [{"mode": 3}, {"mode": 1}, {"mode": True}, {"mode": "STAND"}, {"mode": "fly"},
                                  {"estop": 1}, {"clear_estop": "yes"}, {"stats": 1}, {"clear": 0},
                                  {"lock": "hip_yaw"}, {"lock": ["knee"]}, {"lock": [1]}, {"slope_deg": "5"},
                                  {"slope_deg": True}, {"slope_deg": None}, {"manoeuvre": 3}, {"manoeuvre": "go"},
                                  {"manoeuvre": ["twist"]}, {"modes": "stand"}])
def test_the_mode_rpc_takes_only_what_its_table_says(body):
    with pytest.raises(InvalidInputError) as info:
        check_request(MODE_RPC, "", body, "mode request")
    assert type(info.value) is InvalidInputError, info.value


def test_the_mode_rpc_takes_what_its_table_says():
    for body in ({}, {"mode": "stand"}, {"mode": "damp", "clear_estop": True}, {"lock": []},
                 {"lock": ["hip_roll", "hip_yaw"]}, {"slope_deg": 5}, {"slope_deg": -12.5}, {"manoeuvre": "stop"},
                 {"manoeuvre": {"name": "twist", "period_s": 1}}, {"stats": True, "clear": True}, {"estop": False}):
        check_request(MODE_RPC, "", body, "mode request")


@pytest.mark.parametrize("rpc, op, body, error", [
    (SIM_RPC, "reset", {"pose": {"height_m": "high"}}, InvalidInputError),
    (SIM_RPC, "reset", {"pose": {"tall": 1.0}}, InvalidInputError),
    (SIM_RPC, "reset", {"q": [0.0] * 3}, ShapeMismatchError),
    (SIM_RPC, "reset", {"hold": 1}, InvalidInputError),
    (SIM_RPC, "reset", {"seed": 1.5}, InvalidInputError),
    (SIM_RPC, "push", {"force_n": [1e999, 0, 0]}, NonFiniteInputError),
    (SIM_RPC, "terrain", {"kind": "ice"}, InvalidInputError),
    (SIM_RPC, "terrain", {"kind": "obstacles", "obstacles": [{"x_m": 1.0}]}, InvalidInputError),
    (SIM_RPC, "terrain", {"obstacles": 3}, InvalidInputError),
    (SIM_RPC, "lock", {}, InvalidInputError),
    (SIM_RPC, "lock", {"joints": "hip_yaw"}, InvalidInputError),
    (BRIDGE_RPC, "emulate", {"motor_silent": {"left_knee": 1}}, InvalidInputError),
    (BRIDGE_RPC, "emulate", {"imu_garbage_bytes": "ten"}, InvalidInputError),
    (BRIDGE_RPC, "stats", {"clear": "yes"}, InvalidInputError),
])
def test_sim_and_bridge_requests_are_checked_against_their_tables(rpc, op, body, error):
    with pytest.raises(error) as info:
        check_request(rpc, op, {"op": op, **body}, op)
    assert type(info.value) is error


def test_lock_is_refused_outside_damp_and_stand(robot):
    ctl = Controller(robot)
    for mode in (m.Mode.SLIDE, m.Mode.WALK, m.Mode.JUMP):
        ctl.mode = mode  # the guard alone (entering these modes takes a robot)
        with pytest.raises(InvalidInputError, match=f"only in DAMP or STAND.*in {mode.name}"):
            ctl.lock(["hip_yaw"])
        assert ctl.locked == ()
    for mode in (m.Mode.DAMP, m.Mode.STAND):
        ctl.mode = mode
        assert ctl.lock(["hip_yaw"]) == ("hip_yaw",) and ctl.lock([]) == ()


def test_the_reply_check_finds_missing_extra_conditional_and_mistyped_keys():
    status = {"held": False}
    assert reply_problems(SIM_RPC, "release", status) == []
    assert reply_problems(SIM_RPC, "release", {}) == ["held: missing"]
    assert reply_problems(SIM_RPC, "release", {"held": False, "x": 1}) == ["x: not in the schema"]
    assert reply_problems(SIM_RPC, "release", {"held": 0}) == ["held: integer, the schema says boolean"]
    ok = {"mass_kg": 12.8, "com_m": [0.0, 0.0, 0.1]}
    assert reply_problems(KINEMATICS_RPC, "com", ok) == []
    assert reply_problems(KINEMATICS_RPC, "com", {**ok, "com_m": [0.0]}) == ["com_m: 1 elements, the schema says 3"]
    stats = {"p50": 1.0, "p99": 2.0, "max": 3.0, "ticks": 4}
    problems = reply_problems(MODE_RPC, "", {"compute_us": stats})
    assert "compute_us: present, but the schema has it only when the request has `\"stats\": true`" in problems
    assert "ok: missing" in problems
    nested = reply_problems(KINEMATICS_RPC, "fk", {"frames": {"imu": {"position_m": [0, 0, 0]}}})
    assert nested == ["frames.<frame>.rotation: missing"]


def test_the_document_has_every_generated_section():
    text = m.PROTOCOL_DOC.read_text()
    for name in m.generated_sections():
        assert f"<!-- {name}: begin" in text
    for rpc in schema.RPCS:
        for o in rpc.operations:
            for mm in o.request + o.reply:
                assert f"`{mm.name}`" in text, (rpc.key, o.op, mm.name)
    assert "WALK is not available yet" not in text


# --- the running stack ------------------------------------------------------------------------

CLIENT = 5151


class Checked:
    """A client whose every reply is checked against the schema."""

    def __init__(self, client: StackClient, status_present=()):
        """``status_present``: the optional keys every bridge status carries here (``ethercat``,
        ``emulated_ring_cpu_s``)."""
        self.c = client
        self.checked: set[tuple[str, str]] = set()
        self.status_present = tuple(status_present)

    def _check(self, rpc, op, reply, present) -> dict:
        problems = reply_problems(rpc, op, reply, present)
        assert not problems, (rpc.key, op, problems, reply)
        self.checked.add((rpc.key, op))
        return reply

    def mode(self, body: dict, *present) -> dict:
        return self._check(MODE_RPC, "", self.c.call(self.c.keys.mode, body), present)

    def sim(self, op: str, *present, **fields) -> dict:
        return self._check(SIM_RPC, op, self.c.sim(op, **fields), present)

    def bridge(self, op: str, *present, **fields) -> dict:
        present = present + (self.status_present if op != "stats" else ())
        return self._check(BRIDGE_RPC, op, self.c.call(self.c.keys.bridge, {"op": op, **fields}), present)

    def kinematics(self, query: str, **fields) -> dict:
        return self._check(KINEMATICS_RPC, query, self.c.kinematics(query, **fields), ())

    def refused(self, call, error: str = "InvalidInputError") -> RpcError:
        with pytest.raises(RpcError) as info:
            call()
        assert info.value.type == error and error in TABLE, info.value
        return info.value


def _ops(rpc) -> set[tuple[str, str]]:
    return {(rpc.key, o.op) for o in rpc.operations}


@pytest.mark.process
def test_every_reply_of_the_controller_and_the_simulator_has_exactly_its_schemas_keys(tmp_path):
    empty = tmp_path / "no_policies"  # WALK refused with its reason
    empty.mkdir()
    with Stack(timing="lockstep", controller_args=["--policy-dir", str(empty)]) as stack, \
            StackClient(stack.robot_id, [stack.connect], telemetry=True) as client:
        run = Checked(client)
        # At start: DAMP, the robot on its support (state flag bit 3, the simulator's hold).
        status = run.mode({})
        assert status["mode"] == "DAMP" and run.sim("status")["truth"]["held"]
        run.mode({"stats": True}, "compute_us")
        run.mode({"stats": True, "clear": True}, "compute_us")
        # Kinematics, every query; the default pose is the documented one.
        nominal = run.kinematics("ik")["q"]
        assert run.kinematics("com")["com_m"] != run.kinematics("com", q={"left_knee": 1.5})["com_m"]
        run.kinematics("fk")
        run.kinematics("fk", q=nominal, frames=["imu", "left_wheel_center"])
        run.kinematics("ik", pose={"height_m": 0.45, "split_m": 0.05})
        pend = run.kinematics("pendulum")
        assert pend == run.kinematics("pendulum", q=[-math.pi / 6 if "pitch" in n else math.pi / 3 if "knee" in n else 0.0
                                                     for n in m.JOINT_NAMES])
        run.kinematics("limits")
        assert run.kinematics("gains", q=nominal)["source"] == "pose"
        run.refused(lambda: client.kinematics("gains"))  # not balancing
        # The simulator, every op.
        run.sim("stats")
        run.sim("stats", clear=True)
        run.sim("terrain", kind="obstacles", obstacles=[{"x_m": 6.0, "y_m": 0.0}])
        run.sim("terrain", kind="flat")
        run.sim("lock", joints=[])
        run.sim("push", force_n=[1.0, 0.0, 0.0], duration_s=0.05)
        run.sim("reset", hold=True, seed=3)
        # The mode RPC's request kinds, in DAMP.
        run.mode({"lock": []})
        run.mode({"slope_deg": 0.0})
        assert run.mode({"estop": True})["estop"]
        assert not run.mode({"mode": "stand"}, "reason")["ok"]  # latched
        assert not run.mode({"clear_estop": True})["estop"]
        # To balancing: teleop control with the nominal pose, STAND on the support, SLIDE, release.
        client.send_teleop(m.Teleop(client_id=CLIENT, take_control=True))
        assert run.mode({"mode": "stand"}, "reason")["ok"]
        client.wait_robot_time(0.5)
        assert run.mode({"mode": "slide"}, "reason")["ok"]
        client.wait_robot_time(0.05)
        assert not run.sim("release")["held"]
        client.wait_robot_time(0.3)
        status = run.mode({})
        assert status["mode"] == "SLIDE" and status["teleop_holder"] == CLIENT, status
        tel = client.telemetry[-1]
        assert tel["pendulum"][3] == tel["lqr_state"][2] != 0.0  # θ, not the tilt offset
        assert run.kinematics("gains")["source"] == "current"
        assert run.mode({"manoeuvre": {"name": "squat"}}, "manoeuvre_duration_s")["manoeuvre"] == "squat"
        run.mode({"manoeuvre": "stop"})
        assert not run.mode({"mode": "walk"}, "reason")["ok"]
        # Loose requests are refused, typed and counted, nothing applied, the service goes on.
        before = run.mode({})["errors"].get("InvalidInputError", 0)
        bad = [{"mode": 1}, {"mode": 3}, {"mode": "SLIDE"}, {"estop": 1}, {"lock": "hip_yaw"}, {"slope_deg": "5"},
               {"stats": "yes"}, {"manoeuvre": 3}, {"lock": []}]  # the last: not while balancing
        for body in bad:
            run.refused(lambda body=body: client.call(client.keys.mode, body))
        status = run.mode({})
        assert status["mode"] == "SLIDE" and not status["estop"] and status["locked"] == []
        assert status["errors"]["InvalidInputError"] == before + len(bad)
        replies = client.session.get(client.keys.mode, payload=b'{"slope_deg": NaN}', timeout=5.0)
        errs = [r.err.payload.to_bytes() for r in replies if r.err is not None]
        assert errs and m.decode_json(errs[0])["error"]["type"] == "NonFinitePayloadError"
        run.refused(lambda: client.sim("reset", pose={"height_m": "high"}))
        run.refused(lambda: client.sim("lock", joints="hip_yaw"))
        assert run.mode({"mode": "damp"}, "reason")["mode"] == "DAMP"
        run.sim("reset")
        run.sim("status")
        assert run.checked >= _ops(MODE_RPC) | _ops(SIM_RPC) | _ops(KINEMATICS_RPC)
        assert not stack.dead()


@pytest.mark.process
@pytest.mark.parametrize("transport", ["can", "ethercat"])
def test_every_reply_of_the_hardware_bridge_has_exactly_its_schemas_keys(transport):
    args = ["--reply-timeout", "0.2", "--imu-timeout", "0.2", "--transport", transport]
    with Stack(robot_side="emulated-hardware", controller=False, bridge_args=args) as stack, \
            StackClient(stack.robot_id, [stack.connect]) as client:
        run = Checked(client, ("ethercat", "emulated_ring_cpu_s") if transport == "ethercat" else ())
        status = run.bridge("status")
        assert status["transport"] == transport and not status["enabled"]
        run.bridge("stats")
        run.bridge("stats", clear=True)
        run.bridge("estop")
        run.refused(lambda: client.call(client.keys.bridge, {"op": "enable"}))  # estop latched
        run.bridge("clear_estop")

        def enabled():
            try:
                return run.bridge("enable")["enabled"]
            except RpcError as exc:  # the emulated motors' replies not all back within 0.2 s on a loaded machine
                assert exc.type == "MotorTimeoutError", exc
                return False
        wait_until(enabled, 10.0)
        run.bridge("disable")
        run.bridge("clear_faults")
        run.bridge("emulate")
        run.bridge("emulate", "emulator_frames", "emulator_commands", stats=True)
        run.refused(lambda: client.call(client.keys.bridge, {"op": "emulate", "motor_silent": {"left_knee": 1}}))
        run.refused(lambda: client.call(client.keys.bridge, {"op": "stats", "clear": "yes"}))
        assert run.checked >= _ops(BRIDGE_RPC)
        assert not stack.dead()
