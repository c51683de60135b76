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

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trackloop.errors import (
    InputError,
    NoMeasurement,
    NotRigidError,
    RobotError,
    SafetyStop,
    Unreachable,
)
from trackloop.geometry import transforms as tf
from trackloop.targeting import checks, law
from trackloop.targeting.protocols import Measurement, Robot, Tracker
from trackloop.targeting.stopping import Decision, StopRule
from trackloop.targeting.strategies import (
    Corrector,
    RefinedCalibration,
    Strategy,
    check_strategy,
    shorten,
)
from trackloop.targeting.supervisor import MotionStop, Supervisor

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
    measurement: Measurement | None = None


@dataclass(frozen=True, slots=True)
class LoopResult:
    """The outcome of one run: how it stopped and every iteration on the way.

    ``final_mm`` / ``final_deg`` are the last residual measured (``nan`` if none was).
    ``refined`` is the calibration a ``refine`` run ended with (``None`` for the others).
    """

    stop_reason: Decision
    iterations: int
    final_mm: float
    final_deg: float
    records: tuple[IterationRecord, ...]
    refined: RefinedCalibration | None = None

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
    strategy : Strategy or str, optional
        How residuals become moves (:mod:`trackloop.targeting.strategies`): ``"paper"`` (the
        default, with ``gain``), ``"adaptive"``, ``"refine"``, or a :class:`Strategy` with its
        options (then it carries the gain: leave ``gain`` at 1).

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
        strategy: Strategy | str | None = None,
    ) -> None:
        self.X_est = checks.check_pose(T_tcp_tool_est, checks.CALIBRATION)
        if rule is not None and not isinstance(rule, StopRule):
            raise InputError(f"rule: expected a StopRule, got {type(rule).__name__}")
        self.rule = rule if rule is not None else StopRule()
        self.gain = checks.check_gain(gain)
        if strategy is None:
            self.strategy = Strategy("paper", gain=self.gain)
        else:
            self.strategy = check_strategy(strategy)
            if self.gain not in (1.0, self.strategy.gain):
                raise InputError(
                    f"gain: the strategy carries its own gain ({self.strategy.gain:g}); "
                    f"got gain={self.gain:g} as well"
                )
            self.gain = self.strategy.gain

    def run(
        self,
        robot: Robot,
        tracker: Tracker,
        T_tracker_target: ArrayLike,
        supervisor: Supervisor | None = None,
        on_record: Callable[[IterationRecord], None] | None = None,
        dry_run: bool = False,
    ) -> LoopResult:
        """Run the loop until a stop rule holds.

        Each iteration reads ``robot.pose()`` and the tracker (``measure()`` where it has one,
        else ``measure_tool()``), checks both, then either stops or computes the command, has
        the ``supervisor`` check it and sends it with ``robot.move()``.

        With a supervisor, every iteration also checks, for every strategy, that the robot
        settled where it was commanded, that it did not move while the tracker measured (a
        second pose read after the measurement), and that the motion the tracker saw is the
        commanded one (:meth:`~trackloop.targeting.supervisor.Supervisor.observe_motion`); a
        measurement that fails the last check is taken again once (one bad frame does not end a
        run), and a second failure stops the run with the check's own reason. The first
        residual must lie inside the supervisor's travel ball, and a strategy that shortens its
        moves (a bounded ``step``) also shortens them into that ball.

        Parameters
        ----------
        robot : Robot
        tracker : Tracker
        T_tracker_target : array_like (4, 4)
            The target ``Tg`` in the tracker frame, mm.
        supervisor : Supervisor, optional
            The safety supervisor (:mod:`trackloop.targeting.supervisor`): it sees every
            measurement and residual and every command before it is sent, and can only refuse.
        on_record : callable, optional
            Called with each :class:`IterationRecord` as soon as it exists (a live display, a
            session log): a ``move`` record before its command is sent, so that a crash during
            the move leaves it logged; a move the robot then refuses or fails is followed by a
            record of the same iteration with that stop reason (``result.records`` keeps only
            the latter).
        dry_run : bool
            Compute and check the first command (the supervisor included), then stop with
            ``dry_run`` without sending it.

        Returns
        -------
        LoopResult
            Never raises for what the devices do: a lost view or a stale or dropped tracker link
            (``no_measurement``), a refused move (``unreachable``), a robot pose or measurement
            that is not a finite rigid 4x4 transform (``bad_robot_pose``, ``bad_measurement``),
            a command that is not one (``bad_command``), a supervisor refusal (``safety_stop``),
            a motion check (``tracking_frozen``, ``robot_did_not_follow``, ``tool_moved``,
            ``uncommanded_motion``), a refining strategy's model error (``model_mismatch``) or
            a failed robot link (``robot_error``) each end the run with its stop reason and a
            message; nothing is sent after it.

        Raises
        ------
        InputError
            If ``T_tracker_target`` is not a finite rigid 4x4 transform.
        """
        target = checks.check_pose(T_tracker_target, checks.TARGET)
        if supervisor is not None:
            supervisor.use_calibration(self.X_est)
        corrector: Corrector | None = None
        if not self.strategy.is_plain_paper:
            corrector = self.strategy.corrector(self.X_est[None])
        records: list[IterationRecord] = []
        retreats = self.strategy.backtrack
        seen_at: NDArray[np.float64] | None = None  # the pose at which the tool was last seen
        last_C: NDArray[np.float64] | None = None  # the move sent from there
        last_sent: NDArray[np.float64] | None = None  # the last command the robot settled at
        last_mm, last_deg = np.nan, np.nan
        initial_mm = initial_rad = np.nan
        moves = 0

        def emit(record: IterationRecord) -> None:
            records.append(record)
            if on_record is not None:
                on_record(record)

        def stop(record: IterationRecord) -> LoopResult:
            emit(record)
            refined = None if corrector is None else RefinedCalibration.of(corrector)
            return LoopResult(record.decision, moves, last_mm, last_deg, tuple(records), refined)

        def early(decision: Decision, message: str, **fields: Any) -> LoopResult:
            base: dict[str, Any] = {
                "T_base_tcp": None,
                "T_tracker_tool": None,
                "residual": None,
                "residual_mm": np.nan,
                "residual_deg": np.nan,
            }
            base.update(fields)
            return stop(IterationRecord(moves, decision=decision, message=message, **base))

        def read_pose() -> NDArray[np.float64] | LoopResult:
            """The robot's pose, checked; or the result that ends the run."""
            try:
                B_read = robot.pose()
            except RobotError as exc:
                return early(Decision.ROBOT_ERROR, f"robot pose: {exc}")
            try:
                return checks.check_pose(B_read, checks.ROBOT_POSE)
            except NotRigidError as exc:
                return early(Decision.BAD_ROBOT_POSE, str(exc), T_base_tcp=checks.as_read(B_read))

        def send(
            B: NDArray[np.float64],
            B_next: Any,
            fields: dict[str, Any],
            message: str,
            retry: bool,
        ) -> IterationRecord | LoopResult | None:
            """Check one command and send it: its record once sent, a result that ends the
            run, or ``None`` when the robot refused it as unreachable and ``retry`` allows
            another, shorter one (the arm has not moved)."""
            nonlocal last_sent
            try:
                B_next = checks.check_pose(B_next, checks.COMMAND)
            except NotRigidError as exc:
                return early(
                    Decision.BAD_COMMAND,
                    f"not sent: {exc}",
                    T_base_tcp_next=checks.as_read(B_next),
                    **fields,
                )
            if supervisor is not None:
                try:
                    supervisor.check_command(B, B_next, moves, _joints(robot))
                except SafetyStop as exc:
                    return early(
                        Decision.SAFETY_STOP, f"not sent: {exc}", T_base_tcp_next=B_next, **fields
                    )
            if dry_run:
                return early(
                    Decision.DRY_RUN,
                    "the first command was computed and checked"
                    + (" by the supervisor" if supervisor is not None else "")
                    + "; not sent",
                    T_base_tcp_next=B_next,
                    **fields,
                )
            record = IterationRecord(
                moves, decision=Decision.MOVE, T_base_tcp_next=B_next, message=message, **fields
            )
            if on_record is not None:
                on_record(record)  # logged before it is sent: a crash mid-move leaves a trace
            try:
                robot.move(B_next)
            except Unreachable as exc:
                if retry:
                    return None
                return early(Decision.UNREACHABLE, str(exc), T_base_tcp_next=B_next, **fields)
            except RobotError as exc:
                return early(Decision.ROBOT_ERROR, f"move: {exc}", T_base_tcp_next=B_next, **fields)
            last_sent = B_next
            return record

        def measure(B: NDArray[np.float64]) -> tuple[Measurement | None, Any] | LoopResult:
            """A measurement and its checked pose (``None, None``: not measured)."""
            try:
                meas = _measure(tracker)
            except NoMeasurement as exc:
                return early(Decision.NO_MEASUREMENT, f"tracking lost: {exc}", T_base_tcp=B)
            if meas is None:
                return None, None
            try:
                return meas, checks.check_pose(meas.T_tracker_tool, checks.MEASUREMENT)
            except NotRigidError as exc:
                return early(
                    Decision.BAD_MEASUREMENT,
                    str(exc),
                    T_base_tcp=B,
                    T_tracker_tool=checks.as_read(meas.T_tracker_tool),
                )

        while True:
            B = read_pose()
            if isinstance(B, LoopResult):
                return B
            if supervisor is not None and last_sent is not None:
                try:
                    supervisor.check_followed(last_sent, B, moves)
                except MotionStop as exc:
                    return early(exc.decision, str(exc), T_base_tcp=B)
            got = measure(B)
            if isinstance(got, LoopResult):
                return got
            meas, M = got
            if meas is None and retreats > 0 and seen_at is not None and last_C is not None:
                # lost from view by the last move: that move again from where the tool was
                # seen, half as long (backtracking; a move of its own)
                retreats -= 1
                last_C = shorten(last_C[None], 0.5)[0]
                B_next = law.next_command(seen_at, last_C)
                lost: dict[str, Any] = {"T_base_tcp": B, "T_tracker_tool": None}
                lost |= {"residual": None, "residual_mm": np.nan, "residual_deg": np.nan}
                note = "tool not seen: the last move again from where it was seen, half as long"
                sent = send(B, B_next, lost, note, retry=False)
                if isinstance(sent, LoopResult):
                    return sent
                assert sent is not None
                record = sent
                records.append(record)
                moves += 1
                continue
            if meas is None:
                return early(
                    Decision.NO_MEASUREMENT,
                    "no valid tool measurement (out of view or volume)",
                    T_base_tcp=B,
                )
            if supervisor is not None:
                checked = self._supervise(supervisor, read_pose, measure, B, meas, M, moves)
                if isinstance(checked, LoopResult):
                    return checked
                failed, message, meas, M = checked
                if failed is not None:
                    fields = {"T_base_tcp": B, "T_tracker_tool": M, "measurement": meas}
                    return early(failed, message, **fields)
            with np.errstate(over="ignore", invalid="ignore"):  # a runaway residual: diverged
                R = law.residual(M, target)
                last_mm = float(tf.translation_norm(R))
                last_rad = float(tf.rotation_angle(R))
            last_deg = float(np.degrees(last_rad))
            seen: dict[str, Any] = {"T_base_tcp": B, "T_tracker_tool": M, "residual": R}
            seen |= {"residual_mm": last_mm, "residual_deg": last_deg, "measurement": meas}
            if moves == 0:
                initial_mm, initial_rad = last_mm, last_rad
                if supervisor is not None:
                    try:
                        supervisor.check_start(last_mm, last_deg, moves)
                    except SafetyStop as exc:
                        return early(Decision.SAFETY_STOP, f"not started: {exc}", **seen)
            decision = Decision(
                int(self.rule.decide(last_mm, last_rad, initial_mm, moves, initial_rad))
            )
            if decision is Decision.CONVERGED and supervisor is not None:
                confirmed = self._confirm(supervisor, read_pose, measure, B, meas, M, moves)
                if confirmed is not None:
                    if isinstance(confirmed, LoopResult):
                        return confirmed
                    return early(confirmed[0], confirmed[1], **seen)
            if decision is not Decision.MOVE:
                if corrector is not None:  # the last move's pair, for the final refit
                    corrector.observe(np.zeros(1, np.intp), B[None], M[None], R[None])
                return stop(IterationRecord(moves, decision=decision, **seen))
            if supervisor is not None:
                try:
                    supervisor.observe_residual(last_mm, moves)
                except SafetyStop as exc:
                    return early(Decision.SAFETY_STOP, str(exc), **seen)
            with np.errstate(over="ignore", invalid="ignore"):  # whatever comes out is checked
                if corrector is None:
                    C = law.correction(self.X_est, R, self.gain)
                else:
                    C = corrector.correct(np.zeros(1, np.intp), B[None], M[None], R[None], moves)[0]
            if corrector is not None and corrector.model_error[0]:
                return early(Decision.MODEL_MISMATCH, corrector.model_error_message(0), **seen)
            if supervisor is not None and self.strategy.step.bounded and np.all(np.isfinite(C)):
                C = supervisor.shorten_into_travel(B, C)  # shortened, as the step limit does
            tries = self.strategy.backtrack
            for attempt in range(tries + 1):  # a refused move is retried shorter (backtrack)
                with np.errstate(over="ignore", invalid="ignore"):
                    C_try = C if attempt == 0 else shorten(C[None], 0.5**attempt)[0]
                    B_next = law.next_command(B, C_try)
                sent = send(B, B_next, seen, "", retry=attempt < tries)
                if isinstance(sent, LoopResult):
                    return sent
                if sent is not None:
                    record = sent
                    break
            seen_at, last_C = B, C_try
            records.append(record)
            moves += 1

    @staticmethod
    def _still_and_sharp(
        supervisor: Supervisor,
        read_pose: Callable[[], NDArray[np.float64] | LoopResult],
        B: NDArray[np.float64],
        meas: Measurement,
        moves: int,
    ) -> LoopResult | tuple[Decision, str] | None:
        """After a measurement taken at ``B``: the robot's pose read again must be ``B`` (no
        motion while no command was in flight) and the frames averaged must be sharp (the
        tracking-quality gate). ``None`` when both hold, else the result or the stop."""
        B_after = read_pose()
        if isinstance(B_after, LoopResult):
            return B_after
        try:
            supervisor.check_still(B, B_after, moves)
            supervisor.check_measurement(meas, moves)
        except MotionStop as exc:
            return exc.decision, str(exc)
        except SafetyStop as exc:
            return Decision.SAFETY_STOP, str(exc)
        return None

    @staticmethod
    def _confirm(
        supervisor: Supervisor,
        read_pose: Callable[[], NDArray[np.float64] | LoopResult],
        measure: Callable[[NDArray[np.float64]], tuple[Measurement | None, Any] | LoopResult],
        B: NDArray[np.float64],
        meas: Measurement,
        M: NDArray[np.float64],
        moves: int,
    ) -> LoopResult | tuple[Decision, str] | None:
        """A converged measurement confirmed by a second one at the same pose (``None``), or
        why not: the result that ends the run, or ``(decision, message)``. When the second
        does not repeat the first, a third decides: it must repeat the first."""
        failed: MotionStop | None = None
        for _ in range(2):
            again = measure(B)
            if isinstance(again, LoopResult):
                return again
            meas2, M2 = again
            if meas2 is None:
                return Decision.NO_MEASUREMENT, "not confirmed: the tool was not seen again"
            still = TargetingLoop._still_and_sharp(supervisor, read_pose, B, meas2, moves)
            if still is not None:
                return still
            try:
                supervisor.confirm_at_rest(B, M, meas, M2, meas2, moves)
            except MotionStop as exc:
                if failed is not None:
                    return exc.decision, str(exc)
                failed = exc
                continue
            if failed is not None:
                supervisor.note(
                    "outlier",
                    "the confirming measurement did not repeat the converged one, a third did: "
                    "the second is discarded as an outlier",
                    moves,
                )
            return None
        raise AssertionError("unreachable")  # pragma: no cover

    @staticmethod
    def _supervise(
        supervisor: Supervisor,
        read_pose: Callable[[], NDArray[np.float64] | LoopResult],
        measure: Callable[[NDArray[np.float64]], tuple[Measurement | None, Any] | LoopResult],
        B: NDArray[np.float64],
        meas: Measurement,
        M: NDArray[np.float64],
        moves: int,
    ) -> LoopResult | tuple[Decision | None, str, Measurement, NDArray[np.float64]]:
        """The supervisor's checks of one measurement taken at ``B``: the arm still while it was
        measured, the tracking quality, and the motion seen; one re-measurement when the motion
        check fails. Returns the result that ends the run, or ``(decision, message,
        measurement, pose)``: ``decision`` is ``None`` for the measurement accepted (possibly
        the second), else the stop reason of the failed check."""
        first: tuple[NDArray[np.float64], Measurement] | None = None
        for _ in range(2):
            still = TargetingLoop._still_and_sharp(supervisor, read_pose, B, meas, moves)
            if isinstance(still, LoopResult):
                return still
            if still is not None:
                return still[0], still[1], meas, M
            try:
                supervisor.observe_motion(B, M, meas, moves, first=first)
            except MotionStop as exc:
                if first is not None:
                    return exc.decision, str(exc), meas, M
                again = measure(B)  # once more: one bad frame does not end a run
                if isinstance(again, LoopResult):
                    return again
                if again[0] is None:
                    return exc.decision, str(exc), meas, M
                first = (M, meas)
                meas, M = again[0], again[1]
                continue
            return None, "", meas, M
        raise AssertionError("unreachable")  # pragma: no cover


def _measure(tracker: Tracker) -> Measurement | None:
    """The tracker's :class:`Measurement` (``measure()``), or ``measure_tool()`` wrapped."""
    measure = getattr(tracker, "measure", None)
    if callable(measure):
        m = measure()
        if m is None or isinstance(m, Measurement):
            return m
        return Measurement(m)  # a tracker whose measure() returns a bare matrix
    T = tracker.measure_tool()
    return None if T is None else Measurement(T)


def _joints(robot: Robot) -> Array | None:
    """The robot's current joints where it reports them (``joints()``), else ``None``."""
    joints = getattr(robot, "joints", None)
    if not callable(joints):
        return None
    try:
        q = joints()
        return None if q is None else np.asarray(q, dtype=np.float64)
    except (RobotError, TypeError, ValueError):
        return None
