"""The targeting loop: residual, correction through the calibration, stop rules (eqs. 2-6)."""

from trackloop.targeting.law import correction, next_command, residual
from trackloop.targeting.loop import IterationRecord, LoopResult, TargetingLoop
from trackloop.targeting.protocols import Robot, Tracker
from trackloop.targeting.stopping import Decision, StopRule

__all__ = [
    "Decision",
    "IterationRecord",
    "LoopResult",
    "Robot",
    "StopRule",
    "TargetingLoop",
    "Tracker",
    "correction",
    "next_command",
    "residual",
]
