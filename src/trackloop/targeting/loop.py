"""The single-trial targeting loop that drives a :class:`Robot` and a :class:`Tracker`.

>>> import numpy as np
>>> from trackloop.geometry import pose_from_rotvec
>>> from trackloop.models.paper import IdealRobot, RigidTracker
>>> robot = IdealRobot(np.eye(4))
>>> tracker = RigidTracker(robot)                      # X = G = Y = I, no noise
>>> target = pose_from_rotvec([0.0, 0.0, 0.0], [10.0, 5.0, 0.0])
>>> result = TargetingLoop(np.eye(4)).run(robot, tracker, target)
>>> result.stop_reason.label, result.iterations
('converged', 1)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trackloop.errors import InputError, Unreachable
from trackloop.geometry import transforms as tf
from trackloop.targeting import law
from trackloop.targeting.protocols import Robot, Tracker
from trackloop.targeting.stopping import Decision, StopRule

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class IterationRecord:
    """One measurement of the loop and what was decided from it.

    ``moves`` is the number of moves commanded before this measurement; ``T_base_tcp`` the
    controller's pose when it was taken. ``T_base_tcp_next`` is the command sent (``None`` when
    the loop stopped here). Residual fields are ``nan`` when there was no measurement.
    """

    moves: int
    T_base_tcp: Array
    T_tracker_tool: Array | None
    residual: Array | None
    residual_mm: float
    residual_deg: float
    decision: Decision
    T_base_tcp_next: Array | None = None
    message: str = ""


@dataclass(frozen=True, slots=True)
class LoopResult:
    """The outcome of one run: how it stopped and every iteration on the way."""

    stop_reason: Decision
    iterations: int
    final_mm: float
    final_deg: float
    records: tuple[IterationRecord, ...]

    @property
    def converged(self) -> bool:
        return self.stop_reason is Decision.CONVERGED

    def as_dict(self) -> dict[str, object]:
        """The summary the CLI prints with ``--json``."""
        return {
            "converged": self.converged,
            "iterations": self.iterations,
            "final_mm": self.final_mm,
            "final_deg": self.final_deg,
            "stop_reason": self.stop_reason.label,
        }


class TargetingLoop:
    """Iterative targeting (eqs. 2-6) from outside the robot's controller.

    Parameters
    ----------
    T_tcp_tool_est : array_like (4, 4)
        The calibration ``X*`` (TCP to tool DRF), mm.
    rule : StopRule
        Thresholds, iteration cap and divergence rule (paper defaults).
    gain : float
        Scaling factor on each correction, in (0, 2); 1 in the paper.
    """

    def __init__(
        self, T_tcp_tool_est: ArrayLike, rule: StopRule | None = None, gain: float = 1.0
    ) -> None:
        self.X_est = tf.check_rigid(T_tcp_tool_est, "calibration X*")
        if not (np.isfinite(gain) and 0.0 < gain < 2.0):
            raise InputError(f"gain: expected a number in (0, 2), got {gain!r}")
        self.rule = rule if rule is not None else StopRule()
        self.gain = float(gain)

    def run(self, robot: Robot, tracker: Tracker, T_tracker_target: ArrayLike) -> LoopResult:
        """Run the loop until a stop rule holds; never raises for a refused move or lost view."""
        target = tf.check_rigid(T_tracker_target, "target pose")
        records: list[IterationRecord] = []
        initial_mm = np.nan
        last_mm, last_deg = np.nan, np.nan
        moves = 0
        while True:
            B = np.asarray(robot.pose(), dtype=np.float64)
            M = tracker.measure_tool()
            if M is None:
                records.append(
                    IterationRecord(
                        moves,
                        B,
                        None,
                        None,
                        np.nan,
                        np.nan,
                        Decision.NO_MEASUREMENT,
                        message="no valid tool measurement (out of view or volume)",
                    )
                )
                return LoopResult(Decision.NO_MEASUREMENT, moves, last_mm, last_deg, tuple(records))
            R = law.residual(np.asarray(M, dtype=np.float64), target)
            last_mm = float(tf.translation_norm(R))
            last_rad = float(tf.rotation_angle(R))
            last_deg = float(np.degrees(last_rad))
            if moves == 0:
                initial_mm = last_mm
            decision = Decision(int(self.rule.decide(last_mm, last_rad, initial_mm, moves)))
            if decision is not Decision.MOVE:
                records.append(IterationRecord(moves, B, M, R, last_mm, last_deg, decision))
                return LoopResult(decision, moves, last_mm, last_deg, tuple(records))
            C = law.correction(self.X_est, R, self.gain)
            B_next = law.next_command(B, C)
            try:
                robot.move(B_next)
            except Unreachable as exc:
                records.append(
                    IterationRecord(
                        moves, B, M, R, last_mm, last_deg, Decision.UNREACHABLE, B_next, str(exc)
                    )
                )
                return LoopResult(Decision.UNREACHABLE, moves, last_mm, last_deg, tuple(records))
            records.append(
                IterationRecord(moves, B, M, R, last_mm, last_deg, Decision.MOVE, B_next)
            )
            moves += 1
