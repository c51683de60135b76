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

from trackloop.geometry import algebra
from trackloop.geometry import transforms as tf
from trackloop.models import kinematics as kin
from trackloop.models import tracker as trk
from trackloop.models.lab import LabScene
from trackloop.targeting import law
from trackloop.targeting.stopping import Decision, StopRule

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

    @property
    def converged(self) -> NDArray[np.bool_]:
        return np.asarray(self.stop == Decision.CONVERGED)


def random_small_poses(
    rng: np.random.Generator, n: int, sigma_mm: float, sigma_deg: float
) -> Array:
    """``n`` rigid perturbations: Gaussian rotation vector (``sigma_deg`` per axis) and
    translation (``sigma_mm`` per axis), shape (n, 4, 4)."""
    rv = rng.normal(scale=np.radians(sigma_deg), size=(n, 3))
    t = rng.normal(scale=sigma_mm, size=(n, 3))
    return tf.pose_from_rotvec(rv, t)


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
    """
    rule = rule if rule is not None else StopRule()
    alg = algebra.MATRIX
    robot = scene.robot
    n = int(T_base_tcp0.shape[0])
    stop = np.zeros(n, dtype=np.int8)
    iters = np.zeros(n, dtype=np.int32)
    fin_mm, fin_deg = np.full(n, np.nan), np.full(n, np.nan)
    true_mm, true_deg = np.full(n, np.nan), np.full(n, np.nan)

    q_home = np.broadcast_to(scene.q_home, (n, robot.n_joints))
    ik0 = kin.ik_batch(robot, T_base_tcp0, q_home)
    stop[~ik0.ok] = Decision.UNREACHABLE
    active = np.flatnonzero(ik0.ok)
    q = ik0.q[active]
    B = np.array(T_base_tcp0[active])
    Tg = T_tracker_target[active]
    Xe = T_tcp_tool_est[active]
    dh = true_dh[active]
    tool = (np.broadcast_to(robot.T_flange_tcp, (n, 4, 4)) if true_tool is None else true_tool)[
        active
    ]
    rep = random_small_poses(rng, active.size, repeat_sigma_mm, repeat_sigma_deg)
    initial_mm = np.zeros(active.size)
    moves = 0
    moves_total = 0
    while active.size:
        B_true = tf.compose(kin.fk_dh(dh, tool, q), rep)
        M_true = scene.true_T_tracker_tool(B_true)
        meas = trk.measure(scene.tracker, scene.tool_drf, M_true, rng, frames)
        M = np.where(meas.valid[:, None, None], meas.T_tracker_drf, np.eye(4))
        R = law.residual(M, Tg, alg)  # eq. 2
        mm, rad = tf.translation_norm(R), tf.rotation_angle(R)
        if moves == 0:
            initial_mm = mm
        code = rule.decide(mm, rad, initial_mm, moves)
        code[~meas.valid] = Decision.NO_MEASUREMENT
        R_true = law.residual(M_true, Tg, alg)
        done = code != Decision.MOVE
        C = law.correction(Xe[~done], R[~done], gain, alg)  # eq. 5
        B_next = law.next_command(B[~done], C, alg)  # eq. 6
        ik = kin.ik_batch(robot, B_next, q[~done]) if B_next.shape[0] else None
        still = np.flatnonzero(~done)
        refused = np.zeros(active.size, dtype=bool)
        if ik is not None:
            refused[still[~ik.ok]] = True
        code[refused] = Decision.UNREACHABLE
        finished = done | refused
        ids = active[finished]
        stop[ids] = code[finished]
        iters[ids] = moves
        fin_mm[ids] = np.where(code[finished] == Decision.NO_MEASUREMENT, np.nan, mm[finished])
        fin_deg[ids] = np.where(
            code[finished] == Decision.NO_MEASUREMENT, np.nan, np.degrees(rad[finished])
        )
        true_mm[ids] = tf.translation_norm(R_true[finished])
        true_deg[ids] = tf.rotation_angle_deg(R_true[finished])
        if progress is not None:
            progress(int(np.count_nonzero(stop)), n)
        if ik is None:
            break
        moved = ik.ok
        keep = still[moved]
        active = active[keep]
        q = ik.q[moved]
        B = B_next[moved]
        Tg, Xe, dh, tool, initial_mm = Tg[keep], Xe[keep], dh[keep], tool[keep], initial_mm[keep]
        rep = random_small_poses(rng, active.size, repeat_sigma_mm, repeat_sigma_deg)
        moves += 1
        moves_total += int(active.size)
    return TwinBatchResult(stop, iters, fin_mm, fin_deg, true_mm, true_deg, moves_total)
