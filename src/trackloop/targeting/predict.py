"""Predict, before the loop runs, whether it converges, in how many moves, and how accurately.

The loop of Comparetti et al. (IJARS 2014, eqs. 2-6) corrects the residual ``R_j = M_j⁻¹ Tg``
through the estimated hand-eye ``X*``: ``C*_j = (X* R_j X*⁻¹)^k`` (gain ``k``, eq. 5 and
:func:`trackloop.targeting.law.correction`) and ``B_{j+1} = B_j C*_j`` (eq. 6). Everything the
loop does follows from three things: the initial residual ``R_0``, the calibration error and
the gain. This module turns them into a prediction, by closed form where the law is exactly or
nearly linear and by a short run of :func:`trackloop.studies.engine.run_batch` elsewhere, and
adds what tracker noise does to the stop decision and to the true final error.

Frames and the error
--------------------
``N`` is the paper's calibration error, ``X* = N⁻¹ X`` (eq. 2 of the paper). The loop only
sees it in the tool frame, ``E = X⁻¹ N X = X*⁻¹ X`` (the pose whose translation and angle are
``pose_error(X*, X)``); in the paper's simulation ``X = I`` and ``E = N``. Write
``E = (R_E, t_E)``, ``φ`` its rotation angle and ``n`` its axis, ``R_j = (Q_j, t_j)`` and
``ω_j`` the rotation vector of ``Q_j``.

The exact recursion
-------------------
With ``M_j = B_j X`` (eq. 8 with ``G = Y = I``), ``R_{j+1} = X⁻¹ C*_j⁻¹ X R_j``. With ``X = I``
(or any ``X`` when ``k = 1``, where the power is the identity and conjugation cancels),
``X* R_j X*⁻¹ = E⁻¹ R_j E`` has rotation vector ``R_Eᵀ ω_j`` and translation
``R_Eᵀ (t_j + (Q_j - I) t_E)``; the gain scales both (:func:`trackloop.geometry.transforms.power`),
so::

    Q_{j+1} = R_Eᵀ exp(-k ω_j) R_E Q_j
    t_{j+1} = R_Eᵀ exp(-k ω_j) [ (R_E - k I) t_j - k (Q_j - I) t_E ]

(checked to round-off against one move of the law in ``tests/targeting/test_predict.py``).
Hence

1. ``|t_{j+1}| = |(R_E - k I) t_j - k (Q_j - I) t_E|`` exactly: the rotation of the residual
   only turns the translation, it never changes its length.
2. In the plane perpendicular to ``n``, ``R_E - k I`` is multiplication by ``e^{iφ} - k``, of
   modulus ``ρ = |1 - k e^{iφ}| = sqrt(1 - 2k cos φ + k²)``; along ``n`` it is ``1 - k``. For
   ``k = 1``, ``ρ = 2 sin(φ/2)`` (docs/model-notes.md) and the axial part vanishes at once.
   ``ρ ≥ |1 - k|`` always (``cos φ ≤ 1``): the perpendicular part is the slow one, and a
   translation residual converges from every start iff ``ρ < 1``, i.e. ``cos φ > k/2``
   (``φ < 60°`` at ``k = 1``).
3. Once the residual is a pure translation (``Q_j = I``), it stays one and the recursion is
   *linear and exact*: ``t_{j+1} = (I - k R_Eᵀ) t_j``, so
   ``|t_{j+m}|² = (1 - k)^{2m} |t_j,∥|² + ρ^{2m} |t_j,⊥|²``. With ``k = 1`` a rotation that
   commutes with ``R_E`` (about ``n``: every rotation of the paper's grid) is removed by the
   first move (``Q_1 = R_Eᵀ Q_0ᵀ R_E Q_0 = I``), so the whole run is exact from move 1 on.

The linearised law
------------------
For a small residual rotation, ``exp(-k ω_j) ≈ I`` in the translation and
``(Q_j - I) t_E ≈ ω_j × t_E``; the rotation recursion linearises (first order of the
Baker-Campbell-Hausdorff series) to ``ω_{j+1} = (I - k R_Eᵀ) ω_j``. The state ``(ω, t)`` then
follows the linear map ``L``::

    ω_{j+1} = M ω_j,     t_{j+1} = M t_j + k R_Eᵀ (t_E × ω_j),     M = I - k R_Eᵀ,

whose modes contract by ``1 - k`` along ``n`` and by ``ρ`` in the plane (the rotation and the
translation alike). The prediction evaluates ``R_0`` and ``R_1`` exactly (one application of
the law in closed form) and ``R_j = L^{j-1} (ω_1, t_1)`` of this map for ``j ≥ 2``; the move
count is the first ``j`` at which :meth:`~trackloop.targeting.stopping.StopRule.decide` stops
(converged, diverged or the cap), the same rule as the loop and the engine.

What the linearisation leaves out is the turn ``exp(-k ω_j)`` of the translation at each move,
which moves length between the fast and the slow modes. Summed over the run it is at most
``μ = k θ_1 / (1 - ρ)`` (rad; ``θ_1`` the rotation angle of ``R_1``, which then contracts by
at most ``ρ`` per move). The regimes of a trial are therefore:

``exact``
    ``R_1`` is a pure translation (``θ_1 ≤`` :data:`EXACT_ROTATION_RAD`), or the loop stops at
    move 0 or 1: the closed form is the law.
``linear``
    ``ρ < 1`` and ``μ ≤`` :data:`LINEAR_MAX_MIXING_RAD` (1 rad). Measured with
    :func:`validate_random` on 600,000 random trials (``φ`` 0-60°, ``R_0`` rotations 0-60°
    about random axes and translations 0-150 mm, ``|t_E|`` up to 5 mm, gains 0.5-1.5, three
    stop rules): every one of the 364,298 exact or linear trials was within ±1 move of the
    engine, against 75 % of the 235,702 nonlinear ones (49 % where ``μ`` > 3 rad).
``nonlinear``
    everything else, including ``ρ ≥ 1`` with a rotation left (the linear model grows without
    bound, the rotation of the law cannot): :func:`predict` runs the engine.

Tracker noise
-------------
The loop stops on a *measured* residual: ``M̃_j = M_j E_j`` with ``E_j`` a rotation vector and a
translation drawn from isotropic normal distributions (``sigma_rad``, ``sigma_mm`` per axis;
the 3D RMS is ``√3 σ``), independently at each measurement. The correction is computed from the
noisy residual, so in the linear regime the true residual becomes the autoregressive process
``r_{j+1} = M r_j - k R_Eᵀ e_j``, and the loop stops at the first ``j`` with
``|r_j + e_j|`` under both thresholds. The true error at that moment has no simple law (it is
the process conditioned on a noisy crossing), so :func:`predict` draws it by a seeded Monte
Carlo of the exact law with noisy measurements (:func:`noise_monte_carlo`): the fraction of
runs that converge, their moves, the true final error and how often it is itself within the
thresholds. The target pose's own measurement error is a fixed offset the loop cannot see: it
adds to these figures and is not modelled.

>>> import math
>>> import numpy as np
>>> p = predict(
...     CalibrationError.pose(tf.pose_from_rotvec([0.0, 0.0, math.radians(30.0)], [0, 0, 0])),
...     InitialResidual.pose(tf.make_pose(np.eye(3), [100.0, 0.0, 0.0])),
... )
>>> p.method, p.converges, p.moves.max
('closed-form', True, 8)
>>> ks = [k for k in range(1, 101) if (2 * math.sin(math.radians(15.0))) ** k * 100.0 < 0.8]
>>> ks[0]
8
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from trackloop.errors import InputError
from trackloop.geometry import quat
from trackloop.geometry import transforms as tf
from trackloop.geometry.algebra import QUAT
from trackloop.targeting import law
from trackloop.targeting.stopping import Decision, StopRule
from trackloop.validate import number, whole

if TYPE_CHECKING:
    from trackloop.calibration.handeye import Calibration, PoseSamples
    from trackloop.studies.config import StudyConfig
    from trackloop.studies.engine import BatchResult
    from trackloop.studies.study import StudyResult

Array = NDArray[np.float64]
Regime = Literal["exact", "linear", "nonlinear"]
REGIMES: tuple[Regime, ...] = get_args(Regime)
Method = Literal["closed-form", "simulation"]

#: Below this rotation angle (rad) ``R_1`` counts as a pure translation: the rotation of a
#: commuting residual after the first move is round-off (~1e-16), a real one is far larger.
EXACT_ROTATION_RAD = 1e-12
#: Largest summed turn ``μ = k θ_1 / (1 - ρ)`` (rad) of the linear regime; see the module
#: docstring for the measurement behind it (every trial within ±1 move up to 1 rad).
LINEAR_MAX_MIXING_RAD = 1.0
#: Random configurations (axes, directions) drawn where a direction is unknown.
DEFAULT_SAMPLES = 256
#: Noisy runs of the Monte Carlo of the final accuracy.
DEFAULT_NOISE_RUNS = 2000
#: Bootstrap resamples of a calibration's pose pairs.
DEFAULT_BOOTSTRAP = 200
#: Documented caps, checked before any work (each is far above what a prediction needs).
MAX_SAMPLES = 100_000
MAX_NOISE_RUNS = 100_000
MAX_BOOTSTRAP = 10_000
#: Most configurations evaluated at once (bootstrap resamples x directions): about 0.2 s of
#: closed form, a few seconds of engine.
MAX_CONFIGURATIONS = 200_000


# ---------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------


def _pose_stack(value: ArrayLike, name: str) -> Array:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or a.shape[1:] != (4, 4) or a.shape[0] == 0:
        raise InputError(f"{name}: expected a 4x4 pose or a stack (n, 4, 4), got shape {a.shape}")
    return tf.check_rigid(a, name=name, atol=1e-6)


@dataclass(frozen=True, eq=False)
class CalibrationError:
    """The calibration error, as the loop sees it: ``E = X*⁻¹ X`` in the tool frame.

    Build it with :meth:`pose` (the paper's ``N`` under its model ``X = I``), :meth:`estimate`
    (an estimate and the truth), :meth:`bound` (an angle and a translation, axis unknown) or
    :meth:`samples` (several possible errors, e.g. bootstrap resamples).
    """

    T_error: Array | None  # (k, 4, 4) E per possible error; None for a bound
    angle_rad: float | None = None
    translation_mm: float | None = None
    T_tcp_tool: Array | None = None  # the hand-eye X (its lever matters for a gain != 1)
    label: str = "pose"

    @property
    def is_bound(self) -> bool:
        return self.T_error is None

    @staticmethod
    def pose(T_error: ArrayLike) -> CalibrationError:
        """The paper's ``N`` with ``X = I`` (``X* = N⁻¹``, eq. 8), shape (4, 4)."""
        return CalibrationError(_pose_stack(T_error, "calibration error N")[:1])

    @staticmethod
    def estimate(T_tcp_tool_est: ArrayLike, T_tcp_tool: ArrayLike) -> CalibrationError:
        """The error of the estimate ``X*`` of the true ``X`` (both ``T_tcp_tool``, (4, 4))."""
        Xe = _pose_stack(T_tcp_tool_est, "T_tcp_tool_est")[0]
        X = _pose_stack(T_tcp_tool, "T_tcp_tool")[0]
        return CalibrationError(tf.compose(tf.inverse(Xe), X)[None], T_tcp_tool=X)

    @staticmethod
    def samples(
        T_error: ArrayLike, T_tcp_tool: ArrayLike | None = None, label: str = "samples"
    ) -> CalibrationError:
        """Several possible errors ``E`` (k, 4, 4), one configuration group each."""
        X = None if T_tcp_tool is None else _pose_stack(T_tcp_tool, "T_tcp_tool")[0]
        return CalibrationError(
            _pose_stack(T_error, "calibration error"), T_tcp_tool=X, label=label
        )

    @staticmethod
    def bound(angle_rad: float, translation_mm: float = 0.0) -> CalibrationError:
        """An error of ``angle_rad`` and ``translation_mm`` (``pose_error(X*, X)``), axis and
        direction unknown. It is evaluated at the bound: ``ρ`` grows with the angle, so that is
        the worst case of every smaller error."""
        a = number(angle_rad, "calibration error angle_rad", non_negative=True, below=math.pi)
        t = number(translation_mm, "calibration error translation_mm", non_negative=True)
        return CalibrationError(None, a, t, label="bound")

    def describe(self) -> dict[str, Any]:
        """JSON-ready description (degrees and mm)."""
        if self.T_error is None:
            assert self.angle_rad is not None and self.translation_mm is not None
            return {
                "kind": "bound",
                "angle_deg": math.degrees(self.angle_rad),
                "translation_mm": self.translation_mm,
            }
        ang = tf.rotation_angle_deg(self.T_error)
        mm = tf.translation_norm(self.T_error)
        return {
            "kind": self.label,
            "angle_deg": float(np.max(ang)),
            "translation_mm": float(np.max(mm)),
        }


@dataclass(frozen=True, eq=False)
class InitialResidual:
    """The residual ``R_0 = M_0⁻¹ Tg`` before the first move, or only its size.

    :meth:`pose` / :meth:`from_poses`: known (directions included); :meth:`offset`: a
    translation of ``mm`` and a rotation of ``rad`` in unknown directions.
    """

    R0: Array | None
    offset_mm: float | None = None
    offset_rad: float | None = None

    @property
    def is_offset(self) -> bool:
        return self.R0 is None

    @staticmethod
    def pose(R0: ArrayLike) -> InitialResidual:
        """``R_0`` (4, 4), in the tool frame."""
        return InitialResidual(_pose_stack(R0, "initial residual R_0")[0])

    @staticmethod
    def from_poses(T_tracker_tool: ArrayLike, T_tracker_target: ArrayLike) -> InitialResidual:
        """``R_0 = M_0⁻¹ Tg`` from the tool and target as the tracker sees them (eq. 2)."""
        M0 = _pose_stack(T_tracker_tool, "start pose T_tracker_tool")[0]
        Tg = _pose_stack(T_tracker_target, "target pose T_tracker_target")[0]
        return InitialResidual(law.residual(M0, Tg))

    @staticmethod
    def offset(mm: float, rad: float = 0.0) -> InitialResidual:
        """A start ``mm`` away from the target and turned ``rad`` from it, directions unknown."""
        t = number(mm, "initial offset mm", non_negative=True)
        r = number(rad, "initial offset rad", non_negative=True, below=math.pi)
        return InitialResidual(None, t, r)

    def describe(self) -> dict[str, Any]:
        if self.R0 is None:
            assert self.offset_mm is not None and self.offset_rad is not None
            return {
                "kind": "offset",
                "translation_mm": self.offset_mm,
                "rotation_deg": math.degrees(self.offset_rad),
            }
        return {
            "kind": "pose",
            "translation_mm": float(tf.translation_norm(self.R0)),
            "rotation_deg": float(tf.rotation_angle_deg(self.R0)),
        }


@dataclass(frozen=True, slots=True)
class TrackerNoise:
    """Noise of one tool measurement after averaging: standard deviation per axis of its
    translation (mm) and of its rotation vector (rad). Zero: a noise-free tracker."""

    sigma_mm: float = 0.0
    sigma_rad: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "sigma_mm", number(self.sigma_mm, "noise sigma_mm", non_negative=True)
        )
        object.__setattr__(
            self, "sigma_rad", number(self.sigma_rad, "noise sigma_rad", non_negative=True)
        )

    @property
    def is_zero(self) -> bool:
        return self.sigma_mm == 0.0 and self.sigma_rad == 0.0


# ---------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Quantiles:
    """5th, 50th and 95th percentiles and maximum of a sample (``None``: beyond the cap or
    empty)."""

    p5: float | None
    median: float | None
    p95: float | None
    max: float | None

    @staticmethod
    def of(values: ArrayLike, integer: bool = False) -> Quantiles:
        """Empirical quantiles (``inverted_cdf``: always a value of the sample, an ``int`` with
        ``integer``); ``inf`` (a configuration that does not converge) and NaN give ``None``."""
        v = np.asarray(values, dtype=np.float64).ravel()
        if v.size == 0:
            return Quantiles(None, None, None, None)
        v = np.where(np.isnan(v), np.inf, v)
        q = np.quantile(v, [0.05, 0.5, 0.95, 1.0], method="inverted_cdf")
        out: list[float | None] = [
            (int(x) if integer else float(x)) if math.isfinite(x) else None for x in q
        ]
        return Quantiles(out[0], out[1], out[2], out[3])

    def as_dict(self) -> dict[str, float | None]:
        return {"p5": self.p5, "median": self.median, "p95": self.p95, "max": self.max}


@dataclass(frozen=True, slots=True)
class Trials:
    """Per configuration: how the loop stops, after how many moves, its final residual, the
    regime (index into :data:`REGIMES`), the mixing ``μ`` (rad) and the contraction ``ρ``."""

    stop: NDArray[np.int8]
    moves: NDArray[np.int32]
    final_mm: Array
    final_rad: Array
    regime: NDArray[np.int8]
    mixing_rad: Array
    contraction: Array

    @property
    def n(self) -> int:
        return int(self.stop.shape[0])

    @property
    def converged(self) -> NDArray[np.bool_]:
        return np.asarray(self.stop == Decision.CONVERGED)

    def regime_counts(self) -> dict[str, int]:
        return {r: int(np.count_nonzero(self.regime == i)) for i, r in enumerate(REGIMES)}


@dataclass(frozen=True, slots=True)
class NoiseSummary:
    """What tracker noise does (seeded Monte Carlo of the exact law, :func:`noise_monte_carlo`).

    ``true_mm`` / ``true_deg``: the true residual when the loop stopped (converged runs);
    ``within_tolerance_fraction``: of the converged runs, those whose true residual is itself
    under both thresholds."""

    sigma_mm: float
    sigma_deg: float
    runs: int
    converged_fraction: float
    moves: Quantiles
    true_mm: Quantiles
    true_deg: Quantiles
    within_tolerance_fraction: float | None

    def as_dict(self) -> dict[str, Any]:
        return {
            "sigma_mm": self.sigma_mm,
            "sigma_deg": self.sigma_deg,
            "runs": self.runs,
            "converged_fraction": self.converged_fraction,
            "moves": self.moves.as_dict(),
            "true_mm": self.true_mm.as_dict(),
            "true_deg": self.true_deg.as_dict(),
            "within_tolerance_fraction": self.within_tolerance_fraction,
        }


@dataclass(frozen=True, slots=True)
class BootstrapSummary:
    """The spread of the prediction over the calibration's own uncertainty.

    Per resample ``b`` the error ``E_b = X_b⁻¹ X̂`` (resample estimate against the full one);
    ``moves`` are quantiles over resamples of each resample's worst case, and
    ``converged_fraction`` the fraction of resamples whose every configuration converges."""

    resamples: int
    failed: int
    error_deg: Quantiles
    error_mm: Quantiles
    converged_fraction: float
    moves: Quantiles

    def as_dict(self) -> dict[str, Any]:
        return {
            "resamples": self.resamples,
            "failed": self.failed,
            "error_deg": self.error_deg.as_dict(),
            "error_mm": self.error_mm.as_dict(),
            "converged_fraction": self.converged_fraction,
            "moves": self.moves.as_dict(),
        }


#: Keys of :meth:`Prediction.as_dict`, in order (``trackloop predict --json`` adds its own;
#: docs/predict.md documents each). A test fails if they change without it.
PREDICTION_KEYS = (
    "method",
    "strategy",
    "gain",
    "configurations",
    "regimes",
    "converges",
    "converged_fraction",
    "moves",
    "final_mm",
    "final_deg",
    "contraction",
    "noise",
    "bootstrap",
    "reasons",
)


@dataclass(frozen=True)
class Prediction:
    """What the loop will do.

    Attributes
    ----------
    method
        ``"closed-form"`` when every configuration lies in the exact or linear regime,
        ``"simulation"`` when the engine ran (a configuration in the nonlinear regime, or a
        strategy other than ``paper``).
    configurations
        How many cases were evaluated: 1 when everything is known, else the random axes or
        directions drawn (plus the perpendicular configuration), per bootstrap resample.
    converges, converged_fraction
        Whether every configuration converges within the cap (noise-free), and the fraction
        that does.
    moves
        Quantiles over configurations of the moves to converge (``None`` above the cap):
        ``moves.max`` is the worst case.
    final_mm, final_deg
        Quantiles of the noise-free true residual where the loop stops.
    contraction
        ``ρ = |1 - k e^{iφ}|`` per move in the plane perpendicular to the error's axis (the
        largest over configurations) and ``|1 - k|`` along it.
    noise, bootstrap
        :class:`NoiseSummary` (``None`` without noise) and :class:`BootstrapSummary`
        (``None`` without a bootstrap).
    trials
        The per-configuration results.
    """

    method: Method
    strategy: str
    gain: float
    rule: StopRule
    trials: Trials
    contraction: dict[str, float]
    noise: NoiseSummary | None = None
    bootstrap: BootstrapSummary | None = None
    reasons: dict[str, str] = field(default_factory=dict)

    @property
    def converged_fraction(self) -> float:
        return float(np.mean(self.trials.converged))

    @property
    def converges(self) -> bool:
        return bool(np.all(self.trials.converged))

    @property
    def moves(self) -> Quantiles:
        t = self.trials
        return Quantiles.of(np.where(t.converged, t.moves, np.inf), integer=True)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready, keys :data:`PREDICTION_KEYS` (degrees and mm)."""
        t = self.trials
        d: dict[str, Any] = {
            "method": self.method,
            "strategy": self.strategy,
            "gain": self.gain,
            "configurations": t.n,
            "regimes": t.regime_counts(),
            "converges": self.converges,
            "converged_fraction": self.converged_fraction,
            "moves": self.moves.as_dict(),
            "final_mm": Quantiles.of(t.final_mm).as_dict(),
            "final_deg": Quantiles.of(np.degrees(t.final_rad)).as_dict(),
            "contraction": dict(self.contraction),
            "noise": None if self.noise is None else self.noise.as_dict(),
            "bootstrap": None if self.bootstrap is None else self.bootstrap.as_dict(),
            "reasons": dict(self.reasons),
        }
        assert tuple(d) == PREDICTION_KEYS
        return d


# ---------------------------------------------------------------------------------------------
# The closed form
# ---------------------------------------------------------------------------------------------


def _check_gain(gain: float) -> float:
    return number(gain, "gain", above=0.0, below=2.0)


def contraction_factor(angle_rad: ArrayLike, gain: float = 1.0) -> Array:
    """``ρ = |1 - k e^{iφ}|``: per-move contraction of the slow (perpendicular) mode.

    >>> round(float(contraction_factor(math.radians(60.0))), 12)  # 2 sin(30°): the limit
    1.0
    >>> round(float(contraction_factor(math.radians(30.0), gain=0.5)), 4)
    0.6197
    """
    phi = np.asarray(angle_rad, dtype=np.float64)
    return np.asarray(np.sqrt(np.maximum(0.0, 1.0 - 2.0 * gain * np.cos(phi) + gain**2)))


def _first_move(R0: Array, E: Array, gain: float, X: Array | None) -> Array:
    """``R_1`` exactly: one application of eqs. 5-6 (``R_1 = X⁻¹ C*_0⁻¹ X R_0``)."""
    if X is None:
        C = law.correction(tf.inverse(E), R0, gain)
        return np.asarray(tf.compose(tf.inverse(C), R0))
    Xb = np.broadcast_to(X, R0.shape)
    C = law.correction(tf.compose(Xb, tf.inverse(E)), R0, gain)
    return np.asarray(tf.compose(tf.inverse(Xb), tf.inverse(C), Xb, R0))


def closed_form(
    R0: ArrayLike,
    T_error: ArrayLike,
    gain: float = 1.0,
    rule: StopRule | None = None,
    T_tcp_tool: ArrayLike | None = None,
) -> Trials:
    """The closed-form prediction of ``n`` configurations (module docstring).

    Parameters
    ----------
    R0 : (n, 4, 4)
        Initial residuals ``R_0 = M_0⁻¹ Tg`` (tool frame).
    T_error : (n, 4, 4)
        Calibration errors ``E = X*⁻¹ X`` (tool frame; the paper's ``N`` when ``X = I``).
    gain, rule
        Gain ``k`` in (0, 2) and stop rule (default the paper's).
    T_tcp_tool : (4, 4), optional
        The hand-eye ``X``: only the exact first move depends on it, and only for ``k != 1``.

    Returns
    -------
    Trials
        Evaluated for every configuration whatever its regime (the regime says where the
        numbers are the law's: ``exact``, within ±1 move: ``linear``, or not: ``nonlinear``).
    """
    rule = rule if rule is not None else StopRule()
    k = _check_gain(gain)
    R0 = np.asarray(R0, dtype=np.float64).reshape(-1, 4, 4)
    E = np.broadcast_to(np.asarray(T_error, dtype=np.float64), R0.shape)
    X = None if T_tcp_tool is None else np.asarray(T_tcp_tool, dtype=np.float64)
    n = R0.shape[0]
    stop = np.zeros(n, dtype=np.int8)
    moves = np.zeros(n, dtype=np.int32)
    fin_mm = np.full(n, np.nan)
    fin_rad = np.full(n, np.nan)
    mm0 = tf.translation_norm(R0)
    rad0 = tf.rotation_angle(R0)
    R1 = _first_move(R0, E, k, X)
    w = np.asarray(Rotation.from_matrix(R1[:, :3, :3]).as_rotvec(), dtype=np.float64)
    t = R1[:, :3, 3].copy()
    theta1 = np.linalg.norm(w, axis=-1)
    rho = contraction_factor(tf.rotation_angle(E), k)
    with np.errstate(divide="ignore", invalid="ignore"):
        mixing = np.where(rho < 1.0, k * theta1 / (1.0 - rho), np.inf)
    mixing = np.where(theta1 <= EXACT_ROTATION_RAD, 0.0, mixing)
    regime = np.where(mixing == 0.0, 0, np.where(mixing <= LINEAR_MAX_MIXING_RAD, 1, 2)).astype(
        np.int8
    )

    RtE = np.swapaxes(E[:, :3, :3], -1, -2)
    M = np.eye(3) - k * RtE
    tE = E[:, :3, 3]
    idx = np.arange(n)  # configurations still running
    j = 0
    mm, rad = mm0, rad0
    with np.errstate(over="ignore", invalid="ignore"):
        while True:
            code = rule.decide(mm, rad, mm0[idx], j, rad0[idx])
            done = code != Decision.MOVE
            if done.any():
                ids = idx[done]
                stop[ids], moves[ids] = code[done], j
                fin_mm[ids], fin_rad[ids] = mm[done], rad[done]
                if j <= 1:
                    regime[ids] = 0  # R_0 and R_1 are exact
                keep = ~done
                idx, w, t = idx[keep], w[keep], t[keep]
            if idx.size == 0:
                break
            if j >= 1:  # j -> j + 1 by the linearised law
                Mi = M[idx]
                if np.any(w):  # (a pure translation stays one: no rotation, no coupling)
                    couple = np.cross(tE[idx], w)
                    t = np.einsum("nij,nj->ni", Mi, t) + k * np.einsum(
                        "nij,nj->ni", RtE[idx], couple
                    )
                    w = np.einsum("nij,nj->ni", Mi, w)
                else:
                    t = np.einsum("nij,nj->ni", Mi, t)
            j += 1
            mm, rad = np.linalg.norm(t, axis=-1), np.linalg.norm(w, axis=-1)
    return Trials(stop, moves, fin_mm, fin_rad, regime, mixing, rho)


# ---------------------------------------------------------------------------------------------
# Simulation and noise
# ---------------------------------------------------------------------------------------------


def _engine_supports_strategy() -> bool:
    from trackloop.studies.engine import run_batch

    return "strategy" in inspect.signature(run_batch).parameters


def check_strategy_name(name: str) -> str:
    """``name`` if the predictor can handle it: ``paper`` always; another strategy of
    :mod:`trackloop.targeting.strategies` once the engine's ``run_batch`` takes a
    ``strategy`` (then it is simulated)."""
    if not isinstance(name, str) or not name:
        raise InputError(f"strategy: expected a strategy name, got {name!r}")
    if name == "paper":
        return name
    known: tuple[str, ...] = ("paper",)
    try:
        from trackloop.targeting.strategies import STRATEGIES

        known = tuple(STRATEGIES)
    except ImportError:  # pragma: no cover - the module is part of the package
        pass
    if name not in known:
        raise InputError(f"strategy: expected one of {', '.join(known)}, got {name!r}")
    if not _engine_supports_strategy():
        raise InputError(
            f"strategy: {name!r} cannot be predicted yet (the study engine's run_batch takes "
            "no strategy in this version); expected 'paper'"
        )
    return name


def simulate(
    R0: ArrayLike,
    T_error: ArrayLike,
    gain: float = 1.0,
    rule: StopRule | None = None,
    T_tcp_tool: ArrayLike | None = None,
    strategy: str = "paper",
    noise: TrackerNoise | None = None,
) -> BatchResult:
    """The same configurations through :func:`trackloop.studies.engine.run_batch` (noise-free).

    The start is ``B_0 = I``, the true hand-eye ``X`` (identity by default), the target
    ``Tg = X R_0`` (so that ``M_0⁻¹ Tg = R_0``) and the estimate ``X* = X E⁻¹``. ``noise`` only
    configures the ``refine`` strategy (the run itself is noise-free).
    """
    from trackloop.studies.engine import run_batch

    R0 = np.asarray(R0, dtype=np.float64).reshape(-1, 4, 4)
    E = np.broadcast_to(np.asarray(T_error, dtype=np.float64), R0.shape)
    n = R0.shape[0]
    B0 = np.broadcast_to(np.eye(4), (n, 4, 4))
    if T_tcp_tool is None:
        Tg, Xe, Xt = R0, tf.inverse(E), None
    else:
        X = np.broadcast_to(np.asarray(T_tcp_tool, dtype=np.float64), R0.shape)
        Tg, Xe, Xt = tf.compose(X, R0), tf.compose(X, tf.inverse(E)), np.array(X)
    kwargs: dict[str, Any] = {}
    if strategy != "paper":
        kwargs["strategy"] = _strategy(strategy, gain, noise)
    return run_batch(B0, Tg, Xe, rule, gain, T_tcp_tool_true=Xt, **kwargs)


def _strategy(name: str, gain: float, noise: TrackerNoise | None) -> Any:
    """The :class:`~trackloop.targeting.strategies.Strategy` ``name`` with ``gain``; ``refine``
    gets the tracker noise (its guards are in noise standard deviations) where it is given."""
    from trackloop.targeting.strategies import RefineOptions, Strategy

    name = check_strategy_name(name)
    if name == "refine" and noise is not None and noise.sigma_mm > 0 and noise.sigma_rad > 0:
        opts = RefineOptions(noise_mm=noise.sigma_mm, noise_deg=math.degrees(noise.sigma_rad))
        return Strategy(name, gain=gain, refine=opts)
    return Strategy(name, gain=gain)


def _noise_poses(rng: np.random.Generator, n: int, noise: TrackerNoise) -> quat.QuatPoses:
    rv = rng.normal(0.0, noise.sigma_rad, (3, n)) if noise.sigma_rad > 0 else np.zeros((3, n))
    t = rng.normal(0.0, noise.sigma_mm, (3, n)) if noise.sigma_mm > 0 else np.zeros((3, n))
    a = np.sqrt(np.einsum("ij,ij->j", rv, rv))
    s = np.divide(np.sin(a / 2.0), a, out=np.full(n, 0.5), where=a > 1e-12)
    return quat.QuatPoses(np.concatenate([np.cos(a / 2.0)[None], s * rv]), t)


def noise_monte_carlo(
    R0: ArrayLike,
    T_error: ArrayLike,
    noise: TrackerNoise,
    rng: np.random.Generator,
    gain: float = 1.0,
    rule: StopRule | None = None,
    T_tcp_tool: ArrayLike | None = None,
    strategy: str = "paper",
) -> tuple[NDArray[np.int8], NDArray[np.int32], Array, Array]:
    """Run each configuration once through the exact law with noisy measurements.

    The tool is measured as ``M̃_j = M_j E_j`` (:class:`TrackerNoise`), the stop rule and the
    correction see ``R̃_j = M̃_j⁻¹ Tg``; the true residual ``R_j`` is recorded where the loop
    stops. The ``paper`` strategy runs in quaternion algebra, as the engine's
    (:mod:`trackloop.geometry.quat`); another strategy through its corrector on 4x4 matrices,
    as the engine runs it (:func:`trackloop.studies.engine.run_batch`), seeing the noisy
    measurements.

    Returns
    -------
    stop, moves, true_mm, true_rad : (n,)
    """
    rule = rule if rule is not None else StopRule()
    k = _check_gain(gain)
    R0 = np.asarray(R0, dtype=np.float64).reshape(-1, 4, 4)
    E = np.broadcast_to(np.asarray(T_error, dtype=np.float64), R0.shape)
    n = R0.shape[0]
    if T_tcp_tool is None:
        X = np.broadcast_to(np.eye(4), R0.shape)
    else:
        X = np.broadcast_to(np.asarray(T_tcp_tool, dtype=np.float64), R0.shape)
    if strategy != "paper":
        return _noisy_corrector_runs(R0, E, X, noise, rng, _strategy(strategy, k, noise), rule)
    Xt = quat.QuatPoses.from_matrix(X)
    Xe = quat.QuatPoses.from_matrix(tf.compose(X, tf.inverse(E)))
    Tg = quat.QuatPoses.from_matrix(tf.compose(X, R0))
    B = quat.QuatPoses.from_matrix(np.broadcast_to(np.eye(4), R0.shape), assume_rigid=True)
    stop = np.zeros(n, dtype=np.int8)
    moves = np.zeros(n, dtype=np.int32)
    true_mm = np.full(n, np.nan)
    true_rad = np.full(n, np.nan)
    idx = np.arange(n)
    initial = initial_rad = np.zeros(0)
    j = 0
    with np.errstate(over="ignore", invalid="ignore"):
        while True:
            M = quat.compose(B, Xt)
            R_true = law.residual(M, Tg, QUAT)
            R_meas = law.residual(quat.compose(M, _noise_poses(rng, idx.size, noise)), Tg, QUAT)
            mm, rad = quat.translation_norm(R_meas), quat.rotation_angle(R_meas)
            if j == 0:
                initial, initial_rad = mm, rad
            code = rule.decide(mm, rad, initial, j, initial_rad)
            done = code != Decision.MOVE
            if done.any():
                ids = idx[done]
                stop[ids], moves[ids] = code[done], j
                true_mm[ids] = quat.translation_norm(R_true)[done]
                true_rad[ids] = quat.rotation_angle(R_true)[done]
                keep = np.flatnonzero(~done)
                idx, initial, initial_rad = idx[keep], initial[keep], initial_rad[keep]
                B, Xt, Xe, Tg, R_meas = (p.take(keep) for p in (B, Xt, Xe, Tg, R_meas))
            if idx.size == 0:
                break
            B = law.next_command(B, law.correction(Xe, R_meas, k, QUAT), QUAT)
            j += 1
    return stop, moves, true_mm, true_rad


def _noisy_corrector_runs(
    R0: Array,
    E: Array,
    X: Array,
    noise: TrackerNoise,
    rng: np.random.Generator,
    strategy: Any,
    rule: StopRule,
) -> tuple[NDArray[np.int8], NDArray[np.int32], Array, Array]:
    n = R0.shape[0]
    Tg = np.asarray(tf.compose(X, R0))
    corrector = strategy.corrector(tf.compose(X, tf.inverse(E)))
    B = np.broadcast_to(np.eye(4), R0.shape).copy()
    Xa = np.array(X)
    stop = np.zeros(n, dtype=np.int8)
    moves = np.zeros(n, dtype=np.int32)
    true_mm = np.full(n, np.nan)
    true_rad = np.full(n, np.nan)
    idx = np.arange(n)
    initial = initial_rad = np.zeros(0)
    j = 0
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        while True:
            M = tf.compose(B, Xa)
            m = idx.size
            rv = (
                rng.normal(0.0, noise.sigma_rad, (m, 3))
                if noise.sigma_rad > 0
                else np.zeros((m, 3))
            )
            tn = rng.normal(0.0, noise.sigma_mm, (m, 3)) if noise.sigma_mm > 0 else np.zeros((m, 3))
            M_meas = tf.compose(M, tf.pose_from_rotvec(rv, tn))
            R_meas = law.residual(M_meas, Tg)
            mm, rad = tf.translation_norm(R_meas), tf.rotation_angle(R_meas)
            if j == 0:
                initial, initial_rad = mm, rad
            code = rule.decide(mm, rad, initial, j, initial_rad)
            done = code != Decision.MOVE
            if done.any():
                ids = idx[done]
                R_true = law.residual(M[done], Tg[done])
                stop[ids], moves[ids] = code[done], j
                true_mm[ids] = tf.translation_norm(R_true)
                true_rad[ids] = tf.rotation_angle(R_true)
                keep = ~done
                idx, initial, initial_rad = idx[keep], initial[keep], initial_rad[keep]
                B, Xa, Tg, M_meas, R_meas = B[keep], Xa[keep], Tg[keep], M_meas[keep], R_meas[keep]
            if idx.size == 0:
                break
            C = corrector.correct(idx, B, M_meas, R_meas, j)
            flagged = corrector.model_error[idx]
            if flagged.any():  # the motions contradict every calibration: stopped, not moved
                ids = idx[flagged]
                R_true = law.residual(tf.compose(B[flagged], Xa[flagged]), Tg[flagged])
                stop[ids], moves[ids] = Decision.MODEL_MISMATCH, j
                true_mm[ids] = tf.translation_norm(R_true)
                true_rad[ids] = tf.rotation_angle(R_true)
                keep = ~flagged
                idx, initial, initial_rad = idx[keep], initial[keep], initial_rad[keep]
                B, Xa, Tg, C = B[keep], Xa[keep], Tg[keep], C[keep]
                if idx.size == 0:
                    break
            B = np.asarray(law.next_command(B, C))
            j += 1
    return stop, moves, true_mm, true_rad


def _noise_summary(
    R0: Array,
    E: Array,
    noise: TrackerNoise,
    runs: int,
    rng: np.random.Generator,
    gain: float,
    rule: StopRule,
    X: Array | None,
    strategy: str,
) -> NoiseSummary:
    pick = np.arange(runs) % R0.shape[0]  # every configuration in turn
    stop, moves, mm, rad = noise_monte_carlo(R0[pick], E[pick], noise, rng, gain, rule, X, strategy)
    conv = stop == Decision.CONVERGED
    within = conv & (mm < rule.tol_mm) & (rad < rule.tol_rad)
    return NoiseSummary(
        sigma_mm=noise.sigma_mm,
        sigma_deg=math.degrees(noise.sigma_rad),
        runs=runs,
        converged_fraction=float(np.mean(conv)),
        moves=Quantiles.of(np.where(conv, moves, np.inf), integer=True),
        true_mm=Quantiles.of(mm[conv]),
        true_deg=Quantiles.of(np.degrees(rad[conv])),
        within_tolerance_fraction=float(np.count_nonzero(within) / np.count_nonzero(conv))
        if conv.any()
        else None,
    )


# ---------------------------------------------------------------------------------------------
# Configurations: what is unknown is drawn
# ---------------------------------------------------------------------------------------------


def _unit(rng: np.random.Generator, n: int) -> Array:
    v = rng.normal(size=(n, 3))
    return np.asarray(v / np.linalg.norm(v, axis=1, keepdims=True))


def _perpendicular(n_axis: Array, hint: Array | None = None) -> Array:
    """A unit vector perpendicular to ``n_axis`` (and to ``hint`` where they are not
    parallel)."""
    if hint is not None:
        c = np.cross(n_axis, hint)
        if np.linalg.norm(c) > 1e-9:
            return np.asarray(c / np.linalg.norm(c))
    trial = np.eye(3)[int(np.argmin(np.abs(n_axis)))]
    c = np.cross(n_axis, trial)
    return np.asarray(c / np.linalg.norm(c))


def _axis_of(T: Array) -> Array:
    rv = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    a = float(np.linalg.norm(rv))
    return np.asarray(rv / a) if a > 1e-12 else np.array([0.0, 0.0, 1.0])


def _offset_poses(mm: float, rad: float, d: Array, a: Array) -> Array:
    return np.asarray(tf.make_pose(tf.rotation_about_axis(a, np.full(len(a), rad)), mm * d))


@dataclass(frozen=True, slots=True)
class _Configs:
    R0: Array  # (n, 4, 4)
    E: Array  # (n, 4, 4)
    group: NDArray[np.intp]  # which error sample each belongs to (bootstrap spread)


def _configurations(
    err: CalibrationError, res: InitialResidual, samples: int, rng: np.random.Generator
) -> _Configs:
    """The configurations to evaluate. Unknown axes and directions are drawn uniformly on the
    sphere; the first configuration of each group is the perpendicular one (translation and
    rotation of ``R_0`` perpendicular to the error's axis, the slow mode of both), the worst
    case of the linearised law."""
    if err.T_error is None:
        assert err.angle_rad is not None and err.translation_mm is not None
        phi, tmm = err.angle_rad, err.translation_mm
        if res.R0 is not None:
            t0 = res.R0[:3, 3]
            w0 = Rotation.from_matrix(res.R0[:3, :3]).as_rotvec()
            hint_t = t0 if np.linalg.norm(t0) > 0 else np.array([1.0, 0.0, 0.0])
            worst = _perpendicular(hint_t / np.linalg.norm(hint_t), w0)
            axes = np.vstack([worst, _unit(rng, samples)])
            tdir = np.vstack([worst, _unit(rng, samples)])
            E = tf.make_pose(tf.rotation_about_axis(axes, np.full(len(axes), phi)), tmm * tdir)
            R0 = np.broadcast_to(res.R0, E.shape).copy()
        else:
            assert res.offset_mm is not None and res.offset_rad is not None
            z, x, y = np.eye(3)[2], np.eye(3)[0], np.eye(3)[1]
            axes = np.vstack([z, _unit(rng, samples)])
            tdir = np.vstack([z, _unit(rng, samples)])
            d = np.vstack([x, _unit(rng, samples)])
            a = np.vstack([y, _unit(rng, samples)])
            E = tf.make_pose(tf.rotation_about_axis(axes, np.full(len(axes), phi)), tmm * tdir)
            R0 = _offset_poses(res.offset_mm, res.offset_rad, d, a)
        return _Configs(np.asarray(R0), np.asarray(E), np.zeros(len(E), dtype=np.intp))
    Es = err.T_error
    kN = Es.shape[0]
    if res.R0 is not None:
        return _Configs(
            np.broadcast_to(res.R0, Es.shape).copy(), np.array(Es), np.arange(kN, dtype=np.intp)
        )
    assert res.offset_mm is not None and res.offset_rad is not None
    m = max(1, min(samples, MAX_CONFIGURATIONS // kN - 1))
    d_r, a_r = _unit(rng, m), _unit(rng, m)  # common to every error sample
    R0s, E_all = [], []
    for b in range(kN):
        n_ax = _axis_of(Es[b])
        d_w = _perpendicular(n_ax)
        a_w = np.cross(n_ax, d_w)
        d = np.vstack([d_w, d_r])
        a = np.vstack([a_w, a_r])
        R0s.append(_offset_poses(res.offset_mm, res.offset_rad, d, a))
        E_all.append(np.broadcast_to(Es[b], (m + 1, 4, 4)))
    return _Configs(
        np.concatenate(R0s),
        np.concatenate(E_all),
        np.repeat(np.arange(kN, dtype=np.intp), m + 1),
    )


# ---------------------------------------------------------------------------------------------
# The prediction
# ---------------------------------------------------------------------------------------------


def _from_batch(result: BatchResult, like: Trials) -> Trials:
    return Trials(
        np.asarray(result.stop, dtype=np.int8),
        np.asarray(result.iterations, dtype=np.int32),
        np.asarray(result.final_mm, dtype=np.float64),
        np.radians(np.asarray(result.final_deg, dtype=np.float64)),
        like.regime,
        like.mixing_rad,
        like.contraction,
    )


def predict(
    error: CalibrationError,
    residual: InitialResidual,
    rule: StopRule | None = None,
    gain: float = 1.0,
    strategy: str = "paper",
    noise: TrackerNoise | None = None,
    *,
    samples: int = DEFAULT_SAMPLES,
    noise_runs: int = DEFAULT_NOISE_RUNS,
    seed: int = 0,
) -> Prediction:
    """Predict the loop for a calibration error and an initial residual.

    Parameters
    ----------
    error, residual
        :class:`CalibrationError` and :class:`InitialResidual`. Where a direction is unknown
        (a bound, an offset) ``samples`` random configurations are drawn, plus the
        perpendicular one (the worst case of the linearised law).
    rule, gain
        Stop rule (default the paper's) and gain in (0, 2).
    strategy
        ``"paper"``: closed form where the regime allows, else the engine. Another name of
        :data:`trackloop.targeting.strategies.STRATEGIES` (``adaptive``, ``refine``) is
        simulated by the engine (:func:`check_strategy_name`), with ``gain`` as its gain.
    noise
        Tracker noise of one measurement; with noise, ``noise_runs`` noisy runs of the law
        (of the strategy) give :attr:`Prediction.noise`. ``refine`` also takes it as the noise
        its guards are scaled by.
    seed
        Seeds every draw (configurations and noise).

    Raises
    ------
    InputError
        A bad value (named), an unknown strategy, a count over its cap.
    """
    return _predict(error, residual, rule, gain, strategy, noise, samples, noise_runs, seed)[0]


def _predict(
    error: CalibrationError,
    residual: InitialResidual,
    rule: StopRule | None,
    gain: float,
    strategy: str,
    noise: TrackerNoise | None,
    samples: int,
    noise_runs: int,
    seed: int,
) -> tuple[Prediction, _Configs]:
    rule = rule if rule is not None else StopRule()
    if not isinstance(rule, StopRule):
        raise InputError(f"rule: expected a StopRule, got {rule!r}")
    k = _check_gain(gain)
    strategy = check_strategy_name(strategy)
    samples = whole(samples, "samples", minimum=1, maximum=MAX_SAMPLES)
    noise_runs = whole(noise_runs, "noise_runs", minimum=1, maximum=MAX_NOISE_RUNS)
    seed = whole(seed, "seed", minimum=0)
    noise = noise if noise is not None else TrackerNoise()
    if not isinstance(error, CalibrationError) or not isinstance(residual, InitialResidual):
        raise InputError("predict: expected a CalibrationError and an InitialResidual")
    rng = np.random.default_rng(seed)
    cfg = _configurations(error, residual, samples, rng)
    X = error.T_tcp_tool
    cf = closed_form(cfg.R0, cfg.E, k, rule, X)
    reasons: dict[str, str] = {}
    method: Method = "closed-form"
    trials = cf
    if strategy != "paper" or np.any(cf.regime == REGIMES.index("nonlinear")):
        trials = _from_batch(simulate(cfg.R0, cfg.E, k, rule, X, strategy, noise), cf)
        method = "simulation"
        reasons["method"] = (
            f"strategy {strategy!r} has no closed form"
            if strategy != "paper"
            else f"{int(np.count_nonzero(cf.regime == 2))} of {cf.n} configurations lie "
            f"outside the linear regime (summed turn μ > {LINEAR_MAX_MIXING_RAD:g} rad or "
            "ρ ≥ 1 with a rotation left)"
        )
    conv = trials.converged
    if not conv.all():
        reasons["moves"] = (
            f"{int(np.count_nonzero(~conv))} of {trials.n} configurations do not converge "
            f"within {rule.max_iterations} moves (null quantiles lie beyond the cap)"
        )
    contraction = {
        "perpendicular": float(np.max(cf.contraction)),
        "along_axis": abs(1.0 - k),
    }
    noise_summary = None
    if not noise.is_zero:
        noise_summary = _noise_summary(cfg.R0, cfg.E, noise, noise_runs, rng, k, rule, X, strategy)
    pred = Prediction(method, strategy, k, rule, trials, contraction, noise_summary, None, reasons)
    return pred, cfg


# ---------------------------------------------------------------------------------------------
# Bootstrap of a calibration
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class BootstrapErrors:
    """Errors ``E_b = X_b⁻¹ X̂`` (k, 4, 4) of the resamples that could be solved.

    ``note``: how the pose pairs were matched to the calibration when not by their fingerprint
    (:func:`~trackloop.calibration.handeye.check_pose_pairs`), else ``""``.
    """

    T_error: Array
    resamples: int
    failed: int
    first_failure: str
    T_tcp_tool: Array
    solved: NDArray[np.intp]  # which resamples (in draw order) T_error holds
    note: str = ""


BootstrapSolver = Literal["batched", "refine"]
BOOTSTRAP_SOLVERS: tuple[BootstrapSolver, ...] = get_args(BootstrapSolver)
#: A resample whose normal matrix (parameters scaled to mm) has a smallest to largest
#: eigenvalue ratio below this does not determine the calibration (motions about one axis).
_SINGULAR_RATIO = 1e-10
#: Gauss-Newton iterations of the batched solver at most; a resample stops once its step is
#: below ``_GN_TOL`` (rad and mm; from the full estimate it takes 3-4).
_GN_ITERATIONS = 12
_GN_TOL = 1e-9
#: Forward-difference steps of its Jacobian (rad, mm).
_FD_RAD, _FD_MM = 1e-7, 1e-5


def _charted(T0: Array, p: Array) -> Array:
    """``[R0 Exp(p[:3]), t0 + p[3:]]`` per row of ``p`` (b, 6): the chart of
    :func:`~trackloop.calibration.refine_calibration` around ``T0`` (4, 4)."""
    R = T0[:3, :3] @ Rotation.from_rotvec(p[:, :3]).as_matrix()
    return np.asarray(tf.make_pose(R, T0[:3, 3] + p[:, 3:]))


def _log_small(D: Array) -> Array:
    """Rotation vectors (..., 3) of rotations (..., 3, 3) from their skew part and trace:
    ``θ = atan2(|v|, (tr - 1) / 2)`` with ``v`` the axial vector of ``(D - Dᵀ) / 2``
    (``sin θ`` times the axis). Exact away from a half turn; residuals of a calibration are
    small rotations."""
    v = 0.5 * np.stack(
        [D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]],
        axis=-1,
    )
    s = np.sqrt(np.sum(v * v, axis=-1))
    c = 0.5 * (D[..., 0, 0] + D[..., 1, 1] + D[..., 2, 2] - 1.0)
    theta = np.arctan2(s, c)
    f = np.divide(theta, s, out=np.ones_like(s), where=s > 1e-12)
    return np.asarray(v * f[..., None])


def _pair_residuals(A: Array, B: Array, X: Array, Y: Array, w: float) -> Array:
    """Residuals (b, n, 6) of eq. 1 for ``b`` candidates ``X``, ``Y`` (b, 4, 4) on all ``n``
    samples: ``w`` times the rotation vector of ``R_Pᵀ R_A``, then ``t_A - t_P``, with
    ``P = Y B_j X`` (the objective of ``refine_calibration``)."""
    RY, tY = Y[:, None, :3, :3], Y[:, None, :3, 3:]
    RX, tX = X[:, None, :3, :3], X[:, None, :3, 3:]
    RB, tB = B[None, :, :3, :3], B[None, :, :3, 3:]
    RP = RY @ RB @ RX
    tP = (RY @ (RB @ tX + tB) + tY)[..., 0]
    rv = _log_small(np.swapaxes(RP, -1, -2) @ A[None, :, :3, :3])
    return np.concatenate([w * rv, A[None, :, :3, 3] - tP], axis=-1)


def _batched_refine(
    A: Array, B: Array, X0: Array, Y0: Array, counts: Array, w: float
) -> tuple[Array, NDArray[np.bool_]]:
    """Gauss-Newton on each resample's objective at once (counts (b, n): how often each
    sample is drawn), from the full estimate. Returns the ``X`` (b, 4, 4) and which resamples
    are determined (normal matrix not singular)."""
    b = counts.shape[0]
    p = np.zeros((b, 12))
    steps = np.array([_FD_RAD] * 3 + [_FD_MM] * 3 + [_FD_RAD] * 3 + [_FD_MM] * 3)
    scale = np.array([w] * 3 + [1.0] * 3 + [w] * 3 + [1.0] * 3)  # parameters in mm
    ok = np.ones(b, dtype=bool)
    run = np.arange(b)  # resamples still iterating

    def res(q: Array) -> Array:
        return _pair_residuals(A, B, _charted(X0, q[:, :6]), _charted(Y0, q[:, 6:]), w)

    for _ in range(_GN_ITERATIONS):
        q0 = p[run]
        r = res(q0)
        J = np.empty((*r.shape, 12))
        for i in range(12):
            q = q0.copy()
            q[:, i] += steps[i]
            J[..., i] = (res(q) - r) / steps[i]
        Js = (J / scale).reshape(run.size, -1, 12)
        c = np.repeat(counts[run], 6, axis=1)  # one weight per residual component
        H = np.swapaxes(Js, 1, 2) @ (c[..., None] * Js)
        g = np.swapaxes(Js, 1, 2) @ (c * r.reshape(run.size, -1))[..., None]
        ev = np.linalg.eigvalsh(H)
        good = ev[:, 0] > _SINGULAR_RATIO * ev[:, -1]
        ok[run[~good]] = False
        H[~good], g[~good] = np.eye(12), 0.0
        step = -np.linalg.solve(H, g)[..., 0] / scale
        p[run] += step
        moving = good & (np.max(np.abs(step), axis=1) > _GN_TOL)
        run = run[moving]
        if run.size == 0:
            break
    return _charted(X0, p[:, :6]), ok


def bootstrap_errors(
    calibration: Calibration,
    samples: PoseSamples,
    resamples: int = DEFAULT_BOOTSTRAP,
    seed: int = 0,
    solver: BootstrapSolver = "batched",
) -> BootstrapErrors:
    """The calibration's own uncertainty, by bootstrap of its pose pairs.

    Each resample draws ``n`` of the ``n`` samples with replacement and is solved by the
    file's estimator, started from the full estimate ``X̂, Ŷ`` (which the full data already
    passed :func:`~trackloop.calibration.calibrate`'s checks to get); ``E_b = X_b⁻¹ X̂``.

    ``solver``
        ``"batched"`` (default): Gauss-Newton on every resample's least-squares objective at
        once, the objective of :func:`~trackloop.calibration.refine_calibration` (rotation
        residuals weighted by the file's ``rotation_weight_mm_per_rad``, linear loss),
        iterated to convergence: milliseconds for 200 resamples of 40 pairs.
        ``"refine"``: :func:`~trackloop.calibration.refine_calibration` on each resample
        (the very code ``calibrate`` refines with; 40-200 ms a resample here). The two agree
        to 1e-6 mm / deg (``tests/targeting/test_predict.py``). A robust loss in the file, or
        an unrefined calibration (then each resample gets the file's closed form,
        :func:`~trackloop.calibration.solve_closed_form`), always takes the per-resample path.

    A resample whose motions do not determine ``X`` and ``Y`` (singular normal matrix:
    rotations about one axis only) fails and is counted.

    The pairs must be the calibration's own, checked first by
    :func:`~trackloop.calibration.handeye.check_pose_pairs`: the count and labels, the
    fingerprint of their file against the one ``calibrate`` recorded, and the calibration's
    residuals recomputed on them against those it records. Another recording with the same
    count and labels would otherwise give a wrong uncertainty that looks right (1.3° instead of
    0.015° on the twin). Without a recorded fingerprint (an older file) the residuals alone
    decide, and :attr:`BootstrapErrors.note` says so.

    Raises
    ------
    InputError
        The pose pairs are not those of the calibration (count, labels, numbers or
        residuals; one line naming which), a bad count or solver, or every resample failed.
    """
    from trackloop.calibration.handeye import (
        CalibrationOptions,
        PoseSamples,
        check_pose_pairs,
        refine_calibration,
        solve_closed_form,
    )

    resamples = whole(resamples, "bootstrap resamples", minimum=1, maximum=MAX_BOOTSTRAP)
    seed = whole(seed, "seed", minimum=0)
    if solver not in BOOTSTRAP_SOLVERS:
        raise InputError(
            f"bootstrap solver: expected one of {', '.join(BOOTSTRAP_SOLVERS)}, got {solver!r}"
        )
    note = check_pose_pairs(calibration, samples)
    opts = CalibrationOptions(
        rotation_weight_mm_per_rad=calibration.rotation_weight_mm_per_rad,
        loss=calibration.loss,
        loss_scale_mm=calibration.loss_scale_mm,
    )
    data = samples.validated(opts.rigid_atol)
    rng = np.random.default_rng(seed)
    n = data.n
    picks = rng.integers(0, n, (resamples, n))
    X_hat = np.asarray(calibration.T_tcp_tool)
    Y_hat = np.asarray(calibration.T_basedrf_base)
    A = np.asarray(data.T_basedrf_tool)
    B = np.asarray(data.T_base_tcp)
    per_resample = solver == "refine" or opts.loss != "linear" or not calibration.refined
    if not per_resample:
        counts = np.zeros((resamples, n))
        np.add.at(counts, (np.arange(resamples)[:, None], picks), 1.0)
        X_b, ok = _batched_refine(A, B, X_hat, Y_hat, counts, opts.rotation_weight_mm_per_rad)
        failed = int(np.count_nonzero(~ok))
        first = "a resample's motions do not determine the calibration" if failed else ""
        errors = list(tf.compose(tf.inverse(X_b[ok]), X_hat))
        solved = np.flatnonzero(ok)
    else:
        M, G = np.asarray(data.T_tracker_tool), np.asarray(data.T_tracker_basedrf)
        errors, failed, first, kept = [], 0, "", []
        for i, pick in enumerate(picks):
            sub = PoseSamples(B[pick], M[pick], G[pick])
            try:
                if calibration.refined:
                    Xb, _, _ = refine_calibration(sub, X_hat, Y_hat, opts)
                else:
                    Xb, _ = solve_closed_form(sub, calibration.method)
            except InputError as exc:
                failed += 1
                first = first or str(exc)
                continue
            errors.append(tf.compose(tf.inverse(Xb), X_hat))
            kept.append(i)
        solved = np.asarray(kept, dtype=np.intp)
    if not errors:
        raise InputError(f"bootstrap: every one of {resamples} resamples failed: {first}")
    return BootstrapErrors(np.stack(errors), resamples, failed, first, X_hat, solved, note)


def _bootstrap_summary(
    E: Array, group: NDArray[np.intp], trials: Trials, failed: int
) -> BootstrapSummary:
    kN = E.shape[0]
    worst = np.full(kN, -np.inf)
    moves = np.where(trials.converged, trials.moves, np.inf).astype(np.float64)
    np.maximum.at(worst, group, moves)
    all_conv = np.isfinite(worst)
    return BootstrapSummary(
        resamples=kN + failed,
        failed=failed,
        error_deg=Quantiles.of(tf.rotation_angle_deg(E)),
        error_mm=Quantiles.of(tf.translation_norm(E)),
        converged_fraction=float(np.mean(all_conv)),
        moves=Quantiles.of(worst, integer=True),
    )


def predict_from_calibration(
    calibration: Calibration,
    samples: PoseSamples,
    residual: InitialResidual,
    rule: StopRule | None = None,
    gain: float = 1.0,
    strategy: str = "paper",
    noise: TrackerNoise | None = None,
    *,
    resamples: int = DEFAULT_BOOTSTRAP,
    samples_per_resample: int = 16,
    noise_runs: int = DEFAULT_NOISE_RUNS,
    seed: int = 0,
    solver: BootstrapSolver = "batched",
) -> Prediction:
    """:func:`predict` over the bootstrap errors of a calibration (:func:`bootstrap_errors`).

    The full estimate stands for the truth and each resample's estimate for the one the loop
    would use: every prediction figure is over resamples (and, for an offset, over
    ``samples_per_resample`` random directions each, plus the perpendicular one), and
    :attr:`Prediction.bootstrap` gives the spread over resamples.
    """
    boot = bootstrap_errors(calibration, samples, resamples, seed, solver)
    err = CalibrationError.samples(boot.T_error, boot.T_tcp_tool, label="bootstrap")
    p, cfg = _predict(
        err, residual, rule, gain, strategy, noise, samples_per_resample, noise_runs, seed
    )
    reasons = dict(p.reasons)
    why = [boot.note] if boot.note else []
    if boot.failed:
        why.append(
            f"{boot.failed} of {boot.resamples} resamples could not be solved: {boot.first_failure}"
        )
    if why:
        reasons["bootstrap"] = "; ".join(why)
    summary = _bootstrap_summary(boot.T_error, cfg.group, p.trials, boot.failed)
    return replace(p, bootstrap=summary, reasons=reasons)


# ---------------------------------------------------------------------------------------------
# Validation against the engine over a study grid
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Agreement:
    """How well the closed form's move counts match the engine's, over some trials."""

    trials: int
    within_one: float | None  # fraction with |predicted - simulated| <= 1
    equal: float | None  # fraction with the same count
    same_decision: float | None  # fraction with the same stop decision
    max_abs_diff: int | None

    @staticmethod
    def of(pred: Trials, sim_stop: NDArray[np.int8], sim_moves: NDArray[np.int32]) -> Agreement:
        n = pred.n
        if n == 0:
            return Agreement(0, None, None, None, None)
        diff = np.abs(pred.moves.astype(np.int64) - sim_moves.astype(np.int64))
        return Agreement(
            n,
            float(np.mean(diff <= 1)),
            float(np.mean(diff == 0)),
            float(np.mean(pred.stop == sim_stop)),
            int(diff.max()),
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "trials": self.trials,
            "within_one": self.within_one,
            "equal": self.equal,
            "same_decision": self.same_decision,
            "max_abs_diff": self.max_abs_diff,
        }


@dataclass(frozen=True)
class GridAgreement:
    """The closed form against the engine on every trial of a study grid.

    ``closed_form_regime``: the exact and linear regimes together (where :func:`predict` uses
    the closed form); ``outside``: the nonlinear regime (where it runs the engine instead; the
    closed form is still evaluated there, to show where it stops holding). ``predicted``: the
    closed form per trial, in grid order; ``simulated_stop`` / ``simulated_moves``: the
    engine's. ``where``: one line per regime saying where the ±1 agreement fails and why.
    """

    config: StudyConfig
    by_regime: dict[str, Agreement]
    closed_form_regime: Agreement
    outside: Agreement
    predicted: Trials
    simulated_stop: NDArray[np.int8]
    simulated_moves: NDArray[np.int32]
    n_theta_deg: Array
    variation: NDArray[np.int8]
    where: tuple[str, ...]

    @property
    def trials(self) -> int:
        return self.predicted.n

    def as_dict(self) -> dict[str, Any]:
        return {
            "trials": self.trials,
            "closed_form_regime": self.closed_form_regime.as_dict(),
            "outside": self.outside.as_dict(),
            "by_regime": {k: v.as_dict() for k, v in self.by_regime.items()},
            "where": list(self.where),
        }


def _take(t: Trials, sel: NDArray[np.bool_]) -> Trials:
    return Trials(
        t.stop[sel], t.moves[sel], t.final_mm[sel], t.final_rad[sel], t.regime[sel],
        t.mixing_rad[sel], t.contraction[sel],
    )  # fmt: skip


def _where(
    name: str,
    sel: NDArray[np.bool_],
    pred: Trials,
    sim_moves: NDArray[np.int32],
    n_theta: Array,
) -> str | None:
    if not sel.any():
        return None
    diff = np.abs(pred.moves.astype(np.int64) - sim_moves.astype(np.int64))
    bad = sel & (diff > 1)
    if not bad.any():
        return f"{name}: every one of {int(sel.sum()):,} trials within ±1 move"
    mix = pred.mixing_rad[bad]
    finite = mix[np.isfinite(mix)]
    why = (
        "ρ ≥ 1 with a rotation left on some"
        if finite.size < mix.size
        else f"summed turn μ {float(finite.min()):.2g}-{float(finite.max()):.2g} rad"
    )
    return (
        f"{name}: {int(bad.sum()):,} of {int(sel.sum()):,} trials off by more than one move, "
        f"at Nθ {float(n_theta[bad].min()):g}-{float(n_theta[bad].max()):g}° ({why}; "
        f"largest |Δ| {int(diff[bad].max())}, predicted minus simulated "
        f"{int(np.median(pred.moves[bad].astype(np.int64) - sim_moves[bad])):+d} at the median)"
    )


def validate_grid(cfg: StudyConfig, study: StudyResult | None = None) -> GridAgreement:
    """The closed form (:func:`closed_form`) against the engine on every trial of ``cfg``.

    ``study`` (the result of :func:`trackloop.studies.study.run_study` for ``cfg`` with the
    default rigid arithmetic) supplies the engine's counts; without it the study is run.
    The grid's calibration estimate is ``X* = N⁻¹`` (``X = I``), so ``E = X*⁻¹`` and
    ``R_0 = B0⁻¹ T``.

    Raises
    ------
    InputError
        ``study`` is of another configuration or arithmetic.
    """
    from trackloop.studies.grid import grid_blocks
    from trackloop.studies.study import run_study

    if study is None:
        study = run_study(cfg)
    if study.config != cfg or study.arithmetic != "rigid":
        raise InputError(
            "validate_grid: expected the study of this configuration with the rigid arithmetic"
        )
    parts: list[Trials] = []
    for block in grid_blocks(cfg, block_trials=1_000_000):
        R0 = tf.compose(tf.inverse(block.T_base_tcp0), block.T_tracker_target)
        parts.append(closed_form(R0, tf.inverse(block.T_tcp_tool_est), cfg.gain, cfg.rule))
    pred = Trials(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Trials)))
    sim_stop = np.asarray(study.result.stop, dtype=np.int8)
    sim_moves = np.asarray(study.result.iterations, dtype=np.int32)
    by: dict[str, Agreement] = {}
    where: list[str] = []
    for i, r in enumerate(REGIMES):
        sel = pred.regime == i
        by[r] = Agreement.of(_take(pred, sel), sim_stop[sel], sim_moves[sel])
        line = _where(r, sel, pred, sim_moves, study.grid.n_theta_deg)
        if line:
            where.append(line)
    inside = pred.regime <= 1
    return GridAgreement(
        config=cfg,
        by_regime=by,
        closed_form_regime=Agreement.of(_take(pred, inside), sim_stop[inside], sim_moves[inside]),
        outside=Agreement.of(_take(pred, ~inside), sim_stop[~inside], sim_moves[~inside]),
        predicted=pred,
        simulated_stop=sim_stop,
        simulated_moves=sim_moves,
        n_theta_deg=np.asarray(study.grid.n_theta_deg),
        variation=np.asarray(study.grid.variation),
        where=tuple(where),
    )


def validate_random(
    n: int,
    gain: float = 1.0,
    rule: StopRule | None = None,
    seed: int = 0,
    max_error_deg: float = 60.0,
    max_rotation_deg: float = 60.0,
    max_offset_mm: float = 150.0,
    max_error_mm: float = 5.0,
) -> dict[str, Agreement]:
    """The closed form against the engine on ``n`` random trials, per regime (and ``"mu>3"``:
    the trials with a summed turn above 3 rad).

    Errors: a rotation uniform in ``[0, max_error_deg]`` about a random axis and a translation
    uniform in ``[0, max_error_mm]`` in a random direction; residuals: a rotation of
    ``[0, max_rotation_deg]`` (half of them drawn as its square root: more small ones) about a
    random axis and a translation of ``[0, max_offset_mm]``. The measurement of the module
    docstring is ``validate_random(40_000, k, rule, seed=5)`` for ``k`` in 1, 0.5, 0.8, 1.2,
    1.5 and the rules (0.8 mm, 0.05°), (0.1 mm, 0.01°), (2 mm, 0.5°, 300 moves).
    """
    rule = rule if rule is not None else StopRule()
    n = whole(n, "n", minimum=1, maximum=MAX_CONFIGURATIONS)
    rng = np.random.default_rng(whole(seed, "seed", minimum=0))
    phi = np.radians(rng.uniform(0.0, max_error_deg, n))
    frac = rng.uniform(0.0, 1.0, n)
    rot = np.radians(max_rotation_deg * np.where(rng.uniform(size=n) < 0.5, frac, np.sqrt(frac)))
    E = tf.make_pose(
        tf.rotation_about_axis(_unit(rng, n), phi),
        _unit(rng, n) * rng.uniform(0.0, max_error_mm, (n, 1)),
    )
    R0 = tf.make_pose(
        tf.rotation_about_axis(_unit(rng, n), rot),
        _unit(rng, n) * rng.uniform(0.0, max_offset_mm, (n, 1)),
    )
    cf = closed_form(R0, E, gain, rule)
    sim = simulate(R0, E, gain, rule)
    stop, moves = np.asarray(sim.stop, np.int8), np.asarray(sim.iterations, np.int32)
    out: dict[str, Agreement] = {}
    for i, r in enumerate(REGIMES):
        sel = cf.regime == i
        out[r] = Agreement.of(_take(cf, sel), stop[sel], moves[sel])
    far = cf.mixing_rad > 3.0
    out["mu>3"] = Agreement.of(_take(cf, far), stop[far], moves[far])
    return out


def predicted_curve(agreement: GridAgreement, variation_index: int, n_values: int) -> Array:
    """Fig. 4's statistic from the closed form: per ``N_theta`` of the grid, the maximum over
    the variation's values of the predicted moves (NaN where some value does not converge),
    as the report draws it over the simulated points."""
    sel = agreement.variation == variation_index
    p = _take(agreement.predicted, sel)
    conv = p.converged.reshape(n_values, -1)
    mv = p.moves.reshape(n_values, -1)
    return np.where(conv.all(axis=0), mv.max(axis=0), np.nan).astype(np.float64)


__all__: Sequence[str] = (
    "BOOTSTRAP_SOLVERS",
    "DEFAULT_BOOTSTRAP",
    "DEFAULT_NOISE_RUNS",
    "DEFAULT_SAMPLES",
    "EXACT_ROTATION_RAD",
    "LINEAR_MAX_MIXING_RAD",
    "MAX_BOOTSTRAP",
    "MAX_CONFIGURATIONS",
    "MAX_NOISE_RUNS",
    "MAX_SAMPLES",
    "PREDICTION_KEYS",
    "REGIMES",
    "Agreement",
    "BootstrapErrors",
    "BootstrapSummary",
    "CalibrationError",
    "GridAgreement",
    "InitialResidual",
    "NoiseSummary",
    "Prediction",
    "Quantiles",
    "TrackerNoise",
    "Trials",
    "bootstrap_errors",
    "check_strategy_name",
    "closed_form",
    "contraction_factor",
    "noise_monte_carlo",
    "predict",
    "predict_from_calibration",
    "predicted_curve",
    "simulate",
    "validate_grid",
    "validate_random",
)
