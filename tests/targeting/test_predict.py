"""The predictor: its closed form against the law and the engine, noise, bootstrap, inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from trackloop.calibration import PoseSamples, calibrate
from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.studies import engine
from trackloop.studies.config import PoseSpec, StudyConfig, preset
from trackloop.studies.grid import build_grid
from trackloop.targeting import law
from trackloop.targeting import predict as pr
from trackloop.targeting.stopping import Decision, StopRule

from conftest import rigid_poses

U = tf.TRISECTRIX


def rot(axis, deg, t=(0.0, 0.0, 0.0)):
    return tf.make_pose(tf.rotation_about_axis(axis, np.radians(deg)), t)


def engine_moves(R0, E, gain=1.0, rule=None):
    r = pr.simulate(R0, E, gain, rule)
    return np.asarray(r.stop), np.asarray(r.iterations)


# --- the exact recursion of the module docstring --------------------------------------------


@given(rigid_poses(max_mm=150.0), rigid_poses(max_mm=5.0), st.floats(0.2, 1.8))
def test_one_move_follows_the_exact_recursion(R0, E, k):
    """Q_1 = R_Eᵀ exp(-k ω) R_E Q_0 and t_1 = R_Eᵀ exp(-k ω) [(R_E - kI) t_0 - k (Q_0 - I) t_E]
    for one move of the law (X = I, X* = E⁻¹), and |t_1| = |(R_E - kI) t_0 - k (Q_0 - I) t_E|.
    (A half turn has no rotation vector of definite sign: left out.)"""
    assume(tf.rotation_angle(R0) < 3.0)
    C = law.correction(tf.inverse(E), R0, k)
    R1 = tf.compose(tf.inverse(C), R0)
    RE, tE, Q, t = E[:3, :3], E[:3, 3], R0[:3, :3], R0[:3, 3]
    w = Rotation.from_matrix(Q).as_rotvec()
    turn = RE.T @ Rotation.from_rotvec(-k * w).as_matrix()
    inner = (RE - k * np.eye(3)) @ t - k * (Q - np.eye(3)) @ tE
    np.testing.assert_allclose(R1[:3, :3], turn @ RE @ Q, atol=1e-12)
    np.testing.assert_allclose(R1[:3, 3], turn @ inner, atol=1e-9)
    assert abs(np.linalg.norm(R1[:3, 3]) - np.linalg.norm(inner)) < 1e-9


def test_contraction_is_two_sine_half_at_gain_one_and_slow_mode_dominates():
    phi = np.radians(np.linspace(0.0, 60.0, 61))
    np.testing.assert_allclose(pr.contraction_factor(phi), 2 * np.sin(phi / 2), atol=1e-12)
    for k in (0.3, 0.7, 1.3, 1.9):
        assert np.all(pr.contraction_factor(phi, k) >= abs(1 - k) - 1e-12)


# --- the closed form is exact on pure translations --------------------------------------------


def translation_count(t, n_axis, phi, k, tol, cap):
    """Least j with (1-k)^{2j} a² + ρ^{2j} p² < tol² (the modal formula), or None."""
    a = float(t @ n_axis)
    p2 = float(np.sum((t - a * n_axis) ** 2))
    rho = math.sqrt(max(0.0, 1 - 2 * k * math.cos(phi) + k * k))
    for j in range(cap + 1):
        if (1 - k) ** (2 * j) * a * a + rho ** (2 * j) * p2 < tol * tol:
            return j, math.sqrt((1 - k) ** (2 * j) * a * a + rho ** (2 * j) * p2)
    return None, None


@given(
    st.floats(1.0, 59.0),
    st.lists(st.floats(-150, 150), min_size=3, max_size=3),
    st.sampled_from([1.0, 0.5, 0.8, 1.2]),
)
def test_pure_translation_closed_form_is_exact(n_deg, t, k):
    t = np.asarray(t)
    R0 = tf.make_pose(np.eye(3), t)[None]
    E = rot(U, n_deg)[None]
    rule = StopRule()
    expected, final = translation_count(t, U, math.radians(n_deg), k, rule.tol_mm, 100)
    cf = pr.closed_form(R0, E, k, rule)
    stop, moves = engine_moves(R0, E, k, rule)
    assert cf.regime[0] == 0  # exact
    if expected is None:
        assert cf.stop[0] == stop[0] == Decision.MAX_ITERATIONS
        return
    margins = [
        abs(translation_count(t, U, math.radians(n_deg), k, 0.8 * (1 + s), 100)[0] - expected)
        for s in (-1e-9, 1e-9)
    ]
    if max(margins) > 0:  # a draw within round-off of the threshold
        return
    assert cf.stop[0] == Decision.CONVERGED and cf.moves[0] == expected == moves[0]
    assert cf.final_mm[0] == pytest.approx(final, rel=1e-9, abs=1e-12)


def test_commuting_rotation_is_gone_after_one_move_then_exact():
    """A rotation about N's axis (the paper's grid) is removed by the first move at gain 1."""
    R0 = rot(U, 40.0, (0.0, 0.0, 100.0))[None]
    E = rot(U, 50.0)[None]
    cf = pr.closed_form(R0, E)
    t_perp = np.linalg.norm(R0[0, :3, 3] - U * (R0[0, :3, 3] @ U))
    f = 2 * math.sin(math.radians(25.0))
    expected = next(j for j in range(1, 101) if f**j * t_perp < 0.8)
    assert cf.regime[0] == 0 and cf.mixing_rad[0] == 0.0
    assert cf.moves[0] == expected == engine_moves(R0, E)[1][0]


# --- agreement with the engine on the paper's grid ------------------------------------------


@pytest.fixture(scope="module")
def paper_grid():
    return build_grid(StudyConfig())


def _sample_agreement(grid, cfg, n, seed):
    idx = np.random.default_rng(seed).choice(grid.n, n, replace=False)
    g = grid.take(idx)
    R0 = tf.compose(tf.inverse(g.T_base_tcp0), g.T_tracker_target)
    E = tf.inverse(g.T_tcp_tool_est)
    cf = pr.closed_form(R0, E, cfg.gain, cfg.rule)
    r = engine.run_batch(g.T_base_tcp0, g.T_tracker_target, g.T_tcp_tool_est, cfg.rule, cfg.gain)
    return cf, np.asarray(r.stop), np.asarray(r.iterations)


def test_closed_form_equals_the_engine_on_a_seeded_sample_of_the_paper_grid(paper_grid):
    """Every trial of the paper's grid is exact (its rotations are about N's axis): the stated
    agreement is equality, not just ±1."""
    cf, stop, moves = _sample_agreement(paper_grid, StudyConfig(), 3000, seed=8)
    assert np.all(cf.regime == 0)
    np.testing.assert_array_equal(cf.moves, moves)
    np.testing.assert_array_equal(cf.stop, stop)


def test_within_one_move_in_the_linear_regime_of_a_rotated_nominal():
    """With a rotation offset of the nominal target (rotation not about N's axis) most trials
    are linear: within ±1 move there, as stated (docs/predict.md)."""
    cfg = StudyConfig(t_nominal=PoseSpec((20.0, 0.0, 0.0), (0.0, 0.0, 100.0)))
    cf, _, moves = _sample_agreement(build_grid(cfg, ("T_d", "B0_theta")), cfg, 3000, seed=9)
    lin = cf.regime <= 1
    assert lin.sum() > 1500 and (~lin).sum() > 100
    assert np.all(np.abs(cf.moves[lin] - moves[lin]) <= 1)


def test_validate_grid_on_the_experiment_preset():
    ga = pr.validate_grid(preset("experiment"))
    assert ga.trials == 308 and ga.closed_form_regime.trials == 308
    assert ga.closed_form_regime.within_one == 1.0 and ga.closed_form_regime.equal == 1.0
    assert ga.outside.trials == 0 and ga.outside.within_one is None
    assert set(ga.as_dict()) == {"trials", "closed_form_regime", "outside", "by_regime", "where"}
    curve = pr.predicted_curve(ga, 0, preset("experiment").b0_theta_deg.count)
    assert curve.shape == (7,) and np.isnan(curve[-1])  # 60° never converges
    with pytest.raises(InputError, match="validate_grid"):
        pr.validate_grid(preset("simulation"), _study_of(preset("experiment")))


def _study_of(cfg):
    from trackloop.studies.study import run_study

    return run_study(cfg)


@pytest.mark.parametrize("gain", [1.0, 0.7])
def test_random_trials_agree_within_one_move_in_the_closed_form_regimes(gain):
    a = pr.validate_random(3000, gain, seed=2)
    assert a["linear"].trials > 1000
    for r in ("exact", "linear"):
        assert a[r].trials == 0 or a[r].within_one == 1.0


# --- predict -------------------------------------------------------------------------------


def test_predict_bound_worst_case_is_the_perpendicular_configuration():
    p = pr.predict(
        pr.CalibrationError.bound(math.radians(30.0)), pr.InitialResidual.offset(100.0), seed=1
    )
    f = 2 * math.sin(math.radians(15.0))
    worst = next(j for j in range(1, 101) if f**j * 100.0 < 0.8)
    assert p.method == "closed-form" and p.converges and p.trials.n == pr.DEFAULT_SAMPLES + 1
    assert p.moves.max == worst == p.trials.moves[0]
    assert p.moves.median is not None and p.moves.median <= worst
    assert p.contraction == {"perpendicular": pytest.approx(f), "along_axis": 0.0}
    assert tuple(p.as_dict()) == pr.PREDICTION_KEYS
    # seeded: the same draws, the same numbers
    again = pr.predict(
        pr.CalibrationError.bound(math.radians(30.0)), pr.InitialResidual.offset(100.0), seed=1
    )
    assert again.as_dict() == p.as_dict()


def test_predict_known_pose_matches_the_engine_and_switches_to_simulation():
    R0 = rot((1.0, 0.0, 0.0), 30.0, (0.0, 60.0, 80.0))
    for n_deg, method in ((20.0, "closed-form"), (57.0, "simulation")):
        E = rot(U, n_deg)
        p = pr.predict(pr.CalibrationError.pose(E), pr.InitialResidual.pose(R0))
        stop, moves = engine_moves(R0[None], E[None])
        assert p.method == method and p.trials.n == 1
        if method == "simulation":
            assert p.trials.regime[0] == 2 and "linear regime" in p.reasons["method"]
            assert p.trials.moves[0] == moves[0] and p.trials.stop[0] == stop[0]
        else:
            assert abs(int(p.trials.moves[0]) - int(moves[0])) <= 1


def test_predict_from_the_start_and_target_poses():
    M0 = tf.pose_from_rotvec([0.1, 0.2, 0.3], [10.0, 20.0, 30.0])
    R0 = rot(U, 10.0, (0.0, 40.0, 0.0))
    a = pr.predict(pr.CalibrationError.pose(rot(U, 30.0)), pr.InitialResidual.pose(R0))
    b = pr.predict(
        pr.CalibrationError.pose(rot(U, 30.0)), pr.InitialResidual.from_poses(M0, M0 @ R0)
    )
    assert (a.trials.stop, a.trials.moves) == (b.trials.stop, b.trials.moves)
    np.testing.assert_allclose(a.trials.final_mm, b.trials.final_mm, rtol=1e-9)


def test_estimate_error_is_the_tool_frame_error_and_its_lever_matters_only_off_gain_one():
    X = tf.pose_from_rotvec([0.1, -0.2, 0.3], [5.0, -10.0, 120.0])
    N = rot(U, 40.0)
    Xe = tf.compose(tf.inverse(N), X)  # X* = N^-1 X (paper, eq. 2)
    err = pr.CalibrationError.estimate(Xe, X)
    E = tf.compose(tf.inverse(X), N, X)
    assert err.T_error is not None
    np.testing.assert_allclose(err.T_error[0], E, atol=1e-12)
    R0 = rot((1.0, 0.0, 0.0), 20.0, (0.0, 50.0, 50.0))
    for k in (1.0, 0.6):
        p = pr.predict(err, pr.InitialResidual.pose(R0), gain=k)
        r = engine.run_batch(np.eye(4)[None], (X @ R0)[None], Xe[None], gain=k,
                             T_tcp_tool_true=X[None])  # fmt: skip
        assert abs(int(p.trials.moves[0]) - int(r.iterations[0])) <= 1


def test_noise_free_monte_carlo_is_the_engine():
    rng = np.random.default_rng(4)
    E = np.stack([rot(rng.normal(size=3), a) for a in rng.uniform(1, 55, 40)])
    R0 = np.stack(
        [rot(rng.normal(size=3), a, rng.uniform(-80, 80, 3)) for a in rng.uniform(0, 40, 40)]
    )
    stop, moves, mm, _ = pr.noise_monte_carlo(R0, E, pr.TrackerNoise(), rng, 1.0)
    r = pr.simulate(R0, E)
    np.testing.assert_array_equal(stop, r.stop)
    np.testing.assert_array_equal(moves, r.iterations)
    np.testing.assert_allclose(mm, r.final_mm, atol=1e-6)


def test_noise_summary_is_seeded_and_worsens_with_noise():
    err = pr.CalibrationError.bound(math.radians(1.7), 0.06)
    res = pr.InitialResidual.offset(100.0, math.radians(10.0))

    def run(sigma_mm, sigma_deg, seed=0):
        noise = pr.TrackerNoise(sigma_mm, math.radians(sigma_deg))
        return pr.predict(err, res, noise=noise, samples=32, noise_runs=400, seed=seed)

    quiet, loud = run(0.01, 0.002), run(0.1, 0.03)
    assert run(0.1, 0.03).as_dict() == loud.as_dict()
    assert quiet.noise is not None and loud.noise is not None
    assert quiet.noise.converged_fraction == 1.0
    assert quiet.noise.moves.median == quiet.moves.median  # tiny noise: the noise-free count
    assert loud.noise.moves.p95 is not None and quiet.noise.moves.p95 is not None
    assert loud.noise.moves.p95 > quiet.noise.moves.p95
    assert loud.noise.within_tolerance_fraction is not None
    assert 0.0 < loud.noise.within_tolerance_fraction < 1.0  # stopped on luck, sometimes
    assert pr.predict(err, res).noise is None


def test_a_rotation_noise_above_the_threshold_stops_convergence():
    p = pr.predict(
        pr.CalibrationError.bound(math.radians(1.0)),
        pr.InitialResidual.offset(10.0),
        StopRule(max_iterations=20),
        noise=pr.TrackerNoise(0.01, math.radians(0.2)),
        samples=8,
        noise_runs=200,
    )
    assert p.converges and p.noise is not None and p.noise.converged_fraction < 0.05


# --- strategies ------------------------------------------------------------------------------


def test_a_strategy_needs_an_engine_that_takes_it(monkeypatch):
    with pytest.raises(InputError, match="strategy: expected one of"):
        pr.check_strategy_name("nope")
    real = engine.run_batch

    def old_run_batch(T_base_tcp0, T_tracker_target, T_tcp_tool_est, rule=None, gain=1.0):
        return real(T_base_tcp0, T_tracker_target, T_tcp_tool_est, rule, gain)

    monkeypatch.setattr(engine, "run_batch", old_run_batch)  # an engine without strategies
    with pytest.raises(InputError, match="cannot be predicted yet"):
        pr.check_strategy_name("refine")
    assert pr.check_strategy_name("paper") == "paper"


@pytest.mark.parametrize("name", ["adaptive", "refine"])
def test_other_strategies_are_simulated_by_the_engine(name):
    from trackloop.targeting.strategies import Strategy

    err = pr.CalibrationError.bound(math.radians(40.0), 1.0)
    res = pr.InitialResidual.offset(80.0, math.radians(10.0))
    p = pr.predict(err, res, strategy=name, gain=0.9, samples=12, seed=4)
    assert p.method == "simulation" and p.strategy == name
    assert f"strategy {name!r} has no closed form" in p.reasons["method"]
    cfg = pr._configurations(err, res, 12, np.random.default_rng(4))
    n = cfg.R0.shape[0]
    r = engine.run_batch(
        np.broadcast_to(np.eye(4), (n, 4, 4)),
        cfg.R0,
        tf.inverse(cfg.E),
        strategy=Strategy(name, gain=0.9),
    )
    np.testing.assert_array_equal(p.trials.moves, r.iterations)
    # the noisy runs go through the same corrector: without noise they are the engine's
    stop, moves, _, _ = pr.noise_monte_carlo(
        cfg.R0, cfg.E, pr.TrackerNoise(), np.random.default_rng(0), 0.9, strategy=name
    )
    np.testing.assert_array_equal(moves, r.iterations)
    np.testing.assert_array_equal(stop, r.stop)
    noisy = pr.predict(
        err, res, strategy=name, noise=pr.TrackerNoise(0.05, math.radians(0.01)), samples=4,
        noise_runs=40,
    )  # fmt: skip
    assert noisy.noise is not None and noisy.noise.runs == 40


# --- bootstrap -------------------------------------------------------------------------------


def pose_pairs(n, seed, sigma_mm=0.3, sigma_rad=0.002):
    rng = np.random.default_rng(seed)
    X = tf.pose_from_rotvec([0.1, -0.2, 0.3], [5.0, -10.0, 120.0])
    Y = tf.pose_from_rotvec([0.0, 0.4, 3.0], [200.0, -50.0, -30.0])
    B = tf.pose_from_rotvec(rng.uniform(-0.6, 0.6, (n, 3)), rng.uniform(-300, 300, (n, 3)))
    G = np.broadcast_to(tf.pose_from_rotvec([0.0, 0.0, 0.2], [1000.0, 0.0, 0.0]), (n, 4, 4))
    noise = tf.pose_from_rotvec(rng.normal(0, sigma_rad, (n, 3)), rng.normal(0, sigma_mm, (n, 3)))
    return PoseSamples(B, G @ Y @ B @ X @ noise, G)


@pytest.fixture(scope="module")
def small_calibration():
    s = pose_pairs(10, 1)
    return calibrate(s), s


def test_bootstrap_is_seeded_and_the_batched_solver_is_the_refinement(small_calibration):
    cal, s = small_calibration
    a = pr.bootstrap_errors(cal, s, 40, seed=3)
    b = pr.bootstrap_errors(cal, s, 40, seed=3)
    np.testing.assert_array_equal(a.T_error, b.T_error)
    assert a.resamples == 40 and a.failed + a.T_error.shape[0] == 40
    c = pr.bootstrap_errors(cal, s, 6, seed=3, solver="refine")
    d = pr.bootstrap_errors(cal, s, 6, seed=3)
    common = np.intersect1d(c.solved, d.solved)
    assert common.size >= 4
    D = tf.compose(
        tf.inverse(c.T_error[np.searchsorted(c.solved, common)]),
        d.T_error[np.searchsorted(d.solved, common)],
    )
    assert tf.translation_norm(D).max() < 1e-4 and tf.rotation_angle_deg(D).max() < 1e-5


def test_bootstrap_spread_shrinks_with_more_pairs():
    spread = []
    for n in (8, 40):
        s = pose_pairs(n, 11)
        boot = pr.bootstrap_errors(calibrate(s), s, 150, seed=0)
        q = np.percentile(tf.rotation_angle_deg(boot.T_error), [5, 95])
        m = np.percentile(tf.translation_norm(boot.T_error), [5, 95])
        spread.append((q[1] - q[0], m[1] - m[0]))
    assert spread[1][0] < 0.7 * spread[0][0] and spread[1][1] < 0.7 * spread[0][1]


def test_predict_from_calibration_gives_the_spread_over_resamples(small_calibration):
    cal, s = small_calibration
    res = pr.InitialResidual.offset(100.0, math.radians(5.0))
    p = pr.predict_from_calibration(cal, s, res, resamples=30, samples_per_resample=4, seed=2)
    assert p.bootstrap is not None and p.bootstrap.resamples == 30
    solved = 30 - p.bootstrap.failed
    assert p.trials.n == solved * 5  # 4 random directions + the perpendicular one each
    assert p.bootstrap.error_deg.median is not None and p.bootstrap.error_deg.median < 1.0
    assert p.bootstrap.converged_fraction == 1.0 and p.bootstrap.moves.max == p.moves.max
    again = pr.predict_from_calibration(cal, s, res, resamples=30, samples_per_resample=4, seed=2)
    assert again.as_dict() == p.as_dict()
    # samples built in code carry no fingerprint: matched by the residuals, and said so
    assert p.reasons["bootstrap"].endswith("matched by the calibration's residuals alone")


def test_bootstrap_refuses_pairs_of_another_calibration(small_calibration):
    cal, _ = small_calibration
    with pytest.raises(InputError, match="expected the 10 samples"):
        pr.bootstrap_errors(cal, pose_pairs(12, 2))
    # the same count and labels, another recording: its bootstrap was a wrong uncertainty
    with pytest.raises(
        InputError,
        match=r"^pose pairs: not those the calibration was made from: the same 10 samples and "
        r"labels, but the calibration's residuals on them differ from those it records in 10 "
        r"of 10 samples, .*another recording\? pass the pose-pair file",
    ):
        pr.bootstrap_errors(cal, pose_pairs(10, 2))
    with pytest.raises(InputError, match="bootstrap solver"):
        pr.bootstrap_errors(cal, small_calibration[1], 3, solver="lm")  # type: ignore[arg-type]


# --- inputs --------------------------------------------------------------------------------


def _predict_with(**kw):
    return pr.predict(pr.CalibrationError.bound(0.1), pr.InitialResidual.offset(1.0), **kw)


@pytest.mark.parametrize(
    ("build", "expect"),
    [
        (lambda: pr.CalibrationError.bound(-0.1), "angle_rad: expected a number >= 0"),
        (lambda: pr.CalibrationError.bound(4.0), "angle_rad: expected a number below"),
        (lambda: pr.CalibrationError.pose(np.ones((4, 4))), "calibration error N: expected a"),
        (lambda: pr.InitialResidual.offset(float("nan")), "initial offset mm: expected a finite"),
        (lambda: pr.TrackerNoise(-1.0), "noise sigma_mm: expected a number >= 0"),
        (lambda: _predict_with(gain=2.0), "gain: expected a number in (0, 2)"),
        (lambda: _predict_with(samples=0), "samples: expected a whole number >= 1"),
        (lambda: _predict_with(noise_runs=10**6), "noise_runs: at most 100,000"),
        (lambda: _predict_with(strategy=""), "strategy: expected a strategy name"),
    ],
)
def test_bad_inputs_name_the_field(build, expect):
    with pytest.raises(InputError) as exc:
        build()
    assert expect in str(exc.value) and "\n" not in str(exc.value)
