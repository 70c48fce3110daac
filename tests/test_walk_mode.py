"""WALK mode in the controller (whleaper/modes/controller.py, in-process over the simulator's
world): the switch through the stance, the refusals, joint targets within the ranges whatever the
policy outputs, and the hand-back to SLIDE."""

import numpy as np
import pytest
from conftest import Loop
from walking_helpers import random_policy

from whleaper.model.robot import load_whleaper
from whleaper.modes.controller import Controller
from whleaper.resources import POLICIES_DIR
from whleaper.walking.policy import MlpPolicy
from whleaper.walking.walker import WalkPhase
from whleaper.wire.messages import Mode


@pytest.fixture(scope="module")
def robot():
    return load_whleaper()


def test_walk_is_refused_without_a_policy_for_the_configuration_and_outside_slide(robot):
    ctl = Controller(robot, walk_policies={"8dof": random_policy()})
    ok, reason = ctl.request_mode(Mode.WALK)
    assert not ok and "from SLIDE" in reason
    loop = Loop(robot, {"8dof": random_policy()})
    loop.balance()
    ok, reason = loop.ctl.request_mode(Mode.WALK)
    assert not ok and "walking policy for the 10dof robot" in reason and "8dof" in reason
    assert loop.ctl.mode == Mode.SLIDE
    loop.world.close()


def test_slide_to_walk_settles_in_the_stance_then_runs_the_policy_at_50_hz_within_the_joint_ranges(robot):
    # A wild untrained policy: WALK starts it only after settling, and its targets stay in range.
    loop = Loop(robot, {"10dof": random_policy(scale=3.0)})
    loop.balance()
    ok, _ = loop.ctl.request_mode(Mode.WALK)
    walker = loop.ctl.walker
    assert ok and loop.ctl.mode == Mode.WALK and walker.phase == WalkPhase.SETTLE
    loop.run(0.9)
    assert walker.phase == WalkPhase.SETTLE and walker.evaluations == 0  # settle.min_s (1 s) in the stance first
    loop.run(4.0)  # the wild policy falls: WALK goes to DAMP, never past the joint ranges
    times = {m.split(":")[0]: t for t, m in loop.event_times}
    started, fell = times["walking policy started"], times["WALK → DAMP"]
    assert loop.ctl.mode == Mode.DAMP and loop.ctl.fallen and fell > started
    assert walker.evaluations / (fell - started) == pytest.approx(50.0, rel=0.1)  # 50 Hz inside the 1 kHz loop
    assert loop.max_excess <= 1e-9
    loop.world.close()


def test_a_slide_request_while_settling_returns_to_slide_without_a_fall(robot):
    loop = Loop(robot, {"10dof": random_policy()})
    loop.balance()
    loop.ctl.request_mode(Mode.WALK)
    loop.run(0.3)
    ok, reason = loop.ctl.request_mode(Mode.SLIDE)
    assert ok and loop.ctl.mode == Mode.SLIDE, reason
    loop.run(2.0)
    assert loop.ctl.mode == Mode.SLIDE and not loop.ctl.fallen
    loop.world.close()


@pytest.mark.slow
def test_slide_after_walk_starts_at_the_legs_measured_height_and_does_not_throw_the_base_up(robot):
    """The walking legs sag under their PD gains; the hand-back gives the LQR the pose the legs
    are in (height and roll over the ground from their kinematics) and moves it to the teleop's
    over walk_return_s. A SLIDE pose at the stance's height would straighten the legs within
    0.1 s, throwing the base up: a wheel leaves the ground and spins up under the LQR's torque
    (its speed estimate running away while the robot stands) and the robot falls. The committed
    policy walks forward
    at 0.2 m/s for 2 s here, then SLIDE: the first SLIDE pose is the legs' (within 2 mm), the
    base rises at under 0.15 m/s over the first 0.3 s, the speed estimate stays under 1 m/s,
    the pose is the teleop's after walk_return_s, and the robot slides on at 0.5 m/s."""
    import pybullet

    from whleaper.control.ik import LegIK
    loop = Loop(robot, {"10dof": MlpPolicy.load(POLICIES_DIR / "walk_10dof.npz")})
    loop.world.rng = np.random.default_rng(1)
    loop.balance()
    assert loop.ctl.request_mode(Mode.WALK)[0]
    loop.run(2.5, height_m=0.52)
    loop.run(2.0, speed_m_s=0.2, height_m=0.52)
    assert loop.ctl.mode == Mode.WALK and not loop.ctl.fallen
    loop.ctl.request_mode(Mode.SLIDE)
    while loop.ctl.mode == Mode.WALK:
        q = loop.world.read().q
        loop.run(0.001, height_m=0.52)
        assert loop.ctl.t_s < 20.0
    legs = np.concatenate([q[leg.pose_idx] for leg in robot.legs.values()])
    c = LegIK(robot).forward(legs)
    height = robot.wheel_radius_m - 0.5 * (c["left"][0][2] + c["right"][0][2])
    loop.run(0.001, height_m=0.52)  # the first SLIDE tick
    assert loop.ctl._pose.base_height_m == pytest.approx(height, abs=0.002)
    assert abs(height - 0.52) > 0.005  # the legs had sagged: the test would see a jump
    w, rise, speed = loop.world, 0.0, 0.0
    t0 = loop.ctl.t_s
    while loop.ctl.t_s - t0 < 0.3:
        loop.run(0.001, height_m=0.52)
        rise = max(rise, pybullet.getBaseVelocity(w.body, physicsClientId=w.client)[0][2])
        speed = max(speed, abs(loop.ctl.last.state.x_dot_m_s))
    assert rise < 0.15 and speed < 1.0, (rise, speed)
    loop.run(loop.ctl.settings.walk_return_s, height_m=0.52)
    assert loop.ctl._pose.base_height_m == pytest.approx(0.52, abs=1e-9)
    loop.run(1.5, speed_m_s=0.5, height_m=0.52)
    assert loop.ctl.mode == Mode.SLIDE and not loop.ctl.fallen
    assert loop.ctl.last.state.x_dot_m_s > 0.3
    # The hand-back is no push: the recovery layers wait for it to end. Where the walk's last step
    # rolls the base at 0.8 rad/s they would set off (3 of 10 seeded walk_switch runs through the
    # processes stopped short, tests/test_walk_stack.py); this run stays below that either way.
    assert not any("recovery" in e or e.startswith("curb:") for e in loop.events), loop.events
    loop.world.close()
