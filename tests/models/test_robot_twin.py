"""The robot twin: true arms drawn around the nominal model, the Robot protocol, the batched
twin, and the accuracy preset tuned to the paper's open-loop accuracy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from trackloop.errors import InputError, Unreachable
from trackloop.geometry import transforms as tf
from trackloop.models.kinematics import IKStatus, fk, kuka_lwr4plus, straight_tool
from trackloop.models.robot_twin import (
    ACCURACY_PRESETS,
    PAPER_TARGET_Q_DEG,
    KinematicErrors,
    TwinRobot,
    TwinRobotBatch,
    measure_open_loop_accuracy,
    sample_true_parameters,
    sample_true_robot,
    survey_open_loop_accuracy,
)
from trackloop.targeting.protocols import Robot

Array = NDArray[np.float64]

NOMINAL = kuka_lwr4plus(straight_tool(100.0))
Q0 = np.radians(PAPER_TARGET_Q_DEG)
PAPER = ACCURACY_PRESETS["paper_lwr4plus"]
#: The paper's open-loop accuracy (Results): 15 trials reaching a fixed target.
PAPER_MEDIAN_MM, PAPER_MEDIAN_DEG = 1.18, 0.95


def nearby(T: Array, mm: float, deg: float, rng: np.random.Generator) -> Array:
    return np.asarray(
        T @ tf.pose_from_rotvec(rng.normal(0, math.radians(deg), 3), rng.normal(0, mm, 3))
    )


# --- error distributions ----------------------------------------------------------------------


def test_kinematic_errors_refuse_bad_sigmas() -> None:
    with pytest.raises(InputError, match="sigma_a_mm"):
        KinematicErrors(sigma_a_mm=-0.1)
    with pytest.raises(InputError, match="repeat_sigma_deg"):
        KinematicErrors(repeat_sigma_deg=math.nan)


def test_ideal_preset_draws_the_nominal_arm() -> None:
    true_robot = sample_true_robot(NOMINAL, ACCURACY_PRESETS["ideal"], np.random.default_rng(0))
    np.testing.assert_array_equal(true_robot.dh, NOMINAL.dh)
    np.testing.assert_allclose(true_robot.T_flange_tcp, NOMINAL.T_flange_tcp, atol=1e-15)
    assert true_robot.name == "lwr4plus-true"


def test_sampled_parameters_have_the_stated_sigmas() -> None:
    errors = KinematicErrors(
        sigma_theta_deg=0.05,
        sigma_a_mm=0.2,
        sigma_d_mm=0.3,
        sigma_alpha_deg=0.02,
        sigma_tool_mm=0.1,
        sigma_tool_deg=0.5,
    )
    dh, T_ft = sample_true_parameters(NOMINAL, errors, np.random.default_rng(1), 4000)
    dev = dh - NOMINAL.dh
    expected = [0.2, 0.3, math.radians(0.02), math.radians(0.05)]
    np.testing.assert_allclose(dev.std(axis=(0, 1)), expected, rtol=0.05)
    assert np.all(np.abs(dev.mean(axis=(0, 1))) < 0.05 * np.array(expected))
    T_err = np.linalg.inv(NOMINAL.T_flange_tcp) @ T_ft  # in the TCP frame
    np.testing.assert_allclose(T_err[:, :3, 3].std(axis=0), 0.1, rtol=0.06)
    # rotation angle of a 3-D Gaussian rotation vector: RMS = sqrt(3) sigma
    rms_deg = np.sqrt(np.mean(tf.rotation_angle_deg(T_err) ** 2))
    assert rms_deg == pytest.approx(math.sqrt(3) * 0.5, rel=0.05)


def test_sampling_is_reproducible_from_the_generator() -> None:
    a = sample_true_robot(NOMINAL, PAPER, np.random.default_rng(5))
    b = sample_true_robot(NOMINAL, PAPER, np.random.default_rng(5))
    np.testing.assert_array_equal(a.dh, b.dh)
    np.testing.assert_array_equal(a.T_flange_tcp, b.T_flange_tcp)


# --- one trial: the Robot protocol ------------------------------------------------------------


def test_twin_robot_is_a_robot_that_ends_at_its_true_pose() -> None:
    rng = np.random.default_rng(2)
    true_robot = sample_true_robot(NOMINAL, PAPER, rng)
    robot = TwinRobot(NOMINAL, true_robot, Q0, rng)
    assert isinstance(robot, Robot)
    T_cmd = nearby(robot.pose(), 3.0, 2.0, rng)
    robot.move(T_cmd)
    assert robot.moves == 1
    # the controller believes it is where it was sent (IK tolerance) ...
    T_belief = robot.pose()
    assert np.linalg.norm(T_belief[:3, 3] - T_cmd[:3, 3]) < 1e-6
    assert tf.rotation_angle(T_belief[:3, :3].T @ T_cmd[:3, :3]) < 1e-9 + 1e-12
    # ... and the arm is where the true kinematics of those joints puts it
    np.testing.assert_allclose(robot.true_pose(), fk(true_robot, robot.joints()), atol=1e-12)
    err_mm = np.linalg.norm(robot.true_pose()[:3, 3] - T_cmd[:3, 3])
    assert 0.05 < err_mm < 10.0


def test_unreachable_command_raises_before_moving() -> None:
    rng = np.random.default_rng(3)
    robot = TwinRobot.sample(NOMINAL, PAPER, Q0, rng)
    q_before, T_true_before = robot.joints(), robot.true_pose()
    T_far = robot.pose()
    T_far[:3, 3] = [2000.0, 0.0, 0.0]
    with pytest.raises(Unreachable, match="out_of_reach"):
        robot.move(T_far)
    np.testing.assert_array_equal(robot.joints(), q_before)
    np.testing.assert_array_equal(robot.true_pose(), T_true_before)
    assert robot.moves == 0
    with pytest.raises(InputError, match="within the limits"):
        TwinRobot(NOMINAL, NOMINAL, np.full(7, 3.0), rng)


def test_repeatability_scatters_each_move_by_its_sigma() -> None:
    rng = np.random.default_rng(4)
    robot = TwinRobot(NOMINAL, NOMINAL, Q0, rng, repeat_sigma_mm=0.05, repeat_sigma_deg=0.01)
    T_cmd = robot.pose()
    offsets_mm, angles_deg = [], []
    for _ in range(800):
        robot.move(T_cmd)  # same command: the joints do not change, only the scatter
        T_err = tf.inverse(T_cmd) @ robot.true_pose()
        offsets_mm.append(T_err[:3, 3])
        angles_deg.append(tf.rotation_angle_deg(T_err))
    np.testing.assert_allclose(np.std(offsets_mm, axis=0), 0.05, rtol=0.12)
    rms_deg = np.sqrt(np.mean(np.square(angles_deg)))
    assert rms_deg == pytest.approx(math.sqrt(3) * 0.01, rel=0.12)


# --- many trials ------------------------------------------------------------------------------


def test_batch_with_one_true_arm_per_trial_equals_single_twins() -> None:
    rng = np.random.default_rng(6)
    n = 6
    dh, T_ft = sample_true_parameters(NOMINAL, PAPER, rng, n)
    q0 = Q0 + np.radians(rng.uniform(-5, 5, (n, 7)))
    batch = TwinRobotBatch(NOMINAL, dh, q0, rng, true_T_flange_tcp=T_ft)
    singles = [
        TwinRobot(NOMINAL, NOMINAL.with_dh(dh[i]).with_tool(T_ft[i]), q0[i], rng) for i in range(n)
    ]
    np.testing.assert_allclose(
        batch.true_poses(), np.stack([s.true_pose() for s in singles]), atol=1e-9
    )
    for _ in range(3):
        T_cmd = np.stack([nearby(T, 2.0, 1.0, rng) for T in batch.poses()])
        T_true, ok = batch.command(T_cmd)
        assert ok.all()
        for i, s in enumerate(singles):
            s.move(T_cmd[i])
            np.testing.assert_allclose(T_true[i], s.true_pose(), atol=1e-9)
            np.testing.assert_allclose(batch.joints()[i], s.joints(), atol=1e-12)
    np.testing.assert_allclose(batch.poses(), fk(NOMINAL, batch.joints()), atol=1e-12)
    assert batch.moves.tolist() == [3] * n


def test_failed_and_inactive_trials_do_not_move() -> None:
    rng = np.random.default_rng(7)
    true_robot = sample_true_robot(NOMINAL, PAPER, rng)
    q0 = np.tile(Q0, (4, 1))
    batch = TwinRobotBatch(NOMINAL, true_robot, q0, rng, repeat_sigma_mm=0.03)
    before = batch.true_poses()
    T_cmd = np.stack([nearby(T, 2.0, 1.0, rng) for T in batch.poses()])
    T_cmd[1, :3, 3] = [2000.0, 0.0, 0.0]  # unreachable
    T_true, ok = batch.command(T_cmd, active=[True, True, True, False])
    assert ok.tolist() == [True, False, True, False]
    np.testing.assert_array_equal(T_true[[1, 3]], before[[1, 3]])
    np.testing.assert_array_equal(batch.joints()[[1, 3]], q0[[1, 3]])
    assert batch.last_ik is not None
    assert batch.last_ik.status.tolist() == [
        IKStatus.CONVERGED,
        IKStatus.OUT_OF_REACH,
        IKStatus.CONVERGED,
    ]
    assert batch.moves.tolist() == [1, 0, 1, 0]
    with pytest.raises(InputError, match=r"\(4, 4, 4\)"):
        batch.command(T_cmd[:3])


def test_repeatability_stream_does_not_depend_on_failures() -> None:
    def run(fail: bool) -> Array:
        rng = np.random.default_rng(8)
        batch = TwinRobotBatch(NOMINAL, NOMINAL, np.tile(Q0, (3, 1)), rng, repeat_sigma_mm=0.05)
        T_cmd = batch.poses()
        if fail:
            T_cmd[0, :3, 3] = [2000.0, 0.0, 0.0]
        batch.command(T_cmd)
        return batch.command(batch.poses())[0]

    np.testing.assert_array_equal(run(False)[1:], run(True)[1:])


# --- the accuracy protocol and the paper preset --------------------------------------------------


def test_a_perfect_arm_reaches_the_target_exactly() -> None:
    acc = measure_open_loop_accuracy(NOMINAL, NOMINAL, np.random.default_rng(9))
    assert acc.errors_mm.shape == (15,)
    assert acc.errors_mm.max() < 1e-6
    assert acc.errors_deg.max() < 1e-6


def test_one_arm_scatters_little_in_rotation_as_in_the_paper() -> None:
    # Structure of the paper's numbers: the rotation error is nearly the same in every trial,
    # the position error less so (a single arm's level depends on the arm drawn).
    rng = np.random.default_rng(10)
    acc = measure_open_loop_accuracy(
        NOMINAL,
        sample_true_robot(NOMINAL, PAPER, rng),
        rng,
        repeat_sigma_mm=PAPER.repeat_sigma_mm,
        repeat_sigma_deg=PAPER.repeat_sigma_deg,
    )
    assert acc.q1_mm <= acc.median_mm <= acc.q3_mm
    assert acc.q1_deg <= acc.median_deg <= acc.q3_deg
    assert acc.median_mm == pytest.approx(np.median(acc.errors_mm))
    rel_iqr_mm = (acc.q3_mm - acc.q1_mm) / acc.median_mm
    rel_iqr_deg = (acc.q3_deg - acc.q1_deg) / acc.median_deg
    assert rel_iqr_deg < 0.05 and rel_iqr_deg < rel_iqr_mm


def test_paper_preset_matches_the_paper_medians() -> None:
    # The typical arm of the preset (median over 100 arms of each arm's 15-trial median) is
    # within +-20 % of the paper's medians. Fixed seed.
    survey = survey_open_loop_accuracy(NOMINAL, PAPER, np.random.default_rng(2014), n_robots=100)
    assert survey.median_of_medians_mm == pytest.approx(PAPER_MEDIAN_MM, rel=0.2)
    assert survey.median_of_medians_deg == pytest.approx(PAPER_MEDIAN_DEG, rel=0.2)


def test_paper_preset_is_not_a_lucky_seed() -> None:
    # Ten independent surveys of 25 arms: the median of their medians of medians is within
    # +-10 % of the paper, and every survey within +-30 % (a 25-arm median has about 10 %
    # sampling spread). Single arms vary more: about one in nine is within +-20 % of the paper
    # on both medians, which is why the preset is checked on the typical arm.
    mm, deg = [], []
    for seed in range(10):
        s = survey_open_loop_accuracy(NOMINAL, PAPER, np.random.default_rng(seed), n_robots=25)
        mm.append(s.median_of_medians_mm / PAPER_MEDIAN_MM)
        deg.append(s.median_of_medians_deg / PAPER_MEDIAN_DEG)
    assert np.median(mm) == pytest.approx(1.0, abs=0.1)
    assert np.median(deg) == pytest.approx(1.0, abs=0.1)
    assert np.all(np.abs(np.array(mm) - 1.0) < 0.3)
    assert np.all(np.abs(np.array(deg) - 1.0) < 0.3)


def test_protocol_input_errors() -> None:
    rng = np.random.default_rng(11)
    with pytest.raises(InputError, match="n_trials"):
        measure_open_loop_accuracy(NOMINAL, NOMINAL, rng, n_trials=0)
    with pytest.raises(InputError, match="q_target"):
        measure_open_loop_accuracy(NOMINAL, NOMINAL, rng, q_target=np.full(7, 3.0))
    with pytest.raises(InputError, match="start_spread_deg"):
        survey_open_loop_accuracy(NOMINAL, PAPER, rng, n_robots=1, spread=3.0)
