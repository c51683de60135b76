"""The calibration error of a real calibration, estimated by the bootstrap of its pose pairs.

The pose pairs behind a calibration file are resampled with replacement (as many pairs as the
file has), each resample is calibrated with the file's method and refinement, and the error of
resample ``b`` against the full estimate, ``N_b = X_full X_b⁻¹`` (so ``X_b = N_b⁻¹ X_full``,
the form ``X* = N⁻¹ X`` of the studies), is one draw of the calibration error ``N``: the spread
of ``X_b`` about ``X_full`` stands for the spread of ``X_full`` about the unknown true ``X``
(Efron's bootstrap). ``N`` is expressed in the TCP frame; the study applies it to the scene's
true ``X``, which is an approximation when the user's tool differs from the scene's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trackloop.calibration import (
    PoseSamples,
    calibrate,
    check_pose_pairs,
    pose_error,
    read_calibration,
    read_pose_pairs,
)
from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.montecarlo.config import MIN_RESAMPLES, Bootstrap

Array = NDArray[np.float64]


@dataclass(frozen=True)
class BootstrapResult:
    """``N`` (``(B, 4, 4)``) of the resamples that calibrated, and what to record of them."""

    N: Array
    info: dict[str, Any]


def bootstrap_errors(spec: Bootstrap, rng: np.random.Generator) -> BootstrapResult:
    """Calibrate ``spec.resamples`` resamples of the pose pairs; ``N_b`` of each that
    calibrates (a resample whose motions are degenerate is dropped and counted).

    Raises
    ------
    InputError
        The files do not read, the full set does not calibrate, or fewer than
        :data:`~trackloop.montecarlo.config.MIN_RESAMPLES` resamples calibrate.
    """
    cf = read_calibration(spec.calibration)
    samples = read_pose_pairs(spec.pairs)
    try:  # the pairs of another recording would bootstrap a wrong uncertainty that looks right
        check_pose_pairs(cf.calibration, samples)
    except InputError as exc:
        raise InputError(f"bootstrap: {spec.pairs}: {exc}") from None
    method, refine = cf.calibration.method, cf.calibration.refined
    try:
        full = calibrate(samples, method, refine=refine)
    except InputError as exc:
        raise InputError(
            f"bootstrap: the pose pairs {spec.pairs} do not calibrate: {exc}"
        ) from None
    X_full = np.asarray(full.T_tcp_tool)
    file_mm, file_deg = pose_error(X_full, cf.calibration.T_tcp_tool)
    B, M, G = (
        np.asarray(a)
        for a in (samples.T_base_tcp, samples.T_tracker_tool, samples.T_tracker_basedrf)
    )
    n = samples.n
    Ns: list[Array] = []
    failed = 0
    for _ in range(spec.resamples):
        idx = rng.integers(0, n, n)
        sub = PoseSamples(B[idx], M[idx], G[idx], tuple(samples.labels[i] for i in idx))
        try:
            X_b = np.asarray(calibrate(sub, method, refine=refine, force=True).T_tcp_tool)
        except InputError:
            failed += 1
            continue
        Ns.append(tf.compose(X_full, tf.inverse(X_b)))
    if len(Ns) < MIN_RESAMPLES:
        raise InputError(
            f"bootstrap: only {len(Ns)} of {spec.resamples} resamples of {spec.pairs} calibrate "
            f"(need {MIN_RESAMPLES}): the pose pairs have too little motion diversity to resample"
        )
    N = np.stack(Ns)
    mm = tf.translation_norm(N)
    deg = tf.rotation_angle_deg(N)
    info = {
        "pairs": n,
        "method": str(method.value),
        "refined": bool(refine),
        "resamples": spec.resamples,
        "calibrated": len(Ns),
        "failed": failed,
        "recalibration_vs_file_mm": file_mm,
        "recalibration_vs_file_deg": file_deg,
        "error_mm": {"median": float(np.median(mm)), "p95": float(np.quantile(mm, 0.95))},
        "error_deg": {"median": float(np.median(deg)), "p95": float(np.quantile(deg, 0.95))},
    }
    return BootstrapResult(N, info)
