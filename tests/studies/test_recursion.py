"""Properties of the recursion of eq. 8 that we derive, each checked on the engine or loop.

With ``X = I``: ``R_{j+1} = B_{j+1}^-1 T = N^-1 R_j^-1 N B_j^-1 T = N^-1 R_j^-1 N R_j``.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackloop.geometry import algebra
from trackloop.geometry import transforms as tf
from trackloop.models.paper import IdealRobot, RigidTracker
from trackloop.studies.engine import run_batch
from trackloop.targeting import law
from trackloop.targeting.loop import TargetingLoop
from trackloop.targeting.stopping import Decision, StopRule

from conftest import assert_pose_close, rigid_poses
from oracle import eq8_trial

U = tf.TRISECTRIX


def rot(axis, deg, t=(0.0, 0.0, 0.0)):
    return tf.make_pose(tf.rotation_about_axis(axis, np.radians(deg)), t)


def run_loop(B0, T, N, rule=None):
    robot = IdealRobot(B0)
    return TargetingLoop(tf.inverse(N), rule).run(robot, RigidTracker(robot), T)


@given(rigid_poses(), rigid_poses(), st.floats(1.0, 59.0))
def test_residual_follows_the_commutator(B0, T, n_deg):
    N = rot(U, n_deg)
    res = run_loop(B0, T, N, StopRule(max_iterations=5))
    for a, b in zip(res.records[:-1], res.records[1:], strict=True):
        expected = tf.compose(tf.inverse(N), tf.inverse(a.residual), N, a.residual)
        assert_pose_close(b.residual, expected, atol_mm=1e-7, atol_deg=1e-7)


@given(rigid_poses(), rigid_poses(), rigid_poses(), st.floats(1.0, 59.0))
def test_only_b0_inverse_t_matters(B0, T, W, n_deg):
    """Left-multiplying start and target by the same W changes nothing."""
    N = rot(U, n_deg)
    a = run_loop(B0, T, N)
    b = run_loop(tf.compose(W, B0), tf.compose(W, T), N)
    assert (a.stop_reason, a.iterations) == (b.stop_reason, b.iterations)


@given(st.floats(0.0, 60.0), st.floats(-180, 180), st.floats(-150, 150), st.floats(1, 59))
def test_what_commutes_with_n_is_corrected_in_one_move(theta, phi, d, n_deg):
    """A screw about N's own axis through the tool origin commutes with N: R_1 = I."""
    R0 = rot(U, phi, d * U)
    res = run_loop(np.eye(4), R0, rot(U, n_deg))
    assert res.converged and res.iterations <= 1
    if res.iterations == 1:  # (0 when R_0 already meets both thresholds)
        assert res.final_mm < 1e-8 and res.final_deg < 1e-6


@given(st.floats(1.0, 59.0), st.lists(st.floats(-150, 150), min_size=3, max_size=3))
def test_pure_translation_residual_shrinks_by_two_sin_half_n(n_deg, t):
    """|t_{j+1}| = 2 sin(N/2) |t_j, perp| for a pure-translation residual, and its iteration count
    is the closed form: the least k >= 1 with (2 sin(N/2))^k |t_perp| < 0.8 mm (or <= 1)."""
    t = np.asarray(t)
    t_perp = float(np.linalg.norm(t - U * (t @ U)))
    f = 2 * np.sin(np.radians(n_deg) / 2)
    res = run_loop(np.eye(4), tf.make_pose(np.eye(3), t), rot(U, n_deg))
    if np.linalg.norm(t) < 0.8:
        assert res.iterations == 0
        return
    ks = [k for k in range(1, 101) if f**k * t_perp < 0.8]
    # skip draws whose decision sits within round-off of the threshold
    margins = [abs(f**k * t_perp - 0.8) for k in range(1, 101)]
    if min(margins) < 1e-9:
        return
    expected = ks[0] if ks else 100
    assert res.iterations == expected
    for a, b in zip(res.records[1:-1], res.records[2:], strict=True):
        assert b.residual_mm == pytest.approx(f * a.residual_mm, rel=1e-7)


@given(rigid_poses(max_mm=150), st.floats(1.0, 59.0), st.floats(0, 2 * np.pi))
def test_n_and_its_inverse_are_symmetric(R0, n_deg, psi):
    """With S a half turn about an axis w perpendicular to N's axis, S N S^-1 = N^-1; so running
    N^-1 from S R_0 S^-1 gives the same iterations and residual sizes as N from R_0."""
    w = np.cross(U, [1.0, 0.0, 0.0])
    w = tf.rotation_about_axis(U, psi) @ (w / np.linalg.norm(w))
    S = rot(w, 180.0)
    N = rot(U, n_deg)
    assert_pose_close(tf.compose(S, N, tf.inverse(S)), tf.inverse(N), 1e-12, 1e-9)
    a = run_loop(np.eye(4), R0, N)
    b = run_loop(np.eye(4), tf.compose(S, R0, tf.inverse(S)), tf.inverse(N))
    assert (a.stop_reason, a.iterations) == (b.stop_reason, b.iterations)
    np.testing.assert_allclose(
        [r.residual_mm for r in a.records], [r.residual_mm for r in b.records], atol=1e-6
    )


@given(rigid_poses(max_mm=150), st.floats(1.0, 60.0))
def test_translation_residual_never_grows_up_to_60_degrees(R0, n_deg):
    res = run_loop(np.eye(4), R0, rot(U, n_deg), StopRule(max_iterations=20))
    mm = [r.residual_mm for r in res.records]
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(mm))


def test_rotation_residual_evolves_independently_of_translation():
    N = rot(U, 40.0)
    R0 = rot([1.0, 0.0, 0.0], 25.0)
    a = run_loop(np.eye(4), R0, N, StopRule(max_iterations=8, tol_mm=1e-12, tol_deg=1e-12))
    R0t = rot([1.0, 0.0, 0.0], 25.0, (80.0, -30.0, 5.0))
    b = run_loop(np.eye(4), R0t, N, StopRule(max_iterations=8, tol_mm=1e-12, tol_deg=1e-12))
    np.testing.assert_allclose(
        [r.residual_deg for r in a.records], [r.residual_deg for r in b.records], atol=1e-9
    )


def test_poses_stay_rigid_for_100_iterations_near_the_limit():
    """model.md's trap: at N = 59.75 deg (just below the 60 deg limit), 100 moves keep every
    commanded pose rigid to round-off in the loop and in the engine, while the same recursion in
    naive float arithmetic (general inverse, no projection) loses rigidity by orders of magnitude.
    """
    N = rot(U, 59.75)
    B0 = rot([1.0, 0.0, 0.0], 10.0, (0.0, 0.0, 0.0))
    T = rot([0.0, 1.0, 0.0], 30.0, (40.0, 70.0, 100.0))
    res = run_loop(B0, T, N)
    assert res.stop_reason is Decision.MAX_ITERATIONS and res.iterations == 100
    errs = [float(tf.rigidity_error(r.T_base_tcp)) for r in res.records]
    assert max(errs) < 1e-13

    eng = run_batch(B0[None], T[None], tf.inverse(N)[None], keep_final_pose=True)
    assert eng.iterations[0] == 100 and eng.final_T_base_tcp is not None
    assert float(tf.rigidity_error(eng.final_T_base_tcp[0])) < 1e-13

    B = B0.copy()
    naive_err = []
    with np.errstate(all="ignore"):
        for _ in range(100):
            R = law.residual(B, T, algebra.NAIVE_INVERSE)
            C = law.correction(np.linalg.inv(N), R, 1.0, algebra.NAIVE_INVERSE)
            B = law.next_command(B, C, algebra.NAIVE_INVERSE)
            err = float(np.abs(B[:3, :3].T @ B[:3, :3] - np.eye(3)).max())
            if not np.isfinite(err):
                break
            naive_err.append(err)
    # grows by a constant factor per move: from round-off to well above any threshold scale
    assert max(naive_err) > 1e-4
    assert naive_err[40] > 1e3 * max(naive_err[:5])


def test_oracle_agrees_with_loop_at_the_limit():
    N = rot(U, 57.0)
    T = tf.make_pose(np.eye(3), [0.0, 0.0, 100.0])
    conv, moves, *_ = eq8_trial(np.eye(4), T, N)
    res = run_loop(np.eye(4), T, N)
    assert (conv, moves) == (res.converged, res.iterations) == (True, 99)
