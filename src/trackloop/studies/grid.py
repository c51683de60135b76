"""The trial grid of a study: each variation of Table 2 swept against the calibration error.

Eq. 8 of the paper: ``X = I``, ``G = Y = I`` (tracker = robot base), so the estimate is
``X* = N^-1`` and the tool is measured at ``M_j = B_j``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from trackloop.geometry import transforms as tf
from trackloop.studies.config import VARIATIONS, PoseSpec, StudyConfig, Variation

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class TrialIndex:
    """Per trial: variation (index into ``VARIATIONS``), its value and ``N_theta`` (deg)."""

    variation: NDArray[np.int8]
    value: Array
    n_theta_deg: Array

    @property
    def n(self) -> int:
        return int(self.value.shape[0])

    @staticmethod
    def concat(parts: list[TrialIndex]) -> TrialIndex:
        return TrialIndex(
            np.concatenate([p.variation for p in parts]),
            np.concatenate([p.value for p in parts]),
            np.concatenate([p.n_theta_deg for p in parts]),
        )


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

    @property
    def index(self) -> TrialIndex:
        """Which trial is which, without the poses."""
        return TrialIndex(self.variation, self.value, self.n_theta_deg)

    @staticmethod
    def concat(blocks: list[Grid]) -> Grid:
        """The blocks one after the other (as :func:`grid_blocks` yields them)."""
        return Grid(*(np.concatenate([getattr(b, f) for b in blocks]) for f in _GRID_FIELDS))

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


def grid_blocks(
    cfg: StudyConfig,
    variations: tuple[Variation, ...] = VARIATIONS,
    T_base_tcp_nominal: Array | None = None,
    T_tracker_target_nominal: Array | None = None,
    T_tcp_tool: Array | None = None,
    block_trials: int | None = None,
) -> Iterator[Grid]:
    """The trials of :func:`build_grid`, in the same order, as blocks of at most
    ``block_trials`` trials (at least one variation value each; ``None``: one block per
    variation). Large sweeps run block by block, so the poses of only one block are in memory.
    """
    n_vals = cfg.n_theta_deg.values()
    m = len(n_vals)
    X = np.eye(4) if T_tcp_tool is None else T_tcp_tool
    X_est_per_n = tf.compose(tf.inverse(calibration_error(cfg, n_vals)), X)  # X* = N^-1 X (eq. 2)
    B0_nom = nominal_pose(cfg.b0_nominal) if T_base_tcp_nominal is None else T_base_tcp_nominal
    T_nom = (
        nominal_pose(cfg.t_nominal)
        if T_tracker_target_nominal is None
        else T_tracker_target_nominal
    )
    for k, var in enumerate(VARIATIONS):
        if var not in variations:
            continue
        all_vals = cfg.sweep(var).values()
        per_block = all_vals.size if block_trials is None else max(1, block_trials // m)
        on_b0 = var.startswith("B0")
        axis = cfg.b0_axis if on_b0 else cfg.t_axis
        direction = cfg.b0_dir if on_b0 else cfg.t_dir
        for start in range(0, all_vals.size, per_block):
            vals = all_vals[start : start + per_block]
            P = perturbation(var, vals, axis, direction)
            B0 = _apply(B0_nom, P, cfg.side) if on_b0 else np.broadcast_to(B0_nom, P.shape)
            T = np.broadcast_to(T_nom, P.shape) if on_b0 else _apply(T_nom, P, cfg.side)
            yield Grid(
                np.full(vals.size * m, k, dtype=np.int8),
                np.repeat(vals, m),
                np.tile(n_vals, vals.size),
                np.repeat(B0, m, axis=0),
                np.repeat(T, m, axis=0),
                np.tile(X_est_per_n, (vals.size, 1, 1)),
            )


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
    return Grid.concat(
        list(grid_blocks(cfg, variations, T_base_tcp_nominal, T_tracker_target_nominal, T_tcp_tool))
    )


_GRID_FIELDS = (
    "variation",
    "value",
    "n_theta_deg",
    "T_base_tcp0",
    "T_tracker_target",
    "T_tcp_tool_est",
)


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
