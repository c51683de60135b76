"""Checks of every pose a targeting strategy is given or reads, written once for all strategies.

A strategy never does arithmetic on a pose it has not checked: the calibration ``X*`` and the
target ``T_tracker_target`` it is given, each ``T_base_tcp`` the robot reports, each
``T_tracker_tool`` the tracker returns and each command it is about to send. :func:`check_pose`
is that check; a strategy calls it at each of these points and, for what a device returned,
turns the :class:`~trackloop.errors.NotRigidError` into its own stop reason
(:class:`~trackloop.targeting.stopping.Decision`) instead of letting it out.

Tolerance
---------
:data:`POSE_ATOL` (``1e-5``) bounds :func:`~trackloop.geometry.transforms.rigidity_error`: the
largest entry of ``|R^T R - I|``, ``|det R - 1|`` and the last row's deviation from
``0 0 0 1``. It is chosen between two numbers:

* OpenIGTLink sends float32 matrices. Rounding a rigid float64 pose to float32 moves each
  rotation entry by at most half an ulp (<= 2^-25 ~ 3e-8), so the score is ~1e-7: at most
  1.1e-7 over 200,000 random rotations (median 4.5e-8), whatever the translation (it does not
  enter the score). A device that also computes in float32 (a product of two float32
  rotations) reaches ~3e-7. ``1e-5`` leaves a factor of 30 to 90 over these.
* A matrix scaled by ``s`` scores ``|s^2 - 1|`` (rotation block) or ``|s - 1|`` (whole matrix,
  through the last row), so every scale error of 1e-3 or more (a ``x2`` matrix, a unit
  factor applied to the whole matrix or to its rotation block) scores at least 1e-3, a hundred
  times over the tolerance; a reflection (``det -1``) scores 2. (A wrong unit on the
  translation alone keeps the matrix rigid: no rigidity check can see it.)

What is accepted is rigid to far below the loop's accuracy: an orthogonality error of 1e-5 is
a length distortion of at most 5e-6, i.e. 2.5 µm over a 500 mm lever arm, against a 0.8 mm
stop threshold and tracker errors of ~0.1 mm.

>>> import numpy as np
>>> check_pose(np.eye(4, dtype=np.float32), "pose").dtype
dtype('float64')
>>> check_pose(2 * np.eye(4), "tracker measurement T_tracker_tool")
Traceback (most recent call last):
...
trackloop.errors.NotRigidError: tracker measurement T_tracker_tool: expected a rigid ...
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import NDArray

from trackloop.errors import NotRigidError
from trackloop.geometry import transforms as tf
from trackloop.validate import number

Array = NDArray[np.float64]

#: Largest :func:`~trackloop.geometry.transforms.rigidity_error` a pose may have (see the
#: module docstring: ~90x the float32 rounding of a rigid pose, 1/100 of a 0.1 % scale error).
POSE_ATOL: Final[float] = 1e-5

#: Names used in the messages, one per kind of pose the loop handles.
CALIBRATION: Final[str] = "calibration X* (T_tcp_tool_est)"
TARGET: Final[str] = "target pose T_tracker_target"
ROBOT_POSE: Final[str] = "robot pose T_base_tcp (robot.pose())"
MEASUREMENT: Final[str] = "tracker measurement T_tracker_tool (tracker.measure_tool())"
COMMAND: Final[str] = "command T_base_tcp (next robot.move())"

_NUMERIC_KINDS = "iuf"  # signed, unsigned, float; never bool, complex, strings or objects


def _describe(value: object) -> str:
    """A short description of a value that is not a 4x4 array of numbers."""
    if isinstance(value, str | bytes):
        text = repr(value)
        return f"a {type(value).__name__} {text if len(text) <= 40 else text[:37] + '...'}"
    if isinstance(value, np.ndarray):
        return f"an array of dtype {value.dtype} and shape {value.shape}"
    if isinstance(value, list | tuple):
        return f"a {type(value).__name__} of length {len(value)}"
    return f"an object of type {type(value).__name__}"


def _as_numbers(value: object) -> NDArray[np.generic] | None:
    """``value`` as a numeric ndarray (any shape, its own dtype), or ``None`` if it is not one."""
    if isinstance(value, str | bytes) or value is None:
        return None
    try:
        a = np.asarray(value)
    except (TypeError, ValueError, OverflowError):  # ragged lists, failing __array__, ...
        return None
    return a if a.dtype.kind in _NUMERIC_KINDS else None


def as_read(value: object) -> Array | None:
    """What was read, for the record of a bad read: a float64 copy of numeric array data (any
    shape, NaN included), or ``None`` when ``value`` is not numeric array data (a string, an
    object, a ragged list)."""
    a = _as_numbers(value)
    return None if a is None else np.array(a, dtype=np.float64)


def _why_not_rigid(A: Array) -> str:
    """Which part of a finite 4x4 matrix is not rigid (called only once it failed)."""
    parts = []
    if not np.array_equal(A[3], [0.0, 0.0, 0.0, 1.0]):
        parts.append(f"last row {' '.join(f'{x:.6g}' for x in A[3])} instead of 0 0 0 1")
    try:
        sv = np.linalg.svd(A[:3, :3], compute_uv=False)
    except np.linalg.LinAlgError:  # entries so large that the SVD overflows
        sv = np.full(3, np.nan)
    det = float(np.linalg.det(A[:3, :3]))
    kind = "a reflection, " if det < 0 else ""
    parts.append(
        f"rotation block: {kind}det {det:.6g}, singular values "
        f"{', '.join(f'{s:.6g}' for s in sv)} (all 1 for a rotation)"
    )
    return "; ".join(parts)


def check_pose(value: object, name: str, atol: float = POSE_ATOL) -> Array:
    """Return ``value`` as a float64 ``(4, 4)`` rigid transform, or raise naming what is wrong.

    Checked in order, before any arithmetic: numeric array data (not a string, an object, a
    ragged list, booleans or complex numbers), shape exactly ``(4, 4)``, every entry finite, and
    rigid: :func:`~trackloop.geometry.transforms.rigidity_error` at most ``atol``.

    Parameters
    ----------
    value : object
        What was given or read (any type: a device may return anything).
    name : str
        What the pose is, for the message (e.g. :data:`MEASUREMENT`).
    atol : float
        Rigidity tolerance; :data:`POSE_ATOL` (fit for float32 data) unless a caller states
        another.

    Returns
    -------
    ndarray (4, 4), float64
        A new array (the caller's value is never kept or changed).

    Raises
    ------
    NotRigidError
        If any check fails; the message starts with ``name`` and says which check and what was
        found.
    """
    a = _as_numbers(value)
    if a is None:
        raise NotRigidError(
            f"{name}: expected a 4x4 rigid transform (an array of numbers), got {_describe(value)}"
        )
    if a.shape != (4, 4):
        raise NotRigidError(f"{name}: expected a 4x4 rigid transform, got shape {a.shape}")
    A = np.array(a, dtype=np.float64)
    bad = ~np.isfinite(A)
    if bad.any():
        where = ", ".join(f"[{i}, {j}]" for i, j in np.argwhere(bad)[:4])
        raise NotRigidError(f"{name}: expected finite numbers, found NaN or inf at {where}")
    with np.errstate(all="ignore"):  # finite but huge entries overflow to inf: still refused
        err = float(tf.rigidity_error(A))
        if not err <= atol:
            raise NotRigidError(
                f"{name}: expected a rigid transform (orthonormal rotation, det +1, last row "
                f"0 0 0 1) within {atol:g}, deviation is {err:.3g}: {_why_not_rigid(A)}"
            )
    return A


def check_gain(gain: object) -> float:
    """The correction gain as a ``float`` in (0, 2), or :class:`~trackloop.errors.InputError`.

    Python and numpy numbers are accepted (``np.float32(0.5)``); strings, ``None``, booleans,
    lists and arrays are not.
    """
    return number(gain, "gain", above=0.0, below=2.0)
