"""Pose algebras: the few group operations the targeting law needs, for each representation.

The targeting law (:mod:`trackloop.targeting.law`) is written once against this protocol, so the
single-trial loop (4x4 matrices) and the batched study engine (quaternions) run the same code.
The two ``Naive*`` algebras reproduce the numerical trap of docs/model-notes.md on purpose:
they skip the projection back onto SO(3), and one of them inverts with a transpose that is only
valid for rigid input. They exist for the report's comparison, never for driving a robot.
"""

from __future__ import annotations

import contextlib
from typing import Any, Protocol, TypeVar

import numpy as np

from trackloop.geometry import quat, transforms

P = TypeVar("P")


class PoseAlgebra(Protocol[P]):
    """Group operations on a batch of poses of some representation ``P``."""

    def compose(self, a: P, b: P) -> P: ...

    def inverse(self, a: P) -> P: ...

    def power(self, a: P, gain: float) -> P: ...

    def relative(self, a: P, b: P) -> P:
        """``a^-1 b``."""
        ...

    def conjugate(self, a: P, b: P) -> P:
        """``a b a^-1``."""
        ...

    def rigid(self, a: P) -> P:
        """Return ``a`` made exactly rigid again (projection onto SE(3))."""
        ...


class MatrixAlgebra:
    """``(..., 4, 4)`` homogeneous matrices; :meth:`rigid` projects the rotation by SVD."""

    def compose(self, a: Any, b: Any) -> Any:
        return transforms.compose(a, b)

    def inverse(self, a: Any) -> Any:
        return transforms.inverse(a)

    def power(self, a: Any, gain: float) -> Any:
        return transforms.power(a, gain)

    def relative(self, a: Any, b: Any) -> Any:
        return self.compose(self.inverse(a), b)

    def conjugate(self, a: Any, b: Any) -> Any:
        return self.compose(self.compose(a, b), self.inverse(a))

    def rigid(self, a: Any) -> Any:
        return transforms.orthonormalize(a)


class QuatAlgebra:
    """:class:`~trackloop.geometry.quat.QuatPoses`; :meth:`rigid` renormalises the quaternion."""

    def compose(self, a: Any, b: Any) -> Any:
        return quat.compose(a, b)

    def inverse(self, a: Any) -> Any:
        return quat.inverse(a)

    def power(self, a: Any, gain: float) -> Any:
        return quat.power(a, gain)

    def relative(self, a: Any, b: Any) -> Any:
        return quat.relative(a, b)

    def conjugate(self, a: Any, b: Any) -> Any:
        return quat.conjugate(a, b)

    def rigid(self, a: Any) -> Any:
        return quat.normalized(a)


class NaiveInverseAlgebra(MatrixAlgebra):
    """Plain floating-point matrices: general ``inv`` and no re-orthonormalisation."""

    def inverse(self, a: Any) -> Any:
        # As MATLAB's inv: a singular matrix gives non-finite entries, not an exception.
        try:
            return np.linalg.inv(a)
        except np.linalg.LinAlgError:
            flat = np.asarray(a).reshape(-1, 4, 4)
            out = np.full_like(flat, np.nan)
            for i, m in enumerate(flat):
                with contextlib.suppress(np.linalg.LinAlgError):
                    out[i] = np.linalg.inv(m)
            return out.reshape(np.shape(a))

    def rigid(self, a: Any) -> Any:
        return a


class NaiveTransposeAlgebra(MatrixAlgebra):
    """Plain matrices with the rigid-inverse formula ``[R^T, -R^T t]`` but no projection."""

    def rigid(self, a: Any) -> Any:
        return a


MATRIX = MatrixAlgebra()
QUAT = QuatAlgebra()
NAIVE_INVERSE = NaiveInverseAlgebra()
NAIVE_TRANSPOSE = NaiveTransposeAlgebra()
