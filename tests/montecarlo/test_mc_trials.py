"""A chunk's trials: the poses they are built from, their streams, the two models, the
bootstrap of a real calibration."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from mc_support import LAB, ROOT, write_json

from trackloop.calibration import calibrate, write_calibration, write_pose_pairs
from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.models import robot_twin as twin
from trackloop.models.lab import LabLayout
from trackloop.montecarlo import config_from_mapping, load_config, read_trials, run_study
from trackloop.montecarlo.trials import Plan, draw_inputs, run_chunk, scene_for
from trackloop.studies.config import preset, read_config_file
from trackloop.studies.lab import simulate_calibration_samples
from trackloop.studies.study import run_study as run_paper_study


def test_poses_are_built_from_the_drawn_inputs() -> None:
    m = copy.deepcopy(LAB)
    m["inputs"]["start_offset"]["angle_deg"] = {"dist": "uniform", "low": 0, "high": 20}
    m["inputs"]["target_offset"] = {"translation_mm": 5.0, "direction": [0, 0, 1]}
    cfg = config_from_mapping(m)
    cols, poses = draw_inputs(Plan(cfg), 3)
    scene = scene_for(cfg.layout)
    P = tf.compose(tf.inverse(scene.T_base_tcp_home), poses["B0"])  # B0 = B0_nom P (right)
    np.testing.assert_allclose(tf.translation_norm(P), cols["start_trans_mm"], atol=1e-9)
    np.testing.assert_allclose(tf.rotation_angle_deg(P), cols["start_angle_deg"], atol=1e-7)
    N = tf.compose(scene.T_tcp_tool, tf.inverse(poses["X_est"]))  # X* = N^-1 X
    np.testing.assert_allclose(tf.rotation_angle_deg(N), cols["cal_angle_deg"], atol=1e-7)
    np.testing.assert_allclose(tf.translation_norm(N), cols["cal_trans_mm"], atol=1e-9)
    axis = np.stack([cols[f"cal_axis_{c}"] for c in "xyz"], 1)
    rv = tf.pose_from_rotvec(np.radians(cols["cal_angle_deg"])[:, None] * axis, np.zeros(3))
    np.testing.assert_allclose(N[:, :3, :3], rv[:, :3, :3], atol=1e-12)
    T_shift = tf.compose(tf.inverse(scene.T_tracker_target), poses["T"])
    np.testing.assert_allclose(T_shift[:, :3, 3], np.broadcast_to([0, 0, 5.0], (40, 3)), atol=1e-9)
    assert cols["trial"].tolist() == list(range(120, 160))


def test_an_input_keeps_its_draws_when_another_changes() -> None:
    a = config_from_mapping(LAB)
    m = copy.deepcopy(LAB)
    m["inputs"]["start_offset"]["translation_mm"] = {"dist": "uniform", "low": 5, "high": 6}
    b = config_from_mapping(m)
    ca, _ = draw_inputs(Plan(a), 0)
    cb, _ = draw_inputs(Plan(b), 0)
    for col in ("cal_angle_deg", "cal_trans_mm", "cal_axis_x", "start_dir_z", "noise_scale"):
        np.testing.assert_array_equal(ca[col], cb[col])
    assert not np.array_equal(ca["start_trans_mm"], cb["start_trans_mm"])


def test_a_chunk_is_the_same_whoever_runs_it_and_whatever_else_runs() -> None:
    cfg = config_from_mapping(LAB)
    one = run_chunk(Plan(cfg), 2)
    again = run_chunk(Plan(config_from_mapping(LAB)), 2)
    assert one.table.equals(again.table)
    assert one.stats == again.stats
    df = one.table.to_pandas()
    assert set(df["noise_scale"]) == {1.0, 2.0}  # two batches in the chunk
    assert df["moves"].max() <= 10
    assert df.loc[df.converged, "true_mm"].notna().all()


def test_the_paper_model_reproduces_the_papers_grid(tmp_path: Path) -> None:
    """examples/study-paper.toml is the B0θ sweep of `trackloop reproduce` trial for trial."""
    m = read_config_file(ROOT / "examples" / "study-paper.toml")
    m["study"]["chunk_size"] = 14_701  # no randomness: the chunking cannot change an outcome
    cfg = config_from_mapping(m, "study-paper.toml", ROOT / "examples")
    assert cfg.grid_points == 241 * 61
    res = run_study(cfg, tmp_path / "out")
    ours = read_trials(tmp_path / "out")
    ref = run_paper_study(preset("simulation"), variations=("B0_theta",))
    assert res.summary["grid"]["nmax_deg"] == ref.metrics["B0_theta"].nmax_deg == 57.0
    by_value = res.summary["grid"]["nmax_deg_by"]
    for v, n in ref.metrics["B0_theta"].nmax_by_value.items():
        assert by_value[f"start_offset.angle_deg={v:g}"] == n
    key_ours = np.round(ours["start_angle_deg"] * 4).astype(int) * 1000 + np.round(
        ours["cal_angle_deg"] * 4
    ).astype(int)
    key_ref = np.round(ref.grid.value * 4).astype(int) * 1000 + np.round(
        ref.grid.n_theta_deg * 4
    ).astype(int)
    a = ours.assign(key=key_ours).set_index("key").sort_index()
    order = np.argsort(key_ref)
    np.testing.assert_array_equal(a.index.to_numpy(), key_ref[order])
    np.testing.assert_array_equal(a["moves"].to_numpy(), ref.result.iterations[order])
    np.testing.assert_array_equal(a["converged"].to_numpy(), ref.result.converged[order])
    np.testing.assert_allclose(a["final_mm"].to_numpy(), ref.result.final_mm[order], atol=1e-9)


@pytest.fixture(scope="module")
def calibration_files(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Pose pairs recorded on the twin and their calibration file (naming them as source)."""
    folder = tmp_path_factory.mktemp("cal")
    scene = scene_for(LabLayout())
    rng = np.random.default_rng(7)
    arm = twin.sample_true_robot(scene.robot, twin.ACCURACY_PRESETS["paper_lwr4plus"], rng)
    samples = simulate_calibration_samples(scene, arm, rng, n_samples=15, frames=10)
    write_pose_pairs(folder / "pairs.csv", samples)
    write_calibration(folder / "cal.json", calibrate(samples), source="pairs.csv")
    return folder


def test_the_bootstrap_draws_the_error_of_resampled_calibrations(
    calibration_files: Path, tmp_path: Path
) -> None:
    m = copy.deepcopy(LAB)
    m["study"].update(trials=40, chunk_size=20)
    m["inputs"]["calibration_error"] = {"bootstrap": {"calibration": "cal.json", "resamples": 10}}
    cfg_path = write_json(calibration_files / "boot.json", m)
    cfg = load_config(cfg_path)
    assert cfg.bootstrap is not None and cfg.bootstrap.pairs == calibration_files / "pairs.csv"
    out = tmp_path / "out"
    res = run_study(cfg, out)
    boot = res.summary["bootstrap"]
    assert boot["pairs"] == 15 and boot["calibrated"] + boot["failed"] == 10
    with np.load(out / "bootstrap.npz") as z:
        N = z["N"]
    rows = read_trials(out)
    b = rows["cal_resample"].to_numpy()
    assert b.min() >= 0 and b.max() < len(N)
    np.testing.assert_allclose(rows["cal_angle_deg"], tf.rotation_angle_deg(N[b]), atol=1e-9)
    np.testing.assert_allclose(rows["cal_trans_mm"], tf.translation_norm(N[b]), atol=1e-9)
    assert 0 < boot["error_deg"]["median"] < 2.0  # a plausible spread for 15 pairs
    stamp = (out / "bootstrap.npz").stat().st_mtime_ns
    again = run_study(load_config(cfg_path), out)
    assert again.computed == 0 and (out / "bootstrap.npz").stat().st_mtime_ns == stamp
    assert again.summary["bootstrap"] == res.summary["bootstrap"]


def test_the_strategy_input_reaches_the_engine() -> None:
    """At a 65° calibration error the paper's loop cannot converge (2 sin(65°/2) > 1,
    docs/model-notes.md); the refining strategy re-estimates the calibration and does."""
    m = {
        "study": {"model": "paper", "chunk_size": 20, "seed": 1},
        "inputs": {
            "calibration_error": {"angle_deg": 65.0, "axis": "trisectrix"},
            "start_offset": {"translation_mm": {"dist": "uniform", "low": 0, "high": 30}},
            "strategy": {"dist": "grid", "values": ["paper", "refine"]},
        },
    }
    df = run_chunk(Plan(config_from_mapping(m)), 0).table.to_pandas()
    by = df.groupby("strategy")["converged"].mean().to_dict()
    assert by == {"paper": 0.0, "refine": 1.0}


def test_the_bootstrap_refuses_the_pairs_of_another_recording(
    calibration_files: Path, tmp_path: Path
) -> None:
    """A study's bootstrap, like predict's, checks that the pairs are the calibration's own:
    another recording of the same stations is refused before any trial."""
    scene = scene_for(LabLayout())
    rng = np.random.default_rng(8)  # another day: the same plan, other numbers
    arm = twin.sample_true_robot(scene.robot, twin.ACCURACY_PRESETS["paper_lwr4plus"], rng)
    other = simulate_calibration_samples(scene, arm, rng, n_samples=15, frames=10)
    write_pose_pairs(calibration_files / "other.csv", other)
    m = copy.deepcopy(LAB)
    m["study"].update(trials=40, chunk_size=20)
    boot = {"calibration": "cal.json", "pairs": "other.csv", "resamples": 10}
    m["inputs"]["calibration_error"] = {"bootstrap": boot}
    cfg = load_config(write_json(calibration_files / "other.json", m))
    with pytest.raises(InputError, match="not those the calibration was made from"):
        run_study(cfg, tmp_path / "out")
