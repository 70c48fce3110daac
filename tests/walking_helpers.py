"""Helpers shared by the walking tests (test_walking_policy, test_walker, test_walk_*): small
policies and attitudes."""

import math
from pathlib import Path

import numpy as np

from whleaper.walking.policy import ACTION_SIZE, OBS_SIZE, SWING_LIFT_M, MlpPolicy

ROOT = Path(__file__).resolve().parents[1]


def random_policy(seed: int = 0, scale: float = 0.3, hidden: int = 16) -> MlpPolicy:
    rng = np.random.default_rng(seed)
    weights = [(scale * rng.standard_normal((hidden, OBS_SIZE)), np.zeros(hidden)),
               (scale * rng.standard_normal((ACTION_SIZE, hidden)), np.zeros(ACTION_SIZE))]
    return MlpPolicy(weights, np.zeros(OBS_SIZE), np.ones(OBS_SIZE), meta={"config": "10dof"})


def yaw_quat(yaw_rad: float) -> tuple:
    return (math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad))


def constant_policy(hip_roll_action: float, **meta) -> MlpPolicy:
    """A policy whose every action is zero but the left hip roll's (which tells who acts)."""
    bias = np.zeros(ACTION_SIZE)
    bias[0] = hip_roll_action
    return MlpPolicy([(np.zeros((4, OBS_SIZE)), np.zeros(4)), (np.zeros((ACTION_SIZE, 4)), bias)], np.zeros(OBS_SIZE),
                     np.ones(OBS_SIZE), meta={"config": "10dof", "swing_lift_m": SWING_LIFT_M, **meta})
