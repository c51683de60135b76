"""The single-trial loop: eq. 7, each stop reason, records and input checks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackloop.errors import InputError, Unreachable
from trackloop.geometry import transforms as tf
from trackloop.models.paper import IdealRobot, RigidTracker
from trackloop.targeting import law
from trackloop.targeting.loop import TargetingLoop
from trackloop.targeting.stopping import Decision, StopRule

from conftest import assert_pose_close

vec = st.lists(st.floats(-200, 200), min_size=3, max_size=3)


@given(vec, vec, vec)
def test_pure_translation_error_converges_in_one_move(n_t, b_t, t_t):
    """Eq. 7: N and R_0 pure translations -> B_1 = T, whatever the calibration error."""
    N = tf.make_pose(np.eye(3), n_t)
    robot = IdealRobot(tf.make_pose(np.eye(3), b_t))
    target = tf.make_pose(np.eye(3), t_t)
    res = TargetingLoop(tf.inverse(N)).run(robot, RigidTracker(robot), target)
    assert res.converged
    start_mm = float(np.linalg.norm(np.subtract(t_t, b_t)))
    assert res.iterations == (0 if start_mm < 0.8 else 1)
    assert res.final_mm < (start_mm + 1e-12 if res.iterations == 0 else 1e-9)


def test_general_world_frames_one_move_with_exact_calibration(rng):
    """With X* = X, one move reaches the target for any rigid X, G·Y, B0 and T (eq. 3-4)."""
    X = tf.pose_from_rotvec(rng.normal(size=3), rng.normal(size=3) * 50)
    GY = tf.pose_from_rotvec(rng.normal(size=3), rng.normal(size=3) * 500)
    B0 = tf.pose_from_rotvec(rng.normal(size=3), rng.normal(size=3) * 300)
    T = tf.pose_from_rotvec(rng.normal(size=3), rng.normal(size=3) * 300)
    robot = IdealRobot(B0)
    res = TargetingLoop(X).run(robot, RigidTracker(robot, X, GY), T)
    assert (res.stop_reason, res.iterations) == (Decision.CONVERGED, 1)
    assert_pose_close(tf.compose(GY, robot.pose(), X), T, 1e-9, 1e-9)


def test_records_describe_every_iteration():
    N = tf.make_pose(tf.rotation_about_axis([1, 1, 1], np.radians(30)), [0, 0, 0])
    robot = IdealRobot(np.eye(4))
    target = tf.make_pose(np.eye(3), [0, 0, 100.0])
    res = TargetingLoop(tf.inverse(N)).run(robot, RigidTracker(robot), target)
    assert res.converged and res.iterations == len(res.records) - 1
    assert [r.moves for r in res.records] == list(range(res.iterations + 1))
    assert all(r.decision is Decision.MOVE for r in res.records[:-1])
    assert res.records[-1].decision is Decision.CONVERGED
    for a, b in zip(res.records[:-1], res.records[1:], strict=True):
        np.testing.assert_array_equal(a.T_base_tcp_next, b.T_base_tcp)
        assert b.residual_mm < a.residual_mm  # contraction by 2 sin(15 deg) per move
    first = res.records[0]
    assert first.residual is not None and first.T_tracker_tool is not None
    assert first.residual_mm == pytest.approx(100.0)
    assert_pose_close(first.residual, law.residual(first.T_tracker_tool, target))
    assert res.as_dict() == {
        "converged": True,
        "iterations": res.iterations,
        "final_mm": res.final_mm,
        "final_deg": res.final_deg,
        "stop_reason": "converged",
    }


def test_stops_at_the_iteration_cap():
    N = tf.make_pose(tf.rotation_about_axis([1, 1, 1], np.radians(59)), [0, 0, 0])
    robot = IdealRobot(np.eye(4))
    target = tf.make_pose(np.eye(3), [0, 0, 100.0])
    res = TargetingLoop(tf.inverse(N), StopRule(max_iterations=10)).run(
        robot, RigidTracker(robot), target
    )
    assert (res.stop_reason, res.iterations, robot.moves) == (Decision.MAX_ITERATIONS, 10, 10)
    assert not res.converged


def test_stops_on_divergence_beyond_60_degrees():
    # |t_{j+1}| = 2 sin(N/2) |t_perp|: at N = 120 deg the residual grows by sqrt(3) per move
    N = tf.make_pose(tf.rotation_about_axis([0, 0, 1], np.radians(120)), [0, 0, 0])
    robot = IdealRobot(np.eye(4))
    target = tf.make_pose(np.eye(3), [10.0, 0, 0])
    res = TargetingLoop(tf.inverse(N)).run(robot, RigidTracker(robot), target)
    assert res.stop_reason is Decision.DIVERGED
    assert res.final_mm > 100.0
    assert res.iterations == int(np.ceil(np.log(10) / np.log(np.sqrt(3)))) + 0  # 10x bound


class _BlindTracker:
    def __init__(self, tracker: RigidTracker, after: int) -> None:
        self.tracker, self.after, self.calls = tracker, after, 0

    def measure_tool(self):
        self.calls += 1
        return None if self.calls > self.after else self.tracker.measure_tool()


class _WalledRobot(IdealRobot):
    def move(self, T_base_tcp):
        if T_base_tcp[0, 3] > 5.0:
            raise Unreachable("x beyond 5 mm")
        super().move(T_base_tcp)


def test_lost_view_and_refused_move_stop_cleanly():
    N = tf.make_pose(tf.rotation_about_axis([1, 1, 1], np.radians(40)), [0, 0, 0])
    target = tf.make_pose(np.eye(3), [20.0, 0, 0])
    robot = IdealRobot(np.eye(4))
    res = TargetingLoop(tf.inverse(N)).run(robot, _BlindTracker(RigidTracker(robot), 3), target)
    assert (res.stop_reason, res.iterations) == (Decision.NO_MEASUREMENT, 3)
    assert res.records[-1].T_tracker_tool is None and np.isfinite(res.final_mm)
    robot = _WalledRobot(np.eye(4))
    res = TargetingLoop(tf.inverse(N)).run(robot, RigidTracker(robot), target)
    assert res.stop_reason is Decision.UNREACHABLE and robot.moves == res.iterations
    assert "x beyond" in res.records[-1].message


def test_gain_below_one_takes_more_moves_but_converges():
    N = tf.make_pose(tf.rotation_about_axis([1, 1, 1], np.radians(20)), [0, 0, 0])
    target = tf.make_pose(np.eye(3), [30.0, 0, 0])
    counts = []
    for g in (1.0, 0.5):
        robot = IdealRobot(np.eye(4))
        res = TargetingLoop(tf.inverse(N), gain=g).run(robot, RigidTracker(robot), target)
        assert res.converged
        counts.append(res.iterations)
    assert counts[1] > counts[0]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"tol_mm": -1.0}, "tol_mm"),
        ({"tol_deg": 0.0}, "tol_deg"),
        ({"tol_mm": float("nan")}, "tol_mm"),
        ({"max_iterations": -1}, "max_iterations"),
        ({"divergence_factor": 1.0}, "divergence_factor"),
    ],
)
def test_stop_rule_validation(kwargs, match):
    with pytest.raises(InputError, match=match):
        StopRule(**kwargs)


def test_loop_refuses_bad_calibration_target_and_gain():
    with pytest.raises(InputError, match="calibration"):
        TargetingLoop(np.diag([1.0, 2.0, 1.0, 1.0]))
    with pytest.raises(InputError, match="gain"):
        TargetingLoop(np.eye(4), gain=0.0)
    robot = IdealRobot(np.eye(4))
    bad = np.eye(4)
    bad[0, 0] = np.nan
    with pytest.raises(InputError, match="target pose"):
        TargetingLoop(np.eye(4)).run(robot, RigidTracker(robot), bad)


def test_decide_orders_converged_before_cap():
    rule = StopRule(max_iterations=5)
    codes = rule.decide(
        [0.1, 5.0, 5.0, np.nan, 100.5], [0.0, 0.0, 0.0, 0.0, 0.0], [10.0] * 5, [5, 5, 2, 1, 1]
    )
    assert codes.tolist() == [
        Decision.CONVERGED,
        Decision.MAX_ITERATIONS,
        Decision.MOVE,
        Decision.DIVERGED,
        Decision.DIVERGED,
    ]
