"""Tests of the optical-tracker model: registration, Fitzpatrick's FRE/TRE, visibility, volume.

Monte Carlo tolerances are set from the standard error (SE) of the estimate with the sample size
used; every test is seeded, so it is deterministic, and the tolerance is several SE wide so that
a change of seed would not make it fail.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from trackloop.errors import InputError, NotRigidError
from trackloop.geometry import transforms as tf
from trackloop.models.tracker import (
    DRF,
    DRF_SHAPES,
    TRACKERS,
    Frustum,
    Reason,
    TrackerModel,
    TwinTracker,
    drf_shape,
    fitzpatrick_fre_rms,
    fitzpatrick_tre_rms,
    measure,
    register,
)
from trackloop.targeting.protocols import Tracker

Array = NDArray[np.float64]

#: Rotation taking the DRF's +z (marker normals) to the tracker's -z: the DRF faces the camera.
R_FACING_ROTVEC = np.array([np.pi, 0.0, 0.0])
R_FACING = tf.rotation_about_axis([1.0, 0.0, 0.0], np.pi)


def assert_pose_close(T_a: Array, T_b: Array, atol_mm: float, atol_deg: float) -> None:
    """Translation and rotation compared separately (never a norm mixing mm and rad)."""
    D = tf.compose(tf.inverse(T_a), T_b)
    dt = float(np.max(np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1)))
    da = float(np.max(tf.rotation_angle_deg(D)))
    assert dt <= atol_mm, f"translation differs by {dt:.3g} mm > {atol_mm:g}"
    assert da <= atol_deg, f"rotation differs by {da:.3g} deg > {atol_deg:g}"


def facing_pose(t: Array | list[float], tilt: float = 0.0, axis: str = "x") -> Array:
    """DRF facing the camera at ``t`` (tracker frame), then tilted by ``tilt`` rad about its own
    x or y axis."""
    ax = [1.0, 0.0, 0.0] if axis == "x" else [0.0, 1.0, 0.0]
    R = R_FACING @ tf.rotation_about_axis(ax, tilt)
    return tf.make_pose(R, np.asarray(t, dtype=np.float64))


def isotropic_tracker(sigma: float = 0.1) -> TrackerModel:
    """A tracker with isotropic FLE and a volume and view angle that never get in the way."""
    return TrackerModel(
        name="isotropic",
        fle_sigma_mm=sigma,
        volume=Frustum(100.0, 10_000.0, np.radians(80.0), np.radians(80.0)),
        max_view_angle=np.pi,
    )


# ------------------------------------------------------------------------------------------
# Registration on noise-free data
# ------------------------------------------------------------------------------------------

quaternions = st.tuples(*[st.floats(-1.0, 1.0) for _ in range(4)]).filter(
    lambda q: float(np.linalg.norm(q)) > 0.1
)
translations = st.tuples(*[st.floats(-2000.0, 2000.0) for _ in range(3)])


@settings(max_examples=100, deadline=None)
@given(q=quaternions, t=translations, shape=st.sampled_from(sorted(DRF_SHAPES)))
def test_register_recovers_pose_from_noise_free_markers(
    q: tuple[float, ...], t: tuple[float, ...], shape: str
) -> None:
    # Every preset is planar: the naive SVD solution V U^T has an arbitrary sign on the third
    # singular vector there, so this also exercises the determinant correction.
    T = tf.make_pose(Rotation.from_quat(q).as_matrix(), t)
    p_drf = drf_shape(shape).p_drf
    p_tracker = p_drf @ T[:3, :3].T + T[:3, 3]
    T_fit, fre = register(p_drf, p_tracker)
    assert_pose_close(T_fit, T, atol_mm=1e-8, atol_deg=1e-8)
    assert fre < 1e-8
    assert tf.rigidity_error(T_fit) < 1e-12


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_register_batched_equals_single(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p_drf = rng.normal(0.0, 50.0, (5, 3))  # non-planar, 5 markers
    T = tf.pose_from_rotvec(rng.normal(0.0, 1.5, (2, 3, 3)), rng.normal(0.0, 500.0, (2, 3, 3)))
    p_tracker = np.einsum("...ij,kj->...ki", T[..., :3, :3], p_drf) + T[..., None, :3, 3]
    p_tracker = p_tracker + rng.normal(0.0, 0.5, p_tracker.shape)
    T_fit, fre = register(p_drf, p_tracker)
    assert T_fit.shape == (2, 3, 4, 4)
    assert fre.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            T1, f1 = register(p_drf, p_tracker[i, j])
            np.testing.assert_allclose(T_fit[i, j], T1, rtol=0, atol=1e-10)
            np.testing.assert_allclose(fre[i, j], f1, rtol=1e-12)


def test_register_never_returns_a_reflection() -> None:
    # Markers measured as random junk: the unconstrained least-squares orthogonal matrix is a
    # reflection in about half the cases; the fitted rotation must still have det +1.
    rng = np.random.default_rng(7)
    p_drf = drf_shape("optotrak_4led").p_drf
    p_tracker = rng.normal(0.0, 100.0, (2000, 4, 3))
    T_fit, _ = register(p_drf, p_tracker)
    np.testing.assert_allclose(np.linalg.det(T_fit[:, :3, :3]), 1.0, atol=1e-12)
    # ... and the case is a real one: the uncorrected Arun solution reflects here.
    H = np.einsum("ki,nkj->nij", p_drf - p_drf.mean(0), p_tracker - p_tracker.mean(1)[:, None])
    U, _, Vt = np.linalg.svd(H)
    naive_det = np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2))
    assert np.mean(naive_det < 0) > 0.2


@pytest.mark.parametrize("shape", sorted(DRF_SHAPES))
@pytest.mark.parametrize("sigma", [0.0, 0.1, 10.0, 1e4])
def test_horn_and_svd_give_the_same_fit(shape: str, sigma: float) -> None:
    # Two independent solvers of the same least-squares problem: the quaternion route (default,
    # fast) against Arun/Umeyama's SVD, from tracker noise to junk data, including the
    # 180-degree rotations where a quaternion's scalar part vanishes.
    rng = np.random.default_rng(46)
    p_drf = drf_shape(shape).p_drf
    n = 2000
    T = tf.pose_from_rotvec(rng.normal(0.0, 2.0, (n, 3)), rng.normal(0.0, 500.0, (n, 3)))
    T[:3] = tf.pose_from_rotvec(np.pi * np.eye(3), np.zeros(3))
    T[3] = np.eye(4)
    p_tracker = np.einsum("nij,kj->nki", T[:, :3, :3], p_drf) + T[:, None, :3, 3]
    p_tracker = p_tracker + rng.normal(0.0, sigma, p_tracker.shape)
    T_h, fre_h = register(p_drf, p_tracker, "horn")
    T_s, fre_s = register(p_drf, p_tracker, "svd")
    np.testing.assert_allclose(T_h[:, :3, :3], T_s[:, :3, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(T_h[:, :3, 3], T_s[:, :3, 3], rtol=0, atol=1e-9 * (1 + sigma))
    np.testing.assert_allclose(fre_h, fre_s, rtol=1e-9, atol=1e-12)


def test_register_degenerate_measurements_fall_back_to_svd() -> None:
    # Measured markers all at one point, or on one line: the best rotation is not unique (the
    # top eigenvalue of Horn's matrix is repeated), the quaternion route hands them to the SVD.
    # Any minimiser is right; check it is a rotation and reaches the same (unique) minimum.
    p_drf = drf_shape("cross").p_drf
    p_tracker = np.zeros((3, 4, 3))
    p_tracker[1] = np.outer(np.arange(4.0), [10.0, 0.0, 0.0])
    p_tracker[2] = np.outer([0.0, 1.0, 3.0, 7.0], [3.0, 4.0, 0.0]) + 100.0
    T_h, fre_h = register(p_drf, p_tracker)
    _, fre_s = register(p_drf, p_tracker, "svd")
    assert np.all(tf.rigidity_error(T_h) < 1e-12)
    np.testing.assert_allclose(fre_h, fre_s, rtol=1e-12)


def test_register_rejects_bad_shapes() -> None:
    p_drf = drf_shape("cross").p_drf
    with pytest.raises(InputError, match="p_tracker"):
        register(p_drf, np.zeros((10, 3, 3)))
    with pytest.raises(InputError, match="p_drf"):
        register(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(InputError, match="finite"):
        register(p_drf, np.full((4, 3), np.nan))
    with pytest.raises(InputError, match="one line"):
        register(np.outer(np.arange(4.0), [1.0, 2.0, 3.0]), np.zeros((4, 3)))
    with pytest.raises(InputError, match="method"):
        register(p_drf, p_drf, "lstsq")  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------
# Fitzpatrick, West & Maurer 1998: known answers
# ------------------------------------------------------------------------------------------


def test_fitzpatrick_tre_formula_by_hand() -> None:
    # Symmetric cross of arm a (N = 4) in the xy plane: principal axes x, y, z with
    # f_x^2 = f_y^2 = a^2/2, f_z^2 = a^2. Eq. 46, worked by hand:
    #   target (0, 0, h): d_x^2 = d_y^2 = h^2, d_z = 0 -> TRE^2 = FLE^2/4 (1 + 4 h^2 / (3 a^2))
    #   target (h, 0, 0): d_x = 0, d_y^2 = d_z^2 = h^2  -> TRE^2 = FLE^2/4 (1 + h^2 / a^2)
    a, h, fle = 50.0, 150.0, 0.3
    p = np.array([[a, 0, 0], [-a, 0, 0], [0, a, 0], [0, -a, 0]], dtype=np.float64)
    got = fitzpatrick_tre_rms(p, [[0.0, 0.0, 0.0], [0.0, 0.0, h], [h, 0.0, 0.0]], fle)
    np.testing.assert_allclose(got, fle / 2 * np.sqrt([1.0, 13.0, 10.0]), rtol=1e-12)
    # The result does not depend on where the markers are put: shift and rotate everything.
    T = tf.pose_from_rotvec([0.3, -1.1, 0.4], [10.0, -20.0, 800.0])
    moved = fitzpatrick_tre_rms(p @ T[:3, :3].T + T[:3, 3], T[:3, :3] @ [0, 0, h] + T[:3, 3], fle)
    np.testing.assert_allclose(moved, fle / 2 * np.sqrt(13.0), rtol=1e-12)
    assert fitzpatrick_fre_rms(4, fle) == pytest.approx(fle * np.sqrt(0.5))


def test_fitzpatrick_rejects_collinear_markers() -> None:
    p = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    with pytest.raises(InputError, match="line"):
        fitzpatrick_tre_rms(p, [0.0, 0.0, 0.0], 0.1)


N_MC = 100_000
SIGMA = 0.1  # mm per axis; <FLE^2> = 3 sigma^2
TARGETS_DRF = np.array(
    [
        [0.0, 0.0, 0.0],  # centroid: TRE^2 = FLE^2 / N
        [150.0, 0.0, 0.0],  # in the plate's plane
        [0.0, 0.0, 200.0],  # along the plate's normal, like a tool tip
        [100.0, 80.0, -150.0],
    ]
)


@pytest.mark.parametrize("shape", sorted(DRF_SHAPES))
def test_monte_carlo_fre_and_tre_match_fitzpatrick(shape: str) -> None:
    drf = drf_shape(shape)
    rng = np.random.default_rng(1998)
    T_true = facing_pose([30.0, -20.0, 1500.0], tilt=0.3)
    T_true = np.broadcast_to(T_true, (N_MC, 4, 4))
    m = measure(isotropic_tracker(SIGMA), drf, T_true, rng)
    assert np.all(m.valid)
    fle2 = 3.0 * SIGMA**2
    n = drf.n_markers

    # Eq. 10: <FRE^2> = (1 - 2/N) <FLE^2>. FRE^2 ~ sigma^2 chi^2_{3N-6} / N, so the relative
    # SE of its mean is sqrt(2 / (3N - 6) / N_MC) = 0.18 % for N = 4; 2 % is > 10 SE.
    fre2 = m.fre_mm**2
    se = fre2.std() / np.sqrt(N_MC)
    expected = fitzpatrick_fre_rms(n, np.sqrt(fle2)) ** 2
    assert abs(fre2.mean() - expected) < 5 * se
    assert fre2.mean() == pytest.approx(expected, rel=0.02)

    # Eq. 46 at each target. TRE is Gaussian to first order, so the relative SE of <TRE^2> is at
    # most sqrt(2 / N_MC) = 0.45 %; 3 % is > 6 SE (the first-order error, ~ (sigma / 50 mm)^2,
    # is negligible).
    x_true = TARGETS_DRF @ T_true[0, :3, :3].T + T_true[0, :3, 3]
    x_meas = np.einsum("nij,tj->nti", m.T_tracker_drf[:, :3, :3], TARGETS_DRF)
    x_meas = x_meas + m.T_tracker_drf[:, None, :3, 3]
    tre2 = np.sum((x_meas - x_true) ** 2, axis=-1)  # (N_MC, targets)
    mc = tre2.mean(axis=0)
    se_t = tre2.std(axis=0) / np.sqrt(N_MC)
    predicted = fitzpatrick_tre_rms(drf.p_drf, TARGETS_DRF, np.sqrt(fle2)) ** 2
    assert np.all(np.abs(mc - predicted) < 5 * se_t), (mc, predicted)
    np.testing.assert_allclose(mc, predicted, rtol=0.03)


def test_anisotropic_fle_follows_the_camera_axes() -> None:
    # The DRF origin is the markers' centroid, so the fitted translation error is exactly the
    # mean of the k markers' noise: per-axis std sigma_axis / sqrt(k). With 40 000 samples the
    # relative SE of a std is 1 / sqrt(2 * 40 000) = 0.35 %; 3 % is > 8 SE.
    tracker = TRACKERS["optotrak_certus"]
    drf = drf_shape("optotrak_4led")
    n = 40_000
    T_true = np.broadcast_to(facing_pose([0.0, 0.0, 2500.0], tilt=0.4), (n, 4, 4))
    m = measure(tracker, drf, T_true, np.random.default_rng(3))
    assert np.all(m.valid)
    err = m.T_tracker_drf[:, :3, 3] - T_true[:, :3, 3]
    np.testing.assert_allclose(
        err.std(axis=0), np.array([0.1, 0.1, 0.15]) / np.sqrt(drf.n_markers), rtol=0.03
    )
    np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=5 * 0.15 / 2 / np.sqrt(n))


# ------------------------------------------------------------------------------------------
# Visibility and measurement volume
# ------------------------------------------------------------------------------------------

# Markers lie within ~65 mm of the DRF origin and the DRF sits >= 940 mm from the camera, so the
# line of sight varies by < 4 deg across the markers; 6 deg either side of the limit is clear.
MARGIN = np.radians(6.0)


@pytest.mark.parametrize("name", sorted(TRACKERS))
@pytest.mark.parametrize("axis", ["x", "y"])
def test_visibility_limit(name: str, axis: str) -> None:
    tracker = TRACKERS[name]
    drf = drf_shape("polaris_passive_a")
    vol = tracker.volume
    t = [0.0, 0.0, 0.5 * (vol.near_mm + vol.far_mm)]
    lim = tracker.max_view_angle
    poses = np.stack(
        [
            facing_pose(t),
            facing_pose(t, lim - MARGIN, axis),
            facing_pose(t, -(lim - MARGIN), axis),
            facing_pose(t, lim + MARGIN, axis),
            facing_pose(t, -(lim + MARGIN), axis),
            tf.make_pose(np.eye(3), t),  # normals pointing away from the camera
        ]
    )
    m = measure(tracker, drf, poses, np.random.default_rng(0))
    assert m.reason.tolist() == [Reason.OK] * 3 + [Reason.NOT_VISIBLE] * 3
    assert m.valid.tolist() == [True] * 3 + [False] * 3
    assert np.all(np.isnan(m.T_tracker_drf[3:]))
    assert np.all(np.isnan(m.fre_mm[3:]))
    assert np.all(np.isfinite(m.T_tracker_drf[:3]))


def test_drf_view_angle_overrides_the_trackers() -> None:
    tracker = TRACKERS["polaris_vega"]  # 45 deg
    base = drf_shape("cross")
    spheres = DRF("spheres", base.p_drf, max_view_angle=np.radians(80.0))
    T = facing_pose([0.0, 0.0, 1500.0], np.radians(60.0))
    rng = np.random.default_rng(0)
    assert measure(tracker, base, T, rng).reason == Reason.NOT_VISIBLE
    assert measure(tracker, spheres, T, rng).reason == Reason.OK


@pytest.mark.parametrize("name", sorted(TRACKERS))
def test_out_of_volume(name: str) -> None:
    tracker = TRACKERS[name]
    vol = tracker.volume
    drf = drf_shape("optotrak_4led")
    z_mid = 0.5 * (vol.near_mm + vol.far_mm)
    x_edge = z_mid * np.tan(vol.half_angle_x)
    y_edge = z_mid * np.tan(vol.half_angle_y)
    poses = np.stack(
        [
            facing_pose([0.0, 0.0, z_mid]),
            facing_pose([0.0, 0.0, vol.far_mm + 100.0]),  # too far
            facing_pose([0.0, 0.0, vol.near_mm - 100.0]),  # too near
            facing_pose([x_edge + 200.0, 0.0, z_mid]),  # beside the pyramid
            facing_pose([0.0, -(y_edge + 200.0), z_mid]),  # below it
            facing_pose([x_edge, 0.0, z_mid]),  # straddling the edge: some markers out
            tf.make_pose(np.eye(3), [0.0, 0.0, vol.far_mm + 100.0]),  # out AND turned away
        ]
    )
    m = measure(tracker, drf, poses, np.random.default_rng(0))
    assert m.reason.tolist() == [Reason.OK] + [Reason.OUT_OF_VOLUME] * 6
    assert m.valid.tolist() == [True] + [False] * 6


def test_frustum_contains() -> None:
    vol = Frustum(1000.0, 2000.0, np.radians(45.0), np.radians(30.0))
    p = np.array(
        [
            [0.0, 0.0, 1500.0],
            [1499.0, 0.0, 1500.0],  # tan 45 = 1
            [1501.0, 0.0, 1500.0],
            [0.0, 1500.0 * np.tan(np.radians(30.0)) + 1.0, 1500.0],
            [0.0, 0.0, 999.0],
            [0.0, 0.0, 2001.0],
            [0.0, 0.0, -1500.0],
        ]
    )
    assert vol.contains(p).tolist() == [True, True, False, False, False, False, False]
    assert vol.contains(p.reshape(7, 1, 3)).shape == (7, 1)


# ------------------------------------------------------------------------------------------
# Frame averaging, batching, noise-free behaviour
# ------------------------------------------------------------------------------------------


def test_averaging_frames_reduces_pose_error_by_sqrt_frames() -> None:
    # Averaging k frames of independent FLE divides the marker noise, hence (to first order) the
    # pose error, by sqrt(k). With 20 000 samples each RMS has a relative SE of ~ 0.4 %; the ratio
    # of two has ~ 0.6 %; 3 % is 5 SE.
    tracker = TRACKERS["polaris_vega"]
    drf = drf_shape("polaris_passive_a")
    n, k = 20_000, 16
    T_true = np.broadcast_to(facing_pose([50.0, 20.0, 1600.0], 0.2), (n, 4, 4))
    rng = np.random.default_rng(11)
    errs = {}
    for frames in (1, k):
        m = measure(tracker, drf, T_true, rng, frames=frames)
        D = tf.compose(tf.inverse(T_true), m.T_tracker_drf)
        errs[frames] = (
            np.sqrt(np.mean(tf.translation_norm(D) ** 2)),
            np.sqrt(np.mean(tf.rotation_angle(D) ** 2)),
        )
    assert errs[1][0] / errs[k][0] == pytest.approx(np.sqrt(k), rel=0.03)
    assert errs[1][1] / errs[k][1] == pytest.approx(np.sqrt(k), rel=0.03)


@pytest.mark.parametrize("frames", [1, 3])
def test_batched_measurement_equals_loop_of_single_measurements(frames: int) -> None:
    tracker = TRACKERS["optotrak_certus"]
    drf = drf_shape("optotrak_4led")
    rng = np.random.default_rng(5)
    n = 25
    t = np.column_stack(
        [rng.uniform(-800, 800, n), rng.uniform(-800, 800, n), rng.uniform(1000, 6500, n)]
    )
    tilt = rng.uniform(-1.4, 1.4, n)  # some beyond the 60 deg limit
    poses = np.stack([facing_pose(t[i], tilt[i]) for i in range(n)])
    batched = measure(tracker, drf, poses, np.random.default_rng(42), frames=frames)
    assert 0 < batched.valid.sum() < n  # the mix covers valid and both kinds of invalid
    assert {int(r) for r in batched.reason} == {0, 1, 2}
    rng_loop = np.random.default_rng(42)
    for i in range(n):
        single = measure(tracker, drf, poses[i], rng_loop, frames=frames)
        assert single.T_tracker_drf.shape == (4, 4)
        assert single.valid.shape == ()
        np.testing.assert_allclose(single.T_tracker_drf, batched.T_tracker_drf[i], atol=1e-12)
        np.testing.assert_allclose(single.fre_mm, batched.fre_mm[i], atol=1e-12)
        assert single.reason == batched.reason[i]
        assert single.valid == batched.valid[i]


def test_noise_free_tracker_returns_the_true_pose_and_keeps_batch_shape() -> None:
    rng = np.random.default_rng(0)
    T_true = tf.pose_from_rotvec(
        np.broadcast_to(R_FACING_ROTVEC, (2, 3, 3)) + rng.normal(0.0, 0.2, (2, 3, 3)),
        np.column_stack(
            [rng.uniform(-100, 100, 6), rng.uniform(-100, 100, 6), rng.uniform(1500, 2500, 6)]
        ).reshape(2, 3, 3),
    )
    m = measure(isotropic_tracker(0.0), drf_shape("cross"), T_true, rng)
    assert m.T_tracker_drf.shape == (2, 3, 4, 4)
    assert m.valid.shape == m.reason.shape == m.fre_mm.shape == (2, 3)
    assert np.all(m.valid)
    assert_pose_close(m.T_tracker_drf, T_true, atol_mm=1e-9, atol_deg=1e-9)
    np.testing.assert_allclose(m.fre_mm, 0.0, atol=1e-9)


def test_measure_rejects_bad_input() -> None:
    tracker, drf = TRACKERS["polaris_vega"], drf_shape("cross")
    T = facing_pose([0.0, 0.0, 1500.0])
    with pytest.raises(InputError, match="frames"):
        measure(tracker, drf, T, np.random.default_rng(0), frames=0)
    bad = T.copy()
    bad[0, 0] = 2.0
    with pytest.raises(NotRigidError):
        measure(tracker, drf, bad, np.random.default_rng(0))


# ------------------------------------------------------------------------------------------
# Configs
# ------------------------------------------------------------------------------------------


def test_presets() -> None:
    for name, drf in DRF_SHAPES.items():
        assert drf.name == name
        assert drf.n_markers == 4
        np.testing.assert_allclose(drf.p_drf.mean(axis=0), 0.0, atol=1e-12)  # origin: centroid
        np.testing.assert_allclose(drf.normals_drf, np.tile([0.0, 0.0, 1.0], (4, 1)))
        span = np.ptp(drf.p_drf, axis=0)
        assert 50.0 <= span.max() <= 120.0
        # Distinct inter-marker distances (>= 3 mm apart) make the correspondence unique.
        d = np.linalg.norm(drf.p_drf[:, None] - drf.p_drf[None], axis=-1)[np.triu_indices(4, 1)]
        assert np.min(np.diff(np.sort(d))) >= 3.0, name
    assert TRACKERS["optotrak_certus"].fle_sigma_mm == (0.1, 0.1, 0.15)
    assert TRACKERS["polaris_vega"].fle_rms_mm == pytest.approx(0.12)
    assert TRACKERS["optotrak_certus"].max_view_angle == pytest.approx(np.radians(60.0))
    assert TRACKERS["polaris_vega"].max_view_angle == pytest.approx(np.radians(45.0))
    for name, tracker in TRACKERS.items():
        assert tracker.name == name
        assert "unverified" in tracker.source


def test_drf_validation() -> None:
    with pytest.raises(InputError, match="at least 3"):
        DRF("two", np.array([[0.0, 0, 0], [1, 0, 0]]))
    with pytest.raises(InputError, match="one line"):
        DRF("line", np.array([[0.0, 0, 0], [10, 0, 0], [25, 0, 0], [40, 0, 0]]))
    with pytest.raises(InputError, match=r"\(k, 3\)"):
        DRF("flat", np.zeros((4, 2)))
    with pytest.raises(InputError, match="normals"):
        DRF("zero normal", drf_shape("cross").p_drf, normals_drf=np.zeros(3))
    with pytest.raises(InputError, match="normals"):
        DRF("bad normals", drf_shape("cross").p_drf, normals_drf=np.ones((3, 3)))
    with pytest.raises(InputError, match="optotrak_4led"):
        drf_shape("no such shape")
    d = DRF("tilted", drf_shape("cross").p_drf, normals_drf=np.array([0.0, 0.0, 2.0]))
    np.testing.assert_allclose(d.normals_drf[:, 2], 1.0)
    with pytest.raises(ValueError, match="read-only"):
        d.p_drf[0, 0] = 1.0


def test_tracker_model_validation() -> None:
    vol = Frustum(100.0, 1000.0, 0.5, 0.5)
    with pytest.raises(InputError, match="fle_sigma_mm"):
        TrackerModel("t", -0.1, vol, 1.0)
    with pytest.raises(InputError, match="fle_sigma_mm"):
        TrackerModel("t", (0.1, 0.2), vol, 1.0)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="max_view_angle"):
        TrackerModel("t", 0.1, vol, 0.0)
    with pytest.raises(InputError, match="near"):
        Frustum(1000.0, 100.0, 0.5, 0.5)
    with pytest.raises(InputError, match="half_angle_y"):
        Frustum(100.0, 1000.0, 0.5, np.pi / 2)
    assert TrackerModel("t", 0.1, vol, 1.0).fle_sigma_mm == (0.1, 0.1, 0.1)


# ------------------------------------------------------------------------------------------
# TwinTracker
# ------------------------------------------------------------------------------------------


def test_twin_tracker_implements_the_protocol_and_reports_missing_tools() -> None:
    state = {"T_tracker_tool": facing_pose([0.0, 0.0, 1500.0])}
    T_tracker_base = facing_pose([200.0, 0.0, 1800.0])
    twin = TwinTracker(
        TRACKERS["optotrak_certus"],
        drf_shape("optotrak_4led"),
        lambda: state["T_tracker_tool"],
        np.random.default_rng(0),
        frames=2,
        base_drf=drf_shape("cross"),
        true_T_tracker_base=lambda: T_tracker_base,
    )
    assert isinstance(twin, Tracker)
    T = twin.measure_tool()
    assert T is not None
    assert T.shape == (4, 4)
    assert_pose_close(T, state["T_tracker_tool"], atol_mm=0.5, atol_deg=0.5)
    assert twin.frame_number == 2
    T_b = twin.measure_base()
    assert T_b is not None
    assert_pose_close(T_b, T_tracker_base, atol_mm=0.5, atol_deg=0.5)

    state["T_tracker_tool"] = facing_pose([0.0, 0.0, 9000.0])  # out of the volume
    assert twin.measure_tool() is None
    assert twin.last is not None
    assert twin.last.reason == Reason.OUT_OF_VOLUME
    state["T_tracker_tool"] = facing_pose([0.0, 0.0, 2500.0], np.radians(75.0))
    assert twin.measure_tool() is None
    assert twin.last.reason == Reason.NOT_VISIBLE
    assert twin.frame_number == 8


def test_twin_tracker_without_base_drf() -> None:
    twin = TwinTracker(
        TRACKERS["polaris_vega"],
        drf_shape("cross"),
        lambda: facing_pose([0.0, 0.0, 1500.0]),
        np.random.default_rng(0),
    )
    with pytest.raises(InputError, match="base_drf"):
        twin.measure_base()
    with pytest.raises(InputError, match="both or neither"):
        TwinTracker(
            TRACKERS["polaris_vega"],
            drf_shape("cross"),
            lambda: np.eye(4),
            np.random.default_rng(0),
            base_drf=drf_shape("cross"),
        )
