"""The fused kernel of the paper's recursion equals the numpy engine trial by trial."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from trackloop import kernels
from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.kernels import paper
from trackloop.kernels.paper import run_batch_compiled
from trackloop.studies.config import preset
from trackloop.studies.engine import BatchResult, run_batch
from trackloop.studies.grid import Grid, build_grid
from trackloop.targeting.stopping import Decision, StopRule

from conftest import assert_pose_close


@pytest.fixture(autouse=True)
def numpy_engine() -> Iterator[None]:
    """``run_batch`` is the numpy oracle in this module (it dispatches to the compiled
    kernel by default); the kernel is called directly."""
    with kernels.using("numpy"):
        yield


@pytest.fixture(scope="module")
def grid() -> Grid:
    """Every 13th trial of the paper's grid: all four variations, N from 0 to 60 deg."""
    g = build_grid(preset("simulation"))
    return g.take(np.arange(0, g.n, 13))


def assert_same(ref: BatchResult, res: BatchResult) -> None:
    np.testing.assert_array_equal(res.stop, ref.stop)
    np.testing.assert_array_equal(res.iterations, ref.iterations)
    assert res.stop.dtype == ref.stop.dtype and res.iterations.dtype == ref.iterations.dtype
    np.testing.assert_allclose(res.final_mm, ref.final_mm, atol=1e-9, rtol=0)
    np.testing.assert_allclose(res.final_deg, ref.final_deg, atol=1e-9, rtol=0)


def test_paper_grid_equals_the_numpy_engine(grid):
    rule = preset("simulation").rule
    ref = run_batch(
        grid.T_base_tcp0, grid.T_tracker_target, grid.T_tcp_tool_est, rule, keep_final_pose=True
    )
    res = run_batch_compiled(
        grid.T_base_tcp0, grid.T_tracker_target, grid.T_tcp_tool_est, rule, keep_final_pose=True
    )
    assert_same(ref, res)
    assert set(np.unique(ref.stop)) == {Decision.CONVERGED, Decision.MAX_ITERATIONS}
    assert res.final_T_base_tcp is not None and ref.final_T_base_tcp is not None
    assert_pose_close(res.final_T_base_tcp, ref.final_T_base_tcp, atol_mm=1e-9, atol_deg=1e-9)
    # the same quaternion arithmetic in the same order: the residuals agree to the last bit
    np.testing.assert_array_equal(res.final_mm, ref.final_mm)


@pytest.mark.parametrize(
    ("gain", "rule"),
    [
        (0.5, StopRule()),  # slower, power() on every correction
        (1.3, StopRule(max_iterations=7)),  # overshoot, and the cap
        (1.0, StopRule(tol_mm=1e-3, tol_deg=1e-4, max_iterations=40)),  # tight thresholds
        (1.9, StopRule(divergence_factor=1.05)),  # overshoot past the divergence bound
        (1.0, StopRule(max_iterations=0)),  # decided on the first measurement
    ],
)
def test_gain_and_stop_rules_equal_the_numpy_engine(grid, gain, rule):
    sub = grid.take(np.arange(0, grid.n, 4))
    args = (sub.T_base_tcp0, sub.T_tracker_target, sub.T_tcp_tool_est, rule, gain)
    assert_same(run_batch(*args), run_batch_compiled(*args))


def test_true_x_different_from_identity(grid):
    """Eq. 8 with a true ``X``: the model ``M = B X``."""
    sub = grid.take(np.arange(0, grid.n, 5))
    rng = np.random.default_rng(3)
    X = tf.pose_from_rotvec(rng.normal(0, 0.05, (sub.n, 3)), rng.normal(0, 20, (sub.n, 3)))
    args = (sub.T_base_tcp0, sub.T_tracker_target, sub.T_tcp_tool_est, StopRule(), 1.0, X)
    ref, res = run_batch(*args), run_batch_compiled(*args)
    assert_same(ref, res)
    assert np.count_nonzero(ref.stop == Decision.CONVERGED) > 0


def test_diverging_trials_stop_as_diverged_in_both():
    """A calibration error past 60 deg (|2 sin(N/2)| > 1): the residual grows, both engines
    stop each trial at the same move, most as diverged (a few reach the cap)."""
    n = 40
    rng = np.random.default_rng(4)
    axes = tf.unit_vector(rng.normal(size=(n, 3)))
    N = tf.make_pose(tf.rotation_about_axis(axes, np.radians(rng.uniform(70, 170, n))), np.zeros(3))
    B0 = tf.pose_from_rotvec(rng.normal(0, 0.1, (n, 3)), rng.normal(0, 50, (n, 3)))
    T = tf.identity((n,))
    ref = run_batch(B0, T, tf.inverse(N), StopRule())
    res = run_batch_compiled(B0, T, tf.inverse(N), StopRule())
    assert_same(ref, res)
    assert np.count_nonzero(ref.stop == Decision.DIVERGED) > 0.8 * n


def test_empty_batch_and_single_trial(grid):
    rule = StopRule()
    e = np.zeros((0, 4, 4))
    res = run_batch_compiled(e, e, e, rule)
    assert res.stop.shape == res.iterations.shape == res.final_mm.shape == (0,)
    for i in (0, grid.n - 1):
        one = slice(i, i + 1)
        args = (grid.T_base_tcp0[one], grid.T_tracker_target[one], grid.T_tcp_tool_est[one])
        assert_same(run_batch(*args, rule), run_batch_compiled(*args, rule))


def test_read_only_and_strided_input_give_the_same_trials(grid):
    sub = grid.take(np.arange(0, grid.n, 9))
    B0 = np.broadcast_to(sub.T_base_tcp0[:1], (sub.n, 4, 4))  # read-only view
    Tg = sub.T_tracker_target[::-1][::-1]  # a view
    a = run_batch_compiled(B0, Tg, sub.T_tcp_tool_est)
    b = run_batch_compiled(np.array(B0), np.array(Tg), sub.T_tcp_tool_est.copy())
    np.testing.assert_array_equal(a.iterations, b.iterations)
    np.testing.assert_array_equal(a.final_mm, b.final_mm)


def test_progress_is_reported_once_at_the_end(grid):
    sub = grid.take(np.arange(10))
    calls = []
    run_batch_compiled(
        sub.T_base_tcp0,
        sub.T_tracker_target,
        sub.T_tcp_tool_est,
        progress=lambda d, n: calls.append((d, n)),
    )
    assert calls == [(10, 10)]


def test_bad_input_is_refused():
    T = np.broadcast_to(np.eye(4), (3, 4, 4))
    with pytest.raises(InputError, match="arithmetic: the compiled kernel runs 'rigid' only"):
        run_batch_compiled(T, T, T, arithmetic="naive-inverse")
    with pytest.raises(InputError, match=r"T_tracker_target: expected poses of shape \(3, 4, 4\)"):
        run_batch_compiled(T, T[:2], T)
    with pytest.raises(InputError, match=r"T_base_tcp0: expected poses of shape \(n, 4, 4\)"):
        run_batch_compiled(np.eye(4), T, T)


@pytest.mark.parametrize("rel", [-1e-6, -1e-10, -1e-13, 0.0, 1e-13, 1e-10, 1e-6])
def test_angle_free_rotation_test_decides_as_the_angle(rel):
    """The kernel compares ``|q_v|`` with ``tan(tol / 2) |q_w|`` instead of computing the angle:
    on both sides of the threshold, down to rounding, it decides as ``StopRule.decide``."""
    rule = StopRule()
    axis = tf.unit_vector([1.0, 2.0, -0.5])
    half = 0.5 * rule.tol_rad * (1.0 + rel)
    w, (x, y, z) = math.cos(half), math.sin(half) * axis
    rad = 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), abs(w))
    for mm, moves in ((0.1, 3), (0.1, 100), (5.0, 2), (50.0, 1), (float("nan"), 0)):
        want = int(rule.decide(mm, rad, 1.0, moves, 0.0))
        got = _decide_quat(rule, mm, (float(w), float(x), float(y), float(z)), 1.0, 0.0, moves)
        assert got == want, (rel, mm, moves)


def _decide_quat(
    rule: StopRule,
    mm: float,
    q: tuple[float, float, float, float],
    initial_mm: float,
    initial_rad: float,
    moves: int,
) -> int:
    w, x, y, z = q
    return int(
        paper._decide_quat(
            mm,
            w,
            x,
            y,
            z,
            initial_mm,
            initial_rad,
            moves,
            rule.tol_mm,
            rule.tol_rad,
            math.tan(0.5 * rule.tol_rad),
            rule.max_iterations,
            rule.divergence_factor,
            rule.divergence_lever_mm,
        )
    )


@pytest.mark.parametrize("lever", [0.0, 100.0, 1000.0])
def test_divergence_with_the_rotation_decides_as_the_stop_rule(lever):
    """The size ``mm + lever · rad`` against ``factor · max(initial size, tol size)``: the
    kernel's shortcuts (``mm`` alone decides where it can) give ``StopRule.decide``'s codes on
    both sides of the bound, for residuals up to a half turn."""
    rule = StopRule(divergence_lever_mm=lever)
    rng = np.random.default_rng(12)
    for _ in range(400):
        angle = float(rng.uniform(0.0, math.pi))
        axis = tf.unit_vector(rng.normal(size=3))
        q = (math.cos(angle / 2), *(math.sin(angle / 2) * axis))
        rad = 2.0 * math.atan2(math.sqrt(sum(v * v for v in q[1:])), abs(q[0]))
        i_mm, i_rad = float(rng.uniform(0, 20)), float(rng.uniform(0, 1.0))
        bound = rule.divergence_factor * max(i_mm + lever * i_rad, rule.tol_size)
        for mm in (0.0, 0.5, bound - lever * rad - 1e-9, bound - lever * rad + 1e-9, bound + 1):
            if mm < 0:
                continue
            want = int(rule.decide(mm, rad, i_mm, 3, i_rad))
            assert _decide_quat(rule, mm, q, i_mm, i_rad, 3) == want, (mm, rad, i_mm, i_rad)
            assert (
                paper.decide(
                    mm,
                    rad,
                    i_mm,
                    i_rad,
                    3,
                    rule.tol_mm,
                    rule.tol_rad,
                    rule.max_iterations,
                    rule.divergence_factor,
                    lever,
                )
                == want
            )
