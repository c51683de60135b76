"""The bench's compiled-kernel entries: timed at each thread count, compared trial by trial."""

from __future__ import annotations

import numpy as np
import pytest

from trackloop import kernels
from trackloop.studies import bench
from trackloop.studies.config import preset
from trackloop.studies.engine import BatchResult, run_batch
from trackloop.studies.grid import build_grid


def test_thread_counts_keep_what_the_machine_has():
    top = kernels.max_threads()
    assert bench.thread_counts(None) == tuple(t for t in bench.DEFAULT_THREADS if t <= top)
    assert bench.thread_counts((top + 5, 1, 1)) == (1,)
    assert bench.thread_counts((top + 5,)) == (1,)


def test_paper_entry_times_each_thread_count_and_checks_the_result():
    cfg = preset("simulation")
    g = build_grid(cfg).take(np.arange(0, 102_184, 50))
    ref = run_batch(g.T_base_tcp0, g.T_tracker_target, g.T_tcp_tool_est, cfg.rule)
    out = bench.bench_paper_compiled(g, cfg.rule, ref, numpy_s=2.0, repeat=2, threads=(1,))
    row = out["threads"]["1"]
    assert len(row["runs_s"]) == 2 and row["s"] == pytest.approx(np.median(row["runs_s"]))
    assert row["ratio"] == pytest.approx(2.0 / row["s"])
    eq = out["equal"]
    assert eq["stop_equal"] and eq["iterations_equal"]
    assert eq["final_mm_max_diff"] <= 1e-9 and eq["final_deg_max_diff"] <= 1e-9


def test_comparison_reports_what_differs():
    a = BatchResult(
        np.array([1, 3], np.int8),
        np.array([4, 100], np.int32),
        np.array([0.5, 2.0]),
        np.array([0.01, 0.2]),
    )
    same = bench.compare_batch(a, a)
    assert same == {
        "stop_equal": True,
        "iterations_equal": True,
        "final_mm_max_diff": 0.0,
        "final_deg_max_diff": 0.0,
    }
    b = BatchResult(
        np.array([1, 1], np.int8),
        np.array([4, 99], np.int32),
        np.array([0.5, np.nan]),
        np.array([0.01, 0.25]),
    )
    diff = bench.compare_batch(a, b)
    assert not diff["stop_equal"] and not diff["iterations_equal"]
    assert np.isnan(diff["final_mm_max_diff"])  # finite in one, NaN in the other
    assert diff["final_deg_max_diff"] == pytest.approx(0.05)


def test_twin_entry_runs_the_oracle_and_the_compiled_loop_on_the_same_trials():
    out = bench.bench_twin(repetitions=1, baseline_trials=2, seed=0, threads=(1,))
    assert out["batched_trials"] == 308 and out["baseline_trials"] == 2
    comp = out["compiled"]
    row = comp["threads"]["1"]
    assert row["ratio"] == pytest.approx(out["batched_s"] / row["s"])
    # same trials, same moves: the moves per second differ by the time only
    assert row["iterations_per_s"] == pytest.approx(out["batched_moves"] / row["s"])
    eq = comp["equal"]
    assert eq["stop_equal"] and eq["iterations_equal"] and eq["moves_equal"]
    for key in ("final_mm", "final_deg", "true_mm", "true_deg"):
        assert eq[f"{key}_max_diff"] <= 1e-9, key
    none = bench.bench_twin(repetitions=1, baseline_trials=1, compiled=False)
    assert none["compiled"] is None


def test_default_twin_entry_is_study_sized():
    assert 308 * bench.TWIN_REPETITIONS >= 100_000


def test_bench_crc_times_both_on_the_same_bytes_and_checks_they_agree():
    out = bench.bench_crc(kib=4, repeat=2, seed=1)
    assert out["bytes"] == 4096 and out["equal"] is True
    assert len(out["python_runs_s"]) == 2 and len(out["compiled_runs_s"]) == 2
    assert out["compiled_passes"] >= 1 and out["python_mb_s"] > 0 and out["compiled_mb_s"] > 0
    alone = bench.bench_crc(kib=1, repeat=1, compiled=False)
    assert alone["compiled_mb_s"] is None and alone["equal"] is None and alone["ratio"] is None
