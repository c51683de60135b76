"""The paper's recursion as one compiled kernel: every trial's whole loop, trials in parallel.

:func:`run_batch_compiled` computes what :func:`trackloop.studies.engine.run_batch` computes
with ``arithmetic="rigid"`` (unit quaternions renormalised at each command), trial by trial:
the same law (Comparetti et al., IJARS 2014, eqs. 2-6: ``R_j = M_j^-1 Tg``,
``C*_j = X* R_j X*^-1`` scaled by the gain, ``B_{j+1} = B_j C*_j``), the same model
(eq. 8: ``M_j = B_j X``), the same stop rule in the same order (converged, diverged, cap) and
the same quaternion formulas in the same order of operations. Where the numpy engine steps all
trials together and drops the finished ones, the kernel runs each trial to its end on its own;
a trial's numbers never depended on its neighbours, so the results are the same: stop codes and
iterations exactly, final residuals to rounding (``tests/kernels/test_kernel_paper.py``).

>>> import numpy as np
>>> from trackloop.studies.config import preset
>>> from trackloop.studies.grid import build_grid
>>> from trackloop.studies.engine import run_batch
>>> cfg = preset("simulation")
>>> g = build_grid(cfg).take(np.arange(0, 102_184, 997))
>>> ref = run_batch(g.T_base_tcp0, g.T_tracker_target, g.T_tcp_tool_est, cfg.rule)
>>> res = run_batch_compiled(g.T_base_tcp0, g.T_tracker_target, g.T_tcp_tool_est, cfg.rule)
>>> bool(np.array_equal(res.iterations, ref.iterations) and np.array_equal(res.stop, ref.stop))
True
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numba import njit, prange
from numpy.typing import ArrayLike, NDArray

from trackloop.errors import InputError
from trackloop.kernels import so3
from trackloop.kernels.schedule import BLOCK, n_blocks, n_lanes
from trackloop.studies.engine import BatchResult
from trackloop.targeting.stopping import Decision, StopRule

Array = NDArray[np.float64]

_MOVE = int(Decision.MOVE)
_CONVERGED = int(Decision.CONVERGED)
_DIVERGED = int(Decision.DIVERGED)
_CAP = int(Decision.MAX_ITERATIONS)


@njit(cache=True, fastmath=False, inline="always")
def _bound(initial_mm: float, initial_rad: float, tol_size: float, lever: float) -> float:
    """``max(initial size, tol_size)`` of :meth:`StopRule.decide` (``np.maximum``: NaN wins)."""
    start = initial_mm + lever * initial_rad
    return start if (math.isnan(start) or start > tol_size) else tol_size


@njit(cache=True, fastmath=False, inline="always")
def decide(
    mm: float,
    rad: float,
    initial_mm: float,
    initial_rad: float,
    moves: int,
    tol_mm: float,
    tol_rad: float,
    max_iterations: int,
    divergence_factor: float,
    lever: float,
) -> int:
    """:meth:`trackloop.targeting.stopping.StopRule.decide` for one residual (with its
    initial rotation; ``lever`` is ``divergence_lever_mm``)."""
    finite = math.isfinite(mm) and math.isfinite(rad)
    if finite and mm < tol_mm and rad < tol_rad:
        return _CONVERGED
    floor = _bound(initial_mm, initial_rad, tol_mm + lever * tol_rad, lever)
    if not finite or mm + lever * rad > divergence_factor * floor:
        return _DIVERGED
    if moves >= max_iterations:
        return _CAP
    return _MOVE


@njit(cache=True, fastmath=False, inline="always")
def _decide_quat(
    mm: float,
    w: float,
    x: float,
    y: float,
    z: float,
    initial_mm: float,
    initial_rad: float,
    moves: int,
    tol_mm: float,
    tol_rad: float,
    tan_half_tol: float,
    max_iterations: int,
    divergence_factor: float,
    lever: float,
) -> int:
    """:func:`decide` for a residual given as ``mm`` and the quaternion of its rotation, with
    the same outcome as computing the angle first.

    ``2 atan2(|q_v|, |q_w|) < tol`` is ``|q_v| < tan(tol / 2) |q_w|``; that product decides
    unless the two sides agree to 1e-9 (relative), where the angle itself is computed, as it
    is for non-finite input. The divergence test ``mm + lever · angle > bound`` needs the
    angle only where ``mm`` alone does not decide it (``mm > bound``: diverged whatever the
    angle; ``mm + lever · π ≤ bound``: not, whatever it is). This saves the ``atan2`` of
    nearly every step but the last.
    """
    sv = math.sqrt(x * x + y * y + z * z)
    aw = abs(w)
    if math.isfinite(mm) and math.isfinite(sv) and math.isfinite(aw):
        d = sv - tan_half_tol * aw
        if abs(d) > 1e-9 * (sv + tan_half_tol * aw):
            if mm < tol_mm and d < 0.0:
                return _CONVERGED
            bound = divergence_factor * _bound(
                initial_mm, initial_rad, tol_mm + lever * tol_rad, lever
            )
            if mm > bound:
                return _DIVERGED
            if mm + lever * math.pi > bound:  # undecided by mm alone: the angle decides
                return decide(
                    mm,
                    2.0 * math.atan2(sv, aw),
                    initial_mm,
                    initial_rad,
                    moves,
                    tol_mm,
                    tol_rad,
                    max_iterations,
                    divergence_factor,
                    lever,
                )
            if moves >= max_iterations:
                return _CAP
            return _MOVE
    rad = 2.0 * math.atan2(sv, aw)
    return decide(
        mm,
        rad,
        initial_mm,
        initial_rad,
        moves,
        tol_mm,
        tol_rad,
        max_iterations,
        divergence_factor,
        lever,
    )


@njit(cache=True, fastmath=False, inline="always")
def _qpower(
    w: float, x: float, y: float, z: float, gain: float
) -> tuple[float, float, float, float]:
    """Rotation of a unit quaternion scaled by ``gain`` (:func:`trackloop.geometry.quat.power`)."""
    w = min(max(w, -1.0), 1.0)
    sign = -1.0 if w < 0.0 else 1.0
    x, y, z = x * sign, y * sign, z * sign
    half = math.atan2(math.sqrt(x * x + y * y + z * z), abs(w))
    s = math.sin(half)
    if s > 1e-300:
        x, y, z = x / s, y / s, z / s
    else:
        x, y, z = 0.0, 0.0, 0.0
    new_half = gain * half
    sh = math.sin(new_half)
    return math.cos(new_half), sh * x, sh * y, sh * z


@njit(cache=True, fastmath=False)
def _paper_trial(
    i: int,
    B0: np.ndarray,
    Tg: np.ndarray,
    Xe: np.ndarray,
    Xt: np.ndarray,
    has_true_x: bool,
    tol_mm: float,
    tol_rad: float,
    tan_half_tol: float,
    max_iterations: int,
    divergence_factor: float,
    lever: float,
    gain: float,
    keep_pose: bool,
    stop: np.ndarray,
    iters: np.ndarray,
    fin_mm: np.ndarray,
    fin_rad: np.ndarray,
    fin_pose: np.ndarray,
) -> None:
    """Trial ``i`` of :func:`_paper_kernel`, from ``B0`` to its stop."""
    bw, bx, by, bz = so3.quat_from_matrix(B0[i])
    b0, b1, b2 = B0[i, 0, 3], B0[i, 1, 3], B0[i, 2, 3]
    gw, gx, gy, gz = so3.quat_from_matrix(Tg[i])
    g0, g1, g2 = Tg[i, 0, 3], Tg[i, 1, 3], Tg[i, 2, 3]
    ew, ex, ey, ez = so3.quat_from_matrix(Xe[i])
    e0, e1, e2 = Xe[i, 0, 3], Xe[i, 1, 3], Xe[i, 2, 3]
    if has_true_x:
        xw, xx, xy, xz = so3.quat_from_matrix(Xt[i])
        x0, x1, x2 = Xt[i, 0, 3], Xt[i, 1, 3], Xt[i, 2, 3]
    else:
        xw, xx, xy, xz = 1.0, 0.0, 0.0, 0.0
        x0, x1, x2 = 0.0, 0.0, 0.0
    moves = 0
    initial = 0.0
    initial_rad = 0.0
    while True:
        # the model, eq. 8: M = B X (X true; identity when not given)
        if has_true_x:
            mw, mx, my, mz = so3.qmul(bw, bx, by, bz, xw, xx, xy, xz)
            r0, r1, r2 = so3.qrotate(bw, bx, by, bz, x0, x1, x2)
            m0, m1, m2 = b0 + r0, b1 + r1, b2 + r2
        else:
            mw, mx, my, mz = bw, bx, by, bz
            m0, m1, m2 = b0, b1, b2
        # eq. 2: R = M^-1 Tg
        rw, rx, ry, rz = so3.qmul(mw, -mx, -my, -mz, gw, gx, gy, gz)
        t0, t1, t2 = so3.qrotate(mw, -mx, -my, -mz, g0 - m0, g1 - m1, g2 - m2)
        mm = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        if moves == 0:
            initial = mm
            initial_rad = so3.quat_angle(rw, rx, ry, rz)
        code = _decide_quat(
            mm,
            rw,
            rx,
            ry,
            rz,
            initial,
            initial_rad,
            moves,
            tol_mm,
            tol_rad,
            tan_half_tol,
            max_iterations,
            divergence_factor,
            lever,
        )
        if code != _MOVE:
            stop[i] = code
            iters[i] = moves
            fin_mm[i] = mm
            fin_rad[i] = so3.quat_angle(rw, rx, ry, rz)
            if keep_pose:
                nb = math.sqrt(bw * bw + bx * bx + by * by + bz * bz)
                P = fin_pose[i]
                so3.matrix_from_quat(bw / nb, bx / nb, by / nb, bz / nb, P)
                P[0, 3], P[1, 3], P[2, 3] = b0, b1, b2
                P[3, 0], P[3, 1], P[3, 2], P[3, 3] = 0.0, 0.0, 0.0, 1.0
            break
        # eq. 5: C = X* R X*^-1, scaled by the gain
        aw, ax, ay, az = so3.qmul(ew, ex, ey, ez, rw, rx, ry, rz)
        cw, cx, cy, cz = so3.qmul(aw, ax, ay, az, ew, -ex, -ey, -ez)
        u0, u1, u2 = so3.qrotate(ew, ex, ey, ez, t0, t1, t2)
        v0, v1, v2 = so3.qrotate(cw, cx, cy, cz, e0, e1, e2)
        c0, c1, c2 = e0 + u0 - v0, e1 + u1 - v1, e2 + u2 - v2
        if gain != 1.0:
            cw, cx, cy, cz = _qpower(cw, cx, cy, cz, gain)
            c0, c1, c2 = gain * c0, gain * c1, gain * c2
        # eq. 6: B <- B C, renormalised
        nw, nx, ny, nz = so3.qmul(bw, bx, by, bz, cw, cx, cy, cz)
        d0, d1, d2 = so3.qrotate(bw, bx, by, bz, c0, c1, c2)
        b0, b1, b2 = b0 + d0, b1 + d1, b2 + d2
        norm = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        bw, bx, by, bz = nw / norm, nx / norm, ny / norm, nz / norm
        moves += 1


@njit(cache=True, parallel=True, fastmath=False)
def _paper_kernel(
    B0: np.ndarray,
    Tg: np.ndarray,
    Xe: np.ndarray,
    Xt: np.ndarray,
    has_true_x: bool,
    tol_mm: float,
    tol_rad: float,
    tan_half_tol: float,
    max_iterations: int,
    divergence_factor: float,
    lever: float,
    gain: float,
    keep_pose: bool,
    stop: np.ndarray,
    iters: np.ndarray,
    fin_mm: np.ndarray,
    fin_rad: np.ndarray,
    fin_pose: np.ndarray,
) -> None:
    n = B0.shape[0]
    lanes = n_lanes(n)
    for lane in prange(lanes):
        for blk in range(lane, n_blocks(n), lanes):
            for i in range(blk * BLOCK, min(n, (blk + 1) * BLOCK)):
                _paper_trial(
                    i,
                    B0,
                    Tg,
                    Xe,
                    Xt,
                    has_true_x,
                    tol_mm,
                    tol_rad,
                    tan_half_tol,
                    max_iterations,
                    divergence_factor,
                    lever,
                    gain,
                    keep_pose,
                    stop,
                    iters,
                    fin_mm,
                    fin_rad,
                    fin_pose,
                )


def _poses(T: ArrayLike, name: str, n: int | None) -> Array:
    # C-contiguous and writeable: the one array type the kernel is compiled for
    A = np.require(np.asarray(T, dtype=np.float64), requirements=("C", "W"))
    if A.ndim != 3 or A.shape[1:] != (4, 4) or (n is not None and A.shape[0] != n):
        want = "(n, 4, 4)" if n is None else f"({n}, 4, 4)"
        raise InputError(f"{name}: expected poses of shape {want}, got {A.shape}")
    return A


def run_batch_compiled(
    T_base_tcp0: ArrayLike,
    T_tracker_target: ArrayLike,
    T_tcp_tool_est: ArrayLike,
    rule: StopRule | None = None,
    gain: float = 1.0,
    T_tcp_tool_true: ArrayLike | None = None,
    arithmetic: str = "rigid",
    keep_final_pose: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> BatchResult:
    """:func:`trackloop.studies.engine.run_batch` (``arithmetic="rigid"``) as one compiled,
    parallel kernel; same arguments, same :class:`~trackloop.studies.engine.BatchResult`.

    Parameters
    ----------
    T_base_tcp0, T_tracker_target, T_tcp_tool_est : array_like, shape (n, 4, 4)
        Initial robot pose ``B0``, target ``Tg`` and calibration estimate ``X*`` per trial, mm.
        Rigid (their rotation blocks are read as rotations, as the numpy engine's
        ``assume_rigid`` does).
    rule, gain
        Stop rule and correction gain, shared by all trials.
    T_tcp_tool_true : array_like, shape (n, 4, 4), optional
        True ``X``; identity (eq. 8) when omitted.
    arithmetic
        Only ``"rigid"`` (the naive and matrix variants exist to show the numerical trap and
        stay numpy-only).
    keep_final_pose
        Also return each trial's last command ``B`` (n, 4, 4).
    progress
        Called once, ``progress(n, n)``, when every trial is done (the kernel has no steps
        to report in between).

    Raises
    ------
    InputError
        Shapes that are not (n, 4, 4) alike, or another ``arithmetic``.
    """
    if arithmetic != "rigid":
        raise InputError(
            f"arithmetic: the compiled kernel runs 'rigid' only, got {arithmetic!r} (use the "
            "numpy engine for the other arithmetics)"
        )
    rule = rule if rule is not None else StopRule()
    B0 = _poses(T_base_tcp0, "T_base_tcp0", None)
    n = B0.shape[0]
    Tg = _poses(T_tracker_target, "T_tracker_target", n)
    Xe = _poses(T_tcp_tool_est, "T_tcp_tool_est", n)
    Xt = np.zeros((1, 4, 4)) if T_tcp_tool_true is None else _poses(T_tcp_tool_true, "X", n)
    stop = np.zeros(n, dtype=np.int8)
    iters = np.zeros(n, dtype=np.int32)
    fin_mm = np.full(n, np.nan)
    fin_rad = np.full(n, np.nan)
    fin_pose = np.full((n if keep_final_pose else 1, 4, 4), np.nan)
    _paper_kernel(
        B0,
        Tg,
        Xe,
        Xt,
        T_tcp_tool_true is not None,
        rule.tol_mm,
        rule.tol_rad,
        math.tan(0.5 * rule.tol_rad),
        rule.max_iterations,
        rule.divergence_factor,
        rule.divergence_lever_mm,
        float(gain),
        keep_final_pose,
        stop,
        iters,
        fin_mm,
        fin_rad,
        fin_pose,
    )
    if progress is not None:
        progress(int(np.count_nonzero(stop)), n)
    return BatchResult(
        stop, iters, fin_mm, np.degrees(fin_rad), fin_pose if keep_final_pose else None
    )


def warm_up() -> None:
    """Compile (or load) the kernel on two trials."""
    T = np.broadcast_to(np.eye(4), (2, 4, 4))
    run_batch_compiled(T, T, T, gain=0.5, T_tcp_tool_true=T, keep_final_pose=True)
