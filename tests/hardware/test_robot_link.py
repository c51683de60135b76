"""The robot protocol end to end: IgtlRobot against RobotServer around a twin arm.

Moves that settle, refusals (Unreachable, the arm not moved), a missing ACK or final status, a
server that dies mid-move, error statuses, a stale pose stream, STOP, a client that vanishes
mid-move, the wire sequence as a robot developer sees it, and the targeting loop reaching the
target through the link.

Every server listens on 127.0.0.1, port 0; every wait is bounded."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from trackloop.errors import InputError, RobotError, Unreachable
from trackloop.geometry import transforms as tf
from trackloop.hardware.igtl import (
    Message,
    Status,
    Text,
    Transform,
    encode_request,
    encode_string,
    encode_transform,
)
from trackloop.hardware.robot_link import (
    CURRENT_JOINTS,
    CURRENT_POSITION,
    CURRENT_STATUS,
    IgtlRobot,
    RobotLinkConfig,
    format_joints,
    parse_id,
    parse_joints,
)
from trackloop.hardware.robot_server import Fault, RobotServer
from trackloop.hardware.transport import IgtlServer, IgtlStream, connect
from trackloop.hardware.virtual_lab import lab_twin
from trackloop.models import robot_twin as twin
from trackloop.models import tracker as trk
from trackloop.models.lab import build_scene
from trackloop.targeting import StopRule, TargetingLoop

from conftest import pose_error

#: Tight timeouts between a server and a client in one process: no GC pause between them.
pytestmark = pytest.mark.usefixtures("frozen_heap")

STREAMED = (CURRENT_POSITION, CURRENT_JOINTS)


@pytest.fixture(scope="module")
def scene():
    return build_scene()


def make_twin(scene, seed: int = 1) -> twin.TwinRobot:
    return lab_twin(scene, seed=seed)


@pytest.fixture
def arm(scene) -> twin.TwinRobot:
    return make_twin(scene)


def serve(arm, move_duration_s: float = 0.03, **kw) -> RobotServer:
    return RobotServer(arm, port=0, rate_hz=100.0, move_duration_s=move_duration_s, **kw)


def link_config(server: RobotServer, **kw) -> RobotLinkConfig:
    base = dict(port=server.port, connect_timeout_s=2.0, ack_timeout_s=0.3,
                move_timeout_s=1.5, pose_timeout_s=0.3, heartbeat_s=0.1)
    return RobotLinkConfig(**{**base, **kw})


@pytest.fixture
def server(arm) -> Iterator[RobotServer]:
    with serve(arm) as s:
        yield s


@pytest.fixture
def events() -> list[tuple[str, str]]:
    return []


@pytest.fixture
def robot(server, events) -> Iterator[IgtlRobot]:
    with IgtlRobot(link_config(server), on_event=lambda w, m: events.append((w, m))) as r:
        yield r


def nudge(T: np.ndarray, dx_mm: float = 5.0, deg: float = 2.0) -> np.ndarray:
    P = tf.pose_from_rotvec(np.radians([0.0, deg, 0.0]), [dx_mm, 0.0, -dx_mm])
    return tf.compose(T, P)


def read_until(
    stream: IgtlStream, done: Callable[[Message], bool], timeout_s: float = 2.0
) -> list[Message]:
    """Every message up to and including the first for which ``done`` is true."""
    got: list[Message] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = stream.read_message(max(0.0, deadline - time.monotonic()))
        if m is None:
            continue
        got.append(m)
        if done(m):
            return got
    seen = sorted({m.device for m in got})
    raise AssertionError(f"nothing matched within {timeout_s} s; saw {seen}")


def replies(msgs: list[Message]) -> list[Message]:
    return [m for m in msgs if m.device not in STREAMED]


def final(device: str) -> Callable[[Message], bool]:
    return lambda m: m.device == device and isinstance(m.content, Status)


# ---------------------------------------------------------------------------------------------
# Settings and small parts
# ---------------------------------------------------------------------------------------------


def test_config_defaults_and_one_line_errors_naming_the_key():
    c = RobotLinkConfig()
    assert (c.host, c.port, c.ack_timeout_s, c.move_timeout_s, c.pose_timeout_s) == (
        "127.0.0.1", 18945, 0.5, 30.0, 0.5)
    bad = [
        ({"prot": 1}, "robot.prot: unknown setting"),
        ({"port": 0}, "robot.port: expected a port number 1-65535"),
        ({"port": True}, "robot.port: expected a port number"),
        ({"ack_timeout_s": "fast"}, "robot.ack_timeout_s: expected a number of seconds"),
        ({"ack_timeout_s": 2.0, "move_timeout_s": 1.0}, "robot.move_timeout_s: expected at least"),
        ({"heartbeat_s": 5.0}, "robot.heartbeat_s: expected seconds in (0, 1]"),
        ({"host": ""}, "robot.host: expected a host name"),
    ]
    for data, start in bad:
        assert isinstance(data, dict)
        with pytest.raises(InputError) as e:
            RobotLinkConfig.from_mapping(data, "robot")
        assert str(e.value).startswith(start), str(e.value)
        assert "\n" not in str(e.value)


def test_ids_and_joint_text():
    assert parse_id("TGT_7", "TGT_") == 7
    assert parse_id("TGT_0", "TGT_") is None and parse_id("TGT_1a", "TGT_") is None
    q = np.array([0.1, -1.2345678901234567, 3e-9])
    assert np.array_equal(parse_joints(format_joints(q)), q)  # exact round trip
    with pytest.raises(InputError, match="decimal point"):
        parse_joints("0,5 1,2")


# ---------------------------------------------------------------------------------------------
# Moves through IgtlRobot
# ---------------------------------------------------------------------------------------------


def test_move_settles_and_fills_last_ack(robot, server, arm, events):
    T0 = robot.pose()
    assert T0.dtype == np.float64 and T0.shape == (4, 4)
    assert np.array_equal(robot.joints(), arm.joints())  # exact: repr round trip
    T = nudge(T0)
    t0 = time.perf_counter()
    robot.move(T)
    elapsed = time.perf_counter() - t0
    mm, deg = pose_error(arm.pose(), T)
    assert mm[0] < 1e-6 and deg[0] < 1e-6  # the controller reached the commanded pose
    mm, deg = pose_error(robot.pose(), T)  # the settled pose arrived before the status
    assert mm[0] < 1e-3 and deg[0] < 1e-4
    a = robot.last_ack
    assert a is not None and a["id"] == 1 and a["outcome"] == "settled"
    assert 0 < a["ack_s"] <= a["settle_s"] <= elapsed
    assert a["settle_s"] >= server.move_duration_s
    assert np.allclose(a["T_base_tcp_final"], T, atol=1e-3)
    assert a["status"].startswith("OK (code 1)")
    assert arm.moves == 1
    assert [w for w, _ in events] == ["connected", "sent", "ack", "settled"]
    robot.move(T0)  # the next id
    assert robot.last_ack is not None and robot.last_ack["id"] == 2


def test_unreachable_target_is_refused_and_the_arm_does_not_move(robot, arm):
    T0, q0 = arm.pose(), arm.joints()
    far = T0.copy()
    far[0, 3] += 3000.0
    with pytest.raises(Unreachable, match=r"refused TGT_1 before moving.*UNREACHABLE"):
        robot.move(far)
    assert arm.moves == 0 and np.array_equal(arm.joints(), q0)
    assert robot.last_ack is not None and robot.last_ack["outcome"] == "refused"
    robot.move(nudge(T0))  # the link is still good
    assert arm.moves == 1


def test_no_ack_is_a_robot_error_within_the_ack_timeout(robot, server, arm, events):
    server.inject(Fault("no_ack"))
    t0 = time.monotonic()
    with pytest.raises(RobotError, match=r"no ACK_1 within 0\.3 s") as e:
        robot.move(nudge(robot.pose()))
    elapsed = time.monotonic() - t0
    assert not isinstance(e.value, Unreachable)
    assert 0.3 <= elapsed < 0.3 + 0.15, elapsed
    assert arm.moves == 0
    assert any(w == "stop_sent" for w, _ in events)  # so that a late move would be stopped
    robot.move(nudge(robot.pose()))  # the next one goes through
    assert arm.moves == 1


def test_no_final_status_is_a_robot_error_within_the_move_timeout(server, arm):
    server.inject(Fault("no_status"))
    with IgtlRobot(link_config(server, move_timeout_s=0.5)) as robot:
        t0 = time.monotonic()
        with pytest.raises(RobotError, match=r"no STATUS MOVE_1 within 0\.5 s"):
            robot.move(nudge(robot.pose()))
        elapsed = time.monotonic() - t0
    assert 0.5 <= elapsed < 0.5 + 0.15, elapsed


def test_server_dying_mid_move_is_a_robot_error_at_once(arm):
    with serve(arm, move_duration_s=0.4) as server:
        server.inject(Fault("die_mid_move"))
        with IgtlRobot(link_config(server)) as robot:
            t0 = time.monotonic()
            with pytest.raises(RobotError, match="TGT_1: link lost") as e:
                robot.move(nudge(robot.pose()))
            elapsed = time.monotonic() - t0
            assert not isinstance(e.value, Unreachable)
            assert 0.2 <= elapsed < 1.0, elapsed  # at the crash, well before the move timeout
            with pytest.raises(RobotError, match="link lost"):
                robot.pose()
            assert not robot.connected


@pytest.mark.parametrize("mid_move", [False, True])
def test_error_status_is_a_robot_error_not_unreachable(arm, mid_move):
    with serve(arm, move_duration_s=0.1) as server:
        server.inject(Fault("error_status", 14, "MANUAL_MODE", "switched to T1", mid_move))
        with IgtlRobot(link_config(server)) as robot:
            T0 = robot.pose()
            T = nudge(T0, dx_mm=20.0)
            with pytest.raises(RobotError, match=r"manual mode \(code 14\) MANUAL_MODE") as e:
                robot.move(T)
            assert not isinstance(e.value, Unreachable)
            assert robot.last_ack is not None and robot.last_ack["outcome"] == "failed"
    if mid_move:  # stopped on the way
        assert pose_error(arm.pose(), T0)[0][0] > 1.0 and pose_error(arm.pose(), T)[0][0] > 1.0
    else:
        assert arm.moves == 0


def test_a_stale_pose_stream_is_a_robot_error(robot, server):
    robot.pose()
    server.streaming = False
    time.sleep(0.4)
    with pytest.raises(RobotError, match=r"no CURRENT_POSITION for 0\.[4-9]"):
        robot.pose()
    server.streaming = True
    time.sleep(0.05)
    robot.pose()


def test_stop_from_another_thread_ends_the_move_where_the_arm_is(arm):
    with serve(arm, move_duration_s=0.8) as server, IgtlRobot(link_config(server)) as robot:
        T0 = robot.pose()
        T = nudge(T0, dx_mm=30.0, deg=0.0)
        stopper = threading.Timer(0.3, robot.stop)
        stopper.start()
        t0 = time.monotonic()
        with pytest.raises(RobotError, match="STOPPED: stopped by CMD_2"):
            robot.move(T)
        assert time.monotonic() - t0 < 0.6
        stopper.join(1.0)
        assert not server.moving
        d0, d1 = pose_error(arm.pose(), T0)[0][0], pose_error(arm.pose(), T)[0][0]
        assert d0 > 0.5 and d1 > 0.5  # on the way
        assert robot.status().error_name == "IDLE"


# ---------------------------------------------------------------------------------------------
# The wire, as the robot's developer sees it
# ---------------------------------------------------------------------------------------------


def test_wire_sequence_of_a_move_a_busy_target_and_bad_commands(arm):
    with serve(arm, move_duration_s=0.3) as server, connect("127.0.0.1", server.port) as s:
        hello = read_until(s, lambda m: m.device == CURRENT_STATUS)
        assert hello[-1].content == Status(1, 0, "IDLE", "at rest")
        T = nudge(arm.pose())
        s.send(encode_transform("TGT_1", T, time.time()))
        s.send(encode_transform("TGT_2", T, time.time()))  # while moving
        got = replies(read_until(s, final("MOVE_1")))
        kinds = [(m.type, m.device) for m in got]
        assert kinds[:2] == [("STRING", "ACK_1"), ("STRING", "ACK_2")]
        assert got[0].content == Text("MOVE")
        busy = next(m.content for m in got if m.device == "MOVE_2")
        assert isinstance(busy, Status) and (busy.code, busy.error_name) == (6, "BUSY")
        assert got[-1].content.code == 1  # type: ignore[union-attr]
        # the settled pose comes before the final status
        everything = read_until(s, lambda m: m.device == CURRENT_POSITION, 0.5)
        assert everything  # the stream goes on
        s.send(encode_transform("TGT_2", T, time.time()))  # not above the last id
        bad_id = replies(read_until(s, final("MOVE_2")))[-1].content
        assert isinstance(bad_id, Status) and (bad_id.code, bad_id.error_name) == (12, "BAD_ID")
        s.send(encode_transform("TGT_3", 2.0 * T * [[1], [1], [1], [0.5]], time.time()))
        bad = replies(read_until(s, final("MOVE_3")))[-1].content
        assert isinstance(bad, Status) and (bad.code, bad.error_name) == (12, "BAD_TARGET")
        s.send(encode_string("CMD_4", "DANCE", time.time()))
        cmd = replies(read_until(s, final("CMD_4")))
        assert cmd[0].device == "ACK_4" and cmd[-1].content.code == 12  # type: ignore[union-attr]
        s.send(encode_request("GET_STATUS", CURRENT_STATUS, time.time()))
        st = replies(read_until(s, lambda m: m.device == CURRENT_STATUS))[-1].content
        assert isinstance(st, Status) and st.error_name == "IDLE" and st.subcode == 3
    assert arm.moves == 1


def test_settled_pose_precedes_the_final_status(arm):
    with serve(arm, move_duration_s=0.05) as server, connect("127.0.0.1", server.port) as s:
        T = nudge(arm.pose())
        s.send(encode_transform("TGT_1", T, time.time()))
        got = read_until(s, final("MOVE_1"))
        last_pose = [m for m in got if m.device == CURRENT_POSITION][-1]
        assert isinstance(last_pose.content, Transform)
        assert np.allclose(last_pose.content.matrix, T, atol=1e-3)
        joints = [m for m in got if m.device == CURRENT_JOINTS][-1].content
        assert isinstance(joints, Text)
        assert np.array_equal(parse_joints(joints.text), arm.joints())


def test_client_vanishing_mid_move_stops_the_arm_and_the_next_client_hears_of_it(arm):
    with serve(arm, move_duration_s=0.6) as server:
        T0 = arm.pose()
        T = nudge(T0, dx_mm=20.0)
        with connect("127.0.0.1", server.port) as s:
            s.send(encode_transform("TGT_1", T, time.time()))
            read_until(s, lambda m: m.device == "ACK_1")
            time.sleep(0.15)
        deadline = time.monotonic() + 1.0
        while server.moving and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not server.moving
        assert server.outcomes[-1].error_name == "CLIENT_LOST"
        assert pose_error(arm.pose(), T)[0][0] > 1.0  # stopped short of the target
        with connect("127.0.0.1", server.port) as s2:
            hello = read_until(s2, lambda m: m.device == CURRENT_STATUS)[-1].content
            assert isinstance(hello, Status) and "client disconnected" in hello.message


def test_a_version_2_client_gets_version_2_messages(server):
    with connect("127.0.0.1", server.port) as s:
        read_until(s, lambda m: m.device == CURRENT_POSITION)
        s.send(encode_request("GET_STATUS", CURRENT_STATUS, time.time(), version=2))
        st = read_until(s, lambda m: m.device == CURRENT_STATUS and m.version == 2)[-1]
        assert isinstance(st.content, Status)
        pose = read_until(s, lambda m: m.device == CURRENT_POSITION)[-1]
        assert pose.version == 2


# ---------------------------------------------------------------------------------------------
# Connecting
# ---------------------------------------------------------------------------------------------


def test_no_server_and_a_server_that_is_not_a_robot_are_robot_errors():
    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(RobotError, match="cannot connect"):
        IgtlRobot(RobotLinkConfig(port=port, connect_timeout_s=0.5))
    with IgtlServer(port=0) as mute:
        t0 = time.monotonic()
        with pytest.raises(RobotError, match=r"no CURRENT_POSITION within 0\.3 s"):
            IgtlRobot(RobotLinkConfig(port=mute.port, connect_timeout_s=0.3))
        assert time.monotonic() - t0 < 0.5


def test_robot_server_listens_on_loopback_only_unless_allowed(arm):
    with pytest.raises(InputError, match="not a loopback address"):
        RobotServer(arm, host="0.0.0.0", port=0)


# ---------------------------------------------------------------------------------------------
# The loop through the link
# ---------------------------------------------------------------------------------------------


def test_targeting_loop_through_the_robot_link_reaches_the_target(scene):
    arm = make_twin(scene, seed=4)
    N = tf.make_pose(tf.rotation_about_axis([1.0, 1.0, 0.0], np.radians(4.0)), [1.0, 0.0, 0.0])
    X_est = tf.compose(tf.inverse(N), scene.T_tcp_tool)
    with serve(arm, move_duration_s=0.01) as server, IgtlRobot(link_config(server)) as robot:
        tracker = trk.TwinTracker(
            scene.tracker, scene.tool_drf,
            lambda: scene.true_T_tracker_tool(server.true_pose()),
            np.random.default_rng(7), frames=100,
        )
        res = TargetingLoop(X_est, StopRule(max_iterations=20)).run(
            robot, tracker, scene.T_tracker_target
        )
        assert res.converged, (res.stop_reason, res.message)
        assert 1 <= res.iterations <= 10 and res.final_mm < 0.8 and res.final_deg < 0.05
        assert arm.moves == res.iterations
        true_mm, _ = pose_error(scene.true_T_tracker_tool(arm.true_pose()), scene.T_tracker_target)
        assert true_mm[0] < 1.0
