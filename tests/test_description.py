"""The URDF: generated from the parameter file, Table I limits, and the same inertias in
Pinocchio and pybullet."""

import math
import os
import tempfile

import numpy as np
import pinocchio as pin
import pybullet
import pytest

from whleaper.model.description import generate_urdf
from whleaper.model.joints import JOINT_NAMES
from whleaper.model.params import DEFAULT_URDF_FILE, load_parameters


def test_committed_urdf_is_what_the_generator_writes():
    assert DEFAULT_URDF_FILE.read_text() == generate_urdf(load_parameters()), \
        "whleaper/robots/urdf/whleaper.urdf is stale: run `python -m whleaper.model.description`"


def test_total_mass_is_the_design_figure_12_8_kg(robot):
    assert robot.total_mass_kg == pytest.approx(12.8, abs=1e-12)


def test_link_inertias_are_the_solid_formulas(robot):
    # Wheel: solid cylinder r = 0.09, h = 0.04, m = 0.8 about its axle (y) and across it.
    wheel = robot.model.inertias[robot.model.getJointId("left_wheel")]
    assert wheel.inertia[1, 1] == pytest.approx(0.5 * 0.8 * 0.09**2, rel=1e-12)
    assert wheel.inertia[0, 0] == pytest.approx(0.8 * (3 * 0.09**2 + 0.04**2) / 12, rel=1e-12)
    # Base: box 0.20 x 0.32 x 0.16, 6 kg, its centre 0.05 m above the hip axes.
    base = robot.model.inertias[1]
    assert base.lever[2] == pytest.approx(0.05)
    assert base.inertia[2, 2] == pytest.approx(6.0 * (0.20**2 + 0.32**2) / 12, rel=1e-12)


def test_joint_ranges_and_efforts_follow_table_1(robot):
    expected = {"hip_roll": (-20, 5, 18), "hip_yaw": (-5, 5, 18), "hip_pitch": (-60, 0, 18), "knee": (0, 120, 50)}
    assert robot.joint_names == JOINT_NAMES
    for side in ("left", "right"):
        for kind, (lo, hi, effort) in expected.items():
            k = robot.joint_index(f"{side}_{kind}")
            assert math.degrees(robot.lower_rad[k]) == pytest.approx(lo)
            assert math.degrees(robot.upper_rad[k]) == pytest.approx(hi)
            assert robot.effort_nm[k] == effort
        wheel = robot.joint_index(f"{side}_wheel")
        assert math.isinf(robot.lower_rad[wheel]) and robot.effort_nm[wheel] == 18


def _wheel_centre(robot, qj, side):
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.configuration(qj))
    return data.oMf[robot.legs[side].wheel_center_frame_id].translation


@pytest.mark.parametrize("side, outward", [("left", 1.0), ("right", -1.0)])
def test_negative_hip_roll_is_abduction_on_both_legs(robot, side, outward):
    q = np.zeros(robot.num_joints)
    q[robot.joint_index(f"{side}_hip_roll")] = math.radians(-20)
    centre = _wheel_centre(robot, q, side)
    # 0.5 m of leg swung out by 20 deg: the wheel moves 0.171 m outward.
    assert outward * (centre[1] - outward * 0.12) == pytest.approx(0.5 * math.sin(math.radians(20)), abs=1e-9)


def test_negative_hip_pitch_moves_the_thigh_forward_and_knee_flexion_the_calf_back(robot):
    q = np.zeros(robot.num_joints)
    q[robot.joint_index("left_hip_pitch")] = math.radians(-30)
    assert _wheel_centre(robot, q, "left")[0] == pytest.approx(0.5 * math.sin(math.radians(30)), abs=1e-9)
    q[robot.joint_index("left_knee")] = math.radians(60)
    centre = _wheel_centre(robot, q, "left")
    assert centre[0] == pytest.approx(0.0, abs=1e-9)  # nominal pose: wheel under the hip
    assert -centre[2] + 0.09 == pytest.approx(0.523, abs=1e-3)  # hip height of docs/design.md §1


def test_positive_hip_yaw_turns_the_wheel_heading_left(robot):
    from whleaper.control.ik import wheel_angles
    q = np.zeros(robot.num_joints)
    q[robot.joint_index("left_hip_yaw")] = math.radians(5)
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, robot.configuration(q))
    heading, camber = wheel_angles(robot.axle(data, "left"))
    assert math.degrees(heading) == pytest.approx(5.0, abs=1e-9)
    assert camber == pytest.approx(0.0, abs=1e-12)


class _CaptureFd:
    """Captures what C code writes to stdout/stderr (pybullet prints its warnings there)."""

    def __enter__(self):
        self.file = tempfile.TemporaryFile(mode="w+b")
        self.saved = [os.dup(1), os.dup(2)]
        for fd in (1, 2):
            os.dup2(self.file.fileno(), fd)
        return self

    def __exit__(self, *exc):
        for fd, saved in zip((1, 2), self.saved):
            os.dup2(saved, fd)
            os.close(saved)
        self.file.seek(0)
        self.text = self.file.read().decode(errors="replace")
        self.file.close()


@pytest.fixture(scope="module")
def bullet():
    client = pybullet.connect(pybullet.DIRECT)
    with _CaptureFd() as out:
        body = pybullet.loadURDF(str(DEFAULT_URDF_FILE), flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                                 physicsClientId=client)
    yield client, body, out.text
    pybullet.disconnect(client)


def test_pybullet_loads_the_urdf_without_warnings(bullet):
    _, _, log = bullet
    assert "warning" not in log.lower() and "error" not in log.lower(), log


def test_mass_com_and_every_link_inertia_agree_between_pinocchio_and_pybullet(robot, bullet, rng):
    client, body, _ = bullet
    names = {pybullet.getJointInfo(body, j, physicsClientId=client)[1].decode(): j
             for j in range(pybullet.getNumJoints(body, physicsClientId=client))}
    model = robot.model
    data = model.createData()
    for _ in range(5):
        qj = robot.random_positions(rng)
        base_pos = rng.uniform(-1, 1, 3)
        base_quat = pin.Quaternion(*rng.normal(size=4)).normalized()
        q = robot.configuration(qj, base_quat.coeffs(), base_pos)
        pin.forwardKinematics(model, data, q)
        # pybullet's base position is its inertial frame: place it where Pinocchio has it.
        base_inertia = model.inertias[1]
        com0 = pin.SE3(base_quat.matrix(), base_pos).act(base_inertia.lever)
        pybullet.resetBasePositionAndOrientation(body, com0, base_quat.coeffs(), physicsClientId=client)
        for name, angle in zip(robot.joint_names, qj):
            pybullet.resetJointState(body, names[name], angle, physicsClientId=client)
        total_mass, weighted = 0.0, np.zeros(3)
        links = [(1, -1)] + [(model.getJointId(n), names[n]) for n in robot.joint_names]
        for jid, link in links:
            info = pybullet.getDynamicsInfo(body, link, physicsClientId=client)
            mass, diag = info[0], np.array(info[2])
            if link == -1:  # the base's pose in pybullet is that of its inertial (principal) frame
                pos, orn = pybullet.getBasePositionAndOrientation(body, physicsClientId=client)
            else:
                state = pybullet.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)
                pos, orn = state[0], state[1]  # CoM frame (principal axes) in the world
            rot = np.array(pybullet.getMatrixFromQuaternion(orn)).reshape(3, 3)
            inertia_bullet = rot @ np.diag(diag) @ rot.T
            pin_inertia = model.inertias[jid]
            placement = data.oMi[jid]
            com_pin = placement.act(pin_inertia.lever)
            inertia_pin = placement.rotation @ pin_inertia.inertia @ placement.rotation.T
            assert mass == pytest.approx(pin_inertia.mass, rel=1e-6)
            np.testing.assert_allclose(pos, com_pin, atol=1e-6 * max(1.0, np.linalg.norm(com_pin)))
            np.testing.assert_allclose(inertia_bullet, inertia_pin, atol=1e-6 * np.abs(inertia_pin).max())
            total_mass += mass
            weighted += mass * np.array(pos)
        assert total_mass == pytest.approx(pin.computeTotalMass(model), rel=1e-6)
        np.testing.assert_allclose(weighted / total_mass, pin.centerOfMass(model, data, q), atol=1e-6)


def test_pinocchio_loads_the_urdf_with_a_free_flyer(robot):
    assert robot.model.joints[1].shortname() == "JointModelFreeFlyer"
    assert robot.model.nv == 6 + 10
