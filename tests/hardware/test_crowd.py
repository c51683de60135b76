"""Servers that a crowd cannot stop: the virtual lab's tracker server and the twin's robot end
with 8 reading clients and 4 that connect and never read, the 33rd client of a full server, and
the send queues underneath (IgtlServer).

Every server listens on 127.0.0.1, port 0; every client connects there; every wait is bounded
and every test stops by itself. The figures asserted have margins for a loaded 2-core machine
(a frame every 5 ms, a bound of 250 ms)."""

from __future__ import annotations

import logging
import socket
import threading
import time
from typing import Any

import numpy as np
import pytest

from crowd import Crowd, connect_hung
from trackloop.errors import InputError, RobotError
from trackloop.geometry import transforms as tf
from trackloop.hardware.igtl import ConnectionClosed, Status, Text, encode_transform
from trackloop.hardware.robot_link import IgtlRobot, RobotLinkConfig
from trackloop.hardware.robot_server import RobotServer
from trackloop.hardware.transport import IgtlServer, connect
from trackloop.hardware.virtual_lab import (
    RobotServerSettings,
    TrackerServerSettings,
    VirtualLab,
    VirtualLabConfig,
    lab_twin,
)
from trackloop.models.lab import build_scene

from conftest import pose_error

#: Tight timeouts between a server and a client in one process: no GC pause between them.
pytestmark = pytest.mark.usefixtures("frozen_heap")

WAIT_BOUND_S = 0.25  # the longest a reading client may wait for the next frame


def logged(caplog: pytest.LogCaptureFixture, *parts: str) -> bool:
    return any(all(p in r.getMessage() for p in parts) for r in caplog.records)


def wait_for(cond: Any, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return bool(cond())


@pytest.fixture
def caplog_info(caplog: pytest.LogCaptureFixture) -> pytest.LogCaptureFixture:
    caplog.set_level(logging.INFO, logger="trackloop")
    return caplog


def lab_config(tracker_hz: float = 200.0, **robot: Any) -> VirtualLabConfig:
    return VirtualLabConfig(
        tracker_server=TrackerServerSettings(port=0, rate_hz=tracker_hz),
        robot_server=RobotServerSettings(
            **{"port": 0, "rate_hz": 100.0, "move_duration_s": 0.05, **robot}
        ),
    )


# ---------------------------------------------------------------------------------------------
# The tracker stream
# ---------------------------------------------------------------------------------------------


def test_hung_clients_never_hold_up_the_tracker_stream_and_are_dropped(caplog_info):
    """200 Hz, 8 readers and 4 clients that never read: every reader waits at most 0.25 s for
    a frame (with the servers' old turn-by-turn sends, 0.2 s for each hung client, over
    0.8 s), and the hung clients are dropped, each logged."""
    with VirtualLab(lab_config()) as lab, Crowd(lab.tracker_port) as crowd:
        server = lab.tracker_server.server
        assert wait_for(lambda: len(server.clients) == 12)
        t0 = time.monotonic()
        dropped = wait_for(lambda: crowd.hung_names <= {d.name for d in server.dropped}, 15.0)
        time.sleep(max(0.0, t0 + 4.0 - time.monotonic()))  # at least 4 s of the crowd
        t1 = time.monotonic()
        waits = crowd.longest_waits(t0, t1)
        counts = [sum(t0 <= t <= t1 for t in r.times) for r in crowd.readers]
        drop_s = [d.t_monotonic - t0 for d in server.dropped]
    print(  # the measured figures (pytest -s)
        f"\ntracker crowd: {t1 - t0:.1f} s at 200 Hz, longest reader wait "
        f"{max(waits) * 1000:.0f} ms, frames per reader {min(counts)}-{max(counts)}, hung "
        f"clients dropped after {', '.join(f'{s:.1f}' for s in drop_s)} s"
    )
    assert dropped, f"hung clients not dropped within 15 s: {list(server.dropped)}"
    assert {d.name for d in server.dropped} == crowd.hung_names  # the readers were kept
    assert not any(r.closed for r in crowd.readers)
    assert max(waits) <= WAIT_BOUND_S, waits
    # 3 TRANSFORMs a frame; at least half the frames of 200 Hz arrived at every reader
    assert min(counts) >= 0.5 * 3 * 200 * (t1 - t0), counts
    for name in crowd.hung_names:
        # its queue overflowed, or its socket took nothing for send_timeout_s
        assert logged(caplog_info, f"dropping OpenIGTLink client: {name}: ")


def test_the_33rd_client_is_told_the_server_is_full_and_the_32_stream_on(caplog_info):
    with VirtualLab(lab_config(tracker_hz=50.0)) as lab, Crowd(lab.tracker_port, 32, 0) as crowd:
        server = lab.tracker_server.server
        assert server.max_clients == 32
        assert wait_for(lambda: len(server.clients) == 32)
        t0 = time.monotonic()
        with socket.create_connection(("127.0.0.1", lab.tracker_port), timeout=2.0) as extra:
            got = bytearray()
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                extra.settimeout(max(0.01, deadline - time.monotonic()))
                try:
                    data = extra.recv(65536)
                except TimeoutError:
                    break
                if not data:
                    break
                got += data
            closed_s = time.monotonic() - t0
        time.sleep(0.5)
        t1 = time.monotonic()
        waits = crowd.longest_waits(t0, t1)
        refused = server.refused
    from trackloop.hardware.igtl import decode

    status = decode(bytes(got[:58]), bytes(got[58 : 58 + int.from_bytes(got[42:50], "big")]))
    rest = got[58 + int.from_bytes(got[42:50], "big") :]
    text = decode(bytes(rest[:58]), bytes(rest[58:]))
    assert isinstance(status.content, Status)
    assert (status.device, status.content.code, status.content.error_name) == (
        "SERVER",
        11,
        "SERVER_FULL",
    )
    assert isinstance(text.content, Text) and text.content.text.startswith("server full: 32")
    assert closed_s < 2.0, closed_s  # and then closed (end of stream), not left hanging
    assert refused == 1 and logged(caplog_info, "refusing", "server full: 32 clients")
    assert not any(r.closed for r in crowd.readers)
    assert max(waits) <= WAIT_BOUND_S, waits  # the 32 went on streaming


# ---------------------------------------------------------------------------------------------
# The robot end
# ---------------------------------------------------------------------------------------------


def test_a_crowd_on_the_robot_port_does_not_stop_the_owners_moves(caplog_info):
    arm = lab_twin(build_scene(), seed=5)
    with RobotServer(arm, port=0, rate_hz=100.0, move_duration_s=0.05) as server:
        cfg = RobotLinkConfig(
            port=server.port, ack_timeout_s=0.5, move_timeout_s=2.0, pose_timeout_s=0.3
        )
        with IgtlRobot(cfg) as robot, Crowd(server.port) as crowd:
            assert wait_for(lambda: len(server.clients) == 13)
            T0 = robot.pose()
            T1 = tf.compose(T0, tf.pose_from_rotvec(np.radians([0.0, 1.0, 0.0]), [3.0, 0, -2]))
            t0 = time.monotonic()
            times = []
            for k in range(30):
                s = time.monotonic()
                robot.move(T1 if k % 2 == 0 else T0)
                times.append(time.monotonic() - s)
                robot.pose()  # fresh all along
            wait_for(lambda: crowd.hung_names <= {d.name for d in server.server.dropped}, 15.0)
            t1 = time.monotonic()
            waits = crowd.longest_waits(t0, t1)
            dropped = {d.name for d in server.server.dropped}
        print(
            f"\nrobot crowd: 30 moves in {sum(times):.2f} s (longest {max(times) * 1000:.0f} "
            f"ms), longest watcher wait {max(waits) * 1000:.0f} ms"
        )
    assert arm.moves == 30 and [o.code for o in server.outcomes] == [1] * 30
    assert pose_error(arm.pose(), T0)[0][0] < 1e-6
    assert max(times) < 0.05 + 0.5, times  # a 50 ms move, never held up for long
    assert dropped == crowd.hung_names and not any(r.closed for r in crowd.readers)
    assert max(waits) <= WAIT_BOUND_S, waits


# ---------------------------------------------------------------------------------------------
# IgtlServer's queues
# ---------------------------------------------------------------------------------------------


def test_send_and_broadcast_only_queue_and_a_client_that_stopped_reading_is_dropped(
    caplog_info,
):
    with IgtlServer(send_queue_bytes=16384, send_buffer_bytes=4096) as server:
        good = connect("127.0.0.1", server.port)
        hung = connect_hung(server.port, rcvbuf=1024)
        assert server.wait_for_clients(2, 2.0)
        got: list[str] = []

        def read() -> None:
            deadline = time.monotonic() + 10.0
            while len(got) < 2000 and time.monotonic() < deadline:
                m = good.read_message(0.1)
                if m is not None:
                    got.append(m.device)

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        wire = encode_transform("Stylus", np.eye(4), 1.0)
        longest = 0.0
        for _ in range(20):  # 212 kB in all: far more than the hung client's buffers and queue
            t = time.monotonic()
            for _ in range(100):
                server.broadcast(wire)
            longest = max(longest, time.monotonic() - t)
            time.sleep(0.01)
        reader.join(10.0)
        assert len(got) == 2000  # the reader got every message, whole
        assert longest < 0.1, longest  # queuing never waited on the hung client's socket
        assert wait_for(lambda: len(server.dropped) == 1, 5.0)
        assert server.dropped[0].name == "{}:{}".format(*hung.getsockname())
        assert logged(caplog_info, "dropping OpenIGTLink client", "send queue full")
        assert wait_for(lambda: len(server.clients) == 1, 2.0)
        # a client of its own: sends to it go to it alone, in order
        [mine] = server.clients
        assert server.send(mine, encode_transform("A", np.eye(4), 2.0))
        assert server.send(mine, encode_transform("B", np.eye(4), 3.0))
        a, b = good.read_message(1.0), good.read_message(1.0)
        assert a is not None and b is not None and (a.device, b.device) == ("A", "B")
        good.close()
        hung.close()
        assert wait_for(lambda: not server.clients, 2.0)
        assert not server.send(mine, wire)  # gone


def test_server_settings_are_checked_and_writer_threads_end_on_close():
    bad: list[tuple[dict[str, Any], str]] = [
        ({"max_clients": 0}, "max_clients: expected a whole number 1-1024"),
        ({"max_clients": 5000}, "max_clients: expected a whole number 1-1024"),
        ({"max_clients": True}, "max_clients: expected a whole number"),
        ({"send_queue_bytes": 0}, "send_queue_bytes: expected a whole number"),
        ({"send_buffer_bytes": 10}, "send_buffer_bytes: expected a whole number 1024-"),
        ({"send_timeout_s": 0}, "send_timeout_s: expected a number of seconds > 0"),
    ]
    for kw, start in bad:
        with pytest.raises(InputError) as e:
            IgtlServer(**kw)
        assert str(e.value).startswith(start) and "\n" not in str(e.value)
    server = IgtlServer()
    assert server.max_clients == 32
    clients = [connect("127.0.0.1", server.port) for _ in range(3)]
    assert server.wait_for_clients(3, 2.0)

    def mine() -> list[threading.Thread]:
        return [t for t in threading.enumerate() if f"-{server.port}-" in t.name]

    assert len(mine()) == 6 and all(t.daemon for t in mine())  # a reader and a writer each
    t0 = time.monotonic()
    server.close()
    assert time.monotonic() - t0 < 1.0 and mine() == []
    for c in clients:
        with pytest.raises(ConnectionClosed):
            while True:
                c.read_message(1.0)
        c.close()


def test_lab_config_max_clients_is_validated_and_passed_on():
    with pytest.raises(InputError, match=r"^lab: tracker_server.max_clients: expected a whole"):
        VirtualLabConfig.from_mapping({"tracker_server": {"max_clients": 0}}, "lab")
    with pytest.raises(InputError, match=r"^lab: robot_server.max_clients: expected a whole .*256"):
        VirtualLabConfig.from_mapping({"robot_server": {"max_clients": 257}}, "lab")
    cfg = VirtualLabConfig.from_mapping(
        {
            "tracker_server": {"port": 0, "max_clients": 3},
            "robot_server": {"port": 0, "max_clients": 2},
        }
    )
    with VirtualLab(cfg) as lab:
        assert lab.tracker_server.server.max_clients == 3
        assert lab.robot_server.server.max_clients == 2


def test_a_robot_link_to_a_full_robot_server_says_so():
    arm = lab_twin(build_scene(), seed=7)
    with (
        RobotServer(arm, port=0, rate_hz=50.0, max_clients=1) as server,
        connect("127.0.0.1", server.port) as first,
    ):
        assert wait_for(lambda: len(server.clients) == 1)
        t0 = time.monotonic()
        with pytest.raises(RobotError) as e:
            IgtlRobot(RobotLinkConfig(port=server.port, connect_timeout_s=2.0))
        assert time.monotonic() - t0 < 1.0
        text = str(e.value)
        assert "the robot server refused the connection" in text and "SERVER_FULL" in text
        assert "server full: 1 clients connected (max_clients 1)" in text and "\n" not in text
        assert first.read_message(1.0) is not None  # the first client is served on
