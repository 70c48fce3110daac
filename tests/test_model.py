"""The model wrapper: joint order, conversions, foreign robots and typed errors for bad input."""

import math

import numpy as np
import pytest

from whleaper.errors import (
    MissingWheelJointError,
    ModelConfigurationError,
    NonFiniteInputError,
    ShapeMismatchError,
    UnknownFrameError,
    UnknownJointError,
)
from whleaper.model.joints import JOINT_NAMES, NUM_JOINTS
from whleaper.model.params import DEFAULT_URDF_FILE
from whleaper.model.robot import RobotConfig, RobotModel, whleaper_config


def test_joint_array_order_is_the_wire_order(robot):
    assert robot.joint_names == JOINT_NAMES
    assert JOINT_NAMES[:5] == ("left_hip_roll", "left_hip_yaw", "left_hip_pitch", "left_knee", "left_wheel")
    assert robot.legs["right"].pose_joints == JOINT_NAMES[5:9]


def test_configuration_round_trips_joint_angles_including_continuous_wheels(robot, rng):
    qj = robot.random_positions(rng)
    q = robot.configuration(qj)
    assert q.shape == (robot.model.nq,)
    np.testing.assert_allclose(robot.joint_positions_from_configuration(q), qj, atol=1e-12)


def test_unknown_joint_name_raises_a_typed_error_naming_it(robot):
    with pytest.raises(UnknownJointError, match="left_ankle"):
        robot.joint_index("left_ankle")
    with pytest.raises(UnknownJointError):
        robot.joint_vector({"tail": 0.1})
    with pytest.raises(UnknownFrameError):
        robot.frame_id("no_such_frame")


@pytest.mark.parametrize("bad", [np.zeros(9), np.zeros(11), np.zeros((2, 10)), "ten", None])
def test_wrong_length_or_type_raises_shape_mismatch(robot, bad):
    with pytest.raises(ShapeMismatchError):
        robot.configuration(bad)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_joint_values_raise(robot, value):
    qj = np.zeros(NUM_JOINTS)
    qj[3] = value
    with pytest.raises(NonFiniteInputError, match="index \\[3\\]"):
        robot.configuration(qj)


def test_urdf_missing_a_wheel_joint_raises_missing_wheel_joint(tmp_path):
    text = DEFAULT_URDF_FILE.read_text().replace('name="left_wheel"', 'name="left_tyre"')
    path = tmp_path / "broken.urdf"
    path.write_text(text)
    with pytest.raises(MissingWheelJointError, match="left_wheel"):
        RobotModel(RobotConfig(path, ("left_wheel", "right_wheel")))


def test_missing_urdf_file_raises_model_configuration_error(tmp_path):
    with pytest.raises(ModelConfigurationError, match="not found"):
        RobotModel(RobotConfig(tmp_path / "none.urdf", ("left_wheel", "right_wheel")))


def test_wheel_radius_is_read_from_the_collision_cylinder_when_not_configured():
    cfg = whleaper_config()
    robot = RobotModel(RobotConfig(cfg.urdf_path, cfg.wheel_joints))
    assert robot.wheel_radius_m == pytest.approx(0.09)
    assert robot.joint_names == JOINT_NAMES  # URDF order is the wire order for our robot


def test_upkie_loads_given_only_its_wheel_joint_names():
    import upkie_description as upkie
    robot = RobotModel(RobotConfig(upkie.URDF_PATH, ("left_wheel", "right_wheel")))
    assert robot.num_joints == 6
    assert robot.legs["left"].pose_joints == ("left_hip", "left_knee")
    assert robot.wheel_radius_m == pytest.approx(0.05)


def test_leg_chains_end_at_the_wheels(robot):
    for side, leg in robot.legs.items():
        assert leg.wheel_joint == f"{side}_wheel"
        assert leg.wheel_forward_sign == 1.0
