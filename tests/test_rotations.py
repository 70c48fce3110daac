"""The rotation helpers (whleaper/rotations.py) against scipy's Rotation, to 1e-12."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from whleaper.rotations import (
    cross,
    gravity_in_base,
    heading_of,
    quat_mul_xyzw,
    quat_wxyz_to_matrix,
    roll_pitch_of,
    rot_y,
    rot_z,
    rpy_matrix,
    rpy_to_wxyz,
)

RPY = [(0.1, -0.2, 0.3), (-0.4, 0.05, 2.5), (0.0, 0.0, -3.0), (0.3, 1.2, -1.0)]


def _wxyz(r: Rotation) -> np.ndarray:
    x, y, z, w = r.as_quat()
    return np.array([w, x, y, z])


@pytest.mark.parametrize("rpy", RPY)
def test_the_base_orientation_is_roll_pitch_yaw_about_fixed_axes(rpy):
    expected = Rotation.from_euler("xyz", rpy)  # extrinsic x, y, z: R = Rz Ry Rx
    assert rpy_matrix(*rpy) == pytest.approx(expected.as_matrix(), abs=1e-12)
    w, x, y, z = rpy_to_wxyz(*rpy)
    assert Rotation.from_quat([x, y, z, w]).as_matrix() == pytest.approx(expected.as_matrix(), abs=1e-12)


@pytest.mark.parametrize("rpy", RPY)
def test_roll_pitch_and_heading_read_back_from_the_quaternion(rpy):
    q = _wxyz(Rotation.from_euler("xyz", rpy))
    assert roll_pitch_of(q) == pytest.approx(rpy[:2], abs=1e-12)
    assert heading_of(q) == pytest.approx(rpy[2], abs=1e-12)


@pytest.mark.parametrize("rpy", RPY)
def test_the_matrix_of_a_quaternion_normalises_it(rpy):
    r = Rotation.from_euler("xyz", rpy)
    assert quat_wxyz_to_matrix(3.0 * _wxyz(r)) == pytest.approx(r.as_matrix(), abs=1e-12)


@pytest.mark.parametrize("rpy", RPY)
def test_gravity_in_base_is_the_world_down_axis_in_body_coordinates(rpy):
    r = Rotation.from_euler("xyz", rpy)
    assert gravity_in_base(_wxyz(r)) == pytest.approx(r.inv().apply([0.0, 0.0, -1.0]), abs=1e-12)


def test_the_quaternion_product_composes_rotations_in_pybullets_order():
    a, b = Rotation.from_euler("xyz", RPY[0]), Rotation.from_euler("xyz", RPY[1])
    assert Rotation.from_quat(quat_mul_xyzw(a.as_quat(), b.as_quat())).as_matrix() == pytest.approx((a * b).as_matrix(), abs=1e-12)


def test_elementary_rotations_and_the_cross_product():
    assert rot_y(0.7) == pytest.approx(Rotation.from_euler("y", 0.7).as_matrix(), abs=1e-12)
    assert rot_z(-2.0) == pytest.approx(Rotation.from_euler("z", -2.0).as_matrix(), abs=1e-12)
    a, b = (0.3, -1.0, 2.0), (1.5, 0.2, -0.7)
    assert cross(a, b) == pytest.approx(np.cross(a, b), abs=1e-15)
    assert heading_of((math.cos(0.5), 0.0, 0.0, math.sin(0.5))) == pytest.approx(1.0, abs=1e-12)
