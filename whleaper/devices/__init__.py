"""The robot's devices as bytes: the IMU's MIP packets, the motors' MIT CAN frames, the legs'
EtherCAT process data, and the hardware configuration that maps them to joints. Codecs only: the
drivers that open ports and buses are in ``services/hardware`` (docs/hardware.md)."""

from whleaper.devices.hardware_config import HardwareConfig, load_hardware_config
from whleaper.devices.mit_can import MotorRange, load_motor_models

__all__ = ["HardwareConfig", "MotorRange", "load_hardware_config", "load_motor_models"]
