"""The hardware bridge: the robot side of the stack on the real machine (docs/design.md §5).

It speaks the simulator's messages, so the controller cannot tell them apart: every millisecond it
reads the IMU (MIP over serial) and the motors (impedance frames over CAN, or through the legs'
EtherCAT microcontrollers: ``transport`` in the configuration), publishes a state, takes the
controller's answer and sends each motor its command, clamped to the joint's limits.

Safety, in this order, every tick:

- it starts with the motors out of motor mode; ``{"op": "enable"}`` on ``rpc/bridge`` enters motor
  mode, ``disable`` (and shutting down) leaves it;
- damping (kp = 0, kd > 0, tau = 0) whenever there is no valid command for ``watchdog_ticks``
  ticks, the command has ``enable`` cleared, an emergency stop is latched, or a fault is latched;
- faults: the IMU silent for ``imu.timeout_s``, a motor silent for ``can.reply_timeout_s``, a motor
  reporting a fault flag or hotter than ``safety.over_temperature_c``, an EtherCAT slave out of OP or
  reporting CAN bus-off or its watchdog. Each raises an event and
  latches damping until ``{"op": "clear_faults"}`` finds it gone. Per-joint fault bits go up in the
  state (motor flags; 0x80: silent; 0x40: over temperature) and the IMU-valid flag drops with the IMU.

    python -m services.bridge [--config-file whleaper/robots/hardware.toml] [--transport can|ethercat] [--emulate] [--robot-id ID]

``--emulate`` starts the IMU emulator (a process on a pseudo-terminal) and the motor emulators (a
process on a CAN wire over loopback UDP), both speaking the real byte protocols, and adds the
``emulate`` RPC op to inject their faults. With ``transport = "ethercat"`` the motors sit behind a
fake EtherCAT master in the bridge's process (:mod:`services.emulators.ethercat`): there is no
EtherCAT slave emulator.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from services.hardware.imu import MipImu
from services.hardware.motors import CanMotorBus
from whleaper.devices import mit_can
from whleaper.devices.hardware_config import HARDWARE_FILE, check_bus_budget, load_hardware_config
from whleaper.errors import InvalidInputError, WhleaperError
from whleaper.model.robot import load_whleaper
from whleaper.modes.motors import CommandLimits
from whleaper.net.transport import (
    CommandIntake,
    LatencyStats,
    SampleWindow,
    Service,
    Waker,
    add_common_arguments,
    freeze_heap,
    log,
    reply_error,
    reply_json,
)
from whleaper.wire.messages import (
    FAULT_HOT,
    FAULT_SILENT,
    STATE,
    STATE_DAMPING,
    STATE_ESTOP,
    STATE_IMU_VALID,
    VERSION,
    MessageKind,
    decode_json,
)
from whleaper.wire.schema import BRIDGE_RPC, check_op_request

#: Late motor replies over this share of the commands of a second raise a ``bus_late`` event.
LATE_SHARE_TOLD = 0.01
#: The emulate op's longest wait for the motor frames in flight to be counted (below the controller's 0.5 s "robot side lost").
STATS_LANDING_S = 0.3


def compiled_state(hw):
    """The compiled fault bits and state message (``BridgeState``) for the configuration ``hw``,
    or None while the compiled module is not built."""
    from whleaper.control.native import compiled_class
    cls = compiled_class("BridgeState")
    if cls is None:
        return None
    return cls(np.asarray(hw.direction, float), np.asarray(hw.zero_offset_rad, float), VERSION,
                              int(MessageKind.STATE), FAULT_HOT, FAULT_SILENT)


class Bridge(Service):
    def __init__(self, args: argparse.Namespace):
        # The configuration first, its buses checked against the loop's rate: a layout that
        # cannot work is refused before a session or a device is opened.
        self.robot = load_whleaper()
        self.hw = load_hardware_config(self.robot.joint_names, args.config_file)
        if args.transport is not None:
            self.hw = dataclasses.replace(self.hw, transport=args.transport)
        if args.imu_timeout is not None:
            self.hw = dataclasses.replace(self.hw, imu_timeout_s=args.imu_timeout)
        if args.rate_hz is not None:
            self.hw = dataclasses.replace(self.hw, rate_hz=args.rate_hz)
        # The configured buses must carry their motors' frames at the loop's rate (else: refused here).
        self.budget = {row.pop("name"): row for row in check_bus_budget(self.hw.bus_layout(), self.hw.rate_hz,
                                                                       self.hw.max_bus_load)}
        super().__init__("bridge", args)
        self.limits = CommandLimits.for_robot(self.robot)
        self.dt = self.hw.dt
        self.emulators = None
        imu_port, interface = self.hw.imu_port, self.hw.can_interface
        ethercat = self.hw.transport == "ethercat"
        reply_timeout = args.reply_timeout if args.reply_timeout is not None else self.hw.reply_timeout_s
        can_buses, self.fake_master = None, None
        if args.emulate:
            # Each emulator is a process of its own, speaking the real bytes: the IMU on a
            # pseudo-terminal, the motors on a CAN wire over loopback UDP (SocketCAN frames). Over
            # EtherCAT, a fake master holds the microcontrollers' process images, their motors behind.
            from whleaper.net.processes import ChildProcess
            imu_emu = ChildProcess("imu-emulator", "services.emulators.imu", [], stdin=True)
            motor_emu = None
            if ethercat:
                from services.emulators.ethercat import fake_ring
                self.fake_master = fake_ring(self.hw, self.hw.ethercat_interface, wire_time=not args.no_wire_time)
            else:  # one UDP wire a channel, each holding the frames for their time on the bus
                from services.hardware.canbus import UdpCanBus
                can_buses = {c.channel: UdpCanBus(c.channel, 0, 0, fd=c.bus.fd) for c in self.hw.can_buses}
                motor_emu = ChildProcess("motor-emulator", "services.emulators.motors",
                                         ["--config-file", str(args.config_file),
                                          "--peers", ",".join(str(b.port) for b in can_buses.values())]
                                         + (["--no-wire-time"] if args.no_wire_time else []), stdin=True)
            imu_port = imu_emu.wait_ready(30.0).split()[-1]
            if motor_emu is not None:
                ports = motor_emu.wait_ready(30.0).split()[-1].split(",")
                for b, port in zip(can_buses.values(), ports):
                    b._peer = ("127.0.0.1", int(port))
            self.emulators = (imu_emu, motor_emu)
            where = "a fake EtherCAT master" if ethercat else \
                f"UDP CAN wires {', '.join(f'{n} :{b._peer[1]}' for n, b in can_buses.items())}"
            log(self.name, f"emulated devices: IMU on {imu_port}, motors on {where}")
        self.imu = MipImu(imu_port, self.hw.imu_baudrate)
        self.imu.configure()
        if ethercat:
            from services.hardware.ethercat import EthercatMotorBus
            self.bus = EthercatMotorBus(self.hw.motors(), self.hw.ethercat_interface,
                                        [list(j) for j in self.hw.ethercat_slaves], reply_timeout,
                                        master=self.fake_master, **self.hw.ethercat_options)
        else:
            self.bus = CanMotorBus(self.hw.motors(), interface=interface, reply_timeout_s=reply_timeout,
                                   channels={c.channel: list(c.joints) for c in self.hw.can_buses}, buses=can_buses,
                                   fd=frozenset(c.channel for c in self.hw.can_buses if c.bus.fd))
        log(self.name, f"motors over {self.hw.transport} at {self.hw.rate_hz:g} Hz; buses: " + ", ".join(
            f"{name} {len(b.joints)} motors {100 * b.load(self.hw.rate_hz):.0f} %" for name, b in
            ((b.name, b) for b in self.hw.bus_layout())))
        self._bus_rows = {b.name: [self.hw.joint_names.index(j) for j in b.joints] for b in self.hw.bus_layout()}
        self._reported = {"late": 0, "errors": 0, "sent": 0, "t": 0.0}
        self.joints = self.hw.joint_names
        self._zeros = np.zeros(len(self.joints))
        # the state's floats (STATE's fields in order: IMU 10, then q, dq, tau, temperature a joint each)
        n = len(self.joints)
        self._floats = np.zeros(STATE.num_floats)
        self._joint_views = tuple(self._floats[10 + k * n:10 + (k + 1) * n] for k in range(4))
        self._zero_bits = np.zeros(n, np.int64)
        #: the fault bits and the state message built by the compiled module (None: not built, or
        #: ``--python-state``: the Python path above, the reference)
        self._compiled_state = None if args.python_state else compiled_state(self.hw)
        self.enabled = False
        self.estop = False
        self.faults: dict[str, str] = {}  # latched: what → description
        self.seq = 0
        self.stats = LatencyStats(self.dt)
        self.work_us = SampleWindow()  # devices read + state out + motors sent, per tick
        self.state_pub = self.session.declare_publisher(self.keys.state, express=True)
        # The newest 4096 payloads, waking the loop blocked between them: a flood of junk is decoded
        # and counted, not dropped unseen.
        self.waker = Waker()
        self.cmd_inbox = self.waker.inbox(4096)
        self.cmd_sub = self.session.declare_subscriber(self.keys.command, self.cmd_inbox)
        self.intake = CommandIntake(self.cmd_inbox, self.waker, self.limits, self.stats, self.hw.watchdog_ticks,
                                    self.count_error)
        self.rpc = self.session.declare_queryable(self.keys.bridge, zenoh.handlers.FifoChannel(64))

    # --- safety -------------------------------------------------------------------------------

    @property
    def damping(self) -> bool:
        return self.intake.damping or self.estop or bool(self.faults)

    def _fault(self, key: str, message: str) -> None:
        if key not in self.faults:
            self.faults[key] = message
            log(self.name, f"FAULT {message}: damping")
            self.event("fault", message, fault=key)

    def _check_faults(self) -> np.ndarray | None:
        """Latches new faults; returns the per-joint fault bits for the state (None: the compiled
        state holds them, all clear)."""
        bus, compiled = self.bus, self._compiled_state
        if self.imu.age_s() > self.hw.imu_timeout_s:
            self._fault("imu", f"IMU silent for {1e3 * min(self.imu.age_s(), 99.0):.0f} ms")
        for key, message in bus.link_faults().items():  # an EtherCAT slave out of OP, a CAN bus-off
            self._fault(key, message)
        if compiled is not None and not compiled.fault_bits(bus.faults, bus.temperature, bus._unanswered_since,
                                                             self.hw.over_temperature_c, bus.reply_timeout_s):
            return None  # no joint flagged (the common tick): nothing to latch
        bits = bus.faults.copy()
        hot = bus.temperature >= self.hw.over_temperature_c
        if np.count_nonzero(hot) or np.count_nonzero(bits):  # (ndarray.any is ten times slower on ten values)
            for k in np.flatnonzero(hot | (bits != 0)):
                joint = self.joints[k]
                if bits[k]:
                    self._fault(f"flags:{joint}", f"motor {joint} reports {', '.join(mit_can.fault_names(int(bits[k])))}")
                if hot[k]:
                    self._fault(f"hot:{joint}", f"motor {joint} at {bus.temperature[k]:.0f} °C")
            bits[hot] |= FAULT_HOT
        for joint in bus.silent():
            bits[self.joints.index(joint)] |= FAULT_SILENT
            self._fault(f"silent:{joint}", f"motor {joint} not replying")
        if compiled is not None:
            compiled.set_bits(bits)
        return bits

    # --- the loop -----------------------------------------------------------------------------

    def _send_motors(self) -> None:
        if self.damping:  # kp = 0, kd > 0, tau = 0
            z = self._zeros
            q_des, dq_des, kp, kd, tau = z, z, z, self.limits.damping_kd, z
        else:
            q_des, dq_des, kp, kd, tau = self.intake.command
        q_m, dq_m, tau_m = self.hw.to_motor(q_des, dq_des, tau)
        self.bus.send_all(q_m, dq_m, kp, kd, tau_m)

    def _state(self, fault_bits: np.ndarray | None) -> bytes:
        """The state message (``encode_state``'s bytes): built by the compiled module where it is
        (``BridgeState``, whleaper/control/native/bridge_state.hpp, tested byte-equal to this
        Python path), else its floats written into one buffer."""
        bus = self.bus
        s = self.imu.latest
        imu_ok = s is not None and self.imu.age_s() <= self.hw.imu_timeout_s and s.quat_wxyz is not None
        flags = (STATE_IMU_VALID if imu_ok else 0) | (STATE_DAMPING if self.damping else 0) | (STATE_ESTOP if self.estop else 0)
        t_s = time.monotonic() - self._t0
        gyro, accel = (s.gyro_rad_s or None, s.accel_m_s2 or None) if imu_ok else (None, None)
        if self._compiled_state is not None:
            return self._compiled_state.encode(flags, self.seq, t_s, s.quat_wxyz if imu_ok else None, gyro, accel,
                                               bus.position, bus.velocity, bus.torque, bus.temperature)
        f = self._floats
        self.hw.to_joint_into(bus.position, bus.velocity, bus.torque, *self._joint_views[:3])
        temperature = self._joint_views[3]
        np.copyto(temperature, bus.temperature)
        np.copyto(temperature, 0.0, where=np.isnan(temperature))
        f[0:4] = s.quat_wxyz if imu_ok else (1.0, 0.0, 0.0, 0.0)
        f[4:7] = gyro or (0.0, 0.0, 0.0)
        f[7:10] = accel or (0.0, 0.0, 0.0)
        bits = fault_bits if fault_bits is not None else self._zero_bits
        return STATE.pack(flags, self.seq, t_s, f, bits.tolist())

    def run(self) -> None:
        args = self.args
        self._t0 = time.monotonic()
        freeze_heap()
        self.bus.start()  # EtherCAT: the slaves to OP, their watchdog running from here
        self.ready()
        next_tick = time.perf_counter()
        last_report = time.monotonic()
        while not self.stop.is_set():
            t_work = time.perf_counter()
            self._serve_requests()
            self.imu.poll()
            self.bus.poll()
            bits = self._check_faults()
            self.seq += 1
            payload = self._state(bits)
            self.intake.new_state(self.seq, time.perf_counter())
            self.state_pub.put(payload)
            read_us = 1e6 * (time.perf_counter() - t_work)
            self.intake.wait(next_tick + self.dt - args.send_margin, for_answer=True)
            if self.intake.end_tick():
                self.event("watchdog", f"no valid command for {self.hw.watchdog_ticks} ticks: motors damping")
            t_send = time.perf_counter()
            self._send_motors()
            self.work_us.append(read_us + 1e6 * (time.perf_counter() - t_send))
            next_tick += self.dt
            self.intake.wait(next_tick)
            if time.perf_counter() - next_tick > 0.1:
                next_tick = time.perf_counter()
            self._report_bus()
            if time.monotonic() - last_report > args.report_every > 0:
                last_report = time.monotonic()
                s = self.stats.summary()
                log(self.name, f"ticks={s['ticks']} on time {100 * s['on_time_ratio']:.1f}% damping={self.damping} "
                    f"faults={sorted(self.faults)}")

    # --- RPC ----------------------------------------------------------------------------------

    def _serve_requests(self) -> None:
        while True:
            query = self.rpc.try_recv()
            if query is None:
                return
            try:
                payload = query.payload
                reply_json(query, self.handle(decode_json(payload.to_bytes() if payload is not None else b"{}", "bridge request")))
            except Exception as exc:  # noqa: BLE001 - an RPC never stops the bridge
                self.count_error(exc)
                reply_error(query, exc)

    def handle(self, request: dict) -> dict:
        op = check_op_request(BRIDGE_RPC, request)  # its fields and their types, before anything is applied
        if op == "enable":
            if self.estop:
                raise InvalidInputError("enable: emergency stop latched (clear_estop first)")
            self.bus.enable()
            self.enabled = True
            self.event("enabled", "motors in motor mode")
        elif op == "disable":
            self.bus.disable()
            self.enabled = False
            self.event("disabled", "motors out of motor mode")
        elif op == "estop":
            self.estop = True
            self.event("estop", "emergency stop (bridge RPC): damping until cleared")
        elif op == "clear_estop":
            self.estop = False
        elif op == "clear_faults":
            self.faults.clear()
            self._check_faults()  # still there: latched again at once
        elif op == "emulate":
            return self.status() | self._emulate(request)
        elif op == "stats":
            out = self.stats.summary()
            work = self.work_us.values() if len(self.work_us) else np.zeros(1)
            out["work_us"] = {"p50": float(np.percentile(work, 50)), "p99": float(np.percentile(work, 99)),
                              "max": float(work.max())}
            if request.get("clear"):
                self.stats.clear()
                self.work_us.clear()
            return out
        return self.status()

    def status(self) -> dict:
        st = self.bus.status
        return {"enabled": self.enabled, "damping": self.damping, "estop": self.estop, "faults": dict(self.faults),
                "seq": self.seq, **self.intake.counters(), "can_frames_sent": self.bus.sent,
                "transport": self.hw.transport, "rate_hz": self.hw.rate_hz,
                "compiled_codec": bool(getattr(self.bus, "compiled", False)),
                "late_replies": int(self.bus.late_replies.sum()), "buses": self._buses(),
                **({"ethercat": self.bus.counters} if self.hw.transport == "ethercat" else {}),
                **({"emulated_ring_cpu_s": self.fake_master.cpu_s} if self.fake_master is not None else {}),
                "imu": self.imu.counters | {"age_s": min(self.imu.age_s(), 1e6), "timeout_s": self.hw.imu_timeout_s},
                "errors": dict(self.errors),
                "motors": {j: {"position_rad": st[j].position_rad,
                               "temperature_c": st[j].temperature_c if math.isfinite(st[j].temperature_c) else None,
                               "faults": st[j].faults, "replies": st[j].replies} for j in self.joints},
                "emulated": self.emulators is not None}

    def _buses(self) -> dict:
        channels = self.bus.channel_counters() if hasattr(self.bus, "channel_counters") else {}
        out = {}
        for name, budget in self.budget.items():
            rows = self._bus_rows[name]
            ch = channels.get(name, {})
            out[name] = {"motors": budget["motors"], "load": budget["load"], "max_rate_hz": budget["max_rate_hz"],
                         "late_replies": int(self.bus.late_replies[rows].sum()),
                         "error_frames": ch.get("error_frames", 0), "bus_off": ch.get("bus_off", False)}
        return out

    def _report_bus(self) -> None:
        """Late replies and error frames are always counted (``status``); an event tells them when,
        over a second, the late replies pass 1 % of the commands sent (sustained lateness, not one
        stalled tick) or any error frame came: at most one event a second each."""
        now = time.monotonic()
        if now - self._reported["t"] < 1.0:
            return
        late = int(self.bus.late_replies.sum())
        errors = sum(getattr(self.bus, "error_frames", {}).values())
        sent = self.bus.sent
        new_late, new_errors = late - self._reported["late"], errors - self._reported["errors"]
        if new_late > LATE_SHARE_TOLD * (sent - self._reported["sent"]) or new_errors:
            buses = self._buses()
            if new_late > LATE_SHARE_TOLD * (sent - self._reported["sent"]):
                names = [n for n, b in buses.items() if b["late_replies"]]
                self.event("bus_late", f"{new_late} motor replies later than a period ({', '.join(names)})",
                           late_replies=new_late, buses=names)
            if new_errors:
                names = [n for n, b in buses.items() if b["error_frames"]]
                self.event("bus_errors", f"{new_errors} CAN error frames ({', '.join(names)})",
                           error_frames=new_errors, buses=names)
        self._reported.update(late=late, errors=errors, sent=sent, t=now)

    def _emulate(self, request: dict) -> dict:
        """Fault injection into the emulated devices (``--emulate`` only)."""
        if self.emulators is None:
            raise InvalidInputError("emulate: the bridge runs real devices (start it with --emulate)")
        imu_emu, motor_emu = self.emulators
        by_joint = dict(zip(self.joints, self.hw.can_ids))
        if "imu_stall" in request:
            imu_emu.send_line("stall" if request["imu_stall"] else "resume")
        if "imu_garbage_bytes" in request:
            imu_emu.send_line(f"garbage {int(request['imu_garbage_bytes'])}")
        for field, command in (("motor_silent", lambda i, v: f"silent {i} {int(bool(v))}"),
                               ("motor_temperature_c", lambda i, v: f"temperature {i} {float(v)}")):
            for joint, value in (request.get(field) or {}).items():
                if joint not in by_joint:
                    raise InvalidInputError(f"emulate: unknown joint {joint!r}")
                self._motor_emulator(command(by_joint[joint], value))
        channels = {c.channel for c in self.hw.can_buses}
        for field, command in (("bus_off", lambda c, v: f"busoff {c} {int(bool(v))}"),
                               ("bus_errors", lambda c, v: f"errors {c} {int(v)}"),
                               ("bus_foreign_frames", lambda c, v: f"load {c} {int(v)}")):
            for channel, value in (request.get(field) or {}).items():
                if self.fake_master is not None or channel not in channels:
                    raise InvalidInputError(f"emulate: {field}: unknown CAN channel {channel!r} "
                                            f"(the CAN transport's: {sorted(channels)})")
                self._motor_emulator(command(channel, value))
        if request.get("stats"):  # what the motor emulator received
            # This loop is held while a request is served, so nothing more is sent: the frames in
            # flight land, and the count is exact against the status's ``can_frames_sent``.
            deadline = time.monotonic() + STATS_LANDING_S
            while True:
                frames, commands = map(int, self._motor_emulator("stats").split()[1:])
                if frames >= self.bus.sent or time.monotonic() > deadline:
                    return {"emulator_frames": frames, "emulator_commands": commands}
                time.sleep(0.002)
        return {}

    def _motor_emulator(self, line: str) -> str | None:
        """A line to the motor emulator (its process's stdin, or the fake EtherCAT ring); the
        ``stats`` line waits for the answer."""
        if self.fake_master is not None:
            return self.fake_master.command(line.split())
        motor_emu = self.emulators[1]
        before = len(motor_emu.lines)
        motor_emu.send_line(line)
        if line != "stats":
            return None
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            for answer in list(motor_emu.lines)[before:]:
                if answer.startswith("stats "):
                    return answer
            time.sleep(0.002)
        raise TimeoutError("motor emulator: no stats line")

    def close(self) -> None:
        try:
            if self.enabled:
                self.bus.disable()  # out of motor mode on the way down
        finally:
            self.bus.close()
            self.imu.close()
            if self.emulators is not None:
                for emu in self.emulators:
                    if emu is not None:
                        emu.stop()
            super().close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="whleaper bridge", description="Whleaper hardware bridge")
    add_common_arguments(parser)
    parser.add_argument("--config-file", type=Path, default=HARDWARE_FILE, help="devices and joints (TOML)")
    parser.add_argument("--transport", choices=("can", "ethercat"), help="the motors' transport (default: the configuration's)")
    parser.add_argument("--emulate", action="store_true", help="emulated IMU and motors (processes, real protocols)")
    parser.add_argument("--rate-hz", type=float, help="the loop's rate (default: the configuration's rate_hz); the "
                        "buses must carry it")
    parser.add_argument("--no-wire-time", action="store_true", help="--emulate: the emulated CAN wires hand frames "
                        "over at once (default: each frame held for its time on the bus)")
    parser.add_argument("--send-margin", type=float, default=2e-4, help="time kept at the end of a period to send [s]")
    parser.add_argument("--reply-timeout", type=float, help="a motor silent this long is a fault [s] "
                        "(default: the configuration's can.reply_timeout_s)")
    parser.add_argument("--imu-timeout", type=float, help="the IMU silent this long is a fault [s] "
                        "(default: the configuration's imu.timeout_s)")
    parser.add_argument("--report-every", type=float, default=0.0)
    parser.add_argument("--python-state", action="store_true", help="the state message built in Python (default: "
                        "by the compiled module where it is built)")
    args = parser.parse_args(argv)
    if args.rate_hz is not None and not (math.isfinite(args.rate_hz) and 50.0 <= args.rate_hz <= 4000.0):
        parser.error(f"--rate-hz {args.rate_hz:g}: expected 50 to 4000 Hz")
    for name in ("reply_timeout", "imu_timeout"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0.0):
            parser.error(f"--{name.replace('_', '-')} {value}: expected a positive number of seconds")
    try:
        bridge = Bridge(args)
    except WhleaperError as exc:  # a missing device, a bad configuration: say so, exit 2
        log("bridge", str(exc))
        return 2
    try:
        bridge.run()
    except WhleaperError as exc:  # an EtherCAT slave refusing OP: say so, exit 2
        log("bridge", str(exc))
        return 2
    finally:
        log("bridge", f"stopping after {bridge.seq} ticks; motors out of motor mode")
        bridge.stop.set()
        bridge.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
