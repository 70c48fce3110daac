"""The real robot's device configuration (``whleaper/robots/hardware.toml``) and the joint ↔ motor mapping.

The motors are reached over one CAN bus (``transport = "can"``) or through the two legs' EtherCAT
microcontrollers, five motors on each one's CAN bus (``transport = "ethercat"``, ``[ethercat]``). Each
joint has a CAN id, a motor model (its CAN ranges, ``whleaper/robots/motors.toml``), a direction (+1 or
−1) and a zero offset: ``q_joint = direction · (q_motor − zero_offset)``, velocities and torques by
the direction alone, gains unchanged. The joint order is the wire's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from whleaper.devices.mit_can import MotorRange, load_motor_models
from whleaper.errors import InvalidInputError
from whleaper.model.params import read_toml
from whleaper.resources import ROBOTS_DIR

HARDWARE_FILE = ROBOTS_DIR / "hardware.toml"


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
    can_channel: str
    reply_timeout_s: float
    watchdog_ticks: int
    over_temperature_c: float
    transport: str = "can"  # "can": the motors on one CAN bus; "ethercat": through the legs' microcontrollers
    ethercat_interface: str = "eth0"
    ethercat_slaves: tuple[tuple[str, ...], ...] = ()  # per slave, in ring order, its slots' joints
    ethercat_options: dict = field(default_factory=dict)  # EthercatMotorBus keywords

    def to_joint(self, q_motor, dq_motor, tau_motor):
        d = self.direction
        return d * (np.asarray(q_motor) - self.zero_offset_rad), d * np.asarray(dq_motor), d * np.asarray(tau_motor)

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
    imu, bus, safety = doc.get("imu", {}), doc.get("can", {}), doc.get("safety", {})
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
    known = {"vendor_id", "product_code", "can_bitrate", "watchdog_ms", "exchange_timeout_us", "state_timeout_s"}
    if set(ecat) - known:
        raise InvalidInputError(f"hardware file {path}: ethercat: unknown key(s) {sorted(set(ecat) - known)}")
    return HardwareConfig(tuple(joint_names), tuple(ids), tuple(ms), np.array(dirs, float), np.array(offs),
                          str(imu.get("port", "/dev/ttyACM0")), int(imu.get("baudrate", 921600)),
                          float(imu.get("timeout_s", 0.02)), str(bus.get("interface", "socketcan")),
                          str(bus.get("channel", "can0")), float(bus.get("reply_timeout_s", 0.01)),
                          int(safety.get("watchdog_ticks", 20)), float(safety.get("over_temperature_c", 85.0)),
                          transport, interface, tuple(tuple(s) for s in slaves), ecat)


__all__ = ["HardwareConfig", "load_hardware_config", "HARDWARE_FILE"]
