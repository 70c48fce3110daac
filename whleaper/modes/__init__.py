"""The controller's modes and what runs in them: the mode machine (DAMP, STAND, SLIDE, JUMP, WALK),
the teleop limits and filter, the manoeuvres, the jump, and the motors' impedance law and
command limits. Pure logic: no I/O (docs/design.md §3)."""

from whleaper.modes.controller import Controller, ControllerSettings, MotorCommand
from whleaper.modes.jump import Jump, JumpSettings
from whleaper.modes.manoeuvres import Manoeuvre, ManoeuvreRunner, make_manoeuvre
from whleaper.modes.motors import CommandLimits, clamp_command, damping_torque, impedance_torque
from whleaper.modes.teleop import TeleopFilter, TeleopLimits, parse_mode

__all__ = ["CommandLimits", "Controller", "ControllerSettings", "Jump", "JumpSettings", "Manoeuvre", "ManoeuvreRunner",
           "MotorCommand", "TeleopFilter", "TeleopLimits", "clamp_command", "damping_torque", "impedance_torque",
           "make_manoeuvre", "parse_mode"]
