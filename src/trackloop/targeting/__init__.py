"""The targeting loop: residual, correction through the calibration, stop rules (eqs. 2-6).

Every strategy checks each pose it is given or reads with :func:`check_pose`
(:mod:`trackloop.targeting.checks`, tolerance :data:`POSE_ATOL`) before any arithmetic.
"""

from trackloop.targeting.checks import POSE_ATOL, check_pose
from trackloop.targeting.law import correction, next_command, residual
from trackloop.targeting.loop import IterationRecord, LoopResult, TargetingLoop
from trackloop.targeting.protocols import Robot, Tracker
from trackloop.targeting.stopping import MAX_ITERATIONS, Decision, StopRule

__all__ = [
    "MAX_ITERATIONS",
    "POSE_ATOL",
    "Decision",
    "IterationRecord",
    "LoopResult",
    "Robot",
    "StopRule",
    "TargetingLoop",
    "Tracker",
    "check_pose",
    "correction",
    "next_command",
    "residual",
]
