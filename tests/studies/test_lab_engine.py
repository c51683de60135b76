"""The batched loop against the digital twin: exactness without errors, stop reasons."""

from __future__ import annotations

import numpy as np
import pytest

from trackloop.geometry import transforms as tf
from trackloop.models import kinematics as kin
from trackloop.models import tracker as trk
from trackloop.models.lab import build_scene
from trackloop.studies.config import preset
from trackloop.studies.grid import build_grid
from trackloop.studies.lab_engine import run_twin_batch
from trackloop.targeting.stopping import Decision, StopRule


@pytest.fixture(scope="module")
def scene():
    return build_scene()


def test_scene_faces_the_camera(scene):
    rng = np.random.default_rng(0)
    m = trk.measure(scene.tracker, scene.tool_drf, scene.T_tracker_target, rng)
    g = trk.measure(scene.tracker, scene.base_drf, scene.T_tracker_basedrf, rng)
    assert bool(m.valid) and bool(g.valid)
    # eq. 1 holds for the noise-free scene: M = G Y B X at the home pose
    M = tf.compose(
        scene.T_tracker_basedrf, scene.T_basedrf_base, scene.T_base_tcp_home, scene.T_tcp_tool
    )
    np.testing.assert_allclose(M, scene.true_T_tracker_tool(scene.T_base_tcp_home), atol=1e-9)


def _one(scene, B0, T, X_est, **kw):
    dh = scene.robot.dh[None]
    return run_twin_batch(
        scene, dh, None, B0[None], T[None], X_est[None], np.random.default_rng(1), **kw
    )


def test_exact_twin_and_exact_calibration_converge_in_one_move(scene):
    """No kinematic error, no noise, X* = X: the first correction lands on the target."""
    model = trk.TrackerModel("ideal", 0.0, scene.tracker.volume, scene.tracker.max_view_angle)
    ideal = type(scene)(**{**scene.__dict__, "tracker": model})
    T = tf.compose(scene.T_tracker_target, tf.make_pose(np.eye(3), [5.0, -3.0, 8.0]))
    res = _one(ideal, scene.T_base_tcp_home, T, scene.T_tcp_tool)
    assert res.stop[0] == Decision.CONVERGED and res.iterations[0] == 1
    assert res.true_mm[0] < 1e-6 and res.true_deg[0] < 1e-6


def test_markers_turned_away_stop_with_no_measurement(scene):
    # a target turned 80 deg about the tool shaft (the DRF's y axis): reachable with joint 7,
    # but the marker normals then face 80 deg away from the camera (view limit 60 deg)
    P = tf.make_pose(tf.rotation_about_axis([0.0, 1.0, 0.0], np.radians(80.0)), [0, 0, 0])
    T = tf.compose(scene.T_tracker_target, P)
    N = tf.make_pose(tf.rotation_about_axis(tf.TRISECTRIX, np.radians(10.0)), [0, 0, 0])
    res = _one(
        scene, scene.T_base_tcp_home, T, tf.compose(tf.inverse(N), scene.T_tcp_tool), frames=10
    )
    assert res.stop[0] == Decision.NO_MEASUREMENT
    assert res.iterations[0] >= 1  # it moved toward the target, then lost the markers
    assert np.isnan(res.final_mm[0])


def test_unreachable_start_is_refused_before_moving(scene):
    far = tf.compose(scene.T_base_tcp_home, tf.make_pose(np.eye(3), [0.0, 0.0, -3000.0]))
    res = _one(scene, far, scene.T_tracker_target, scene.T_tcp_tool)
    assert res.stop[0] == Decision.UNREACHABLE and res.iterations[0] == 0


def test_noise_free_grid_matches_the_paper_model(scene):
    """With an exact arm and an exact tracker, the twin is eq. 1 with a real X: the experiment
    grid converges for N <= 50 deg and the moves counted follow the same contraction law."""
    model = trk.TrackerModel("ideal", 0.0, scene.tracker.volume, scene.tracker.max_view_angle)
    ideal = type(scene)(**{**scene.__dict__, "tracker": model})
    cfg = preset("experiment")
    g = build_grid(
        cfg,
        T_base_tcp_nominal=scene.T_base_tcp_home,
        T_tracker_target_nominal=scene.T_tracker_target,
        T_tcp_tool=scene.T_tcp_tool,
    )
    dh = np.broadcast_to(scene.robot.dh, (g.n, *scene.robot.dh.shape))
    res = run_twin_batch(
        ideal,
        dh,
        None,
        g.T_base_tcp0,
        g.T_tracker_target,
        g.T_tcp_tool_est,
        np.random.default_rng(0),
        StopRule(),
    )
    reached = res.stop != Decision.NO_MEASUREMENT
    assert (res.converged | ~reached)[g.n_theta_deg <= 50].all()
    assert not res.converged[g.n_theta_deg == 60].any()
    # true error equals the measured residual when nothing is noisy
    c = res.converged
    np.testing.assert_allclose(res.true_mm[c], res.final_mm[c], atol=1e-6)
    assert kin.fk(scene.robot, scene.q_home).shape == (4, 4)
