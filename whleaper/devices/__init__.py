"""The robot's devices as bytes: the IMU's MIP packets, the motors' MIT CAN frames, the legs'
EtherCAT process data, the CAN wire's timing, and the hardware configuration that maps them to
joints. Codecs only: the drivers that open ports and buses are in ``services/hardware``
(docs/hardware.md)."""

_EXPORTS = {"HardwareConfig": "hardware_config", "load_hardware_config": "hardware_config",
            "MotorRange": "mit_can", "load_motor_models": "mit_can"}


def __getattr__(name):  # imported when asked for: ``python -m whleaper.devices.can_timing`` runs cleanly
    if name in _EXPORTS:
        import importlib
        return getattr(importlib.import_module(f"whleaper.devices.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'whleaper.devices' has no attribute {name!r}")


__all__ = ["HardwareConfig", "MotorRange", "load_hardware_config", "load_motor_models"]
