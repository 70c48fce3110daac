"""The real robot's device configuration (``whleaper/robots/hardware.toml``) and the joint ↔ motor mapping.

The motors are reached over CAN channels of this computer (``transport = "can"``, ``[[can.buses]]``:
each a channel, its bit rates, classic or FD, and its joints) or through the two legs' EtherCAT
microcontrollers, five motors on each one's CAN nodes (``transport = "ethercat"``, ``[ethercat]``).
``rate_hz`` is the robot side's loop rate. :meth:`HardwareConfig.bus_layout` gives every CAN bus of
the configuration with its motors; :func:`check_bus_budget` refuses a layout whose frames do not fit
its wires at that rate (``whleaper.devices.can_timing``). Each
joint has a CAN id, a motor model (its CAN ranges, ``whleaper/robots/motors.toml``), a direction (+1 or
−1) and a zero offset: ``q_joint = direction · (q_motor − zero_offset)``, velocities and torques by
the direction alone, gains unchanged. The joint order is the wire's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from whleaper.devices.can_timing import MAX_BUS_LOAD, MOTOR_FRAMES, CanBus, bus_load, max_rate_hz
from whleaper.devices.mit_can import MotorRange, load_motor_models
from whleaper.errors import InvalidInputError
from whleaper.model.params import read_toml
from whleaper.resources import ROBOTS_DIR

HARDWARE_FILE = ROBOTS_DIR / "hardware.toml"
CAN_NODES_SLOTS = ((0, 1, 2), (3, 4))  # an EtherCAT microcontroller with two CAN nodes: its slots on each


class BusBudgetError(InvalidInputError):
    """A CAN bus of the configuration cannot carry its motors' frames at the loop rate."""


@dataclass(frozen=True)
class CanChannel:
    """One CAN bus of the computer (``[[can.buses]]``): its channel, bit rates and motors."""

    channel: str
    bus: CanBus
    joints: tuple[str, ...]


@dataclass(frozen=True)
class BusLayout:
    """A wire and what it carries each cycle: ``name`` (a channel, or an EtherCAT slave's CAN node)."""

    name: str
    bus: CanBus
    joints: tuple[str, ...]

    def load(self, rate_hz: float) -> float:
        """The share of the wire its motors' frames take at ``rate_hz``, at worst-case stuffing."""
        return bus_load(self.frames, rate_hz, self.bus)

    @property
    def frames(self) -> list[int]:
        return [n for _ in self.joints for n in MOTOR_FRAMES]

    def max_rate_hz(self, max_load: float = MAX_BUS_LOAD) -> float:
        return max_rate_hz(self.frames, self.bus, max_load)


def check_bus_budget(layout, rate_hz: float, max_load: float = MAX_BUS_LOAD) -> list[dict]:
    """Every bus's budget at ``rate_hz`` ({name, motors, load, max_rate_hz}); raises
    :class:`BusBudgetError` naming each bus over ``max_load``, its load and the highest rate it carries."""
    rows, over = [], []
    for b in layout:
        row = {"name": b.name, "motors": len(b.joints), "load": round(b.load(rate_hz), 4),
               "max_rate_hz": round(b.max_rate_hz(max_load), 1), "fd": b.bus.fd}
        rows.append(row)
        if row["load"] > max_load:
            kind = f"CAN FD {b.bus.bitrate / 1e6:g}/{b.bus.data_bitrate / 1e6:g} Mbit/s" if b.bus.fd \
                else f"classic CAN {b.bus.bitrate / 1e6:g} Mbit/s"
            over.append(f"CAN bus {b.name} ({len(b.joints)} motors, {kind}) would be {100 * row['load']:.0f} % loaded "
                        f"at {rate_hz:g} Hz (worst-case bit stuffing), over the {100 * max_load:.0f} % limit: it "
                        f"carries at most {row['max_rate_hz']:.0f} Hz")
    if over:
        raise BusBudgetError("; ".join(over) + " (docs/hardware.md: the buses' budget)")
    return rows


@dataclass(frozen=True)
class HardwareConfig:
    joint_names: tuple[str, ...]
    can_ids: tuple[int, ...]
    models: tuple[MotorRange, ...]
    direction: np.ndarray
    zero_offset_rad: np.ndarray
    imu_port: str
    imu_baudrate: int
    imu_timeout_s: float
    can_interface: str
    can_buses: tuple[CanChannel, ...]
    reply_timeout_s: float
    watchdog_ticks: int
    over_temperature_c: float
    transport: str = "can"  # "can": the motors on one CAN bus; "ethercat": through the legs' microcontrollers
    ethercat_interface: str = "eth0"
    ethercat_slaves: tuple[tuple[str, ...], ...] = ()  # per slave, in ring order, its slots' joints
    ethercat_options: dict = field(default_factory=dict)  # EthercatMotorBus keywords
    ethercat_can_nodes: int = 1  # CAN nodes of each microcontroller (2: slots 1-3 on the first, 4-5 on the second)
    rate_hz: float = 1000.0  # the robot side's loop rate
    max_bus_load: float = MAX_BUS_LOAD

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def bus_layout(self) -> list[BusLayout]:
        """Every CAN wire of the transport in use with the joints on it."""
        if self.transport == "can":
            return [BusLayout(c.channel, c.bus, c.joints) for c in self.can_buses]
        bus = CanBus(int(self.ethercat_options.get("can_bitrate", 1_000_000)))
        nodes = CAN_NODES_SLOTS if self.ethercat_can_nodes == 2 else (tuple(range(5)),)
        out = []
        for s, joints in enumerate(self.ethercat_slaves):
            for n, slots in enumerate(nodes):
                on = tuple(joints[k] for k in slots if k < len(joints))
                if on:
                    out.append(BusLayout(f"ethercat slave {s + 1} CAN node {n}", bus, on))
        return out

    def to_joint(self, q_motor, dq_motor, tau_motor):
        d = self.direction
        return d * (np.asarray(q_motor) - self.zero_offset_rad), d * np.asarray(dq_motor), d * np.asarray(tau_motor)

    def to_joint_into(self, q_motor, dq_motor, tau_motor, q, dq, tau) -> None:
        """:meth:`to_joint` written into ``q``, ``dq``, ``tau`` (arrays of the joints' length:
        the bridge's state buffer, no array allocated a tick)."""
        d = self.direction
        np.subtract(q_motor, self.zero_offset_rad, out=q)
        q *= d
        np.multiply(dq_motor, d, out=dq)
        np.multiply(tau_motor, d, out=tau)

    def to_motor(self, q_des, dq_des, tau_ff):
        d = self.direction
        return self.zero_offset_rad + d * np.asarray(q_des), d * np.asarray(dq_des), d * np.asarray(tau_ff)

    def motors(self) -> dict[str, tuple[int, MotorRange]]:
        return {n: (i, m) for n, i, m in zip(self.joint_names, self.can_ids, self.models)}


def load_hardware_config(joint_names, path: Path | str = HARDWARE_FILE) -> HardwareConfig:
    """Reads ``path``; every joint of ``joint_names`` (wire order) must be there, and nothing else."""
    path = Path(path)
    doc = read_toml(path, "hardware file")
    models = load_motor_models(path.parent / doc.get("motors_file", "motors.toml"))
    joints = doc.get("joints", {})
    missing, extra = set(joint_names) - set(joints), set(joints) - set(joint_names)
    if missing or extra:
        raise InvalidInputError(f"hardware file {path}: joints missing {sorted(missing)}, unknown {sorted(extra)}")
    ids, ms, dirs, offs = [], [], [], []
    for name in joint_names:
        j = joints[name]
        try:
            can_id, model, direction, offset = int(j["can_id"]), j["model"], int(j["direction"]), float(j["zero_offset_rad"])
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInputError(f"hardware file {path}: joint {name}: {exc}") from None
        if model not in models:
            raise InvalidInputError(f"hardware file {path}: joint {name}: unknown model {model!r} ({sorted(models)})")
        if direction not in (1, -1) or not math.isfinite(offset) or not 0 < can_id < 0x7FF:
            raise InvalidInputError(f"hardware file {path}: joint {name}: direction ±1, a finite offset, a CAN id 1–2046")
        ids.append(can_id)
        ms.append(models[model])
        dirs.append(direction)
        offs.append(offset)
    if len(set(ids)) != len(ids):
        raise InvalidInputError(f"hardware file {path}: CAN ids must be distinct")
    imu, bus, safety = doc.get("imu", {}), dict(doc.get("can", {})), doc.get("safety", {})
    can_buses = _can_buses(path, bus, joint_names)
    try:
        rate_hz = float(doc.get("rate_hz", 1000.0))
        max_load = float(bus.get("max_load", MAX_BUS_LOAD))
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"hardware file {path}: rate_hz, can.max_load: {exc}") from None
    if not (math.isfinite(rate_hz) and 50.0 <= rate_hz <= 4000.0):
        raise InvalidInputError(f"hardware file {path}: rate_hz {rate_hz:g}: expected 50 to 4000 Hz")
    if not 0.0 < max_load <= 1.0:
        raise InvalidInputError(f"hardware file {path}: can.max_load {max_load:g}: expected (0, 1]")
    transport = doc.get("transport", "can")
    if transport not in ("can", "ethercat"):
        raise InvalidInputError(f"hardware file {path}: transport {transport!r}: expected 'can' or 'ethercat'")
    ecat = dict(doc.get("ethercat", {}))
    half = len(joint_names) // 2  # default: one slave per leg, slots in wire order
    slaves = ecat.pop("slaves", [list(joint_names[:half]), list(joint_names[half:])])
    placed = [j for s in slaves for j in s]
    if sorted(placed) != sorted(joint_names) or any(len(s) > 5 for s in slaves):
        raise InvalidInputError(f"hardware file {path}: ethercat.slaves: every joint on one slot, at most 5 a slave")
    interface = str(ecat.pop("interface", "eth0"))
    can_nodes = int(ecat.pop("can_nodes", 1))
    if can_nodes not in (1, 2):
        raise InvalidInputError(f"hardware file {path}: ethercat.can_nodes {can_nodes}: expected 1 or 2")
    known = {"vendor_id", "product_code", "can_bitrate", "watchdog_ms", "exchange_timeout_us", "state_timeout_s"}
    if set(ecat) - known:
        raise InvalidInputError(f"hardware file {path}: ethercat: unknown key(s) {sorted(set(ecat) - known)}")
    return HardwareConfig(tuple(joint_names), tuple(ids), tuple(ms), np.array(dirs, float), np.array(offs),
                          str(imu.get("port", "/dev/ttyACM0")), int(imu.get("baudrate", 921600)),
                          float(imu.get("timeout_s", 0.02)), str(bus.get("interface", "socketcan")),
                          can_buses, float(bus.get("reply_timeout_s", 0.01)),
                          int(safety.get("watchdog_ticks", 20)), float(safety.get("over_temperature_c", 85.0)),
                          transport, interface, tuple(tuple(s) for s in slaves), ecat, can_nodes, rate_hz, max_load)


def _can_buses(path: Path, can: dict, joint_names) -> tuple[CanChannel, ...]:
    """``[[can.buses]]`` (each joint on exactly one); without it, one classic bus ``can.channel``
    carrying every joint."""
    buses = can.get("buses")
    if buses is None:
        return (CanChannel(str(can.get("channel", "can0")), CanBus(int(can.get("bitrate", 1_000_000))), tuple(joint_names)),)
    out = []
    for k, b in enumerate(buses):
        try:
            data = b.get("data_bitrate")
            out.append(CanChannel(str(b["channel"]), CanBus(int(b.get("bitrate", 1_000_000)),
                                                            None if data is None else int(data)),
                                  tuple(str(j) for j in b["joints"])))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InvalidInputError(f"hardware file {path}: can.buses[{k}]: {exc!r}") from None
    placed = [j for c in out for j in c.joints]
    if sorted(placed) != sorted(joint_names):
        missing, twice = set(joint_names) - set(placed), {j for j in placed if placed.count(j) > 1}
        raise InvalidInputError(f"hardware file {path}: can.buses: every joint on one bus (missing {sorted(missing)}, "
                                f"twice {sorted(twice)}, unknown {sorted(set(placed) - set(joint_names))})")
    if len({c.channel for c in out}) != len(out):
        raise InvalidInputError(f"hardware file {path}: can.buses: the channels must be distinct")
    return tuple(out)


__all__ = ["HardwareConfig", "CanChannel", "BusLayout", "BusBudgetError", "check_bus_budget", "load_hardware_config",
           "HARDWARE_FILE"]
