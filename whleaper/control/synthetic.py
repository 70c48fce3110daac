"""A synthetic sensor trajectory for timing and equivalence checks of the balance tick (the
benchmark and the compiled-tick test replay the same one).

Not physically integrated: a squat between 0.40 m and 0.56 m, the body rocking ±3°, the wheels
turning at 3 rad/s, and a pose command that changes every tick (so the IK works every tick).
"""

from __future__ import annotations

import math

import numpy as np

from whleaper.control.ik import PoseCommand


def synthetic_inputs(robot, n: int, dt: float):
    """Sensor readings of a robot squatting and rocking (not physically integrated: timing only)."""
    for k in range(n):
        t = k * dt
        height = 0.48 + 0.08 * math.sin(2 * math.pi * 0.5 * t)
        # Symmetric leg with the wheel under the hip: knee from the height, hip pitch = -knee/2.
        c = max(-1.0, min(1.0, (height - robot.wheel_radius_m) / 0.5))
        knee = 2.0 * math.acos(c)
        qj = np.zeros(robot.num_joints)
        qj[[2, 7]] = -0.5 * knee
        qj[[3, 8]] = knee
        qj[[4, 9]] = 3.0 * t
        dqj = np.zeros(robot.num_joints)
        dqj[[4, 9]] = 3.0
        pitch = math.radians(3.0) * math.sin(2 * math.pi * 1.3 * t)
        quat = np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
        gyro = np.array([0.0, math.radians(3.0) * 2 * math.pi * 1.3 * math.cos(2 * math.pi * 1.3 * t), 0.0])
        pose = PoseCommand(base_height_m=height + 0.002 * math.sin(40 * t), leg_split_m=0.02 * math.sin(t))
        yield t, quat, gyro, qj, dqj, pose
