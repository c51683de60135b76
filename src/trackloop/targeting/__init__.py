"""The targeting loop: residual, correction through the calibration, stop rules (eqs. 2-6),
and the safety supervisor in front of every command.

Every strategy checks each pose it is given or reads with :func:`check_pose`
(:mod:`trackloop.targeting.checks`, tolerance :data:`POSE_ATOL`) before any arithmetic.
"""

from trackloop.targeting.checks import POSE_ATOL, check_pose
from trackloop.targeting.law import correction, next_command, residual
from trackloop.targeting.loop import IterationRecord, LoopResult, TargetingLoop
from trackloop.targeting.protocols import Measurement, Robot, Tracker
from trackloop.targeting.stopping import MAX_ITERATIONS, Decision, StopRule
from trackloop.targeting.supervisor import SafetyEvent, SafetyLimits, Supervisor

__all__ = [
    "MAX_ITERATIONS",
    "POSE_ATOL",
    "Decision",
    "IterationRecord",
    "LoopResult",
    "Measurement",
    "Robot",
    "SafetyEvent",
    "SafetyLimits",
    "StopRule",
    "Supervisor",
    "TargetingLoop",
    "Tracker",
    "check_pose",
    "correction",
    "next_command",
    "residual",
]
