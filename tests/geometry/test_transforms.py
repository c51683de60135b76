"""Group identities and the paper's error measures of the (..., 4, 4) transform core."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from trackloop.errors import InputError, NotRigidError
from trackloop.geometry import transforms as tf

from conftest import assert_pose_close, rigid_poses


@given(rigid_poses(), rigid_poses(), rigid_poses())
def test_compose_is_associative(A, B, C):
    assert_pose_close(
        tf.compose(tf.compose(A, B), C),
        tf.compose(A, tf.compose(B, C)),
        atol_mm=1e-9,
        atol_deg=1e-9,
    )


@given(rigid_poses())
def test_inverse_cancels_on_both_sides(A):
    assert_pose_close(tf.compose(A, tf.inverse(A)), np.eye(4), atol_mm=1e-10, atol_deg=1e-9)
    assert_pose_close(tf.compose(tf.inverse(A), A), np.eye(4), atol_mm=1e-10, atol_deg=1e-9)
    np.testing.assert_allclose(tf.inverse(A), np.linalg.inv(A), atol=1e-10)


@given(rigid_poses(), rigid_poses())
def test_inverse_of_product_reverses_order(A, B):
    assert_pose_close(
        tf.inverse(tf.compose(A, B)),
        tf.compose(tf.inverse(B), tf.inverse(A)),
        atol_mm=1e-9,
        atol_deg=1e-9,
    )


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_batched_ops_equal_loop_over_single_cases(batch, rng):
    n = int(np.prod(batch)) if batch else 1
    rv = rng.normal(size=(n, 3))
    t = rng.normal(size=(n, 3)) * 100
    A = tf.pose_from_rotvec(rv, t).reshape(*batch, 4, 4)
    B = tf.pose_from_rotvec(rv[::-1], t[::-1]).reshape(*batch, 4, 4)
    C = tf.compose(A, B).reshape(-1, 4, 4)
    ang = tf.rotation_angle(A).reshape(-1)
    for i, (a, b) in enumerate(zip(A.reshape(-1, 4, 4), B.reshape(-1, 4, 4), strict=True)):
        np.testing.assert_array_equal(C[i], a @ b)
        assert ang[i] == pytest.approx(float(tf.rotation_angle(a)), abs=1e-15)


@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3), st.floats(-2 * np.pi, 2 * np.pi))
def test_rotation_about_axis_matches_scipy(axis, angle):
    a = np.array(axis)
    if np.linalg.norm(a) < 1e-3:
        a = np.array([0.0, 0.0, 1.0])
    expected = Rotation.from_rotvec(angle * a / np.linalg.norm(a)).as_matrix()
    np.testing.assert_allclose(tf.rotation_about_axis(a, angle), expected, atol=1e-12)


@given(rigid_poses())
def test_rotation_angle_is_paper_formula_and_scipy_magnitude(A):
    q = Rotation.from_matrix(A[:3, :3]).as_quat()  # x, y, z, w
    paper = 2 * np.arctan2(np.linalg.norm(q[:3]), abs(q[3]))  # footnote 1, short way round
    assert float(tf.rotation_angle(A)) == pytest.approx(paper, abs=1e-12)
    assert float(tf.rotation_angle(A)) == pytest.approx(
        Rotation.from_matrix(A[:3, :3]).magnitude(), abs=1e-9
    )
    # the angle of a pose equals that of its inverse; the displacement of the inverse is the same
    assert float(tf.rotation_angle(tf.inverse(A))) == pytest.approx(
        float(tf.rotation_angle(A)), abs=1e-9
    )
    assert float(tf.translation_norm(tf.inverse(A))) == pytest.approx(
        float(tf.translation_norm(A)), rel=1e-12, abs=1e-12
    )


@given(rigid_poses(), rigid_poses())
def test_rotation_angle_is_conjugation_invariant(A, S):
    conj = tf.compose(S, A, tf.inverse(S))
    assert float(tf.rotation_angle(conj)) == pytest.approx(float(tf.rotation_angle(A)), abs=1e-8)


def test_named_special_cases():
    assert float(tf.rotation_angle(np.eye(4))) == 0.0
    pure_t = tf.make_pose(np.eye(3), [3.0, 4.0, 0.0])
    assert float(tf.translation_norm(pure_t)) == 5.0
    assert float(tf.rotation_angle(pure_t)) == 0.0
    half_turn = tf.make_pose(tf.rotation_about_axis([1, 0, 0], np.pi), [0, 0, 0])
    assert float(tf.rotation_angle(half_turn)) == pytest.approx(np.pi)


def test_paper_direction_v():
    # model.md: v = R_x(30) R_y(30) x_hat ~ (0.866, 0.250, -0.433)
    np.testing.assert_allclose(
        tf.PAPER_DIRECTION_V, [np.sqrt(3) / 2, 0.25, -np.sqrt(3) / 4], atol=1e-12
    )
    np.testing.assert_allclose(tf.TRISECTRIX, np.ones(3) / np.sqrt(3))


@given(rigid_poses(), st.floats(1e-6, 1e-2))
def test_project_to_so3_restores_rigidity(A, eps):
    noisy = A.copy()
    noisy[:3, :3] += eps * np.arange(9).reshape(3, 3) / 9.0
    fixed = tf.orthonormalize(noisy)
    assert float(tf.rigidity_error(fixed)) < 1e-12
    assert float(tf.rigidity_error(noisy)) > 1e-7
    # projection of a rotation is itself
    np.testing.assert_allclose(tf.project_to_so3(A[:3, :3]), A[:3, :3], atol=1e-12)


def test_project_to_so3_never_returns_a_reflection():
    R = np.diag([1.0, 1.0, -1.0])
    P = tf.project_to_so3(R)
    assert np.linalg.det(P) == pytest.approx(1.0)


@given(rigid_poses(), st.floats(0.01, 1.99))
def test_power_scales_angle_and_translation(A, g):
    P = tf.power(A, g)
    ang = float(tf.rotation_angle(A))
    assert float(tf.rotation_angle(P)) == pytest.approx(min(g * ang, 2 * np.pi - g * ang), abs=1e-8)
    np.testing.assert_allclose(P[:3, 3], g * A[:3, 3], atol=1e-9)
    np.testing.assert_array_equal(tf.power(A, 1.0), A)


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.eye(3), "expected a 4x4"),
        (np.full((4, 4), np.nan), "finite"),
        (np.diag([1.0, 1.0, 1.1, 1.0]), "rigid"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "rigid"),
        (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1.0]]), "rigid"),
    ],
)
def test_check_rigid_refuses_with_reason(bad, match):
    with pytest.raises(NotRigidError, match=match):
        tf.check_rigid(bad, "pose B0")


def test_unit_vector_refuses_zero_and_nan():
    with pytest.raises(InputError, match="non-zero"):
        tf.unit_vector([0, 0, 0], "--b0-rot-axis")
    with pytest.raises(InputError, match="finite"):
        tf.unit_vector([np.nan, 0, 1], "axis")
    with pytest.raises(InputError, match="3 components"):
        tf.unit_vector([1, 0], "axis")
