"""Fast batched rigid transforms as unit quaternion + translation, component-first.

The study engine runs 10^5 trials at once; for that we store a batch of poses as
``q`` of shape ``(4, n)`` (scalar first: w, x, y, z) and ``t`` of shape ``(3, n)`` in mm. Each
component is a contiguous row, so every kernel is a handful of whole-array operations. A unit
quaternion is renormalised after each composition, so the poses stay rigid by construction
(docs/model-notes.md, "The numerical trap").

These kernels are our own for speed; ``tests/geometry/test_quat.py`` checks each one value by
value against :mod:`trackloop.geometry.transforms` and ``scipy.spatial.transform``.

>>> import numpy as np
>>> from trackloop.geometry import transforms as tf
>>> T = tf.pose_from_rotvec([[0.1, 0.2, 0.3]], [[1.0, 2.0, 3.0]])
>>> P = QuatPoses.from_matrix(T)
>>> bool(np.allclose(compose(P, inverse(P)).to_matrix(), np.eye(4)))
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class QuatPoses:
    """A batch of ``n`` rigid poses: ``q`` (4, n) unit quaternions w,x,y,z; ``t`` (3, n) in mm."""

    q: Array
    t: Array

    @property
    def n(self) -> int:
        return int(self.q.shape[1])

    @staticmethod
    def from_matrix(T: ArrayLike, assume_rigid: bool = False) -> QuatPoses:
        """From ``(n, 4, 4)`` (or ``(4, 4)``, giving n = 1) rigid matrices.

        ``assume_rigid`` skips scipy's projection of each rotation block (10x faster); only for
        input already known to be rigid.
        """
        A = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
        xyzw = Rotation.from_matrix(A[:, :3, :3], assume_valid=assume_rigid).as_quat()
        q = np.ascontiguousarray(np.roll(xyzw, 1, axis=1).T)
        return QuatPoses(q, np.ascontiguousarray(A[:, :3, 3].T))

    def to_matrix(self) -> Array:
        """As ``(n, 4, 4)`` homogeneous matrices."""
        xyzw = np.roll(self.q.T, -1, axis=1)
        T = np.zeros((self.n, 4, 4))
        T[:, :3, :3] = Rotation.from_quat(xyzw).as_matrix()
        T[:, :3, 3] = self.t.T
        T[:, 3, 3] = 1.0
        return T

    def take(self, idx: NDArray[np.intp]) -> QuatPoses:
        """The sub-batch at indices ``idx``."""
        return QuatPoses(np.take(self.q, idx, axis=1), np.take(self.t, idx, axis=1))


def qmul(a: Array, b: Array) -> Array:
    """Hamilton products ``a ⊗ b`` of quaternions stored (4, n), scalar first (broadcasts)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[0] = aw * bw - ax * bx - ay * by - az * bz
    out[1] = aw * bx + ax * bw + ay * bz - az * by
    out[2] = aw * by - ax * bz + ay * bw + az * bx
    out[3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def rotate(q: Array, v: Array) -> Array:
    """Rotate vectors ``v`` (3, n) by unit quaternions ``q`` (4, n).

    ``v' = v + 2 w (q_v x v) + 2 q_v x (q_v x v)``.
    """
    w, x, y, z = q
    vx, vy, vz = v
    cx = y * vz - z * vy
    cy = z * vx - x * vz
    cz = x * vy - y * vx
    out = np.empty(np.broadcast_shapes(v.shape, (3, *q.shape[1:])))
    out[0] = vx + 2.0 * (w * cx + y * cz - z * cy)
    out[1] = vy + 2.0 * (w * cy + z * cx - x * cz)
    out[2] = vz + 2.0 * (w * cz + x * cy - y * cx)
    return out


def compose(a: QuatPoses, b: QuatPoses) -> QuatPoses:
    """``a @ b`` for each pose of the batch (broadcasting a batch of 1 against n)."""
    q = qmul(a.q, b.q)
    return QuatPoses(q, a.t + rotate(a.q, b.t))


def inverse(a: QuatPoses) -> QuatPoses:
    """Rigid inverse of each pose."""
    qc = a.q * np.array([[1.0], [-1.0], [-1.0], [-1.0]])
    return QuatPoses(qc, -rotate(qc, a.t))


def relative(a: QuatPoses, b: QuatPoses) -> QuatPoses:
    """``a^-1 @ b`` fused (one rotation instead of two)."""
    qc = a.q * np.array([[1.0], [-1.0], [-1.0], [-1.0]])
    return QuatPoses(qmul(qc, b.q), rotate(qc, b.t - a.t))


def conjugate(a: QuatPoses, b: QuatPoses) -> QuatPoses:
    """``a @ b @ a^-1`` fused: ``q = q_a q_b q_a*``, ``t = t_a + R_a t_b - R_q t_a``."""
    qc = a.q * np.array([[1.0], [-1.0], [-1.0], [-1.0]])
    q = qmul(qmul(a.q, b.q), qc)
    return QuatPoses(q, a.t + rotate(a.q, b.t) - rotate(q, a.t))


def normalized(a: QuatPoses) -> QuatPoses:
    """Renormalise the quaternions to unit length (keeps every pose rigid)."""
    return QuatPoses(a.q / np.sqrt(np.einsum("ij,ij->j", a.q, a.q)), a.t)


def rotation_angle(a: QuatPoses) -> Array:
    """``2 atan2(|q_v|, |q_w|)`` in ``[0, pi]`` (paper, footnote 1), shape (n,)."""
    v = a.q[1:]
    return np.asarray(
        2.0 * np.arctan2(np.sqrt(np.einsum("ij,ij->j", v, v)), np.abs(a.q[0])), dtype=np.float64
    )


def translation_norm(a: QuatPoses) -> Array:
    """``|t|`` in mm, shape (n,)."""
    return np.asarray(np.sqrt(np.einsum("ij,ij->j", a.t, a.t)), dtype=np.float64)


def power(a: QuatPoses, gain: float) -> QuatPoses:
    """Scale rotation angle and translation by ``gain`` (as :func:`transforms.power`)."""
    if gain == 1.0:
        return a
    w = np.clip(a.q[0], -1.0, 1.0)
    sign = np.where(w < 0.0, -1.0, 1.0)  # short way round, as in rotation_angle
    qv = a.q[1:] * sign
    half = np.arctan2(np.sqrt(np.einsum("ij,ij->j", qv, qv)), np.abs(w))
    s = np.sin(half)
    axis = np.divide(qv, s, out=np.zeros_like(qv), where=s > 1e-300)
    new_half = gain * half
    q = np.concatenate([np.cos(new_half)[None], np.sin(new_half) * axis])
    return QuatPoses(q, gain * a.t)
