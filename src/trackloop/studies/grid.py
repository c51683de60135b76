"""The trial grid of a study: each variation of Table 2 swept against the calibration error.

Eq. 8 of the paper: ``X = I``, ``G = Y = I`` (tracker = robot base), so the estimate is
``X* = N^-1`` and the tool is measured at ``M_j = B_j``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from trackloop.geometry import transforms as tf
from trackloop.studies.config import VARIATIONS, PoseSpec, StudyConfig, Variation

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Grid:
    """Trials in variation-major, value, then ``N_theta`` order; arrays of length ``n``.

    ``variation`` holds indices into :data:`~trackloop.studies.config.VARIATIONS`.
    """

    variation: NDArray[np.int8]
    value: Array
    n_theta_deg: Array
    T_base_tcp0: Array  # (n, 4, 4) initial robot pose B0
    T_tracker_target: Array  # (n, 4, 4) target T
    T_tcp_tool_est: Array  # (n, 4, 4) X* = N^-1 X with X = I

    @property
    def n(self) -> int:
        return int(self.value.shape[0])

    def take(self, idx: NDArray[np.intp]) -> Grid:
        return Grid(
            self.variation[idx],
            self.value[idx],
            self.n_theta_deg[idx],
            self.T_base_tcp0[idx],
            self.T_tracker_target[idx],
            self.T_tcp_tool_est[idx],
        )


def nominal_pose(spec: PoseSpec) -> Array:
    return tf.pose_from_rotvec(np.radians(spec.rotvec_deg), spec.translation_mm)


def perturbation(
    kind: str,
    values: Array,
    axis: tuple[float, float, float],
    direction: tuple[float, float, float],
) -> Array:
    """Perturbations ``(m, 4, 4)``: a rotation of ``values`` degrees about ``axis`` (``kind`` ending
    in ``theta``) or a translation of ``values`` mm along ``direction`` (``kind`` ending in ``d``).
    """
    v = np.asarray(values, dtype=np.float64)
    if kind.endswith("theta"):
        return tf.make_pose(tf.rotation_about_axis(axis, np.radians(v)), np.zeros((v.size, 3)))
    return tf.make_pose(
        np.broadcast_to(np.eye(3), (v.size, 3, 3)), v[:, None] * np.asarray(direction)
    )


def calibration_error(cfg: StudyConfig, n_theta_deg: Array) -> Array:
    """``N`` (m, 4, 4): a rotation of ``n_theta_deg`` about ``cfg.n_axis`` (paper, Methods)."""
    return perturbation("theta", n_theta_deg, cfg.n_axis, cfg.n_axis)


def _apply(nominal: Array, P: Array, side: str) -> Array:
    return tf.compose(nominal, P) if side == "right" else tf.compose(P, nominal)


def build_grid(
    cfg: StudyConfig,
    variations: tuple[Variation, ...] = VARIATIONS,
    T_base_tcp_nominal: Array | None = None,
    T_tracker_target_nominal: Array | None = None,
    T_tcp_tool: Array | None = None,
) -> Grid:
    """All trials of ``cfg``: for each variation, each of its values against each ``N_theta``.

    The nominal start, target and the calibration ``X`` default to the paper's simulation
    (``cfg.b0_nominal``, ``cfg.t_nominal``, ``X = I``); the digital twin passes its own.
    """
    n_vals = cfg.n_theta_deg.values()
    X = np.eye(4) if T_tcp_tool is None else T_tcp_tool
    X_est_per_n = tf.compose(tf.inverse(calibration_error(cfg, n_vals)), X)  # X* = N^-1 X (eq. 2)
    B0_nom = nominal_pose(cfg.b0_nominal) if T_base_tcp_nominal is None else T_base_tcp_nominal
    T_nom = nominal_pose(cfg.t_nominal) if T_tracker_target_nominal is None else (
        T_tracker_target_nominal
    )
    parts: list[tuple[int, Array, Array, Array, Array]] = []
    for k, var in enumerate(VARIATIONS):
        if var not in variations:
            continue
        vals = cfg.sweep(var).values()
        on_b0 = var.startswith("B0")
        axis = cfg.b0_axis if on_b0 else cfg.t_axis
        direction = cfg.b0_dir if on_b0 else cfg.t_dir
        P = perturbation(var, vals, axis, direction)
        B0 = _apply(B0_nom, P, cfg.side) if on_b0 else np.broadcast_to(B0_nom, P.shape)
        T = np.broadcast_to(T_nom, P.shape) if on_b0 else _apply(T_nom, P, cfg.side)
        parts.append((k, vals, B0, T, X_est_per_n))
    m = len(n_vals)
    variation = np.concatenate([np.full(len(v) * m, k, dtype=np.int8) for k, v, *_ in parts])
    value = np.concatenate([np.repeat(v, m) for _, v, *_ in parts])
    n_theta = np.concatenate([np.tile(n_vals, len(v)) for _, v, *_ in parts])
    B0_all = np.concatenate([np.repeat(B, m, axis=0) for _, _, B, _, _ in parts])
    T_all = np.concatenate([np.repeat(T, m, axis=0) for _, _, _, T, _ in parts])
    X_all = np.concatenate([np.tile(X, (len(v), 1, 1)) for _, v, _, _, X in parts])
    return Grid(variation, value, n_theta, B0_all, T_all, X_all)


@dataclass(frozen=True, slots=True)
class TrialSpec:
    """One trial of eq. 8: every perturbation of Table 2 at once (degrees and mm)."""

    n_theta_deg: float = 0.0
    b0_rot_deg: float = 0.0
    b0_trans_mm: float = 0.0
    t_rot_deg: float = 0.0
    t_trans_mm: float = 0.0


def trial_poses(cfg: StudyConfig, spec: TrialSpec) -> tuple[Array, Array, Array]:
    """``(B0, T, X*)`` (each (4, 4)) of one trial: ``P = [R(axis, rot), trans * dir]`` applied
    to the nominal start and target on ``cfg.side``, and ``X* = N^-1``."""
    P_b0 = tf.make_pose(
        tf.rotation_about_axis(cfg.b0_axis, np.radians(spec.b0_rot_deg)),
        spec.b0_trans_mm * np.asarray(cfg.b0_dir),
    )
    P_t = tf.make_pose(
        tf.rotation_about_axis(cfg.t_axis, np.radians(spec.t_rot_deg)),
        spec.t_trans_mm * np.asarray(cfg.t_dir),
    )
    B0 = _apply(nominal_pose(cfg.b0_nominal), P_b0, cfg.side)
    T = _apply(nominal_pose(cfg.t_nominal), P_t, cfg.side)
    X_est = tf.inverse(calibration_error(cfg, np.array([spec.n_theta_deg]))[0])
    return B0, T, X_est
