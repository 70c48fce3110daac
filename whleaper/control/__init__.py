"""The balance pipeline of SLIDE, one tick at a time: state estimation, the equivalent pendulum,
the wheeled-inverted-pendulum model and its scheduled LQR gains, the leg IK (a ProxSuite QP), gravity
feed-forward, and the tick that chains them (:class:`BalanceCore`, compiled in ``native/`` where
it builds). Pure computation: no I/O (docs/design.md §4)."""

from whleaper.control.core import BalanceCore
from whleaper.control.estimation import EstimatedState, StateEstimator
from whleaper.control.feedforward import GravityFeedforward, balanced_attitude
from whleaper.control.ik import IkSettings, LegIK, LegTargets, PoseCommand, leg_targets_for_pose
from whleaper.control.lqr import GainSchedule, LqrWeights, ScheduledGain, forward_gain, yaw_gain
from whleaper.control.pendulum import EquivalentPendulum, contact_point, equivalent_pendulum
from whleaper.control.tick import CoreOutput, TickState
from whleaper.control.wip import WipParameters

__all__ = ["BalanceCore", "CoreOutput", "EquivalentPendulum", "EstimatedState", "GainSchedule", "GravityFeedforward",
           "IkSettings", "LegIK", "LegTargets", "LqrWeights", "PoseCommand", "ScheduledGain", "StateEstimator", "TickState",
           "WipParameters", "balanced_attitude", "contact_point", "equivalent_pendulum", "forward_gain",
           "leg_targets_for_pose", "yaw_gain"]
