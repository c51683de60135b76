"""Kinematics of the KUKA arms: FK and Jacobian against Pinocchio and finite differences, and
the controller-style IK (round trips, warm starts, redundancy, limits, unreachable poses)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from trackloop.errors import InputError, NotRigidError, Unreachable
from trackloop.geometry import transforms as tf
from trackloop.models import kinematics as kin
from trackloop.models.kinematics import (
    ROBOTS,
    DHRobot,
    IKOptions,
    IKStatus,
    fk,
    fk_dh,
    fk_frames,
    ik,
    ik_batch,
    jacobian,
    kuka_iiwa7,
    kuka_iiwa14,
    kuka_lwr4plus,
    straight_tool,
)

pin = pytest.importorskip("pinocchio")

Array = NDArray[np.float64]

#: A tool with a rotation and an off-axis offset, so the tool transform is exercised fully.
BENT_TOOL = tf.pose_from_rotvec([0.1, -0.2, 0.3], [5.0, -3.0, 120.0])


def assert_pose_close(T_a: Array, T_b: Array, atol_mm: float, atol_rad: float) -> None:
    """Poses (..., 4, 4) agree: translation distance and rotation angle compared separately."""
    d_mm = np.linalg.norm(T_a[..., :3, 3] - T_b[..., :3, 3], axis=-1)
    d_rad = tf.rotation_angle(np.swapaxes(T_a[..., :3, :3], -1, -2) @ T_b[..., :3, :3])
    assert np.max(d_mm) <= atol_mm, f"translation differs by {np.max(d_mm):.3g} mm"
    assert np.max(d_rad) <= atol_rad, f"rotation differs by {np.max(d_rad):.3g} rad"


def random_q(robot: DHRobot, rng: np.random.Generator, n: int, frac: float = 1.0) -> Array:
    """Joints uniform within ``frac`` of each joint's range (centred)."""
    mid = 0.5 * (robot.q_lower_rad + robot.q_upper_rad)
    half = 0.5 * (robot.q_upper_rad - robot.q_lower_rad)
    return np.asarray(mid + frac * half * rng.uniform(-1.0, 1.0, size=(n, robot.n_joints)))


def robots_with_tools() -> list[DHRobot]:
    out = []
    for robot in ROBOTS.values():
        out += [robot, robot.with_tool(straight_tool(100.0)), robot.with_tool(BENT_TOOL)]
    return out


ALL = robots_with_tools()
IDS = [f"{r.name}-{i % 3}" for i, r in enumerate(ALL)]


# --- the models -----------------------------------------------------------------------------


def test_registry_holds_the_public_parameters_in_mm() -> None:
    # facts.md, section Robots (metres there)
    assert set(ROBOTS) == {"lwr4plus", "iiwa14", "iiwa7"}
    np.testing.assert_array_equal(ROBOTS["lwr4plus"].d_mm, [310.5, 0, 400, 0, 390, 0, 78])
    np.testing.assert_array_equal(ROBOTS["iiwa14"].d_mm, [360, 0, 420, 0, 400, 0, 126])
    np.testing.assert_array_equal(ROBOTS["iiwa7"].d_mm, [340, 0, 400, 0, 400, 0, 126])
    for robot in ROBOTS.values():
        np.testing.assert_array_equal(robot.a_mm, np.zeros(7))
        np.testing.assert_allclose(robot.alpha_rad, np.array([1, -1, -1, 1, 1, -1, 0]) * np.pi / 2)
    np.testing.assert_allclose(
        np.degrees(ROBOTS["lwr4plus"].q_upper_rad), [170, 120, 170, 120, 170, 120, 170]
    )
    np.testing.assert_allclose(
        np.degrees(ROBOTS["iiwa14"].q_upper_rad), [170, 120, 170, 120, 170, 120, 175]
    )
    np.testing.assert_allclose(ROBOTS["iiwa7"].q_lower_rad, -ROBOTS["iiwa7"].q_upper_rad)


def test_robot_is_immutable_and_validated() -> None:
    robot = kuka_lwr4plus()
    with pytest.raises(dataclasses.FrozenInstanceError):
        robot.name = "other"  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        robot.d_mm[0] = 1.0
    with pytest.raises(InputError, match="expected 7 values"):
        dataclasses.replace(robot, d_mm=np.zeros(6))
    with pytest.raises(InputError, match="q_lower_rad < q_upper_rad"):
        dataclasses.replace(robot, q_lower_rad=robot.q_upper_rad)
    with pytest.raises(NotRigidError):
        robot.with_tool(2.0 * np.eye(4))
    with pytest.raises(InputError, match="positive qd_max"):
        dataclasses.replace(robot, qd_max_rad_s=np.zeros(7))


def test_zero_position_is_the_arm_straight_up() -> None:
    # Known answer: at q = 0 the alpha sequence cancels (R = I) and every d adds along base z.
    for robot in ROBOTS.values():
        T = fk(robot.with_tool(straight_tool(100.0)), np.zeros(7))
        expected = tf.make_pose(np.eye(3), [0.0, 0.0, robot.d_mm.sum() + 100.0])
        np.testing.assert_allclose(T, expected, atol=1e-12)


# --- forward kinematics and Jacobian --------------------------------------------------------


def _pin_fk_jac(robot: DHRobot, q: Array) -> tuple[Array, Array]:
    model = kin.to_pinocchio(robot)
    data = model.createData()
    fid = model.getFrameId(kin.PIN_TCP_FRAME)
    Ts, Js = [], []
    for qi in q:
        pin.framesForwardKinematics(model, data, qi)
        T = np.array(data.oMf[fid].homogeneous)
        T[:3, 3] *= 1000.0
        J = np.array(pin.computeFrameJacobian(model, data, qi, fid, pin.LOCAL_WORLD_ALIGNED))
        J[:3] *= 1000.0
        Ts.append(T)
        Js.append(J)
    return np.array(Ts), np.array(Js)


@pytest.mark.parametrize("robot", ALL, ids=IDS)
def test_fk_and_jacobian_match_pinocchio(robot: DHRobot) -> None:
    rng = np.random.default_rng(11)
    q = random_q(robot, rng, 40)
    T_pin, J_pin = _pin_fk_jac(robot, q)
    T = fk(robot, q)
    J = jacobian(robot, q)
    # mm entries to 1e-9 mm, rotation entries to 1e-12
    np.testing.assert_allclose(T[:, :3, 3], T_pin[:, :3, 3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(T[:, :3, :3], T_pin[:, :3, :3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(J[:, :3], J_pin[:, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(J[:, 3:], J_pin[:, 3:], rtol=0, atol=1e-12)


def test_pinocchio_model_carries_limits_and_offsets() -> None:
    robot = dataclasses.replace(kuka_iiwa7(), theta_offset_rad=np.linspace(-0.3, 0.3, 7))
    model = kin.to_pinocchio(robot)
    np.testing.assert_array_equal(model.lowerPositionLimit, robot.q_lower_rad)
    np.testing.assert_array_equal(model.upperPositionLimit, robot.q_upper_rad)
    q = random_q(robot, np.random.default_rng(2), 5)
    T_pin, _ = _pin_fk_jac(robot, q)
    np.testing.assert_allclose(fk(robot, q), T_pin, atol=1e-9)


@pytest.mark.parametrize("robot", [*ALL[::3], ALL[2]], ids=[*IDS[::3], IDS[2]])
def test_jacobian_matches_finite_differences(robot: DHRobot) -> None:
    rng = np.random.default_rng(3)
    q = random_q(robot, rng, 10)
    J = jacobian(robot, q)
    h = 1e-6
    for k in range(7):
        dq = np.zeros(7)
        dq[k] = h
        T_plus, T_minus = fk(robot, q + dq), fk(robot, q - dq)
        v = (T_plus[:, :3, 3] - T_minus[:, :3, 3]) / (2 * h)
        R_rel = T_plus[:, :3, :3] @ np.swapaxes(T_minus[:, :3, :3], -1, -2)  # base frame
        w = Rotation.from_matrix(R_rel).as_rotvec() / (2 * h)
        np.testing.assert_allclose(J[:, :3, k], v, atol=1e-5)  # mm/rad, |J| ~ 1e3
        np.testing.assert_allclose(J[:, 3:, k], w, atol=1e-8)


def test_batched_fk_equals_a_loop_and_keeps_the_batch_shape() -> None:
    robot = kuka_lwr4plus(BENT_TOOL)
    q = random_q(robot, np.random.default_rng(4), 6).reshape(2, 3, 7)
    T = fk(robot, q)
    J = jacobian(robot, q)
    assert T.shape == (2, 3, 4, 4)
    assert J.shape == (2, 3, 6, 7)
    for idx in np.ndindex(2, 3):
        np.testing.assert_allclose(T[idx], fk(robot, q[idx]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(J[idx], jacobian(robot, q[idx]), rtol=0, atol=1e-12)
    assert fk(robot, np.zeros(7)).shape == (4, 4)


def test_fk_frames_chain_up_to_the_tcp() -> None:
    robot = kuka_iiwa14(BENT_TOOL)
    q = random_q(robot, np.random.default_rng(5), 4)
    frames = fk_frames(robot, q)
    assert frames.shape == (4, 9, 4, 4)
    np.testing.assert_array_equal(frames[:, 0], np.broadcast_to(np.eye(4), (4, 4, 4)))
    np.testing.assert_allclose(frames[:, -1], fk(robot, q), atol=1e-12)
    np.testing.assert_allclose(frames[:, 7] @ BENT_TOOL, frames[:, -1], atol=1e-9)
    assert np.all(tf.rigidity_error(frames) < 1e-12)


def test_fk_dh_with_one_table_per_trial_equals_separate_robots() -> None:
    nominal = kuka_lwr4plus(straight_tool(100.0))
    rng = np.random.default_rng(6)
    q = random_q(nominal, rng, 5)
    dh = nominal.dh + rng.normal(0.0, 0.01, size=(5, 7, 4))
    tools = nominal.T_flange_tcp @ tf.pose_from_rotvec(rng.normal(0, 0.01, (5, 3)), np.zeros(3))
    T = fk_dh(dh, tools, q)
    for i in range(5):
        robot_i = nominal.with_dh(dh[i]).with_tool(tools[i])
        np.testing.assert_allclose(T[i], fk(robot_i, q[i]), rtol=0, atol=1e-9)
    # one shared table broadcasts, and equals fk
    np.testing.assert_allclose(
        fk_dh(nominal.dh, nominal.T_flange_tcp, q), fk(nominal, q), atol=1e-9
    )
    with pytest.raises(InputError, match="dh"):
        fk_dh(np.zeros(4), np.eye(4), q)


def test_fk_rejects_bad_joints() -> None:
    robot = kuka_lwr4plus()
    with pytest.raises(InputError, match=r"\(\.\.\., 7\)"):
        fk(robot, np.zeros(6))
    with pytest.raises(InputError, match="finite"):
        fk(robot, np.full(7, np.nan))


@pytest.mark.parametrize("robot", list(ROBOTS.values()), ids=list(ROBOTS))
def test_shoulder_wrist_distance_depends_on_joint_4_only(robot: DHRobot) -> None:
    # The closed form behind the IK's reach pre-screen: |wrist - shoulder| from q4 alone, and
    # the wrist centre at a fixed point of the TCP frame.
    tooled = robot.with_tool(BENT_TOOL)
    sw = tooled._shoulder_wrist
    assert sw is not None
    q = random_q(tooled, np.random.default_rng(8), 20)
    frames = fk_frames(tooled, q)
    shoulder, wrist = frames[:, 1, :3, 3], frames[:, 5, :3, 3]
    np.testing.assert_allclose(shoulder, np.broadcast_to([0, 0, sw.d1], shoulder.shape), atol=1e-9)
    D2 = sw.d3**2 + sw.d5**2 + 2 * sw.d3 * sw.d5 * (sw.c0 + sw.c1 * np.cos(q[:, 3] + sw.off4))
    np.testing.assert_allclose(np.sum((wrist - shoulder) ** 2, axis=-1), D2, rtol=1e-12)
    T_tcp = frames[:, -1]
    np.testing.assert_allclose(T_tcp[:, :3, 3] + T_tcp[:, :3, :3] @ sw.w_tcp, wrist, atol=1e-9)
    assert kuka_lwr4plus()._shoulder_wrist is not None
    # an arm without the structure gets no closed form
    assert dataclasses.replace(robot, a_mm=np.full(7, 0.5))._shoulder_wrist is None


# --- inverse kinematics ---------------------------------------------------------------------

joint_fraction = st.lists(st.floats(-0.8, 0.8), min_size=7, max_size=7)
seed_offset_deg = st.lists(st.floats(-5.0, 5.0), min_size=7, max_size=7)


@pytest.mark.parametrize("name", list(ROBOTS))
@settings(max_examples=50, deadline=None)
@given(frac=joint_fraction, offset=seed_offset_deg)
def test_ik_round_trip_from_a_perturbed_seed(
    name: str, frac: list[float], offset: list[float]
) -> None:
    # Not on the workspace boundary: with the elbow stretched (q4 = 0) the solution itself is
    # singular and Newton converges only linearly there (the reach tests cover the boundary).
    assume(abs(frac[3]) > 0.01)
    robot = ROBOTS[name].with_tool(straight_tool(100.0))
    mid = 0.5 * (robot.q_lower_rad + robot.q_upper_rad)
    half = 0.5 * (robot.q_upper_rad - robot.q_lower_rad)
    q = mid + np.asarray(frac) * half  # within 80 % of each range
    seed = np.clip(q + np.radians(offset), robot.q_lower_rad, robot.q_upper_rad)
    T = fk(robot, q)
    q_ik = ik(robot, T, seed)
    assert_pose_close(fk(robot, q_ik), T, atol_mm=1e-6, atol_rad=1e-9 + 1e-12)
    assert robot.within_limits(q_ik)


def test_ik_batch_round_trip_many_configurations() -> None:
    # 3000 configurations per arm within 80 % of the range, seeds up to 5 deg away per joint
    for robot in ROBOTS.values():
        rng = np.random.default_rng(12)
        q = random_q(robot, rng, 3000, frac=0.8)
        seed = np.clip(
            q + np.radians(rng.uniform(-5, 5, q.shape)), robot.q_lower_rad, robot.q_upper_rad
        )
        T = fk(robot, q)
        res = ik_batch(robot, T, seed)
        assert res.ok.all(), [res.message(i) for i in np.flatnonzero(~res.ok)[:3]]
        assert_pose_close(fk(robot, res.q), T, atol_mm=1e-6, atol_rad=1e-9 + 1e-12)
        assert np.all(res.err_mm <= 1e-7) and np.all(res.err_rad <= 1e-9)
        assert np.all(robot.within_limits(res.q))


def work_region_moves(robot: DHRobot, n: int, rng: np.random.Generator) -> tuple[Array, Array]:
    """Seeds around a surgical work pose and targets a few mm / degrees away from them."""
    q = np.radians([0, 40, 0, -70, 0, 60, 0]) + np.radians(30) * rng.uniform(-1, 1, (n, 7))
    dT = tf.pose_from_rotvec(rng.normal(0, math.radians(1.5), (n, 3)), rng.normal(0, 2.0, (n, 3)))
    return q, fk(robot, q) @ dT


def test_warm_started_corrective_moves_converge_in_few_steps() -> None:
    robot = kuka_lwr4plus(straight_tool(100.0))
    q, T = work_region_moves(robot, 2000, np.random.default_rng(13))
    res = ik_batch(robot, T, q)
    assert res.ok.all()
    assert res.steps.max() <= 5
    assert np.median(res.steps) <= 3
    # the stop rule is on separate tolerances, both met
    assert np.all(res.err_mm <= 1e-7) and np.all(res.err_rad <= 1e-9)


def test_ik_from_the_solution_takes_no_step() -> None:
    robot = kuka_iiwa14(BENT_TOOL)
    q = random_q(robot, np.random.default_rng(14), 50, frac=0.8)
    res = ik_batch(robot, fk(robot, q), q)
    assert res.ok.all() and np.all(res.steps == 0)
    np.testing.assert_array_equal(res.q, q)


def test_batched_ik_equals_one_pose_at_a_time() -> None:
    robot = kuka_lwr4plus(straight_tool(100.0))
    q, T = work_region_moves(robot, 300, np.random.default_rng(15))  # the element-wise path
    res = ik_batch(robot, T, q)
    for i in range(0, 300, 25):
        single = ik_batch(robot, T[i : i + 1], q[i : i + 1])  # the small-batch path
        np.testing.assert_allclose(single.q[0], res.q[i], rtol=0, atol=1e-12)
        assert single.steps[0] == res.steps[i]
        np.testing.assert_allclose(ik(robot, T[i], q[i]), res.q[i], rtol=0, atol=1e-12)


def _self_motion_direction(robot: DHRobot, q: Array) -> Array:
    J = jacobian(robot, q)
    J[..., 3:, :] *= kin.LENGTH_SCALE_MM
    return np.asarray(np.linalg.svd(J)[2][..., -1, :])  # right singular vector of sigma_7 = 0


def test_redundancy_is_resolved_toward_the_seed() -> None:
    # The null-space pull makes the solution (locally) the one nearest the seed: the joint
    # displacement has no component along the self-motion at the solution, and it is never
    # farther from the seed than plain minimum-norm steps get.
    robot = kuka_lwr4plus(straight_tool(100.0))
    q, T = work_region_moves(robot, 500, np.random.default_rng(16))
    pulled = ik_batch(robot, T, q)
    plain = ik_batch(robot, T, q, options=IKOptions(null_space_gain=0.0))
    assert pulled.ok.all() and plain.ok.all()
    d_pulled = np.linalg.norm(pulled.q - q, axis=-1)
    d_plain = np.linalg.norm(plain.q - q, axis=-1)
    assert np.all(d_pulled <= d_plain + 1e-9)
    n = _self_motion_direction(robot, pulled.q)
    ratio = np.abs(np.einsum("ij,ij->i", n, pulled.q - q)) / d_pulled
    n_plain = _self_motion_direction(robot, plain.q)
    ratio_plain = np.abs(np.einsum("ij,ij->i", n_plain, plain.q - q)) / d_plain
    assert np.all(ratio <= 1e-4)  # stationary (the stop rule is on the pose, not on this)
    assert np.median(ratio_plain) > 100 * np.median(ratio)


def test_far_poses_are_out_of_reach() -> None:
    robot = kuka_lwr4plus(straight_tool(100.0))
    q0 = np.radians([0, 40, 0, -70, 0, 60, 0])
    T = fk(robot, q0)
    T_far = T.copy()
    T_far[:3, 3] = [2000.0, 0.0, 300.0]  # 2 m away
    T_edge = T.copy()  # just beyond the stretched wrist: the closed form decides it
    T_edge[:3, 3] *= 1.6
    res = ik_batch(robot, np.stack([T_far, T_edge, T]), np.stack([q0, q0, q0]))
    assert res.ok.tolist() == [False, False, True]
    assert res.status[:2].tolist() == [IKStatus.OUT_OF_REACH] * 2
    np.testing.assert_array_equal(res.q[:2], [q0, q0])  # never a wrong pose: the seed, unmoved
    with pytest.raises(Unreachable, match="out_of_reach"):
        ik(robot, T_far, q0)


def test_pose_needing_joint_4_beyond_its_limit_is_refused() -> None:
    robot = kuka_lwr4plus(straight_tool(100.0))
    q_beyond = np.radians([10, 30, -10, 125, 10, 40, 0])  # A4 limit is 120 deg
    q_seed = np.radians([10, 30, -10, 115, 10, 40, 0])
    T = fk(robot, q_beyond)
    res = ik_batch(robot, T[None], q_seed[None])
    assert not res.ok[0]
    assert res.status[0] == IKStatus.JOINT_LIMIT
    with pytest.raises(Unreachable, match="joint_limit"):
        ik(robot, T, q_seed)


def test_joint_limit_found_by_iterating_on_an_arm_without_closed_form() -> None:
    # a 0.5 mm link length breaks the spherical shoulder: no pre-screen, the clamping decides
    robot = dataclasses.replace(kuka_lwr4plus(straight_tool(100.0)), a_mm=np.full(7, 0.5))
    assert robot._shoulder_wrist is None
    q_beyond = np.radians([10, 30, -10, 125, 10, 40, 0])
    q_seed = np.radians([10, 30, -10, 115, 10, 40, 0])
    res = ik_batch(robot, fk(robot, q_beyond)[None], q_seed[None])
    assert not res.ok[0]
    assert res.status[0] == IKStatus.JOINT_LIMIT
    assert robot.within_limits(res.q[0])
    assert res.q[0, 3] == pytest.approx(robot.q_upper_rad[3])
    # and a reachable target on the same arm converges
    q_ok = np.radians([10, 30, -10, 100, 10, 40, 0])
    assert ik_batch(robot, fk(robot, q_ok)[None], q_seed[None]).ok[0]


def test_solution_pressed_against_a_limit_stays_inside() -> None:
    # targets whose nearest solution wants joint 1 past its limit: the others take over
    robot = kuka_iiwa14(straight_tool(100.0))
    rng = np.random.default_rng(17)
    q = random_q(robot, rng, 200, frac=0.8)
    q[:, 0] = robot.q_upper_rad[0] - np.radians(0.5)
    seed = q.copy()
    seed[:, 0] = robot.q_upper_rad[0]
    seed[:, 1:] += np.radians(rng.uniform(-3, 3, (200, 6)))
    seed = np.clip(seed, robot.q_lower_rad, robot.q_upper_rad)
    res = ik_batch(robot, fk(robot, q), seed)
    assert np.all(robot.within_limits(res.q))
    assert res.ok.mean() > 0.95
    assert_pose_close(fk(robot, res.q[res.ok]), fk(robot, q[res.ok]), 1e-6, 1e-9 + 1e-12)


def test_ik_input_errors_name_the_input() -> None:
    robot = kuka_lwr4plus()
    T = fk(robot, np.zeros(7))
    with pytest.raises(InputError, match="T_base_tcp"):
        ik_batch(robot, T, np.zeros((1, 7)))
    with pytest.raises(InputError, match="q_seed"):
        ik_batch(robot, T[None], np.zeros((2, 7)))
    with pytest.raises(InputError, match="within the limits"):
        ik_batch(robot, T[None], np.full((1, 7), 3.0))
    with pytest.raises(InputError, match="tol_mm"):
        IKOptions(tol_mm=0.0)
    with pytest.raises(InputError, match="null_space_gain"):
        IKOptions(null_space_gain=2.0)


def test_pinocchio_baseline_runs_the_same_method() -> None:
    robot = kuka_lwr4plus(straight_tool(100.0))
    model = kin.to_pinocchio(robot)
    data = model.createData()
    q, T = work_region_moves(robot, 12, np.random.default_rng(18))
    res = ik_batch(robot, T, q)
    for i in range(12):
        q_pin, ok, status = kin.ik_single_pinocchio(model, data, T[i], q[i])
        assert ok and status == IKStatus.CONVERGED
        np.testing.assert_allclose(q_pin, res.q[i], rtol=0, atol=1e-10)
    T_far = T[0].copy()
    T_far[:3, 3] = [2000.0, 0.0, 0.0]
    _, ok, status = kin.ik_single_pinocchio(model, data, T_far, q[0])
    assert not ok and status != IKStatus.CONVERGED
