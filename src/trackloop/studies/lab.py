"""The ``lab`` preset: the paper's experiment (Table 2, experiment steps) through the twin.

Each repetition draws one true arm from the kinematic-error preset and its own noise; the grid
of the experiment preset (Nθ 0-60° by 10°, B0θ/Tθ by 6°, B0d/Td by 15 mm) runs against every
repetition. The calibration error enters in two ways:

- ``injected``: ``X* = N⁻¹ X`` with the true ``X`` (as the paper does);
- ``simulated``: ``X* = N⁻¹ X_cal`` with ``X_cal`` estimated by :func:`trackloop.calibration.
  calibrate` from pose pairs the twin records (robot errors and tracker noise included), so the
  ``Nθ = 0`` row is the loop with a real calibration.

Noise and the 0.05° threshold: one Optotrak frame of our 4-marker DRF has a rotation noise of
about 0.16° (median), three times the threshold, so a single-frame loop stops only when the
noise happens to be small. We average ``frames`` tracker frames per measurement (default 100:
0.02 s at the Certus' 4600 Hz); the report shows 1, 10 and 100 frames side by side.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import pandas as pd

from trackloop.calibration import PoseSamples, calibrate, pose_error
from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.models import kinematics as kin
from trackloop.models import robot_twin as twin
from trackloop.models import tracker as trk
from trackloop.models.lab import LabLayout, LabScene, build_scene
from trackloop.studies.config import UNITS, VARIATIONS, StudyConfig, Variation, preset
from trackloop.studies.grid import Grid, build_grid
from trackloop.studies.lab_engine import TwinBatchResult, run_twin_batch
from trackloop.studies.metrics import VariationMetrics
from trackloop.studies.study import metrics_by_variation
from trackloop.targeting.stopping import Decision

CalibrationMode = Literal["injected", "simulated"]


def _lab_study() -> StudyConfig:
    return preset("experiment").with_(preset="lab")


@dataclass(frozen=True, slots=True)
class LabConfig:
    """Everything the lab preset depends on (validated)."""

    layout: LabLayout = field(default_factory=LabLayout)
    study: StudyConfig = field(default_factory=_lab_study)
    errors: str = "paper_lwr4plus"
    repetitions: int = 20
    frames: int = 100
    calibration: CalibrationMode = "injected"
    calibration_samples: int = 25
    calibration_spread_deg: float = 25.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.errors not in twin.ACCURACY_PRESETS:
            raise InputError(
                f"errors: expected one of {', '.join(twin.ACCURACY_PRESETS)}, got {self.errors!r}"
            )
        for name in ("repetitions", "frames", "calibration_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"{name}: expected a whole number >= 1, got {v!r}")
        if self.calibration not in ("injected", "simulated"):
            raise InputError(
                f"calibration: expected 'injected' or 'simulated', got {self.calibration!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def true_arms(scene: LabScene, cfg: LabConfig) -> list[kin.DHRobot]:
    """One true arm per repetition, drawn from the error preset with the repetition's seed."""
    errors = twin.ACCURACY_PRESETS[cfg.errors]
    return [
        twin.sample_true_robot(scene.robot, errors, np.random.default_rng([cfg.seed, r, 1]))
        for r in range(cfg.repetitions)
    ]


def simulate_calibration_samples(
    scene: LabScene,
    true_robot: kin.DHRobot,
    rng: np.random.Generator,
    n_samples: int = 25,
    spread_deg: float = 25.0,
    frames: int = 100,
    repeat_sigma_mm: float = 0.0,
    repeat_sigma_deg: float = 0.0,
) -> PoseSamples:
    """Record pose pairs as a user would: move the arm to joint configurations spread about
    home, read the controller's pose ``B_j`` (nominal FK) and measure both DRFs.

    Samples where a DRF is not seen are skipped (as a user would retake them); drawing stops
    once ``n_samples`` valid samples exist.

    Raises
    ------
    InputError
        If fewer than ``n_samples`` valid samples come out of 20 x ``n_samples`` attempts.
    """
    robot = scene.robot
    B_list, M_list, G_list = [], [], []
    for _ in range(20):
        m = 4 * n_samples
        q = scene.q_home + rng.uniform(-1, 1, size=(m, robot.n_joints)) * np.radians(spread_deg)
        q = np.clip(q, robot.q_lower_rad, robot.q_upper_rad)
        B = kin.fk(robot, q)
        scatter = twin.repeatability_errors(rng, m, repeat_sigma_mm, repeat_sigma_deg)
        B_true = tf.compose(kin.fk(true_robot, q), scatter)
        M = trk.measure(
            scene.tracker, scene.tool_drf, scene.true_T_tracker_tool(B_true), rng, frames
        )
        G = trk.measure(
            scene.tracker,
            scene.base_drf,
            np.broadcast_to(scene.T_tracker_basedrf, (m, 4, 4)),
            rng,
            frames,
        )
        ok = M.valid & G.valid
        B_list.append(B[ok])
        M_list.append(M.T_tracker_drf[ok])
        G_list.append(G.T_tracker_drf[ok])
        if sum(len(b) for b in B_list) >= n_samples:
            break
    Bs = np.concatenate(B_list)[:n_samples]
    if len(Bs) < n_samples:
        raise InputError(
            f"calibration: only {len(Bs)} of {n_samples} samples had both DRFs in view"
        )
    return PoseSamples(Bs, np.concatenate(M_list)[:n_samples], np.concatenate(G_list)[:n_samples])


@dataclass(frozen=True)
class LabResult:
    config: LabConfig
    scene: LabScene
    grid: Grid  # one repetition's grid
    result: TwinBatchResult  # all repetitions, repetition-major
    per_rep: list[dict[Variation, VariationMetrics]]
    accuracy: list[Any]  # open-loop technical accuracy per repetition
    calibration_errors: list[tuple[float, float]]  # (mm, deg) of X* vs X per repetition
    engine_s: float

    def trials_frame(self) -> pd.DataFrame:
        g, r, R = self.grid, self.result, self.config.repetitions
        labels = np.array([Decision(c).label for c in range(len(Decision))])
        return pd.DataFrame(
            {
                "repetition": np.repeat(np.arange(R), g.n),
                "variation": pd.Categorical.from_codes(
                    np.tile(g.variation, R), pd.Index(list(VARIATIONS))
                ),
                "value": np.tile(g.value, R),
                "unit": np.tile(np.array([UNITS[v] for v in VARIATIONS])[g.variation], R),
                "n_theta_deg": np.tile(g.n_theta_deg, R),
                "converged": r.converged,
                "iterations": r.iterations,
                "final_mm": r.final_mm,
                "final_deg": r.final_deg,
                "true_mm": r.true_mm,
                "true_deg": r.true_deg,
                "stop_reason": labels[r.stop],
            }
        )


def run_lab(
    cfg: LabConfig, progress: Callable[[int, int], None] | None = None, frames: int | None = None
) -> LabResult:
    """All repetitions of the lab grid through the twin, with the metrics per repetition."""
    scene = build_scene(cfg.layout)
    errors = twin.ACCURACY_PRESETS[cfg.errors]
    arms = true_arms(scene, cfg)
    study = cfg.study
    X_base: list[np.ndarray] = []
    cal_err: list[tuple[float, float]] = []
    for r, arm in enumerate(arms):
        if cfg.calibration == "simulated":
            samples = simulate_calibration_samples(
                scene,
                arm,
                np.random.default_rng([cfg.seed, r, 2]),
                cfg.calibration_samples,
                cfg.calibration_spread_deg,
                cfg.frames,
                errors.repeat_sigma_mm,
                errors.repeat_sigma_deg,
            )
            X_est = np.array(calibrate(samples).T_tcp_tool)
        else:
            X_est = scene.T_tcp_tool
        X_base.append(X_est)
        cal_err.append(pose_error(X_est, scene.T_tcp_tool))
    grids = [
        build_grid(
            study,
            T_base_tcp_nominal=scene.T_base_tcp_home,
            T_tracker_target_nominal=scene.T_tracker_target,
            T_tcp_tool=X,
        )
        for X in X_base
    ]
    g0 = grids[0]
    true_dh = np.concatenate([np.broadcast_to(a.dh, (g0.n, *a.dh.shape)) for a in arms])
    true_tool = np.concatenate([np.broadcast_to(a.T_flange_tcp, (g0.n, 4, 4)) for a in arms])
    t0 = time.perf_counter()
    res = run_twin_batch(
        scene,
        true_dh,
        true_tool,
        np.concatenate([g.T_base_tcp0 for g in grids]),
        np.concatenate([g.T_tracker_target for g in grids]),
        np.concatenate([g.T_tcp_tool_est for g in grids]),
        np.random.default_rng([cfg.seed, 0]),
        study.rule,
        study.gain,
        frames=cfg.frames if frames is None else frames,
        repeat_sigma_mm=errors.repeat_sigma_mm,
        repeat_sigma_deg=errors.repeat_sigma_deg,
        progress=progress,
    )
    engine_s = time.perf_counter() - t0
    per_rep = [
        metrics_by_variation(
            study,
            g0.variation,
            res.converged[r * g0.n : (r + 1) * g0.n],
            res.iterations[r * g0.n : (r + 1) * g0.n],
        )
        for r in range(cfg.repetitions)
    ]
    acc = [
        twin.measure_open_loop_accuracy(
            scene.robot,
            arm,
            np.random.default_rng([cfg.seed, r, 3]),
            repeat_sigma_mm=errors.repeat_sigma_mm,
            repeat_sigma_deg=errors.repeat_sigma_deg,
        )
        for r, arm in enumerate(arms)
    ]
    return LabResult(cfg, scene, g0, res, per_rep, acc, cal_err, engine_s)
