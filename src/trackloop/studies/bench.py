"""Benchmarks: the batched engine against the straightforward per-trial loop.

The per-trial baseline is :class:`~trackloop.targeting.loop.TargetingLoop` driving the paper's
ideal robot and noise-free tracker, one trial after another: the same algorithm, 4x4 matrices,
SVD re-orthonormalisation, input checks on every move, as a user's own script would be.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from trackloop.models.paper import IdealRobot, RigidTracker
from trackloop.studies.config import preset
from trackloop.studies.engine import run_batch
from trackloop.studies.grid import Grid, build_grid
from trackloop.targeting.loop import LoopResult, TargetingLoop
from trackloop.targeting.stopping import StopRule


def per_trial(grid: Grid, rows: np.ndarray, rule: StopRule, gain: float = 1.0) -> list[LoopResult]:
    """Run trials ``rows`` of ``grid`` one by one through the single-trial loop."""
    out = []
    for i in rows:
        robot = IdealRobot(grid.T_base_tcp0[i])
        loop = TargetingLoop(grid.T_tcp_tool_est[i], rule, gain)
        out.append(loop.run(robot, RigidTracker(robot), grid.T_tracker_target[i]))
    return out


def bench_engine(
    baseline_trials: int = 1000,
    repeat: int = 3,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Time the engine on the whole simulation grid (median of ``repeat`` runs) and the
    per-trial loop on a uniform random sample of it; compare time per trial."""
    cfg = preset("simulation")
    grid = build_grid(cfg)
    times = []
    for k in range(repeat):
        if progress:
            progress(f"engine run {k + 1}/{repeat}")
        t0 = time.perf_counter()
        run_batch(grid.T_base_tcp0, grid.T_tracker_target, grid.T_tcp_tool_est, cfg.rule)
        times.append(time.perf_counter() - t0)
    engine_s = statistics.median(times)
    rows = np.random.default_rng(seed).choice(
        grid.n, size=min(baseline_trials, grid.n), replace=False
    )
    if progress:
        progress(f"per-trial loop on {rows.size} sampled trials")
    t0 = time.perf_counter()
    per_trial(grid, rows, cfg.rule)
    baseline_s = time.perf_counter() - t0
    speedup = (baseline_s / rows.size) / (engine_s / grid.n)
    return {
        "trials": grid.n,
        "engine_s": engine_s,
        "baseline_trials": int(rows.size),
        "baseline_s": baseline_s,
        "speedup": speedup,
        "engine_runs_s": times,
        "seed": seed,
    }
