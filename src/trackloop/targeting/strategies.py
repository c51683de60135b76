"""Targeting strategies: how a residual becomes the next TCP move.

Every strategy answers the same question at iteration ``j``: given the controller's pose
``B_j`` (``T_base_tcp``), the measured tool ``M_j`` (``T_tracker_tool``) and the residual
``R_j = M_j⁻¹ Tg``, which TCP-frame move ``C_j`` to execute (``B_{j+1} = B_j C_j``).

- ``paper``: eq. 5 with a fixed gain ``k`` (1 in the paper): ``C_j = (X* R_j X*⁻¹)^k``. With
  ``X* = N⁻¹ X`` the translation residual contracts by ``|1 - k e^{iNθ}|`` per move
  (:mod:`trackloop.targeting.gain` gives the best ``k`` for a known bound on ``Nθ``).
- ``adaptive``: the gain adapts to what the residuals do (:mod:`trackloop.targeting.gain`).
- ``refine``: online calibration refinement (:class:`RefineCorrector`). Every executed move
  gives a pair: the commanded TCP motion ``C = B_j⁻¹ B_{j+1}`` and the measured tool motion
  ``A = M_j⁻¹ M_{j+1}``, with ``A = X⁻¹ C X`` for the true ``X`` (the hand-eye equation
  ``C X = X A``). Even a pure translation says where ``X`` turns the tool's axes. The strategy
  re-estimates ``X`` from the pairs so far and the initial calibration (as a weak prior), and
  corrects through the new estimate, so a calibration that is far off costs one or two moves,
  not a failed run.

A :class:`Corrector` holds the state of ``n`` trials at once and is indexed by trial id, so
the single-trial loop (``n = 1``) and the batched study engines run the very same code.

Every strategy can be bounded per move (:class:`StepLimit`): a move larger than the limits is
shortened along its own rotation vector and translation (the same scaling as a gain), never
refused; the safety supervisor still refuses what exceeds *its* limits.

>>> import numpy as np
>>> from trackloop.geometry import transforms as tf
>>> s = Strategy.parse("refine")
>>> s.name, s.gain
('refine', 1.0)
>>> c = Strategy("paper", step=StepLimit(max_mm=10.0)).corrector(np.eye(4)[None])
>>> R = tf.make_pose(np.eye(3), [30.0, 0.0, 0.0])[None]
>>> float(c.correct(np.array([0]), np.eye(4)[None], np.eye(4)[None], R, 0)[0, 0, 3])
10.0
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation
from scipy.stats import chi2 as chi2_dist
from scipy.stats import f as f_dist

from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.targeting import law
from trackloop.validate import number, whole

Array = NDArray[np.float64]
Ids = NDArray[np.intp]

#: Strategy names, in the order reports list them.
STRATEGIES = ("paper", "adaptive", "refine")


@dataclass(frozen=True, slots=True)
class StepLimit:
    """Largest move a strategy commands at once (``None``: unbounded). mm and degrees."""

    max_mm: float | None = None
    max_deg: float | None = None

    def __post_init__(self) -> None:
        if self.max_mm is not None:
            object.__setattr__(self, "max_mm", number(self.max_mm, "max_mm", positive=True))
        if self.max_deg is not None:
            object.__setattr__(
                self, "max_deg", number(self.max_deg, "max_deg", above=0.0, below=180.0)
            )

    @property
    def bounded(self) -> bool:
        return self.max_mm is not None or self.max_deg is not None

    def describe(self) -> str:
        """``"at most 50 mm and 30° per move"``, ``"at most 50 mm per move"``, ``"no limit"``."""
        parts = [f"{self.max_mm:g} mm"] if self.max_mm is not None else []
        parts += [f"{self.max_deg:g}°"] if self.max_deg is not None else []
        return f"at most {' and '.join(parts)} per move" if parts else "no limit"


@dataclass(frozen=True, slots=True)
class RefineOptions:
    """Tuning of :class:`RefineCorrector`. Lengths mm, angles degrees (this is a config).

    Parameters
    ----------
    noise_mm, noise_deg
        Standard deviation of one measurement's translation and rotation (after the frames
        are averaged). ``None``: the study engines fill in the tracker's; the default for a
        bare loop is 0.05 mm / 0.05°.
    motion_rel
        Relative accuracy of an executed motion: the robot's relative (not absolute) error,
        as a fraction of the move (1 %: a 100 mm move lands within about 1 mm of where the
        controller says, the order of a 1-4 mm-accurate arm over its workspace).
    prior_deg, prior_mm
        How much the initial calibration is trusted: the standard deviation of its rotation and
        translation error. It only decides what the pairs cannot (a rotation about the single
        direction moved so far), so a loose value costs nothing.
    lever_mm
        Bound on the tool's distance from the TCP, for the consistency test of a pair.
    min_info
        A pair is used only when its motion is at least ``min_info`` noise standard deviations
        (translation or rotation): smaller moves carry more noise than direction.
    consistency_sigma
        A pair whose invariants (rotation angle, screw translation, length of a pure
        translation) lie beyond this many standard deviations is rejected.
    window
        Pairs whose raw values each trial keeps for the leave-one-out tests of its final
        refit (the older ones stay in the sums): memory per trial is bounded by it.
    mismatch_min
        A trial is stopped for a model error (``model_mismatch``) once at least this many of
        its informative pairs were refused or left out as outliers, and they are more than
        half of them.
    """

    noise_mm: float | None = None
    noise_deg: float | None = None
    motion_rel: float = 0.01
    prior_deg: float = 10.0
    prior_mm: float = 30.0
    lever_mm: float = 300.0
    min_info: float = 10.0
    consistency_sigma: float = 4.0
    window: int = 8
    mismatch_min: int = 3

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("noise_mm", "noise_deg"):
            v = getattr(self, name)
            if v is not None:
                set_(self, name, number(v, name, positive=True))
        set_(self, "motion_rel", number(self.motion_rel, "motion_rel", above=0.0, below=1.0))
        set_(self, "prior_deg", number(self.prior_deg, "prior_deg", positive=True))
        set_(self, "prior_mm", number(self.prior_mm, "prior_mm", positive=True))
        set_(self, "lever_mm", number(self.lever_mm, "lever_mm", non_negative=True))
        set_(self, "min_info", number(self.min_info, "min_info", non_negative=True))
        set_(
            self,
            "consistency_sigma",
            number(self.consistency_sigma, "consistency_sigma", positive=True),
        )
        set_(self, "window", whole(self.window, "window", minimum=2, maximum=64))
        set_(self, "mismatch_min", whole(self.mismatch_min, "mismatch_min", minimum=1))

    def with_noise(self, noise_mm: float, noise_deg: float) -> RefineOptions:
        """These options with the noise filled in where it was left to the engine."""
        from dataclasses import replace

        return replace(
            self,
            noise_mm=self.noise_mm if self.noise_mm is not None else noise_mm,
            noise_deg=self.noise_deg if self.noise_deg is not None else noise_deg,
        )


@dataclass(frozen=True, slots=True)
class Strategy:
    """Which strategy, with its gain, per-move limit and options (a value: hashable, printable).

    ``Strategy.parse`` reads the command-line form: ``paper``, ``paper:0.5`` (a gain),
    ``adaptive``, ``refine``.

    ``backtrack``: when the robot refuses a command as unreachable (before moving), retry the
    move shortened to 1/2, 1/4, ... of itself, up to this many times, before stopping as
    ``unreachable`` (0: stop at once, as the paper's loop does).
    """

    name: str = "paper"
    gain: float = 1.0
    step: StepLimit = field(default_factory=StepLimit)
    refine: RefineOptions = field(default_factory=RefineOptions)
    backtrack: int = 0

    def __post_init__(self) -> None:
        if self.name not in STRATEGIES:
            raise InputError(
                f"strategy: expected one of {', '.join(STRATEGIES)}, got {self.name!r}"
            )
        object.__setattr__(self, "gain", number(self.gain, "gain", above=0.0, below=2.0))
        if not isinstance(self.step, StepLimit):
            raise InputError(f"step: expected a StepLimit, got {type(self.step).__name__}")
        if not isinstance(self.refine, RefineOptions):
            raise InputError(f"refine: expected RefineOptions, got {type(self.refine).__name__}")
        object.__setattr__(
            self, "backtrack", whole(self.backtrack, "backtrack", minimum=0, maximum=8)
        )

    @classmethod
    def parse(cls, text: str, **kwargs: Any) -> Strategy:
        """``"paper"``, ``"paper:0.5"``, ``"adaptive"``, ``"refine"`` -> a :class:`Strategy`."""
        if not isinstance(text, str):
            raise InputError(f"strategy: expected a name, got {text!r}")
        name, _, gain = text.strip().partition(":")
        if gain:
            try:
                kwargs["gain"] = float(gain)
            except ValueError:
                raise InputError(
                    f"strategy: expected NAME or NAME:GAIN (e.g. paper:0.5), got {text!r}"
                ) from None
        return cls(name.strip(), **kwargs)

    @property
    def label(self) -> str:
        """Short name for tables: ``paper``, ``paper k=0.5``, ``adaptive``, ``refine``."""
        return self.name if self.gain == 1.0 else f"{self.name} k={self.gain:g}"

    @property
    def is_plain_paper(self) -> bool:
        """The paper's loop with a fixed gain, no per-move limit and no backtracking (the
        engines' fast path)."""
        return self.name == "paper" and not self.step.bounded and self.backtrack == 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def corrector(self, T_tcp_tool_est: ArrayLike) -> Corrector:
        """A :class:`Corrector` for ``n`` trials with calibrations ``(n, 4, 4)``."""
        X = np.array(T_tcp_tool_est, dtype=np.float64)
        if X.ndim == 2:
            X = X[None]
        if self.name == "refine":
            return RefineCorrector(self, X)
        if self.name == "adaptive":
            return _factory("adaptive")(self, X)
        return Corrector(self, X)


_FACTORIES: dict[str, Callable[[Strategy, Array], Corrector]] = {}


def register(name: str, factory: Callable[[Strategy, Array], Corrector]) -> None:
    """Make ``factory`` build the corrector of strategy ``name`` (used by the gain module)."""
    _FACTORIES[name] = factory


def _factory(name: str) -> Callable[[Strategy, Array], Corrector]:
    if name not in _FACTORIES:
        import trackloop.targeting.gain  # noqa: F401  (registers "adaptive")
    return _FACTORIES[name]


def shorten(C: Array, factor: float) -> Array:
    """Moves ``(k, 4, 4)`` with rotation vector and translation scaled by ``factor``."""
    if C.shape[0] == 0:
        return C
    rv = Rotation.from_matrix(C[:, :3, :3]).as_rotvec()
    return tf.pose_from_rotvec(rv * factor, C[:, :3, 3] * factor)


def clip_moves(C: Array, step: StepLimit) -> Array:
    """Moves ``(k, 4, 4)`` shortened to ``step``: rotation vector and translation both scaled by
    the same factor ``s ≤ 1`` (the largest that keeps both within the limits)."""
    if not step.bounded or C.shape[0] == 0:
        return C
    t = C[:, :3, 3]
    rv = Rotation.from_matrix(C[:, :3, :3]).as_rotvec()
    s = np.ones(C.shape[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        if step.max_mm is not None:
            s = np.minimum(s, step.max_mm / np.linalg.norm(t, axis=-1))
        if step.max_deg is not None:
            s = np.minimum(s, math.radians(step.max_deg) / np.linalg.norm(rv, axis=-1))
    s = np.where(np.isfinite(s), s, 1.0)
    if np.all(s >= 1.0):
        return C
    out = C.copy()
    cut = s < 1.0
    out[cut] = tf.pose_from_rotvec(rv[cut] * s[cut, None], t[cut] * s[cut, None])
    return out


class Corrector:
    """The ``paper`` strategy for ``n`` trials: ``C_j = (X* R_j X*⁻¹)^k``, then the step limit.

    Subclasses keep per-trial state (indexed by trial id) and override :meth:`_moves`.
    """

    def __init__(self, strategy: Strategy, T_tcp_tool_est: Array) -> None:
        self.strategy = strategy
        self.X = np.array(T_tcp_tool_est, dtype=np.float64)
        self.n = int(self.X.shape[0])
        self.updates = np.zeros(self.n, dtype=np.int32)  # estimates adopted
        self.rejected = np.zeros(self.n, dtype=np.int32)  # pairs refused as inconsistent
        self.fallbacks = np.zeros(self.n, dtype=np.int32)  # estimates dropped after a bad step
        #: Trials whose measured motions contradict the commanded ones beyond what noise
        #: explains, pair after pair (a tracker scale, a robot model error): the loop and the
        #: engines stop them with ``model_mismatch`` (:meth:`model_error_message` says why).
        self.model_error = np.zeros(self.n, dtype=bool)

    def correct(self, ids: Ids, B: Array, M: Array, R: Array, moves: int) -> Array:
        """The TCP moves ``C_j`` (k, 4, 4) of trials ``ids`` from ``B_j``, ``M_j``, ``R_j``."""
        ids = np.asarray(ids, dtype=np.intp)
        if ids.size == 0:
            return np.zeros((0, 4, 4))
        return clip_moves(self._moves(ids, B, M, R, moves), self.strategy.step)

    def _moves(self, ids: Ids, B: Array, M: Array, R: Array, moves: int) -> Array:
        return np.asarray(law.correction(self.X[ids], R, self.strategy.gain), dtype=np.float64)

    def estimate(self) -> Array:
        """The calibration each trial uses now (n, 4, 4)."""
        return self.X.copy()

    def uncertainty(self) -> tuple[Array, Array] | None:
        """Standard deviations (rad, mm) per axis of :meth:`estimate`; ``None`` if unknown."""
        return None

    def model_error_message(self, i: int) -> str:
        """Why trial ``i`` is flagged in :attr:`model_error`, for people (``""`` if it is not)."""
        return ""

    def observe(self, ids: ArrayLike, B: Array, M: Array, R: Array) -> None:
        """Show trials ``ids`` a measurement without asking for a move (the one a trial stopped
        on): a refining corrector learns the pair of the last move from it
        (:meth:`RefineCorrector.observe`); the others have nothing to learn."""

    def finish(self, ids: ArrayLike | None = None) -> None:
        """End trials ``ids`` (all by default): a refining corrector refits its estimate
        robustly (:meth:`RefineCorrector.finish`); the others have nothing to do."""


# --- online refinement -------------------------------------------------------------------

# Layout of the sufficient statistics of the pairs, per trial (see RefineCorrector). With the
# pair residuals e_r = R_X ω_A - ω_C and e_t = R_X t_A - t_C - L t_X (L = R_C - I), weights
# w_r, w_t per component and w_l = the translation's weight as a direction (see
# RefineCorrector._pair_weights):
_HR = slice(0, 9)  # Σ w_r ω_C ω_Aᵀ
_HT = slice(9, 18)  # Σ w_t t_C t_Aᵀ
_T3 = slice(18, 45)  # Σ w_t L ⊗ t_A, [a, b, c] = L_ab t_A,c
_P = slice(45, 54)  # Σ w_t Lᵀ L
_U = slice(54, 57)  # Σ w_t Lᵀ t_C
_S = slice(57, 66)  # Σ w_r ω_A ω_Aᵀ + w_t t_A t_Aᵀ
_K = 66  # Σ w_r |ω_C|² + w_t |t_C|²
_HTL = slice(67, 76)  # Σ w_l t_C t_Aᵀ (the alternation's start)
_T3L = slice(76, 103)  # Σ w_l L ⊗ t_A
_M = 103  # pairs summed
_NSTAT = 104
# Layout of one pair as the tests and the refits handle it: ω_C, t_C, ω_A, t_A, w_t, w_r.
_NPAIR = 14
#: Lever (mm per rad) at which the guards weigh a residual's rotation against its translation.
_LEVER_MM = 100.0
#: Alternations of the rotation and translation solves (the start of the joint fit).
_ALTERNATIONS = 6
#: Gauss-Newton steps of the joint fit after the alternations.
_GAUSS_NEWTON = 3
#: chi-square(6) quantile at 1 - 1e-4: a good pair's normalised residual stays below it.
_CHI2_6 = 27.86


def _rotvec(T: Array) -> Array:
    return np.asarray(Rotation.from_matrix(T[..., :3, :3]).as_rotvec(), dtype=np.float64)


def _rotmat(rv: Array) -> Array:
    return np.asarray(
        Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(*rv.shape[:-1], 3, 3),
        dtype=np.float64,
    )


def _polar(H: Array) -> Array:
    """The rotations maximising ``tr(Rᵀ H)`` (weighted Kabsch), batched."""
    return tf.project_to_so3(H)


def _skew(v: Array) -> Array:
    """``[v]×`` (k, 3, 3) of vectors (k, 3)."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _vee(M: Array) -> Array:
    """``ε_ijk M[j, k]`` (k, 3) of matrices (k, 3, 3): twice the axial vector of their skew
    part."""
    return np.stack(
        [M[:, 1, 2] - M[:, 2, 1], M[:, 2, 0] - M[:, 0, 2], M[:, 0, 1] - M[:, 1, 0]], axis=-1
    )


def _vee_pairs(Q: Array) -> Array:
    """``ε_ijk Q[j, k, p]`` (k, 3, 3) of (k, 3, 3, 3)."""
    return np.stack(
        [Q[:, 1, 2] - Q[:, 2, 1], Q[:, 2, 0] - Q[:, 0, 2], Q[:, 0, 1] - Q[:, 1, 0]], axis=1
    )


class RefineCorrector(Corrector):
    """Online calibration refinement for ``n`` trials (the ``refine`` strategy).

    At each call, for every trial that has moved since its last call, the pair ``(C, A)`` of
    that move (commanded TCP motion, measured tool motion) is tested and folded into a
    weighted least-squares estimate of ``X = T_tcp_tool``. For the true ``X``,
    ``A = X⁻¹ C X``: the residuals ``e_r = R_X ω_A - ω_C`` (rotation vectors) and
    ``e_t = R_X t_A - t_C - (R_C - I) t_X`` (translations) vanish up to noise.

    **The fit.** ``X`` minimises ``Σ w_r |e_r|² + w_t |e_t|²`` over the pairs plus the initial
    calibration as a prior (``σ = prior_deg``, ``prior_mm``), which decides only what the
    pairs cannot. It starts from six alternations of a weighted Kabsch solve for ``R_X``
    (``H = Σ w c aᵀ + w0 R*``, each translation a direction with its weight inflated by
    ``θ_C · prior_mm``: that solve holds ``t_X`` fixed) and a linear solve for ``t_X``, then
    takes three Gauss-Newton steps on the joint cost (each kept only where it lowers the
    cost). Everything the fit needs is summed per trial (104 numbers), so the memory does not
    grow with the moves.

    **Its covariance.** The joint information ``Σ Jᵀ W J`` of the pair residuals at the
    estimate (6 x 6: the rotation of ``X`` about the TCP axes, rad, then its translation along
    them, mm; rotation and translation coupled through the lever ``(R_C - I) t_X``) plus the
    prior's, inverted and multiplied by the fit's own ``χ²/dof`` (``dof = 6 (pairs - 1)``)
    where that exceeds 1 (:meth:`covariance`, :meth:`uncertainty`).

    **Guards**, in order:

    1. *information*: a pair is used only when its motion is at least ``min_info`` noise
       standard deviations in translation (``|t_C| ≥ min_info·√2·σ_mm``) or rotation;
    2. *consistency*: the invariants of ``A = X⁻¹ C X`` must hold within
       ``consistency_sigma`` standard deviations (noise plus ``motion_rel`` of the move): the
       same rotation angle, the same translation along the screw axis, and for a small
       rotation the same length of translation (up to ``θ·lever_mm``);
    3. *prediction*: once the pairs fix the rotation of ``X`` about every axis (the rotation
       block of their information, the translation eliminated, has its smallest eigenvalue
       above ``min_info²``), a new pair is tested against the estimate *before* it is folded
       in: its residual under the current estimate, normalised by its own noise plus the
       estimate's uncertainty carried through the pair's Jacobian, must stay below the
       chi-square(6) 1 - 1e-4 quantile (27.9). Before that, the pair is folded in and must
       fit the estimate it produced below the same bound;
    4. *fallback and refit*: when a move commanded through a fresh estimate made the residual
       grow (its size ``mm + 100 mm/rad · rad``, beyond ``3√2`` noise standard deviations)
       although the pairs fixed the rotation about every axis, that estimate and its pair are
       dropped and the previous estimate is used again. A refused pair has the kept pairs and
       itself refitted with leave-one-out rejection (:meth:`_robust`); the new pair is taken
       where leaving an older one out made it fit, or where the estimate had stalled (the
       residual did not halve); a stalled estimate whose refit cannot tell which pairs are
       wrong restarts from the initial calibration and the new pair alone. Both count as
       fallbacks.

    **A bad frame.** After a refused pair the next one starts from the measurement before the
    refused pair's end (once: :meth:`observe`), so a bad frame at that end spoils one pair,
    not two. Each trial keeps a window of its last ``window`` measurements (12 numbers each)
    and which pairs between them are in the estimate; after a refused pair and in
    :meth:`finish` each measurement of the window is left out in turn, and the fit without the
    one the motions accuse is adopted (:meth:`_drop_bad_measurement`). :meth:`finish` (called
    by :meth:`RefinedCalibration.of` and by the engines when their trials end) then tests every
    kept pair against the fit without it, dropping the worst beyond the chi-square bound until
    all pass. Pairs left out so count in :attr:`outliers`. Memory per trial is fixed: the sums
    (twice), the window and its flags, the ends of the last ``window`` refused pairs; a pair
    older than the window stays in the sums, no longer removable.

    **Model error.** When at least ``mismatch_min`` informative pairs were refused or dropped,
    they are more than half of the informative pairs and they do not all touch one
    measurement, the measured motions do not match the commanded ones whatever ``X`` is (a
    tracker scale, a robot model error): :attr:`model_error` is set for that trial and
    :meth:`model_error_message` says so, with the length and angle ratios of the measured to
    the commanded motions where the pairs show them; the loop and the engines stop it as
    ``model_mismatch``.
    """

    def __init__(self, strategy: Strategy, T_tcp_tool_est: Array) -> None:
        super().__init__(strategy, T_tcp_tool_est)
        o = strategy.refine.with_noise(0.05, 0.05)
        self.opt = o
        n, w = self.n, o.window
        assert o.noise_mm is not None and o.noise_deg is not None
        self.sig_mm = float(o.noise_mm)
        self.sig_rad = math.radians(o.noise_deg)
        self.X0 = self.X.copy()
        self.X_prev = self.X.copy()
        self.stats = np.zeros((n, _NSTAT))
        self.stats_prev = np.zeros((n, _NSTAT))
        #: The window: each trial's last ``window`` measurements as rotation vectors and
        #: translations (``B`` then ``M``, 12 numbers; measurement ``j`` in slot
        #: ``j % window``), how many it has seen, and whether the pair that ends at each slot
        #: (from the measurement before it) is in the estimate.
        self.meas = np.zeros((n, w, 12))
        self.seen = np.zeros(n, dtype=np.int64)
        self.kept = np.zeros((n, w), dtype=bool)
        self.kept_prev = np.zeros((n, w), dtype=bool)
        #: Whether the pair that ends at a slot starts two measurements before it (the one in
        #: between was refused: see :meth:`observe`).
        self.skip = np.zeros((n, w), dtype=bool)
        self.held = np.zeros(n, dtype=bool)
        self.ref_idx = np.zeros(n, dtype=np.int64)  # index of the measurement pairs start from
        #: The first and last measurement index of each trial's last ``window`` refused or
        #: dropped pairs (-1: none), for the model-error test.
        self.bad_ends = np.full((n, w, 2), -1, dtype=np.int64)
        self.bad_count = np.zeros(n, dtype=np.int64)
        self.last_slot = np.zeros(n, dtype=np.intp)
        self.last_B = np.zeros((n, 4, 4))
        self.last_M = np.zeros((n, 4, 4))
        self.last_err = np.zeros((n, 2))
        self.has_last = np.zeros(n, dtype=bool)
        self.fresh = np.zeros(n, dtype=bool)
        self.finished = np.zeros(n, dtype=bool)
        #: Pairs with enough motion to count (guard 1), and pairs dropped as outliers by a
        #: leave-one-out refit (guard 4, :meth:`finish`).
        self.informative = np.zeros(n, dtype=np.int32)
        self.outliers = np.zeros(n, dtype=np.int32)
        # Σ log(measured / commanded) and counts, of lengths and of angles (for the message)
        self.ratios = np.zeros((n, 4))
        self.w0 = 1.0 / (2.0 * math.radians(o.prior_deg) ** 2)
        self.wt0 = 1.0 / o.prior_mm**2
        self.wr0 = 1.0 / math.radians(o.prior_deg) ** 2

    # ---- one pair: weights, statistics, residual, Jacobian -------------------------------

    def _pair_weights(self, tC: Array, thC: Array) -> tuple[Array, Array, Array]:
        """Weights (1/variance per component) of a pair's translation, of its translation as
        a direction for the Kabsch start (inflated by ``θ_C·prior_mm``: the lever
        ``(R_C - I) t_X`` it carries is uncertain by that much there) and of its rotation
        vector."""
        rel = self.opt.motion_rel
        s_t2 = 2.0 * self.sig_mm**2 + (rel * np.linalg.norm(tC, axis=-1)) ** 2
        s_r2 = 2.0 * self.sig_rad**2 + (rel * thC) ** 2
        s_l2 = s_t2 + (thC * self.opt.prior_mm) ** 2
        return 1.0 / s_t2, 1.0 / s_l2, 1.0 / s_r2

    def _records(self, C: Array, A: Array, wC: Array, wA: Array) -> Array:
        """The pairs (k, 14) as the window keeps them."""
        w_t, _, w_r = self._pair_weights(C[:, :3, 3], np.linalg.norm(wC, axis=-1))
        return np.concatenate(
            [wC, C[:, :3, 3], wA, A[:, :3, 3], w_t[:, None], w_r[:, None]], axis=-1
        )

    @staticmethod
    def _unpack(rec: Array) -> tuple[Array, Array, Array, Array, Array, Array, Array]:
        """ω_C, t_C, ω_A, t_A, w_t, w_r and ``L = R_C - I`` of pairs (k, 14)."""
        c, d, a, b = rec[:, 0:3], rec[:, 3:6], rec[:, 6:9], rec[:, 9:12]
        L = _rotmat(c) - np.eye(3)
        return c, d, a, b, rec[:, 12], rec[:, 13], L

    def _pair_stats(self, rec: Array) -> Array:
        """The statistics (k, 104) of pairs (k, 14)."""
        c, d, a, b, w_t, w_r, L = self._unpack(rec)
        k = rec.shape[0]
        w_l = 1.0 / (1.0 / w_t + (np.linalg.norm(c, axis=-1) * self.opt.prior_mm) ** 2)
        Lb = L[:, :, :, None] * b[:, None, None, :]
        st = np.zeros((k, _NSTAT))
        st[:, _HR] = (w_r[:, None, None] * c[:, :, None] * a[:, None, :]).reshape(k, 9)
        st[:, _HT] = (w_t[:, None, None] * d[:, :, None] * b[:, None, :]).reshape(k, 9)
        st[:, _T3] = (w_t[:, None, None, None] * Lb).reshape(k, 27)
        st[:, _P] = (w_t[:, None, None] * np.swapaxes(L, -1, -2) @ L).reshape(k, 9)
        st[:, _U] = w_t[:, None] * np.einsum("kba,kb->ka", L, d)
        S = w_r[:, None, None] * a[:, :, None] * a[:, None, :]
        S += w_t[:, None, None] * b[:, :, None] * b[:, None, :]
        st[:, _S] = S.reshape(k, 9)
        st[:, _K] = w_r * np.sum(c * c, axis=-1) + w_t * np.sum(d * d, axis=-1)
        st[:, _HTL] = (w_l[:, None, None] * d[:, :, None] * b[:, None, :]).reshape(k, 9)
        st[:, _T3L] = (w_l[:, None, None, None] * Lb).reshape(k, 27)
        st[:, _M] = 1.0
        return st

    def _pair_residual(self, rec: Array, X: Array) -> tuple[Array, Array, Array]:
        """Per pair under the estimates ``X`` (k, 4, 4): the residual (k, 6: rotation, then
        translation), its Jacobian (k, 6, 6) with respect to a rotation of ``X`` about the
        TCP axes and a translation along them, and the variance of each component (k, 6)."""
        c, d, a, b, w_t, w_r, L = self._unpack(rec)
        R, t = X[:, :3, :3], X[:, :3, 3]
        Ra = np.einsum("kij,kj->ki", R, a)
        Rb = np.einsum("kij,kj->ki", R, b)
        e = np.concatenate([Ra - c, Rb - d - np.einsum("kij,kj->ki", L, t)], axis=-1)
        J = np.zeros((rec.shape[0], 6, 6))
        J[:, :3, :3] = -_skew(Ra)
        J[:, 3:, :3] = -_skew(Rb)
        J[:, 3:, 3:] = -L
        var = np.concatenate(
            [np.repeat(1.0 / w_r[:, None], 3, 1), np.repeat(1.0 / w_t[:, None], 3, 1)], 1
        )
        return e, J, var

    # ---- the fit from summed statistics, batched over rows --------------------------------

    def _terms(self, stats: Array, X: Array) -> tuple[Array, Array]:
        """``Q[n, j, k, p] = Σ_m R_jm T3[k, p, m]`` (the lever terms under the rotation of
        ``X``, flattened to (k, 3, 9)) and ``Σ w_t Lᵀ R_X t_A`` (k, 3), shared by the cost,
        its gradient and its information."""
        k = stats.shape[0]
        T3 = stats[:, _T3].reshape(k, 9, 3)  # (k p) x m
        Q = X[:, :3, :3] @ np.swapaxes(T3, -1, -2)  # j x (k p)
        Qr = Q.reshape(k, 3, 3, 3)
        RT3 = Qr[:, 0, 0] + Qr[:, 1, 1] + Qr[:, 2, 2]  # Σ_j Q[j, j, p]
        return Q, RT3

    def _cost(self, stats: Array, X: Array, X0: Array) -> tuple[Array, Array]:
        """The cost of the pairs (``Σ w |e|²``) and of the prior at ``X`` (k,) each."""
        k = stats.shape[0]
        _, RT3 = self._terms(stats, X)
        R, t = X[:, :3, :3], X[:, :3, 3]
        P = stats[:, _P].reshape(k, 3, 3)
        Hrt = (stats[:, _HR] + stats[:, _HT]).reshape(k, 3, 3)
        cost = (
            np.trace(stats[:, _S].reshape(k, 3, 3), axis1=1, axis2=2)
            + stats[:, _K]
            + np.sum(t * (P @ t[..., None])[..., 0], axis=-1)
            - 2.0 * np.sum(R * Hrt, axis=(1, 2))
            - 2.0 * np.sum(RT3 * t, axis=-1)
            + 2.0 * np.sum(stats[:, _U] * t, axis=-1)
        )
        # the prior: chordal in the rotation (the Kabsch start's ``w0 tr(Rᵀ R*)``: 2(1 - cos φ)
        # per unit weight, whose pull is bounded by ``sin φ`` however far the data take the
        # estimate from it), quadratic in the translation
        Q0 = R @ np.swapaxes(X0[:, :3, :3], -1, -2)
        dt = t - X0[:, :3, 3]
        prior = self.wr0 * (3.0 - np.trace(Q0, axis1=1, axis2=2)) + self.wt0 * np.sum(dt * dt, -1)
        return np.maximum(cost, 0.0), prior

    def _normal(self, stats: Array, X: Array, X0: Array) -> tuple[Array, Array, Array, Array]:
        """Gauss-Newton information ``H`` (k, 6, 6) and gradient ``g`` (k, 6) of the cost at
        ``X``, the prior included, and the cost of the pairs alone and of the prior (k,).

        With ``e_r = R a - c``, ``e_t = R b - d - L t`` and ``R <- exp([δ]) R``: ``J_r = [-[Ra]×,
        0]``, ``J_t = [-[Rb]×, -L]``; every sum over the pairs is a contraction of the
        statistics with ``R`` and ``t`` (the cross products written out)."""
        k = stats.shape[0]
        Hrt = (stats[:, _HR] + stats[:, _HT]).reshape(k, 3, 3)
        P = stats[:, _P].reshape(k, 3, 3)
        u = stats[:, _U]
        S = stats[:, _S].reshape(k, 3, 3)
        R, t = X[:, :3, :3], X[:, :3, 3]
        Q, RT3 = self._terms(stats, X)
        Qr = Q.reshape(k, 3, 3, 3)
        trS = np.trace(S, axis1=1, axis2=2)
        H = np.zeros((k, 6, 6))
        H[:, :3, :3] = R @ (trS[:, None, None] * np.eye(3) - S) @ np.swapaxes(R, -1, -2)
        # Σ w_t [R b]×ᵀ L, i.e. -ε_ijk Q[j, k, p]
        Hdt = -_vee_pairs(Qr)
        H[:, :3, 3:] = Hdt
        H[:, 3:, :3] = np.swapaxes(Hdt, -1, -2)
        H[:, 3:, 3:] = P
        g = np.zeros((k, 6))
        # Σ w_r c × (R a) + w_t d × (R b) - w_t (R b) × (L t)
        Qt = (Q.reshape(k, 9, 3) @ t[..., None])[..., 0].reshape(k, 3, 3)
        g[:, :3] = _vee(Hrt @ np.swapaxes(R, -1, -2)) - _vee(Qt)
        g[:, 3:] = -RT3 + u + (P @ t[..., None])[..., 0]
        cost, prior = self._cost(stats, X, X0)
        Q0 = R @ np.swapaxes(X0[:, :3, :3], -1, -2)
        H[:, :3, :3] += self.wr0 * np.eye(3)
        H[:, 3:, 3:] += self.wt0 * np.eye(3)
        g[:, :3] -= self.wr0 * 0.5 * _vee(Q0)  # sin φ · axis of R R*ᵀ
        g[:, 3:] += self.wt0 * (t - X0[:, :3, 3])
        return H, g, cost, prior

    def _solve(self, stats: Array, X0: Array, X_start: Array) -> Array:
        """The estimates of ``X`` from summed statistics and priors, batched (k rows): the
        alternations, then the Gauss-Newton steps of the joint cost."""
        k = stats.shape[0]
        Hr = stats[:, _HR].reshape(k, 3, 3)
        Htl = stats[:, _HTL].reshape(k, 3, 3)
        T3l = np.swapaxes(stats[:, _T3L].reshape(k, 3, 3, 3), -1, -2).reshape(k, 9, 3)
        P = stats[:, _P].reshape(k, 3, 3) + self.wt0 * np.eye(3)
        u = stats[:, _U]
        R0, t0 = X0[:, :3, :3], X0[:, :3, 3]
        t = X_start[:, :3, 3].copy()
        X = X_start.copy()
        for _ in range(_ALTERNATIONS):
            H = Hr + Htl + (T3l @ t[..., None]).reshape(k, 3, 3) + self.w0 * R0
            X[:, :3, :3] = _polar(H)
            _, RT3 = self._terms(stats, X)
            t = np.asarray(
                np.linalg.solve(P, (RT3 - u + self.wt0 * t0)[..., None])[..., 0], dtype=np.float64
            )
        X = tf.make_pose(X[:, :3, :3], t)
        ok = np.all(np.isfinite(X), axis=(1, 2))
        if not ok.all():
            return X
        for _ in range(_GAUSS_NEWTON):
            Hn, g, cost, prior = self._normal(stats, X, X0)
            with np.errstate(all="ignore"):
                step = -np.linalg.solve(Hn, g[..., None])[..., 0]
            step = np.where(np.isfinite(step), step, 0.0)
            Xn = tf.make_pose(
                _rotmat(np.asarray(step[:, :3], dtype=np.float64)) @ X[:, :3, :3],
                X[:, :3, 3] + step[:, 3:],
            )
            cost_n, prior_n = self._cost(stats, Xn, X0)
            better = cost_n + prior_n <= cost + prior
            X = np.where(better[:, None, None], Xn, X)
        return X

    def _inflation(self, stats: Array, cost: Array) -> Array:
        """``max(1, χ²/dof)`` of fits (k,), ``dof = 6 (pairs - 1)``; 1 below two pairs."""
        m = stats[:, _M]
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(m >= 2.0, cost / (6.0 * (m - 1.0)), 1.0)
        return np.asarray(np.maximum(np.nan_to_num(f, nan=1.0, posinf=1.0), 1.0))

    def _covariance(self, stats: Array, X: Array, X0: Array) -> Array:
        """Covariances (k, 6, 6) of estimates ``X`` fitted to ``stats``: the inverse of the
        joint information at ``X`` (prior included) times :meth:`_inflation`."""
        H, _, cost, _ = self._normal(stats, X, X0)
        with np.errstate(all="ignore"):
            cov = np.linalg.inv(H)
        return np.asarray(cov * self._inflation(stats, cost)[:, None, None])

    def _predicted_chi2(self, stats: Array, X: Array, X0: Array, rec: Array) -> Array:
        """Per row, the normalised residual of pair ``rec`` under the estimate ``X`` fitted to
        ``stats`` (which must not hold that pair): ``eᵀ (V + J Σ Jᵀ)⁻¹ e``, ``V`` the pair's
        noise and ``Σ`` the estimate's covariance, both scaled by the fit's inflation."""
        H, _, cost, _ = self._normal(stats, X, X0)
        f = self._inflation(stats, cost)
        e, J, var = self._pair_residual(rec, X)
        with np.errstate(all="ignore"):
            cov = np.linalg.inv(H)
            Sm = J @ cov @ np.swapaxes(J, -1, -2) + var[:, :, None] * np.eye(6)
            chi2 = np.einsum(
                "ki,ki->k", e, np.linalg.solve(Sm * f[:, None, None], e[..., None])[..., 0]
            )
        return np.asarray(np.where(np.isfinite(chi2), chi2, np.inf))

    def _complete(self, stats: Array, X: Array) -> NDArray[np.bool_]:
        """Whether the pairs alone fix the rotation of ``X`` about every axis to better than
        ``1/min_info`` rad: the smallest eigenvalue of the rotation block of their information,
        the translation eliminated without its prior, is at least ``min_info²``. One screw
        motion leaves the turn about its own axis free (the lever of a translation it carries
        can absorb it); two about different axes, or translations in two directions, fix it.
        """
        H, _, _, _ = self._normal(stats, X, X)
        F = H[:, :3, :3] - self.wr0 * np.eye(3)
        P = H[:, 3:, 3:] - self.wt0 * np.eye(3)
        with np.errstate(all="ignore"):
            Pp = np.linalg.pinv(np.where(np.isfinite(P), P, 0.0), rcond=1e-10, hermitian=True)
            F = F - H[:, :3, 3:] @ Pp @ H[:, 3:, :3]
        F = 0.5 * (F + np.swapaxes(F, -1, -2))
        ev = np.linalg.eigvalsh(np.where(np.isfinite(F), F, 0.0))[:, 0]
        return np.asarray((stats[:, _M] >= 1.0) & (ev >= self.opt.min_info**2))

    # ---- the strategy -------------------------------------------------------------------

    def _moves(self, ids: Ids, B: Array, M: Array, R: Array, moves: int) -> Array:
        self.observe(ids, B, M, R)
        return np.asarray(law.correction(self.X[ids], R, self.strategy.gain), dtype=np.float64)

    def observe(self, ids: ArrayLike, B: Array, M: Array, R: Array) -> None:
        """Learn from measurements ``M`` (k, 4, 4) at controller poses ``B`` (k, 4, 4), with
        residuals ``R``, of trials ``ids`` without computing a move: :meth:`correct` does it
        at every move; a caller may add the measurement a trial stopped on (the pair of the
        last move) before :meth:`finish`.

        The pair of each trial runs from its last measurement to this one, except after a
        refused pair: then it runs from the measurement before the refused pair's end, once,
        so that one bad frame spoils one pair, not two (the pair that skips it is clean)."""
        ids = np.asarray(ids, dtype=np.intp).reshape(-1)
        if ids.size == 0:
            return
        w = self.opt.window
        err = np.stack([tf.translation_norm(R), tf.rotation_angle(R)], axis=-1)
        slot = (self.seen[ids] % w).astype(np.intp)
        self.kept[ids, slot] = False  # the slot's old pair left the window before
        self.skip[ids, slot] = self.held[ids]
        refused = np.zeros(ids.size, dtype=bool)
        known = self.has_last[ids]
        if known.any():
            refused[known] = self._learn(ids[known], B[known], M[known], err[known], slot[known])
        # the new measurement replaces the oldest: the pairs that started there leave the
        # window (their statistics stay in the sums)
        full = self.seen[ids] >= w
        f, nxt, nn = ids[full], (slot[full] + 1) % w, (slot[full] + 2) % w
        self.kept[f, nxt] = False
        self.kept[f, nn] &= ~self.skip[f, nn]
        self.meas[ids, slot] = np.concatenate(
            [_rotvec(B), B[:, :3, 3], _rotvec(M), M[:, :3, 3]], axis=-1
        )
        self.seen[ids] += 1
        # a refused pair may accuse an older measurement (the pairs on both sides of a bad
        # frame, the first of them taken while nothing could test it): see whether leaving one
        # out of the window explains the data
        self._drop_bad_measurement(ids[refused & (self.seen[ids] >= 4)])
        self._flag_mismatch(ids)
        hold = refused & ~self.held[ids]
        go = ids[~hold]
        self.last_B[go], self.last_M[go] = B[~hold], M[~hold]
        self.ref_idx[go] = self.seen[go] - 1
        self.last_err[ids] = err
        self.held[ids] = hold
        self.has_last[ids] = True
        self.finished[ids] = False

    def _learn(self, ids: Ids, B: Array, M: Array, err: Array, slot: Ids) -> NDArray[np.bool_]:
        """Test and fold in the pair of each trial's move (class doc); returns which
        informative pairs were refused."""
        # the residual's size, translation and rotation together (the rotation at the lever of
        # a typical tool): a step that trades a large translation for a little rotation is
        # progress
        size = err[:, 0] + _LEVER_MM * err[:, 1]
        last = self.last_err[ids, 0] + _LEVER_MM * self.last_err[ids, 1]
        margin = 3.0 * math.sqrt(2.0) * (self.sig_mm + _LEVER_MM * self.sig_rad)
        grew = size > last + margin
        # guard 4: a fresh estimate whose move made things worse is dropped with its pair, when
        # the pairs fixed the rotation in full (from fewer, a step can go wrong on good data)
        back = grew & self.fresh[ids]
        if back.any():
            back[back] = self._complete(self.stats[ids[back]], self.X[ids[back]])
        if back.any():
            g = ids[back]
            self.X[g], self.stats[g] = self.X_prev[g], self.stats_prev[g]
            self.kept[g] = self.kept_prev[g] & self._in_window(g)
            self.kept[g, self.last_slot[g]] = False
            self.fallbacks[g] += 1
            self.updates[g] -= 1
        # an older estimate that no longer makes progress is in doubt: a pair it cannot explain
        # then leads to a refit instead of being refused
        stalled = (size > 0.5 * last + margin) & ~back
        self.fresh[ids] = False
        C = tf.compose(tf.inverse(self.last_B[ids]), B)
        A = tf.compose(tf.inverse(self.last_M[ids]), M)
        wC, wA = _rotvec(C), _rotvec(A)  # once per pair: the tests and the fit share them
        info, ok = self._consistent(C, A, wC, wA)
        self.informative[ids[info]] += 1
        self._note_ratios(ids[info], C[info], A[info], wC[info], wA[info])
        self.rejected[ids[info & ~ok]] += 1
        refused = info & ~ok
        use = info & ok
        if use.any():
            refused[use] = ~self._fold(
                ids[use], self._records(C[use], A[use], wC[use], wA[use]), stalled[use], slot[use]
            )
        r = np.flatnonzero(refused)
        self._note_bad(ids[r], self.ref_idx[ids[r]], self.seen[ids[r]])
        return refused

    def _fold(self, u: Ids, rec: Array, doubt: NDArray[np.bool_], slot: Ids) -> NDArray[np.bool_]:
        """Test pairs ``rec`` of trials ``u`` (guards 3 and 4), fold in those that pass and
        return which did."""
        st = self._pair_stats(rec)
        old = self.stats[u]
        determined = self._complete(old, self.X[u])
        fits = np.ones(u.size, dtype=bool)
        if determined.any():  # guard 3: the pair against the estimate it has not entered
            d = np.flatnonzero(determined)
            fits[d] = self._predicted_chi2(old[d], self.X[u[d]], self.X0[u[d]], rec[d]) <= _CHI2_6
        new_stats = old + st
        X_new = self._solve(new_stats, self.X0[u], self.X[u])
        finite = np.all(np.isfinite(X_new), axis=(1, 2))
        fits &= finite
        loose = ~determined & finite
        if loose.any():  # before that: the pair against the estimate it produced
            e, _, var = self._pair_residual(rec[loose], X_new[loose])
            fits[loose] &= np.sum(e * e / var, axis=-1) <= _CHI2_6
        keep_new = np.broadcast_to(fits[:, None], (u.size, 1)).copy()
        kept = np.concatenate([self.kept[u], keep_new], axis=1)
        restart = np.zeros(u.size, dtype=bool)
        retry = ~fits & np.any(self.kept[u], axis=1)
        if retry.any():  # guard 4: refit the kept pairs and this one, leaving out outliers
            r = np.flatnonzero(retry)
            recs = np.concatenate([self._window_pairs(u[r]), rec[r, None]], axis=1)
            keep_r = np.concatenate([self.kept[u[r]], np.ones((r.size, 1), bool)], axis=1)
            X_r, stats_r, keep_r = self._robust(new_stats[r], recs, keep_r, self.X0[u[r]], X_new[r])
            agree = self._agree(recs, keep_r, X_r)
            dropped = np.any(kept[r, :-1] & ~keep_r[:, :-1], axis=1)
            # the new pair is taken where leaving out an older one made it fit, or where the
            # estimate had stalled (then the refit is what the stall asks for)
            took = keep_r[:, -1] & agree & (dropped | doubt[r])
            # a stalled estimate whose refit cannot tell which pairs are wrong, or leaves too
            # few: the estimate is the suspect, the new pair starts a fit of its own
            alone = ~took & doubt[r] & (~agree | (keep_r[:, :-1].sum(axis=1) < 2))
            if alone.any():  # restart from the prior and this pair alone
                a = r[alone]
                X_a = self._solve(st[a], self.X0[u[a]], self.X0[u[a]])
                e, _, var = self._pair_residual(rec[a], X_a)
                good = np.all(np.isfinite(X_a), axis=(1, 2)) & (np.sum(e * e / var, -1) <= _CHI2_6)
                X_r[alone], stats_r[alone] = X_a, st[a]
                keep_r[alone] = False
                keep_r[alone, -1] = good
                restart[a] = good
                took[alone] = good
            t_ = r[took]
            gone = kept[t_, :-1] & ~keep_r[took, :-1] & ~restart[t_, None]
            self.outliers[u[t_]] += np.sum(gone, axis=1)
            rr, ss = np.nonzero(gone)
            if rr.size:
                tr = u[t_][rr]
                end = self._slot_index(tr, ss)
                self._note_bad(tr, end - 1 - self.skip[tr, ss], end)
            X_new[t_], new_stats[t_], kept[t_] = X_r[took], stats_r[took], keep_r[took]
            fits[t_] = True
            self.fallbacks[u[t_]] += 1
        self.rejected[u[~fits]] += 1
        a = np.flatnonzero(fits)
        if a.size == 0:
            return fits
        ua = u[a]
        self.X_prev[ua], self.stats_prev[ua], self.kept_prev[ua] = (
            self.X[ua],
            self.stats[ua],
            self.kept[ua],
        )
        self.X[ua], self.stats[ua] = X_new[a], new_stats[a]
        self.kept[ua] = kept[a, :-1]
        self.kept[ua, slot[a]] = kept[a, -1]
        self.last_slot[ua] = slot[a]
        self.fresh[ua] = True
        self.updates[ua] += 1
        return fits

    def _robust(
        self, stats: Array, recs: Array, keep: NDArray[np.bool_], X0: Array, X_start: Array
    ) -> tuple[Array, Array, NDArray[np.bool_]]:
        """Leave-one-out refit of rows with statistics ``stats`` that hold the pairs ``recs``
        (k, w, 14) where ``keep``: while the worst pair's residual under the fit without it
        (:meth:`_predicted_chi2`; judged only where the other pairs fix the rotation of ``X``
        on their own, :meth:`_complete`) exceeds the chi-square bound, it is dropped and the
        rest refitted. Returns the fits, their statistics and ``keep``."""
        stats, keep = stats.copy(), keep.copy()
        X = self._solve(stats, X0, X_start)
        for _ in range(recs.shape[1]):
            chi2 = np.full(keep.shape, -np.inf)
            several = keep.sum(axis=1) >= 2
            for j in range(recs.shape[1]):
                m = np.flatnonzero(keep[:, j] & several)
                if m.size == 0:
                    continue
                rest = stats[m] - self._pair_stats(recs[m, j])
                judged = self._complete(rest, X[m])  # the others alone fix the rotation
                m, rest = m[judged], rest[judged]
                if m.size:
                    X_loo = self._solve(rest, X0[m], X[m])
                    chi2[m, j] = self._predicted_chi2(rest, X_loo, X0[m], recs[m, j])
            worst = np.argmax(chi2, axis=1)
            drop = np.flatnonzero(chi2[np.arange(keep.shape[0]), worst] > _CHI2_6)
            if drop.size == 0:
                break
            w = worst[drop]
            keep[drop, w] = False
            stats[drop] -= self._pair_stats(recs[drop, w])
            X[drop] = self._solve(stats[drop], X0[drop], X[drop])
        return X, stats, keep

    def _agree(self, recs: Array, keep: NDArray[np.bool_], X: Array) -> NDArray[np.bool_]:
        """Per row, whether every kept pair of ``recs`` (k, w, 14) fits the estimate ``X``
        below the chi-square bound (its own noise only) and ``X`` is finite."""
        ok = np.all(np.isfinite(X), axis=(1, 2))
        for j in range(recs.shape[1]):
            m = np.flatnonzero(keep[:, j] & ok)
            if m.size:
                e, _, var = self._pair_residual(recs[m, j], X[m])
                ok[m] &= np.sum(e * e / var, axis=-1) <= _CHI2_6
        return ok

    # ---- the window ----------------------------------------------------------------------

    def _in_window(self, rows: Ids) -> NDArray[np.bool_]:
        """(k, w): the slots whose pair has both its measurements in the window."""
        w = self.opt.window
        s = np.arange(w)[None, :]
        seen = self.seen[rows][:, None]
        j = seen - 1 - (seen - 1 - s) % w  # the measurement in each slot (< 0: none yet)
        start = j - 1 - self.skip[rows]
        return np.asarray((j >= 0) & (start >= np.maximum(seen - w, 0)))

    def _pairs_between(
        self, P0: Array, P1: Array
    ) -> tuple[Array, NDArray[np.bool_], NDArray[np.bool_]]:
        """The pairs (k, 14) from window entries ``P0`` to ``P1`` (k, 12), whether each is
        informative (guard 1) and whether it passes guard 2 as well."""
        B0 = tf.pose_from_rotvec(P0[:, 0:3], P0[:, 3:6])
        B1 = tf.pose_from_rotvec(P1[:, 0:3], P1[:, 3:6])
        M0 = tf.pose_from_rotvec(P0[:, 6:9], P0[:, 9:12])
        M1 = tf.pose_from_rotvec(P1[:, 6:9], P1[:, 9:12])
        C = tf.compose(tf.inverse(B0), B1)
        A = tf.compose(tf.inverse(M0), M1)
        wC, wA = _rotvec(C), _rotvec(A)
        info, ok = self._consistent(C, A, wC, wA)
        return self._records(C, A, wC, wA), np.asarray(info), np.asarray(info & ok)

    def _window_pairs(self, rows: Ids) -> Array:
        """The pairs (k, w, 14) that end at each slot of the window of trials ``rows``, from
        the measurement before (two before where :attr:`skip`; meaningful where
        :meth:`_in_window`)."""
        w = self.opt.window
        out = np.zeros((rows.size, w, _NPAIR))
        for j in range(w):
            start = (j - 1 - self.skip[rows, j]) % w
            out[:, j], _, _ = self._pairs_between(self.meas[rows, start], self.meas[rows, j])
        return out

    def finish(self, ids: ArrayLike | None = None) -> None:
        """The final robust refit of trials ``ids`` (all by default), in blocks of 2048
        trials (class doc): first the measurement the window's motions contradict, if one
        does, then leave-one-out over the kept pairs. Idempotent until the trial learns
        again; the engines call it when their trials end, :meth:`RefinedCalibration.of`
        before it reads."""
        idx = np.arange(self.n) if ids is None else np.asarray(ids, dtype=np.intp).reshape(-1)
        idx = idx[~self.finished[idx]]
        self.finished[idx] = True
        for start in range(0, idx.size, 2048):
            block = idx[start : start + 2048]
            self._drop_bad_measurement(block[self.seen[block] >= 4])
            sel = block[self.kept[block].sum(axis=1) >= 2]
            if sel.size == 0:
                continue
            X, stats, keep = self._robust(
                self.stats[sel], self._window_pairs(sel), self.kept[sel], self.X0[sel], self.X[sel]
            )
            good = np.all(np.isfinite(X), axis=(1, 2))
            g = sel[good]
            self.outliers[g] += np.sum(self.kept[g] & ~keep[good], axis=1)
            self.X[g], self.stats[g], self.kept[g] = X[good], stats[good], keep[good]

    def _drop_bad_measurement(self, rows: Ids) -> None:
        """Leave each measurement of the window out in turn (its two pairs replaced by the
        pair that skips it). The best of these fits (least χ²) is adopted where it is
        consistent (its χ² within the chi-square quantile at 1 - 1e-4 of its degrees of
        freedom, the rotation fixed by its pairs) and the window's motions accuse that
        measurement: its pairs break the invariants of guard 2 and the fit without it breaks
        none, or leaving it out lowers the χ² beyond chance, measured on the scale of what is
        left (the F test at 1 - 1e-4, the scale at least a hundredth of the noise model's, which
        is a bound: a robot's relative error is usually well below it). The pairs it spoiled
        count as outliers."""
        if rows.size == 0:
            return
        w = self.opt.window
        k = rows.size
        L = np.minimum(self.seen[rows], w)  # measurements in the window
        first = self.seen[rows] <= w  # the window still holds the trial's first measurement
        order = (self.seen[rows][:, None] - L[:, None] + np.arange(w)[None, :]) % w
        E = self.meas[rows[:, None], order]  # (k, w, 12), oldest first
        rng = np.arange(w)[None, :]
        # q[:, i]: the pair from entry i-1 to i (i = 1 .. L-1); c[:, j]: from j-1 to j+1; with
        # whether each is used (guards 1 and 2) and whether it breaks guard 2
        q = np.zeros((k, w + 1, _NSTAT))
        fq = np.zeros((k, w + 1), dtype=bool)
        bq = np.zeros((k, w + 1), dtype=np.int32)
        c = np.zeros((k, w, _NSTAT))
        bc = np.zeros((k, w), dtype=np.int32)
        for i in range(1, w):
            rec, info, use = self._pairs_between(E[:, i - 1], E[:, i])
            here = i < L
            fq[:, i] = use & here
            bq[:, i] = info & ~use & here
            q[fq[:, i], i] = self._pair_stats(rec[fq[:, i]])
            if i < w - 1:
                rec, info, use = self._pairs_between(E[:, i - 1], E[:, i + 1])
                here = i + 1 < L
                c[use & here, i] = self._pair_stats(rec[use & here])
                bc[:, i] = info & ~use & here
        # the statistics of the pairs older than the window: the sums less the kept window pairs
        recs = self._window_pairs(rows)
        kept = self.kept[rows] & self._in_window(rows)
        base = self.stats[rows].copy()
        for j in range(w):
            m = np.flatnonzero(kept[:, j])
            base[m] -= self._pair_stats(recs[m, j])
        every = base + q.sum(axis=1)
        broken = bq.sum(axis=1)
        X_all = self._solve(every, self.X0[rows], self.X[rows])
        _, _, cost_all, _ = self._normal(every, X_all, self.X0[rows])
        best = np.full(k, np.inf)
        best_X = self.X[rows].copy()
        best_stats = self.stats[rows].copy()
        best_j = np.full(k, -1)
        best_broken = np.zeros(k, dtype=np.int32)
        for j in range(w):
            ok = (j < L) & ((j > 0) | first)
            st = every - q[:, j] - q[:, j + 1] + c[:, j]
            m = np.flatnonzero(ok & (st[:, _M] >= 2.0))
            if m.size == 0:
                continue
            Xj = self._solve(st[m], self.X0[rows[m]], X_all[m])
            _, _, cost, _ = self._normal(st[m], Xj, self.X0[rows[m]])
            cost = np.where(
                self._complete(st[m], Xj) & np.all(np.isfinite(Xj), axis=(1, 2)), cost, np.inf
            )
            better = cost < best[m]
            b = m[better]
            best[b], best_X[b], best_stats[b], best_j[b] = cost[better], Xj[better], st[b], j
            best_broken[b] = (broken - bq[:, j] - bq[:, j + 1] + bc[:, j])[b]
        dof = 6.0 * (best_stats[:, _M] - 1.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            bound = chi2_dist.isf(1e-4, np.maximum(dof, 1.0))
            scale = np.maximum(best / np.maximum(dof, 1.0), 0.01)
            f_stat = (cost_all - best) / 6.0 / scale
            f_bound = f_dist.isf(1e-4, 6.0, np.maximum(dof, 1.0))
        accused = ((broken > 0) & (best_broken == 0)) | (f_stat > f_bound)
        adopt = (best_j >= 0) & (best <= bound) & accused
        if not adopt.any():
            return
        a = np.flatnonzero(adopt)
        ra, ja = rows[a], best_j[a]
        spoiled = fq[a, ja].astype(np.int32) + fq[a, ja + 1].astype(np.int32)
        self.outliers[ra] += spoiled
        # what is held against the data now: the pairs on both sides of the bad measurement
        self.bad_ends[ra] = -1
        self.bad_count[ra] = 0
        bad_idx = self.seen[ra] - L[a] + ja  # the bad measurement's index
        for side, pair in ((0, ja), (1, ja + 1)):
            has = np.flatnonzero((pair >= 1) & (pair < L[a]))
            if has.size:
                m = bad_idx[has] - 1 + side
                self._note_bad(ra[has], m, m + 1)
        self.X[ra], self.stats[ra] = best_X[a], best_stats[a]
        # the window pairs now in the estimate: the consecutive ones but the two that touch the
        # bad measurement (the pair that skips it is in the sums, not in the window)
        slot_of = order[a]  # (a, w): slot of each entry
        keep = fq[a, :w] & (rng != ja[:, None]) & (rng != ja[:, None] + 1)
        self.kept[ra] = False
        self.skip[ra] = False
        rr, ii = np.nonzero(keep)
        self.kept[ra[rr], slot_of[rr, ii]] = True

    def _consistent(
        self, C: Array, A: Array, wC: Array, wA: Array
    ) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        """(informative, consistent) per row: guards 1 and 2 (invariants) of the class doc."""
        o, k = self.opt, self.opt.consistency_sigma
        tC, tA = C[:, :3, 3], A[:, :3, 3]
        thC, thA = np.linalg.norm(wC, axis=-1), np.linalg.norm(wA, axis=-1)
        nC, nA = np.linalg.norm(tC, axis=-1), np.linalg.norm(tA, axis=-1)
        s_t = np.sqrt(2.0 * self.sig_mm**2 + (o.motion_rel * nC) ** 2)
        s_r = np.sqrt(2.0 * self.sig_rad**2 + (o.motion_rel * thC) ** 2)
        info = (nC >= o.min_info * math.sqrt(2.0) * self.sig_mm) | (
            thC >= o.min_info * math.sqrt(2.0) * self.sig_rad
        )
        ok = np.abs(thC - thA) <= k * s_r
        screw = thC > 10.0 * s_r
        with np.errstate(divide="ignore", invalid="ignore"):
            dC = np.einsum("ki,ki->k", tC, wC) / thC
            dA = np.einsum("ki,ki->k", tA, wA) / thA
            tol_d = k * np.sqrt(s_t**2 + (nC * s_r / thC) ** 2)
        ok &= ~screw | (np.abs(dC - dA) <= tol_d)
        ok &= np.abs(nC - nA) <= k * s_t + thC * o.lever_mm
        return info, ok

    # ---- model error --------------------------------------------------------------------

    def _note_ratios(self, ids: Ids, C: Array, A: Array, wC: Array, wA: Array) -> None:
        """Add the logs of measured / commanded lengths and angles of pairs where the motions
        show them whatever ``X`` is: the length of a translation without rotation, the
        translation along the screw axis, the rotation angle."""
        if ids.size == 0:
            return
        o = self.opt
        tC, tA = C[:, :3, 3], A[:, :3, 3]
        thC, thA = np.linalg.norm(wC, axis=-1), np.linalg.norm(wA, axis=-1)
        nC, nA = np.linalg.norm(tC, axis=-1), np.linalg.norm(tA, axis=-1)
        s_t = np.sqrt(2.0) * self.sig_mm
        s_r = np.sqrt(2.0) * self.sig_rad
        with np.errstate(divide="ignore", invalid="ignore"):
            dC = np.einsum("ki,ki->k", tC, wC) / thC
            dA = np.einsum("ki,ki->k", tA, wA) / thA
            straight = (thC * o.lever_mm <= 0.01 * nC) & (nC >= 100.0 * s_t)
            screw = ~straight & (thC >= 100.0 * s_r) & (np.abs(dC) >= 100.0 * s_t)
            length = np.where(straight, nA / nC, np.where(screw, dA / dC, np.nan))
            angle = np.where(thC >= 100.0 * s_r, thA / thC, np.nan)
            for col, r in ((0, length), (2, angle)):
                good = np.isfinite(r) & (r > 0.0)
                g = np.asarray(ids[good], dtype=np.intp)
                np.add.at(self.ratios[:, col], g, np.log(r[good]))
                np.add.at(self.ratios[:, col + 1], g, 1.0)

    def _slot_index(self, rows: Ids, slots: Ids) -> NDArray[np.int64]:
        """The index of the measurement in each slot ``slots`` of trials ``rows``."""
        seen = self.seen[rows]
        return np.asarray(seen - 1 - (seen - 1 - slots) % self.opt.window, dtype=np.int64)

    def _note_bad(self, rows: Ids, start: NDArray[np.int64], end: NDArray[np.int64]) -> None:
        """Remember the measurements of pairs refused or dropped (one per row: ``rows`` may
        repeat only across calls)."""
        for i in range(rows.size):  # a few per call: the trials whose pairs were refused
            r = rows[i]
            self.bad_ends[r, self.bad_count[r] % self.opt.window] = (start[i], end[i])
            self.bad_count[r] += 1

    def _flag_mismatch(self, ids: Ids) -> None:
        """Set :attr:`model_error` where at least ``mismatch_min`` informative pairs were
        refused or dropped, more than half of them, and they do not all touch one measurement
        (of those the window remembers): one bad frame spoils the pairs on both sides of it
        (and the pair that skips it, when its reference was the bad one), and is no model
        error."""
        bad = self.bad_count[ids]
        flag = (bad >= self.opt.mismatch_min) & (2 * bad > self.informative[ids])
        if not flag.any():
            return
        f = ids[flag]
        ends = self.bad_ends[f]  # (k, w, 2)
        cand = ends.reshape(f.size, -1)  # every measurement a remembered pair touches
        touch = (ends[:, None, :, 0] == cand[:, :, None]) | (
            ends[:, None, :, 1] == cand[:, :, None]
        )
        touch &= cand[:, :, None] >= 0
        shared = touch.sum(axis=2).max(axis=1)
        held = np.minimum(self.bad_count[f], self.opt.window)
        self.model_error[f[held - shared >= 1]] = True

    def model_error_message(self, i: int) -> str:
        if not self.model_error[i]:
            return ""
        bad = int(self.bad_count[i])
        what = []
        for col, noun, more, less in (
            (0, "lengths", "longer", "shorter"),
            (2, "rotations", "larger", "smaller"),
        ):
            s, m = self.ratios[i, col], self.ratios[i, col + 1]
            if m >= 1:
                pct = 100.0 * (math.exp(s / m) - 1.0)
                if abs(pct) >= 1.0:
                    what.append(
                        f"{noun} {abs(pct):.0f} % {more if pct > 0 else less} than commanded"
                    )
        detail = f": {', '.join(what)}" if what else ""
        return (
            "the measured motions do not match the commanded ones "
            f"({bad} of {int(self.informative[i])} moves inconsistent{detail}): "
            "tracker scale or robot model?"
        )

    # ---- what it ends with ---------------------------------------------------------------

    def covariance(self) -> Array:
        """Per trial, the covariance (n, 6, 6) of the estimate: its rotation about the TCP
        axes (rad) then its translation along them (mm), ``X_true ≈ (exp([δ]) R_X, t_X + τ)``
        (class doc)."""
        return self._covariance(self.stats, self.X, self.X0)

    def uncertainty(self) -> tuple[Array, Array]:
        """Per trial, the standard deviation (rad, mm) of the estimate about/along each axis
        of the TCP frame: the diagonal of :meth:`covariance`."""
        d = np.sqrt(np.clip(np.diagonal(self.covariance(), axis1=1, axis2=2), 0.0, None))
        return d[:, :3], d[:, 3:]


@dataclass(frozen=True, slots=True)
class RefinedCalibration:
    """The calibration a ``refine`` run ended with: a by-product worth saving.

    ``sd_rad`` / ``sd_mm``: standard deviation of the rotation (about the TCP axes) and of the
    translation (along them); ``covariance`` (6, 6) the joint one (rad, then mm; the
    ``sd`` are the roots of its diagonal); ``pairs`` the pairs in the estimate, ``rejected``
    the pairs refused, ``fallbacks`` the estimates dropped after a step that made things worse
    or refitted after a contradiction, ``outliers`` the pairs the leave-one-out refits left
    out; ``model_error`` why the motions did not fit any calibration (``""`` when they did).
    """

    T_tcp_tool: Array
    sd_rad: Array
    sd_mm: Array
    pairs: int
    rejected: int
    fallbacks: int
    covariance: Array | None = None
    outliers: int = 0
    model_error: str = ""

    @classmethod
    def of(cls, corrector: Corrector, i: int = 0) -> RefinedCalibration | None:
        """Trial ``i`` of a refining corrector (``None`` for the other strategies), after its
        final robust refit (:meth:`RefineCorrector.finish`)."""
        if not isinstance(corrector, RefineCorrector):
            return None
        corrector.finish(np.array([i]))
        cov = corrector._covariance(
            corrector.stats[i : i + 1], corrector.X[i : i + 1], corrector.X0[i : i + 1]
        )[0]
        sd = np.sqrt(np.clip(np.diagonal(cov), 0.0, None))
        return cls(
            corrector.X[i].copy(),
            sd[:3].copy(),
            sd[3:].copy(),
            int(corrector.stats[i, _M]),
            int(corrector.rejected[i]),
            int(corrector.fallbacks[i]),
            cov,
            int(corrector.outliers[i]),
            corrector.model_error_message(i),
        )

    def as_dict(self) -> dict[str, Any]:
        """The ``online_refinement`` block of a calibration file: degrees and mm (the
        covariance's rows and columns: rotation about x, y, z in degrees, then translation
        along x, y, z in mm, all in the TCP frame)."""
        out: dict[str, Any] = {
            "T_tcp_tool": self.T_tcp_tool.tolist(),
            "sd_deg": np.degrees(self.sd_rad).tolist(),
            "sd_mm": self.sd_mm.tolist(),
            "pairs": self.pairs,
            "rejected": self.rejected,
            "fallbacks": self.fallbacks,
            "outliers": self.outliers,
        }
        if self.covariance is not None:
            scale = np.array([math.degrees(1.0)] * 3 + [1.0] * 3)
            out["covariance"] = (self.covariance * np.outer(scale, scale)).tolist()
            out["covariance_axes"] = ["rx_deg", "ry_deg", "rz_deg", "tx_mm", "ty_mm", "tz_mm"]
        if self.model_error:
            out["model_error"] = self.model_error
        return out


def check_strategy(value: object, name: str = "strategy") -> Strategy:
    """A :class:`Strategy` from a Strategy or a name (``"paper:0.5"``), else InputError."""
    if isinstance(value, Strategy):
        return value
    if isinstance(value, str):
        return Strategy.parse(value)
    raise InputError(f"{name}: expected one of {', '.join(STRATEGIES)}, got {value!r}")


__all__ = [
    "STRATEGIES",
    "Corrector",
    "RefineCorrector",
    "RefineOptions",
    "RefinedCalibration",
    "StepLimit",
    "Strategy",
    "check_strategy",
    "clip_moves",
    "register",
    "shorten",
]
