"""The safety supervisor: no command outside a limit ever reaches the robot, whatever the
measurements and faults; each refusal is one message and an event; it never alters a command."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackloop.errors import InputError, NoMeasurement, RobotError, SafetyStop
from trackloop.geometry import transforms as tf
from trackloop.models import kinematics as kin
from trackloop.models.paper import IdealRobot, RigidTracker
from trackloop.targeting import Decision, StopRule, TargetingLoop
from trackloop.targeting.protocols import Measurement
from trackloop.targeting.supervisor import SafetyLimits, Supervisor

LIMITS = SafetyLimits(
    max_step_mm=4.0,
    max_step_deg=3.0,
    workspace_min_mm=(-30.0, -30.0, -30.0),
    workspace_max_mm=(30.0, 30.0, 30.0),
    divergence_moves=3,
    max_spread_mm=0.2,
    max_spread_deg=0.2,
    min_markers=3,
)


class RecordingRobot(IdealRobot):
    """The paper's robot, recording every command it receives; can fail on a given move."""

    def __init__(self, start: np.ndarray, fail_on: int | None = None) -> None:
        super().__init__(start)
        self.sent: list[tuple[np.ndarray, np.ndarray]] = []  # (pose before, command)
        self.fail_on = fail_on

    def move(self, T_base_tcp: Any) -> None:
        self.sent.append((self.pose(), np.array(T_base_tcp)))
        if self.fail_on is not None and len(self.sent) == self.fail_on:
            raise RobotError("no acknowledgement within 2 s")
        super().move(T_base_tcp)


FAULTS = ("none", "lost", "stale", "jump", "spread", "markers", "scaled", "nan")


class FaultyTracker(RigidTracker):
    """A rigid tracker whose k-th read suffers ``faults[k]`` (hypothesis draws the sequence)."""

    def __init__(self, robot: IdealRobot, faults: list[str], jump_mm: float) -> None:
        super().__init__(robot)
        self.faults, self.jump_mm, self.reads = faults, jump_mm, 0

    def measure(self) -> Measurement | None:
        fault = self.faults[self.reads] if self.reads < len(self.faults) else "none"
        self.reads += 1
        T = np.array(self.measure_tool())
        if fault == "lost":
            return None
        if fault == "stale":
            raise NoMeasurement("no new frame within 0.5 s")
        if fault == "jump":  # a marker swap: the tool seems far away
            T = T @ tf.make_pose(np.eye(3), [self.jump_mm, 0.0, 0.0])
        if fault == "scaled":
            T = 2.0 * T
        if fault == "nan":
            T[0, 3] = np.nan
        spread = 0.5 if fault == "spread" else 0.05
        markers = 2 if fault == "markers" else 4
        return Measurement(T, frames=10, spread_mm=spread, spread_deg=0.01, markers=markers)


def _assert_every_command_within_limits(robot: RecordingRobot, limits: SafetyLimits) -> None:
    for before, cmd in robot.sent:
        assert tf.rigidity_error(cmd) <= 1e-5
        assert np.linalg.norm(cmd[:3, 3] - before[:3, 3]) <= limits.max_step_mm + 1e-9
        assert tf.rotation_angle_deg(tf.compose(tf.inverse(before), cmd)) <= limits.max_step_deg
        assert limits.workspace_min_mm is not None and limits.workspace_max_mm is not None
        assert np.all(cmd[:3, 3] >= np.asarray(limits.workspace_min_mm))
        assert np.all(cmd[:3, 3] <= np.asarray(limits.workspace_max_mm))


@given(
    faults=st.lists(st.sampled_from(("none",) * 8 + FAULTS[1:]), max_size=12),
    n_deg=st.floats(0.0, 70.0),
    target_mm=st.tuples(*(st.floats(-2.5, 2.5) for _ in range(3))),
    target_deg=st.floats(0.0, 4.0),
    jump_mm=st.floats(5.0, 200.0),
    fail_on=st.one_of(st.none(), st.integers(1, 8)),
)
def test_no_command_outside_a_limit_is_ever_sent(
    faults: list[str],
    n_deg: float,
    target_mm: tuple[float, float, float],
    target_deg: float,
    jump_mm: float,
    fail_on: int | None,
) -> None:
    robot = RecordingRobot(np.eye(4), fail_on=fail_on)
    tracker = FaultyTracker(robot, faults, jump_mm)
    N = tf.make_pose(tf.rotation_about_axis([1.0, 2.0, 3.0], np.radians(n_deg)), [1.0, 0, 0])
    target = tf.pose_from_rotvec(np.radians([target_deg, 0.0, 0.0]), target_mm)
    sup = Supervisor(LIMITS)
    res = TargetingLoop(tf.inverse(N), StopRule(max_iterations=30)).run(
        robot, tracker, target, supervisor=sup
    )
    _assert_every_command_within_limits(robot, LIMITS)
    assert len(robot.sent) <= res.iterations + 1
    if res.stop_reason is Decision.SAFETY_STOP:
        assert sup.events and res.message.endswith(sup.events[-1].message)
        assert len(res.message.splitlines()) == 1
    # the supervisor refuses; it never alters: every command sent is the loop's own
    sent = [cmd for _, cmd in robot.sent]
    computed = [r.T_base_tcp_next for r in res.records if r.T_base_tcp_next is not None]
    for cmd in sent:
        assert any(c is not None and np.array_equal(cmd, c) for c in computed)


def test_seeded_scenarios_send_many_commands_all_within_limits():
    """The same property on 200 seeded scenarios, most of them moving the robot several times,
    so that the limits are checked against real commands (not only against early stops)."""
    rng = np.random.default_rng(7)
    total = 0
    for _ in range(200):
        robot = RecordingRobot(np.eye(4), fail_on=int(rng.integers(3, 12)))
        faults = list(rng.choice(("none",) * 60 + FAULTS[1:], size=12))
        tracker = FaultyTracker(robot, faults, float(rng.uniform(5, 200)))
        axis = rng.normal(size=3)
        N = tf.make_pose(tf.rotation_about_axis(axis, np.radians(rng.uniform(0, 70))), [0, 0, 0])
        target = tf.pose_from_rotvec(np.radians(rng.uniform(-3, 3, 3)), rng.uniform(-2.5, 2.5, 3))
        TargetingLoop(tf.inverse(N), StopRule(max_iterations=30)).run(
            robot, tracker, target, supervisor=Supervisor(LIMITS)
        )
        _assert_every_command_within_limits(robot, LIMITS)
        total += len(robot.sent)
    assert total >= 300, total  # 362 with this seed


def test_each_gate_has_its_own_message():
    robot = RecordingRobot(np.eye(4))
    far = tf.make_pose(np.eye(3), [20.0, 0.0, 0.0])
    res = TargetingLoop(np.eye(4)).run(
        robot, RigidTracker(robot), far, supervisor=Supervisor(LIMITS)
    )
    assert res.stop_reason is Decision.SAFETY_STOP and robot.sent == []
    assert "step limit" in res.message and "20 mm" in res.message
    assert res.records[-1].T_base_tcp_next is not None  # what was refused is logged

    sup = Supervisor(
        SafetyLimits(max_step_mm=50, workspace_min_mm=(0, 0, 0), workspace_max_mm=(10, 10, 10))
    )
    with pytest.raises(SafetyStop, match=r"workspace: .*outside the box"):
        sup.check_command(np.eye(4), tf.make_pose(np.eye(3), [15.0, 5.0, 5.0]), 0)
    with pytest.raises(SafetyStop, match="pose check"):
        sup.check_command(np.eye(4), 2 * np.eye(4), 0)
    with pytest.raises(SafetyStop, match="tracking quality: 2 markers"):
        Supervisor(LIMITS).check_measurement(Measurement(np.eye(4), markers=2), 0)
    with pytest.raises(SafetyStop, match=r"0\.5 mm RMS"):
        Supervisor(LIMITS).check_measurement(Measurement(np.eye(4), frames=5, spread_mm=0.5), 0)


def test_divergence_stops_after_k_growing_moves():
    sup = Supervisor(SafetyLimits(divergence_moves=3, divergence_min_growth_mm=0.05))
    for j, mm in enumerate([5.0, 4.0, 4.2, 4.5]):
        sup.observe_residual(mm, j)
    with pytest.raises(SafetyStop, match=r"divergence: .*4 -> 4\.2 -> 4\.5 -> 5"):
        sup.observe_residual(5.0, 4)
    assert [e.kind for e in sup.events] == ["divergence"]


def test_a_diverging_calibration_is_stopped_by_the_supervisor():
    """N = 90° about z: the translation residual grows by 2 sin(45°) = 1.41 per move."""
    robot = RecordingRobot(np.eye(4))
    N = tf.make_pose(tf.rotation_about_axis([0, 0, 1], np.radians(90.0)), [0, 0, 0])
    target = tf.make_pose(np.eye(3), [1.0, 0.0, 0.0])
    sup = Supervisor(SafetyLimits(max_step_mm=50.0, max_step_deg=10.0))
    res = TargetingLoop(tf.inverse(N)).run(robot, RigidTracker(robot), target, supervisor=sup)
    assert res.stop_reason is Decision.SAFETY_STOP and "divergence" in res.message
    assert len(robot.sent) == 3


def test_reachability_with_a_kinematic_model():
    model = kin.kuka_lwr4plus(kin.straight_tool(100.0))
    q = np.radians([0.0, -30.0, 0.0, 80.0, 0.0, -70.0, 0.0])
    B = kin.fk(model, q)
    sup = Supervisor(SafetyLimits(max_step_mm=50.0, max_step_deg=30.0), kinematics=model)
    sup.check_command(B, B @ tf.make_pose(np.eye(3), [0.0, 0.0, 2.0]), 0, q)
    with pytest.raises(SafetyStop, match="reports no joints"):
        sup.check_command(B, B, 0, None)
    # nearly stretched: 2 mm further out along the arm is beyond its reach
    q_out = np.radians([0.0, 10.0, 0.0, 5.0, 0.0, 5.0, 0.0])
    B_out = kin.fk(model, q_out)
    with pytest.raises(SafetyStop, match="reachability"):
        sup.check_command(B_out, B_out @ tf.make_pose(np.eye(3), [0.0, 0.0, 2.0]), 0, q_out)


def test_robot_errors_and_stale_tracking_end_the_run_with_their_own_reason():
    robot = RecordingRobot(np.eye(4), fail_on=1)
    target = tf.make_pose(np.eye(3), [2.0, 0.0, 0.0])
    res = TargetingLoop(np.eye(4)).run(robot, RigidTracker(robot), target)
    assert res.stop_reason is Decision.ROBOT_ERROR and "no acknowledgement" in res.message
    robot = RecordingRobot(np.eye(4))
    res = TargetingLoop(np.eye(4)).run(robot, FaultyTracker(robot, ["stale"], 0.0), target)
    assert res.stop_reason is Decision.NO_MEASUREMENT and "no new frame" in res.message
    assert robot.sent == []


def test_limits_are_validated():
    with pytest.raises(InputError, match="both corners"):
        SafetyLimits(workspace_min_mm=(0, 0, 0))
    with pytest.raises(InputError, match="min < max"):
        SafetyLimits(workspace_min_mm=(0, 0, 0), workspace_max_mm=(1, -1, 1))
    with pytest.raises(InputError, match="max_step_mm"):
        SafetyLimits(max_step_mm=-1)
    assert SafetyLimits(max_step_mm=np.float32(2.0)).max_step_mm == 2.0  # type: ignore[arg-type]
