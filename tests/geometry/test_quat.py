"""The fast quaternion kernels, value by value against the matrix core and scipy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trackloop.geometry import quat
from trackloop.geometry import transforms as tf

from conftest import assert_pose_close


@pytest.fixture
def batch(rng):
    n = 200
    A = tf.pose_from_rotvec(
        Rotation.random(n, random_state=1).as_rotvec(), rng.normal(size=(n, 3)) * 200
    )
    B = tf.pose_from_rotvec(
        Rotation.random(n, random_state=2).as_rotvec(), rng.normal(size=(n, 3)) * 200
    )
    return A, B


def test_round_trip_through_quaternions(batch):
    A, _ = batch
    assert_pose_close(quat.QuatPoses.from_matrix(A).to_matrix(), A, 1e-12, 1e-10)
    assert_pose_close(quat.QuatPoses.from_matrix(A, assume_rigid=True).to_matrix(), A, 1e-12, 1e-10)


def test_kernels_match_matrices(batch):
    A, B = batch
    Pa, Pb = quat.QuatPoses.from_matrix(A), quat.QuatPoses.from_matrix(B)
    assert_pose_close(quat.compose(Pa, Pb).to_matrix(), A @ B, 1e-10, 1e-10)
    assert_pose_close(quat.inverse(Pa).to_matrix(), np.linalg.inv(A), 1e-10, 1e-10)
    assert_pose_close(quat.relative(Pa, Pb).to_matrix(), np.linalg.inv(A) @ B, 1e-10, 1e-10)
    assert_pose_close(quat.conjugate(Pa, Pb).to_matrix(), A @ B @ np.linalg.inv(A), 1e-9, 1e-10)
    for g in (0.3, 1.0, 1.7):
        assert_pose_close(quat.power(Pa, g).to_matrix(), tf.power(A, g), 1e-10, 1e-9)
    np.testing.assert_allclose(quat.rotation_angle(Pa), tf.rotation_angle(A), atol=1e-12)
    np.testing.assert_allclose(quat.translation_norm(Pa), tf.translation_norm(A), rtol=1e-14)
    v = np.random.default_rng(3).normal(size=(3, A.shape[0]))
    np.testing.assert_allclose(
        quat.rotate(Pa.q, v), np.einsum("nij,jn->in", A[:, :3, :3], v), atol=1e-12
    )


def test_normalized_keeps_unit_quaternions(batch):
    A, _ = batch
    P = quat.QuatPoses.from_matrix(A)
    scaled = quat.QuatPoses(P.q * 1.001, P.t)
    np.testing.assert_allclose(np.linalg.norm(quat.normalized(scaled).q, axis=0), 1.0, atol=1e-15)


def test_take_selects_columns(batch):
    A, _ = batch
    P = quat.QuatPoses.from_matrix(A)
    idx = np.array([5, 0, 17])
    assert_pose_close(P.take(idx).to_matrix(), A[idx], 1e-12, 1e-10)
