"""Targeting strategies: the paper's loop behind the corrector interface, per-move limits,
backtracking, and online calibration refinement (its estimate, guards and the twin figures)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trackloop.errors import InputError, Unreachable
from trackloop.geometry import transforms as tf
from trackloop.models import robot_twin as twin
from trackloop.models.lab import build_scene
from trackloop.models.paper import IdealRobot, RigidTracker
from trackloop.studies.config import preset
from trackloop.studies.engine import run_batch
from trackloop.studies.grid import TrialSpec, build_grid, trial_poses
from trackloop.studies.lab_engine import TwinBatchResult, run_twin_batch
from trackloop.targeting import law
from trackloop.targeting.loop import TargetingLoop
from trackloop.targeting.stopping import Decision, StopRule
from trackloop.targeting.strategies import (
    RefineCorrector,
    StepLimit,
    Strategy,
    check_strategy,
    clip_moves,
)


def _random_pose(rng: np.random.Generator, max_angle: float, max_mm: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return tf.pose_from_rotvec(axis * rng.uniform(0, max_angle), rng.uniform(-1, 1, 3) * max_mm)


# --- the spec ---------------------------------------------------------------------------


def test_parse_names_and_gain() -> None:
    assert Strategy.parse("paper:0.5").gain == 0.5
    assert Strategy.parse(" refine ").name == "refine"
    assert Strategy.parse("paper:0.5").label == "paper k=0.5"
    assert check_strategy("adaptive").name == "adaptive"
    assert Strategy().is_plain_paper
    assert not Strategy(backtrack=1).is_plain_paper
    assert not Strategy(step=StepLimit(max_mm=5)).is_plain_paper


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("newton", "expected one of paper, adaptive, refine"),
        ("paper:fast", "NAME or NAME:GAIN"),
        ("paper:2.5", "gain"),
    ],
)
def test_parse_refuses_with_a_message(text: str, words: str) -> None:
    with pytest.raises(InputError, match=words):
        Strategy.parse(text)


def test_options_are_checked() -> None:
    with pytest.raises(InputError, match="backtrack"):
        Strategy(backtrack=-1)
    with pytest.raises(InputError, match="max_mm"):
        StepLimit(max_mm=0)
    with pytest.raises(InputError, match="strategy"):
        check_strategy(3)


@settings(max_examples=40, deadline=None)
@given(st.floats(0.5, 50.0), st.floats(0.5, 60.0), st.integers(0, 2**31 - 1))
def test_clip_keeps_moves_within_the_limits(max_mm: float, max_deg: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    C = np.stack([_random_pose(rng, 2.0, 100.0) for _ in range(8)])
    out = clip_moves(C, StepLimit(max_mm, max_deg))
    assert np.all(tf.translation_norm(out) <= max_mm + 1e-9)
    assert np.all(tf.rotation_angle_deg(out) <= max_deg + 1e-9)
    # a move within the limits is untouched; a clipped one keeps its direction
    small = (tf.translation_norm(C) <= max_mm) & (tf.rotation_angle_deg(C) <= max_deg)
    assert np.allclose(out[small], C[small])
    t_in, t_out = C[:, :3, 3], out[:, :3, 3]
    cos = np.einsum("ki,ki->k", t_in, t_out) / (
        np.linalg.norm(t_in, axis=1) * np.linalg.norm(t_out, axis=1)
    )
    assert np.allclose(cos, 1.0)


def test_paper_corrector_is_the_law() -> None:
    rng = np.random.default_rng(3)
    X = np.stack([_random_pose(rng, 1.0, 50.0) for _ in range(5)])
    R = np.stack([_random_pose(rng, 1.0, 50.0) for _ in range(5)])
    c = Strategy("paper", gain=0.7).corrector(X)
    got = c.correct(np.arange(5), np.zeros((5, 4, 4)), np.zeros((5, 4, 4)), R, 0)
    assert np.allclose(got, law.correction(X, R, 0.7), atol=1e-12)
    assert c.uncertainty() is None


# --- the refinement's estimate -----------------------------------------------------------


def _feed(c: RefineCorrector, X_true: np.ndarray, motions: list[np.ndarray]) -> None:
    """Walk the robot through ``motions`` (TCP frame) and show the corrector each pose."""
    B = np.eye(4)
    R = np.eye(4)[None]
    for k, C in enumerate([np.eye(4), *motions]):
        B = B @ C
        c.correct(np.array([0]), B[None], (B @ X_true)[None], R, k)


def test_two_translations_give_the_rotation_of_x() -> None:
    """A = X⁻¹ C X: pure translations alone fix R_X (the issue's 'even a pure translation
    tells the rotation of X'); the translation of X is left at its prior."""
    rng = np.random.default_rng(7)
    X_true = _random_pose(rng, 3.0, 80.0)
    X_est = tf.compose(X_true, tf.pose_from_rotvec([0.0, 2.5, 0.0], [20.0, 0.0, 0.0]))  # 143°
    c = Strategy("refine").corrector(X_est)
    assert isinstance(c, RefineCorrector)
    moves = [tf.make_pose(np.eye(3), [30.0, 0, 0]), tf.make_pose(np.eye(3), [0, -20.0, 10.0])]
    _feed(c, X_true, moves)
    err = tf.compose(tf.inverse(c.X[0]), X_true)
    assert c.updates[0] == 2
    # from 143° off to a fraction of a degree: what is left is the pull of the prior against
    # data weighted with the 1 % relative accuracy of a robot move
    assert math.degrees(float(tf.rotation_angle(err))) < 0.3


def test_general_motions_recover_x_and_the_uncertainty_shrinks() -> None:
    rng = np.random.default_rng(11)
    X_true = _random_pose(rng, 3.0, 80.0)
    X_est = tf.compose(X_true, _random_pose(rng, 3.0, 40.0))
    c = Strategy("refine").corrector(X_est)
    assert isinstance(c, RefineCorrector)
    sd0 = c.uncertainty()
    _feed(c, X_true, [_random_pose(rng, 0.5, 40.0) for _ in range(4)])
    err = tf.compose(tf.inverse(c.X[0]), X_true)
    assert math.degrees(float(tf.rotation_angle(err))) < 0.3
    assert float(tf.translation_norm(err)) < 1.0
    sd = c.uncertainty()
    assert np.all(sd[0] < sd0[0] / 10) and np.all(sd[1] < sd0[1] / 3)


def test_tiny_motions_carry_no_information() -> None:
    X_true = np.eye(4)
    X_est = tf.pose_from_rotvec([0.5, 0, 0], [0, 0, 0])
    c = Strategy("refine").corrector(X_est)
    assert isinstance(c, RefineCorrector)
    _feed(c, X_true, [tf.make_pose(np.eye(3), [0.2, 0, 0])])  # 0.2 mm < 10 x sqrt(2) x 0.05
    assert c.updates[0] == 0 and np.allclose(c.X[0], X_est)


def test_an_inconsistent_pair_is_rejected() -> None:
    """A measured motion whose rotation angle differs from the commanded one cannot be a
    conjugate of it: refused, the estimate unchanged."""
    X_est = tf.pose_from_rotvec([0.3, 0, 0], [0, 0, 0])
    c = Strategy("refine").corrector(X_est)
    assert isinstance(c, RefineCorrector)
    R = np.eye(4)[None]
    c.correct(np.array([0]), np.eye(4)[None], np.eye(4)[None], R, 0)
    B1 = tf.pose_from_rotvec([0.0, 0.0, 0.2], [10.0, 0, 0])
    M1 = tf.pose_from_rotvec([0.0, 0.0, 0.3], [10.0, 0, 0])  # 17° measured for 11° commanded
    c.correct(np.array([0]), B1[None], M1[None], R, 1)
    assert c.rejected[0] == 1 and c.updates[0] == 0 and np.allclose(c.X[0], X_est)


class _PlantedTracker:
    """The paper's noise-free tracker, except that the measurement after the first move is
    replaced: its motion from the first measurement is conjugated by a 90° turn, as if X were
    another transform. Alone, that pair is consistent; only what follows it shows it wrong."""

    def __init__(self, robot: IdealRobot) -> None:
        self.inner = RigidTracker(robot)
        self.calls = 0
        self.first: np.ndarray | None = None
        self.Q = tf.pose_from_rotvec([0.0, math.pi / 2, 0.0], [30.0, 0.0, 0.0])

    def measure_tool(self) -> np.ndarray:
        M = self.inner.measure_tool()
        self.calls += 1
        if self.calls == 1:
            self.first = M
        if self.calls == 2 and self.first is not None:
            A = tf.compose(tf.inverse(self.first), M)
            return tf.compose(self.first, tf.inverse(self.Q), A, self.Q)
        return M


def test_a_planted_bad_pair_falls_back_and_the_loop_still_converges() -> None:
    cfg = preset("simulation")
    B0, T, X_est = trial_poses(cfg, TrialSpec(n_theta_deg=40.0, t_rot_deg=20.0, t_trans_mm=30))
    robot = IdealRobot(B0)
    tracker = _PlantedTracker(robot)
    result = TargetingLoop(X_est, strategy="refine").run(robot, tracker, T)
    assert result.converged, result.stop_reason
    assert result.refined is not None
    # the planted frame spoils the pairs on both sides of it: they are refused, dropped as
    # outliers (the window's motions accuse that measurement) or undone by a fallback
    assert result.refined.fallbacks + result.refined.outliers >= 1
    assert result.refined.fallbacks + result.refined.rejected + result.refined.outliers >= 2
    # the estimate it ends with is the true X = I (within the modelled motion accuracy): the
    # planted pair was left out
    err = tf.compose(tf.inverse(result.refined.T_tcp_tool), np.eye(4))
    assert math.degrees(float(tf.rotation_angle(err))) < 0.5


# --- the single-trial loop and the engines agree -----------------------------------------


def test_loop_and_engine_run_the_same_refinement() -> None:
    cfg = preset("simulation")
    specs = [
        TrialSpec(n_theta_deg=a, b0_rot_deg=r, t_trans_mm=d)
        for a in (10.0, 55.0, 120.0, 170.0)
        for r, d in ((0.0, 50.0), (30.0, 0.0), (15.0, 80.0))
    ]
    poses = [trial_poses(cfg, s) for s in specs]
    B0, T, X = (np.stack(p) for p in zip(*poses, strict=True))
    batch = run_batch(B0, T, X, cfg.rule, strategy=Strategy("refine"))
    for i, (b, t, x) in enumerate(poses):
        robot = IdealRobot(b)
        one = TargetingLoop(x, cfg.rule, strategy="refine").run(robot, RigidTracker(robot), t)
        assert one.iterations == batch.iterations[i]
        assert one.stop_reason == batch.stop[i]
        assert one.refined is not None and batch.corrector is not None
        assert np.allclose(one.refined.T_tcp_tool, batch.corrector.X[i], atol=1e-9)


def test_refine_converges_on_the_whole_simulation_range_where_the_paper_fails() -> None:
    """Past 60° the paper's translation residual grows (2 sin(Nθ/2) > 1); refinement converges
    in three moves at any angle up to 170° on a sample of the grid's variations."""
    cfg = preset("simulation").with_(rule=StopRule(max_iterations=100))
    specs = [
        TrialSpec(n_theta_deg=a, b0_rot_deg=r, t_rot_deg=q, t_trans_mm=d)
        for a in np.arange(65.0, 171.0, 15.0)
        for r, q, d in ((0.0, 0.0, 60.0), (40.0, 0.0, 0.0), (0.0, 50.0, 0.0), (20.0, 20, 150.0))
    ]
    B0, T, X = (np.stack(p) for p in zip(*(trial_poses(cfg, s) for s in specs), strict=True))
    paper = run_batch(B0, T, X, cfg.rule)
    refine = run_batch(B0, T, X, cfg.rule, strategy=Strategy("refine"))
    assert not paper.converged.any()
    assert refine.converged.all()
    assert refine.iterations.max() <= 4


# --- the lab twin: noise, kinematic errors, line of sight ---------------------------------


def _twin_trials(n: int, max_deg: float, seed: int) -> dict[str, Any]:
    scene = build_scene()
    study = preset("experiment").with_(preset="lab")
    g = build_grid(
        study,
        T_base_tcp_nominal=scene.T_base_tcp_home,
        T_tracker_target_nominal=scene.T_tracker_target,
        T_tcp_tool=scene.T_tcp_tool,
    )
    rng = np.random.default_rng(seed)
    pick = rng.choice(g.n, size=n, replace=False)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1)[:, None]
    angle = rng.uniform(0.0, math.radians(max_deg), n)
    trans = rng.uniform(-1, 1, (n, 3)) * 30.0
    N = tf.pose_from_rotvec(axis * angle[:, None], trans)
    errors = twin.ACCURACY_PRESETS["paper_lwr4plus"]
    arm = twin.sample_true_robot(scene.robot, errors, np.random.default_rng([seed, 1]))
    return {
        "scene": scene,
        "true_dh": np.broadcast_to(arm.dh, (n, *arm.dh.shape)),
        "true_tool": np.broadcast_to(arm.T_flange_tcp, (n, 4, 4)),
        "T_base_tcp0": g.T_base_tcp0[pick],
        "T_tracker_target": g.T_tracker_target[pick],
        "T_tcp_tool_est": tf.compose(tf.inverse(N), scene.T_tcp_tool),
        "repeat_sigma_mm": errors.repeat_sigma_mm,
        "repeat_sigma_deg": errors.repeat_sigma_deg,
        "frames": 100,
        "angle": angle,
    }


def _run(trials: dict[str, Any], strategy: Strategy | None, seed: int = 5) -> TwinBatchResult:
    kw = {k: v for k, v in trials.items() if k != "angle"}
    return run_twin_batch(rng=np.random.default_rng(seed), strategy=strategy, **kw)


def test_refine_beats_the_paper_past_its_limit_under_noise() -> None:
    trials = _twin_trials(60, 170.0, seed=21)
    angle = np.degrees(trials["angle"])
    paper = _run(trials, None)
    refine = _run(trials, Strategy("refine", backtrack=3))
    far = angle > 70.0
    assert far.sum() >= 20
    assert paper.converged[far].mean() < 0.2
    seen = ~np.isin(refine.stop, [Decision.NO_MEASUREMENT, Decision.UNREACHABLE])
    assert refine.converged[seen].all()
    assert np.median(refine.iterations[refine.converged]) <= 4
    assert refine.iterations[refine.converged].max() <= 8
    # the final TRUE error is what the tracker noise allows, not what the threshold allows
    assert np.median(refine.true_mm[refine.converged]) < 0.3


def test_refine_never_ends_further_from_the_target_than_it_started() -> None:
    trials = _twin_trials(40, 170.0, seed=4)
    refine = _run(trials, Strategy("refine", backtrack=3))
    scene = trials["scene"]
    start = tf.translation_norm(
        tf.compose(
            tf.inverse(scene.true_T_tracker_tool(trials["T_base_tcp0"])),
            trials["T_tracker_target"],
        )
    )
    ended = ~np.isin(refine.stop, [Decision.NO_MEASUREMENT])
    assert np.all(refine.true_mm[ended] <= start[ended] + 1.0)


def test_literature_size_errors_cost_no_more_moves_than_the_paper() -> None:
    trials = _twin_trials(60, 1.7189, seed=8)  # up to 0.03 rad
    paper = _run(trials, None)
    refine = _run(trials, Strategy("refine"))
    assert paper.converged.all() and refine.converged.all()
    assert np.median(refine.iterations) <= np.median(paper.iterations)
    assert np.median(refine.true_mm) <= np.median(paper.true_mm) + 0.02


# --- backtracking on a refused move ------------------------------------------------------


class _ShortReachRobot(IdealRobot):
    """An ideal robot whose controller refuses any move longer than 40 mm."""

    def move(self, T_base_tcp: np.ndarray) -> None:
        step = tf.compose(tf.inverse(self.pose()), T_base_tcp)
        if float(tf.translation_norm(step)) > 40.0:
            raise Unreachable("beyond the reach of this test robot")
        super().move(T_base_tcp)


@pytest.mark.parametrize(("backtrack", "label"), [(0, "unreachable"), (2, "converged")])
def test_backtracking_retries_a_refused_move_shorter(backtrack: int, label: str) -> None:
    robot = _ShortReachRobot(np.eye(4))
    target = tf.make_pose(np.eye(3), [100.0, 0.0, 0.0])
    loop = TargetingLoop(np.eye(4), strategy=Strategy("paper", backtrack=backtrack))
    result = loop.run(robot, RigidTracker(robot), target)
    assert result.stop_reason.label == label


def test_a_tool_lost_from_view_is_found_again_by_a_shorter_move() -> None:
    """170°-off calibrations swing the DRF out of view on some first moves; with backtracking
    the twin redoes the lost move from where the tool was seen, half as long, and converges."""
    trials = _twin_trials(80, 170.0, seed=21)
    stop = _run(trials, Strategy("refine", backtrack=0))
    retry = _run(trials, Strategy("refine", backtrack=3))
    lost = stop.stop == Decision.NO_MEASUREMENT
    assert lost.sum() >= 2
    assert not np.any(retry.stop == Decision.NO_MEASUREMENT)
    assert retry.converged[lost].all()
    assert retry.iterations[retry.converged].max() <= 8


class _NarrowTracker(RigidTracker):
    """The paper's noise-free tracker with a view: the tool is not seen once it is more than
    40 mm from the origin of the tracker."""

    def measure_tool(self) -> np.ndarray | None:  # type: ignore[override]
        M = super().measure_tool()
        return None if float(tf.translation_norm(M)) > 40.0 else M


def test_the_loop_redoes_a_move_that_lost_the_tool_half_as_long() -> None:
    robot = IdealRobot(tf.make_pose(np.eye(3), [30.0, 0.0, 0.0]))
    target = np.eye(4)
    X_est = tf.pose_from_rotvec([0.0, 0.0, math.radians(120.0)], [0.0, 0.0, 0.0])
    lost = TargetingLoop(X_est, strategy="refine").run(robot, _NarrowTracker(robot), target)
    assert lost.stop_reason == Decision.NO_MEASUREMENT  # the first move swung it out of view
    robot = IdealRobot(tf.make_pose(np.eye(3), [30.0, 0.0, 0.0]))
    loop = TargetingLoop(X_est, strategy=Strategy("refine", backtrack=3))
    found = loop.run(robot, _NarrowTracker(robot), target)
    assert found.converged, found.stop_reason
    redo = [r for r in found.records if "half as long" in r.message]
    assert redo and redo[0].decision == Decision.MOVE and redo[0].T_tracker_tool is None
