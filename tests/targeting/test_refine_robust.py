"""The refinement under hostile conditions: the divergence rule on random starts, a bad frame,
the honesty of the refined calibration's uncertainty, and model errors that no calibration
explains (a tracker scale, a robot whose lengths are off)."""

from __future__ import annotations

import json
import math
from dataclasses import fields
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from trackloop.errors import InputError, Unreachable
from trackloop.geometry import transforms as tf
from trackloop.models import robot_twin as twin
from trackloop.models.lab import LabScene, build_scene
from trackloop.models.paper import IdealRobot
from trackloop.studies.config import preset
from trackloop.studies.engine import run_batch
from trackloop.studies.grid import build_grid
from trackloop.studies.lab_engine import TwinBatchResult, run_twin_batch
from trackloop.targeting.loop import LoopResult, TargetingLoop
from trackloop.targeting.stopping import Decision, StopRule
from trackloop.targeting.strategies import (
    RefineCorrector,
    RefinedCalibration,
    RefineOptions,
    Strategy,
)

# --- random trials of the ideal model -------------------------------------------------------


def _poses(rng: np.random.Generator, n: int, max_rad: float, max_mm: float) -> np.ndarray:
    """``n`` poses: rotation 0..max_rad about a random axis, translation 0..max_mm along a
    random direction."""
    axis = tf.unit_vector(rng.normal(size=(n, 3)))
    direction = tf.unit_vector(rng.normal(size=(n, 3)))
    return tf.pose_from_rotvec(
        axis * rng.uniform(0.0, max_rad, n)[:, None],
        direction * rng.uniform(0.0, max_mm, n)[:, None],
    )


def _ideal_batch(n: int, seed: int, start_mm: float = 150.0) -> tuple[np.ndarray, ...]:
    """The issue's random starts of the paper's model (X = I): calibration error 0-175° about
    random axes and 0-50 mm, start 0-60° and 0-``start_mm`` off the target."""
    rng = np.random.default_rng(seed)
    N = _poses(rng, n, math.radians(175.0), 50.0)
    R0 = _poses(rng, n, math.radians(60.0), start_mm)
    B0 = _poses(rng, n, math.radians(30.0), 300.0)
    return B0, tf.compose(B0, R0), tf.inverse(N)


def test_random_ideal_starts_converge_without_false_divergence() -> None:
    """≥ 99 % of 300 random ideal-model trials converge in at most 8 moves. The stress set
    (starts 0-15 mm off, where the first move's lever swings the tool far) is where the
    translation-only rule (lever 0, the rule of earlier versions) stopped 5-8 % as diverged."""
    for start_mm in (150.0, 15.0):
        B0, T, X_est = _ideal_batch(300, seed=1, start_mm=start_mm)
        res = run_batch(B0, T, X_est, StopRule(), strategy=Strategy("refine"))
        assert np.mean(res.converged & (res.iterations <= 8)) >= 0.99, start_mm
        assert not np.any(res.stop == Decision.DIVERGED)
    old = run_batch(B0, T, X_est, StopRule(divergence_lever_mm=0.0), strategy=Strategy("refine"))
    assert np.count_nonzero(old.stop == Decision.DIVERGED) >= 10  # what the issue measured


def test_divergence_counts_the_rotation_at_the_lever() -> None:
    rule = StopRule()
    assert rule.divergence_lever_mm == 100.0
    assert rule.tol_size == pytest.approx(0.8 + 100.0 * math.radians(0.05))
    # 5 mm and 40° off; the first move through a wrong calibration swings the tool 80 mm but
    # takes out 30° of rotation: progress by the size, divergence by the translation alone
    start = (5.0, math.radians(40.0))
    after = (80.0, math.radians(10.0))
    assert rule.decide(*after[:1], after[1], start[0], 1, start[1]) == Decision.MOVE
    assert rule.decide(*after[:1], after[1], start[0], 1) == Decision.DIVERGED  # no initial_rad
    lever0 = StopRule(divergence_lever_mm=0.0)
    assert lever0.decide(after[0], after[1], start[0], 1, start[1]) == Decision.DIVERGED
    # a runaway is still one: beyond ten times the initial size
    size0 = start[0] + 100.0 * start[1]
    assert rule.decide(10 * size0 + 1.0, 0.0, start[0], 2, start[1]) == Decision.DIVERGED
    assert rule.decide(0.0, math.pi, 0.0, 2, 0.0) == Decision.DIVERGED  # 314 mm > 8.9 mm
    assert rule.decide(np.nan, 0.0, 1.0, 2, 0.0) == Decision.DIVERGED


@pytest.mark.parametrize("bad", [-1.0, float("nan"), "100", None, True])
def test_the_lever_is_validated(bad: Any) -> None:
    with pytest.raises(InputError, match="divergence_lever_mm"):
        StopRule(divergence_lever_mm=bad)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(0.0, 500.0),
    st.floats(0.0, math.pi),
    st.floats(0.0, 200.0),
    st.floats(0.0, math.pi),
    st.floats(0.0, 1000.0),
    st.floats(1.01, 50.0),
)
def test_decide_is_the_documented_size_rule(
    mm: float, rad: float, mm0: float, rad0: float, lever: float, factor: float
) -> None:
    rule = StopRule(divergence_factor=factor, divergence_lever_mm=lever)
    conv = mm < rule.tol_mm and rad < rule.tol_rad
    bound = factor * max(mm0 + lever * rad0, rule.tol_mm + lever * rule.tol_rad)
    want = Decision.CONVERGED if conv else (Decision.DIVERGED if mm + lever * rad > bound else 0)
    assert int(rule.decide(mm, rad, mm0, 3, rad0)) == int(want)


def test_the_paper_grid_never_diverges() -> None:
    """Nθ ≤ 60°: neither the translation nor the rotation of the residual grows, so the rule
    that counts the rotation stops no trial of the paper's grid (a tenth of it here)."""
    g = build_grid(preset("simulation"))
    sub = g.take(np.arange(0, g.n, 10))
    res = run_batch(sub.T_base_tcp0, sub.T_tracker_target, sub.T_tcp_tool_est, StopRule())
    assert not np.any(res.stop == Decision.DIVERGED)


# --- the fit: its sums are the pairs' normal equations ---------------------------------------


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 5))
def test_the_summed_statistics_give_the_pairs_normal_equations(seed: int, k: int) -> None:
    """``H = Σ Jᵀ W J``, ``g = Σ Jᵀ W e`` and the cost ``Σ eᵀ W e`` from the 104 summed numbers
    equal the sums over the pairs' own residuals and Jacobians (plus the prior)."""
    rng = np.random.default_rng(seed)
    X = _poses(rng, 1, 3.0, 100.0)[0]
    c = Strategy("refine").corrector(X)
    assert isinstance(c, RefineCorrector)
    C = _poses(rng, k, 1.0, 80.0)
    A = _poses(rng, k, 1.0, 80.0)
    rec = c._records(C, A, Rotation.from_matrix(C[:, :3, :3]).as_rotvec(), _rotvec(A))
    stats = c._pair_stats(rec).sum(axis=0, keepdims=True)
    Xk = np.broadcast_to(X, (k, 4, 4))
    e, J, var = c._pair_residual(rec, Xk)
    W = 1.0 / var
    H, g, cost, _ = c._normal(stats, X[None], X[None])  # the prior at its own centre
    H_pairs = np.einsum("kai,ka,kaj->ij", J, W, J)
    H_pairs[:3, :3] += c.wr0 * np.eye(3)
    H_pairs[3:, 3:] += c.wt0 * np.eye(3)
    np.testing.assert_allclose(H[0], H_pairs, rtol=1e-9, atol=1e-9 * np.abs(H_pairs).max())
    g_pairs = np.einsum("kai,ka,ka->i", J, W, e)
    np.testing.assert_allclose(g[0], g_pairs, rtol=1e-7, atol=1e-7 * np.abs(g_pairs).max())
    assert cost[0] == pytest.approx(float(np.sum(W * e * e)), rel=1e-7, abs=1e-6)


def _rotvec(T: np.ndarray) -> np.ndarray:
    return np.asarray(Rotation.from_matrix(T[:, :3, :3]).as_rotvec())


# --- the single-trial loop against a hostile tracker -----------------------------------------


class _Tracker:
    """A noise-free tracker of the ideal robot's true pose, with optional noise per
    measurement, one bad frame (call ``bad_at`` off by ``bad_mm`` in a random direction) and
    a scale of every translation (about the tracker's origin)."""

    def __init__(
        self,
        robot: Any,
        X: np.ndarray,
        rng: np.random.Generator,
        noise: tuple[float, float] = (0.0, 0.0),
        bad_at: int | None = None,
        bad_mm: float = 0.0,
        scale: float = 1.0,
    ) -> None:
        self.robot, self.X, self.rng = robot, X, rng
        self.noise, self.bad_at, self.bad_mm, self.scale = noise, bad_at, bad_mm, scale
        self.calls = 0

    def measure_tool(self) -> np.ndarray:
        M = getattr(self.robot, "true_pose", self.robot.pose)() @ self.X
        if self.noise[0] > 0.0:
            rv = self.rng.normal(0.0, math.radians(self.noise[1]), 3)
            M = M @ tf.pose_from_rotvec(rv, self.rng.normal(0.0, self.noise[0], 3))
        M = M.copy()
        if self.calls == self.bad_at:
            M[:3, 3] += self.bad_mm * tf.unit_vector(self.rng.normal(size=3))
        M[:3, 3] *= self.scale
        self.calls += 1
        return M


class _LongRobot(IdealRobot):
    """An ideal robot whose executed translations are the commanded ones scaled by ``scale``
    along the base axes (a number or one per axis): its model's lengths are off."""

    def __init__(self, B0: np.ndarray, scale: float | tuple[float, float, float]) -> None:
        super().__init__(B0)
        self.scale = np.asarray(scale, dtype=np.float64)
        self.true = np.array(B0, dtype=np.float64)

    def move(self, T_base_tcp: np.ndarray) -> None:
        before = self.pose()
        super().move(T_base_tcp)
        true = np.array(T_base_tcp, dtype=np.float64)
        true[:3, 3] = self.true[:3, 3] + self.scale * (T_base_tcp[:3, 3] - before[:3, 3])
        self.true = true

    def true_pose(self) -> np.ndarray:
        return self.true.copy()


class _Trial:
    """What a test needs of one loop run: the result, the true X, the corrector and the index
    of the bad frame (None without)."""

    def __init__(
        self, result: LoopResult, X: np.ndarray, c: RefineCorrector, bad_at: int | None
    ) -> None:
        self.result, self.X, self.c, self.bad_at = result, X, c, bad_at

    @property
    def refined(self) -> RefinedCalibration:
        assert self.result.refined is not None
        return self.result.refined

    def error(self) -> tuple[np.ndarray, np.ndarray]:
        """The refined X's error: rotation vector (rad) and translation (mm), TCP axes."""
        Xe = self.refined.T_tcp_tool
        d = Rotation.from_matrix(self.X[:3, :3] @ Xe[:3, :3].T).as_rotvec()
        return d, self.X[:3, 3] - Xe[:3, 3]

    def covered(self) -> bool:
        """|error| ≤ 3 sd about/along every TCP axis."""
        d, t = self.error()
        return bool(np.all(np.abs(d) <= 3 * self.refined.sd_rad)) and bool(
            np.all(np.abs(t) <= 3 * self.refined.sd_mm)
        )

    def spoiled_pair_kept(self) -> bool:
        """Whether a pair that uses the bad frame is in the final estimate (the window
        remembers every pair of these short runs)."""
        assert self.bad_at is not None
        c, j = self.c, self.bad_at
        w, seen = c.opt.window, int(c.seen[0])
        assert seen <= w
        kept = j >= 1 and bool(c.kept[0, j % w])
        if j + 1 < seen:
            kept |= bool(c.kept[0, (j + 1) % w]) and not bool(c.skip[0, (j + 1) % w])
        if j + 2 < seen:
            kept |= bool(c.kept[0, (j + 2) % w]) and bool(c.skip[0, (j + 2) % w])
        return kept


def _loop_trial(
    seed: int,
    bad_mm: float = 0.0,
    noise: tuple[float, float] = (0.0, 0.0),
    scale: float = 1.0,
    robot_scale: float | tuple[float, float, float] = 1.0,
    min_error_deg: float = 0.0,
    rule: StopRule | None = None,
) -> _Trial:
    """One random trial of the ideal model through the single-trial loop: a random true X, a
    calibration 0-175° / 0-50 mm off, a start 0-60° / 0-150 mm off the target."""
    rng = np.random.default_rng(seed)
    X = _poses(rng, 1, math.radians(40.0), 120.0)[0]
    N = _poses(rng, 1, math.radians(175.0 - min_error_deg), 50.0)[0]
    if min_error_deg:  # at least min_error_deg: the paper's loop cannot converge from there
        rv = Rotation.from_matrix(N[:3, :3]).as_rotvec()
        n = float(np.linalg.norm(rv))
        N = tf.pose_from_rotvec(rv / max(n, 1e-12) * (n + math.radians(min_error_deg)), N[:3, 3])
    B0 = tf.pose_from_rotvec(
        rng.normal(0.0, 0.3, 3), rng.normal(0.0, 200.0, 3) + np.array([500.0, 0.0, 300.0])
    )
    Tg = B0 @ X @ _poses(rng, 1, math.radians(60.0), 150.0)[0]
    Tg[:3, 3] *= scale  # the target as the same tracker measures it
    robot = IdealRobot(B0) if np.all(np.equal(robot_scale, 1.0)) else _LongRobot(B0, robot_scale)
    bad_at = int(rng.integers(0, 4)) if bad_mm else None
    tracker = _Tracker(robot, X, rng, noise, bad_at, bad_mm, scale)
    opts = RefineOptions(noise_mm=noise[0], noise_deg=noise[1]) if noise[0] else RefineOptions()
    made: list[RefineCorrector] = []
    strategy = _Capture(refine=opts, made=made)
    # the loop passes no initial rotation to the stop rule until it does: a lenient factor keeps
    # these trials about the refinement, not the divergence rule
    rule = rule or StopRule(divergence_factor=1e6)
    result = TargetingLoop(X @ tf.inverse(N), rule, strategy=strategy).run(robot, tracker, Tg)
    return _Trial(result, X, made[0], bad_at)


class _Capture(Strategy):
    """The ``refine`` strategy that hands the test its corrector."""

    made: list[RefineCorrector]

    def __init__(self, refine: RefineOptions, made: list[RefineCorrector]) -> None:
        super().__init__("refine", refine=refine)
        object.__setattr__(self, "made", made)

    def corrector(self, T_tcp_tool_est: Any) -> Any:
        c = super().corrector(T_tcp_tool_est)
        assert isinstance(c, RefineCorrector)
        self.made.append(c)
        return c


@pytest.mark.parametrize(("bad_mm", "kept_at_most"), [(5.0, 0.2), (20.0, 0.08)])
def test_a_bad_frame_costs_a_few_moves_and_stays_out_of_the_calibration(
    bad_mm: float, kept_at_most: float
) -> None:
    """One measurement off by 5 or 20 mm (among the first four): every trial converges, at most
    four moves later than without it; the pairs it spoils are refused or left out of the final
    estimate (where the run leaves enough measurements to tell: three measurements and a
    converged fourth that the loop does not learn from cannot), and the refined X is as good as
    without it."""
    n = 60
    extra, kept, err_with, err_without, covered = [], [], [], [], []
    for seed in range(n):
        clean = _loop_trial(seed)
        bad = _loop_trial(seed, bad_mm=bad_mm)
        assert clean.result.converged and bad.result.converged, seed
        extra.append(bad.result.iterations - clean.result.iterations)
        kept.append(bad.spoiled_pair_kept())
        err_with.append(np.linalg.norm(bad.error()[1]))
        err_without.append(np.linalg.norm(clean.error()[1]))
        covered.append(bad.covered())
    assert max(extra) <= 4
    assert np.mean(kept) <= kept_at_most
    assert np.median(err_with) <= max(2.0 * np.median(err_without), 0.5)
    assert np.mean(covered) >= 0.9


def test_the_measurement_a_run_stops_on_lets_the_final_refit_tell() -> None:
    """Three measurements with the bad one in the middle cannot tell which is bad; the loop
    gives the one it converged on to ``observe`` before the final refit, which adds the pair
    that can: the spoiled pair stays in the calibration of at most 8 % of the runs (15 % when
    the refit did without it)."""
    kept = []
    for seed in range(60):
        t = _loop_trial(seed, bad_mm=5.0)
        assert t.result.converged
        kept.append(t.spoiled_pair_kept())
    assert np.mean(kept) <= 0.08


@pytest.mark.parametrize(
    ("label", "kwargs"),
    [
        ("no noise", {}),
        ("0.1 mm / 0.05° noise", {"noise": (0.1, 0.05)}),
        ("one 5 mm outlier", {"bad_mm": 5.0}),
    ],
)
def test_the_uncertainty_covers_the_error(label: str, kwargs: dict[str, Any]) -> None:
    """|error of the refined X| ≤ 3 sd about and along every TCP axis in ≥ 90 % of the
    converged trials (the tolerance on the rotation is 0.2° where the measurements are noisy:
    with 0.05° noise per axis the paper's 0.05° is met by chance only)."""
    rule = StopRule(tol_deg=0.2, divergence_factor=1e6) if "noise" in kwargs else None
    trials = [_loop_trial(seed, rule=rule, **kwargs) for seed in range(100)]
    done = [t for t in trials if t.result.converged]
    assert len(done) >= 95, label
    assert np.mean([t.covered() for t in done]) >= 0.9, label


def test_the_refined_calibration_file_block() -> None:
    t = _loop_trial(3)
    d = t.refined.as_dict()
    for key in ("T_tcp_tool", "sd_deg", "sd_mm", "pairs", "rejected", "fallbacks"):
        assert key in d
    cov = np.array(d["covariance"])
    assert cov.shape == (6, 6) and np.all(np.isfinite(cov))
    np.testing.assert_allclose(np.sqrt(np.diag(cov)[:3]), d["sd_deg"], rtol=1e-9)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)[3:]), d["sd_mm"], rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert d["outliers"] == 0 and "model_error" not in d
    json.dumps(d, allow_nan=False)


def test_memory_does_not_grow_with_the_moves() -> None:
    """A trial that runs a hundred moves holds the same arrays as one that runs three: the
    sums and a window of ``window`` measurements."""
    rule = StopRule(tol_mm=0.01, tol_deg=0.001, max_iterations=30, divergence_factor=1e6)
    t = _loop_trial(5, noise=(0.1, 0.05), rule=rule)  # thresholds under the noise: 30 moves
    c = t.c
    assert t.result.stop_reason == Decision.MAX_ITERATIONS and c.seen[0] > c.opt.window
    assert c.meas.shape == (1, c.opt.window, 12) and c.stats.shape == (1, 104)
    assert c.bad_ends.shape == (1, c.opt.window, 2)


# --- model errors ------------------------------------------------------------------------------


@pytest.mark.parametrize("scale", [1.1, 0.9])
def test_a_tracker_scale_is_said_in_the_single_trial_loop(scale: float) -> None:
    """Calibration errors of 60-175°, where the paper's loop cannot converge, and a tracker
    that measures lengths 10 % long (short): no trial runs away any more; each converges
    (the loop still contracts in the tracker's own units) or stops as ``model_mismatch``,
    saying how the lengths differ, within eight moves."""
    stops, moves, messages = [], [], []
    for seed in range(40):
        t = _loop_trial(seed, min_error_deg=60.0, scale=scale)
        stops.append(t.result.stop_reason)
        moves.append(t.result.iterations)
        if t.result.stop_reason == Decision.MODEL_MISMATCH:
            assert t.c.model_error[0]
            messages.append(t.c.model_error_message(0))
        assert t.result.stop_reason in (Decision.CONVERGED, Decision.MODEL_MISMATCH), seed
    assert max(moves) <= 8
    assert len(messages) >= 10
    assert all("do not match the commanded ones" in m for m in messages)
    words = "longer than commanded" if scale > 1 else "shorter than commanded"
    assert sum(words in m for m in messages) >= len(messages) // 2, messages[:3]


def test_a_robot_model_error_is_said_in_the_single_trial_loop() -> None:
    """A twin arm whose link lengths are 6 % longer than its controller's model, one trial at
    a time through the loop: trials stop as ``model_mismatch`` (or converge, or leave the
    arm's reach), none diverges or runs to the cap."""
    trials = _twin(30, seed=11)
    scene = trials["scene"]
    dh = np.array(scene.robot.dh)
    dh[:, 0:2] *= 1.06
    arm = scene.robot.with_dh(dh, name="long")
    target_base = tf.compose(tf.inverse(scene.T_tracker_base), trials["T_tracker_target"])
    stops = []
    for i in range(30):
        rng = np.random.default_rng([11, i])
        robot = twin.TwinRobot(scene.robot, arm, scene.q_home, rng)
        try:
            robot.move(trials["T_base_tcp0"][i])
        except Unreachable:
            continue
        tracker = _Tracker(robot, scene.T_tcp_tool, rng)
        loop = TargetingLoop(trials["T_tcp_tool_est"][i], strategy=Strategy("refine", backtrack=3))
        res = loop.run(robot, tracker, target_base[i])
        stops.append(res.stop_reason)
        if res.stop_reason == Decision.MODEL_MISMATCH:
            assert "do not match the commanded ones" in res.message
    assert stops.count(Decision.MODEL_MISMATCH) >= 5
    assert Decision.DIVERGED not in stops and Decision.MAX_ITERATIONS not in stops


def test_good_noisy_data_raise_no_model_error() -> None:
    """No false alarm in 100 noisy trials of the ideal model (0.1 mm / 0.05° per measurement,
    the noise given to the refinement; 300 gave none either), nor in the twin trials below."""
    rule = StopRule(tol_deg=0.2, divergence_factor=1e6)
    for seed in range(100):
        t = _loop_trial(seed, noise=(0.1, 0.05), rule=rule)
        assert not t.c.model_error[0], (seed, t.c.model_error_message(0))
        assert t.result.stop_reason != Decision.MODEL_MISMATCH


def _twin(n: int, seed: int) -> dict[str, Any]:
    """Twin trials with the paper's kinematic errors (``paper_lwr4plus``), 100 frames per
    measurement, calibrations 0-170° / 0-30 mm off."""
    scene = build_scene()
    g = build_grid(
        preset("experiment").with_(preset="lab"),
        T_base_tcp_nominal=scene.T_base_tcp_home,
        T_tracker_target_nominal=scene.T_tracker_target,
        T_tcp_tool=scene.T_tcp_tool,
    )
    rng = np.random.default_rng(seed)
    pick = rng.choice(g.n, size=n, replace=False)
    N = _poses(rng, n, math.radians(170.0), 30.0)
    errors = twin.ACCURACY_PRESETS["paper_lwr4plus"]
    arm = twin.sample_true_robot(scene.robot, errors, np.random.default_rng([seed, 1]))
    return {
        "scene": scene,
        "true_dh": np.broadcast_to(arm.dh, (n, *arm.dh.shape)).copy(),
        "true_tool": np.broadcast_to(arm.T_flange_tcp, (n, 4, 4)),
        "T_base_tcp0": g.T_base_tcp0[pick],
        "T_tracker_target": g.T_tracker_target[pick],
        "T_tcp_tool_est": tf.compose(tf.inverse(N), scene.T_tcp_tool),
        "repeat_sigma_mm": errors.repeat_sigma_mm,
        "repeat_sigma_deg": errors.repeat_sigma_deg,
        "frames": 100,
    }


def _run_twin(trials: dict[str, Any], seed: int = 5) -> TwinBatchResult:
    return run_twin_batch(
        rng=np.random.default_rng(seed), strategy=Strategy("refine", backtrack=3), **trials
    )


class _ScaledScene(LabScene):
    """The lab scene seen by a tracker whose lengths are 10 % long."""

    def true_T_tracker_tool(self, T_base_tcp_true: np.ndarray) -> np.ndarray:
        M = np.array(super().true_T_tracker_tool(T_base_tcp_true))
        M[..., :3, 3] *= 1.1
        return M


def test_the_twin_engine_stops_on_a_model_error_and_not_on_good_data() -> None:
    """Batched: good twins (the paper's kinematic errors) raise no model error in 300 trials;
    an arm whose link lengths are 6 % long, or a tracker that measures 10 % long, stops trials
    as ``model_mismatch``, none runs away."""
    trials = _twin(300, seed=4)
    good = _run_twin(trials)
    assert not np.any(good.stop == Decision.MODEL_MISMATCH)
    assert good.corrector is not None and not good.corrector.model_error.any()
    sub = {
        k: (v[:80] if isinstance(v, np.ndarray) and v.shape[:1] == (300,) else v)
        for k, v in trials.items()
    }
    long_arm = dict(sub)
    long_arm["true_dh"] = sub["true_dh"].copy()
    long_arm["true_dh"][..., 0:2] *= 1.06
    scene = trials["scene"]
    assert isinstance(scene, LabScene)
    scaled = dict(sub)
    scaled["scene"] = _ScaledScene(**{f.name: getattr(scene, f.name) for f in fields(scene)})
    scaled["T_tracker_target"] = sub["T_tracker_target"].copy()
    scaled["T_tracker_target"][:, :3, 3] *= 1.1
    for label, t in (("arm 6 % long", long_arm), ("tracker 10 % long", scaled)):
        res = _run_twin(t)
        flagged = res.stop == Decision.MODEL_MISMATCH
        assert flagged.sum() >= 10, label
        assert not np.any(np.isin(res.stop, [Decision.DIVERGED, Decision.MAX_ITERATIONS])), label
        assert res.corrector is not None
        i = int(np.flatnonzero(flagged)[0])
        assert "do not match the commanded ones" in res.corrector.model_error_message(i)
        assert np.all(res.iterations[flagged] <= 8)
