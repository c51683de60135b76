"""The reference C++ library (libOpenIGTLink, through tests/cpp/igtl_peer.cxx) reads what the
virtual lab and the robot client really send, CRC-checks it with the library, and finds the
values that were sent.

* The peer as a client (``read``) of the lab's PLUS-style tracker server, in version 1 and after
  a version 2 GET_STATUS: every TRANSFORM and keep-alive passes the library's CRC check, and each
  matrix equals, float32 for float32, what our codec decodes from the same frame (same device and
  timestamp) on a second connection; the target is the lab's target exactly, the DRFs are within
  the marker noise of their true poses.
* The peer as a client of the twin's robot end (``RobotServer``) while ``IgtlRobot`` moves the
  arm: CURRENT_POSITION and CURRENT_JOINTS pass the CRC check, equal what our codec decodes of the
  same cycle, and each pose is the controller's FK of the joints streamed with it.
* The peer as the robot (``receive``, with one CURRENT_POSITION sent first) for ``IgtlRobot``:
  the SESSION CLAIM of connecting, the GET_STATUS, the TGT_1 TRANSFORM with the commanded matrix
  and the CMD_2 STOP that follows the missing ACK, all passing the library's CRC check.

Without the library these tests skip, saying why; with ``TRACKLOOP_REQUIRE_IGTL_CPP=1`` they fail
(the build fixture is test_igtl_cpp.py's). Every server listens on 127.0.0.1, port 0; every
wait is bounded.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import test_igtl_cpp
from test_igtl_cpp import f32

from trackloop.errors import RobotError
from trackloop.geometry import transforms as tf
from trackloop.hardware.igtl import Message, Text, Transform
from trackloop.hardware.robot_link import (
    CURRENT_JOINTS,
    CURRENT_POSITION,
    CURRENT_STATUS,
    IgtlRobot,
    RobotLinkConfig,
    parse_joints,
)
from trackloop.hardware.robot_server import RobotServer
from trackloop.hardware.transport import IgtlStream, connect
from trackloop.hardware.virtual_lab import (
    RobotServerSettings,
    SceneSettings,
    TrackerServerSettings,
    VirtualLab,
    VirtualLabConfig,
    lab_twin,
)
from trackloop.models import robot_twin as twin
from trackloop.models.kinematics import fk
from trackloop.models.lab import build_scene

from conftest import pose_error

#: The peer built against the installed library (test_igtl_cpp.py's fixture: skips, saying why,
#: without the library; fails instead with TRACKLOOP_REQUIRE_IGTL_CPP=1).
peer = test_igtl_cpp.peer

TIMEOUT_S = 15.0  # every peer run, whatever happens
DEVICES = ("ToolToTracker", "ReferenceToTracker", "TargetToTracker")
Key = tuple[str, int]  # (device, raw 32.32 timestamp): one frame of one device


def key(d: dict[str, Any]) -> Key:
    return (d["device"], (d["sec"] << 32) | d["frac"])


def as_f32(matrix: Any) -> np.ndarray:
    """The peer prints float32 with 9 significant digits: exact once read back as float32."""
    return np.array(matrix, dtype=np.float32)


def wait_for(cond: Callable[[], bool], timeout_s: float = 2.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.005)


def read_with_peers(
    peer: Path,
    port: int,
    runs: Sequence[Sequence[object]],
    observer: IgtlStream,
    during: Callable[[], None] | None = None,
    warmup: int = 0,
) -> tuple[list[list[dict[str, Any]]], dict[Key, Message]]:
    """Run ``igtl_peer read 127.0.0.1 PORT *run`` for each run at once while ``observer`` (our
    codec, connected before them) reads the same server; ``during()`` runs once every peer has
    printed ``warmup`` messages. Returns each peer's JSON lines and the observer's messages by
    (device, stamp)."""
    seen: dict[Key, Message] = {}

    def take(timeout_s: float) -> None:
        m = observer.read_message(timeout_s)
        if m is not None:
            seen.setdefault((m.device, m.header.timestamp_raw), m)

    procs = [
        subprocess.Popen(
            [str(peer), "read", "127.0.0.1", str(port), *map(str, run)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for run in runs
    ]
    outs: list[list[str]] = [[] for _ in procs]
    warm = [threading.Event() for _ in procs]

    def collect(p: subprocess.Popen[str], lines: list[str], warmed: threading.Event) -> None:
        assert p.stdout is not None
        for line in p.stdout:  # ends when the peer exits (it times out by itself)
            lines.append(line)
            if len(lines) >= warmup:
                warmed.set()
        warmed.set()

    readers = [
        threading.Thread(target=collect, args=args, daemon=True)
        for args in zip(procs, outs, warm, strict=True)
    ]
    for t in readers:
        t.start()
    try:
        for w in warm:
            assert w.wait(TIMEOUT_S), "igtl_peer read printed nothing in time"
        if during is not None:
            during()
        deadline = time.monotonic() + TIMEOUT_S
        while any(p.poll() is None for p in procs):
            assert time.monotonic() < deadline, "igtl_peer read did not end in time"
            take(0.01)
        end = time.monotonic() + 0.3  # what was sent to the peers is in the observer's socket too
        while (left := end - time.monotonic()) > 0:
            take(left)
        for p, t in zip(procs, readers, strict=True):
            t.join(TIMEOUT_S)
            assert p.stderr is not None
            assert p.wait(TIMEOUT_S) == 0, f"igtl_peer read failed: {p.stderr.read()}"
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=5)
            for f in (p.stdout, p.stderr):
                if f is not None:
                    f.close()
    results = [[json.loads(line) for line in lines] for lines in outs]
    return results, seen


def assert_same_values(lines: list[dict[str, Any]], seen: dict[Key, Message]) -> int:
    """Every TRANSFORM and STRING the library decoded equals what our codec decoded from the
    same frame on the other connection; returns how many were compared."""
    compared = 0
    for d in lines:
        if d["type"] not in ("TRANSFORM", "STRING"):
            continue
        ours = seen.get(key(d))
        assert ours is not None, f"{d['device']} of {key(d)[1]:#x}: not seen by our client"
        if d["type"] == "TRANSFORM":
            assert isinstance(ours.content, Transform)
            assert np.array_equal(as_f32(d["matrix"]), ours.content.matrix.astype(np.float32)), d
        else:
            assert isinstance(ours.content, Text)
            assert d["string"]["text"] == ours.content.text
        compared += 1
    return compared


# ---------------------------------------------------------------------------------------------
# The lab's tracker stream
# ---------------------------------------------------------------------------------------------


def test_the_library_reads_the_lab_tracker_stream_crc_checked_with_the_values_sent(peer: Path):
    cfg = VirtualLabConfig(
        scene=SceneSettings(seed=5),
        # 40 Hz frames and a 10 ms keep-alive: keep-alive STATUS messages between the frames
        tracker_server=TrackerServerSettings(port=0, rate_hz=40.0, keepalive_s=0.01),
        robot_server=RobotServerSettings(port=0),
    )
    n = 40
    with VirtualLab(cfg) as lab, connect("127.0.0.1", lab.tracker_port) as observer:
        wait_for(lambda: len(lab.tracker_server.clients) == 1)
        (v1, v2), seen = read_with_peers(
            peer, lab.tracker_port, [(n, 5000), (n, 5000, 2)], observer
        )
        truth = {
            "ToolToTracker": lab.true_T_tracker_tool(),
            "ReferenceToTracker": lab.scene.T_tracker_basedrf,
        }
        target = lab.T_tracker_target
    now = time.time()
    for lines in (v1, v2):
        assert len(lines) == n
        assert all(d["crc_ok"] for d in lines), [d for d in lines if not d["crc_ok"]]
        poses = [d for d in lines if d["type"] == "TRANSFORM"]
        assert {d["device"] for d in poses} == set(DEVICES)
        assert assert_same_values(lines, seen) == len(poses) >= 15
        for d in poses:
            assert abs(d["sec"] - now) < 10  # UTC seconds
            M = as_f32(d["matrix"]).astype(np.float64)
            assert np.array_equal(M[3], [0, 0, 0, 1])
            if d["device"] == "TargetToTracker":  # noise-free: exactly the lab's target
                assert np.array_equal(as_f32(d["matrix"]), target.astype(np.float32))
            else:  # measured: within the marker noise of the truth, and not the truth itself
                mm, deg = pose_error(M, truth[d["device"]])
                assert 0 < mm[0] < 0.5 and deg[0] < 1.0, (d["device"], mm, deg)
        drf = [as_f32(d["matrix"]).tobytes() for d in poses if d["device"] == "ToolToTracker"]
        assert len(set(drf)) == len(drf)  # a new noise draw each frame
        keep = [d for d in lines if d["type"] == "STATUS"]
        assert keep, "no keep-alive STATUS read"
        for d in keep:
            assert d["device"] == ""
            assert d["status"] == {"code": 1, "subcode": 0, "error_name": "", "message": ""}
    assert {d["version"] for d in v1} == {1} and all("metadata" not in d for d in v1)
    # v2 once the server has read the peer's v2 GET_STATUS, then v2 for good
    versions = [d["version"] for d in v2]
    assert versions == sorted(versions) and versions[-1] == 2
    for d in v2:
        if d["version"] == 2 and d["type"] == "TRANSFORM":
            assert d["metadata"] == {"TransformStatus": "OK"} and d["message_id"] == 0


# ---------------------------------------------------------------------------------------------
# The robot end's stream, while the robot client moves the arm
# ---------------------------------------------------------------------------------------------


def make_twin(seed: int = 2) -> twin.TwinRobot:
    return lab_twin(build_scene(), seed=seed)


def test_the_library_reads_the_robot_stream_while_the_client_moves_the_arm(peer: Path):
    arm = make_twin()
    T0 = arm.pose()
    T1 = tf.compose(T0, tf.pose_from_rotvec(np.radians([0.0, 3.0, 1.0]), [8.0, -4.0, 6.0]))
    n = 120  # joints + pose at 100 Hz: about 0.6 s
    with (
        RobotServer(arm, port=0, rate_hz=100.0, move_duration_s=0.2) as server,
        connect("127.0.0.1", server.port) as observer,
        IgtlRobot(
            RobotLinkConfig(port=server.port, ack_timeout_s=0.5, move_timeout_s=3.0)
        ) as robot,
    ):
        wait_for(lambda: len(server.clients) == 2)

        def move() -> None:  # once both peers have read the arm at rest: it moves as they read
            robot.move(T1)

        (v1, v2), seen = read_with_peers(
            peer,
            server.port,
            [(n, 5000), (n, 5000, 2, CURRENT_STATUS)],
            observer,
            during=move,
            warmup=10,
        )
    assert arm.moves == 1
    for lines in (v1, v2):
        assert len(lines) == n
        assert all(d["crc_ok"] for d in lines), [d for d in lines if not d["crc_ok"]]
        streamed = [d for d in lines if d["device"] in (CURRENT_POSITION, CURRENT_JOINTS)]
        assert assert_same_values(lines, seen) == len(streamed)
        joints = {key(d)[1]: d["string"]["text"] for d in lines if d["device"] == CURRENT_JOINTS}
        poses = [d for d in lines if d["device"] == CURRENT_POSITION]
        assert len(poses) >= 50
        for d in poses:
            assert d["type"] == "TRANSFORM"
            text = joints.get(key(d)[1])
            if text is None:  # the peer's first message may be the pose of a cycle
                continue
            # the pose the controller streamed is the nominal FK of the joints of its cycle
            q = parse_joints(text)
            assert np.array_equal(as_f32(d["matrix"]), fk(arm.nominal, q).astype(np.float32))
        distinct = {as_f32(d["matrix"]).tobytes() for d in poses}
        assert len(distinct) >= 5, "the peer did not see the arm move"
        ends = (as_f32(poses[0]["matrix"]), as_f32(poses[-1]["matrix"]))
        assert np.array_equal(ends[0], T0.astype(np.float32))  # at rest before the move
        mm, deg = pose_error(ends[1].astype(np.float64), T1)  # settled at the target after it
        assert mm[0] < 1e-3 and deg[0] < 1e-3
        statuses = [d for d in lines if d["type"] == "STATUS"]
        assert statuses and all(d["device"] == CURRENT_STATUS for d in statuses)
        # the greeting (and the answer to the v2 peer's GET_STATUS): idle, or moving to TGT_1
        for d in statuses:
            s = d["status"]
            assert (s["code"], s["error_name"]) in ((1, "IDLE"), (6, "MOVING")), s
    assert {d["version"] for d in v1} == {1}
    assert v2[-1]["version"] == 2
    assert any(d["device"] == CURRENT_STATUS and d["version"] == 2 for d in v2)  # its answer


# ---------------------------------------------------------------------------------------------
# The robot client's own bytes, read by the library acting as the robot
# ---------------------------------------------------------------------------------------------


def test_the_library_reads_the_robot_clients_target_and_stop_crc_checked(peer: Path):
    greet = make_twin().pose()  # the CURRENT_POSITION the stand-in sends on connecting
    target = tf.compose(greet, tf.pose_from_rotvec(np.radians([-2.0, 1.0, 4.0]), [3.5, 1.25, -7]))
    proc = subprocess.Popen(
        [str(peer), "receive", "127.0.0.1", "0", "4", "5000", CURRENT_POSITION, *f32(greet[:3])],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first, "igtl_peer receive did not start (see its stderr)"
        port = json.loads(first)["listening"]
        cfg = RobotLinkConfig(port=port, ack_timeout_s=0.2, move_timeout_s=0.5, pose_timeout_s=10.0)
        with IgtlRobot(cfg) as robot:
            # the library's CURRENT_POSITION, as our client reads it
            assert np.array_equal(robot.pose(), greet.astype(np.float32).astype(np.float64))
            with pytest.raises(RobotError, match=r"no STATUS CURRENT_STATUS within 0\.2 s"):
                robot.status()  # the stand-in does not answer: expected
            t0 = time.monotonic()
            with pytest.raises(RobotError, match=r"no ACK_1 within 0\.2 s .*STOP sent"):
                robot.move(target)  # nor acknowledge
            assert time.monotonic() - t0 < 0.2 + 0.15
            out, err = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    assert proc.returncode == 0, err
    claim, query, tgt, stop = (json.loads(line) for line in out.splitlines())
    for d in (claim, query, tgt, stop):
        assert d["crc_ok"] and d["version"] == 1
    # the claim of connecting; unanswered (no session ownership there), the client goes on
    assert (claim["type"], claim["device"]) == ("STRING", "SESSION")
    assert claim["string"] == {"encoding": 3, "text": "CLAIM"}
    assert (query["type"], query["device"], query["body_size"]) == ("GET_STATUS", CURRENT_STATUS, 0)
    assert (tgt["type"], tgt["device"], tgt["body_size"]) == ("TRANSFORM", "TGT_1", 48)
    assert np.array_equal(as_f32(tgt["matrix"]), target.astype(np.float32))
    assert abs(tgt["sec"] - time.time()) < 10
    assert (stop["type"], stop["device"]) == ("STRING", "CMD_2")
    assert stop["string"] == {"encoding": 3, "text": "STOP"}


def test_our_tracker_link_reads_a_transform_the_library_sends(peer: Path):
    """(a) of the issue: the library packs and sends ``ToolToTracker`` (the peer as a server);
    ``IgtlTracker`` reads it through its own client path, value for value (float32)."""
    from trackloop.hardware.tracker_link import IgtlTracker

    T_tracker_tool = tf.pose_from_rotvec(np.radians([10.0, -20.0, 30.0]), [120.5, -33.25, 1800.0])
    proc = subprocess.Popen(
        [
            str(peer),
            "receive",
            "127.0.0.1",
            "0",
            "1",
            "5000",
            "ToolToTracker",
            *f32(T_tracker_tool[:3]),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first, "igtl_peer receive did not start (see its stderr)"
        port = json.loads(first)["listening"]
        with IgtlTracker(port=port, frame_timeout_s=2.0) as tracker:
            frame = tracker.read_frame(timeout_s=2.0)
        out, err = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    assert frame is not None and frame.kind == "ok" and frame.device == "ToolToTracker"
    assert np.array_equal(frame.T, T_tracker_tool.astype(np.float32).astype(np.float64))
    assert proc.returncode == 0, err
    (query,) = (json.loads(line) for line in out.splitlines())  # our handshake, CRC-checked
    assert query["crc_ok"] and query["type"] == "GET_STATUS"
