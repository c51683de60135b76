"""The batched engine: every trial of a grid through the targeting law at once.

Each step applies :mod:`trackloop.targeting.law` (eqs. 2-6) to all trials still running, asks the
model where the tool went (eq. 8: ``M_j = B_j X`` with the true ``X``), applies the shared stop
rule, and drops finished trials from the batch. The default algebra carries unit quaternions,
renormalised at each command, so every pose stays rigid (docs/model-notes.md, "The numerical
trap"). The ``naive-*`` arithmetics exist only to show that trap in the report.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from trackloop import kernels
from trackloop.geometry import algebra, quat
from trackloop.geometry import transforms as tf
from trackloop.targeting import law
from trackloop.targeting.stopping import Decision, StopRule
from trackloop.targeting.strategies import Corrector, Strategy

Array = NDArray[np.float64]
Arithmetic = Literal["rigid", "rigid-matrix", "naive-inverse", "naive-transpose"]


@dataclass(frozen=True, slots=True)
class BatchResult:
    """Per trial: how it stopped, moves commanded, final residual (mm, deg)."""

    stop: NDArray[np.int8]
    iterations: NDArray[np.int32]
    final_mm: Array
    final_deg: Array
    final_T_base_tcp: Array | None = None
    corrector: Corrector | None = None

    @property
    def converged(self) -> NDArray[np.bool_]:
        return np.asarray(self.stop == Decision.CONVERGED)


@dataclass(frozen=True)
class _Backend:
    alg: Any
    load: Callable[[Array], Any]
    take: Callable[[Any, NDArray[np.intp]], Any]
    measures: Callable[[Any], tuple[Array, Array]]
    dump: Callable[[Any], Array]


_QUAT = _Backend(
    algebra.QUAT,
    lambda a: quat.QuatPoses.from_matrix(a, assume_rigid=True),
    lambda p, i: p.take(i),
    lambda r: (quat.translation_norm(r), quat.rotation_angle(r)),
    lambda p: p.to_matrix(),
)


def _naive_angle(T: Array) -> Array:
    """The angle a plain implementation reads off a possibly non-rigid matrix: the quaternion
    from the trace, ``w = sqrt(1 + tr) / 2``, ``v = (R32 - R23, R13 - R31, R21 - R12) / (4 w)``,
    then footnote 1. NaN when ``1 + tr < 0`` (the matrix is no longer a rotation)."""
    R = T[..., :3, :3]
    w = 0.5 * np.sqrt(1.0 + R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2])
    v = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    ) / (4.0 * w[..., None])
    return np.asarray(2.0 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(w)), dtype=np.float64)


def _matrix_backend(alg: Any, naive: bool) -> _Backend:
    angle = _naive_angle if naive else tf.rotation_angle
    return _Backend(
        alg,
        lambda a: np.array(a, dtype=np.float64),
        lambda p, i: p[i],
        lambda r: (tf.translation_norm(r), angle(r)),
        lambda p: p,
    )


#: Compact the batch when fewer than this fraction of its rows still run.
_COMPACT_BELOW = 0.85

_BACKENDS: dict[str, _Backend] = {
    "rigid": _QUAT,
    "rigid-matrix": _matrix_backend(algebra.MATRIX, naive=False),
    "naive-inverse": _matrix_backend(algebra.NAIVE_INVERSE, naive=True),
    "naive-transpose": _matrix_backend(algebra.NAIVE_TRANSPOSE, naive=True),
}


def run_batch(
    T_base_tcp0: Array,
    T_tracker_target: Array,
    T_tcp_tool_est: Array,
    rule: StopRule | None = None,
    gain: float = 1.0,
    T_tcp_tool_true: Array | None = None,
    arithmetic: Arithmetic = "rigid",
    keep_final_pose: bool = False,
    progress: Callable[[int, int], None] | None = None,
    strategy: Strategy | None = None,
    backend: kernels.Backend | None = None,
) -> BatchResult:
    """Run ``n`` independent trials of the targeting loop against the paper's model.

    Parameters
    ----------
    T_base_tcp0, T_tracker_target, T_tcp_tool_est : (n, 4, 4)
        Initial robot pose ``B0``, target ``T`` and calibration estimate ``X*`` per trial.
    rule, gain
        Stop rule and correction gain, shared by all trials.
    T_tcp_tool_true : (n, 4, 4), optional
        True ``X``; identity (eq. 8) when omitted.
    arithmetic
        ``"rigid"`` (quaternions, the default and fastest), ``"rigid-matrix"`` (4x4 with SVD
        projection), or the two naive variants that reproduce the numerical trap of
        docs/model-notes.md.
    progress
        Called as ``progress(done, n)`` after each step.
    strategy : Strategy, optional
        How residuals become moves (:mod:`trackloop.targeting.strategies`); the paper's loop
        with ``gain`` when omitted (its ``gain`` then replaces ``gain``). Any strategy but the
        plain paper loop runs on 4x4 matrices (``"rigid-matrix"``) through its corrector, which
        the result keeps (``corrector``: the final calibration estimates, after its
        :meth:`~trackloop.targeting.strategies.Corrector.finish`). A trial whose corrector
        flags a model error (``corrector.model_error``) stops as ``model_mismatch`` before its
        next move is sent, as the single-trial loop stops.
    backend : "numpy" or "compiled", optional
        Implementation of the plain paper loop with ``"rigid"`` arithmetic
        (:mod:`trackloop.kernels`; default: compiled when numba is there, else the
        ``TRACKLOOP_KERNELS`` environment variable decides). The compiled kernel gives the
        same stop codes, iterations and residuals; ``progress`` is then called once, at the
        end. The numpy code here is its oracle.
    """
    rule = rule if rule is not None else StopRule()
    corrector: Corrector | None = None
    if strategy is not None:
        gain = strategy.gain
        if not strategy.is_plain_paper:
            if arithmetic != "rigid":
                raise ValueError(f"strategy {strategy.name!r} runs with rigid arithmetic only")
            arithmetic = "rigid-matrix"
            corrector = strategy.corrector(T_tcp_tool_est)
    if arithmetic == "rigid" and corrector is None and kernels.resolve(backend) == "compiled":
        from trackloop.kernels.paper import run_batch_compiled

        return run_batch_compiled(
            T_base_tcp0,
            T_tracker_target,
            T_tcp_tool_est,
            rule,
            gain,
            T_tcp_tool_true,
            keep_final_pose=keep_final_pose,
            progress=progress,
        )
    be = _BACKENDS[arithmetic]
    n = int(np.asarray(T_base_tcp0).shape[0])
    stop = np.zeros(n, dtype=np.int8)
    iters = np.zeros(n, dtype=np.int32)
    fin_mm = np.full(n, np.nan)
    fin_deg = np.full(n, np.nan)
    fin_pose = np.full((n, 4, 4), np.nan) if keep_final_pose else None

    B = be.load(T_base_tcp0)
    Tg = be.load(T_tracker_target)
    Xe = be.load(T_tcp_tool_est)
    Xt = None if T_tcp_tool_true is None else be.load(T_tcp_tool_true)
    active = np.arange(n)  # trial ids of the batch rows
    alive = np.ones(n, dtype=bool)  # rows still running (finished rows wait for compaction)
    initial_mm = initial_rad = np.zeros(0)
    moves = 0
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        while True:
            M = B if Xt is None else be.alg.compose(B, Xt)  # the model: where the tool went
            R = law.residual(M, Tg, be.alg)  # eq. 2
            mm, rad = be.measures(R)
            if moves == 0:
                initial_mm, initial_rad = mm, rad
            code = rule.decide(mm, rad, initial_mm, moves, initial_rad)
            done = alive & (code != Decision.MOVE)
            if done.any():
                rows = np.flatnonzero(done)
                ids = active[rows]
                stop[ids] = code[rows]
                iters[ids] = moves
                fin_mm[ids] = mm[rows]
                fin_deg[ids] = np.degrees(rad[rows])
                if fin_pose is not None:
                    fin_pose[ids] = be.dump(be.take(B, rows))
                if corrector is not None:  # the last move's pair, for the final refit
                    corrector.observe(ids, B[rows], M[rows], R[rows])
                alive &= ~done
            n_alive = int(alive.sum())
            if progress is not None:
                progress(int(np.count_nonzero(stop)), n)
            if n_alive == 0:
                break
            if n_alive < _COMPACT_BELOW * alive.size:  # drop finished rows in one go
                keep = np.flatnonzero(alive)
                active, alive = active[keep], alive[keep]
                initial_mm, initial_rad = initial_mm[keep], initial_rad[keep]
                B, Tg, Xe, R, M = (be.take(p, keep) for p in (B, Tg, Xe, R, M))
                Xt = None if Xt is None else be.take(Xt, keep)
            if corrector is None:
                C = law.correction(Xe, R, gain, be.alg)  # eq. 5
            else:
                C = np.broadcast_to(np.eye(4), R.shape).copy()
                rows = np.flatnonzero(alive)
                C[rows] = corrector.correct(active[rows], B[rows], M[rows], R[rows], moves)
                # the motions contradict every calibration: stopped before this move is sent
                flagged = rows[corrector.model_error[active[rows]]]
                if flagged.size:
                    ids = active[flagged]
                    stop[ids] = Decision.MODEL_MISMATCH
                    iters[ids] = moves
                    fin_mm[ids] = mm[flagged]
                    fin_deg[ids] = np.degrees(rad[flagged])
                    if fin_pose is not None:
                        fin_pose[ids] = be.dump(be.take(B, flagged))
                    alive[flagged] = False
                    if not alive.any():
                        break
            B = law.next_command(B, C, be.alg)  # eq. 6
            moves += 1
    if corrector is not None:
        corrector.finish()  # the final robust refit of every trial's calibration
    return BatchResult(stop, iters, fin_mm, fin_deg, fin_pose, corrector)
