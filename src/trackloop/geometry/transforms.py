"""Batched rigid transforms as homogeneous matrices of shape ``(..., 4, 4)``.

Convention (written once, used everywhere): ``T_a_b`` is the pose of frame ``b`` in frame ``a``;
it maps ``b``-coordinates to ``a``-coordinates, so inner frames cancel::

    T_a_c = compose(T_a_b, T_b_c)        # == T_a_b @ T_b_c
    p_a = T_a_b[:3, :3] @ p_b + T_a_b[:3, 3]

Lengths are millimetres, angles radians. Every function broadcasts over leading batch axes.

>>> import numpy as np
>>> T_a_b = pose_from_rotvec([0.0, 0.0, np.pi / 2], [10.0, 0.0, 0.0])
>>> T_b_c = pose_from_rotvec([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
>>> np.round(compose(T_a_b, T_b_c)[:3, 3], 12).tolist()
[10.0, 1.0, 0.0]
>>> bool(np.allclose(compose(T_a_b, inverse(T_a_b)), np.eye(4)))
True
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from trackloop.errors import InputError, NotRigidError

Array: TypeAlias = NDArray[np.float64]

#: Trisectrix of the first octant, the rotation axis of every perturbation in the paper
#: (Comparetti et al. 2014, Methods).
TRISECTRIX: Array = np.full(3, 1.0 / np.sqrt(3.0))


def _paper_direction_v() -> Array:
    # Methods: "a vector obtained by rotating the x axis by 30 deg around the y axis and rotating
    # the resulting vector by 30 deg around the x axis", i.e. v = R_x(30) R_y(30) x_hat.
    r = Rotation.from_euler("x", 30.0, degrees=True) * Rotation.from_euler("y", 30.0, degrees=True)
    return np.asarray(r.apply([1.0, 0.0, 0.0]), dtype=np.float64)


#: Direction of every translation perturbation in the paper, about (0.866, 0.250, -0.433).
PAPER_DIRECTION_V: Array = _paper_direction_v()


def unit_vector(v: ArrayLike, name: str = "axis") -> Array:
    """Return ``v / |v|``; refuse a zero, non-finite or wrongly shaped vector.

    Parameters
    ----------
    v : array_like, shape (..., 3)
    name : str
        Name used in the error message (an option or field name).

    Raises
    ------
    InputError
        If ``v`` is not a finite 3-vector of non-zero length.

    A vector whose length overflows a float (``[1e308, 1e308, 0]``) is divided by its largest
    magnitude first: the same direction, no overflow.

    >>> unit_vector([0.0, 0.0, 2.0]).tolist()
    [0.0, 0.0, 1.0]
    >>> unit_vector([1e308, 1e308, 0.0]).round(12).tolist()
    [0.707106781187, 0.707106781187, 0.0]
    """
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise InputError(f"{name}: expected 3 components x,y,z, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name}: expected finite numbers, got {a.tolist()}")
    with np.errstate(over="ignore"):
        n = np.linalg.norm(a, axis=-1, keepdims=True)
    if not np.all(np.isfinite(n)):  # a length beyond a float: scale by the largest magnitude
        a = a / np.max(np.abs(a), axis=-1, keepdims=True)
        n = np.linalg.norm(a, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise InputError(f"{name}: expected a non-zero vector, got {np.asarray(v).tolist()}")
    return np.asarray(a / n, dtype=np.float64)


def identity(batch_shape: Sequence[int] = ()) -> Array:
    """Identity poses of shape ``(*batch_shape, 4, 4)``."""
    return np.broadcast_to(np.eye(4), (*tuple(batch_shape), 4, 4)).copy()


def make_pose(R: ArrayLike, t: ArrayLike) -> Array:
    """Assemble poses ``(..., 4, 4)`` from rotations ``(..., 3, 3)``, translations ``(..., 3)``."""
    R_ = np.asarray(R, dtype=np.float64)
    t_ = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(R_.shape[:-2], t_.shape[:-1])
    T = np.zeros((*batch, 4, 4))
    T[..., :3, :3] = R_
    T[..., :3, 3] = t_
    T[..., 3, 3] = 1.0
    return T


def compose(*poses: ArrayLike) -> Array:
    """Compose poses left to right: ``compose(T_a_b, T_b_c) == T_a_c``."""
    if not poses:
        return identity()
    out = np.asarray(poses[0], dtype=np.float64)
    for p in poses[1:]:
        out = np.matmul(out, np.asarray(p, dtype=np.float64))
    return out


def inverse(T: ArrayLike) -> Array:
    """Rigid inverse ``[R^T, -R^T t]`` of ``(..., 4, 4)`` poses (``T_b_a`` from ``T_a_b``).

    Exact only for rigid input; :func:`check_rigid` guards inputs at the edges.
    """
    T_ = np.asarray(T, dtype=np.float64)
    Rt = np.swapaxes(T_[..., :3, :3], -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, T_[..., :3, 3]))


def rotation_about_axis(axis: ArrayLike, angle: ArrayLike) -> Array:
    """Rotation matrices ``(..., 3, 3)`` of ``angle`` radians about ``axis`` (Rodrigues).

    ``axis`` (..., 3) need not be unit length but must be non-zero; ``angle`` broadcasts.

    >>> R = rotation_about_axis([0, 0, 1], np.pi / 2)
    >>> np.round(R @ [1.0, 0.0, 0.0], 12).tolist()
    [0.0, 1.0, 0.0]
    """
    k = unit_vector(axis)
    th = np.asarray(angle, dtype=np.float64)[..., None, None]
    K = np.zeros((*k.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    return np.asarray(np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K), dtype=np.float64)


def pose_from_rotvec(rotvec: ArrayLike, t: ArrayLike) -> Array:
    """Poses from rotation vectors ``(..., 3)`` (radians) and translations ``(..., 3)`` (mm)."""
    rv = np.asarray(rotvec, dtype=np.float64)
    t_ = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(rv.shape[:-1], t_.shape[:-1])
    rv = np.array(np.broadcast_to(rv, (*batch, 3)).reshape(-1, 3))
    R = Rotation.from_rotvec(rv).as_matrix().reshape(*batch, 3, 3)
    return make_pose(R, t_)


def translation_norm(T: ArrayLike) -> Array:
    """Displacement ``|(x, y, z)|`` of poses ``(..., 4, 4)`` in mm (the paper's ``d``)."""
    return np.asarray(np.linalg.norm(np.asarray(T)[..., :3, 3], axis=-1), dtype=np.float64)


def rotation_angle(T: ArrayLike) -> Array:
    """Rotation angle of poses ``(..., 4, 4)`` (or rotations ``(..., 3, 3)``), in ``[0, pi]``.

    The paper's footnote 1: ``theta = 2 atan2(|q_v|, q_w)`` of the rotation's unit quaternion.
    ``q`` and ``-q`` are the same rotation; we take ``|q_w|``, so the angle is the short one.
    """
    A = np.asarray(T, dtype=np.float64)
    R = A[..., :3, :3]
    batch = R.shape[:-2]
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # scalar last (x, y, z, w)
    ang = 2.0 * np.arctan2(np.linalg.norm(q[:, :3], axis=-1), np.abs(q[:, 3]))
    return np.asarray(ang.reshape(batch), dtype=np.float64)


def rotation_angle_deg(T: ArrayLike) -> Array:
    """:func:`rotation_angle` in degrees (for reports and the CLI)."""
    return np.asarray(np.degrees(rotation_angle(T)), dtype=np.float64)


def project_to_so3(R: ArrayLike) -> Array:
    """Nearest rotation (Frobenius norm) to each ``(..., 3, 3)`` matrix, by SVD.

    ``U diag(1, 1, det(U V^T)) V^T`` from ``R = U S V^T``; the sign fix keeps ``det = +1``.
    """
    A = np.asarray(R, dtype=np.float64)
    U, _, Vt = np.linalg.svd(A)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return np.asarray(U @ Vt, dtype=np.float64)


def orthonormalize(T: ArrayLike) -> Array:
    """Poses ``(..., 4, 4)`` with the rotation block projected onto SO(3) and a clean last row."""
    A = np.asarray(T, dtype=np.float64)
    return make_pose(project_to_so3(A[..., :3, :3]), A[..., :3, 3])


def rigidity_error(T: ArrayLike) -> Array:
    """Largest deviation from a rigid transform, per pose ``(..., 4, 4)``.

    The maximum over ``|R^T R - I|`` entries, ``|det R - 1|`` and the last row's deviation from
    ``(0, 0, 0, 1)``. A rigid pose built in float64 scores about 1e-16.
    """
    A = np.asarray(T, dtype=np.float64)
    R = A[..., :3, :3]
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-1, -2))
    det = np.abs(np.linalg.det(R) - 1.0)
    row = np.abs(A[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1)
    return np.asarray(np.maximum(np.maximum(ortho, det), row), dtype=np.float64)


def check_rigid(T: ArrayLike, name: str = "pose", atol: float = 1e-6) -> Array:
    """Return ``T`` as a float64 ``(..., 4, 4)`` array, or raise if it is not rigid.

    Raises
    ------
    NotRigidError
        Wrong shape, NaN/inf, or a rotation block that is not orthonormal with ``det = +1``
        within ``atol`` (or a last row other than ``0 0 0 1``).
    """
    A = np.asarray(T, dtype=np.float64)
    if A.shape[-2:] != (4, 4):
        raise NotRigidError(f"{name}: expected a 4x4 rigid transform, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise NotRigidError(f"{name}: expected finite numbers, found NaN or inf")
    err = rigidity_error(A)
    if np.any(err > atol):
        raise NotRigidError(
            f"{name}: expected a rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)"
            f" within {atol:g}, deviation is {float(np.max(err)):.3g}"
        )
    return A


def power(T: ArrayLike, gain: float) -> Array:
    """Scale a correction: rotation angle and translation both multiplied by ``gain``.

    The paper's group corrected "using a scaling factor" without saying how; we scale the
    rotation vector and the translation independently (what a Cartesian controller accepts as a
    fractional move). ``gain == 1`` returns the pose unchanged, ``gain == 0`` the identity.
    """
    A = np.asarray(T, dtype=np.float64)
    if gain == 1.0:
        return A.copy()
    batch = A.shape[:-2]
    rv = Rotation.from_matrix(A[..., :3, :3].reshape(-1, 3, 3)).as_rotvec().reshape(*batch, 3)
    return pose_from_rotvec(gain * rv, gain * A[..., :3, 3])
