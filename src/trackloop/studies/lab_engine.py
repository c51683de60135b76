"""The batched targeting loop against the digital twin of the lab.

For every trial still running, one step is: the arm's true TCP pose (true kinematics of the
joints the nominal IK chose, plus repeatability noise drawn at each arrival) -> the tool DRF in
the tracker -> noisy markers -> registration -> ``M_j`` -> the targeting law (eqs. 2-6, the
same :mod:`trackloop.targeting.law` as everywhere) -> the command ``B_{j+1}`` -> the nominal IK
of the controller -> joints. A pose the IK cannot reach stops the trial as ``unreachable``
before anything moves; a tool the tracker cannot see stops it as ``no_measurement``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from trackloop import kernels
from trackloop.geometry import algebra
from trackloop.geometry import transforms as tf
from trackloop.models import tracker as trk
from trackloop.models.lab import LabScene
from trackloop.models.robot_twin import TwinRobotBatch
from trackloop.targeting import law
from trackloop.targeting.stopping import Decision, StopRule
from trackloop.targeting.strategies import Corrector, Strategy, shorten

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class TwinBatchResult:
    """Per trial: stop code, moves, measured final residual and true final error (tool vs
    target, what a surgeon gets), all in mm / deg."""

    stop: NDArray[np.int8]
    iterations: NDArray[np.int32]
    final_mm: Array
    final_deg: Array
    true_mm: Array
    true_deg: Array
    moves_total: int
    corrector: Corrector | None = None

    @property
    def converged(self) -> NDArray[np.bool_]:
        return np.asarray(self.stop == Decision.CONVERGED)


def run_twin_batch(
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
    strategy: Strategy | None = None,
    backend: kernels.Backend | None = None,
) -> TwinBatchResult:
    """Run ``n`` trials of the loop against the twin.

    Parameters
    ----------
    scene : LabScene
        Nominal robot (the controller's model), tracker, DRFs, true ``X`` and base placement.
    true_dh : (n, n_joints, 4)
        The true DH table of each trial's arm (columns a_mm, d_mm, alpha_rad, theta_offset_rad).
    true_tool : (n, 4, 4) or None
        The true ``T_flange_tcp`` of each trial's arm (the nominal tool when None). The tool DRF
        sits at ``X`` from the *true* TCP, so a tool error acts on the loop as a hand-eye error.
    T_base_tcp0 : (n, 4, 4)
        Initial commanded poses ``B0``; the arm gets there from home by the nominal IK.
    T_tracker_target, T_tcp_tool_est : (n, 4, 4)
        Targets ``Tg`` and calibration estimates ``X*``.
    rng : numpy.random.Generator
        Source of tracker and repeatability noise.
    frames : int
        Tracker frames averaged per measurement.
    strategy : Strategy, optional
        With ``backtrack > 0`` a refused command is retried shorter (the arm has not moved),
        and a tool lost from view after a move is answered by the same move from the last
        command at which the tool was seen, half as long (a move of its own; at most
        ``backtrack`` such retreats per trial).
        How residuals become moves (:mod:`trackloop.targeting.strategies`); the paper's loop
        with ``gain`` when omitted. A ``refine`` or ``adaptive`` strategy without noise
        figures gets the tracker's (:func:`measurement_noise`) combined with the arm's
        repeatability. The result keeps the corrector (its final estimates, after its
        :meth:`~trackloop.targeting.strategies.Corrector.finish`) in ``corrector``. A trial
        whose corrector flags a model error (``corrector.model_error``) stops as
        ``model_mismatch`` before its next move is sent, as the single-trial loop stops.
    backend : "numpy" or "compiled", optional
        Implementation of the plain paper loop (:mod:`trackloop.kernels`; default compiled
        when numba is there): one fused compiled step per move, the same random stream, stop
        codes and iterations, residuals to rounding. The numpy code here is its oracle; the
        other strategies run on it.
    """
    rule = rule if rule is not None else StopRule()
    plain = strategy is None or strategy.is_plain_paper
    if plain and kernels.resolve(backend) == "compiled":
        from trackloop.kernels.twin import run_twin_batch_compiled

        return run_twin_batch_compiled(
            scene,
            true_dh,
            true_tool,
            T_base_tcp0,
            T_tracker_target,
            T_tcp_tool_est,
            rng,
            rule,
            gain if strategy is None else strategy.gain,
            frames,
            repeat_sigma_mm,
            repeat_sigma_deg,
            progress,
        )
    alg = algebra.MATRIX
    robot = scene.robot
    n = int(T_base_tcp0.shape[0])
    corrector: Corrector | None = None
    if strategy is not None and not strategy.is_plain_paper:
        if strategy.name in ("refine", "adaptive") and (
            strategy.refine.noise_mm is None or strategy.refine.noise_deg is None
        ):
            from dataclasses import replace

            nm, nd = measurement_noise(scene, frames)  # the tracker's, and the arm's scatter
            nm, nd = float(np.hypot(nm, repeat_sigma_mm)), float(np.hypot(nd, repeat_sigma_deg))
            strategy = replace(strategy, refine=strategy.refine.with_noise(nm, nd))
        corrector = strategy.corrector(T_tcp_tool_est)
    elif strategy is not None:
        gain = strategy.gain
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
        backend="numpy" if plain else backend,
    )
    command = np.array(T_base_tcp0, dtype=np.float64)  # what each controller was last sent
    T_true, ok = arms.command(command)  # home -> B0 through the nominal IK
    stop[~ok] = Decision.UNREACHABLE
    active = np.flatnonzero(ok)
    tries = 0 if strategy is None else strategy.backtrack
    seen_at = command.copy()  # the last command at which the tool was seen
    retreats = np.full(n, tries, dtype=np.int32)
    last_C = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()  # each trial's last move
    initial_mm = initial_rad = np.zeros(0)
    moves = 0
    moves_total = 0
    while active.size:
        M_true = scene.true_T_tracker_tool(T_true[active])
        meas = trk.measure(scene.tracker, scene.tool_drf, M_true, rng, frames)
        M = np.where(meas.valid[:, None, None], meas.T_tracker_drf, np.eye(4))
        Tg = T_tracker_target[active]
        R = law.residual(M, Tg, alg)  # eq. 2
        mm, rad = tf.translation_norm(R), tf.rotation_angle(R)
        if moves == 0:
            initial_mm, initial_rad = mm, rad
        code = rule.decide(mm, rad, initial_mm, moves, initial_rad)
        code[~meas.valid] = Decision.NO_MEASUREMENT
        # lost from view after a move: redo that move from where the tool was seen, halved
        back = ~meas.valid & (retreats[active] > 0) & (moves > 0)
        code[back] = Decision.MOVE
        seen_at[active[meas.valid]] = command[active[meas.valid]]
        done = code != Decision.MOVE
        decided = np.flatnonzero(done & meas.valid)  # stopped on a measurement
        if corrector is not None and decided.size:  # the last move's pair, for the final refit
            corrector.observe(active[decided], command[active[decided]], M[decided], R[decided])
        still = np.flatnonzero(~done & ~back)
        go = active[still]
        if corrector is None:
            C = law.correction(T_tcp_tool_est[go], R[still], gain, alg)  # eq. 5
        else:
            C = corrector.correct(go, command[go], M[still], R[still], moves)
            flagged = corrector.model_error[go]
            if flagged.any():  # the motions contradict every calibration: stopped, not moved
                code[still[flagged]] = Decision.MODEL_MISMATCH
                still, go, C = still[~flagged], go[~flagged], C[~flagged]
        last_C[go] = C
        B_before = command[go]
        command[go] = law.next_command(B_before, C, alg)  # eq. 6
        ret = active[back]
        if ret.size:  # the lost move again from where the tool was seen, half as long
            last_C[ret] = shorten(last_C[ret], 0.5)
            command[ret] = law.next_command(seen_at[ret], last_C[ret], alg)
            retreats[ret] -= 1
        mask = np.zeros(n, dtype=bool)
        mask[go] = True
        mask[ret] = True
        if mask.any():
            T_true, ok = arms.command(command, mask)  # refused before moving if IK fails
            for k in range(1, tries + 1):  # refused: retry shorter (the arm has not moved)
                refused = ~ok[go]
                if not refused.any():
                    break
                again = go[refused]
                C_short = shorten(C[refused], 0.5**k)
                last_C[again] = C_short
                command[again] = law.next_command(B_before[refused], C_short, alg)
                mask[:] = False
                mask[again] = True
                T_true, ok_again = arms.command(command, mask)
                ok[again] = ok_again[again]
            code[still[~ok[go]]] = Decision.UNREACHABLE
            code[np.flatnonzero(back)[~ok[ret]]] = Decision.UNREACHABLE
        finished = code != Decision.MOVE
        ids = active[finished]
        seen = code[finished] != Decision.NO_MEASUREMENT
        stop[ids] = code[finished]
        iters[ids] = moves
        fin_mm[ids] = np.where(seen, mm[finished], np.nan)
        fin_deg[ids] = np.where(seen, np.degrees(rad[finished]), np.nan)
        R_true = law.residual(M_true[finished], Tg[finished], alg)
        true_mm[ids] = tf.translation_norm(R_true)
        true_deg[ids] = tf.rotation_angle_deg(R_true)
        if progress is not None:
            progress(int(np.count_nonzero(stop)), n)
        keep = ~finished
        active, initial_mm, initial_rad = active[keep], initial_mm[keep], initial_rad[keep]
        moves += 1
        moves_total += int(active.size)
    if corrector is not None:
        corrector.finish()  # the final robust refit of every trial's calibration
    return TwinBatchResult(stop, iters, fin_mm, fin_deg, true_mm, true_deg, moves_total, corrector)


def measurement_noise(scene: LabScene, frames: int, samples: int = 256) -> tuple[float, float]:
    """Standard deviation (mm, deg) of one measurement of the tool DRF at the nominal target,
    ``frames`` frames averaged: per-axis translation and rotation-vector scatter of ``samples``
    draws from a fixed private stream (the trial streams are not touched)."""
    rng = np.random.default_rng(20140101)
    T = np.broadcast_to(scene.T_tracker_target, (samples, 4, 4))
    m = trk.measure(scene.tracker, scene.tool_drf, T, rng, frames)
    if not bool(np.any(m.valid)):
        return 0.05, 0.05
    D = tf.compose(tf.inverse(T[m.valid]), m.T_tracker_drf[m.valid])
    from scipy.spatial.transform import Rotation

    rv = Rotation.from_matrix(D[:, :3, :3]).as_rotvec()
    mm = float(np.sqrt(np.mean(D[:, :3, 3] ** 2)))
    deg = float(np.degrees(np.sqrt(np.mean(rv**2))))
    return max(mm, 1e-3), max(deg, 1e-4)
