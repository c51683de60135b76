"""The loop trusts nothing it is given: bad measurements, robot poses and commands stop it at
once with their own stop reason and a message, never with an exception or 100 more moves."""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.models.paper import IdealRobot, RigidTracker
from trackloop.targeting import MAX_ITERATIONS, law
from trackloop.targeting.loop import LoopResult, TargetingLoop
from trackloop.targeting.stopping import Decision, StopRule

from conftest import rigid_poses

# 40 deg of calibration error about (1, 1, 1): about five moves to converge from 20 mm
N = tf.make_pose(tf.rotation_about_axis([1, 1, 1], np.radians(40)), [0, 0, 0])
X_EST = tf.inverse(N)
TARGET = tf.make_pose(np.eye(3), [20.0, 0.0, 0.0])


class _CountingRobot(IdealRobot):
    """The paper's robot, counting moves and able to report a bad pose from some read on."""

    def __init__(self, bad: Callable[[Any], Any] | None = None, after: int = 0) -> None:
        super().__init__(np.eye(4))
        self.bad, self.after, self.reads = bad, after, 0

    def pose(self) -> Any:
        self.reads += 1
        good = super().pose()
        return self.bad(good) if self.bad is not None and self.reads > self.after else good

    def true_pose(self) -> np.ndarray:
        """Where the robot really is (what the tracker sees), whatever ``pose()`` reports."""
        return super().pose()


class _FaultyTracker:
    """Measures the robot exactly for ``after`` reads, then returns ``bad(measurement)``."""

    def __init__(self, robot: Any, bad: Callable[[Any], Any], after: int) -> None:
        self.true_pose = getattr(robot, "true_pose", robot.pose)
        self.bad, self.after, self.calls = bad, after, 0

    def measure_tool(self) -> Any:
        self.calls += 1
        M = np.array(self.true_pose(), dtype=np.float64)  # X = G = Y = I
        return self.bad(M) if self.calls > self.after else M


def _with_nan(M):
    M = M.copy()
    M[0, 0] = np.nan
    return M


def _scaled_rotation(M):
    M = M.copy()
    M[:3, :3] *= 2.0
    return M


BAD_READS = {
    "x2 scaled": (lambda M: 2.0 * M, "expected a rigid transform"),
    "x2 rotation block": (_scaled_rotation, "singular values 2, 2, 2"),
    "NaN": (_with_nan, r"found NaN or inf at \[0, 0\]"),
    "inf": (lambda M: np.where(M == 0.0, np.inf, M), "found NaN or inf"),
    "3x3": (lambda M: M[:3, :3], r"got shape \(3, 3\)"),
    "1x4x4": (lambda M: M[None], r"got shape \(1, 4, 4\)"),
    "string": (lambda M: "0 0 0 1", "got a str '0 0 0 1'"),
    "short list": (lambda M: [1.0, 0.0, 0.0], r"got shape \(3,\)"),
    "ragged list": (lambda M: [[1.0, 0.0], [0.0]], "got a list of length 2"),
    "object": (lambda M: object(), "got an object of type object"),
    "booleans": (lambda M: M != 0.0, "got an array of dtype bool"),
}


def _assert_stopped_cleanly(res: LoopResult, robot: IdealRobot, decision: Decision, moves: int):
    assert res.stop_reason is decision and res.iterations == moves
    assert robot.moves == moves  # no move sent after the bad read
    assert [r.decision for r in res.records] == [Decision.MOVE] * moves + [decision]
    last = res.records[-1]
    assert last.T_base_tcp_next is None and last.residual is None
    assert np.isnan(last.residual_mm) and np.isnan(last.residual_deg)
    assert res.message == last.message and last.message
    if moves:  # the last good residual is reported
        assert res.final_mm == res.records[-2].residual_mm


@pytest.mark.parametrize("after", [0, 2])
@pytest.mark.parametrize("kind", list(BAD_READS))
def test_a_bad_measurement_stops_the_loop_at_once(kind, after):
    bad, match = BAD_READS[kind]
    robot = _CountingRobot()
    tracker = _FaultyTracker(robot, bad, after)
    res = TargetingLoop(X_EST).run(robot, tracker, TARGET)
    _assert_stopped_cleanly(res, robot, Decision.BAD_MEASUREMENT, after)
    assert tracker.calls == after + 1
    last = res.records[-1]
    assert last.message.startswith("tracker measurement T_tracker_tool")
    assert re.search(match, last.message), last.message
    assert res.stop_reason.label == "bad_measurement"
    assert res.as_dict()["stop_reason"] == "bad_measurement"


def test_the_record_keeps_what_was_read():
    robot = _CountingRobot()
    res = TargetingLoop(X_EST).run(robot, _FaultyTracker(robot, _with_nan, 1), TARGET)
    read = res.records[-1].T_tracker_tool
    assert read is not None and read.shape == (4, 4) and np.isnan(read[0, 0])
    np.testing.assert_array_equal(read[1:], RigidTracker(robot).measure_tool()[1:])
    robot = _CountingRobot()
    res = TargetingLoop(X_EST).run(robot, _FaultyTracker(robot, lambda M: M[:3, :3], 0), TARGET)
    read = res.records[-1].T_tracker_tool
    assert read is not None and read.shape == (3, 3)
    robot = _CountingRobot()
    res = TargetingLoop(X_EST).run(robot, _FaultyTracker(robot, lambda M: "M", 0), TARGET)
    assert res.records[-1].T_tracker_tool is None  # not an array
    np.testing.assert_array_equal(res.records[-1].T_base_tcp, np.eye(4))


def test_a_scaled_tracker_no_longer_drives_dozens_of_moves():
    """Before the check a x2 tracker ran until the divergence rule or the cap (37-100 moves)."""
    robot = _CountingRobot()
    res = TargetingLoop(X_EST).run(robot, _FaultyTracker(robot, lambda M: 2.0 * M, 0), TARGET)
    assert (res.stop_reason, robot.moves) == (Decision.BAD_MEASUREMENT, 0)


def test_none_still_means_no_measurement():
    robot = _CountingRobot()
    res = TargetingLoop(X_EST).run(robot, _FaultyTracker(robot, lambda M: None, 2), TARGET)
    assert (res.stop_reason, res.iterations, robot.moves) == (Decision.NO_MEASUREMENT, 2, 2)
    assert "no valid tool measurement" in res.message


@pytest.mark.parametrize("after", [0, 3])
@pytest.mark.parametrize("kind", list(BAD_READS))
def test_a_bad_robot_pose_stops_the_loop_at_once(kind, after):
    bad, match = BAD_READS[kind]
    robot = _CountingRobot(bad, after)
    tracker = _FaultyTracker(robot, lambda M: M, 0)
    res = TargetingLoop(X_EST).run(robot, tracker, TARGET)
    _assert_stopped_cleanly(res, robot, Decision.BAD_ROBOT_POSE, after)
    assert tracker.calls == after  # the tracker is not even read after a bad pose
    last = res.records[-1]
    assert last.T_tracker_tool is None
    assert last.message.startswith("robot pose T_base_tcp")
    assert re.search(match, last.message), last.message
    assert res.stop_reason.label == "bad_robot_pose"


def test_robot_pose_none_is_a_bad_robot_pose():
    robot = _CountingRobot(lambda B: None, 1)
    res = TargetingLoop(X_EST).run(robot, _FaultyTracker(robot, lambda M: M, 0), TARGET)
    assert (res.stop_reason, robot.moves) == (Decision.BAD_ROBOT_POSE, 1)
    assert res.records[-1].T_base_tcp is None
    assert "NoneType" in res.message


class _RecordingRobot:
    """A robot that sends whatever it is given (no check of its own), keeping every command."""

    def __init__(self) -> None:
        self.T_base_tcp = np.eye(4)
        self.sent: list[np.ndarray] = []

    def pose(self) -> np.ndarray:
        return self.T_base_tcp.copy()

    def move(self, T_base_tcp: np.ndarray) -> None:
        self.sent.append(np.array(T_base_tcp))
        self.T_base_tcp = np.array(T_base_tcp)

    def true_pose(self) -> np.ndarray:
        return self.T_base_tcp.copy()


@pytest.mark.parametrize(
    "corrupt", [lambda B: 2.0 * B, lambda B: np.where(B == 0.0, np.nan, B), lambda B: B[:3]]
)
def test_a_bad_command_never_reaches_the_robot(monkeypatch, corrupt):
    """A bug in the law that produced a non-rigid command stops the loop before robot.move."""
    good_next = law.next_command
    calls = {"n": 0}

    def buggy(T_base_tcp, C_j, alg=law.MATRIX):
        calls["n"] += 1
        B_next = good_next(T_base_tcp, C_j, alg)
        return corrupt(B_next) if calls["n"] >= 3 else B_next

    monkeypatch.setattr(law, "next_command", buggy)
    robot = _RecordingRobot()
    tracker = _FaultyTracker(robot, lambda M: M, 0)
    res = TargetingLoop(X_EST).run(robot, tracker, TARGET)
    assert (res.stop_reason, res.iterations, len(robot.sent)) == (Decision.BAD_COMMAND, 2, 2)
    assert all(float(tf.rigidity_error(T)) < 1e-12 for T in robot.sent)
    last = res.records[-1]
    assert last.message.startswith("not sent: command T_base_tcp")
    assert last.T_base_tcp_next is not None and last.residual is not None  # what was withheld
    assert res.stop_reason.label == "bad_command"


@given(rigid_poses(max_mm=300.0), rigid_poses(max_mm=300.0), st.floats(0.0, 40.0))
def test_float32_devices_converge_like_float64_ones(B0, T, n_deg):
    """OpenIGTLink sends float32: a robot and a tracker rounding every pose still converge."""
    Nn = tf.make_pose(tf.rotation_about_axis([1, 1, 1], np.radians(n_deg)), [0, 0, 0])
    X_est = tf.inverse(Nn).astype(np.float32)

    class Robot32(IdealRobot):
        def pose(self):
            return super().pose().astype(np.float32)

    robot = Robot32(B0.astype(np.float32))
    tracker = _FaultyTracker(robot, lambda M: M.astype(np.float32), 0)
    rule = StopRule(tol_mm=0.8, tol_deg=0.05)
    res = TargetingLoop(X_est, rule).run(robot, tracker, T.astype(np.float32))
    assert res.converged, (res.stop_reason, res.message)
    assert res.iterations <= 20 and robot.moves == res.iterations
    rec = res.records[-1]
    assert rec.T_tracker_tool is not None and rec.T_tracker_tool.dtype == np.float64
    assert rec.T_base_tcp is not None and rec.T_base_tcp.dtype == np.float64


@given(rigid_poses(max_mm=300.0), st.floats(-10.0, 10.0).filter(lambda s: abs(s - 1.0) > 1e-3))
def test_any_scaled_measurement_stops_before_any_move(B0, s):
    robot = IdealRobot(B0)
    res = TargetingLoop(X_EST).run(robot, _FaultyTracker(robot, lambda M: s * M, 0), TARGET)
    assert (res.stop_reason, robot.moves) == (Decision.BAD_MEASUREMENT, 0)


def test_bad_calibration_and_target_are_refused_with_their_names():
    for bad in ("eye", None, object(), np.eye(3), 2.0 * np.eye(4), np.full((4, 4), np.nan)):
        with pytest.raises(InputError, match=r"^calibration X\* \(T_tcp_tool_est\)"):
            TargetingLoop(bad)  # type: ignore[arg-type]
        robot = IdealRobot(np.eye(4))
        with pytest.raises(InputError, match=r"^target pose T_tracker_target"):
            TargetingLoop(np.eye(4)).run(robot, RigidTracker(robot), bad)  # type: ignore[arg-type]
        assert robot.moves == 0


def test_float32_calibration_and_target_are_accepted():
    X = tf.pose_from_rotvec([0.3, -0.2, 0.1], [10.0, 20.0, 30.0])
    robot = IdealRobot(np.eye(4))
    target = tf.pose_from_rotvec([0.1, 0.0, 0.2], [100.0, -50.0, 250.0])
    res = TargetingLoop(X.astype(np.float32)).run(
        robot, RigidTracker(robot, X), target.astype(np.float32)
    )
    assert (res.stop_reason, res.iterations) == (Decision.CONVERGED, 1)


def test_numpy_scalars_are_numbers_and_are_stored_as_python_numbers():
    rule = StopRule(
        tol_mm=np.float32(0.8),  # type: ignore[arg-type]
        tol_deg=np.float64(0.05),
        max_iterations=np.int64(5),  # type: ignore[arg-type]
        divergence_factor=np.int32(10),  # type: ignore[arg-type]
    )
    assert type(rule.tol_mm) is float and rule.tol_mm == pytest.approx(0.8)
    assert type(rule.tol_deg) is float and type(rule.divergence_factor) is float
    assert type(rule.max_iterations) is int and rule.max_iterations == 5
    loop = TargetingLoop(np.eye(4), rule, gain=np.float32(0.5))
    assert type(loop.gain) is float and loop.gain == 0.5
    robot = IdealRobot(np.eye(4))
    res = loop.run(robot, RigidTracker(robot), TARGET)
    assert res.converged


WRONG_TYPES: tuple[Any, ...] = ("0.8", None, True, np.bool_(True), [1], np.array([1.0]), 1 + 0j)
NUMPY_SCALARS: dict[str, Any] = {
    "tol_mm": np.float32(0.5),
    "tol_deg": np.float32(0.1),
    "max_iterations": np.int64(7),
    "divergence_factor": np.float32(4.0),
}


@pytest.mark.parametrize("field", list(NUMPY_SCALARS))
def test_each_stop_rule_field_takes_numpy_numbers_and_nothing_else(field):
    value = NUMPY_SCALARS[field]
    stored = getattr(StopRule(**{field: value}), field)
    assert type(stored) is (int if field == "max_iterations" else float)
    assert stored == pytest.approx(float(value))
    for wrong in WRONG_TYPES:
        with pytest.raises(InputError, match=rf"^{field}: expected a"):
            StopRule(**{field: wrong})


def test_gain_must_be_a_number_in_0_2():
    for wrong in (*WRONG_TYPES, 0.0, 2.0, -0.5, float("nan"), float("inf"), np.float32(2.5)):
        with pytest.raises(InputError, match=r"^gain: expected a"):
            TargetingLoop(np.eye(4), gain=wrong)


def test_max_iterations_has_a_documented_cap():
    assert MAX_ITERATIONS == 10_000
    assert StopRule(max_iterations=MAX_ITERATIONS).max_iterations == MAX_ITERATIONS
    with pytest.raises(InputError, match=r"^max_iterations: at most 10,000"):
        StopRule(max_iterations=MAX_ITERATIONS + 1)
    with pytest.raises(InputError, match="max_iterations"):
        StopRule(max_iterations=2.0)  # type: ignore[arg-type]


def test_the_rule_must_be_a_stop_rule():
    with pytest.raises(InputError, match=r"^rule: expected a StopRule"):
        TargetingLoop(np.eye(4), {"tol_mm": 0.8})  # type: ignore[arg-type]
