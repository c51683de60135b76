"""Session ownership of the robot protocol: one client controls the arm, the others watch.

An intruder's target is refused with code 5 and moves nothing (neither the controller's pose
nor the twin's true pose), also while the owner moves (5, not 6 BUSY); a second claiming
IgtlRobot is refused with a one-line RobotError; watchers get the stream and GET_STATUS says who
controls; a watcher's STOP is honoured; the owner disconnecting mid-move stops the arm and frees
the claim; a silent owner loses it after client_timeout_s (the arm stopped); an IgtlRobot idle
between moves for longer than that keeps it (its heartbeat); the SESSION messages on the wire.

Every server listens on 127.0.0.1, port 0; every wait is bounded."""

from __future__ import annotations

import logging
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from trackloop.errors import RobotError
from trackloop.hardware.igtl import Message, Status, encode_request, encode_string, encode_transform
from trackloop.hardware.robot_link import (
    CURRENT_JOINTS,
    CURRENT_POSITION,
    CURRENT_STATUS,
    SESSION,
    IgtlRobot,
    RobotLinkConfig,
)
from trackloop.hardware.robot_server import RobotServer
from trackloop.hardware.transport import IgtlStream, connect
from trackloop.hardware.virtual_lab import lab_twin
from trackloop.models import robot_twin as twin
from trackloop.models.lab import build_scene

from conftest import pose_error

#: Tight timeouts between a server and a client in one process: no GC pause between them.
pytestmark = pytest.mark.usefixtures("frozen_heap")

STREAMED = (CURRENT_POSITION, CURRENT_JOINTS)


@pytest.fixture
def arm() -> twin.TwinRobot:
    return lab_twin(build_scene(), seed=6)


def serve(arm: twin.TwinRobot, move_duration_s: float = 0.05, **kw: Any) -> RobotServer:
    return RobotServer(arm, port=0, rate_hz=100.0, move_duration_s=move_duration_s, **kw)


def link_config(server: RobotServer, **kw: Any) -> RobotLinkConfig:
    base: dict[str, Any] = dict(
        port=server.port,
        connect_timeout_s=2.0,
        ack_timeout_s=0.5,
        move_timeout_s=3.0,
        pose_timeout_s=0.3,
        heartbeat_s=0.1,
    )
    return RobotLinkConfig(**{**base, **kw})


@pytest.fixture
def caplog_info(caplog: pytest.LogCaptureFixture) -> pytest.LogCaptureFixture:
    caplog.set_level(logging.INFO, logger="trackloop")
    return caplog


def logged(caplog: pytest.LogCaptureFixture, *parts: str) -> bool:
    return any(all(p in r.getMessage() for p in parts) for r in caplog.records)


def along_x(T: np.ndarray, mm: float) -> np.ndarray:
    """``T`` moved ``mm`` along the base x axis."""
    out = T.copy()
    out[0, 3] += mm
    return out


def read_until(
    s: IgtlStream, done: Callable[[Message], bool], timeout_s: float = 2.0
) -> list[Message]:
    """The replies (not the stream) up to and including the first for which ``done`` holds."""
    got: list[Message] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = s.read_message(max(0.0, deadline - time.monotonic()))
        if m is None or m.device in STREAMED:
            continue
        got.append(m)
        if done(m):
            return got
    raise AssertionError(f"nothing matched within {timeout_s} s; got {[m.device for m in got]}")


def status_of(s: IgtlStream, device: str, timeout_s: float = 2.0) -> Status:
    m = read_until(s, lambda m: m.device == device and isinstance(m.content, Status), timeout_s)
    assert isinstance(m[-1].content, Status)
    return m[-1].content


def wait_for(cond: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def client(port: int) -> tuple[IgtlStream, str]:
    """A raw client, and its address as the server names it."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
    host, local = sock.getsockname()[:2]
    return IgtlStream(sock), f"{host}:{local}"


@pytest.fixture
def owned(arm) -> Iterator[tuple[RobotServer, IgtlRobot]]:
    with serve(arm, move_duration_s=0.4) as server, IgtlRobot(link_config(server)) as robot:
        yield server, robot


# ---------------------------------------------------------------------------------------------
# Intruders and watchers
# ---------------------------------------------------------------------------------------------


def test_an_intruders_target_is_refused_with_code_5_and_the_arm_does_not_move(
    owned, arm, caplog_info
):
    server, robot = owned
    owner = server.controller
    assert robot.controlling and owner is not None and owner.startswith("127.0.0.1:")
    T_ctrl, T_true, q0 = server.pose(), server.true_pose(), arm.joints()
    intruder, me = client(server.port)
    with intruder:
        hello = status_of(intruder, CURRENT_STATUS)
        assert hello.error_name == "IDLE" and hello.message.endswith(f"controlled by {owner}")
        intruder.send(encode_transform("TGT_1", along_x(T_ctrl, 30.0), time.time()))
        got = read_until(intruder, lambda m: m.device == "MOVE_1")
        assert [m.device for m in got] == ["ACK_1", "MOVE_1"]
        st = got[-1].content
        assert isinstance(st, Status) and (st.code, st.error_name) == (5, "ACCESS_DENIED")
        assert f"controlled by {owner}" in st.message
        time.sleep(0.5)  # longer than the move would have taken
        # the arm did not move: the controller's pose and the true pose, to the bit
        assert np.array_equal(server.pose(), T_ctrl) and np.array_equal(server.true_pose(), T_true)
        assert np.array_equal(arm.joints(), q0) and arm.moves == 0 and not server.moving
        # an unknown command from the intruder is refused the same way
        intruder.send(encode_string("CMD_2", "HOME", time.time()))
        st = status_of(intruder, "CMD_2")
        assert (st.code, st.error_name) == (5, "ACCESS_DENIED")
    assert server.refused_count == 2
    assert [(r.client, r.device, r.what, r.controller) for r in server.refusals] == [
        (me, "TGT_1", "MOVE", owner),
        (me, "CMD_2", "HOME", owner),
    ]
    assert logged(caplog_info, f"refused TGT_1 MOVE from {me}", f"controlled by {owner}")
    assert server.controller == owner  # the owner is unaffected and moves on
    robot.move(along_x(robot.pose(), 2.0))
    assert arm.moves == 1


def test_a_watchers_target_while_the_owner_moves_gets_5_and_the_move_goes_on(owned, arm):
    server, robot = owned
    T0 = robot.pose()
    T1 = along_x(T0, 10.0)
    outcome: list[BaseException | None] = []

    def move() -> None:
        try:
            robot.move(T1)
            outcome.append(None)
        except BaseException as exc:  # pragma: no cover - reported below
            outcome.append(exc)

    with connect("127.0.0.1", server.port) as watcher:
        status_of(watcher, CURRENT_STATUS)
        mover = threading.Thread(target=move, daemon=True)
        mover.start()
        assert wait_for(lambda: server.moving)
        watcher.send(encode_transform("TGT_1", along_x(T0, 30.0), time.time()))
        st = status_of(watcher, "MOVE_1")
        assert (st.code, st.error_name) == (5, "ACCESS_DENIED")  # not 6 BUSY
        assert server.moving  # the owner's move goes on
        mover.join(3.0)
    assert outcome == [None]
    assert arm.moves == 1 and pose_error(arm.pose(), T1)[0][0] < 1e-6


def test_a_second_claiming_robot_link_is_refused_in_one_line_and_a_watcher_may_connect(owned, arm):
    server, robot = owned
    owner = server.controller
    assert owner is not None
    t0 = time.monotonic()
    with pytest.raises(RobotError) as e:
        IgtlRobot(link_config(server))
    assert time.monotonic() - t0 < 0.5 + 0.5
    text = str(e.value)
    assert "\n" not in text
    assert re.search(r"the robot is controlled by another client \(127\.0\.0\.1:\d+\); ", text)
    assert f"({owner})" in text
    with IgtlRobot(link_config(server), claim=False) as watcher:
        assert not watcher.controlling and server.controller == owner
        st = watcher.status()
        assert st.error_name == "IDLE" and st.message.endswith(f"controlled by {owner}")
        T = watcher.pose()
        with pytest.raises(RobotError, match=r"controlled by another client .*the arm not moved"):
            watcher.move(along_x(T, 5.0))
        assert arm.moves == 0
        # the stream keeps coming to the watcher while the owner moves
        T1 = along_x(robot.pose(), 4.0)
        robot.move(T1)
        assert pose_error(watcher.pose(), T1)[0][0] < 1e-3
    assert server.controller == owner  # the watcher's close released nothing


def test_watchers_get_the_stream_while_the_owner_moves(owned):
    server, robot = owned
    T0 = robot.pose()
    T1 = along_x(T0, 8.0)
    watchers = [connect("127.0.0.1", server.port) for _ in range(3)]
    try:
        mover = threading.Thread(target=robot.move, args=(T1,), daemon=True)
        mover.start()
        seen: list[list[np.ndarray]] = [[] for _ in watchers]
        deadline = time.monotonic() + 1.5
        settled_at: float | None = None  # read on for 0.3 s after the move has returned
        while time.monotonic() < deadline or (
            settled_at is not None and time.monotonic() < settled_at + 0.3
        ):
            for w, poses in zip(watchers, seen, strict=True):
                m = w.read_message(0.005)
                while m is not None:
                    if m.device == CURRENT_POSITION:
                        poses.append(m.content.matrix)  # type: ignore[union-attr]
                    m = w.read_message(0.0)
            if settled_at is None and not mover.is_alive():
                settled_at = time.monotonic()
            if time.monotonic() > deadline + 5.0:  # bounded whatever happens
                break
        mover.join(2.0)
    finally:
        for w in watchers:
            w.close()
    for poses in seen:
        assert len(poses) >= 50  # 100 Hz for 1.5 s, with margin
        distinct = {p.astype(np.float32).tobytes() for p in poses}
        assert len(distinct) >= 5  # it saw the arm move
        assert pose_error(poses[-1], T1)[0][0] < 1e-3


def test_a_watchers_stop_is_honoured_and_the_owner_keeps_control(owned, arm, caplog_info):
    server, robot = owned
    T0 = robot.pose()
    T1 = along_x(T0, 30.0)
    with connect("127.0.0.1", server.port) as panel:  # an emergency-stop panel, say
        status_of(panel, CURRENT_STATUS)
        threading.Timer(0.15, lambda: panel.send(encode_string("CMD_1", "STOP", 0.0))).start()
        with pytest.raises(RobotError, match=r"STOPPED: stopped by CMD_1 of 127\.0\.0\.1:\d+"):
            robot.move(T1)
        st = status_of(panel, "CMD_1")
        assert st.ok and st.error_name == "STOPPED"
    d0, d1 = pose_error(arm.pose(), T0)[0][0], pose_error(arm.pose(), T1)[0][0]
    assert d0 > 0.5 and d1 > 0.5  # stopped on the way
    assert logged(caplog_info, "STOP from", "(not in control) stops move")
    assert robot.controlling and server.refused_count == 0
    robot.move(T0)  # still in control


# ---------------------------------------------------------------------------------------------
# The claim ends
# ---------------------------------------------------------------------------------------------


def test_the_owner_disconnecting_mid_move_stops_the_arm_and_frees_the_claim(arm, caplog_info):
    with serve(arm, move_duration_s=0.8) as server:
        T0 = arm.pose()
        T1 = along_x(T0, 30.0)
        s, me = client(server.port)
        with s:
            s.send(encode_string(SESSION, "CLAIM", time.time()))
            st = status_of(s, SESSION)
            assert st.ok and st.error_name == "CONTROLLING" and server.controller == me
            s.send(encode_transform("TGT_1", T1, time.time()))
            read_until(s, lambda m: m.device == "ACK_1")
            time.sleep(0.2)
        assert wait_for(lambda: not server.moving and server.controller is None, 1.0)
        assert server.outcomes[-1].error_name == "CLIENT_LOST"
        assert pose_error(arm.pose(), T0)[0][0] > 0.5 and pose_error(arm.pose(), T1)[0][0] > 1.0
        assert logged(caplog_info, f"{me} no longer controls the robot: its client disconnected")
        with IgtlRobot(link_config(server)) as other:  # another client can claim it now
            assert other.controlling and server.controller not in (None, me)
            other.move(T0)


def test_a_silent_owner_loses_the_claim_after_client_timeout_and_the_arm_is_stopped(
    arm, caplog_info
):
    with serve(arm, move_duration_s=3.0, client_timeout_s=0.5) as server:
        T0 = arm.pose()
        T1 = along_x(T0, 40.0)
        with connect("127.0.0.1", server.port) as s:
            s.send(encode_string(SESSION, "CLAIM", time.time()))
            assert status_of(s, SESSION).ok
            s.send(encode_transform("TGT_1", T1, time.time()))
            read_until(s, lambda m: m.device == "ACK_1")
            t0 = time.monotonic()  # from now on: silence
            assert wait_for(lambda: server.controller is None, 2.0)
            lost_s = time.monotonic() - t0
            assert not server.moving
            final = status_of(s, "MOVE_1")
            assert (final.code, final.error_name) == (7, "CLIENT_SILENT")
            told = status_of(s, SESSION)
            assert (told.code, told.error_name) == (7, "CLIENT_SILENT")
            # the arm stopped on the way, and stays there
            T_stop = arm.pose()
            assert pose_error(T_stop, T0)[0][0] > 0.5 and pose_error(T_stop, T1)[0][0] > 5.0
            time.sleep(0.3)
            assert np.array_equal(arm.pose(), T_stop)
            with IgtlRobot(link_config(server)) as other:  # the claim is free
                assert other.controlling
        # t0 came a moment after the robot last heard from the client (its ACK's way back)
        assert 0.5 - 0.05 <= lost_s < 0.5 + 0.5, lost_s
    assert logged(caplog_info, "no longer controls the robot: silent for")


def test_a_silent_idle_owner_loses_the_claim_too(arm):
    with serve(arm, client_timeout_s=0.4) as server, connect("127.0.0.1", server.port) as s:
        s.send(encode_string(SESSION, "CLAIM", time.time()))
        assert status_of(s, SESSION).ok
        t0 = time.monotonic()
        assert server.controller is not None
        assert wait_for(lambda: server.controller is None, 2.0)
        assert 0.4 - 0.05 <= time.monotonic() - t0 < 0.4 + 0.5
        assert arm.moves == 0


def test_an_idle_robot_link_keeps_its_claim_between_moves(arm):
    """Idle three times client_timeout_s (as between moves while the tracker measures): the
    background heartbeat keeps the claim, so an intruder is still refused."""
    with serve(arm, client_timeout_s=0.4) as server, IgtlRobot(link_config(server)) as robot:
        owner = server.controller
        assert owner is not None
        time.sleep(1.2)
        assert server.controller == owner and robot.controlling
        with connect("127.0.0.1", server.port) as intruder:
            intruder.send(encode_string(SESSION, "CLAIM", time.time()))
            st = status_of(intruder, SESSION)
            assert (st.code, st.error_name) == (5, "ACCESS_DENIED")
            assert st.message == f"the robot is controlled by {owner}"
        robot.move(along_x(robot.pose(), 3.0))
        assert arm.moves == 1
    assert wait_for(lambda: server.controller is None, 1.0)  # released on close


# ---------------------------------------------------------------------------------------------
# The SESSION messages, as a robot developer sees them
# ---------------------------------------------------------------------------------------------


def test_session_claim_release_and_the_first_target_of_an_uncontrolled_robot(arm):
    with serve(arm) as server:
        a, name_a = client(server.port)
        b, name_b = client(server.port)
        for c in (a, b):  # the greeting: at rest, no one in control
            assert status_of(c, CURRENT_STATUS).message == "at rest"
        # the first target that starts a move on an uncontrolled robot claims it
        T1 = along_x(arm.pose(), 3.0)
        a.send(encode_transform("TGT_1", T1, time.time()))
        assert status_of(a, "MOVE_1").ok and server.controller == name_a
        b.send(encode_request("GET_STATUS", CURRENT_STATUS, time.time()))
        assert status_of(b, CURRENT_STATUS).message.endswith(f"controlled by {name_a}")
        for word, device in (("CLAIM", SESSION), ("RELEASE", SESSION)):
            b.send(encode_string(device, word, time.time()))
            st = status_of(b, SESSION)
            assert (st.code, st.error_name) == (5, "ACCESS_DENIED"), word
        b.send(encode_string(SESSION, "DANCE", time.time()))
        assert status_of(b, SESSION).code == 12
        a.send(encode_string(SESSION, "claim", time.time()))  # the owner again: OK
        st = status_of(a, SESSION)
        assert st.ok and st.message == f"controlled by {name_a} (you)"
        a.send(encode_string(SESSION, "RELEASE", time.time()))
        st = status_of(a, SESSION)
        assert (st.ok, st.error_name) == (True, "RELEASED") and server.controller is None
        a.send(encode_string(SESSION, "RELEASE", time.time()))  # released already: OK
        assert status_of(a, SESSION).ok
        b.send(encode_string(SESSION, "CLAIM", time.time()))
        assert status_of(b, SESSION).ok and server.controller == name_b
        a.send(encode_transform("TGT_2", T1, time.time()))
        assert status_of(a, "MOVE_2").code == 5
        a.close()
        b.close()
    assert arm.moves == 1 and server.refused_count == 3


def test_releasing_while_moving_stops_the_arm_first(arm):
    with serve(arm, move_duration_s=0.8) as server, connect("127.0.0.1", server.port) as s:
        T0 = arm.pose()
        T1 = along_x(T0, 30.0)
        s.send(encode_transform("TGT_1", T1, time.time()))
        read_until(s, lambda m: m.device == "ACK_1")
        time.sleep(0.2)
        s.send(encode_string(SESSION, "RELEASE", time.time()))
        got = read_until(s, lambda m: m.device == SESSION)
        final = next(m.content for m in got if m.device == "MOVE_1")
        assert isinstance(final, Status) and final.error_name == "STOPPED"
        assert "released by its client" in final.message
        assert not server.moving and server.controller is None
        assert pose_error(arm.pose(), T1)[0][0] > 1.0
