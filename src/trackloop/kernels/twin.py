"""The batched loop against the digital twin with its per-step work compiled.

:func:`run_twin_batch_compiled` runs what :func:`trackloop.studies.lab_engine.run_twin_batch`
runs, step for step and with the same random stream, so that it returns the same trials (stop
codes and iterations exactly; residuals to rounding, ``tests/kernels/test_kernel_twin.py``). Each
step of the numpy engine becomes two kernel calls:

1. one fused kernel over the running trials (:func:`twin_step`): the true tool pose
   ``T_tracker_base B_true X``, the tracker's measurement of the DRF (the arithmetic of
   :mod:`trackloop.kernels.tracker`, with the standard normals drawn from ``rng`` as
   :func:`trackloop.models.tracker.measure` draws them), the residual ``R = M^-1 Tg`` (eq. 2),
   the stop rule, and for the trials that go on the correction ``C = X* R X*^-1`` (eq. 5,
   scaled by the gain) and the next command ``B C`` (eq. 6) re-orthonormalised without an SVD
   (:func:`trackloop.kernels.so3.orthonormalize`); rotation angles by
   :func:`trackloop.kernels.so3.trace_angle`;
2. the arms' command through :class:`~trackloop.models.robot_twin.TwinRobotBatch` with
   ``backend="compiled"`` (nominal IK, true FK, repeatability from the same draws).

The bookkeeping between them (which trials stop, with which code) is the numpy engine's.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from trackloop.kernels import so3
from trackloop.kernels import tracker as ktr
from trackloop.kernels.paper import decide
from trackloop.kernels.schedule import BLOCK, n_blocks, n_lanes
from trackloop.models.lab import LabScene
from trackloop.models.robot_twin import TwinRobotBatch
from trackloop.studies.lab_engine import TwinBatchResult
from trackloop.targeting.stopping import Decision, StopRule

Array = NDArray[np.float64]

_MOVE = int(Decision.MOVE)
_NO_MEASUREMENT = int(Decision.NO_MEASUREMENT)


@njit(cache=True, fastmath=False)
def _step_lane(
    lane: int,
    lanes: int,
    active: np.ndarray,
    T_true: np.ndarray,
    T_tracker_base: np.ndarray,
    X: np.ndarray,
    p_drf: np.ndarray,
    a_c: np.ndarray,
    a_bar: np.ndarray,
    sum_a2: float,
    normals: np.ndarray,
    vol: np.ndarray,
    cos_limit: float,
    Z: np.ndarray,
    sigma: np.ndarray,
    Tg: np.ndarray,
    Xe: np.ndarray,
    command: np.ndarray,
    gain: float,
    rule: np.ndarray,
    max_iterations: int,
    moves: int,
    initial_mm: np.ndarray,
    initial_rad: np.ndarray,
    code: np.ndarray,
    mm: np.ndarray,
    rad: np.ndarray,
    true_mm: np.ndarray,
    true_rad: np.ndarray,
) -> None:
    """The rows of one lane of :func:`twin_step` (``trackloop.kernels.schedule``), serial,
    with one set of scratch arrays."""
    P = np.empty((p_drf.shape[0], 3))
    A = np.empty((4, 4))
    Mt = np.empty((4, 4))
    M = np.empty((4, 4))
    R = np.empty((4, 4))
    C = np.empty((4, 4))
    nr = active.shape[0]
    for blk in range(lane, n_blocks(nr), lanes):
        for r in range(blk * BLOCK, min(nr, (blk + 1) * BLOCK)):
            i = active[r]
            # the tool DRF where it really is: T_tracker_base B_true X
            so3.compose(T_tracker_base, T_true[i], A)
            so3.compose(A, X, Mt)
            reason, _ = ktr.measure_one(
                Mt, p_drf, a_c, a_bar, sum_a2, normals, vol, cos_limit, Z[r], sigma, P, M
            )
            if reason != 0:  # not seen: the numpy engine reads the identity
                for a in range(4):
                    for b in range(4):
                        M[a, b] = 1.0 if a == b else 0.0
            so3.relative(M, Tg[i], R)  # eq. 2
            e_mm = so3.translation_norm(R)
            e_rad = so3.trace_angle(R)
            if moves == 0:
                initial_mm[i] = e_mm
                initial_rad[i] = e_rad
            c = decide(
                e_mm,
                e_rad,
                initial_mm[i],
                initial_rad[i],
                moves,
                rule[0],
                rule[1],
                max_iterations,
                rule[2],
                rule[3],
            )
            if reason != 0:
                c = _NO_MEASUREMENT
            code[r] = c
            mm[r] = e_mm
            rad[r] = e_rad
            so3.relative(Mt, Tg[i], A)  # the true residual (what the surgeon gets)
            true_mm[r] = so3.translation_norm(A)
            true_rad[r] = so3.trace_angle(A)
            if c == _MOVE:
                so3.conjugate(Xe[i], R, A, C)  # eq. 5
                so3.power(C, gain, C)
                so3.compose(command[i], C, A)  # eq. 6, kept rigid
                so3.orthonormalize(A, A)
                for a in range(4):
                    for b in range(4):
                        command[i, a, b] = A[a, b]


@njit(cache=True, parallel=True, fastmath=False)
def twin_step(
    active: np.ndarray,
    T_true: np.ndarray,
    T_tracker_base: np.ndarray,
    X: np.ndarray,
    p_drf: np.ndarray,
    a_c: np.ndarray,
    a_bar: np.ndarray,
    sum_a2: float,
    normals: np.ndarray,
    vol: np.ndarray,
    cos_limit: float,
    Z: np.ndarray,
    sigma: np.ndarray,
    Tg: np.ndarray,
    Xe: np.ndarray,
    command: np.ndarray,
    gain: float,
    rule: np.ndarray,
    max_iterations: int,
    moves: int,
    initial_mm: np.ndarray,
    initial_rad: np.ndarray,
    code: np.ndarray,
    mm: np.ndarray,
    rad: np.ndarray,
    true_mm: np.ndarray,
    true_rad: np.ndarray,
) -> None:
    """One step of the loop for the running trials ``active`` (m,): measure, decide, and for
    the trials that go on write the next command into ``command[i]``. Per row ``r``: the
    decision ``code[r]`` (``MOVE`` for those), the measured residual ``mm[r]``, ``rad[r]``
    and the true one ``true_mm[r]``, ``true_rad[r]``; ``Z`` (m, k, 3) are the rows' standard
    normals; ``rule`` = tol_mm, tol_rad, divergence_factor, divergence_lever_mm;
    ``initial_mm``, ``initial_rad`` (n,) are set at ``moves == 0``."""
    lanes = n_lanes(active.shape[0])
    for lane in prange(lanes):
        _step_lane(
            lane,
            lanes,
            active,
            T_true,
            T_tracker_base,
            X,
            p_drf,
            a_c,
            a_bar,
            sum_a2,
            normals,
            vol,
            cos_limit,
            Z,
            sigma,
            Tg,
            Xe,
            command,
            gain,
            rule,
            max_iterations,
            moves,
            initial_mm,
            initial_rad,
            code,
            mm,
            rad,
            true_mm,
            true_rad,
        )


def _contiguous(a: Array) -> Array:
    return np.require(np.asarray(a, dtype=np.float64), requirements=("C", "W"))


def run_twin_batch_compiled(
    scene: LabScene,
    true_dh: Array,
    true_tool: Array | None,
    T_base_tcp0: Array,
    T_tracker_target: Array,
    T_tcp_tool_est: Array,
    rng: np.random.Generator,
    rule: StopRule | None = None,
    gain: float = 1.0,
    frames: int = 1,
    repeat_sigma_mm: float = 0.0,
    repeat_sigma_deg: float = 0.0,
    progress: Callable[[int, int], None] | None = None,
) -> TwinBatchResult:
    """:func:`trackloop.studies.lab_engine.run_twin_batch` on the compiled kernels: same
    arguments, same random stream, same :class:`~trackloop.studies.lab_engine.TwinBatchResult`
    (stop codes and iterations exactly, residuals to rounding).

    Parameters
    ----------
    scene, true_dh, true_tool, T_base_tcp0, T_tracker_target, T_tcp_tool_est, rng, rule, gain,
    frames, repeat_sigma_mm, repeat_sigma_deg, progress
        As :func:`~trackloop.studies.lab_engine.run_twin_batch`.
    """
    rule = rule if rule is not None else StopRule()
    frames = ktr.check_frames(frames)
    robot = scene.robot
    n = int(T_base_tcp0.shape[0])
    stop = np.zeros(n, dtype=np.int8)
    iters = np.zeros(n, dtype=np.int32)
    fin_mm, fin_deg = np.full(n, np.nan), np.full(n, np.nan)
    true_mm, true_deg = np.full(n, np.nan), np.full(n, np.nan)

    arms = TwinRobotBatch(
        robot,
        true_dh,
        np.broadcast_to(scene.q_home, (n, robot.n_joints)),
        rng,
        true_T_flange_tcp=true_tool,
        repeat_sigma_mm=repeat_sigma_mm,
        repeat_sigma_deg=repeat_sigma_deg,
        backend="compiled",
    )
    command = np.array(T_base_tcp0, dtype=np.float64, order="C")  # what each controller got
    Tg = _contiguous(T_tracker_target)
    Xe = _contiguous(T_tcp_tool_est)
    T_true, ok = arms.command(command, copy=False)  # home -> B0 through the nominal IK
    stop[~ok] = Decision.UNREACHABLE
    active = np.flatnonzero(ok)
    drf = ktr.DRFModel(scene.tracker, scene.tool_drf, frames)
    T_tb = _contiguous(scene.T_tracker_base)
    X = _contiguous(scene.T_tcp_tool)
    rule_f = np.array([rule.tol_mm, rule.tol_rad, rule.divergence_factor, rule.divergence_lever_mm])
    initial_mm = np.zeros(n)
    initial_rad = np.zeros(n)
    moves = 0
    moves_total = 0
    while active.size:
        m = active.size
        Z = rng.standard_normal((m, drf.k, 3))  # measure()'s draws, in its order
        code = np.empty(m, dtype=np.int8)
        mm, rad, tmm, trad = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
        twin_step(
            active,
            T_true,
            T_tb,
            X,
            drf.p_drf,
            drf.a_c,
            drf.a_bar,
            drf.sum_a2,
            drf.normals,
            drf.vol,
            drf.cos_limit,
            Z,
            drf.sigma,
            Tg,
            Xe,
            command,
            float(gain),
            rule_f,
            rule.max_iterations,
            moves,
            initial_mm,
            initial_rad,
            code,
            mm,
            rad,
            tmm,
            trad,
        )
        still = np.flatnonzero(code == Decision.MOVE)
        if still.size:
            mask = np.zeros(n, dtype=bool)
            mask[active[still]] = True
            T_true, ok = arms.command(command, mask, copy=False)  # refused if IK fails
            code[still[~ok[active[still]]]] = Decision.UNREACHABLE
        finished = code != Decision.MOVE
        ids = active[finished]
        seen = code[finished] != Decision.NO_MEASUREMENT
        stop[ids] = code[finished]
        iters[ids] = moves
        fin_mm[ids] = np.where(seen, mm[finished], np.nan)
        fin_deg[ids] = np.where(seen, np.degrees(rad[finished]), np.nan)
        true_mm[ids] = tmm[finished]
        true_deg[ids] = np.degrees(trad[finished])
        if progress is not None:
            progress(int(np.count_nonzero(stop)), n)
        active = active[~finished]
        moves += 1
        moves_total += int(active.size)
    return TwinBatchResult(stop, iters, fin_mm, fin_deg, true_mm, true_deg, moves_total)


def warm_up() -> None:
    """Compile (or load) the step kernel and the arms' kernels on two trials."""
    from trackloop.models.lab import build_scene
    from trackloop.studies.config import preset
    from trackloop.studies.grid import build_grid

    scene = build_scene()
    g = build_grid(
        preset("experiment"),
        T_base_tcp_nominal=scene.T_base_tcp_home,
        T_tracker_target_nominal=scene.T_tracker_target,
        T_tcp_tool=scene.T_tcp_tool,
    ).take(np.array([0, 1]))
    run_twin_batch_compiled(
        scene,
        np.broadcast_to(scene.robot.dh, (2, *scene.robot.dh.shape)),
        np.broadcast_to(scene.robot.T_flange_tcp, (2, 4, 4)),
        g.T_base_tcp0,
        g.T_tracker_target,
        g.T_tcp_tool_est,
        np.random.default_rng(0),
        gain=0.9,
        repeat_sigma_mm=0.01,
        rule=StopRule(max_iterations=2),
    )
