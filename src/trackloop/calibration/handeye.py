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

:func:`calibrate` checks the data (count, rigidity, stations and duplicates, motion diversity,
swapped columns, the screw invariant of the translations), runs an OpenCV closed form
(:func:`solve_closed_form`), refines ``X`` and ``Y`` jointly by nonlinear least squares
(:func:`refine_calibration`) and checks the residuals against the size of the motions. Every
threshold is a field of :class:`CalibrationOptions`; data that look wrong in a typical way
(metres, swapped or inverted poses) raise :class:`ImplausibleCalibrationData` unless forced.
:func:`check_pose_pairs` tells whether pose pairs given later are a calibration's own.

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
import re
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Literal, TypeAlias, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from trackloop.errors import InputError, TrackloopError
from trackloop.geometry import transforms as tf
from trackloop.geometry.quat import qmul
from trackloop.validate import number, whole

Array: TypeAlias = NDArray[np.float64]

logger = logging.getLogger(__name__)

__all__ = [
    "MAX_SAMPLES",
    "PAIRS_RESIDUAL_TOL_DEG",
    "PAIRS_RESIDUAL_TOL_MM",
    "Calibration",
    "CalibrationOptions",
    "DegenerateCalibration",
    "ImplausibleCalibrationData",
    "Loss",
    "Method",
    "MotionDiversity",
    "PoseSamples",
    "RefinementReport",
    "ResidualStats",
    "assess_motion_diversity",
    "calibrate",
    "calibration_residuals",
    "check_pose_pairs",
    "find_stations",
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

#: Default cap on the samples of one calibration (:attr:`CalibrationOptions.max_samples`).
#: Measured on one core: 10^5 samples calibrate in a few seconds and well under 1 GB.
MAX_SAMPLES = 100_000

# OpenCV 5.1's Tsai keeps only pose pairs whose relative rotation theta has
# 0.3 < 2 sin(theta/2) < 1.7 (about 17.3 deg to 116.4 deg; opencv PR 24897 for issue 24871) and
# with fewer than two such pairs it logs "Not enough informative motions" and returns the
# identity. Measured here on 5.1.0 by bisection; we refuse before calling it.
_TSAI_MIN_DEG = math.degrees(2.0 * math.asin(0.15))
_TSAI_MAX_DEG = math.degrees(2.0 * math.asin(0.85))

# OpenCV's calibrateHandEye (Tsai, Park, Horaud, Andreff, Daniilidis) loops over all pairs of
# samples: measured on 5.1.0 (one core) 20-67 s at 2,000 samples, ~0.2-0.5 s at 150.
# solve_closed_form refuses more than this; calibrate passes a subset (max_hand_eye_samples).
_HAND_EYE_SOLVER_MAX = 2_000

# Unit ratios the screw check names when the two sides' translations differ by one of them.
_UNIT_RATIOS: tuple[tuple[float, str], ...] = (
    (1000.0, "metres"),
    (25.4, "inches"),
    (10.0, "centimetres"),
)


class DegenerateCalibration(InputError):
    """The pose samples cannot determine ``X`` and ``Y`` (too little or one-axis rotation)."""


class ImplausibleCalibrationData(InputError):
    """The pose samples look wrong in a typical way: one side or both in metres, the ``tcp_``
    and ``tool_`` columns swapped, inverted poses, a DRF that moved, rows out of sync.

    The message names the likely cause. ``calibrate(..., force=True)`` (``trackloop calibrate
    --force``) accepts such data; the message is then kept in :attr:`Calibration.warnings`.
    """


_FORCE_HINT = "if the data are right, force it (calibrate --force, or calibrate(..., force=True))"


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


#: A fingerprint of pose-pair numbers: ``"sha256:"`` and 64 lower-case hex digits.
_FINGERPRINT = re.compile(r"sha256:[0-9a-f]{64}")


def _check_fingerprint(value: object, name: str) -> None:
    if value is not None and not (isinstance(value, str) and _FINGERPRINT.fullmatch(value)):
        raise InputError(
            f'{name}: expected "sha256:" and 64 lower-case hex digits, or none, got {value!r}'
        )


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
    fingerprint : str, optional
        ``"sha256:<64 hex digits>"``, the fingerprint of the numbers of the pose-pair file the
        samples were read from (:func:`~trackloop.calibration.io.read_pose_pairs` sets it;
        :func:`~trackloop.calibration.io.numbers_fingerprint` says what it covers).
        :func:`calibrate` records it in the :class:`Calibration`, and :func:`check_pose_pairs`
        compares it with the pairs given later. ``None`` for samples not read from a file.

    Shapes are checked here; rigidity is checked by :func:`calibrate` (each message names the
    sample and the pose). The arrays are stored read-only.
    """

    T_base_tcp: Array
    T_tracker_tool: Array
    T_tracker_basedrf: Array
    labels: tuple[str, ...] = ()
    fingerprint: str | None = None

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
        _check_fingerprint(self.fingerprint, "fingerprint")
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
        errs = []
        for name in names:  # batched screen; check_rigid below words the message
            arr = getattr(self, name)
            finite = np.isfinite(arr).all(axis=(-1, -2))
            err = tf.rigidity_error(np.where(finite[:, None, None], arr, 0.0))
            bad |= ~finite | (err > rigid_atol)
            errs.append(err)
        for j in map(int, np.flatnonzero(bad)):
            for name in names:
                tf.check_rigid(
                    getattr(self, name)[j], name=f"{self.describe(j)}: {name}", atol=rigid_atol
                )
        clean = []
        for name, err in zip(names, errs, strict=True):
            arr = np.array(getattr(self, name))
            fix = err > 1e-14  # rigid to round-off already: left as it is (saves the SVDs)
            if fix.any():
                arr[fix] = tf.orthonormalize(arr[fix])
            clean.append(arr)
        return PoseSamples(clean[0], clean[1], clean[2], self.labels, self.fingerprint)


# ---------------------------------------------------------------------------------------------
# Options and results
# ---------------------------------------------------------------------------------------------


#: Robust loss of the refinement (``scipy.optimize.least_squares``'s names).
Loss: TypeAlias = Literal["linear", "huber", "soft_l1", "cauchy", "arctan"]

_POSITIVE_FIELDS = (
    "min_rotation_deg",
    "min_axis_separation_deg",
    "max_motion_mismatch_deg",
    "rotation_weight_mm_per_rad",
    "loss_scale_mm",
    "max_residual_rms_mm",
    "max_residual_rms_deg",
    "rigid_atol",
    "station_tol_mm",
    "station_tol_deg",
    "max_screw_mismatch_mm",
    "max_screw_mismatch_fraction",
    "max_residual_fraction",
    "max_base_distance_ratio",
    "fixed_basedrf_mm",
    "fixed_basedrf_deg",
    "min_motion_spread_mm",
    "min_tracker_distance_mm",
)
_COUNT_FIELDS = (
    ("max_samples", MIN_SAMPLES),
    ("max_pairs", 1),
    ("max_closed_form_samples", MIN_SAMPLES),
    ("max_hand_eye_samples", MIN_SAMPLES),
)


@dataclass(frozen=True, slots=True)
class CalibrationOptions:
    """Thresholds of the data checks and settings of the refinement.

    Numbers may be Python or numpy scalars (``np.float32(2.0)``, ``np.int64(5)``); they are
    stored as ``float`` / ``int``. The measurements quoted below are 76 draws of the digital
    twin of the lab (``trackloop simulate-calibration``: KUKA LWR 4+, iiwa 14 or iiwa 7 with
    the paper's kinematic errors; Optotrak or Polaris trackers 0.8-2 m away; 1-100 frames,
    4-40 samples, 8-60° joint spread, every DRF design; see docs/calibration.md and
    tests/calibration/test_data_checks.py).

    Parameters
    ----------
    min_rotation_deg
        A relative robot motion ``B_i⁻¹ B_j`` is informative when it rotates at least this
        much; below it OpenCV's closed forms drift or fail silently (opencv issues 24871,
        17986, 20974). Refused when no motion reaches it.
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
        They are also the floor of the refusal below (motions too small to judge a fraction).
    max_residual_fraction
        Refuse (:class:`ImplausibleCalibrationData`) when the translation residual RMS exceeds
        this fraction of the RMS spread of the TCP positions about their mean, or the rotation
        residual RMS this fraction of the RMS rotation of the TCP about its mean orientation
        (each at least ``max_residual_rms_mm`` / ``max_residual_rms_deg``). A residual is only
        large or small against the motions that produced it: over 76 twin draws good data
        stayed below 1.3 % (translation) and 2.2 % (rotation; 1 frame, 6 samples, 10° spread;
        0.1-0.3 % with 100 frames), inverted robot or tracker poses gave 20-150 %, a DRF moved
        by 3° mid-way 1-10 %. 0.1 (10 %) leaves a margin of about 5 below and 2 above.
    max_screw_mismatch_mm, max_screw_mismatch_fraction
        The screw invariant: a robot motion ``B_i⁻¹ B_j`` and the tracked one ``A_i⁻¹ A_j``
        are conjugate (``A_i⁻¹ A_j = X⁻¹ B_i⁻¹ B_j X``), so their translations along their own
        rotation axes are equal whatever ``X`` and ``Y`` (``t_A · k_A = t_B · k_B``). Over the
        informative pairs (rotating at least ``min_rotation_deg``, at most 170° where the axis
        sign is ill-defined) the RMS difference must stay below the larger of
        ``max_screw_mismatch_mm`` and ``max_screw_mismatch_fraction`` times the RMS of the
        larger side; else refused, naming metres (ratio ~1000), inches or centimetres when the
        two sides differ by that ratio. Good twin data (76 draws): at most 5.5 mm (the worst
        DRF design, 1 frame) and 4.6 % (0.2-0.5 mm with 100 frames); one side in metres ~100 %;
        rows out of sync or mixed units 90-150 %.
    swap_factor, fixed_basedrf_mm, fixed_basedrf_deg
        With a base DRF that stays within ``fixed_basedrf_mm`` / ``fixed_basedrf_deg`` of
        its median pose (a tracker that does not move), data with the ``tcp_`` and ``tool_``
        columns swapped are *exactly* consistent with eq. 1 (``X' = X⁻¹``,
        ``Y' = G⁻¹ Y⁻¹ G⁻¹``); only a physical prior tells. Both DRFs are seen by the same
        tracker, so the tool DRF lies within robot size of the base DRF:
        ``s_tool = median |t(M_j) - t(G_j)|`` is a distance in one frame, while
        ``s_tcp = median |t(B_j) - t(G_j)|`` mixes the base and the tracker frames (about the
        tracker's distance). Refused as swapped when ``s_tcp * swap_factor < s_tool``. Over
        76 twin draws (trackers 0.8-2 m away) ``s_tcp / s_tool`` was 1.37-3.9 on good data
        and 0.26-0.73 swapped: 2 refuses the swaps with the tracker 1.3 m or more away
        (68 of 76) and leaves good data a margin of 1.4 at least (a Vicra 0.8 m away). A base
        DRF that moves more than the gate makes swapped data inconsistent, which the screw and
        residual checks refuse (measured from ~50 mm / 2° of tracker motion).
    max_base_distance_ratio
        The second prior, on the solution, under the same gate: the base DRF is on or near the
        robot base, so ``|t(Y)|`` (base DRF to base) is below ``max_base_distance_ratio``
        times the median distance of the base DRF from the tracker. Swapped columns give
        ``Y' = G⁻¹ Y⁻¹ G⁻¹``, whose translation is of the order of that distance: on the twin
        ``|t(Y)| / |t(G)|`` was 0.11-0.21 on good data and 1.15-1.28 swapped, catching the 8
        swaps the first prior left (tracker 0.8 m away).
    min_motion_spread_mm, min_tracker_distance_mm
        Robot *and* tracker poses in metres (as ROS tools write them) agree with each other,
        so the screw check, which compares the two sides, cannot see them; only the sizes can.
        Refused as metres when the RMS spread of the TCP positions about their mean is below
        ``min_motion_spread_mm`` *and* the median distance of the tool DRF from the tracker
        (``|t(M_j)|``) below ``min_tracker_distance_mm``. A calibration moves the arm hundreds
        of mm: on the twin (144 draws, 4-6 samples, 8-60° of joint spread, three arms) the TCP
        spread was 55-601 mm RMS, 0.055-0.6 in metres; 5 mm is 11 times below the smallest
        and would need an arm spreading 5 m RMS to miss a file in metres. A tracker sees its
        DRFs hundreds to thousands of mm away (the twin: 718-2,272 mm; an optical tracker's
        volume begins about half a metre away, an electromagnetic one's some 50 mm from its
        field generator); 20 mm is 2.5 times below 50 mm and would need a tracker 20 m away
        to miss metres. Both must hold: an arm that only turns the tool about its TCP (a
        spread near 0) is not refused, as its tracker is still far away.
    station_tol_mm, station_tol_deg
        Samples whose robot poses are within both of these of a station's first sample belong
        to that station (one robot pose measured again). Motion diversity and the screw check
        are computed over stations, so repeated measurements neither dominate nor dilute them.
        A robot's repeatability is 0.01-0.1 mm; distinct stations are tens of mm apart.
    max_samples
        Cap on the samples of one calibration, checked first (default :data:`MAX_SAMPLES`).
    max_pairs
        Relative motions (pairs of stations) examined by the diversity and screw checks: all
        pairs while there are at most this many, else this many drawn with a fixed seed (the
        same result on every run); bounds time and memory at any sample count.
    max_closed_form_samples, max_hand_eye_samples
        The closed form gets at most this many samples, evenly spaced over the file (the
        refinement then uses all of them): robot-world methods (Shah, Li; linear in OpenCV,
        ~3-5 s at 10^5) ``max_closed_form_samples``, hand-eye methods (OpenCV loops over all
        pairs: quadratic, 20-67 s at 2,000 samples) ``max_hand_eye_samples``.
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
    max_residual_fraction: float = 0.1
    max_screw_mismatch_mm: float = 5.0
    max_screw_mismatch_fraction: float = 0.25
    swap_factor: float = 2.0
    max_base_distance_ratio: float = 1.0
    fixed_basedrf_mm: float = 100.0
    fixed_basedrf_deg: float = 5.0
    min_motion_spread_mm: float = 5.0
    min_tracker_distance_mm: float = 20.0
    station_tol_mm: float = 1.0
    station_tol_deg: float = 0.5
    max_samples: int = MAX_SAMPLES
    max_pairs: int = 200_000
    max_closed_form_samples: int = 2_000
    max_hand_eye_samples: int = 150

    def __post_init__(self) -> None:
        for name in _POSITIVE_FIELDS:
            object.__setattr__(self, name, number(getattr(self, name), name, positive=True))
        for name, minimum in _COUNT_FIELDS:
            object.__setattr__(self, name, whole(getattr(self, name), name, minimum=minimum))
        if self.min_rotation_deg >= 180.0:
            raise InputError(
                f"min_rotation_deg: expected a number below 180, got {self.min_rotation_deg:g}"
            )
        if self.min_axis_separation_deg > 90.0:
            raise InputError(
                "min_axis_separation_deg: expected at most 90 (axes are lines), got "
                f"{self.min_axis_separation_deg:g}"
            )
        if self.station_tol_deg >= 90.0:
            raise InputError(
                f"station_tol_deg: expected a number below 90, got {self.station_tol_deg:g}"
            )
        factor = number(self.marginal_factor, "marginal_factor")
        if factor < 1.0:
            raise InputError(f"marginal_factor: expected a number >= 1, got {factor:g}")
        object.__setattr__(self, "marginal_factor", factor)
        if self.swap_factor < 1.0:
            raise InputError(f"swap_factor: expected a number >= 1, got {self.swap_factor:g}")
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
    """How much the relative robot motions ``B_i⁻¹ B_j`` between stations rotate.

    Samples are first grouped into *stations* (robot poses equal within
    ``station_tol_mm`` / ``station_tol_deg``: one pose measured again); the pairs are pairs of
    stations, all of them while there are at most ``max_pairs``, else that many drawn with a
    fixed seed. ``n_pairs``: pairs examined; ``max_rotation_deg``: the largest relative
    rotation; ``n_informative_pairs``: pairs rotating at least ``min_rotation_deg``;
    ``axis_separation_deg``: the largest angle between the rotation axes (as lines, 0-90 deg) of
    two informative pairs (exact over the 512 largest rotations, and a farthest-axis search over
    all), 0 with fewer than two; ``max_angle_mismatch_deg``: the largest difference between the
    rotation angle of a robot motion and of the tracked motion ``A_i⁻¹ A_j`` (0 on consistent
    data), between the samples ``mismatch_samples`` (indices); ``n_stations``: the stations
    (``None`` when read from a file written before it was recorded).
    """

    n_pairs: int
    max_rotation_deg: float
    n_informative_pairs: int
    axis_separation_deg: float
    max_angle_mismatch_deg: float
    mismatch_samples: tuple[int, int]
    min_rotation_deg: float
    n_stations: int | None = None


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
    pose_pairs_fingerprint
        :attr:`PoseSamples.fingerprint` of the samples it was made from (``"sha256:..."``);
        ``None`` when they were not read from a file, or for a file written before trackloop
        recorded it. :func:`check_pose_pairs` compares it with pairs given later.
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
    pose_pairs_fingerprint: str | None = None

    def __post_init__(self) -> None:
        _check_fingerprint(self.pose_pairs_fingerprint, "pose_pairs_fingerprint")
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


class _ResidualKernel:
    """The per-sample residuals of eq. 1 for many candidate ``X``, ``Y`` on fixed samples.

    Sample ``j``: the rotation vector (rad) of ``R_P^T R_A`` and ``t_A - t_P`` (mm), with
    ``P = Y B_j X``. Rotations go through unit quaternions (w, x, y, z) computed once, stored
    structure-of-arrays (``(4, n)``), so one evaluation is a few vector operations over the
    samples (~10 ms at 10^5 samples, against ~90 ms through 4x4 products and
    ``Rotation.from_matrix``): the refinement's finite-difference Jacobian evaluates it a few
    hundred times. :meth:`stacked` returns ``(6, n)``: rotation vector over translation.
    """

    def __init__(self, A: Array, B: Array) -> None:
        self.qA = np.ascontiguousarray(_quat(A[:, :3, :3]).T)
        self.qB_conj = np.ascontiguousarray(_qconj(_quat(B[:, :3, :3])).T)
        self.RB = np.ascontiguousarray(np.moveaxis(B[:, :3, :3], 0, -1))  # (3, 3, n)
        self.tB = np.ascontiguousarray(B[:, :3, 3].T)
        self.tA = np.ascontiguousarray(A[:, :3, 3].T)

    def stacked(self, X: Array, Y: Array) -> Array:
        qX, qY = _quat(X[:3, :3]), _quat(Y[:3, :3])
        # R_P^T R_A = R_X^T R_B^T R_Y^T R_A: constants multiply from the left as 4x4 matrices.
        q = _qleft(_qconj(qX)) @ qmul(self.qB_conj, _qleft(_qconj(qY)) @ self.qA)
        t = X[:3, 3]
        RBt = self.RB[:, 0] * t[0] + self.RB[:, 1] * t[1] + self.RB[:, 2] * t[2] + self.tB
        out = np.empty((6, self.tA.shape[1]))
        out[:3] = _qlog_soa(q)
        out[3:] = self.tA - (Y[:3, :3] @ RBt + Y[:3, 3:4])
        return out

    def __call__(self, X: Array, Y: Array) -> tuple[Array, Array]:
        r = self.stacked(X, Y)
        return np.ascontiguousarray(r[:3].T), np.ascontiguousarray(r[3:].T)


def _quat(R: Array) -> Array:
    """Unit quaternions (w, x, y, z), shape (..., 4), of rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    xyzw = np.asarray(Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat(), dtype=np.float64)
    return np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1).reshape(*R.shape[:-2], 4)


def _qconj(q: Array) -> Array:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _qleft(a: Array) -> Array:
    """The 4x4 matrix ``L`` with ``L @ b = a ⊗ b`` for quaternions (w, x, y, z)."""
    w, x, y, z = a
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def _qlog_soa(q: Array) -> Array:
    """Rotation vectors (3, n) (rad, angle in [0, pi]) of unit quaternions (4, n)."""
    w = np.abs(q[0])
    v = q[1:] * np.where(q[0] < 0.0, -1.0, 1.0)
    s = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    # angle / s -> 2 / w as s -> 0 (w -> 1): no division by a vanishing sine.
    small = s <= 1e-12
    scale = 2.0 * np.arctan2(s, w) / np.where(small, 1.0, s)
    scale[small] = 2.0 / w[small]
    return np.asarray(v * scale, dtype=np.float64)


def _residual_vectors(A: Array, B: Array, X: Array, Y: Array) -> tuple[Array, Array]:
    """Rotation vectors (rad) of ``R_P^T R_A`` and ``t_A - t_P`` (mm), with ``P = Y B X``."""
    return _ResidualKernel(A, B)(X, Y)


def calibration_residuals(
    samples: PoseSamples, T_tcp_tool: ArrayLike, T_basedrf_base: ArrayLike
) -> tuple[Array, Array]:
    """Per-sample residuals (mm, deg), shapes (n,), of a calibration on some samples.

    Sample ``j``'s residual is :func:`pose_error` of ``Y · B_j · X`` against ``A_j = G_j⁻¹ M_j``
    (eq. 1); use it to validate a stored calibration on new samples.
    """
    X = np.asarray(T_tcp_tool, dtype=np.float64)
    Y = np.asarray(T_basedrf_base, dtype=np.float64)
    rv, dt = _residual_vectors(samples.T_basedrf_tool, np.asarray(samples.T_base_tcp), X, Y)
    mm = np.linalg.norm(dt, axis=-1)
    deg = np.degrees(np.linalg.norm(rv, axis=-1))
    return np.asarray(mm, dtype=np.float64), np.asarray(deg, dtype=np.float64)


#: Per-sample residuals of a calibration recomputed on its own pose pairs agree with those it
#: records to round-off: the same numbers through the same arithmetic (0 on the twin, from the
#: CSV or the same numbers as JSON; 5e-12 mm after a 15-digit re-save; another machine's last
#: bits). Another recording differs by its noise: on the twin up to 0.0019 mm even at the same
#: stations with 99 of the same 100 frames averaged, 3 mm for another seed.
PAIRS_RESIDUAL_TOL_MM = 1e-6
PAIRS_RESIDUAL_TOL_DEG = 1e-6


def _short(fingerprint: str) -> str:
    return fingerprint[: len("sha256:") + 12] + "…"


def check_pose_pairs(calibration: Calibration, samples: PoseSamples) -> str:
    """Refuse pose pairs that are not those ``calibration`` was made from.

    Pairs from another recording with the same count and labels (the station plan run again,
    another day's file) would be bootstrapped into a wrong uncertainty that looks right (on the
    twin 1.3° instead of 0.015°). In order:

    1. the count and the labels equal ``calibration.n_samples`` and ``sample_labels``;
    2. the fingerprint (:attr:`PoseSamples.fingerprint`, the numbers of the file read) equals
       :attr:`Calibration.pose_pairs_fingerprint`, where both have one;
    3. the calibration's per-sample residuals recomputed on the samples
       (:func:`calibration_residuals`, on the samples validated as :func:`calibrate` does)
       agree with those it records within :data:`PAIRS_RESIDUAL_TOL_MM` /
       :data:`PAIRS_RESIDUAL_TOL_DEG`: round-off on its own pairs, noise-sized on others. This
       also refuses a calibration whose ``X`` or ``Y`` changed after :func:`calibrate`.

    Parameters
    ----------
    calibration : Calibration
    samples : PoseSamples
        The pairs said to be the calibration's own.

    Returns
    -------
    str
        ``""`` when all three were checked; else a note that the fingerprint could not be
        (a calibration file written before trackloop recorded one, or samples not read from a
        file) and the pairs were matched by their residuals alone.

    Raises
    ------
    InputError
        One line naming what differs (count, labels, numbers, residuals) and what to pass.
    """
    n = calibration.n_samples
    if samples.n != n:
        raise InputError(
            f"pose pairs: expected the {n} samples the calibration was made from (same "
            f"labels), got {samples.n} samples"
        )
    labels = tuple(samples.labels)
    if labels != tuple(calibration.sample_labels):
        theirs = tuple(calibration.sample_labels)
        j = next((k for k in range(min(n, len(theirs))) if labels[k] != theirs[k]), 0)
        raise InputError(
            f"pose pairs: expected the {n} samples the calibration was made from (same "
            f"labels), got {samples.n} samples with other labels (sample {j} is "
            f"{labels[j]!r}, the calibration's {theirs[j] if j < len(theirs) else None!r})"
        )
    data = samples.validated()
    mm, deg = calibration_residuals(data, calibration.T_tcp_tool, calibration.T_basedrf_base)
    d_mm = np.abs(mm - np.asarray(calibration.residual_mm.per_sample, dtype=np.float64))
    d_deg = np.abs(deg - np.asarray(calibration.residual_deg.per_sample, dtype=np.float64))
    off = (d_mm > PAIRS_RESIDUAL_TOL_MM) | (d_deg > PAIRS_RESIDUAL_TOL_DEG)
    w = int(np.argmax(np.maximum(d_mm / PAIRS_RESIDUAL_TOL_MM, d_deg / PAIRS_RESIDUAL_TOL_DEG)))
    tol = f"{PAIRS_RESIDUAL_TOL_MM:g} mm / {PAIRS_RESIDUAL_TOL_DEG:g}°"
    residuals = (
        f"the calibration's residuals on them differ from those it records in "
        f"{int(off.sum()):,} of {n:,} samples, by up to {d_mm.max():.3g} mm / "
        f"{d_deg.max():.3g}° ({data.describe(w)}: {mm[w]:.3g} mm / {deg[w]:.3g}° against "
        f"{calibration.residual_mm.per_sample[w]:.3g} mm / "
        f"{calibration.residual_deg.per_sample[w]:.3g}° recorded; its own pairs agree within "
        f"{tol})"
    )
    fp_cal, fp = calibration.pose_pairs_fingerprint, samples.fingerprint
    if fp_cal is not None and fp is not None:
        if fp != fp_cal:
            numbers = (
                f"pose pairs: not those the calibration was made from: the same {n:,} samples "
                f"and labels, but other numbers (fingerprint {_short(fp)}, calibrate recorded "
                f"{_short(fp_cal)})"
            )
            if off.any():
                raise InputError(
                    f"{numbers}, and {residuals}: another recording? pass the pose-pair file "
                    "the calibration was made from"
                )
            raise InputError(
                f"{numbers}, though the calibration's residuals on them agree within {tol}: "
                "the same recording re-saved with other digits, or converted to another "
                "format or layout? pass the very file the calibration was made from, or "
                "calibrate this one again"
            )
        if off.any():
            raise InputError(
                f"pose pairs: the calibration's own (the same fingerprint), but {residuals}: "
                "its T_tcp_tool or T_basedrf_base changed after calibrate (an edited file, an "
                "online refinement)? use the calibration file calibrate wrote"
            )
        return ""
    if off.any():
        raise InputError(
            f"pose pairs: not those the calibration was made from: the same {n:,} samples and "
            f"labels, but {residuals}: another recording? pass the pose-pair file the "
            "calibration was made from"
        )
    if fp_cal is None:
        return (
            "the calibration records no fingerprint of its pose pairs (written before "
            "trackloop recorded one, or made from samples not read from a file): the pairs "
            "were matched by the calibration's residuals alone"
        )
    return (
        "the pose pairs were not read from a file (no fingerprint): they were matched by the "
        "calibration's residuals alone"
    )


# ---------------------------------------------------------------------------------------------
# Stations, duplicates and the relative motions
# ---------------------------------------------------------------------------------------------

# Axis separation is exact among the informative pairs with the largest rotations, up to this
# many (a 512 x 512 table), and searched linearly (farthest axis) over all of them.
_MAX_AXES = 512
# Seed of the draw of station pairs when there are more than max_pairs: the same every run.
_PAIR_SEED = 20140101
# Neighbours asked of the k-d tree at once when grouping stations.
_STATION_K = 8
# Above this relative rotation the sign of the axis (and of t·k) flips with noise near 180°.
_SCREW_MAX_DEG = 170.0


def _rows12(T: Array) -> Array:
    """The top three rows of each pose, flattened: (n, 12), row-major."""
    return np.ascontiguousarray(T[:, :3, :]).reshape(T.shape[0], 12)


def find_stations(
    T_base_tcp: ArrayLike, tol_mm: float = 1.0, tol_deg: float = 0.5
) -> NDArray[np.intp]:
    """The station of every sample: robot poses within ``tol_mm`` and ``tol_deg`` are one.

    A sample joins the station of the first earlier sample (the station's *leader*) whose
    robot pose is within both tolerances of its own, else it starts a station. Stations are
    numbered 0, 1, ... in the order of their first sample. Exact copies are merged first
    (``numpy.unique``); the rest goes through k-d trees on the translation (mm / ``tol_mm``)
    and on translation and rotation (scaled so that each tolerance is one unit), so the cost is
    about linear in the samples (0.5-1.5 s at 10^5, whether all distinct, 25 stations of 4,000,
    pairs, or one TCP point with distinct rotations).

    Parameters
    ----------
    T_base_tcp : array_like, shape (n, 4, 4)
        Robot poses, mm.
    tol_mm, tol_deg : float
        Largest translation (mm) and rotation angle (degrees) between a leader and a sample
        of its station.

    Returns
    -------
    ndarray of intp, shape (n,)
    """
    T = _pose_stack(T_base_tcp, "T_base_tcp")
    tol_mm = number(tol_mm, "tol_mm", positive=True)
    tol_rad = math.radians(number(tol_deg, "tol_deg", positive=True, below=90.0))
    n = T.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.intp)
    uniq, first, inv = np.unique(_rows12(T), axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # unique poses in order of first appearance
    P = uniq[order]
    rank = np.empty(len(order), dtype=np.intp)
    rank[order] = np.arange(len(order))
    t = P[:, [3, 7, 11]]
    R = P[:, [0, 1, 2, 4, 5, 6, 8, 9, 10]]
    chord = 2.0 * math.sqrt(2.0) * math.sin(tol_rad / 2.0)  # |R1 - R2|_F at tol_deg apart
    u = P.shape[0]
    leader = np.arange(u, dtype=np.intp)
    if u > 1:
        # A pose with no other within tol_mm (a 3-d tree: fast) is a station of its own. The
        # tree gets each translation once (k-d trees degrade to n^2 on many equal points).
        tu, t_inv, t_count = np.unique(t, axis=0, return_inverse=True, return_counts=True)
        crowded = t_count > 1
        if tu.shape[0] > 1:
            dist = np.asarray(cKDTree(tu / tol_mm).query(tu / tol_mm, k=2)[0])
            crowded |= dist[:, 1] <= 1.0 + 1e-9
        near = np.flatnonzero(crowded[t_inv.ravel()])
        if near.size > 1:
            # The others in a 7-d tree of translation and quaternion (w >= 0), scaled so that
            # each tolerance is one unit: two poses within both are at most sqrt 2 apart (a
            # superset; the exact test follows). Again, one with nothing that near is alone.
            q = _quat(R[near].reshape(-1, 3, 3))
            q = np.where(q[:, :1] < 0.0, -q, q)
            feat = np.hstack([t[near] / tol_mm, q / (2.0 * math.sin(tol_rad / 4.0))])
            radius = math.sqrt(2.0) * (1.0 + 1e-9)
            tree = cKDTree(feat)
            # The 8 nearest within the radius: the whole neighbourhood when fewer (most poses
            # of a sparse set), else asked again for all of it below.
            dk_, ik_ = tree.query(feat, k=_STATION_K, distance_upper_bound=radius)
            dk, ik = np.asarray(dk_), np.asarray(ik_, dtype=np.intp)
            complete = np.isinf(dk[:, -1])
            assigned = np.isinf(dk[:, 1])
            # The exact test for those neighbours, all at once.
            found = np.isfinite(dk)
            nb = np.where(found, ik, 0)
            tn, Rn = t[near], R[near]
            within = (
                found
                & (np.linalg.norm(tn[nb] - tn[:, None], axis=2) <= tol_mm)
                & (np.linalg.norm(Rn[nb] - Rn[:, None], axis=2) <= chord)
            )
            # Leaders in order, each taking the unassigned poses within both tolerances.
            for a in np.flatnonzero(~assigned):
                if assigned[a]:
                    continue
                if complete[a]:
                    members = nb[a][within[a]]
                else:
                    cand = np.asarray(tree.query_ball_point(feat[a], radius), dtype=np.intp)
                    members = cand[
                        (np.linalg.norm(tn[cand] - tn[a], axis=1) <= tol_mm)
                        & (np.linalg.norm(Rn[cand] - Rn[a], axis=1) <= chord)
                    ]
                members = members[~assigned[members]]
                leader[near[members]] = near[a]
                assigned[members] = True
    per_sample = leader[rank[inv.ravel()]]
    _, station = np.unique(per_sample, return_inverse=True)  # leaders in appearance order
    return np.asarray(station.ravel(), dtype=np.intp)


def _duplicate_rows(samples: PoseSamples) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Samples whose three poses equal an earlier sample's exactly, and that earlier sample."""
    B = _rows12(np.asarray(samples.T_base_tcp))
    _, b_inv, b_count = np.unique(B, axis=0, return_inverse=True, return_counts=True)
    cand = np.flatnonzero(b_count[b_inv.ravel()] > 1)  # only equal robot poses can be copies
    if cand.size == 0:
        return cand, cand
    rows = np.hstack(
        [
            B[cand],
            _rows12(np.asarray(samples.T_tracker_tool)[cand]),
            _rows12(np.asarray(samples.T_tracker_basedrf)[cand]),
        ]
    )
    _, first, inv = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    source = cand[first[inv.ravel()]]
    dup = source != cand
    return cand[dup], source[dup]


def _station_pairs(m: int, max_pairs: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Pairs ``i < j`` of ``m`` stations: all, or ``max_pairs`` drawn with a fixed seed."""
    if m < 2:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    if m * (m - 1) // 2 <= max_pairs:
        i, j = np.triu_indices(m, k=1)
        return i.astype(np.intp), j.astype(np.intp)
    rng = np.random.default_rng(_PAIR_SEED)
    i = rng.integers(0, m, max_pairs)
    j = rng.integers(0, m - 1, max_pairs)
    j = j + (j >= i)  # uniform over j != i
    return np.minimum(i, j).astype(np.intp), np.maximum(i, j).astype(np.intp)


def _relative(T: Array, i: NDArray[np.intp], j: NDArray[np.intp]) -> tuple[Array, Array]:
    """Rotation vectors (rad) and translations (mm) of ``T_i⁻¹ T_j``."""
    Ri = T[i, :3, :3]
    R = np.swapaxes(Ri, -1, -2) @ T[j, :3, :3]
    t = np.einsum("nji,nj->ni", Ri, T[j, :3, 3] - T[i, :3, 3])
    rv = np.asarray(Rotation.from_matrix(R).as_rotvec(), dtype=np.float64).reshape(-1, 3)
    return rv, np.asarray(t, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class _Motions:
    """Relative motions between pairs of stations (their first samples ``i``, ``j``)."""

    n_stations: int
    i: NDArray[np.intp]
    j: NDArray[np.intp]
    rv_b: Array
    t_b: Array
    rv_a: Array
    t_a: Array


def _motions(samples: PoseSamples, tol_mm: float, tol_deg: float, max_pairs: int) -> _Motions:
    B = np.asarray(samples.T_base_tcp)
    station = find_stations(B, tol_mm, tol_deg)
    m = int(station.max()) + 1 if station.size else 0
    first = np.full(m, samples.n, dtype=np.intp)
    np.minimum.at(first, station, np.arange(samples.n, dtype=np.intp))
    si, sj = _station_pairs(m, max_pairs)
    i, j = first[si], first[sj]
    rv_b, t_b = _relative(B, i, j)
    rv_a, t_a = _relative(samples.T_basedrf_tool, i, j)
    return _Motions(m, i, j, rv_b, t_b, rv_a, t_a)


# ---------------------------------------------------------------------------------------------
# Motion diversity
# ---------------------------------------------------------------------------------------------


def _axis_separation_deg(rv: Array) -> float:
    """Largest angle (deg, 0-90) between the axes (as lines) of rotation vectors (k, 3).

    Exact over the ``_MAX_AXES`` largest rotations; over all of them, a farthest-axis search
    (from the largest rotation's axis to the axis farthest from it, three times), linear in
    ``k``. Both are lower bounds of the true largest angle and the search is within a factor
    two of it, so the result never overstates the diversity.
    """
    if rv.shape[0] < 2:
        return 0.0
    ang = np.linalg.norm(rv, axis=-1)
    axes = rv / ang[:, None]
    top = np.argsort(ang)[-_MAX_AXES:]
    c = float(np.abs(axes[top] @ axes[top].T).min())
    ref = axes[int(np.argmax(ang))]
    for _ in range(3):
        cos = np.abs(axes @ ref)
        k = int(np.argmin(cos))
        c = min(c, float(cos[k]))
        ref = axes[k]
    return float(np.degrees(np.arccos(np.clip(c, 0.0, 1.0))))


def _diversity(mo: _Motions, min_rotation_deg: float) -> MotionDiversity:
    if mo.i.size == 0:
        return MotionDiversity(
            0, 0.0, 0, 0.0, 0.0, (0, 0), float(min_rotation_deg), n_stations=mo.n_stations
        )
    ang_b = np.degrees(np.linalg.norm(mo.rv_b, axis=-1))
    ang_a = np.degrees(np.linalg.norm(mo.rv_a, axis=-1))
    mismatch = np.abs(ang_a - ang_b)
    k = int(np.argmax(mismatch))
    informative = ang_b >= min_rotation_deg
    return MotionDiversity(
        n_pairs=int(ang_b.size),
        max_rotation_deg=float(ang_b.max()),
        n_informative_pairs=int(informative.sum()),
        axis_separation_deg=_axis_separation_deg(mo.rv_b[informative]),
        max_angle_mismatch_deg=float(mismatch[k]),
        mismatch_samples=(int(mo.i[k]), int(mo.j[k])),
        min_rotation_deg=float(min_rotation_deg),
        n_stations=mo.n_stations,
    )


def assess_motion_diversity(
    samples: PoseSamples,
    min_rotation_deg: float = 10.0,
    *,
    station_tol_mm: float = 1.0,
    station_tol_deg: float = 0.5,
    max_pairs: int = 200_000,
) -> MotionDiversity:
    """Diagnostics of the relative motions between the stations of the samples.

    The robot's relative motion ``B_i⁻¹ B_j`` and the tracked one ``A_i⁻¹ A_j`` are conjugate
    under eq. 1 (``A_i⁻¹ A_j = X⁻¹ (B_i⁻¹ B_j) X``): same rotation angle, axes related by ``X``.
    ``X`` and ``Y`` are determined when two of these motions rotate about non-parallel axes
    (Tsai and Lenz 1989; OpenCV's documentation of ``calibrateHandEye``). Samples are grouped
    into stations first (:func:`find_stations`; one sample stands for each) and at most
    ``max_pairs`` pairs of stations are examined (see :class:`MotionDiversity`).
    """
    mo = _motions(
        samples, station_tol_mm, station_tol_deg, whole(max_pairs, "max_pairs", minimum=1)
    )
    return _diversity(mo, min_rotation_deg)


def _station_note(d: MotionDiversity, n: int) -> str:
    if d.n_stations is None or d.n_stations == n:
        return ""
    return f" (the {n:,} samples are at {d.n_stations:,} distinct robot poses)"


def _check_diversity(
    samples: PoseSamples, mo: _Motions, options: CalibrationOptions
) -> tuple[MotionDiversity, list[str]]:
    d = _diversity(mo, options.min_rotation_deg)
    advice = "include movements around at least 2 different rotation axes"
    note = _station_note(d, samples.n)
    if d.n_informative_pairs == 0:
        raise DegenerateCalibration(
            f"{advice}; largest relative rotation is {d.max_rotation_deg:.1f}° "
            f"(need at least {options.min_rotation_deg:g}°){note}"
        )
    if d.axis_separation_deg < options.min_axis_separation_deg:
        raise DegenerateCalibration(
            f"{advice}; the {d.n_informative_pairs:,} relative rotations of at least "
            f"{options.min_rotation_deg:g}° are all about one axis (at most "
            f"{d.axis_separation_deg:.1f}° apart, need {options.min_axis_separation_deg:g}°)"
            f"{note}"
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


def _duplicates_warning(samples: PoseSamples) -> str | None:
    dup, src = _duplicate_rows(samples)
    if dup.size == 0:
        return None
    shown = ", ".join(
        f"{samples.describe(int(d))} = {samples.describe(int(s))}"
        for d, s in zip(dup[:3], src[:3], strict=True)
    )
    more = f" and {dup.size - 3:,} more" if dup.size > 3 else ""
    return (
        f"{dup.size:,} duplicated sample(s): all three poses equal an earlier sample's exactly "
        f"({shown}{more}); copied rows? a new measurement at the same robot pose still differs "
        "in the tracker's noise"
    )


# ---------------------------------------------------------------------------------------------
# Plausibility: units, swapped columns, residuals against the motions
# ---------------------------------------------------------------------------------------------


def _rms(v: Array) -> float:
    return float(np.sqrt(np.mean(np.square(v)))) if v.size else 0.0


def _screw_check(mo: _Motions, options: CalibrationOptions) -> str | None:
    """The translation along the rotation axis is invariant under conjugation by ``X``."""
    ang_b = np.linalg.norm(mo.rv_b, axis=-1)
    ang_a = np.linalg.norm(mo.rv_a, axis=-1)
    lo, hi = math.radians(options.min_rotation_deg), math.radians(_SCREW_MAX_DEG)
    use = (ang_b >= lo) & (ang_b <= hi) & (ang_a > 1e-9) & (ang_a <= math.radians(175.0))
    if int(use.sum()) < 2:
        return None
    d_b = np.sum(mo.t_b[use] * mo.rv_b[use], axis=1) / ang_b[use]
    d_a = np.sum(mo.t_a[use] * mo.rv_a[use], axis=1) / ang_a[use]
    e, r_a, r_b = _rms(d_a - d_b), _rms(d_a), _rms(d_b)
    limit = max(options.max_screw_mismatch_mm, options.max_screw_mismatch_fraction * max(r_a, r_b))
    if e <= limit:
        return None
    n = int(use.sum())
    what = (
        f"along the rotation axes of {n:,} relative motions the robot's TCP moves "
        f"{r_b:.3g} mm RMS and the tool DRF {r_a:.3g} mm"
    )
    sbb = float(np.sum(d_b * d_b))
    if sbb > 0.0:
        s = float(np.sum(d_a * d_b)) / sbb
        fits = s > 0.0 and _rms(d_a - s * d_b) <= options.max_screw_mismatch_fraction * r_a
        for ratio, unit in _UNIT_RATIOS if fits else ():
            if abs(math.log(s / ratio)) < math.log(1.25):
                return (
                    f"inconsistent units: robot translations look {ratio:g}× smaller than the "
                    f"tracker's: T_base_tcp in {unit}? (expected mm; {what}, ratio {s:.4g})"
                )
            if abs(math.log(s * ratio)) < math.log(1.25):
                return (
                    f"inconsistent units: tracker translations look {ratio:g}× smaller than "
                    f"the robot's: T_tracker_tool and T_tracker_basedrf in {unit}? (expected "
                    f"mm; {what}, ratio {s:.4g})"
                )
    return (
        "inconsistent translations: a robot motion and the tracked one must translate equally "
        "along their rotation axis whatever X and Y (t_A·k_A = t_B·k_B), but they differ by "
        f"{e:.3g} mm RMS ({what}; refused above {limit:.3g} mm, the larger of "
        f"{options.max_screw_mismatch_mm:g} mm and {options.max_screw_mismatch_fraction:.0%} "
        "of the larger side); likely mixed units between rows, rows out of sync (tracker "
        "samples not taken at their robot poses), a DRF that moved on its mount, or poses "
        "that are not T_base_tcp, T_tracker_tool, T_tracker_basedrf"
    )


def _fixed_base_drf(samples: PoseSamples, options: CalibrationOptions) -> bool:
    """A base DRF is given (not the identity) and stays within the fixed-base-DRF gate: the
    case where swapped ``tcp_`` / ``tool_`` columns are consistent with eq. 1."""
    G = np.asarray(samples.T_tracker_basedrf)
    if np.allclose(G, np.eye(4), rtol=0.0, atol=1e-9):
        return False  # no base DRF: the tracker frame stands for it, nothing to compare with
    tG = G[:, :3, 3]
    moved_mm = float(np.linalg.norm(tG - np.median(tG, axis=0), axis=1).max())
    R_mean = tf.project_to_so3(G[:, :3, :3].mean(axis=0))
    moved_deg = float(
        np.degrees(
            Rotation.from_matrix(np.swapaxes(G[:, :3, :3], -1, -2) @ R_mean).magnitude()
        ).max()
    )
    # A moving tracker makes swapped columns inconsistent: the other checks see it.
    return moved_mm <= options.fixed_basedrf_mm and moved_deg <= options.fixed_basedrf_deg


def _base_distance_check(samples: PoseSamples, Y: Array, options: CalibrationOptions) -> str | None:
    """The second prior, on the solution: the base DRF is nearer the robot base than the
    tracker is to it. Swapped columns give ``Y' = G⁻¹ Y⁻¹ G⁻¹`` (an inverted base DRF
    ``G² Y``), whose translation is of the order of the tracker's distance."""
    if not _fixed_base_drf(samples, options):
        return None
    d = float(np.median(np.linalg.norm(np.asarray(samples.T_tracker_basedrf)[:, :3, 3], axis=1)))
    y = float(np.linalg.norm(Y[:3, 3]))
    if y <= options.max_base_distance_ratio * d:
        return None
    return (
        "tcp_ and tool_ columns look swapped, or T_tracker_basedrf inverted: the solution puts "
        f"the robot base {y:,.0f} mm from the base DRF, farther than the tracker is from it "
        f"({d:,.0f} mm; refused above {options.max_base_distance_ratio:g}× that), but the base "
        "DRF sits on or near the robot base; check that tcp_ / T_base_tcp holds the robot "
        "controller's pose, tool_ / T_tracker_tool the tracker's, and basedrf_ "
        "T_tracker_basedrf (not T_basedrf_tracker)"
    )


def _swap_check(samples: PoseSamples, options: CalibrationOptions) -> str | None:
    """The physical prior that tells swapped ``tcp_`` / ``tool_`` columns (see the options)."""
    if not _fixed_base_drf(samples, options):
        return None
    tG = np.asarray(samples.T_tracker_basedrf)[:, :3, 3]
    s_tool = float(
        np.median(np.linalg.norm(np.asarray(samples.T_tracker_tool)[:, :3, 3] - tG, axis=1))
    )
    s_tcp = float(np.median(np.linalg.norm(np.asarray(samples.T_base_tcp)[:, :3, 3] - tG, axis=1)))
    if s_tcp * options.swap_factor >= s_tool:
        return None
    return (
        "tcp_ and tool_ columns look swapped: the tool DRF and the base DRF are seen by the same "
        "tracker, so T_tracker_tool should lie within robot size of T_tracker_basedrf, but "
        f"T_base_tcp is closer to it (median {s_tcp:,.0f} mm against {s_tool:,.0f} mm for "
        f"T_tracker_tool; refused when more than {options.swap_factor:g}× closer); check that "
        "tcp_ / T_base_tcp holds the robot controller's pose and tool_ / T_tracker_tool the "
        "tracker's"
    )


def _position_spread(T: Array) -> float:
    """RMS distance (mm) of the positions of poses (n, 4, 4) from their mean."""
    t = T[:, :3, 3]
    return _rms(np.linalg.norm(t - t.mean(axis=0), axis=1))


def _metres_check(samples: PoseSamples, options: CalibrationOptions) -> str | None:
    """Robot and tracker poses both in metres: consistent with each other (the screw check
    passes them), but an arm that hardly moves seen by a tracker a few mm away."""
    spread = _position_spread(np.asarray(samples.T_base_tcp))
    if spread >= options.min_motion_spread_mm:
        return None
    t_M = np.asarray(samples.T_tracker_tool)[:, :3, 3]
    distance = float(np.median(np.linalg.norm(t_M, axis=1)))
    if distance >= options.min_tracker_distance_mm:
        return None
    return (
        f"robot and tracker poses both look like metres (a ROS tool?): the TCP positions "
        f"spread {spread:.3g} mm RMS and the tracker sees the tool DRF {distance:.3g} mm away "
        "(median), but a calibration moves the arm hundreds of mm and a tracker sees its DRFs "
        f"hundreds to thousands of mm away (refused below {options.min_motion_spread_mm:g} mm "
        f"and {options.min_tracker_distance_mm:g} mm together); multiply every translation, "
        "robot and tracker, by 1000 (expected mm)"
    )


def _spread(B: Array) -> tuple[float, float]:
    """RMS distance (mm) of the TCP positions from their mean, and RMS angle (deg) of the TCP
    orientations from their chordal mean."""
    mm = _position_spread(B)
    R_mean = tf.project_to_so3(B[:, :3, :3].mean(axis=0))
    ang = Rotation.from_matrix(np.swapaxes(B[:, :3, :3], -1, -2) @ R_mean).magnitude()
    return mm, math.degrees(_rms(np.asarray(ang, dtype=np.float64)))


def _residual_check(
    samples: PoseSamples, mm: Array, deg: Array, options: CalibrationOptions
) -> str | None:
    spread_mm, spread_deg = _spread(np.asarray(samples.T_base_tcp))
    f = options.max_residual_fraction
    lim_mm = max(options.max_residual_rms_mm, f * spread_mm)
    lim_deg = max(options.max_residual_rms_deg, f * spread_deg)
    rms_mm, rms_deg = _rms(mm), _rms(deg)
    if rms_mm <= lim_mm and rms_deg <= lim_deg:
        return None
    worst = int(np.argmax(mm / lim_mm + deg / lim_deg))
    return (
        f"residuals too large for the motions: RMS {rms_mm:.3g} mm / {rms_deg:.3g}° against a "
        f"TCP spread of {spread_mm:.3g} mm / {spread_deg:.3g}° RMS (refused above {f:.0%} of "
        f"it, and above {options.max_residual_rms_mm:g} mm / {options.max_residual_rms_deg:g}°"
        f"), worst {samples.describe(worst)} with {mm[worst]:.3g} mm / {deg[worst]:.3g}°; likely "
        "inverted poses (T_tcp_base instead of T_base_tcp, T_tool_tracker instead of "
        "T_tracker_tool), a DRF that moved on its mount, or rows out of sync"
    )


def _check_tsai(samples: PoseSamples, options: CalibrationOptions) -> None:
    i, j = np.triu_indices(samples.n, k=1)
    rv, _ = _relative(np.asarray(samples.T_base_tcp), i.astype(np.intp), j.astype(np.intp))
    ang = np.degrees(np.linalg.norm(rv, axis=-1))
    usable = (ang > _TSAI_MIN_DEG) & (ang < _TSAI_MAX_DEG)
    if _axis_separation_deg(rv[usable]) < options.min_axis_separation_deg:
        raise DegenerateCalibration(
            "include movements around at least 2 different rotation axes; method tsai "
            f"(OpenCV) uses only relative rotations between {_TSAI_MIN_DEG:.1f}° and "
            f"{_TSAI_MAX_DEG:.1f}° and {int(usable.sum()):,} of {ang.size:,} pairs qualify "
            "without two axes at least "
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

    OpenCV's hand-eye methods (Tsai, Park, Horaud, Andreff, Daniilidis) loop over all pairs
    of samples, so their time grows with the square of the count (20-67 s at 2,000 samples on
    one core); they are refused above 2,000 samples (:func:`calibrate` passes them at most
    ``CalibrationOptions.max_hand_eye_samples``). Shah and Li are linear (3-5 s at 10^5).

    Raises
    ------
    InputError
        Fewer than 3 samples; more than 2,000 for a hand-eye method.
    DegenerateCalibration
        OpenCV raised, returned non-finite or non-rigid numbers, or (Tsai) the identity it
        returns when it found too few informative motions.
    """
    m = parse_method(method)
    if samples.n < MIN_SAMPLES:
        raise InputError(f"calibration needs at least {MIN_SAMPLES} pose samples, got {samples.n}")
    if not m.solves_robot_world and samples.n > _HAND_EYE_SOLVER_MAX:
        raise InputError(
            f"method {m.value}: OpenCV's calibrateHandEye loops over all pairs of samples (time "
            f"grows with their square: ~20 s at {_HAND_EYE_SOLVER_MAX:,}); pass at most "
            f"{_HAND_EYE_SOLVER_MAX:,} samples, got {samples.n:,} (calibrate() passes a subset), "
            "or use method shah or li"
        )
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
    ``scipy.optimize.least_squares``: Levenberg-Marquardt for the linear loss, trust region
    reflective with ``options.loss`` otherwise (linear in the samples: ~2 s at 10^5).

    Returns
    -------
    T_tcp_tool, T_basedrf_base : ndarray, shape (4, 4)
    report : RefinementReport
    """
    opts = options or CalibrationOptions()
    X0 = tf.check_rigid(T_tcp_tool, "T_tcp_tool", atol=1e-6)
    Y0 = tf.check_rigid(T_basedrf_base, "T_basedrf_base", atol=1e-6)
    kernel = _ResidualKernel(samples.T_basedrf_tool, np.asarray(samples.T_base_tcp))
    w = opts.rotation_weight_mm_per_rad

    scale = np.array([w, w, w, 1.0, 1.0, 1.0])[:, None]

    def residuals(p: Array) -> Array:
        return (kernel.stacked(_perturbed(X0, p[:6]), _perturbed(Y0, p[6:])) * scale).ravel()

    if opts.loss == "linear":
        # MINPACK's Levenberg-Marquardt: a QR of the (6n, 12) Jacobian per step, about half
        # the time of trf's SVD at 10^5 samples (2 s against 5 s); it counts the 12
        # evaluations of each finite-difference Jacobian in max_nfev.
        sol = least_squares(
            residuals,
            np.zeros(12),
            method="lm",
            x_scale="jac",
            ftol=1e-12,
            xtol=1e-12,
            gtol=1e-12,
            max_nfev=200 * 13,
        )
    else:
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


def _closed_form_subset(
    samples: PoseSamples, method: Method, options: CalibrationOptions
) -> PoseSamples:
    """At most ``max_closed_form_samples`` (robot-world) or ``max_hand_eye_samples`` (hand-eye)
    samples, evenly spaced over the file; all of them when there are not more."""
    cap = (
        options.max_closed_form_samples
        if method.solves_robot_world
        else min(options.max_hand_eye_samples, _HAND_EYE_SOLVER_MAX)
    )
    if samples.n <= cap:
        return samples
    idx = np.unique(np.linspace(0, samples.n - 1, cap).round().astype(np.intp))
    return PoseSamples(
        np.asarray(samples.T_base_tcp)[idx],
        np.asarray(samples.T_tracker_tool)[idx],
        np.asarray(samples.T_tracker_basedrf)[idx],
        tuple(samples.labels[k] for k in idx),
    )


def calibrate(
    samples: PoseSamples,
    method: Method | str = Method.SHAH,
    *,
    refine: bool = True,
    options: CalibrationOptions | None = None,
    force: bool = False,
) -> Calibration:
    """Estimate ``X = T_tcp_tool`` and ``Y = T_basedrf_base`` from pose samples (eq. 1).

    1. Checks: at most ``options.max_samples`` and at least 3 samples; every pose rigid
       (re-orthonormalised); duplicated rows (a warning). Samples are grouped into stations
       (:func:`find_stations`); the relative robot motions between stations must rotate at
       least ``options.min_rotation_deg`` about at least 2 axes at least
       ``options.min_axis_separation_deg`` apart (marginal values go to ``warnings``).
    2. Plausibility (:class:`ImplausibleCalibrationData` unless ``force``): both sides in
       metres (an arm that hardly moves, a tracker a few mm from its DRF), swapped ``tcp_`` /
       ``tool_`` columns (with a fixed base DRF), and the screw invariant of the translations
       (one side in metres, mixed units, rows out of sync).
    3. OpenCV closed form ``method`` (:func:`solve_closed_form`) on at most
       ``options.max_closed_form_samples`` / ``max_hand_eye_samples`` samples.
    4. With ``refine``, :func:`refine_calibration` over all samples from the closed form.
    5. Residuals: refused (unless ``force``) when their RMS exceeds
       ``options.max_residual_fraction`` of the motions' spread (inverted poses, a moved DRF);
       a warning above ``options.max_residual_rms_mm`` / ``max_residual_rms_deg``.

    Parameters
    ----------
    samples : PoseSamples
    method : Method or str
        The closed form (default Shah).
    refine : bool
        Refine by least squares after the closed form (default True).
    options : CalibrationOptions, optional
        Thresholds and settings (defaults: ``CalibrationOptions()``).
    force : bool
        Accept data that the plausibility checks refuse; their messages are kept in
        :attr:`Calibration.warnings` (``"forced: ..."``). Degenerate motions are never accepted.

    Raises
    ------
    InputError
        Fewer than 3 or more than ``options.max_samples`` samples; an unknown method.
    NotRigidError
        A pose that is not rigid (naming the sample and the pose).
    DegenerateCalibration
        The motions cannot determine the calibration (the message says what to add).
    ImplausibleCalibrationData
        The data look wrong in a typical way (the message names the likely cause).

    The samples' :attr:`~PoseSamples.fingerprint` (set when they were read from a file) is
    kept as :attr:`Calibration.pose_pairs_fingerprint`.
    """
    opts = options or CalibrationOptions()
    m = parse_method(method)
    if samples.n > opts.max_samples:
        raise InputError(
            f"calibration: at most {opts.max_samples:,} samples (a documented cap, "
            f"CalibrationOptions.max_samples; 10^5 take a few seconds), got {samples.n:,}: "
            "calibrate a subset, or raise the cap"
        )
    data = samples.validated(opts.rigid_atol)
    warnings: list[str] = []
    dup = _duplicates_warning(data)
    if dup is not None:
        warnings.append(dup)
    mo = _motions(data, opts.station_tol_mm, opts.station_tol_deg, opts.max_pairs)
    diversity, div_warnings = _check_diversity(data, mo, opts)
    warnings += div_warnings

    def implausible(message: str | None) -> None:
        if message is None:
            return
        if not force:
            raise ImplausibleCalibrationData(f"{message}; {_FORCE_HINT}")
        warnings.append(f"forced: {message}")

    implausible(_metres_check(data, opts))
    implausible(_swap_check(data, opts))
    implausible(_screw_check(mo, opts))
    first = _closed_form_subset(data, m, opts)
    if m is Method.TSAI:
        _check_tsai(first, opts)
    X, Y = solve_closed_form(first, m)
    mm0, deg0 = calibration_residuals(data, X, Y)
    cf_rms_mm = float(np.sqrt(np.mean(mm0**2)))
    cf_rms_deg = float(np.sqrt(np.mean(deg0**2)))
    if refine:
        X, Y, report = refine_calibration(data, X, Y, opts)
        if not report.success:
            warnings.append(f"refinement did not converge: {report.message}")
    mm, deg = calibration_residuals(data, X, Y)
    res_mm, res_deg = ResidualStats.of(mm), ResidualStats.of(deg)
    implausible(_residual_check(data, mm, deg, opts))
    implausible(_base_distance_check(data, Y, opts))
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
        pose_pairs_fingerprint=samples.fingerprint,
    )
