"""Whleaper: the control stack of a 10-DOF bipedal wheeled robot.

The package is laid out by concern, each layer importing only the ones below it
(docs/design.md §6):

- :mod:`whleaper.model`: parameters, URDF, the Pinocchio model;
- :mod:`whleaper.control`: estimation, equivalent pendulum, WIP and LQR, leg IK, feed-forward, the tick;
- :mod:`whleaper.walking`: the walking policy and the WALK mode's walker;
- :mod:`whleaper.wire`: messages, keys, kinematics RPC answers, recordings;
- :mod:`whleaper.devices`: the IMU's, motors' and EtherCAT's byte protocols;
- :mod:`whleaper.modes`: the mode machine, teleop limits, manoeuvres, jump, motor limits;
- :mod:`whleaper.analysis`: scenarios, timelines, plots;
- :mod:`whleaper.sim`: the pybullet world;
- :mod:`whleaper.net`: zenoh sessions, the service shell, the client API, process start-up.

The names below load on first use, so that ``import whleaper`` costs nothing and a process sets up
its libraries (:mod:`whleaper.net`) before numpy loads.
"""

from __future__ import annotations

import importlib

#: Public name -> the module that defines it.
_PUBLIC = {
    "load_whleaper": "whleaper.model", "RobotModel": "whleaper.model", "nominal_joint_positions": "whleaper.model",
    "JOINT_NAMES": "whleaper.model",
    "BalanceCore": "whleaper.control", "equivalent_pendulum": "whleaper.control", "GainSchedule": "whleaper.control",
    "LqrWeights": "whleaper.control", "LegIK": "whleaper.control", "PoseCommand": "whleaper.control",
    "StateEstimator": "whleaper.control", "WipParameters": "whleaper.control",
    "Controller": "whleaper.modes", "TeleopLimits": "whleaper.modes", "CommandLimits": "whleaper.modes",
    "MlpPolicy": "whleaper.walking",
    "Mode": "whleaper.wire", "Teleop": "whleaper.wire", "Keys": "whleaper.wire",
    "StackClient": "whleaper.net", "RpcError": "whleaper.net",
    "WhleaperError": "whleaper.errors", "InvalidInputError": "whleaper.errors",
}

__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'whleaper' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
