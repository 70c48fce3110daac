"""The simulated robot side in-process: IMU emulation, terrain, joint locks, the support, pushes,
and the zenoh configuration the processes start with."""

import json
import math

import numpy as np
import pybullet
import pytest

from whleaper.net.transport import DEFAULT_CONFIG, make_config
from whleaper.sim.world import ImuNoise, SimWorld


@pytest.fixture
def world(robot):
    w = SimWorld(robot)
    yield w
    w.close()


def test_imu_reads_gravity_and_the_attitude_of_a_held_tilted_robot(robot, world):
    world.reset(hold=True, pitch_rad=0.2)
    for _ in range(5):
        s = world.read()
        world.step(s, None)
    s = world.read()
    w, x, y, z = s.quat_wxyz
    pitch = math.asin(2 * (w * y - z * x))
    truth_pitch = world.truth()["base_rpy_rad"][1]
    assert pitch == pytest.approx(truth_pitch, abs=1e-6)
    # At rest the accelerometer reads +g along the world's up axis, seen from the tilted IMU.
    up_in_imu = np.array([-math.sin(truth_pitch), 0.0, math.cos(truth_pitch)])
    assert s.accel == pytest.approx(9.81 * up_in_imu, abs=0.05)
    assert np.abs(s.gyro).max() < 1e-3


def test_imu_bias_and_noise_are_what_was_asked(robot):
    w = SimWorld(robot, imu_noise=ImuNoise(gyro_std_rad_s=0.01, gyro_bias_rad_s=(0.02, 0.0, -0.01)), seed=1)
    try:
        w.reset(hold=True)
        gyros = []
        for _ in range(2000):
            s = w.read()
            gyros.append(s.gyro)
            w.step(s, None)
        g = np.array(gyros)
        assert g.mean(axis=0) == pytest.approx([0.02, 0.0, -0.01], abs=1e-3)
        assert g.std(axis=0) == pytest.approx([0.01] * 3, rel=0.1)
    finally:
        w.close()


def _ground_height(world, x):
    hit = pybullet.rayTest([x, 0.3, 2.0], [x, 0.3, -2.0], physicsClientId=world.client)[0]
    return hit[3][2]


def test_terrain_slope_step_barrier_and_obstacles_are_where_asked(robot, world):
    world.set_terrain("slope", angle_deg=10.0)
    assert _ground_height(world, 1.0) == pytest.approx(math.tan(math.radians(10.0)), abs=1e-3)  # uphill forward
    out = world.reset(hold=False)
    for _ in range(200):
        world.step(world.read(), None)
    centres = world.truth()["wheel_centres_m"]
    for c in centres:  # wheels resting on the slope: centre one radius from the plane
        n = np.array([-math.sin(math.radians(10)), 0.0, math.cos(math.radians(10))])
        assert float(n @ np.array(c)) == pytest.approx(robot.wheel_radius_m, abs=3e-3)
    assert out["base_position_m"][2] > 0.4
    world.set_terrain("step", height_m=0.08, distance_m=1.0)
    assert _ground_height(world, 0.5) == pytest.approx(0.0, abs=1e-6)
    assert _ground_height(world, 3.0) == pytest.approx(0.08, abs=1e-6)
    world.set_terrain("barrier", height_m=0.05, distance_m=1.0, depth_m=0.05)
    assert _ground_height(world, 1.025) == pytest.approx(0.05, abs=1e-6)
    assert _ground_height(world, 1.2) == pytest.approx(0.0, abs=1e-6)
    world.set_terrain("obstacles", obstacles=[{"x_m": 2.0, "y_m": 0.3, "size_m": [0.2, 0.2, 0.3]}])
    assert _ground_height(world, 2.0) == pytest.approx(0.3, abs=1e-6)
    assert world.terrain["obstacles"] == 1
    from whleaper.errors import InvalidInputError
    for bad in ({"kind": "lava"}, {"kind": "slope", "angle_deg": 45}, {"kind": "step", "height_m": -0.1},
                {"kind": "obstacles", "obstacles": [{"x_m": 1.0}]}):
        with pytest.raises(InvalidInputError):
            world.set_terrain(**bad)


def test_locked_joints_do_not_move_whatever_the_command(robot, world):
    world.reset(hold=True)
    pos, _ = pybullet.getBasePositionAndOrientation(world.body, physicsClientId=world.client)
    pybullet.changeConstraint(world.hold_cid, [pos[0], pos[1], pos[2] + 0.3], maxForce=5000,
                              physicsClientId=world.client)  # lifted: the wheels swing free
    locked = world.lock(["hip_roll", "hip_yaw"])
    assert locked == ["hip_roll", "hip_yaw"]
    roll, yaw = robot.joint_index("left_hip_roll"), robot.joint_index("left_hip_yaw")
    q_des = np.zeros(10)
    q_des[[roll, yaw]] = -0.3, 0.08
    command = (q_des, np.zeros(10), np.full(10, 200.0), np.full(10, 2.0), np.zeros(10))
    for _ in range(500):
        world.step(world.read(), command)
    s = world.read()
    assert abs(s.q[roll]) < 1e-3 and abs(s.q[yaw]) < 1e-3
    assert world.faults()[roll] & 8 and not world.faults()[robot.joint_index("left_knee")] & 8
    world.lock([])
    for _ in range(500):
        world.step(world.read(), command)
    assert world.read().q[roll] < -0.2  # unlocked, the command moves it


@pytest.mark.slow
@pytest.mark.parametrize("locks", [(), ("hip_yaw",), ("hip_roll", "hip_yaw")])
def test_a_robot_with_locked_hips_still_turns_on_its_wheels_while_sliding(robot, locks):
    """0.6 rad/s asked for 0.87 s while sliding at 0.5 m/s (the detour's steer): every
    configuration turns more than 15° (10, 8 and 6 DOF alike: the wheels do the turning), the locked joints
    within a degree of where they were locked. A rigid lock (pybullet's joint motor) turned the
    6-DOF robot 0.1°."""
    from conftest import Loop

    from whleaper.wire.messages import Mode
    loop = Loop(robot)
    loop.world.lock(list(locks))
    loop.ctl.lock(list(locks))
    loop.balance()
    loop.run(1.5, speed_m_s=0.5)
    yaw0 = loop.world.truth()["base_rpy_rad"][2]
    loop.run(0.87, speed_m_s=0.5, yaw_rate_rad_s=0.6)
    assert loop.ctl.mode == Mode.SLIDE
    assert math.degrees(loop.world.truth()["base_rpy_rad"][2] - yaw0) > 15.0
    q = loop.world.read().q
    for kind in locks:
        for side in ("left", "right"):
            assert abs(q[robot.joint_index(f"{side}_{kind}")]) < math.radians(1.0)
    loop.world.close()


def test_support_holds_the_base_and_a_push_moves_it_once_released(robot, world):
    world.reset(hold=True)
    z0 = world.truth()["base_position_m"][2]
    for _ in range(300):
        world.step(world.read(), None)  # damping: the legs would fold, the support holds the base
    assert world.truth()["base_position_m"][2] == pytest.approx(z0, abs=2e-3)
    world.reset(hold=False)
    world.push([128.0, 0.0, 0.0], 0.1)  # 12.8 N s on 12.8 kg
    for _ in range(100):
        world.step(world.read(), None)
    assert world.truth()["base_velocity_m_s"][0] > 0.6


def test_default_zenoh_configuration_stays_on_this_machine():
    config = make_config(DEFAULT_CONFIG)
    listen = json.loads(config.get_json("listen/endpoints"))
    assert listen and all(ep.startswith("tcp/127.0.0.1:") for ep in listen)
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_both_zenoh_configurations_give_the_1khz_messages_a_deep_transmit_queue():
    """zenoh's default data queue (2 batches) dropped express states at the sender in a stall of a
    few ms; 16 batches (zenoh's maximum) rode out a busy machine in bench/record.py."""
    from whleaper.net.transport import CONFIG_DIR

    for name in ("local.json5", "network.json5"):
        config = make_config(CONFIG_DIR / name)
        assert json.loads(config.get_json("transport/link/tx/queue/size"))["data"] == 16, name


def test_latency_stats_count_a_late_answer_as_late_and_a_missing_one_against_on_time():
    """The loop benchmark's figures: an answer arriving after the next state went out is in the
    latency (2.5 ms here, not on time); a state never answered lowers the on-time ratio; repeated,
    unknown and too-old answers are ignored."""
    from whleaper.net.transport import LatencyStats

    stats = LatencyStats(1e-3)
    stats.sent(1, 0.000)
    stats.answer(1, 0.0004)          # on time: 0.4 ms
    stats.answer(1, 0.0005)          # a repeat: ignored
    stats.sent(2, 0.001)
    stats.sent(3, 0.002)
    stats.sent(4, 0.003)
    stats.answer(2, 0.0035)          # late: 2.5 ms, after states 3 and 4 went out
    stats.answer(4, 0.0033)          # on time
    stats.answer(99, 0.004)          # never sent
    stats.sent(4 + LatencyStats.HISTORY, 0.2)
    stats.answer(4, 0.2001)          # its slot now holds a newer state: ignored
    s = stats.summary()
    assert (s["ticks"], s["answered"], s["on_time"]) == (5, 3, 2)  # state 3 and the last one unanswered
    assert s["on_time_ratio"] == pytest.approx(2 / 5)
    assert stats.latencies_us.values().max() == pytest.approx(2500.0)


def test_a_sample_window_holds_the_latest_samples_in_memory_taken_once():
    """The statistics' ring: its buffer is allocated (and written) at start and never again, so a
    service's memory does not grow with its samples; past its size it holds the latest ones."""
    from whleaper.net.transport import SampleWindow
    w = SampleWindow(1000)
    buffer = w._buf
    assert len(w) == 0
    for k in range(2500):
        w.append(float(k))
    assert len(w) == 1000 and w.values().base is buffer
    assert sorted(w.values()) == [float(k) for k in range(1500, 2500)]  # the latest 1000
    w.clear()
    assert len(w) == 0 and w.values().size == 0
