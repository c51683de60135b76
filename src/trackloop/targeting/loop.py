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

Every pose is checked (:func:`~trackloop.targeting.checks.check_pose`) before any arithmetic:
a robot pose, a measurement or a command that is not a finite rigid 4x4 transform ends the run
at once with its own stop reason and a message, and nothing is sent to the robot after it.

>>> class ScaledTracker:                               # a unit mix-up in the tracker driver
...     def measure_tool(self):
...         return 2.0 * tracker.measure_tool()
>>> result = TargetingLoop(np.eye(4)).run(robot, ScaledTracker(), target)
>>> result.stop_reason.label, result.iterations
('bad_measurement', 0)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trackloop.errors import InputError, NotRigidError, Unreachable
from trackloop.geometry import transforms as tf
from trackloop.targeting import checks, law
from trackloop.targeting.protocols import Robot, Tracker
from trackloop.targeting.stopping import Decision, StopRule

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class IterationRecord:
    """One read of the robot and the tracker, and what was decided from it.

    ``moves`` is the number of moves commanded before this read; ``T_base_tcp`` the
    controller's pose when it was taken. ``T_base_tcp_next`` is the command computed: sent on
    ``move``, refused by the robot on ``unreachable``, withheld on ``bad_command``, ``None``
    when the loop stopped before computing one. Residual fields are ``None`` / ``nan`` when
    there was no usable measurement.

    On ``bad_robot_pose`` / ``bad_measurement`` the pose field keeps what was read, as a
    float64 array when it was numeric array data (of any shape, NaN included) and ``None``
    otherwise; ``message`` says what was wrong with it.
    """

    moves: int
    T_base_tcp: Array | None
    T_tracker_tool: Array | None
    residual: Array | None
    residual_mm: float
    residual_deg: float
    decision: Decision
    T_base_tcp_next: Array | None = None
    message: str = ""


@dataclass(frozen=True, slots=True)
class LoopResult:
    """The outcome of one run: how it stopped and every iteration on the way.

    ``final_mm`` / ``final_deg`` are the last residual measured (``nan`` if none was).
    """

    stop_reason: Decision
    iterations: int
    final_mm: float
    final_deg: float
    records: tuple[IterationRecord, ...]

    @property
    def converged(self) -> bool:
        return self.stop_reason is Decision.CONVERGED

    @property
    def message(self) -> str:
        """Why the run stopped, in words, where the last record says ("" otherwise)."""
        return self.records[-1].message if self.records else ""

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
        The calibration ``X*`` (TCP to tool DRF), mm; rigid within
        :data:`~trackloop.targeting.checks.POSE_ATOL` (float32 data is fine).
    rule : StopRule
        Thresholds, iteration cap and divergence rule (paper defaults).
    gain : float or numpy number
        Scaling factor on each correction, in (0, 2); 1 in the paper. Stored as a ``float``.

    Raises
    ------
    InputError
        If ``X*`` is not a finite rigid 4x4 transform (:class:`~trackloop.errors.NotRigidError`),
        ``gain`` is not a number in (0, 2) or ``rule`` is not a :class:`StopRule`.
    """

    def __init__(
        self,
        T_tcp_tool_est: ArrayLike,
        rule: StopRule | None = None,
        gain: float | np.floating[Any] | np.integer[Any] = 1.0,
    ) -> None:
        self.X_est = checks.check_pose(T_tcp_tool_est, checks.CALIBRATION)
        if rule is not None and not isinstance(rule, StopRule):
            raise InputError(f"rule: expected a StopRule, got {type(rule).__name__}")
        self.rule = rule if rule is not None else StopRule()
        self.gain = checks.check_gain(gain)

    def run(self, robot: Robot, tracker: Tracker, T_tracker_target: ArrayLike) -> LoopResult:
        """Run the loop until a stop rule holds.

        Each iteration reads ``robot.pose()`` and ``tracker.measure_tool()``, checks both, then
        either stops or computes the command, checks it and sends it with ``robot.move()``.

        Parameters
        ----------
        robot : Robot
        tracker : Tracker
        T_tracker_target : array_like (4, 4)
            The target ``Tg`` in the tracker frame, mm.

        Returns
        -------
        LoopResult
            Never raises for what the devices do: a lost view (``no_measurement``), a refused
            move (``unreachable``), a robot pose or measurement that is not a finite rigid 4x4
            transform (``bad_robot_pose``, ``bad_measurement``), or a command that is not one
            (``bad_command``, never sent) each end the run with its stop reason and a message.

        Raises
        ------
        InputError
            If ``T_tracker_target`` is not a finite rigid 4x4 transform.
        """
        target = checks.check_pose(T_tracker_target, checks.TARGET)
        records: list[IterationRecord] = []
        last_mm, last_deg = np.nan, np.nan
        initial_mm = np.nan
        moves = 0

        def stop(record: IterationRecord) -> LoopResult:
            records.append(record)
            return LoopResult(record.decision, moves, last_mm, last_deg, tuple(records))

        while True:
            B_read = robot.pose()
            try:
                B = checks.check_pose(B_read, checks.ROBOT_POSE)
            except NotRigidError as exc:
                return stop(
                    IterationRecord(
                        moves,
                        checks.as_read(B_read),
                        None,
                        None,
                        np.nan,
                        np.nan,
                        Decision.BAD_ROBOT_POSE,
                        message=str(exc),
                    )
                )
            M_read = tracker.measure_tool()
            if M_read is None:
                return stop(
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
            try:
                M = checks.check_pose(M_read, checks.MEASUREMENT)
            except NotRigidError as exc:
                return stop(
                    IterationRecord(
                        moves,
                        B,
                        checks.as_read(M_read),
                        None,
                        np.nan,
                        np.nan,
                        Decision.BAD_MEASUREMENT,
                        message=str(exc),
                    )
                )
            with np.errstate(over="ignore", invalid="ignore"):  # a runaway residual: diverged
                R = law.residual(M, target)
                last_mm = float(tf.translation_norm(R))
                last_rad = float(tf.rotation_angle(R))
            last_deg = float(np.degrees(last_rad))
            if moves == 0:
                initial_mm = last_mm
            decision = Decision(int(self.rule.decide(last_mm, last_rad, initial_mm, moves)))
            if decision is not Decision.MOVE:
                return stop(IterationRecord(moves, B, M, R, last_mm, last_deg, decision))
            with np.errstate(over="ignore", invalid="ignore"):  # whatever comes out is checked
                C = law.correction(self.X_est, R, self.gain)
                B_next = law.next_command(B, C)
            try:
                B_next = checks.check_pose(B_next, checks.COMMAND)
            except NotRigidError as exc:
                return stop(
                    IterationRecord(
                        moves,
                        B,
                        M,
                        R,
                        last_mm,
                        last_deg,
                        Decision.BAD_COMMAND,
                        checks.as_read(B_next),
                        f"not sent: {exc}",
                    )
                )
            try:
                robot.move(B_next)
            except Unreachable as exc:
                return stop(
                    IterationRecord(
                        moves, B, M, R, last_mm, last_deg, Decision.UNREACHABLE, B_next, str(exc)
                    )
                )
            records.append(
                IterationRecord(moves, B, M, R, last_mm, last_deg, Decision.MOVE, B_next)
            )
            moves += 1
