"""The robot's model: its parameter file, the URDF generated from it, and the Pinocchio whole-body
model every other layer computes with (docs/design.md §1)."""

from whleaper.model.joints import JOINT_NAMES, NUM_JOINTS, SIDES, WHEEL_JOINT_NAMES
from whleaper.model.params import DEFAULT_PARAMETER_FILE, DEFAULT_URDF_FILE, RobotParameters, load_parameters
from whleaper.model.robot import RobotConfig, RobotModel, load_whleaper, nominal_joint_positions, whleaper_config

__all__ = ["DEFAULT_PARAMETER_FILE", "DEFAULT_URDF_FILE", "JOINT_NAMES", "NUM_JOINTS", "SIDES", "WHEEL_JOINT_NAMES",
           "RobotConfig", "RobotModel", "RobotParameters", "load_parameters", "load_whleaper",
           "nominal_joint_positions", "whleaper_config"]
