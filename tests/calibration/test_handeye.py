"""Hand-eye / robot-world calibration (Comparetti et al. 2014, eq. 1: M_j = G_j Y B_j X).

Synthetic data: X = T_tcp_tool, Y = T_basedrf_base and the tracker poses G_j are drawn at
random, the robot poses B_j about a random base orientation, and M_j = G_j Y B_j X exactly;
noise, where there is any, is added to the poses afterwards.
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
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
    calibration_residuals,
    opencv_method,
    parse_method,
    pose_error,
    refine_calibration,
    solve_closed_form,
    to_opencv_hand_eye,
    to_opencv_robot_world,
)
from trackloop.errors import InputError, NotRigidError
from trackloop.geometry import transforms as tf

cv2 = pytest.importorskip("cv2")

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


def assert_pose_close(T_est: Array, T_true: Array, atol_mm: float, atol_deg: float) -> None:
    """Rotation angle and translation of ``T_est⁻¹ T_true`` compared separately."""
    mm, deg = pose_error(T_est, T_true)
    assert mm <= atol_mm and deg <= atol_deg, f"off by {mm:.3g} mm / {deg:.3g} deg"


def _ball(rng: np.random.Generator, radius: float) -> Array:
    v = rng.normal(size=3)
    return np.asarray(v / np.linalg.norm(v) * radius * rng.uniform() ** (1 / 3))


def _random_pose(rng: np.random.Generator, t_radius: float) -> Array:
    return tf.pose_from_rotvec(Rotation.random(random_state=rng).as_rotvec(), _ball(rng, t_radius))


def robot_poses(rng: np.random.Generator, n: int, max_angle_deg: float = 40.0) -> Array:
    """``B_j``: a random base orientation turned by up to ``max_angle_deg`` about random axes;
    TCP positions within 200 mm of (500, 0, 400) mm."""
    R0 = Rotation.random(random_state=rng).as_matrix()
    rv = [_ball(rng, math.radians(max_angle_deg)) for _ in range(n)]
    R = R0 @ Rotation.from_rotvec(rv).as_matrix()
    t = np.array([500.0, 0.0, 400.0]) + np.stack([_ball(rng, 200.0) for _ in range(n)])
    return tf.make_pose(R, t)


def bench_scene(rng: np.random.Generator, n: int = 20, max_angle_deg: float = 40.0):
    """A bench-like set-up: tool DRF within 150 mm of the TCP, base DRF within 300 mm of the
    base, a fixed tracker 2 m away. Returns X, Y, B, G, M (noise-free)."""
    X = _random_pose(rng, 150.0)
    Y = _random_pose(rng, 300.0)
    B = robot_poses(rng, n, max_angle_deg)
    G0 = tf.pose_from_rotvec(Rotation.random(random_state=rng).as_rotvec(), [0.0, 0.0, -2000.0])
    G = np.repeat(G0[None], n, axis=0)
    return X, Y, B, G, G @ Y @ B @ X


def jitter(rng: np.random.Generator, T: Array, sigma_deg: float, sigma_mm: float) -> Array:
    """``T · Exp(δ)``, δ Gaussian: each rotation-vector component σ = sigma_deg, each
    translation component σ = sigma_mm (in the pose's own frame)."""
    n = T.shape[0]
    d = tf.pose_from_rotvec(
        rng.normal(0.0, math.radians(sigma_deg), (n, 3)), rng.normal(0.0, sigma_mm, (n, 3))
    )
    return T @ d


# Hypothesis: X, Y anywhere (any rotation, translations up to 1 m), one tracker pose per sample
# anywhere within 2 m, 4-12 robot poses turning up to 60 deg about random axes.
rotvecs = st.lists(st.floats(-math.pi, math.pi), min_size=3, max_size=3)
translations = st.lists(st.floats(-1000.0, 1000.0), min_size=3, max_size=3)


@st.composite
def scenes(draw):
    X = tf.pose_from_rotvec(draw(rotvecs), draw(translations))
    Y = tf.pose_from_rotvec(draw(rotvecs), draw(translations))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    n = draw(st.integers(4, 12))
    B = robot_poses(rng, n, max_angle_deg=60.0)
    G = np.stack([_random_pose(rng, 2000.0) for _ in range(n)])
    return X, Y, PoseSamples(B, G @ Y @ B @ X, G)


# ---------------------------------------------------------------------------------------------
# Our frames -> OpenCV's, checked on the equations (without running OpenCV)
# ---------------------------------------------------------------------------------------------


def _poses(R: list[Array], t: list[Array]) -> Array:
    return tf.make_pose(np.stack(R), np.stack(t)[..., 0])


def test_robot_world_arguments_satisfy_opencv_equation():
    # OpenCV: cTw · wTb = cTg · gTb, with outputs wTb = base2world and cTg = gripper2cam.
    rng = np.random.default_rng(1)
    X, Y, B, G, M = bench_scene(rng, n=6)
    args = to_opencv_robot_world(PoseSamples(B, M, G))
    T_cam_world = _poses(args["R_world2cam"], args["t_world2cam"])
    T_gripper_base = _poses(args["R_base2gripper"], args["t_base2gripper"])
    T_world_base, T_cam_gripper = Y, tf.inverse(X)  # what OpenCV must return
    np.testing.assert_allclose(
        T_cam_world @ T_world_base, T_cam_gripper @ T_gripper_base, atol=1e-9
    )
    assert args["t_world2cam"][0].shape == (3, 1)


def test_hand_eye_arguments_satisfy_opencv_equation():
    # OpenCV eye-in-hand: T_base_gripper · T_gripper_cam · T_cam_target is one constant pose.
    rng = np.random.default_rng(2)
    X, Y, B, G, M = bench_scene(rng, n=6)
    args = to_opencv_hand_eye(PoseSamples(B, M, G))
    T_base_gripper = _poses(args["R_gripper2base"], args["t_gripper2base"])
    T_cam_target = _poses(args["R_target2cam"], args["t_target2cam"])
    T_base_target = T_base_gripper @ X @ T_cam_target  # X = cam2gripper = T_gripper_cam
    np.testing.assert_allclose(T_base_target, np.broadcast_to(tf.inverse(Y), (6, 4, 4)), atol=1e-9)


# ---------------------------------------------------------------------------------------------
# Method enum -> OpenCV constants
# ---------------------------------------------------------------------------------------------

EXPECTED_OPENCV = {
    Method.SHAH: ("calibrateRobotWorldHandEye", "CALIB_ROBOT_WORLD_HAND_EYE_SHAH"),
    Method.LI: ("calibrateRobotWorldHandEye", "CALIB_ROBOT_WORLD_HAND_EYE_LI"),
    Method.TSAI: ("calibrateHandEye", "CALIB_HAND_EYE_TSAI"),
    Method.PARK: ("calibrateHandEye", "CALIB_HAND_EYE_PARK"),
    Method.HORAUD: ("calibrateHandEye", "CALIB_HAND_EYE_HORAUD"),
    Method.ANDREFF: ("calibrateHandEye", "CALIB_HAND_EYE_ANDREFF"),
    Method.DANIILIDIS: ("calibrateHandEye", "CALIB_HAND_EYE_DANIILIDIS"),
}


def test_the_two_opencv_enums_overlap():
    # facts.md: the trap the mapping guards against.
    assert cv2.CALIB_HAND_EYE_TSAI == cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH == 0
    assert cv2.CALIB_HAND_EYE_PARK == cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI == 1


@pytest.mark.parametrize("method", list(Method))
def test_method_maps_to_its_own_function_and_constant(method):
    function, constant = EXPECTED_OPENCV[method]
    assert opencv_method(method) == (function, getattr(cv2, constant))
    assert method.solves_robot_world == (function == "calibrateRobotWorldHandEye")


@pytest.mark.parametrize("method", list(Method))
def test_each_method_calls_only_its_opencv_function(method, monkeypatch):
    calls: list[tuple[str, int]] = []
    real_rw, real_he = cv2.calibrateRobotWorldHandEye, cv2.calibrateHandEye

    def spy_rw(*args, method):
        calls.append(("calibrateRobotWorldHandEye", method))
        return real_rw(*args, method=method)

    def spy_he(*args, method):
        calls.append(("calibrateHandEye", method))
        return real_he(*args, method=method)

    monkeypatch.setattr(cv2, "calibrateRobotWorldHandEye", spy_rw)
    monkeypatch.setattr(cv2, "calibrateHandEye", spy_he)
    _, _, B, G, M = bench_scene(np.random.default_rng(3), n=8)
    solve_closed_form(PoseSamples(B, M, G), method)
    function, constant = EXPECTED_OPENCV[method]
    assert calls == [(function, getattr(cv2, constant))]


def test_parse_method():
    assert parse_method("TSAI") is Method.TSAI
    assert parse_method(" shah ") is Method.SHAH
    assert parse_method(Method.LI) is Method.LI
    with pytest.raises(InputError, match=r"method: expected one of shah, li, tsai, .*got 'foo'"):
        parse_method("foo")
    with pytest.raises(InputError, match="method: expected one of"):
        parse_method(0)  # type: ignore[arg-type]  # an OpenCV integer is not a method


# ---------------------------------------------------------------------------------------------
# Exact recovery on noise-free data
# ---------------------------------------------------------------------------------------------

# Measured on 300 random scenes like these (OpenCV 5.1.0): the worst closed-form errors of X and
# Y were 5e-10 mm / 2e-11 rad (Li), 3e-10 mm / 1e-14 rad (Park), <= 2e-10 mm / 1e-12 rad for the
# others; refined 3e-12 mm. The tolerance below leaves three orders of magnitude.
EXACT_MM = 1e-6
EXACT_DEG = math.degrees(1e-8)


@settings(max_examples=40, deadline=None)
@given(scene=scenes(), method=st.sampled_from(list(Method)))
def test_closed_forms_recover_x_and_y_exactly(scene, method):
    X, Y, samples = scene
    try:
        cal = calibrate(samples, method, refine=False)
    except DegenerateCalibration:
        assume(False)  # a draw without enough rotation; refusals are tested below
        return
    assert_pose_close(cal.T_tcp_tool, X, EXACT_MM, EXACT_DEG)
    assert_pose_close(cal.T_basedrf_base, Y, EXACT_MM, EXACT_DEG)
    assert cal.residual_mm.max < EXACT_MM and cal.warnings == ()


@settings(max_examples=15, deadline=None)
@given(scene=scenes(), data=st.data())
def test_refinement_recovers_x_and_y_exactly_from_a_wrong_start(scene, data):
    X, Y, samples = scene
    assume(assess_motion_diversity(samples).axis_separation_deg > 15.0)
    # Start 5 deg and ~10 mm off in X and Y.
    dx = data.draw(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6))
    dy = data.draw(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6))

    def nudge(T, d):
        rv = np.asarray(d[:3]) + 1e-3
        return T @ tf.pose_from_rotvec(
            rv / np.linalg.norm(rv) * math.radians(5.0), 10.0 * np.asarray(d[3:])
        )

    X1, Y1, report = refine_calibration(samples, nudge(X, dx), nudge(Y, dy))
    assert report.success
    assert_pose_close(X1, X, EXACT_MM, EXACT_DEG)
    assert_pose_close(Y1, Y, EXACT_MM, EXACT_DEG)


def test_calibrate_default_refined_is_exact_and_reports_everything():
    X, Y, B, G, M = bench_scene(np.random.default_rng(4), n=10)
    cal = calibrate(PoseSamples(B, M, G))
    assert cal.method is Method.SHAH and cal.refined and cal.n_samples == 10
    assert_pose_close(cal.T_tcp_tool, X, EXACT_MM, EXACT_DEG)
    assert_pose_close(cal.T_basedrf_base, Y, EXACT_MM, EXACT_DEG)
    assert len(cal.residual_mm.per_sample) == 10 and cal.residual_mm.max < EXACT_MM
    assert cal.sample_labels == tuple(str(j) for j in range(10))
    assert cal.diversity.n_pairs == 45 and cal.diversity.max_angle_mismatch_deg < 1e-9
    assert cal.closed_form_rms_mm < EXACT_MM and cal.warnings == ()
    # Frozen and read-only.
    with pytest.raises(dataclasses.FrozenInstanceError):
        cal.n_samples = 3  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        cal.T_tcp_tool[0, 3] = 1.0
    np.testing.assert_allclose(cal.T_tool_tcp @ cal.T_tcp_tool, np.eye(4), atol=1e-12)


def test_single_base_drf_pose_is_broadcast():
    X, _, B, G, M = bench_scene(np.random.default_rng(5), n=8)
    cal = calibrate(PoseSamples(B, M, G[0]))  # (4, 4): a tracker that does not move
    assert_pose_close(cal.T_tcp_tool, X, EXACT_MM, EXACT_DEG)


# ---------------------------------------------------------------------------------------------
# Accuracy under noise
# ---------------------------------------------------------------------------------------------

# Noise (per component, Gaussian): tracker poses M_j and G_j 0.05 deg rotation and 0.1 mm
# translation (Optotrak-class, 0.15 mm stated accuracy); robot B_j 0.05 mm translation. 20
# samples turning up to 40 deg, tracker 2 m away (bench_scene). Over seeds 0-29 the largest
# errors were: refined X 1.19 mm / 0.10 deg, Y 1.08 mm / 0.09 deg, residual RMS <= 1.13 mm;
# closed forms X <= 3.15 mm (Li; the others <= 1.53 mm) and <= 0.22 deg (Andreff), Y <= 2.13
# mm / 0.19 deg. Bounds are about twice the worst over 30 seeds; the test runs 3 seeds.
NOISE_SEEDS = (0, 1, 2)
REFINED_MM, REFINED_DEG = 2.0, 0.25
CLOSED_FORM_MM, CLOSED_FORM_DEG = 6.5, 0.5


def _noisy_samples(seed: int, n: int = 20, max_angle_deg: float = 40.0):
    rng = np.random.default_rng(seed)
    X, Y, B, G, M = bench_scene(rng, n, max_angle_deg)
    samples = PoseSamples(
        jitter(rng, B, 0.0, 0.05), jitter(rng, M, 0.05, 0.1), jitter(rng, G, 0.05, 0.1)
    )
    return X, Y, samples


@pytest.mark.parametrize("seed", NOISE_SEEDS)
def test_noisy_refined_calibration_within_bound(seed):
    X, Y, samples = _noisy_samples(seed)
    cal = calibrate(samples)
    assert_pose_close(cal.T_tcp_tool, X, REFINED_MM, REFINED_DEG)
    assert_pose_close(cal.T_basedrf_base, Y, REFINED_MM, REFINED_DEG)
    assert 0.3 < cal.residual_mm.rms < 2.0 and cal.warnings == ()
    # The refinement minimises the residual the closed form started from.
    assert cal.residual_mm.rms <= cal.closed_form_rms_mm + 1e-9


@pytest.mark.parametrize("method", list(Method))
def test_noisy_closed_forms_within_bound(method):
    for seed in NOISE_SEEDS:
        X, Y, samples = _noisy_samples(seed)
        cal = calibrate(samples, method, refine=False)
        assert_pose_close(cal.T_tcp_tool, X, CLOSED_FORM_MM, CLOSED_FORM_DEG)
        assert_pose_close(cal.T_basedrf_base, Y, CLOSED_FORM_MM, CLOSED_FORM_DEG)


def test_robust_loss_resists_an_outlier():
    # One tool measurement 15 mm off: over seeds 0-4 the linear loss was 1.2-3.1 mm off in X,
    # Huber 0.33-1.17 mm.
    for seed in NOISE_SEEDS:
        X, _, samples = _noisy_samples(seed)
        M = np.array(samples.T_tracker_tool)
        M[3] = M[3] @ tf.pose_from_rotvec([0.0, 0.0, 0.0], [15.0, 0.0, 0.0])
        bad = PoseSamples(samples.T_base_tcp, M, samples.T_tracker_basedrf)
        linear = calibrate(bad)
        huber = calibrate(bad, options=CalibrationOptions(loss="huber", loss_scale_mm=1.0))
        assert pose_error(huber.T_tcp_tool, X)[0] < pose_error(linear.T_tcp_tool, X)[0]
        assert_pose_close(huber.T_tcp_tool, X, 2.0, 0.25)
        assert int(np.argmax(huber.residual_mm.per_sample)) == 3
        assert any("large residuals" in w and "sample 3" in w for w in linear.warnings)


# ---------------------------------------------------------------------------------------------
# Refusals and warnings
# ---------------------------------------------------------------------------------------------

ADVICE = "include movements around at least 2 different rotation axes"


def test_fewer_than_three_samples_refused():
    _, _, B, G, M = bench_scene(np.random.default_rng(6), n=2)
    with pytest.raises(InputError, match=r"at least 3 pose samples .*got 2"):
        calibrate(PoseSamples(B, M, G))


def test_rotations_about_one_axis_refused():
    rng = np.random.default_rng(7)
    X, Y = _random_pose(rng, 150.0), _random_pose(rng, 300.0)
    angles = np.radians([0.0, 20.0, 45.0, 70.0, 90.0, -30.0])
    B = tf.make_pose(
        tf.rotation_about_axis([0.0, 0.0, 1.0], angles), rng.uniform(-300.0, 300.0, (6, 3))
    )
    G = np.eye(4)
    with pytest.raises(DegenerateCalibration, match=re.escape(ADVICE) + ".*about one axis"):
        calibrate(PoseSamples(B, G @ Y @ B @ X, G))


def test_tiny_rotations_refused_where_opencv_returns_garbage():
    # Relative rotations of at most ~2 deg; with tracker noise OpenCV's closed forms come back
    # tens of mm off without raising (facts.md). We refuse with the reason.
    X, _, samples = _noisy_samples(8, n=15, max_angle_deg=1.0)
    X_shah, _ = solve_closed_form(samples, Method.SHAH)
    assert pose_error(X_shah, X)[0] > 10.0  # garbage, silently
    with pytest.raises(DegenerateCalibration) as exc:
        calibrate(samples, Method.SHAH)
    message = str(exc.value)
    assert message.startswith(ADVICE + "; largest relative rotation is ")
    found = re.search(r"largest relative rotation is ([0-9.]+)°", message)
    assert found is not None
    largest = float(found.group(1))
    assert 0.5 < largest <= 2.0
    assert isinstance(exc.value, InputError)


def test_tsai_refused_when_its_opencv_window_leaves_too_few_motions():
    # 15 deg relative rotations pass the generic check but OpenCV 5.1's Tsai ignores pairs
    # below ~17.3 deg and would return the identity; Shah is fine.
    rng = np.random.default_rng(9)
    X, Y = _random_pose(rng, 150.0), _random_pose(rng, 300.0)
    th = math.radians(15.0)
    B = tf.pose_from_rotvec(
        [[0.0, 0.0, 0.0], [th, 0.0, 0.0], [0.0, th, 0.0]],
        [[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [0.0, 50.0, 10.0]],
    )
    samples = PoseSamples(B, Y @ B @ X, np.eye(4))
    with pytest.raises(DegenerateCalibration, match=r"method tsai .* between 17\.3° and 116\.4°"):
        calibrate(samples, Method.TSAI)
    cal = calibrate(samples, Method.SHAH)
    assert_pose_close(cal.T_tcp_tool, X, EXACT_MM, EXACT_DEG)


def test_marginal_axis_separation_warned():
    # Two motions of 25 deg about axes 20 deg apart: accepted (>= 15), warned (< 30). The
    # motion between them turns ~8.7 deg (< 10, not informative), so no third axis.
    rng = np.random.default_rng(10)
    X, Y = _random_pose(rng, 150.0), _random_pose(rng, 300.0)
    a1 = np.array([0.0, 0.0, 1.0])
    a2 = tf.rotation_about_axis([1.0, 0.0, 0.0], math.radians(20.0)) @ a1
    th = math.radians(25.0)
    B = tf.pose_from_rotvec([0 * a1, th * a1, th * a2], rng.uniform(-300.0, 300.0, (3, 3)))
    cal = calibrate(PoseSamples(B, Y @ B @ X, np.eye(4)))
    assert_pose_close(cal.T_tcp_tool, X, EXACT_MM, EXACT_DEG)
    assert cal.diversity.n_informative_pairs == 2
    assert cal.diversity.axis_separation_deg == pytest.approx(20.0)
    assert [w for w in cal.warnings if "marginal" in w] == [
        "marginal motion diversity: rotation axes are at most 20.0° apart (refused below 15°, "
        "recommended at least 30°)"
    ]


@pytest.mark.parametrize(
    ("pose", "field"), [(0, "T_base_tcp"), (1, "T_tracker_tool"), (2, "T_tracker_basedrf")]
)
def test_non_rigid_pose_named_by_sample_and_field(pose, field):
    _, _, B, G, M = bench_scene(np.random.default_rng(11), n=6)
    arrays = [B.copy(), M.copy(), G.copy()]
    arrays[pose][4, :3, :3] *= 1.01  # scaled rotation
    with pytest.raises(NotRigidError, match=rf"^sample 4: {field}: expected a rigid transform"):
        calibrate(PoseSamples(*arrays))
    arrays[pose][4, 0, 0] = np.nan
    with pytest.raises(NotRigidError, match=rf"^sample 4: {field}: expected finite numbers"):
        calibrate(PoseSamples(*arrays))


def test_labels_appear_in_messages():
    _, _, B, G, M = bench_scene(np.random.default_rng(12), n=4)
    B[2, 3, 3] = 2.0
    labels = ("a", "b", "p07", "d")
    with pytest.raises(NotRigidError, match=r"^sample 2 \('p07'\): T_base_tcp"):
        calibrate(PoseSamples(B, M, G, labels))


def test_samples_out_of_sync_refused_and_warned_when_forced():
    _, _, samples = _noisy_samples(13)
    M = np.array(samples.T_tracker_tool)
    M[[4, 5]] = M[[5, 4]]  # two tracker samples out of order
    bad = PoseSamples(samples.T_base_tcp, M, samples.T_tracker_basedrf)
    with pytest.raises(
        ImplausibleCalibrationData, match=r"^inconsistent translations: .*rows out of sync"
    ):
        calibrate(bad)
    cal = calibrate(bad, force=True)
    assert any(w.startswith("forced: inconsistent translations") for w in cal.warnings)
    assert any("robot and tracker disagree" in w for w in cal.warnings)
    assert any("large residuals" in w for w in cal.warnings)


def test_inverted_robot_poses_refused_against_the_motions():
    _, _, B, G, M = bench_scene(np.random.default_rng(14), n=12)
    bad = PoseSamples(tf.inverse(B), M, G)  # T_tcp_base by mistake
    with pytest.raises(
        ImplausibleCalibrationData,
        match=r"^residuals too large for the motions: .*T_tcp_base instead of T_base_tcp",
    ):
        calibrate(bad)
    cal = calibrate(bad, force=True)
    assert any("large residuals" in w and "not their inverses" in w for w in cal.warnings)
    assert any(w.startswith("forced: residuals too large") for w in cal.warnings)
    assert cal.residual_mm.rms > 10.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"min_rotation_deg": 0.0}, "min_rotation_deg: expected a positive number, got 0"),
        ({"min_rotation_deg": 200.0}, "min_rotation_deg: expected a number below 180"),
        ({"min_axis_separation_deg": 95.0}, "min_axis_separation_deg: expected at most 90"),
        ({"rotation_weight_mm_per_rad": math.nan}, "rotation_weight_mm_per_rad: expected a"),
        ({"marginal_factor": 0.5}, "marginal_factor: expected a number >= 1"),
        ({"loss": "l2"}, "loss: expected one of linear, huber"),
        ({"max_residual_rms_mm": True}, "max_residual_rms_mm: expected a number, got True"),
        ({"max_residual_fraction": -1.0}, "max_residual_fraction: expected a positive number"),
        ({"max_pairs": 2.5}, "max_pairs: expected a whole number, got 2.5"),
        ({"max_samples": 2}, "max_samples: expected a whole number >= 3, got 2"),
        ({"swap_factor": 0.5}, "swap_factor: expected a number >= 1"),
        ({"station_tol_deg": 90.0}, "station_tol_deg: expected a number below 90"),
    ],
)
def test_options_validated(kwargs, message):
    with pytest.raises(InputError, match=re.escape(message)):
        CalibrationOptions(**kwargs)


def test_pose_samples_shapes_checked():
    B = np.repeat(np.eye(4)[None], 3, axis=0)
    with pytest.raises(InputError, match=r"T_tracker_tool: expected 3 poses .* got 2"):
        PoseSamples(B, B[:2], B)
    with pytest.raises(
        InputError, match=r"T_base_tcp: expected shape \(n, 4, 4\), got \(3, 3, 3\)"
    ):
        PoseSamples(np.zeros((3, 3, 3)), B, B)
    with pytest.raises(InputError, match="labels: expected 3 labels"):
        PoseSamples(B, B, B, ("a",))


# ---------------------------------------------------------------------------------------------
# Reporting helpers
# ---------------------------------------------------------------------------------------------


def test_pose_error_known_answers():
    assert pose_error(np.eye(4), np.eye(4)) == (0.0, 0.0)
    # Pure translation: 3-4-5.
    mm, deg = pose_error(tf.pose_from_rotvec([0, 0, 0], [3.0, 4.0, 0.0]), np.eye(4))
    assert mm == pytest.approx(5.0) and deg == 0.0
    # Pure rotation of 30 deg: the origin does not move.
    mm, deg = pose_error(tf.pose_from_rotvec([0, math.radians(30.0), 0], [0, 0, 0]), np.eye(4))
    assert mm == pytest.approx(0.0, abs=1e-12) and deg == pytest.approx(30.0)
    with pytest.raises(InputError, match="two 4x4 poses"):
        pose_error(np.eye(3), np.eye(4))


def test_calibration_residuals_match_pose_error():
    X, Y, samples = _noisy_samples(15, n=6)
    X1 = X @ tf.pose_from_rotvec([0.01, 0.0, 0.0], [1.0, 0.0, 0.0])
    mm, deg = calibration_residuals(samples, X1, Y)
    A = samples.T_basedrf_tool
    for j in range(samples.n):
        ref = pose_error(Y @ samples.T_base_tcp[j] @ X1, A[j])
        assert (mm[j], deg[j]) == pytest.approx(ref, abs=1e-9)
