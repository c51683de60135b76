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
        translation) or whose fit residual lie beyond this many standard deviations is
        rejected.
    """

    noise_mm: float | None = None
    noise_deg: float | None = None
    motion_rel: float = 0.01
    prior_deg: float = 10.0
    prior_mm: float = 30.0
    lever_mm: float = 300.0
    min_info: float = 10.0
    consistency_sigma: float = 4.0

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


# --- online refinement -------------------------------------------------------------------

# Layout of the sufficient statistics of the pairs, per trial (see RefineCorrector).
_HR, _HT, _T3, _P, _U, _S, _T3T = (
    slice(0, 9),
    slice(9, 18),
    slice(18, 45),
    slice(45, 54),
    slice(54, 57),
    slice(57, 66),
    slice(66, 93),
)
_NSTAT = 93
#: Lever (mm per rad) at which the guards weigh a residual's rotation against its translation.
_LEVER_MM = 100.0
#: Alternations of the rotation and translation solves.
_ALTERNATIONS = 6
#: chi-square(6) quantile at 1 - 1e-4: the fit residual of a good pair stays below it.
_CHI2_6 = 27.86


def _rotvec(T: Array) -> Array:
    return np.asarray(Rotation.from_matrix(T[..., :3, :3]).as_rotvec(), dtype=np.float64)


def _polar(H: Array) -> Array:
    """The rotations maximising ``tr(Rᵀ H)`` (weighted Kabsch), batched."""
    return tf.project_to_so3(H)


class RefineCorrector(Corrector):
    """Online calibration refinement for ``n`` trials (the ``refine`` strategy).

    At each call, for every trial that has moved since its last call, the pair ``(C, A)`` of
    that move is tested and folded into a least-squares estimate of ``X = T_tcp_tool``:

    - **rotation**: ``C X = X A`` maps the tool-frame rotation vector and translation of ``A``
      onto those of ``C``: ``ω_C = R_X ω_A`` and ``t_C + (R_C - I) t_X = R_X t_A``. ``R_X``
      maximises ``tr(R_Xᵀ H)`` with ``H = Σ w c aᵀ + w0 R*`` (each vector scaled by its noise;
      ``R*`` the initial calibration, weight ``w0 = 1/(2 σ_prior²)``): one move with a
      rotation and a translation fixes ``R_X``; a single direction fixes it up to a turn
      about that direction, which the prior keeps;
    - **translation**: ``(R_C - I) t_X = R_X t_A - t_C`` in least squares with the prior
      ``t*`` (``σ = prior_mm``); six alternations of the two solves. A translation counts as
      a direction for ``R_X`` with its noise inflated by ``θ_C·prior_mm`` (the lever term it
      carries is uncertain by that much). The statistics are
      summed per trial (66 numbers), so memory does not grow with the moves.

    Guards, in order:

    1. *information*: a pair is used only when its motion is at least ``min_info`` noise
       standard deviations in translation (``|t_C| ≥ min_info·√2·σ_mm``) or rotation;
    2. *consistency*: the invariants of ``A = X⁻¹ C X`` must hold within
       ``consistency_sigma`` standard deviations (noise plus ``motion_rel`` of the move): the
       same rotation angle, the same translation along the screw axis, and for a small
       rotation the same length of translation (up to ``θ·lever_mm``); then the pair's residual
       under the new fit must stay below the chi-square(6) 1e-4 quantile, else the update is
       undone;
    3. *fallback*: when a move commanded through a fresh estimate made the residual grow
       (its size ``mm + 100 mm/rad · rad``, beyond ``3√2`` noise standard deviations)
       although the pairs fixed the rotation about every axis (smallest eigenvalue of their
       information above ``min_info²``; before that, with one direction known, a step can go
       wrong on good data), that estimate and its pair are dropped and the previous estimate
       is used again; when an older estimate stops making progress (the residual did not
       halve) and the next pair contradicts it, the fit restarts from the initial
       calibration and that pair alone (counted as a fallback too).

    :meth:`uncertainty` is the Gauss-Newton standard deviation of the estimate per axis.
    """

    def __init__(self, strategy: Strategy, T_tcp_tool_est: Array) -> None:
        super().__init__(strategy, T_tcp_tool_est)
        o = strategy.refine.with_noise(0.05, 0.05)
        self.opt = o
        n = self.n
        assert o.noise_mm is not None and o.noise_deg is not None
        self.sig_mm = float(o.noise_mm)
        self.sig_rad = math.radians(o.noise_deg)
        self.X0 = self.X.copy()
        self.X_prev = self.X.copy()
        self.stats = np.zeros((n, _NSTAT))
        self.stats_prev = np.zeros((n, _NSTAT))
        self.last_B = np.zeros((n, 4, 4))
        self.last_M = np.zeros((n, 4, 4))
        self.last_err = np.zeros((n, 2))
        self.has_last = np.zeros(n, dtype=bool)
        self.fresh = np.zeros(n, dtype=bool)
        self.w0 = 1.0 / (2.0 * math.radians(o.prior_deg) ** 2)
        self.wt0 = 1.0 / o.prior_mm**2

    # ---- the pieces, batched over rows -------------------------------------------------

    def _pair_weights(self, tC: Array, thC: Array) -> tuple[Array, Array, Array]:
        """Weights of a pair's translation (for ``t_X``), of its translation as a direction
        for ``R_X`` (inflated by ``θ_C·prior_mm``: the lever ``(R_C - I) t_X`` is uncertain by
        that much) and of its rotation vector."""
        rel = self.opt.motion_rel
        s_t2 = 2.0 * self.sig_mm**2 + (rel * np.linalg.norm(tC, axis=-1)) ** 2
        s_r2 = 2.0 * self.sig_rad**2 + (rel * thC) ** 2
        s_l2 = s_t2 + (thC * self.opt.prior_mm) ** 2
        return 1.0 / s_t2, 1.0 / s_l2, 1.0 / s_r2

    def _contribution(self, C: Array, A: Array, wC: Array, wA: Array) -> tuple[Array, Array, Array]:
        """Per row: the pair's statistics and its weights (lever-inflated translation,
        rotation), from the motions and their rotation vectors ``wC``, ``wA``."""
        tC, tA = C[:, :3, 3], A[:, :3, 3]
        thC = np.linalg.norm(wC, axis=-1)
        w_t, w_l, w_r = self._pair_weights(tC, thC)
        L = C[:, :3, :3] - np.eye(3)
        LtA = L[:, :, :, None] * tA[:, None, None, :]
        st = np.zeros((C.shape[0], _NSTAT))
        st[:, _HR] = (w_r[:, None, None] * wC[:, :, None] * wA[:, None, :]).reshape(-1, 9)
        st[:, _HT] = (w_l[:, None, None] * tC[:, :, None] * tA[:, None, :]).reshape(-1, 9)
        st[:, _T3] = (w_l[:, None, None, None] * LtA).reshape(-1, 27)
        st[:, _T3T] = (w_t[:, None, None, None] * LtA).reshape(-1, 27)
        st[:, _P] = (w_t[:, None, None] * np.swapaxes(L, -1, -2) @ L).reshape(-1, 9)
        st[:, _U] = w_t[:, None] * np.einsum("kba,kb->ka", L, tC)
        S = w_r[:, None, None] * wA[:, :, None] * wA[:, None, :]
        S += w_l[:, None, None] * tA[:, :, None] * tA[:, None, :]
        st[:, _S] = S.reshape(-1, 9)
        return st, w_l, w_r

    def _solve(self, stats: Array, X0: Array, X_start: Array) -> Array:
        """The estimates of ``X`` from summed statistics and priors, batched (k rows)."""
        k = stats.shape[0]
        Hr = stats[:, _HR].reshape(k, 3, 3)
        Ht = stats[:, _HT].reshape(k, 3, 3)
        T3 = stats[:, _T3].reshape(k, 3, 3, 3)
        T3t = stats[:, _T3T].reshape(k, 3, 3, 3)
        P = stats[:, _P].reshape(k, 3, 3) + self.wt0 * np.eye(3)
        u = stats[:, _U]
        R0, t0 = X0[:, :3, :3], X0[:, :3, 3]
        t = X_start[:, :3, 3].copy()
        R = X_start[:, :3, :3].copy()
        for _ in range(_ALTERNATIONS):
            H = Hr + Ht + np.einsum("kabc,kb->kac", T3, t) + self.w0 * R0
            R = _polar(H)
            q = np.einsum("kbc,kbac->ka", R, T3t) - u + self.wt0 * t0
            t = np.linalg.solve(P, q[..., None])[..., 0]
        return tf.make_pose(R, t)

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

    # ---- the strategy -------------------------------------------------------------------

    def _moves(self, ids: Ids, B: Array, M: Array, R: Array, moves: int) -> Array:
        err = np.stack([tf.translation_norm(R), tf.rotation_angle(R)], axis=-1)
        seen = self.has_last[ids]
        if seen.any():
            self._learn(ids[seen], B[seen], M[seen], err[seen])
        self.last_B[ids], self.last_M[ids], self.last_err[ids] = B, M, err
        self.has_last[ids] = True
        return np.asarray(law.correction(self.X[ids], R, self.strategy.gain), dtype=np.float64)

    def _learn(self, ids: Ids, B: Array, M: Array, err: Array) -> None:
        # the residual's size, translation and rotation together (the rotation at the lever of
        # a typical tool): a step that trades a large translation for a little rotation is
        # progress
        size = err[:, 0] + _LEVER_MM * err[:, 1]
        last = self.last_err[ids, 0] + _LEVER_MM * self.last_err[ids, 1]
        margin = 3.0 * math.sqrt(2.0) * (self.sig_mm + _LEVER_MM * self.sig_rad)
        grew = size > last + margin
        # guard 3: a fresh estimate whose move made things worse is dropped with its pair, when
        # the pairs fixed the rotation in full (from fewer, a step can go wrong on good data)
        back = grew & self.fresh[ids] & self._complete(self.stats[ids])
        if back.any():
            g = ids[back]
            self.X[g], self.stats[g] = self.X_prev[g], self.stats_prev[g]
            self.fallbacks[g] += 1
            self.updates[g] -= 1
        # an older estimate that no longer makes progress is in doubt: a pair it cannot explain
        # then restarts the fit instead of being refused
        stalled = (size > 0.5 * last + margin) & ~back
        self.fresh[ids] = False
        C = tf.compose(tf.inverse(self.last_B[ids]), B)
        A = tf.compose(tf.inverse(self.last_M[ids]), M)
        wC, wA = _rotvec(C), _rotvec(A)  # once per pair: the tests and the fit share them
        info, ok = self._consistent(C, A, wC, wA)
        self.rejected[ids[info & ~ok]] += 1
        use = info & ok
        if not use.any():
            return
        u, doubt = ids[use], stalled[use]
        C, A, wC, wA = C[use], A[use], wC[use], wA[use]
        st, w_l, w_r = self._contribution(C, A, wC, wA)
        fits, X_new, new_stats = self._fit(u, st, w_l, w_r, wC, wA, C, A)
        retry = ~fits & doubt
        if retry.any():  # restart from the prior and this pair alone
            r = np.flatnonzero(retry)
            fits_r, X_r, stats_r = self._fit(
                u[r], st[r], w_l[r], w_r[r], wC[r], wA[r], C[r], A[r], restart=True
            )
            fits[r], X_new[r], new_stats[r] = fits_r, X_r, stats_r
            self.fallbacks[u[r[fits_r]]] += 1
        self.rejected[u[~fits]] += 1
        a = u[fits]
        if a.size == 0:
            return
        self.X_prev[a], self.stats_prev[a] = self.X[a], self.stats[a]
        self.X[a], self.stats[a] = X_new[fits], new_stats[fits]
        self.fresh[a] = True
        self.updates[a] += 1

    def _complete(self, stats: Array) -> NDArray[np.bool_]:
        """Whether the pairs fix the rotation of ``X`` about every axis to better than
        ``1/min_info`` rad (the smallest eigenvalue of their information ``tr S·I - S``)."""
        S = stats[:, _S].reshape(-1, 3, 3)
        F = np.trace(S, axis1=1, axis2=2)[:, None, None] * np.eye(3) - S
        return np.asarray(np.linalg.eigvalsh(F)[:, 0] >= self.opt.min_info**2)

    def _fit(
        self,
        u: Ids,
        st: Array,
        w_l: Array,
        w_r: Array,
        wC: Array,
        wA: Array,
        C: Array,
        A: Array,
        restart: bool = False,
    ) -> tuple[NDArray[np.bool_], Array, Array]:
        """Fold the pairs into the statistics of trials ``u`` (or into none: ``restart``), solve,
        and test each pair against the estimate it produced (guard 2, second half)."""
        new_stats = st.copy() if restart else self.stats[u] + st
        start = self.X0[u] if restart else self.X[u]
        X_new = self._solve(new_stats, self.X0[u], start)
        Rn, tn = X_new[:, :3, :3], X_new[:, :3, 3]
        L = C[:, :3, :3] - np.eye(3)
        tC, tA = C[:, :3, 3], A[:, :3, 3]
        r_t = np.einsum("kij,kj->ki", Rn, tA) - tC - np.einsum("kij,kj->ki", L, tn)
        r_r = np.einsum("kij,kj->ki", Rn, wA) - wC
        chi2 = w_l * np.sum(r_t**2, axis=-1) + w_r * np.sum(r_r**2, axis=-1)
        fits = np.isfinite(chi2) & (chi2 <= _CHI2_6) & np.all(np.isfinite(X_new), axis=(1, 2))
        return fits, X_new, new_stats

    def uncertainty(self) -> tuple[Array, Array]:
        """Per trial, the standard deviation (rad, mm) of the estimate about/along each axis
        of the TCP frame: ``(tr S·I - S + 2 w0 I)⁻¹`` for the rotation (``S`` the scaled
        direction scatter), ``(P + I/σ_prior²)⁻¹`` for the translation."""
        S = self.stats[:, _S].reshape(-1, 3, 3)
        F = np.trace(S, axis1=1, axis2=2)[:, None, None] * np.eye(3) - S
        F += 2.0 * self.w0 * np.eye(3)
        cov_r = np.linalg.inv(F)
        R = self.X[:, :3, :3]
        cov_r = R @ cov_r @ np.swapaxes(R, -1, -2)  # tool-frame scatter expressed in TCP axes
        P = self.stats[:, _P].reshape(-1, 3, 3) + self.wt0 * np.eye(3)
        cov_t = np.linalg.inv(P)
        sd_r = np.sqrt(np.clip(np.diagonal(cov_r, axis1=1, axis2=2), 0.0, None))
        sd_t = np.sqrt(np.clip(np.diagonal(cov_t, axis1=1, axis2=2), 0.0, None))
        return sd_r, sd_t


@dataclass(frozen=True, slots=True)
class RefinedCalibration:
    """The calibration a ``refine`` run ended with: a by-product worth saving.

    ``sd_rad`` / ``sd_mm``: standard deviation of the rotation (about the TCP axes) and of the
    translation (along them) from the pairs used; ``pairs`` the pairs folded in, ``rejected``
    the pairs refused, ``fallbacks`` the estimates dropped after a step that made things worse.
    """

    T_tcp_tool: Array
    sd_rad: Array
    sd_mm: Array
    pairs: int
    rejected: int
    fallbacks: int

    @classmethod
    def of(cls, corrector: Corrector, i: int = 0) -> RefinedCalibration | None:
        """Trial ``i`` of a refining corrector (``None`` for the other strategies)."""
        sd = corrector.uncertainty()
        if sd is None:
            return None
        return cls(
            corrector.X[i].copy(),
            sd[0][i].copy(),
            sd[1][i].copy(),
            int(corrector.updates[i]),
            int(corrector.rejected[i]),
            int(corrector.fallbacks[i]),
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "T_tcp_tool": self.T_tcp_tool.tolist(),
            "sd_deg": np.degrees(self.sd_rad).tolist(),
            "sd_mm": self.sd_mm.tolist(),
            "pairs": self.pairs,
            "rejected": self.rejected,
            "fallbacks": self.fallbacks,
        }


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
