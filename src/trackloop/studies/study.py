"""Run a study: build the grid, push it through the engine, compute the metrics."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from trackloop.errors import InputError
from trackloop.studies.config import UNITS, VARIATIONS, StudyConfig, Variation
from trackloop.studies.engine import Arithmetic, BatchResult, run_batch
from trackloop.studies.grid import Grid, build_grid
from trackloop.studies.metrics import VariationMetrics, variation_metrics
from trackloop.targeting.stopping import Decision


@dataclass(frozen=True)
class StudyResult:
    config: StudyConfig
    grid: Grid
    result: BatchResult
    metrics: dict[Variation, VariationMetrics]
    engine_s: float
    arithmetic: str = "rigid"

    def trials_frame(self) -> pd.DataFrame:
        """One row per trial (the content of ``trials.parquet``)."""
        g, r = self.grid, self.result
        labels = np.array([Decision(c).label for c in range(len(Decision))])
        return pd.DataFrame(
            {
                "variation": pd.Categorical.from_codes(g.variation, pd.Index(list(VARIATIONS))),
                "value": g.value,
                "unit": np.array([UNITS[v] for v in VARIATIONS])[g.variation],
                "n_theta_deg": g.n_theta_deg,
                "converged": r.converged,
                "iterations": r.iterations,
                "final_mm": r.final_mm,
                "final_deg": r.final_deg,
                "stop_reason": labels[r.stop],
            }
        )


#: Largest grid run in one go (poses of every trial are held in memory: ~0.4 kB per trial).
MAX_TRIALS = 5_000_000


def check_trial_count(cfg: StudyConfig) -> None:
    """Refuse a study too large for one run, before any work starts."""
    if cfg.n_trials > MAX_TRIALS:
        raise InputError(
            f"study: {cfg.n_trials:,} trials asked for, at most {MAX_TRIALS:,} fit one run "
            "(about 0.5 kB each); use coarser steps or split the sweep into several configs"
        )


def run_study(
    cfg: StudyConfig,
    arithmetic: Arithmetic = "rigid",
    variations: tuple[Variation, ...] = VARIATIONS,
    progress: Callable[[int, int], None] | None = None,
) -> StudyResult:
    """Every trial of ``cfg`` through the engine, and the metrics of each variation.

    Raises
    ------
    InputError
        If the sweeps ask for more than :data:`MAX_TRIALS` trials in one run.
    """
    check_trial_count(cfg)
    grid = build_grid(cfg, variations)
    t0 = time.perf_counter()
    res = run_batch(
        grid.T_base_tcp0,
        grid.T_tracker_target,
        grid.T_tcp_tool_est,
        cfg.rule,
        cfg.gain,
        arithmetic=arithmetic,
        progress=progress,
    )
    engine_s = time.perf_counter() - t0
    n_vals = cfg.n_theta_deg.values()
    metrics: dict[Variation, VariationMetrics] = {}
    for k, var in enumerate(VARIATIONS):
        if var not in variations:
            continue
        rows = np.flatnonzero(grid.variation == k)
        vals = cfg.sweep(var).values()
        shape = (vals.size, n_vals.size)
        metrics[var] = variation_metrics(
            vals, n_vals, res.converged[rows].reshape(shape), res.iterations[rows].reshape(shape)
        )
    return StudyResult(cfg, grid, res, metrics, engine_s, arithmetic)
