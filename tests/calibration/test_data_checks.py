"""Calibration data that are wrong in a typical way are refused, naming the cause; good data
never are; repeated stations, duplicates, numpy scalars and large sample counts are handled.

Twin data come from the digital twin of the lab (``simulate_calibration_samples``: KUKA arm
with kinematic errors, optical tracker noise), as ``trackloop simulate-calibration`` records
them; the bad variants are the mistakes a user makes editing or exporting such a file.
"""

from __future__ import annotations

import json
import math
import re
import time
import tracemalloc
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from trackloop.calibration import (
    CalibrationOptions,
    DegenerateCalibration,
    ImplausibleCalibrationData,
    Method,
    PoseSamples,
    assess_motion_diversity,
    calibrate,
    find_stations,
    pose_error,
    solve_closed_form,
)
from trackloop.calibration import handeye as he
from trackloop.calibration import io as cio
from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.models import robot_twin as twin
from trackloop.models.lab import LabLayout, build_scene
from trackloop.studies.lab import simulate_calibration_samples

pytest.importorskip("cv2")

Array = NDArray[np.float64]


def twin_samples(
    seed: int = 0,
    n: int = 25,
    spread_deg: float = 25.0,
    frames: int = 100,
    tracker: str = "optotrak_certus",
    camera_mm: float = 2000.0,
    robot: str = "lwr4plus",
    drf: str = "optotrak_4led",
):
    """Pose samples from the lab twin, and the scene (its true X and Y)."""
    scene = build_scene(
        LabLayout(
            robot=robot, tracker=tracker, camera_distance_mm=camera_mm, tool_drf=drf, base_drf=drf
        )
    )
    errors = twin.ACCURACY_PRESETS["paper_lwr4plus"]
    arm = twin.sample_true_robot(scene.robot, errors, np.random.default_rng([seed, 0, 1]))
    samples = simulate_calibration_samples(
        scene,
        arm,
        np.random.default_rng([seed, 0, 2]),
        n,
        spread_deg,
        frames,
        errors.repeat_sigma_mm,
        errors.repeat_sigma_deg,
    )
    return scene, samples


def poses(s: PoseSamples) -> tuple[Array, Array, Array]:
    return (
        np.array(s.T_base_tcp),
        np.array(s.T_tracker_tool),
        np.array(s.T_tracker_basedrf),
    )


def scaled(T: Array, factor: float) -> Array:
    out = np.array(T)
    out[:, :3, 3] *= factor
    return out


def jitter(rng: np.random.Generator, T: Array, sigma_deg: float, sigma_mm: float) -> Array:
    n = T.shape[0]
    return T @ tf.pose_from_rotvec(
        rng.normal(0.0, math.radians(sigma_deg), (n, 3)), rng.normal(0.0, sigma_mm, (n, 3))
    )


# ---------------------------------------------------------------------------------------------
# Good data are never refused
# ---------------------------------------------------------------------------------------------

# Seeds, sample counts, spreads, frames, every tracker preset (at a distance where it sees both
# DRFs), every robot, the worst DRF design. Over 76 such draws (docs/calibration.md) the largest
# statistics were: screw mismatch 4.6 % of the motion or 5.5 mm (refused above the larger of
# 25 % and 5 mm), residual 2.2 % of the TCP spread (refused above 10 %), s_tcp / s_tool 1.37 at
# least (refused below 1/2), |t(Y)| / |t(G)| 0.21 at most (refused above 1).
GOOD = [
    {"seed": 0},
    {"seed": 1, "frames": 1},
    {"seed": 2, "spread_deg": 10.0, "n": 8},
    {"seed": 3, "spread_deg": 40.0, "robot": "iiwa14"},
    {"seed": 4, "n": 6, "robot": "iiwa7"},
    {"seed": 5, "tracker": "polaris_vega", "camera_mm": 1300.0, "frames": 1},
    {"seed": 6, "tracker": "polaris_spectra", "camera_mm": 1800.0},
    {"seed": 7, "tracker": "polaris_vicra", "camera_mm": 800.0, "frames": 3},
    {"seed": 8, "drf": "line_and_offset", "frames": 1, "n": 40},
]


@pytest.mark.parametrize("config", GOOD, ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()))
def test_good_twin_data_pass_every_check_with_margin(config):
    scene, samples = twin_samples(**config)
    cal = calibrate(samples)
    assert not any(w.startswith("forced") for w in cal.warnings)
    assert pose_error(cal.T_tcp_tool, scene.T_tcp_tool)[0] < 15.0
    # The same data pass the fractions halved, the swap factor at its least (1: the tool DRF
    # nearer the base DRF than the TCP column is) and half the base-distance ratio.
    tight = CalibrationOptions(
        max_residual_fraction=0.05,
        max_screw_mismatch_fraction=0.125,
        swap_factor=1.0,
        max_base_distance_ratio=0.5,
    )
    calibrate(samples, options=tight)


# ---------------------------------------------------------------------------------------------
# Units
# ---------------------------------------------------------------------------------------------


def test_robot_poses_in_metres_refused_naming_the_cause():
    _, s = twin_samples()
    B, M, G = poses(s)
    with pytest.raises(
        ImplausibleCalibrationData,
        match=r"^inconsistent units: robot translations look 1000× smaller than the "
        r"tracker's: T_base_tcp in metres\? \(expected mm.*--force",
    ) as exc:
        calibrate(PoseSamples(scaled(B, 1e-3), M, G))
    assert isinstance(exc.value, InputError)


def test_tracker_poses_in_metres_refused_naming_the_cause():
    _, s = twin_samples(seed=1)
    B, M, G = poses(s)
    with pytest.raises(
        ImplausibleCalibrationData,
        match=r"tracker translations look 1000× smaller than the robot's: T_tracker_tool and "
        r"T_tracker_basedrf in metres\?",
    ):
        calibrate(PoseSamples(B, scaled(M, 1e-3), scaled(G, 1e-3)))


def _in_metres(s: PoseSamples) -> PoseSamples:
    """Every translation, robot and tracker, divided by 1000: a whole file from a ROS tool."""
    B, M, G = poses(s)
    return PoseSamples(scaled(B, 1e-3), scaled(M, 1e-3), scaled(G, 1e-3), s.labels)


@pytest.mark.parametrize("config", GOOD, ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()))
def test_a_file_entirely_in_metres_is_refused_naming_the_cause(config):
    """Both sides in metres agree with each other (the screw check passes them) and used to
    calibrate to an X 1000x too small in a file saying mm; only the sizes tell."""
    _, s = twin_samples(**config)
    spread = he._position_spread(poses(s)[0])
    distance = float(np.median(np.linalg.norm(poses(s)[1][:, :3, 3], axis=1)))
    opts = CalibrationOptions()
    # good data: 10x or more above both thresholds (either alone would pass them)
    assert spread > 10 * opts.min_motion_spread_mm and distance > 10 * opts.min_tracker_distance_mm
    with pytest.raises(
        ImplausibleCalibrationData,
        match=r"^robot and tracker poses both look like metres \(a ROS tool\?\): the TCP "
        r"positions spread (\S+) mm RMS and the tracker sees the tool DRF (\S+) mm away "
        r"\(median\), .*refused below 5 mm and 20 mm together\); multiply every translation, "
        r"robot and tracker, by 1000 \(expected mm\); if the data are right, force it",
    ) as exc:
        calibrate(_in_metres(s))
    shown = re.search(
        r"spread (\S+) mm RMS and the tracker sees the tool DRF (\S+) mm", exc.exconly()
    )
    assert shown is not None
    assert float(shown[1]) == pytest.approx(spread / 1000, rel=1e-2)
    assert float(shown[2]) == pytest.approx(distance / 1000, rel=1e-2)
    assert "\n" not in str(exc.value)


def test_metres_refusal_needs_both_sizes_small_and_can_be_forced(tmp_path):
    _, s = twin_samples()
    m = _in_metres(s)
    # each condition alone lets it through: an arm that hardly moves seen from far away (a
    # pivot about the TCP), or a near tracker seeing an arm that moves
    calibrate(m, options=CalibrationOptions(min_motion_spread_mm=0.2))
    calibrate(m, options=CalibrationOptions(min_tracker_distance_mm=1.0))
    cal = calibrate(m, force=True)
    forced = [w for w in cal.warnings if w.startswith("forced: ")]
    assert len(forced) == 1 and "both look like metres" in forced[0]
    assert pose_error(cal.T_tcp_tool, np.eye(4))[0] < 1.0  # X 1000x too small, as forced
    path = cio.write_calibration(tmp_path / "cal.json", cal)
    assert cio.read_calibration(path).calibration.warnings == cal.warnings


def _pivot(seed: int, spread_mm: float, tracker_mm: float, n: int = 12):
    """A calibration in mm that turns the tool about its TCP: the TCP spreads ``spread_mm``
    RMS only, the tool DRF 60 mm from it; the tracker sees the DRF ``tracker_mm`` away
    (60 mm: an electromagnetic field generator; 1500 mm: an optical tracker)."""
    rng = np.random.default_rng(seed)
    X = tf.pose_from_rotvec([0.3, -0.2, 0.1], [20.0, -35.0, 45.0])
    Y = tf.pose_from_rotvec([0.0, 0.1, 2.5], [150.0, -80.0, -40.0])
    home = tf.pose_from_rotvec([math.pi, 0.0, 0.0], [550.0, 0.0, 350.0])
    B = home @ tf.pose_from_rotvec(rng.uniform(-0.45, 0.45, (n, 3)), np.zeros((n, 3)))
    wobble = rng.normal(0.0, 1.0, (n, 3))
    wobble -= wobble.mean(axis=0)
    B[:, :3, 3] += wobble * spread_mm / math.sqrt(np.mean(np.sum(wobble**2, axis=1)))
    P = Y @ B @ X
    R_G = Rotation.from_rotvec([0.1, 2.9, 0.2]).as_matrix()
    G = tf.make_pose(R_G, np.array([0.0, 0.0, tracker_mm]) - R_G @ P[:, :3, 3].mean(axis=0))
    G_n = jitter(rng, np.broadcast_to(G, (n, 4, 4)), 0.02, 0.1)
    return PoseSamples(B, jitter(rng, G @ P, 0.02, 0.1), G_n), X


@pytest.mark.parametrize(("spread_mm", "tracker_mm"), [(4.0, 1500.0), (4.0, 60.0), (6.0, 60.0)])
def test_small_motions_in_mm_are_not_taken_for_metres(spread_mm, tracker_mm):
    """Just under and over the 5 mm spread, with a tracker far or an EM field generator near:
    real (if unusual) calibrations in mm, calibrated right."""
    s, X = _pivot(3, spread_mm, tracker_mm)
    assert he._position_spread(poses(s)[0]) == pytest.approx(spread_mm)
    cal = calibrate(s)
    assert not any(w.startswith("forced") for w in cal.warnings)
    assert pose_error(cal.T_tcp_tool, X)[0] < 1.0
    with pytest.raises(ImplausibleCalibrationData, match="both look like metres"):
        calibrate(_in_metres(s))


def test_robot_poses_in_inches_named():
    _, s = twin_samples(seed=2)
    B, M, G = poses(s)
    with pytest.raises(ImplausibleCalibrationData, match=r"T_base_tcp in inches\?"):
        calibrate(PoseSamples(scaled(B, 1 / 25.4), M, G))


def test_mixed_units_refused_as_inconsistent_translations():
    _, s = twin_samples(seed=3)
    B, M, G = poses(s)
    B[::2, :3, 3] /= 1000.0  # every other row in metres
    with pytest.raises(
        ImplausibleCalibrationData, match=r"^inconsistent translations: .*mixed units"
    ):
        calibrate(PoseSamples(B, M, G))


def test_forced_metres_calibrate_with_the_refusals_as_warnings(tmp_path):
    _, s = twin_samples()
    B, M, G = poses(s)
    cal = calibrate(PoseSamples(scaled(B, 1e-3), M, G), force=True)
    forced = [w for w in cal.warnings if w.startswith("forced: ")]
    assert any("T_base_tcp in metres?" in w for w in forced)
    assert any("residuals too large for the motions" in w for w in forced)
    path = cio.write_calibration(tmp_path / "cal.json", cal)
    assert cio.read_calibration(path).calibration.warnings == cal.warnings


# ---------------------------------------------------------------------------------------------
# Swapped tcp_ and tool_ columns
# ---------------------------------------------------------------------------------------------


def test_swapped_columns_are_exactly_consistent_so_only_the_prior_tells():
    scene, s = twin_samples()
    B, M, G = poses(s)
    swapped = PoseSamples(M, B, G)
    with pytest.raises(
        ImplausibleCalibrationData, match=r"^tcp_ and tool_ columns look swapped: .*2× closer"
    ):
        calibrate(swapped)
    # Forced: a small residual and a wrong X (X' = X⁻¹), as the prior says.
    cal = calibrate(swapped, force=True)
    assert cal.residual_mm.rms < 2.0
    assert pose_error(cal.T_tcp_tool, scene.T_tcp_tool)[0] > 50.0
    assert any(w.startswith("forced: tcp_ and tool_ columns look swapped") for w in cal.warnings)


def test_swap_refused_by_the_second_prior_when_the_first_cannot_tell():
    # With a tracker 0.8 m away (a Vicra) s_tcp / s_tool is no longer clearly small; the solved
    # Y then puts the base farther from the base DRF than the tracker is.
    _, s = twin_samples(seed=7, tracker="polaris_vicra", camera_mm=800.0)
    B, M, G = poses(s)
    first_off = CalibrationOptions(swap_factor=1e9)  # the first prior never fires
    calibrate(s, options=first_off)
    with pytest.raises(
        ImplausibleCalibrationData,
        match=r"^tcp_ and tool_ columns look swapped, or T_tracker_basedrf inverted: the "
        r"solution puts the robot base",
    ):
        calibrate(PoseSamples(M, B, G), options=first_off)


def test_swap_without_a_base_drf_cannot_be_detected():
    # Documented limit: with G = I there is nothing in the tracker frame to compare with.
    _, s = twin_samples()
    B, M, G = poses(s)
    A = tf.compose(tf.inverse(G), M)  # the tool in base-DRF coordinates: "tracker" = base DRF
    calibrate(PoseSamples(A, B, np.eye(4)))  # swapped, and accepted


def test_swapped_columns_with_a_moving_tracker_are_inconsistent():
    # Beyond the fixed-base-DRF gate (100 mm / 5°) the swap breaks eq. 1: the screw and
    # residual checks refuse it.
    _, s = twin_samples(seed=4)
    B, M, G = poses(s)
    rng = np.random.default_rng(0)
    P = tf.pose_from_rotvec(rng.normal(0.0, 0.2, (s.n, 3)), rng.normal(0.0, 300.0, (s.n, 3)))
    calibrate(PoseSamples(B, P @ M, P @ G))  # the right columns: fine
    with pytest.raises(ImplausibleCalibrationData, match="inconsistent translations"):
        calibrate(PoseSamples(P @ M, B, P @ G))


# ---------------------------------------------------------------------------------------------
# Inverted poses, moved DRF: residuals against the motions
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "mistake", ["T_tcp_base", "T_tool_tracker", "T_tool_tracker and T_basedrf_tracker"]
)
def test_inverted_poses_refused_by_the_residuals(mistake):
    _, s = twin_samples(seed=5)
    B, M, G = poses(s)
    if mistake == "T_tcp_base":
        B = tf.inverse(B)
    else:
        M = tf.inverse(M)
        if "T_basedrf" in mistake:
            G = tf.inverse(G)
    with pytest.raises(
        ImplausibleCalibrationData,
        match=r"^residuals too large for the motions: .* of the TCP spread|"
        r"^residuals too large for the motions: .*inverted poses \(T_tcp_base",
    ):
        calibrate(PoseSamples(B, M, G))


def test_residual_refusal_is_relative_to_the_motions():
    # The same 3 mm of tool noise passes on motions spread over 240 mm (1.3 %)...
    _, s = twin_samples(seed=6)
    B, M, G = poses(s)
    rng = np.random.default_rng(1)
    cal = calibrate(PoseSamples(B, jitter(rng, M, 0.0, 2.0), G))
    assert cal.residual_mm.rms > 2.0 and not any(w.startswith("forced") for w in cal.warnings)
    assert any("large residuals" in w for w in cal.warnings)  # the absolute warning stays
    # ... and is refused when it is more than the stated fraction of them.
    with pytest.raises(ImplausibleCalibrationData, match=r"refused above 1% of it"):
        calibrate(
            PoseSamples(B, jitter(rng, M, 0.0, 2.0), G),
            options=CalibrationOptions(max_residual_fraction=0.01),
        )


# ---------------------------------------------------------------------------------------------
# Stations and duplicates
# ---------------------------------------------------------------------------------------------


def _repeated(s: PoseSamples, r: int, robot_sigma_mm: float = 0.0) -> PoseSamples:
    """Each robot pose ``r`` times, the tracker measuring again each time."""
    rng = np.random.default_rng(2)
    B, M, G = (np.repeat(T, r, axis=0) for T in poses(s))
    if robot_sigma_mm:
        B = jitter(rng, B, robot_sigma_mm / 100.0, robot_sigma_mm)
    return PoseSamples(B, jitter(rng, M, 0.01, 0.05), jitter(rng, G, 0.01, 0.05))


def test_repeated_stations_are_not_degenerate():
    # 25 stations x 20 repeats: the diversity is that of the 25 (it was refused as "all about
    # one axis": the 512 largest rotations were all copies of one station pair).
    scene, s = twin_samples()
    alone = calibrate(s)
    cal = calibrate(_repeated(s, 20))
    d = cal.diversity
    assert d.n_stations == 25 and d.n_pairs == 300 and cal.n_samples == 500
    assert d.axis_separation_deg == pytest.approx(alone.diversity.axis_separation_deg)
    assert d.n_informative_pairs == alone.diversity.n_informative_pairs
    assert pose_error(cal.T_tcp_tool, scene.T_tcp_tool)[0] < 5.0
    assert cal.warnings == ()
    # The robot's repeatability (0.02 mm) does not split a station.
    assert calibrate(_repeated(s, 4, robot_sigma_mm=0.02)).diversity.n_stations == 25
    # Hand-eye methods get a bounded subset of them (OpenCV's loop is quadratic).
    calibrate(_repeated(s, 20), Method.DANIILIDIS)


def test_duplicated_rows_are_reported():
    _, s = twin_samples(n=12)
    B, M, G = poses(s)
    idx = np.r_[np.arange(12), [3, 3, 7, 10, 11]]
    labels = tuple(f"p{k:02d}" for k in range(len(idx)))
    cal = calibrate(PoseSamples(B[idx], M[idx], G[idx], labels))
    (w,) = [w for w in cal.warnings if "duplicated" in w]
    assert w.startswith("5 duplicated sample(s): all three poses equal an earlier sample's")
    assert "sample 12 ('p12') = sample 3 ('p03')" in w and "and 2 more" in w
    assert cal.diversity.n_stations == 12


def _brute_stations(T: Array, tol_mm: float, tol_deg: float) -> list[int]:
    label = [-1] * len(T)
    k = 0
    for a in range(len(T)):
        if label[a] >= 0:
            continue
        for b in range(a, len(T)):
            if label[b] < 0:
                D = np.linalg.inv(T[a]) @ T[b]
                deg = math.degrees(Rotation.from_matrix(D[:3, :3]).magnitude())
                if np.linalg.norm(T[b, :3, 3] - T[a, :3, 3]) <= tol_mm and deg <= tol_deg:
                    label[b] = k
        k += 1
    return label


@pytest.mark.parametrize("case", ["scattered", "tight", "one point"])
def test_find_stations_matches_the_definition(case):
    rng = np.random.default_rng(3)
    for _ in range(10):
        m = 60
        centres = tf.pose_from_rotvec(rng.uniform(-0.6, 0.6, (6, 3)), rng.uniform(-3, 3, (6, 3)))
        scale = 0.1 if case == "tight" else 1.0
        T = jitter(rng, centres[rng.integers(0, 6, m)], 0.25 * scale, 0.5 * scale)
        if case == "one point":
            T[:, :3, 3] = 0.0  # only the rotations tell them apart
        assert find_stations(T, 1.0, 0.5).tolist() == _brute_stations(T, 1.0, 0.5)


def test_find_stations_is_fast_on_10_5_poses():
    rng = np.random.default_rng(4)
    centres = tf.pose_from_rotvec(rng.uniform(-0.6, 0.6, (25, 3)), rng.uniform(-300, 300, (25, 3)))
    T = jitter(rng, np.repeat(centres, 4000, axis=0), 0.002, 0.05)
    t0 = time.perf_counter()
    assert int(find_stations(T).max()) + 1 == 25
    T[:, :3, 3] = 0.0  # every TCP at one point (k-d trees degrade on equal points)
    T = tf.make_pose(Rotation.random(len(T), random_state=5).as_matrix(), T[:, :3, 3])
    find_stations(T)
    assert time.perf_counter() - t0 < 20.0  # ~2 s on one core


def test_axis_separation_sees_a_second_axis_beyond_the_largest_rotations():
    # 1,000 large rotations about z and one smaller about x: the exact table over the 512
    # largest sees one axis only; the linear farthest-axis search finds the second.
    rv = np.vstack([np.tile([0.0, 0.0, 1.0], (1000, 1)), [[0.3, 0.0, 0.0]]])
    assert he._axis_separation_deg(rv) == pytest.approx(90.0)
    rng = np.random.default_rng(5)
    for k in (50, 3000):
        axes = rng.normal(size=(k, 3)) * [1.0, 0.2, 0.2]
        got = he._axis_separation_deg(axes * rng.uniform(0.2, 1.0, (k, 1)))
        u = axes / np.linalg.norm(axes, axis=1, keepdims=True)
        exact = math.degrees(math.acos(min(1.0, float(np.abs(u @ u.T).min()))))
        assert exact / 2.0 <= got <= exact + 1e-9
        if k <= 512:
            assert got == pytest.approx(exact)


# ---------------------------------------------------------------------------------------------
# Scale
# ---------------------------------------------------------------------------------------------


def _bench(n: int, seed: int = 6) -> PoseSamples:
    rng = np.random.default_rng(seed)
    X = tf.pose_from_rotvec([0.1, -0.2, 0.3], [5.0, -10.0, 120.0])
    Y = tf.pose_from_rotvec([0.0, 0.4, 3.0], [200.0, -50.0, -30.0])
    B = tf.pose_from_rotvec(rng.uniform(-0.6, 0.6, (n, 3)), rng.uniform(-300, 300, (n, 3)))
    G = tf.pose_from_rotvec([0.3, -0.2, 0.1], [0.0, 0.0, -2000.0])
    M = G @ Y @ B @ X
    return PoseSamples(B, jitter(rng, M, 0.01, 0.1), G)


def test_2e4_samples_calibrate_in_seconds_and_bounded_memory():
    # 10^4 samples took 222 s and 17.7 GB (all pairs); 10^5 raised MemoryError. Measured now
    # (one core): 2x10^4 in ~1.5 s, 10^5 in ~8 s from a CSV file (see docs/calibration.md).
    samples = _bench(20_000)
    tracemalloc.start()
    t0 = time.perf_counter()
    cal = calibrate(samples)
    elapsed = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert elapsed < 30.0, f"{elapsed:.1f} s"
    assert peak < 1.5e9, f"{peak / 1e6:.0f} MB"
    d = cal.diversity
    assert d.n_stations == 20_000 and d.n_pairs == CalibrationOptions().max_pairs
    assert cal.residual_mm.rms < 1.0 and cal.warnings == ()


def test_sampled_pairs_are_deterministic():
    samples = _bench(2_000)
    a = assess_motion_diversity(samples, max_pairs=5_000)
    b = assess_motion_diversity(samples, max_pairs=5_000)
    assert a == b and a.n_pairs == 5_000 and a.n_stations == 2_000


def test_hand_eye_closed_forms_are_bounded():
    samples = _bench(2_001)
    with pytest.raises(InputError, match=r"method tsai: OpenCV's calibrateHandEye loops over all"):
        solve_closed_form(samples, Method.TSAI)
    t0 = time.perf_counter()
    cal = calibrate(samples, Method.ANDREFF)  # 150 samples to OpenCV, then all refined
    assert time.perf_counter() - t0 < 20.0 and cal.residual_mm.rms < 1.0


def test_sample_cap():
    samples = _bench(12)
    with pytest.raises(InputError, match=r"calibration: at most 10 samples \(a documented cap"):
        calibrate(samples, options=CalibrationOptions(max_samples=10))


# ---------------------------------------------------------------------------------------------
# Options from numpy; n_stations in the calibration file
# ---------------------------------------------------------------------------------------------


def test_options_accept_numpy_scalars(tmp_path):
    scalars: dict[str, Any] = {
        "min_rotation_deg": np.float32(10.0),
        "rotation_weight_mm_per_rad": np.float32(500.0),
        "max_pairs": np.int64(1_000),
        "max_samples": np.int64(1_000),
        "loss_scale_mm": np.int64(1),
    }
    opts = CalibrationOptions(**scalars)
    assert type(opts.rotation_weight_mm_per_rad) is float and type(opts.max_pairs) is int
    cal = calibrate(_bench(30), options=opts)
    path = cio.write_calibration(tmp_path / "cal.json", cal)  # JSON takes Python numbers only
    assert cio.read_calibration(path).calibration.rotation_weight_mm_per_rad == 500.0
    with pytest.raises(InputError, match="max_pairs: expected a whole number, got True"):
        CalibrationOptions(max_pairs=True)


def test_calibration_file_records_stations_and_reads_older_files(tmp_path):
    cal = calibrate(_bench(30))
    path = cio.write_calibration(tmp_path / "cal.json", cal)
    doc = json.loads(path.read_text())
    assert doc["diversity"]["n_stations"] == 30
    assert cio.read_calibration(path).calibration.diversity.n_stations == 30
    del doc["diversity"]["n_stations"]  # a version 1 file written before it was recorded
    path.write_text(json.dumps(doc))
    assert cio.read_calibration(path).calibration.diversity.n_stations is None


def test_degenerate_message_counts_stations():
    _, s = twin_samples(n=3)
    B, M, G = poses(s)
    one = PoseSamples(np.repeat(B[:1], 5, 0), np.repeat(M[:1], 5, 0), np.repeat(G[:1], 5, 0))
    with pytest.raises(DegenerateCalibration, match=r"the 5 samples are at 1 distinct robot poses"):
        calibrate(one)


# ---------------------------------------------------------------------------------------------
# Readers: many samples at once, the first bad one named, the cap before the numbers
# ---------------------------------------------------------------------------------------------


def test_csv_reader_names_the_first_bad_row_whatever_the_problem(tmp_path):
    path = cio.write_pose_pairs(tmp_path / "p.csv", _bench(6), csv_layout="matrix")
    lines = path.read_text().splitlines()
    header = lines[1].split(",")

    def edit(line_no: int, column: str, value: str) -> None:
        fields = lines[line_no - 1].split(",")
        fields[header.index(column)] = value
        lines[line_no - 1] = ",".join(fields)

    edit(6, "tool_m00", "abc")  # not a number, later
    edit(4, "tcp_m11", "1.5")  # not rigid, earlier: reported first
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"bad\.csv, line 4 \(sample '1'\): T_base_tcp"):
        cio.read_pose_pairs(bad)


def test_json_reader_names_the_first_bad_pose(tmp_path):
    path = cio.write_pose_pairs(tmp_path / "p.json", _bench(4))
    doc = json.loads(path.read_text())
    doc["samples"][1]["T_tracker_tool"][0][0] = 3.0  # not rigid
    doc["samples"][2]["T_base_tcp"][0][0] = "x"  # not a number, later
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"samples\[1\]: T_tracker_tool: expected a rigid"):
        cio.read_pose_pairs(path)


def test_reader_cap_before_the_numbers(tmp_path):
    path = cio.write_pose_pairs(tmp_path / "p.csv", _bench(12))
    with pytest.raises(InputError, match=r"12 samples, more than the documented cap of 10"):
        cio.read_pose_pairs(path, max_samples=10)
    with pytest.raises(
        InputError, match=r"bytes is more than 1 samples can take \(at most 4,096 bytes"
    ):
        cio.read_pose_pairs(path, max_samples=1)
    assert cio.read_pose_pairs(path, max_samples=12).n == 12
