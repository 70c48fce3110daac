"""Shared fixtures: the robot model is loaded once per test session; small helpers."""

import math
import time

import numpy as np
import pytest

from whleaper.model import load_whleaper


@pytest.fixture(scope="session")
def robot():
    return load_whleaper()


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)


def leg_pose(robot, hip_pitch_deg, knee_deg, hip_roll_deg=0.0, hip_yaw_deg=0.0, right=None):
    """Joint vector with the same leg angles on both legs (or ``right`` = (roll, yaw, pitch, knee))."""
    values = {}
    right = right or (hip_roll_deg, hip_yaw_deg, hip_pitch_deg, knee_deg)
    for side, angles in (("left", (hip_roll_deg, hip_yaw_deg, hip_pitch_deg, knee_deg)), ("right", right)):
        for kind, deg in zip(("hip_roll", "hip_yaw", "hip_pitch", "knee"), angles):
            values[f"{side}_{kind}"] = math.radians(deg)
    return robot.joint_vector(values)


def wait_until(predicate, timeout_s: float = 10.0, poll_s: float = 0.01):
    """``predicate()``'s first truthy value, polled until ``timeout_s``; AssertionError after."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        out = predicate()
        if out:
            return out
        time.sleep(poll_s)
    raise AssertionError(f"condition not reached within {timeout_s} s")


class Loop:
    """The simulator's world and the controller in one process, the state through its codec;
    ``teleop`` (Teleop fields) sent every 50 ticks by a client that holds control."""

    def __init__(self, robot, policies=None):
        from services.sim_world import SimWorld
        from whleaper.controller import Controller
        self.world, self.ctl, self.seq = SimWorld(robot), Controller(robot, walk_policies=policies), 0
        self.world.reset(hold=True)
        self.max_excess = 0.0
        self.events, self.event_times = [], []
        self.teleop_seq = 0

    def run(self, seconds: float, **teleop):
        from whleaper.messages import Teleop, decode_state, encode_state
        from whleaper.motors import clamp_command
        w, ctl = self.world, self.ctl
        for k in range(int(round(seconds * 1000))):
            if teleop and k % 50 == 0:
                self.teleop_seq += 1
                ctl.on_teleop(Teleop(client_id=1, seq=self.teleop_seq, take_control=True, **teleop))
            s = w.read()
            self.seq += 1
            state = decode_state(encode_state(self.seq, w.t, s.quat_wxyz, s.gyro, s.accel, s.q, s.dq, w.applied_tau,
                                              None, w.faults()))
            ctl.accept(state)
            cmd = ctl.step(state)
            if cmd.enable:
                excess = np.maximum(cmd.q_des - w.limits.upper_rad, 0) + np.maximum(w.limits.lower_rad - cmd.q_des, 0)
                self.max_excess = max(self.max_excess, float(excess.max()))
            self.events += [e["message"] for e in ctl.events]
            self.event_times += [(e["t_s"], e["message"]) for e in ctl.events]
            ctl.events.clear()
            w.step(s, clamp_command(w.limits, cmd.q_des, cmd.dq_des, cmd.kp, cmd.kd, cmd.tau_ff) if cmd.enable else None)

    def balance(self):
        from whleaper.messages import Mode
        self.run(0.01)  # a state first: STAND needs one
        assert self.ctl.request_mode(Mode.STAND)[0]
        self.run(0.5)
        assert self.ctl.request_mode(Mode.SLIDE)[0]
        self.world.release()
        self.run(1.0)
