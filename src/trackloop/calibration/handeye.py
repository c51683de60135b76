"""Hand-eye and robot-world calibration, the paper's eq. 1 (the AX = YB problem).

Comparetti et al., IJARS 2014, eq. 1: ``M_j = G_j · Y · B_j · X`` for every sample ``j``, with

=========  =====================  ===========================================================
symbol     our name               what it is
=========  =====================  ===========================================================
``B_j``    ``T_base_tcp``         robot TCP pose from the controller (forward kinematics)
``M_j``    ``T_tracker_tool``     tool DRF (on the last link) seen by the tracker
``G_j``    ``T_tracker_basedrf``  base DRF (on the robot base) seen by the tracker
``X``      ``T_tcp_tool``         hand-eye transform, unknown
``Y``      ``T_basedrf_base``     robot base in base-DRF coordinates, unknown
``A_j``    ``T_basedrf_tool``     ``G_j⁻¹ · M_j``, so that ``A_j = Y · B_j · X``
=========  =====================  ===========================================================

Inner frames cancel (``T_basedrf_tool = T_basedrf_base @ T_base_tcp @ T_tcp_tool``); mm and rad.

:func:`calibrate` checks the data (count, rigidity, motion diversity), runs an OpenCV closed
form (:func:`solve_closed_form`), refines ``X`` and ``Y`` jointly by nonlinear least squares
(:func:`refine_calibration`) and checks the residuals. Every threshold is a field of
:class:`CalibrationOptions`.

>>> import numpy as np
>>> from trackloop.geometry import transforms as tf
>>> rng = np.random.default_rng(7)
>>> X = tf.pose_from_rotvec([0.1, -0.2, 0.3], [5.0, -10.0, 120.0])        # T_tcp_tool
>>> Y = tf.pose_from_rotvec([0.0, 0.4, 3.0], [200.0, -50.0, -30.0])       # T_basedrf_base
>>> B = tf.pose_from_rotvec(rng.uniform(-0.6, 0.6, (8, 3)), rng.uniform(-300, 300, (8, 3)))
>>> G = tf.pose_from_rotvec(rng.uniform(-1, 1, (8, 3)), rng.uniform(-900, 900, (8, 3)))
>>> samples = PoseSamples(B, G @ Y @ B @ X, G)                             # eq. 1, no noise
>>> cal = calibrate(samples, Method.SHAH)
>>> mm, deg = pose_error(cal.T_tcp_tool, X)
>>> bool(mm < 1e-6 and deg < 1e-6), cal.warnings
(True, ())
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Literal, TypeAlias, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from trackloop.errors import InputError, TrackloopError
from trackloop.geometry import transforms as tf

Array: TypeAlias = NDArray[np.float64]

logger = logging.getLogger(__name__)

__all__ = [
    "Calibration",
    "CalibrationOptions",
    "DegenerateCalibration",
    "Loss",
    "Method",
    "MotionDiversity",
    "PoseSamples",
    "RefinementReport",
    "ResidualStats",
    "assess_motion_diversity",
    "calibrate",
    "calibration_residuals",
    "opencv_method",
    "parse_method",
    "pose_error",
    "refine_calibration",
    "solve_closed_form",
    "to_opencv_hand_eye",
    "to_opencv_robot_world",
]

#: The fewest samples any solver accepts (OpenCV's own limit; two relative motions).
MIN_SAMPLES = 3

# OpenCV 5.1's Tsai keeps only pose pairs whose relative rotation theta has
# 0.3 < 2 sin(theta/2) < 1.7 (about 17.3 deg to 116.4 deg; opencv PR 24897 for issue 24871) and
# with fewer than two such pairs it logs "Not enough informative motions" and returns the
# identity. Measured here on 5.1.0 by bisection; we refuse before calling it.
_TSAI_MIN_DEG = math.degrees(2.0 * math.asin(0.15))
_TSAI_MAX_DEG = math.degrees(2.0 * math.asin(0.85))


class DegenerateCalibration(InputError):
    """The pose samples cannot determine ``X`` and ``Y`` (too little or one-axis rotation)."""


# ---------------------------------------------------------------------------------------------
# Methods and their OpenCV constants
# ---------------------------------------------------------------------------------------------


class Method(StrEnum):
    """Closed-form solver behind :func:`solve_closed_form`.

    ``SHAH`` and ``LI`` solve ``X`` and ``Y`` together (``cv2.calibrateRobotWorldHandEye``);
    ``TSAI``, ``PARK``, ``HORAUD``, ``ANDREFF`` and ``DANIILIDIS`` solve ``X`` from relative
    motions (``cv2.calibrateHandEye``) and ``Y`` is then the chordal mean of
    ``A_j · X⁻¹ · B_j⁻¹``.
    """

    SHAH = "shah"
    LI = "li"
    TSAI = "tsai"
    PARK = "park"
    HORAUD = "horaud"
    ANDREFF = "andreff"
    DANIILIDIS = "daniilidis"

    @property
    def solves_robot_world(self) -> bool:
        """True for the methods that estimate ``X`` and ``Y`` together (Shah, Li)."""
        return self in _ROBOT_WORLD_CONSTANTS


# The two OpenCV enums overlap as integers (HandEye TSAI = 0 = RobotWorld SHAH, PARK = 1 = LI):
# a hand-eye constant passed to calibrateRobotWorldHandEye silently runs Shah or Li. So each
# method names its constant, and each OpenCV function is only ever given its own table.
_ROBOT_WORLD_CONSTANTS: dict[Method, str] = {
    Method.SHAH: "CALIB_ROBOT_WORLD_HAND_EYE_SHAH",
    Method.LI: "CALIB_ROBOT_WORLD_HAND_EYE_LI",
}
_HAND_EYE_CONSTANTS: dict[Method, str] = {
    Method.TSAI: "CALIB_HAND_EYE_TSAI",
    Method.PARK: "CALIB_HAND_EYE_PARK",
    Method.HORAUD: "CALIB_HAND_EYE_HORAUD",
    Method.ANDREFF: "CALIB_HAND_EYE_ANDREFF",
    Method.DANIILIDIS: "CALIB_HAND_EYE_DANIILIDIS",
}


def parse_method(value: Method | str) -> Method:
    """A :class:`Method` from itself or its name, case-insensitive (``"shah"``, ``"TSAI"``).

    Raises
    ------
    InputError
        Naming the accepted values.
    """
    if isinstance(value, Method):
        return value
    if isinstance(value, str):
        try:
            return Method(value.strip().lower())
        except ValueError:
            pass
    choices = ", ".join(m.value for m in Method)
    raise InputError(f"method: expected one of {choices}, got {value!r}")


def _cv2() -> Any:
    try:
        import cv2  # imported here: only the closed forms need OpenCV
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise TrackloopError(
            "the closed-form calibration needs OpenCV: pip install opencv-python-headless"
        ) from exc
    return cv2


def opencv_method(method: Method | str) -> tuple[str, int]:
    """The OpenCV function and its ``method`` flag for ``method``.

    >>> opencv_method("li")
    ('calibrateRobotWorldHandEye', 1)
    >>> opencv_method("park")
    ('calibrateHandEye', 1)
    """
    m = parse_method(method)
    cv2 = _cv2()
    if m in _ROBOT_WORLD_CONSTANTS:
        return "calibrateRobotWorldHandEye", int(getattr(cv2, _ROBOT_WORLD_CONSTANTS[m]))
    return "calibrateHandEye", int(getattr(cv2, _HAND_EYE_CONSTANTS[m]))


# ---------------------------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------------------------


def _pose_stack(value: ArrayLike, name: str) -> Array:
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(
            f"{name}: expected an array of 4x4 poses, got {type(value).__name__}"
        ) from exc
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[1:] != (4, 4):
        raise InputError(f"{name}: expected shape (n, 4, 4), got {a.shape}")
    return a


@dataclass(frozen=True, eq=False)
class PoseSamples:
    """Pose samples for calibration, one row per robot pose ``j`` (eq. 1).

    Parameters
    ----------
    T_base_tcp : array_like, shape (n, 4, 4)
        ``B_j``, the robot's TCP pose in its base frame (mm).
    T_tracker_tool : array_like, shape (n, 4, 4)
        ``M_j``, the tool DRF seen by the tracker, taken with the robot at ``B_j``.
    T_tracker_basedrf : array_like, shape (n, 4, 4) or (4, 4)
        ``G_j``, the base DRF seen by the tracker at the same time; a single (4, 4) pose is
        used for every sample (a tracker that does not move; the identity when there is no
        base DRF and the tracker frame stands for it).
    labels : sequence of str, optional
        Names of the samples in messages (the ``sample`` column of a file); default "0".."n-1".

    Shapes are checked here; rigidity is checked by :func:`calibrate` (each message names the
    sample and the pose). The arrays are stored read-only.
    """

    T_base_tcp: Array
    T_tracker_tool: Array
    T_tracker_basedrf: Array
    labels: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        B = _pose_stack(self.T_base_tcp, "T_base_tcp")
        M = _pose_stack(self.T_tracker_tool, "T_tracker_tool")
        G = _pose_stack(self.T_tracker_basedrf, "T_tracker_basedrf")
        n = B.shape[0]
        if M.shape[0] != n:
            raise InputError(
                f"T_tracker_tool: expected {n} poses (one per T_base_tcp), got {M.shape[0]}"
            )
        if G.shape[0] == 1 and n != 1:
            G = np.repeat(G, n, axis=0)
        if G.shape[0] != n:
            raise InputError(
                f"T_tracker_basedrf: expected {n} poses (one per T_base_tcp) or one, got "
                f"{G.shape[0]}"
            )
        labels = tuple(str(s) for s in self.labels) if self.labels else tuple(map(str, range(n)))
        if len(labels) != n:
            raise InputError(f"labels: expected {n} labels (one per sample), got {len(labels)}")
        for name, arr in (("T_base_tcp", B), ("T_tracker_tool", M), ("T_tracker_basedrf", G)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "labels", labels)

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.T_base_tcp.shape[0])

    @property
    def T_basedrf_tool(self) -> Array:
        """``A_j = G_j⁻¹ · M_j``, shape (n, 4, 4): the tool DRF in base-DRF coordinates."""
        return tf.compose(tf.inverse(self.T_tracker_basedrf), self.T_tracker_tool)

    def describe(self, j: int) -> str:
        """``"sample 3"``, or ``"sample 3 ('p07')"`` when the label is not the index."""
        label = self.labels[j]
        return f"sample {j}" if label == str(j) else f"sample {j} ({label!r})"

    def validated(self, rigid_atol: float = 1e-4) -> PoseSamples:
        """These samples with every pose checked rigid and re-orthonormalised.

        Raises
        ------
        InputError
            Fewer than 3 samples (naming the count).
        NotRigidError
            A pose that is not rigid within ``rigid_atol``; the message names the sample and
            which pose.
        """
        if self.n < MIN_SAMPLES:
            raise InputError(
                f"calibration needs at least {MIN_SAMPLES} pose samples (2 relative motions), "
                f"got {self.n}"
            )
        names = ("T_base_tcp", "T_tracker_tool", "T_tracker_basedrf")
        bad = np.zeros(self.n, dtype=bool)
        for name in names:  # batched screen; check_rigid below words the message
            arr = getattr(self, name)
            finite = np.isfinite(arr).all(axis=(-1, -2))
            err = tf.rigidity_error(np.where(finite[:, None, None], arr, 0.0))
            bad |= ~finite | (err > rigid_atol)
        for j in map(int, np.flatnonzero(bad)):
            for name in names:
                tf.check_rigid(
                    getattr(self, name)[j], name=f"{self.describe(j)}: {name}", atol=rigid_atol
                )
        return PoseSamples(
            tf.orthonormalize(self.T_base_tcp),
            tf.orthonormalize(self.T_tracker_tool),
            tf.orthonormalize(self.T_tracker_basedrf),
            self.labels,
        )


# ---------------------------------------------------------------------------------------------
# Options and results
# ---------------------------------------------------------------------------------------------


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


#: Robust loss of the refinement (``scipy.optimize.least_squares``'s names).
Loss: TypeAlias = Literal["linear", "huber", "soft_l1", "cauchy", "arctan"]


@dataclass(frozen=True, slots=True)
class CalibrationOptions:
    """Thresholds of the data checks and settings of the refinement.

    Parameters
    ----------
    min_rotation_deg
        A relative robot motion ``B_i⁻¹ B_j`` is informative when it rotates at least this
        much; below it OpenCV's closed forms drift or fail silently (facts.md; opencv issues
        24871, 17986, 20974). Refused when no motion reaches it.
    min_axis_separation_deg
        The rotation axes of the informative motions must be at least this far apart (as
        lines); rotations about one axis leave the translation of ``X`` along it undetermined.
    marginal_factor
        Warn (in :attr:`Calibration.warnings`) when a diversity measure is above its refusal
        threshold but below ``marginal_factor`` times it.
    max_motion_mismatch_deg
        Warn when the rotation angle of a robot motion ``B_i⁻¹ B_j`` and of the matching
        tracked motion ``A_i⁻¹ A_j`` differ by more than this (eq. 1 makes them equal whatever
        ``X`` and ``Y``): samples out of sync, swapped, or taken while moving.
    rotation_weight_mm_per_rad
        Scale of the rotation residual in the refinement: a rotation error of ``theta`` rad
        weighs like a translation error of ``theta * rotation_weight_mm_per_rad`` mm, the
        displacement it causes at that distance (1 deg ~ 8.7 mm at 500 mm). The noise in the
        translation of ``A_j = G_j⁻¹ M_j`` is mostly the tracker's rotation noise on ``G_j``
        times the distance between the two DRFs (0.5-1 m on a bench), so about that distance
        balances the two; on simulated Optotrak-class noise 300-1000 mm/rad gave the smallest
        errors of ``X`` and 100 mm/rad a third more rotation error (see the tests).
    loss, loss_scale_mm
        Robust loss applied by ``least_squares`` to each residual component (mm, rotation
        components already scaled to mm), and its soft threshold ``f_scale`` in mm.
    max_residual_rms_mm, max_residual_rms_deg
        Warn when the residual RMS of the solution exceeds these. With Optotrak-class noise
        (0.1-0.2 mm, a few hundredths of a degree per DRF) and 0.5-1 m between the DRFs the
        RMS is a few tenths of a mm; mistaken conventions or a moved DRF give tens to hundreds.
    rigid_atol
        Tolerance of the rigidity check of every input pose (:func:`tf.check_rigid`): passes
        float32 transport (~1e-7) and 6-decimal files (~1e-6), refuses scaled or garbled ones.
    """

    min_rotation_deg: float = 10.0
    min_axis_separation_deg: float = 15.0
    marginal_factor: float = 2.0
    max_motion_mismatch_deg: float = 1.0
    rotation_weight_mm_per_rad: float = 500.0
    loss: Loss = "linear"
    loss_scale_mm: float = 1.0
    max_residual_rms_mm: float = 2.0
    max_residual_rms_deg: float = 1.0
    rigid_atol: float = 1e-4

    def __post_init__(self) -> None:
        for name in (
            "min_rotation_deg",
            "min_axis_separation_deg",
            "max_motion_mismatch_deg",
            "rotation_weight_mm_per_rad",
            "loss_scale_mm",
            "max_residual_rms_mm",
            "max_residual_rms_deg",
            "rigid_atol",
        ):
            v = getattr(self, name)
            if not _is_number(v) or v <= 0:
                raise InputError(f"{name}: expected a positive finite number, got {v!r}")
        if self.min_rotation_deg >= 180.0:
            raise InputError(f"min_rotation_deg: expected below 180, got {self.min_rotation_deg!r}")
        if self.min_axis_separation_deg > 90.0:
            raise InputError(
                "min_axis_separation_deg: expected at most 90 (axes are lines), got "
                f"{self.min_axis_separation_deg!r}"
            )
        if not _is_number(self.marginal_factor) or self.marginal_factor < 1.0:
            raise InputError(
                f"marginal_factor: expected a number >= 1, got {self.marginal_factor!r}"
            )
        if self.loss not in get_args(Loss):
            choices = ", ".join(get_args(Loss))
            raise InputError(f"loss: expected one of {choices}, got {self.loss!r}")


@dataclass(frozen=True, slots=True)
class ResidualStats:
    """Per-sample residuals of one kind (mm or deg) and their RMS, median and maximum."""

    per_sample: tuple[float, ...]
    rms: float
    median: float
    max: float

    @staticmethod
    def of(values: ArrayLike) -> ResidualStats:
        v = np.asarray(values, dtype=np.float64).ravel()
        return ResidualStats(
            per_sample=tuple(float(x) for x in v),
            rms=float(np.sqrt(np.mean(v**2))),
            median=float(np.median(v)),
            max=float(np.max(v)),
        )


@dataclass(frozen=True, slots=True)
class MotionDiversity:
    """How much the relative robot motions ``B_i⁻¹ B_j`` (all pairs i < j) rotate.

    ``max_rotation_deg``: the largest relative rotation; ``n_informative_pairs``: pairs rotating
    at least ``min_rotation_deg``; ``axis_separation_deg``: the largest angle between the
    rotation axes (as lines, 0-90 deg) of two informative pairs, 0 with fewer than two;
    ``max_angle_mismatch_deg``: the largest difference between the rotation angle of a robot
    motion and of the tracked motion ``A_i⁻¹ A_j`` (0 on consistent data), between the samples
    ``mismatch_samples`` (indices).
    """

    n_pairs: int
    max_rotation_deg: float
    n_informative_pairs: int
    axis_separation_deg: float
    max_angle_mismatch_deg: float
    mismatch_samples: tuple[int, int]
    min_rotation_deg: float


@dataclass(frozen=True, slots=True)
class RefinementReport:
    """What :func:`refine_calibration` did: success flag, evaluations, scipy's message."""

    success: bool
    n_evaluations: int
    message: str


@dataclass(frozen=True, eq=False)
class Calibration:
    """The result of :func:`calibrate`.

    Attributes
    ----------
    T_tcp_tool : ndarray, shape (4, 4)
        ``X``, the hand-eye transform (tool DRF in TCP coordinates), read-only.
    T_basedrf_base : ndarray, shape (4, 4)
        ``Y``, the robot base in base-DRF coordinates, read-only.
    method, refined
        The closed form used, and whether the refinement ran after it.
    n_samples, sample_labels
        The samples used (their labels index the per-sample residuals).
    residual_mm, residual_deg
        Per sample ``j``, :func:`pose_error` of the prediction ``Y B_j X`` against the
        measurement ``A_j = G_j⁻¹ M_j``: translation (mm) and rotation angle (deg).
    closed_form_rms_mm, closed_form_rms_deg
        The same residual RMS for the closed form alone, before refinement.
    warnings
        Marginal diversity, inconsistent motions, large residuals, refinement trouble.
    diversity
        The motion-diversity diagnostics.
    rotation_weight_mm_per_rad, loss, loss_scale_mm
        The refinement's settings (see :class:`CalibrationOptions`).
    """

    T_tcp_tool: Array
    T_basedrf_base: Array
    method: Method
    refined: bool
    n_samples: int
    sample_labels: tuple[str, ...]
    residual_mm: ResidualStats
    residual_deg: ResidualStats
    closed_form_rms_mm: float
    closed_form_rms_deg: float
    warnings: tuple[str, ...]
    diversity: MotionDiversity
    rotation_weight_mm_per_rad: float = 500.0
    loss: Loss = "linear"
    loss_scale_mm: float = 1.0

    def __post_init__(self) -> None:
        for name in ("T_tcp_tool", "T_basedrf_base"):
            a = tf.check_rigid(
                np.array(getattr(self, name), dtype=np.float64), name=name, atol=1e-6
            ).copy()
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        object.__setattr__(self, "method", parse_method(self.method))
        object.__setattr__(self, "warnings", tuple(self.warnings))
        object.__setattr__(self, "sample_labels", tuple(self.sample_labels))

    @property
    def T_tool_tcp(self) -> Array:
        """``X⁻¹``."""
        return tf.inverse(self.T_tcp_tool)

    @property
    def T_base_basedrf(self) -> Array:
        """``Y⁻¹``: the base DRF in robot-base coordinates."""
        return tf.inverse(self.T_basedrf_base)


# ---------------------------------------------------------------------------------------------
# Errors and residuals
# ---------------------------------------------------------------------------------------------


def pose_error(T_est: ArrayLike, T_true: ArrayLike) -> tuple[float, float]:
    """Translation (mm) and rotation angle (deg) of ``T_est⁻¹ · T_true``, for reports.

    Both poses are ``T_a_b`` of the same two frames, shape (4, 4). The translation is the
    distance between the two estimates of ``b``'s origin (frame-independent); the angle is
    the paper's footnote-1 angle.

    >>> from trackloop.geometry import transforms as tf
    >>> mm, deg = pose_error(tf.pose_from_rotvec([0, 0, 0.01], [1.0, 0, 0]), tf.identity())
    >>> round(mm, 9), round(deg, 9)
    (1.0, 0.572957795)
    """
    a = np.asarray(T_est, dtype=np.float64)
    b = np.asarray(T_true, dtype=np.float64)
    if a.shape != (4, 4) or b.shape != (4, 4):
        raise InputError(f"pose_error: expected two 4x4 poses, got shapes {a.shape} and {b.shape}")
    D = tf.compose(tf.inverse(a), b)
    return float(tf.translation_norm(D)), float(tf.rotation_angle_deg(D))


def _residual_vectors(A: Array, B: Array, X: Array, Y: Array) -> tuple[Array, Array]:
    """Rotation vectors (rad) of ``R_P^T R_A`` and ``t_A - t_P`` (mm), with ``P = Y B X``."""
    P = Y @ B @ X
    dR = np.swapaxes(P[:, :3, :3], -1, -2) @ A[:, :3, :3]
    rv = Rotation.from_matrix(dR).as_rotvec()
    return np.asarray(rv, dtype=np.float64), A[:, :3, 3] - P[:, :3, 3]


def calibration_residuals(
    samples: PoseSamples, T_tcp_tool: ArrayLike, T_basedrf_base: ArrayLike
) -> tuple[Array, Array]:
    """Per-sample residuals (mm, deg), shapes (n,), of a calibration on some samples.

    Sample ``j``'s residual is :func:`pose_error` of ``Y · B_j · X`` against ``A_j = G_j⁻¹ M_j``
    (eq. 1); use it to validate a stored calibration on new samples.
    """
    X = np.asarray(T_tcp_tool, dtype=np.float64)
    Y = np.asarray(T_basedrf_base, dtype=np.float64)
    rv, dt = _residual_vectors(samples.T_basedrf_tool, samples.T_base_tcp, X, Y)
    mm = np.linalg.norm(dt, axis=-1)
    deg = np.degrees(np.linalg.norm(rv, axis=-1))
    return np.asarray(mm, dtype=np.float64), np.asarray(deg, dtype=np.float64)


# ---------------------------------------------------------------------------------------------
# Motion diversity
# ---------------------------------------------------------------------------------------------

# Axis separation is the largest angle between two lines out of up to this many informative
# pairs (the largest rotations); bounds the pairwise table at 512 x 512.
_MAX_AXES = 512


def _pair_rotvecs(T: Array) -> tuple[Array, NDArray[np.intp], NDArray[np.intp]]:
    """Rotation vectors (rad) of ``T_i⁻¹ T_j`` for all pairs ``i < j``, with ``i`` and ``j``."""
    n = T.shape[0]
    i, j = np.triu_indices(n, k=1)
    R = np.swapaxes(T[i, :3, :3], -1, -2) @ T[j, :3, :3]
    rv = np.asarray(Rotation.from_matrix(R).as_rotvec(), dtype=np.float64)
    return rv, i, j


def _axis_separation_deg(rv: Array) -> float:
    """Largest angle (deg, 0-90) between the axes (as lines) of rotation vectors (k, 3)."""
    if rv.shape[0] < 2:
        return 0.0
    ang = np.linalg.norm(rv, axis=-1)
    if rv.shape[0] > _MAX_AXES:
        rv, ang = rv[np.argsort(ang)[-_MAX_AXES:]], ang[np.argsort(ang)[-_MAX_AXES:]]
    axes = rv / ang[:, None]
    c = np.abs(axes @ axes.T).min()
    return float(np.degrees(np.arccos(np.clip(c, 0.0, 1.0))))


def assess_motion_diversity(
    samples: PoseSamples, min_rotation_deg: float = 10.0
) -> MotionDiversity:
    """Diagnostics of the relative motions between every pair of samples.

    The robot's relative motion ``B_i⁻¹ B_j`` and the tracked one ``A_i⁻¹ A_j`` are conjugate
    under eq. 1 (``A_i⁻¹ A_j = X⁻¹ (B_i⁻¹ B_j) X``): same rotation angle, axes related by ``X``.
    ``X`` and ``Y`` are determined when two of these motions rotate about non-parallel axes
    (Tsai and Lenz 1989; OpenCV's documentation of ``calibrateHandEye``).
    """
    if samples.n < 2:
        return MotionDiversity(0, 0.0, 0, 0.0, 0.0, (0, 0), float(min_rotation_deg))
    rv_b, i, j = _pair_rotvecs(np.asarray(samples.T_base_tcp))
    rv_a, _, _ = _pair_rotvecs(samples.T_basedrf_tool)
    ang_b = np.degrees(np.linalg.norm(rv_b, axis=-1))
    ang_a = np.degrees(np.linalg.norm(rv_a, axis=-1))
    mismatch = np.abs(ang_a - ang_b)
    k = int(np.argmax(mismatch))
    informative = ang_b >= min_rotation_deg
    return MotionDiversity(
        n_pairs=int(ang_b.size),
        max_rotation_deg=float(ang_b.max()),
        n_informative_pairs=int(informative.sum()),
        axis_separation_deg=_axis_separation_deg(rv_b[informative]),
        max_angle_mismatch_deg=float(mismatch[k]),
        mismatch_samples=(int(i[k]), int(j[k])),
        min_rotation_deg=float(min_rotation_deg),
    )


def _check_diversity(
    samples: PoseSamples, options: CalibrationOptions
) -> tuple[MotionDiversity, list[str]]:
    d = assess_motion_diversity(samples, options.min_rotation_deg)
    advice = "include movements around at least 2 different rotation axes"
    if d.n_informative_pairs == 0:
        raise DegenerateCalibration(
            f"{advice}; largest relative rotation is {d.max_rotation_deg:.1f}° "
            f"(need at least {options.min_rotation_deg:g}°)"
        )
    if d.axis_separation_deg < options.min_axis_separation_deg:
        raise DegenerateCalibration(
            f"{advice}; the {d.n_informative_pairs} relative rotations of at least "
            f"{options.min_rotation_deg:g}° are all about one axis (at most "
            f"{d.axis_separation_deg:.1f}° apart, need {options.min_axis_separation_deg:g}°)"
        )
    warnings: list[str] = []
    f = options.marginal_factor
    if d.max_rotation_deg < f * options.min_rotation_deg:
        warnings.append(
            f"marginal motion diversity: largest relative rotation is {d.max_rotation_deg:.1f}° "
            f"(refused below {options.min_rotation_deg:g}°, recommended at least "
            f"{f * options.min_rotation_deg:g}°)"
        )
    if d.axis_separation_deg < f * options.min_axis_separation_deg:
        warnings.append(
            f"marginal motion diversity: rotation axes are at most {d.axis_separation_deg:.1f}° "
            f"apart (refused below {options.min_axis_separation_deg:g}°, recommended at least "
            f"{min(90.0, f * options.min_axis_separation_deg):g}°)"
        )
    if d.max_angle_mismatch_deg > options.max_motion_mismatch_deg:
        warnings.append(
            f"robot and tracker disagree on a relative rotation by {d.max_angle_mismatch_deg:.2f}° "
            f"between {samples.describe(d.mismatch_samples[0])} and "
            f"{samples.describe(d.mismatch_samples[1])} "
            f"(more than {options.max_motion_mismatch_deg:g}°): check that each tracker sample was "
            "taken at its robot pose (synchronisation, robot at rest, rows not shuffled)"
        )
    return d, warnings


def _check_tsai(samples: PoseSamples, options: CalibrationOptions) -> None:
    rv, _, _ = _pair_rotvecs(np.asarray(samples.T_base_tcp))
    ang = np.degrees(np.linalg.norm(rv, axis=-1))
    usable = (ang > _TSAI_MIN_DEG) & (ang < _TSAI_MAX_DEG)
    if _axis_separation_deg(rv[usable]) < options.min_axis_separation_deg:
        raise DegenerateCalibration(
            "include movements around at least 2 different rotation axes; method tsai "
            f"(OpenCV) uses only relative rotations between {_TSAI_MIN_DEG:.1f}° and "
            f"{_TSAI_MAX_DEG:.1f}° and {int(usable.sum())} of {ang.size} pairs qualify without "
            "two axes at least "
            f"{options.min_axis_separation_deg:g}° apart; choose another method (shah)"
        )


# ---------------------------------------------------------------------------------------------
# OpenCV closed forms
# ---------------------------------------------------------------------------------------------


def _rt_lists(T: Array) -> tuple[list[Array], list[Array]]:
    return (
        [np.ascontiguousarray(T[k, :3, :3]) for k in range(T.shape[0])],
        [np.ascontiguousarray(T[k, :3, 3:4]) for k in range(T.shape[0])],
    )


def to_opencv_robot_world(samples: PoseSamples) -> dict[str, list[Array]]:
    """Arguments of ``cv2.calibrateRobotWorldHandEye`` from our samples.

    OpenCV solves ``cTw · wTb = cTg · gTb`` where ``xTy`` maps y-coordinates to x-coordinates
    (OpenCV's "y2x"), i.e. ``T_cam_world · T_world_base = T_cam_gripper · T_gripper_base``.
    Inverting eq. 1, ``A_j⁻¹ · Y = X⁻¹ · B_j⁻¹``, i.e.
    ``T_tool_basedrf · T_basedrf_base = T_tool_tcp · T_tcp_base``, so OpenCV's frames are ours
    with cam = tool DRF, world = base DRF, gripper = TCP, base = base:

    ========================================  ======================================
    OpenCV argument                           ours
    ========================================  ======================================
    ``R_world2cam, t_world2cam``  (in)        ``T_tool_basedrf = A_j⁻¹ = M_j⁻¹ G_j``
    ``R_base2gripper, t_base2gripper`` (in)   ``T_tcp_base = B_j⁻¹``
    ``R_base2world, t_base2world`` (out)      ``T_basedrf_base = Y``
    ``R_gripper2cam, t_gripper2cam`` (out)    ``T_tool_tcp = X⁻¹``
    ========================================  ======================================

    Rotations are 3x3, translations (3, 1) in mm.
    """
    R_w2c, t_w2c = _rt_lists(tf.inverse(samples.T_basedrf_tool))
    R_b2g, t_b2g = _rt_lists(tf.inverse(np.asarray(samples.T_base_tcp)))
    return {
        "R_world2cam": R_w2c,
        "t_world2cam": t_w2c,
        "R_base2gripper": R_b2g,
        "t_base2gripper": t_b2g,
    }


def to_opencv_hand_eye(samples: PoseSamples) -> dict[str, list[Array]]:
    """Arguments of ``cv2.calibrateHandEye`` (eye-in-hand form) from our samples.

    OpenCV's eye-in-hand set-up has a camera on the gripper and a target fixed to the base:
    ``T_base_target = T_base_gripper · T_gripper_cam · T_cam_target`` for every pose. Ours,
    from eq. 1: ``Y⁻¹ = T_base_basedrf = B_j · X · A_j⁻¹``, constant, so gripper = TCP,
    cam = tool DRF, target = base DRF (it need not be seen by a camera; the tracker between
    them cancels in ``A_j = G_j⁻¹ M_j``):

    ========================================  ======================================
    OpenCV argument                           ours
    ========================================  ======================================
    ``R_gripper2base, t_gripper2base`` (in)   ``T_base_tcp = B_j``
    ``R_target2cam, t_target2cam``  (in)      ``T_tool_basedrf = A_j⁻¹``
    ``R_cam2gripper, t_cam2gripper`` (out)    ``T_tcp_tool = X``
    ========================================  ======================================
    """
    R_g2b, t_g2b = _rt_lists(np.asarray(samples.T_base_tcp))
    R_t2c, t_t2c = _rt_lists(tf.inverse(samples.T_basedrf_tool))
    return {
        "R_gripper2base": R_g2b,
        "t_gripper2base": t_g2b,
        "R_target2cam": R_t2c,
        "t_target2cam": t_t2c,
    }


def _pose_from_cv(R: ArrayLike, t: ArrayLike, what: str, method: Method) -> Array:
    R_ = np.asarray(R, dtype=np.float64).reshape(3, 3)
    t_ = np.asarray(t, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(R_)) and np.all(np.isfinite(t_))):
        raise DegenerateCalibration(
            f"method {method.value}: OpenCV returned non-finite numbers for {what}; include "
            "movements around at least 2 different rotation axes, or choose another method"
        )
    if tf.rigidity_error(tf.make_pose(R_, t_)) > 1e-3:
        raise DegenerateCalibration(
            f"method {method.value}: OpenCV returned a non-rigid {what}; include movements "
            "around at least 2 different rotation axes, or choose another method"
        )
    return tf.orthonormalize(tf.make_pose(R_, t_))


def solve_closed_form(
    samples: PoseSamples, method: Method | str = Method.SHAH
) -> tuple[Array, Array]:
    """``(T_tcp_tool, T_basedrf_base)`` by one of OpenCV's closed forms.

    No data checks beyond the sample count: :func:`calibrate` checks rigidity and diversity
    first. For the hand-eye methods ``Y`` is the chordal mean (rotation: SVD projection of the
    mean matrix; translation: mean) of ``Y_j = A_j · X⁻¹ · B_j⁻¹``. On noise-free data with
    the diversity :func:`calibrate` requires every method returns the exact ``X``, ``Y`` to
    ~1e-9 mm and ~1e-11 rad (measured; see tests/calibration/test_handeye.py).

    Raises
    ------
    InputError
        Fewer than 3 samples.
    DegenerateCalibration
        OpenCV raised, returned non-finite or non-rigid numbers, or (Tsai) the identity it
        returns when it found too few informative motions.
    """
    m = parse_method(method)
    if samples.n < MIN_SAMPLES:
        raise InputError(f"calibration needs at least {MIN_SAMPLES} pose samples, got {samples.n}")
    cv2 = _cv2()
    fn_name, flag = opencv_method(m)
    try:
        if m.solves_robot_world:
            args = to_opencv_robot_world(samples)
            R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
                args["R_world2cam"],
                args["t_world2cam"],
                args["R_base2gripper"],
                args["t_base2gripper"],
                method=flag,
            )
            Y = _pose_from_cv(R_b2w, t_b2w, "base2world", m)
            X = tf.inverse(_pose_from_cv(R_g2c, t_g2c, "gripper2cam", m))
            return X, Y
        args = to_opencv_hand_eye(samples)
        R_c2g, t_c2g = cv2.calibrateHandEye(
            args["R_gripper2base"],
            args["t_gripper2base"],
            args["R_target2cam"],
            args["t_target2cam"],
            method=flag,
        )
    except cv2.error as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else "error"
        raise DegenerateCalibration(
            f"method {m.value}: OpenCV {fn_name} failed ({first}); include movements around at "
            "least 2 different rotation axes, or choose another method"
        ) from exc
    X = _pose_from_cv(R_c2g, t_c2g, "cam2gripper", m)
    if m is Method.TSAI and np.array_equal(X, np.eye(4)):
        raise DegenerateCalibration(
            "method tsai: OpenCV found not enough informative motions and returned the "
            "identity; include larger rotations about at least 2 different axes"
        )
    B = np.asarray(samples.T_base_tcp)
    Yj = tf.compose(samples.T_basedrf_tool, tf.inverse(X), tf.inverse(B))
    Y = tf.make_pose(tf.project_to_so3(Yj[:, :3, :3].mean(axis=0)), Yj[:, :3, 3].mean(axis=0))
    return X, Y


# ---------------------------------------------------------------------------------------------
# Refinement
# ---------------------------------------------------------------------------------------------


def _perturbed(T0: Array, p: Array) -> Array:
    """``[R0 · Exp(p[:3]), t0 + p[3:]]``: a local chart around ``T0`` (no singularity at pi)."""
    R = T0[:3, :3] @ Rotation.from_rotvec(p[:3]).as_matrix()
    return tf.make_pose(R, T0[:3, 3] + p[3:])


def refine_calibration(
    samples: PoseSamples,
    T_tcp_tool: ArrayLike,
    T_basedrf_base: ArrayLike,
    options: CalibrationOptions | None = None,
) -> tuple[Array, Array, RefinementReport]:
    """Refine ``X`` and ``Y`` by nonlinear least squares over all samples (eq. 1).

    Parameters: for each of ``X``, ``Y`` a rotation vector (rad) of a correction on the right
    of the initial rotation and a translation offset (mm), 12 in all. Residual of sample ``j``
    with the prediction ``P_j = Y B_j X`` and the measurement ``A_j = G_j⁻¹ M_j``:
    ``w · rotvec(R_P^T R_A)`` (``w = options.rotation_weight_mm_per_rad``) and ``t_A - t_P``
    (mm), so a rotation error counts as the displacement it causes ``w`` mm from the DRF.
    ``scipy.optimize.least_squares`` (trust region reflective, ``options.loss``).

    Returns
    -------
    T_tcp_tool, T_basedrf_base : ndarray, shape (4, 4)
    report : RefinementReport
    """
    opts = options or CalibrationOptions()
    X0 = tf.check_rigid(T_tcp_tool, "T_tcp_tool", atol=1e-6)
    Y0 = tf.check_rigid(T_basedrf_base, "T_basedrf_base", atol=1e-6)
    A = samples.T_basedrf_tool
    B = np.asarray(samples.T_base_tcp)
    w = opts.rotation_weight_mm_per_rad

    def residuals(p: Array) -> Array:
        rv, dt = _residual_vectors(A, B, _perturbed(X0, p[:6]), _perturbed(Y0, p[6:]))
        return np.concatenate([w * rv, dt], axis=1).ravel()

    sol = least_squares(
        residuals,
        np.zeros(12),
        method="trf",
        loss=opts.loss,
        f_scale=opts.loss_scale_mm,
        x_scale="jac",
        ftol=1e-12,
        xtol=1e-12,
        gtol=1e-12,
        max_nfev=200,
    )
    X = tf.orthonormalize(_perturbed(X0, sol.x[:6]))
    Y = tf.orthonormalize(_perturbed(Y0, sol.x[6:]))
    return X, Y, RefinementReport(bool(sol.success), int(sol.nfev), str(sol.message))


# ---------------------------------------------------------------------------------------------
# The whole calibration
# ---------------------------------------------------------------------------------------------


def calibrate(
    samples: PoseSamples,
    method: Method | str = Method.SHAH,
    *,
    refine: bool = True,
    options: CalibrationOptions | None = None,
) -> Calibration:
    """Estimate ``X = T_tcp_tool`` and ``Y = T_basedrf_base`` from pose samples (eq. 1).

    1. Checks: at least 3 samples; every pose rigid (re-orthonormalised); the relative robot
       motions rotate at least ``options.min_rotation_deg`` about at least 2 axes at least
       ``options.min_axis_separation_deg`` apart (marginal values go to ``warnings``).
    2. OpenCV closed form ``method`` (:func:`solve_closed_form`).
    3. With ``refine``, :func:`refine_calibration` from the closed form.
    4. Residual check: warn when the RMS exceeds ``options.max_residual_rms_mm`` or
       ``options.max_residual_rms_deg``.

    Raises
    ------
    InputError
        Fewer than 3 samples; an unknown method.
    NotRigidError
        A pose that is not rigid (naming the sample and the pose).
    DegenerateCalibration
        The motions cannot determine the calibration (the message says what to add).
    """
    opts = options or CalibrationOptions()
    m = parse_method(method)
    data = samples.validated(opts.rigid_atol)
    diversity, warnings = _check_diversity(data, opts)
    if m is Method.TSAI:
        _check_tsai(data, opts)
    X, Y = solve_closed_form(data, m)
    mm0, deg0 = calibration_residuals(data, X, Y)
    cf_rms_mm = float(np.sqrt(np.mean(mm0**2)))
    cf_rms_deg = float(np.sqrt(np.mean(deg0**2)))
    if refine:
        X, Y, report = refine_calibration(data, X, Y, opts)
        if not report.success:
            warnings.append(f"refinement did not converge: {report.message}")
    mm, deg = calibration_residuals(data, X, Y)
    res_mm, res_deg = ResidualStats.of(mm), ResidualStats.of(deg)
    if res_mm.rms > opts.max_residual_rms_mm or res_deg.rms > opts.max_residual_rms_deg:
        worst = int(np.argmax(mm / opts.max_residual_rms_mm + deg / opts.max_residual_rms_deg))
        warnings.append(
            f"large residuals: RMS {res_mm.rms:.3g} mm / {res_deg.rms:.3g}° (warn above "
            f"{opts.max_residual_rms_mm:g} mm / {opts.max_residual_rms_deg:g}°), worst "
            f"{data.describe(worst)} with {mm[worst]:.3g} mm / {deg[worst]:.3g}°; check that the "
            "poses are T_base_tcp, T_tracker_tool, T_tracker_basedrf (not their inverses), in mm, "
            "and that the DRFs did not move on their mounts"
        )
    for w in warnings:
        logger.info("calibration warning: %s", w)
    return Calibration(
        T_tcp_tool=X,
        T_basedrf_base=Y,
        method=m,
        refined=refine,
        n_samples=data.n,
        sample_labels=data.labels,
        residual_mm=res_mm,
        residual_deg=res_deg,
        closed_form_rms_mm=cf_rms_mm,
        closed_form_rms_deg=cf_rms_deg,
        warnings=tuple(warnings),
        diversity=diversity,
        rotation_weight_mm_per_rad=opts.rotation_weight_mm_per_rad,
        loss=opts.loss,
        loss_scale_mm=opts.loss_scale_mm,
    )
