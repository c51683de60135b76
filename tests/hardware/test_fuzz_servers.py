"""Hostile input at every socket trackloop listens on or reads from, beyond the codec's own fuzz
tests (test_igtl_fuzz.py, whose malformed messages are reused here):

* the virtual lab's PLUS-style tracker server and the twin's robot end (``RobotServer``) get
  malformed, truncated, oversized, wrong-CRC, wrong-type, wrong-version and slow-drip messages
  from hostile clients: each hostile client is dropped at once (a stalled one within the
  message timeout) with its reason logged, and the server goes on serving its good clients (the
  tracker stream without a gap, a move in progress settles, the next move works);
* the robot end never moves on a corrupted or malformed target, and stops a move whose client
  turns hostile;
* ``IgtlRobot`` against a hostile robot (garbage or wrong-CRC messages instead of
  CURRENT_POSITION, ACK or STATUS; a wrong-CRC CURRENT_POSITION carrying the target): a
  ``RobotError`` within its timeouts, the reason logged, and ``pose()`` never returns a pose
  from a bad message;
* ``IgtlTracker`` against a hostile PLUS: a wrong-CRC TRANSFORM that would be a valid pose never
  comes out of ``measure()``, alone or averaged in; other bad frames end in ``NoMeasurement``
  within the documented bound.

Every server listens on 127.0.0.1, port 0, stops by itself, and every wait is bounded."""

from __future__ import annotations

import contextlib
import functools
import logging
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from test_igtl_fuzz import CASES, EYE, frame, v2_body, valid_messages

from trackloop.errors import NoMeasurement, RobotError
from trackloop.geometry import transforms as tf
from trackloop.hardware.igtl import (
    HEADER_SIZE,
    IgtlError,
    Message,
    Status,
    Text,
    Transform,
    decode,
    decode_header,
    encode_request,
    encode_status,
    encode_string,
    encode_transform,
)
from trackloop.hardware.robot_link import (
    CURRENT_POSITION,
    CURRENT_STATUS,
    IgtlRobot,
    RobotLinkConfig,
    parse_id,
)
from trackloop.hardware.robot_server import RobotServer
from trackloop.hardware.tracker_link import IgtlTracker, TrackerLinkError
from trackloop.hardware.transport import DEFAULT_MESSAGE_TIMEOUT_S, IgtlStream, connect
from trackloop.hardware.virtual_lab import (
    RobotServerSettings,
    TrackerServerSettings,
    VirtualLab,
    VirtualLabConfig,
    lab_twin,
)
from trackloop.models import robot_twin as twin
from trackloop.models.lab import build_scene

from conftest import pose_error

#: Tight timeouts between a server and a client in one process: no GC pause between them.
pytestmark = pytest.mark.usefixtures("frozen_heap")

MARGIN = 0.5  # slack for a loaded CI machine, s
T_STAMP = 1_700_000_000.0  # tracker clock of the hostile PLUS, UTC seconds


def bad_crc(wire: bytes) -> bytes:
    """``wire`` with its last body byte flipped: a valid header, a CRC that does not match."""
    assert len(wire) > HEADER_SIZE
    return wire[:-1] + bytes([wire[-1] ^ 0x5A])


def reason_text(wire: bytes) -> str:
    """What the codec says is wrong with ``wire`` (the servers log exactly this)."""
    with pytest.raises(IgtlError) as info:
        if len(wire) >= HEADER_SIZE and decode_header_ok(wire):
            decode(wire[:HEADER_SIZE], wire[HEADER_SIZE:])
        else:
            decode_header(wire[:2].ljust(HEADER_SIZE, b"\0"))
    return str(info.value)


def decode_header_ok(wire: bytes) -> bool:
    return int.from_bytes(wire[:2], "big") in (1, 2)


def messages_in(data: bytes) -> list[Message]:
    """The whole messages at the start of ``data`` (what a hostile client was sent)."""
    out: list[Message] = []
    while len(data) >= HEADER_SIZE:
        h = decode_header(data[:HEADER_SIZE])
        end = HEADER_SIZE + h.body_size
        if len(data) < end:
            break
        out.append(decode(data[:HEADER_SIZE], data[HEADER_SIZE:end]))
        data = data[end:]
    return out


def logged(caplog: pytest.LogCaptureFixture, *parts: str) -> bool:
    return any(all(p in r.getMessage() for p in parts) for r in caplog.records)


# ---------------------------------------------------------------------------------------------
# Hostile clients
# ---------------------------------------------------------------------------------------------


def hostile_client(
    port: int, chunks: list[bytes], gap_s: float = 0.0, shut: bool = False, limit_s: float = 2.0
) -> tuple[bool, float, str, bytes]:
    """Connect, send ``chunks`` ``gap_s`` apart (reading meanwhile), optionally shut the sending
    side, and read until the server drops the connection. Returns (dropped, seconds from the
    first byte sent to the drop, this client's address as the server names it, what the server
    sent)."""
    got = bytearray()
    with socket.create_connection(("127.0.0.1", port), timeout=limit_s) as s:
        who = "{}:{}".format(*s.getsockname())
        t0 = time.monotonic()
        deadline = t0 + limit_s
        pending = list(chunks)
        next_send = t0
        while time.monotonic() < deadline:
            if pending and time.monotonic() >= next_send:
                try:
                    s.sendall(pending.pop(0))
                except OSError:  # dropped while we were still sending
                    return True, time.monotonic() - t0, who, bytes(got)
                next_send = time.monotonic() + gap_s
                if not pending and shut:
                    s.shutdown(socket.SHUT_WR)
            wait = max(0.001, min(deadline, next_send if pending else deadline) - time.monotonic())
            s.settimeout(wait)
            try:
                data = s.recv(65536)
            except TimeoutError:
                continue
            except OSError:  # reset: dropped with our bytes unread
                return True, time.monotonic() - t0, who, bytes(got)
            if not data:
                return True, time.monotonic() - t0, who, bytes(got)
            got += data
    return False, time.monotonic() - t0, who, bytes(got)


GOOD = encode_transform("Stylus", tf.pose_from_rotvec([0.1, 0.2, 0.3], [1.0, 2.0, 3.0]), 1.0)
#: Malformed messages refused as soon as they are whole (all of test_igtl_fuzz's but the two that
#: are incomplete on a stream), and more: garbage, oversized headers, a wrong-CRC target.
REFUSED: dict[str, bytes] = {
    name: wire
    for name, (wire, _) in CASES.items()
    if name not in ("truncated body", "trailing bytes")
}
REFUSED.update(
    {
        "a TLS ClientHello": b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + bytes(range(64)),
        "random bytes": bytes([0xA7]) + np.random.default_rng(7).bytes(99),
        "TRANSFORM header of 1 TiB": frame(b"", body_size=1 << 40)[:HEADER_SIZE],
        "TGT_1 with a wrong CRC": bad_crc(
            encode_transform("TGT_1", tf.pose_from_rotvec([0.0, 0.1, 0.0], [400.0, 0, 300]), 1.0)
        ),
        "v2 TGT_1 with a wrong CRC": bad_crc(
            encode_transform("TGT_1", np.eye(4), 1.0, version=2, metadata={"k": "v"})
        ),
        "a good message, then one of version 3": GOOD + frame(EYE, version=3),
    }
)
#: Messages that stall on a stream: (chunks, gap between them, s); dropped after the message
#: timeout counted from their first byte.
STALLED: dict[str, tuple[list[bytes], float]] = {
    "slow drip, a byte every 50 ms": ([GOOD[i : i + 1] for i in range(len(GOOD))], 0.05),
    "body cut short, link left open": ([GOOD[:-5]], 0.0),
    "a message and one byte more": ([GOOD + b"\0"], 0.0),
}


def settle(clients: Callable[[], int], at_most: int) -> None:
    """Wait (bounded) until the server has at most ``at_most`` clients: a dropped client leaves
    its list a moment after its connection is closed, and a full list refuses new ones."""
    deadline = time.monotonic() + 2.0
    while clients() > at_most and time.monotonic() < deadline:
        time.sleep(0.002)


def run_hostile_clients(
    port: int, caplog: pytest.LogCaptureFixture, clients: Callable[[], int]
) -> None:
    """Every hostile client of REFUSED and STALLED (these at once, in threads) at ``port``:
    each dropped in time, with its reason logged. ``clients()``: how many the server has."""
    baseline = clients()
    stalled: dict[str, tuple[bool, float, str, bytes]] = {}

    def stall(name: str, chunks: list[bytes], gap_s: float) -> None:
        stalled[name] = hostile_client(port, chunks, gap_s, limit_s=DEFAULT_MESSAGE_TIMEOUT_S + 1)

    threads = [
        threading.Thread(target=stall, args=(name, *case), daemon=True)
        for name, case in STALLED.items()
    ]
    for t in threads:
        t.start()
    for name, wire in REFUSED.items():
        settle(clients, baseline + len(STALLED))
        dropped, elapsed, who, _ = hostile_client(port, [wire], limit_s=1.0)
        assert dropped and elapsed < 0.3 + MARGIN, (name, dropped, elapsed)
        why = reason_text(wire[len(GOOD) :] if name.startswith("a good message") else wire)
        assert not logged(caplog, "refusing"), "a hostile client was refused: the list was full"
        assert logged(caplog, f"dropping OpenIGTLink client: {who}: {why}"), (name, why)
    # cut in the middle of a message, then closed: gone at once, and said so
    settle(clients, baseline + len(STALLED))
    dropped, elapsed, who, _ = hostile_client(port, [GOOD[:70]], shut=True, limit_s=1.0)
    assert dropped and elapsed < 0.3 + MARGIN
    assert logged(caplog, "OpenIGTLink client gone", who, "in the middle of a message")
    for t in threads:
        t.join(DEFAULT_MESSAGE_TIMEOUT_S + 2)
    for name, (dropped, elapsed, who, _) in stalled.items():
        assert dropped, name
        assert DEFAULT_MESSAGE_TIMEOUT_S - 0.05 <= elapsed < DEFAULT_MESSAGE_TIMEOUT_S + MARGIN, (
            name,
            elapsed,
        )
        assert logged(caplog, f"dropping OpenIGTLink client: {who}: ", "not whole 1 s after"), name


@pytest.fixture
def caplog_info(caplog: pytest.LogCaptureFixture) -> pytest.LogCaptureFixture:
    caplog.set_level(logging.INFO, logger="trackloop")
    return caplog


# ---------------------------------------------------------------------------------------------
# The lab's tracker server
# ---------------------------------------------------------------------------------------------


def lab_config(tracker_rate_hz: float = 50.0) -> VirtualLabConfig:
    return VirtualLabConfig(
        tracker_server=TrackerServerSettings(port=0, rate_hz=tracker_rate_hz),
        robot_server=RobotServerSettings(port=0, rate_hz=100.0, move_duration_s=0.3),
    )


class Watcher:
    """A good client reading a server in a thread: the arrival time of every message."""

    def __init__(self, port: int) -> None:
        self.stream = connect("127.0.0.1", port)
        self.times: list[float] = []
        self.types: set[str] = set()
        self.error: IgtlError | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        deadline = time.monotonic() + 20.0
        while not self._stop.is_set() and time.monotonic() < deadline:
            try:
                m = self.stream.read_message(0.05)
            except IgtlError as exc:
                self.error = exc
                return
            if m is not None:
                self.times.append(time.monotonic())
                self.types.add(m.type)

    def stop(self) -> float:
        """Stop; the longest gap between two messages, s."""
        self._stop.set()
        self._thread.join(2.0)
        self.stream.close()
        assert self.error is None, self.error
        assert len(self.times) >= 2
        return float(np.max(np.diff(self.times)))


def test_tracker_server_drops_hostile_clients_and_streams_on(caplog_info):
    with VirtualLab(lab_config()) as lab:
        watcher = Watcher(lab.tracker_port)
        t0 = time.monotonic()
        run_hostile_clients(lab.tracker_port, caplog_info, lambda: len(lab.tracker_server.clients))
        fuzz_s = time.monotonic() - t0
        gap = watcher.stop()
        # the good client got the 50 Hz stream all along (a frame every 20 ms)
        assert gap < MARGIN, gap  # never held up by a hostile client (a stall is 1 s)
        assert len(watcher.times) >= 0.5 * 50 * fuzz_s and watcher.types == {"TRANSFORM"}
        # and a new client measures the tool as before
        with IgtlTracker("127.0.0.1", lab.tracker_port, frame_timeout_s=0.5) as tr:
            m = tr.measure()
        assert m is not None
        mm, deg = pose_error(m.T_tracker_tool, lab.true_T_tracker_tool())
        assert mm[0] < 0.5 and deg[0] < 1.0


def test_tracker_server_ignores_well_formed_messages_it_has_no_use_for(caplog_info):
    """Unknown types, a target, a STRING, a v2 query with metadata: ignored, the client kept
    and still answered."""
    odd = [
        frame(b"\0" * 100, type_=b"IMAGE"),
        encode_transform("TGT_1", np.eye(4), 1.0),
        encode_string("CMD_1", "<Command Name='Start'/>", 1.0),
        encode_status("ToolToTracker", 3, 1.0, error_name="PANIC"),
        frame(b"\0\0\0\x32" + b"\0" * 32, type_=b"STT_TDATA", device=b""),  # start tracking
        encode_request("STP_TDATA", "", 1.0),
        encode_request(
            "GET_STATUS", "x" * 30, 1.0, version=2, metadata={"IGTL_DEVICE_NAME": "x" * 30}
        ),
    ]
    with (
        VirtualLab(lab_config(tracker_rate_hz=20.0)) as lab,
        connect("127.0.0.1", lab.tracker_port) as s,
    ):
        for wire in odd:
            s.send(wire)
        got: list[Message] = []
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline and not any(m.type == "STATUS" for m in got):
            m = s.read_message(0.05)
            if m is not None:
                got.append(m)
        answer = [m for m in got if m.type == "STATUS"]
        assert answer and answer[0].device == "x" * 30 and answer[0].version == 2
        assert len(lab.tracker_server.clients) == 1
    assert not logged(caplog_info, "dropping")


# ---------------------------------------------------------------------------------------------
# The twin's robot end
# ---------------------------------------------------------------------------------------------


NAN_POSE = np.eye(4)
NAN_POSE[:3, :] = np.nan


def make_twin(seed: int = 3) -> twin.TwinRobot:
    return lab_twin(build_scene(), seed=seed)


def nudge(T: np.ndarray, mm: float = 5.0) -> np.ndarray:
    return tf.compose(T, tf.pose_from_rotvec(np.radians([0.0, 2.0, 0.0]), [mm, 0.0, -mm]))


def robot_config(port: int, **kw: Any) -> RobotLinkConfig:
    base: dict[str, Any] = dict(
        port=port,
        connect_timeout_s=1.0,
        ack_timeout_s=0.3,
        move_timeout_s=2.0,
        pose_timeout_s=0.3,
        heartbeat_s=0.1,
    )
    return RobotLinkConfig(**{**base, **kw})


def test_robot_server_drops_hostile_clients_while_a_move_settles(caplog_info):
    arm = make_twin()
    with (
        RobotServer(arm, port=0, rate_hz=100.0, move_duration_s=0.3) as server,
        IgtlRobot(robot_config(server.port)) as robot,
    ):
        T0 = robot.pose()
        outcome: list[BaseException | None] = []

        def move() -> None:
            try:
                robot.move(nudge(T0))
                outcome.append(None)
            except BaseException as exc:
                outcome.append(exc)

        mover = threading.Thread(target=move, daemon=True)
        mover.start()
        run_hostile_clients(server.port, caplog_info, lambda: len(server.clients))
        mover.join(3.0)
        assert outcome == [None]  # the move in progress settled
        robot.pose()  # the stream is fresh
        robot.move(T0)  # and the next move works
        assert arm.moves == 2
        assert [o.code for o in server.outcomes] == [1, 1]
        assert pose_error(arm.pose(), T0)[0][0] < 1e-6


def read_replies(
    s: IgtlStream, until: Callable[[Message], bool], timeout_s: float = 1.0
) -> list[Message]:
    """What the robot end sent besides its stream, up to ``until`` (or ``timeout_s``)."""
    got: list[Message] = []
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        m = s.read_message(left)
        if m is None or m.device in (CURRENT_POSITION, "CURRENT_JOINTS"):
            continue
        got.append(m)
        if until(m):
            break
    return got


def final_of(i: int) -> Callable[[Message], bool]:
    return lambda m: m.device == f"MOVE_{i}" and isinstance(m.content, Status)


def test_robot_end_never_moves_on_a_corrupted_or_malformed_target(caplog_info):
    arm = make_twin()
    with RobotServer(arm, port=0, rate_hz=100.0, move_duration_s=0.05) as server:
        q0 = arm.joints()
        T = nudge(arm.pose(), 20.0)  # reachable: a move, were the message taken
        corrupted = {
            "wrong CRC": bad_crc(encode_transform("TGT_1", T, time.time())),
            "v2, wrong CRC": bad_crc(
                encode_transform("TGT_1", T, time.time(), version=2, metadata={"a": "b"})
            ),
            "47 bytes": frame(encode_transform("TGT_1", T, 1.0)[HEADER_SIZE:-1], device=b"TGT_1"),
            "version 3": frame(
                encode_transform("TGT_1", T, 1.0)[HEADER_SIZE:], device=b"TGT_1", version=3
            ),
            "v2 metadata naming another device": frame(
                v2_body(
                    encode_transform("TGT_1", T, 1.0)[HEADER_SIZE:],
                    [(b"IGTL_DEVICE_NAME", 3, b"TGT_2")],
                ),
                device=b"TGT_1",
                version=2,
            ),
        }
        for name, wire in corrupted.items():
            dropped, elapsed, who, sent = hostile_client(server.port, [wire], limit_s=1.0)
            assert dropped and elapsed < 0.3 + MARGIN, name
            assert not [m.device for m in messages_in(sent) if m.device.startswith("ACK_")], name
            assert logged(caplog_info, f"dropping OpenIGTLink client: {who}: {reason_text(wire)}")
        # a body cut short and the link closed: the rest of the target never comes
        dropped, _, who, sent = hostile_client(
            server.port, [corrupted["wrong CRC"][:80]], shut=True
        )
        assert dropped and logged(caplog_info, "client gone", who, "middle of a message")
        time.sleep(0.1)
        assert arm.moves == 0 and np.array_equal(arm.joints(), q0) and not server.outcomes

        # well-formed but wrong: refused with a final status, or ignored, never moved
        with connect("127.0.0.1", server.port) as s:
            read_replies(s, lambda m: m.device == CURRENT_STATUS)  # the greeting first
            bad_values = {
                1: encode_transform("TGT_1", NAN_POSE, 1.0, allow_nonfinite=True),
                2: encode_transform("TGT_2", np.diag([2.0, 2.0, 2.0, 1.0]), 1.0),  # not rigid
                3: encode_transform("TGT_3", tf.make_pose(np.eye(3), [1e30, 0, 0]), 1.0),
                4: encode_transform("TGT_4", T + np.diag([0, 0, 1e-2, 0]), 1.0),  # 1e-2 off
                5: encode_transform("TGT_5", T @ np.diag([1.0, 1.0, -1.0, 1.0]), 1.0),  # mirror
            }
            expect = {
                1: (12, "BAD_TARGET"),
                2: (12, "BAD_TARGET"),
                3: (4, "UNREACHABLE"),
                4: (12, "BAD_TARGET"),
                5: (12, "BAD_TARGET"),
            }
            for i, wire in bad_values.items():
                s.send(wire)
                got = read_replies(s, final_of(i))
                assert [m.device for m in got] == [f"ACK_{i}", f"MOVE_{i}"], (i, got)
                st = got[-1].content
                assert isinstance(st, Status) and (st.code, st.error_name) == expect[i], (i, st)
            ignored = [
                encode_transform("TGT_01", T, 1.0),  # not an id
                encode_transform("TGT_x", T, 1.0),
                encode_transform("TGT_", T, 1.0),
                encode_transform("TGT_1234567890123456", T, 1.0),  # 16 digits
                encode_string("TGT_5", "move there", 1.0),  # a target of the wrong type
                encode_status("TGT_6", 1, 1.0),
                encode_transform("CMD_7", T, 1.0),  # a command of the wrong type
                frame(
                    encode_transform("TGT_8", T, 1.0)[HEADER_SIZE:],
                    type_=b"POSITION",
                    device=b"TGT_8",
                ),
            ]
            for wire in ignored:
                s.send(wire)
            s.send(encode_transform("TGT_2", T, 1.0))  # a valid pose, an id not above the last
            got = read_replies(s, final_of(2))
            assert [m.device for m in got] == ["ACK_2", "MOVE_2"], got  # nothing for the others
            st = got[-1].content
            assert isinstance(st, Status) and (st.code, st.error_name) == (12, "BAD_ID")
            assert arm.moves == 0 and np.array_equal(arm.joints(), q0)
            for dev in ("TGT_01", "TGT_x", "TGT_", "TGT_1234567890123456"):
                assert logged(caplog_info, f"ignoring {dev!r}", "expected TGT_<positive integer>")
            # the connection is still good: a valid target moves the arm
            s.send(encode_transform("TGT_9", T, time.time()))
            st = read_replies(s, final_of(9))[-1].content
            assert isinstance(st, Status) and st.ok
        assert arm.moves == 1 and pose_error(arm.pose(), T)[0][0] < 1e-3
        assert not logged(caplog_info, "on_message raised")


@functools.cache
def home_pose() -> np.ndarray:
    return make_twin().pose()


def targets_near_home() -> st.SearchStrategy[bytes]:
    """TGT_1 messages (v1, or v2 with metadata) a few mm and degrees from the arm's pose: each
    a move, if the robot end took it."""
    small = st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6)
    meta = st.dictionaries(st.text(min_size=1, max_size=8), st.text(max_size=8), max_size=3)
    return st.builds(
        lambda d, v, m: encode_transform(
            "TGT_1",
            tf.compose(home_pose(), tf.pose_from_rotvec(np.radians(d[:3]), d[3:])),
            time.time(),
            version=v,
            metadata=m if v == 2 else None,
        ),
        small,
        st.sampled_from([1, 2]),
        meta,
    )


@pytest.fixture(scope="module")
def robot_end() -> Iterator[tuple[RobotServer, twin.TwinRobot]]:
    arm = make_twin()
    with RobotServer(arm, port=0, rate_hz=50.0, move_duration_s=0.0) as server:
        yield server, arm


@given(st.one_of(targets_near_home(), valid_messages()), st.data())
def test_any_corruption_of_a_target_body_is_dropped_unanswered_and_never_moves_the_arm(
    robot_end: tuple[RobotServer, twin.TwinRobot], wire: bytes, data: st.DataObject
):
    server, arm = robot_end
    assume(len(wire) > HEADER_SIZE)  # a v1 query has no body to corrupt
    bad = bytearray(wire)
    bad[data.draw(st.integers(HEADER_SIZE, len(wire) - 1))] ^= data.draw(st.integers(1, 255))
    dropped, elapsed, _, sent = hostile_client(server.port, [bytes(bad)], limit_s=1.0)
    assert dropped and elapsed < 0.3 + MARGIN
    assert not [m for m in messages_in(sent) if m.device.startswith(("ACK_", "MOVE_"))]
    assert arm.moves == 0 and not server.outcomes


def test_an_uncorrupted_target_of_the_fuzz_moves_the_arm():
    """The control of the test above: the same targets, whole, are moves."""
    arm = make_twin()
    offset = tf.pose_from_rotvec(np.radians([3.0, -3.0, 3.0]), [3.0, 3.0, -3.0])
    T = tf.compose(home_pose(), offset)
    wire = encode_transform("TGT_1", T, time.time(), version=2, metadata={"k": "v"})
    with RobotServer(arm, port=0, rate_hz=50.0, move_duration_s=0.0) as server:
        with connect("127.0.0.1", server.port) as s:
            s.send(wire)
            st_ = read_replies(s, final_of(1))[-1].content
        assert isinstance(st_, Status) and st_.ok
    assert arm.moves == 1


def test_a_client_turning_hostile_mid_move_stops_the_arm(caplog_info):
    arm = make_twin()
    with RobotServer(arm, port=0, rate_hz=100.0, move_duration_s=0.5) as server:
        T0 = arm.pose()
        T = nudge(T0, 20.0)
        with connect("127.0.0.1", server.port) as s:
            s.send(encode_transform("TGT_1", T, time.time()))
            read_replies(s, lambda m: m.device == "ACK_1")
            time.sleep(0.1)
            s.send(bad_crc(encode_transform("TGT_2", T0, time.time())))
            t0 = time.monotonic()
            with pytest.raises(IgtlError):  # dropped
                while True:
                    s.read_message(0.5)
                    assert time.monotonic() - t0 < 1.0
        deadline = time.monotonic() + 1.0
        while server.moving and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not server.moving
        assert server.outcomes[-1].error_name == "CLIENT_LOST"
        d0, d1 = pose_error(arm.pose(), T0)[0][0], pose_error(arm.pose(), T)[0][0]
        assert d0 > 0.1 and d1 > 1.0  # stopped on the way, neither back nor at the target
        assert logged(caplog_info, "dropping OpenIGTLink client", "CRC-64")
        assert logged(caplog_info, "move 1 was stopped because its client disconnected")


# ---------------------------------------------------------------------------------------------
# Hostile servers: a scripted robot end, a scripted PLUS
# ---------------------------------------------------------------------------------------------


class Scripted:
    """A TCP server on 127.0.0.1, port 0, running ``script(k, stream, self)`` on its k-th
    connection (at most ``max_conns``), each in a thread; stops by itself after ``max_s``.
    ``received`` is what the clients sent, decoded."""

    def __init__(
        self,
        script: Callable[[int, IgtlStream, Scripted], None],
        max_conns: int = 8,
        max_s: float = 4.0,
    ) -> None:
        self.script = script
        self.max_conns = max_conns
        self.received: list[Message] = []
        self.connections = 0
        self.stop = threading.Event()
        self.end = time.monotonic() + max_s
        self._lsock = socket.create_server(("127.0.0.1", 0))
        self._lsock.settimeout(0.02)
        self.port: int = self._lsock.getsockname()[1]
        self._threads: list[threading.Thread] = []
        self._accept = threading.Thread(target=self._run, daemon=True)
        self._accept.start()

    def alive(self) -> bool:
        return not self.stop.is_set() and time.monotonic() < self.end

    def _run(self) -> None:
        try:
            while self.alive() and self.connections < self.max_conns:
                try:
                    conn, _ = self._lsock.accept()
                except TimeoutError:
                    continue
                stream = IgtlStream(conn, message_timeout_s=0.5, name=f"hostile-{self.connections}")
                t = threading.Thread(
                    target=self._serve, args=(self.connections, stream), daemon=True
                )
                self.connections += 1
                self._threads.append(t)
                t.start()
        finally:
            self._lsock.close()

    def _serve(self, k: int, stream: IgtlStream) -> None:
        try:
            self.script(k, stream, self)
        except IgtlError:
            pass  # the client went away
        finally:
            stream.close()

    def wait(
        self, stream: IgtlStream, what: Callable[[Message], bool], timeout_s: float = 2.0
    ) -> Message:
        """The next message from the client for which ``what`` is true."""
        deadline = min(self.end, time.monotonic() + timeout_s)
        while self.alive() and time.monotonic() < deadline:
            m = stream.read_message(0.02)
            if m is not None:
                self.received.append(m)
                if what(m):
                    return m
        raise IgtlError("closed", "script: the client did not send it")

    def idle(self, stream: IgtlStream, seconds: float = 2.0) -> None:
        """Read what the client sends until it goes (or ``seconds``)."""
        deadline = time.monotonic() + seconds
        while self.alive() and time.monotonic() < deadline:
            m = stream.read_message(0.02)
            if m is not None:
                self.received.append(m)

    def wait_received(self, what: Callable[[Message], bool], timeout_s: float = 1.0) -> Message:
        """The first message a client sent (read by a script) for which ``what`` is true."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in list(self.received):
                if what(m):
                    return m
            time.sleep(0.005)
        raise AssertionError(f"not received within {timeout_s} s: {self.received}")

    def close(self) -> None:
        self.stop.set()
        self._accept.join(2.0)
        for t in self._threads:
            t.join(2.0)

    def __enter__(self) -> Scripted:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- a hostile robot ------------------------------------------------------------------------

P0 = tf.pose_from_rotvec([0.0, np.pi, 0.0], [566.0, 0.0, 345.5])  # where the arm reports to be
P_BAD = tf.pose_from_rotvec([0.3, 0.0, 0.2], [150.0, -250.0, 600.0])  # rigid, but never sent right
T_CMD = nudge(P0, 3.0)  # what the client commands


def pos(T: np.ndarray, **kw: Any) -> bytes:
    return encode_transform(CURRENT_POSITION, T, time.time(), **kw)


def is_target(m: Message) -> bool:
    return m.device.startswith("TGT_")


def tgt_id(m: Message) -> int:
    i = parse_id(m.device, "TGT_")
    assert i is not None
    return i


RobotScript = Callable[[IgtlStream, Scripted], None]


def then_idle(*wires: bytes, gap_s: float = 0.0) -> RobotScript:
    def script(s: IgtlStream, srv: Scripted) -> None:
        for w in wires:
            s.send(w)
            time.sleep(gap_s)
        srv.idle(s)

    return script


def drip(wire: bytes, gap_s: float = 0.02) -> RobotScript:
    def script(s: IgtlStream, srv: Scripted) -> None:
        for i in range(len(wire)):
            if not srv.alive():
                return
            s.send(wire[i : i + 1])
            time.sleep(gap_s)

    return script


#: A robot end that never sends a good CURRENT_POSITION: (script, what RobotError says, whether
#: the link failed (a reason logged) or the client just waited out connect_timeout_s).
CONNECT_CASES: dict[str, tuple[RobotScript, str, bool]] = {
    "an HTTP answer instead of CURRENT_POSITION": (
        then_idle(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n" * 3),
        "header version",
        True,
    ),
    "CURRENT_POSITION with a wrong CRC": (then_idle(bad_crc(pos(P_BAD))), "CRC-64", True),
    "v2 CURRENT_POSITION with a wrong CRC": (
        then_idle(bad_crc(pos(P_BAD, version=2, metadata={"TransformStatus": "OK"}))),
        "CRC-64",
        True,
    ),
    "CURRENT_POSITION header of 1 TiB": (
        then_idle(frame(b"", device=b"CURRENT_POSITION", body_size=1 << 40)[:HEADER_SIZE]),
        "refused before reading it",
        True,
    ),
    "CURRENT_POSITION of header version 3": (
        then_idle(frame(pos(P_BAD)[HEADER_SIZE:], device=b"CURRENT_POSITION", version=3)),
        "header version 3",
        True,
    ),
    "CURRENT_POSITION of 47 bytes": (
        then_idle(frame(pos(P_BAD)[HEADER_SIZE:-1], device=b"CURRENT_POSITION")),
        "47",
        True,
    ),
    "CURRENT_POSITION cut short, then closed": (
        lambda s, srv: s.send(pos(P_BAD)[:80]),
        "middle of a message",
        True,
    ),
    "CURRENT_POSITION as a STRING": (
        then_idle(encode_string(CURRENT_POSITION, "1 0 0 0 1 0 0 0 1 566 0 345", 1.0)),
        "no CURRENT_POSITION within 0.2 s",
        False,
    ),
    "CURRENT_POSITION as a STATUS": (
        then_idle(encode_status(CURRENT_POSITION, 1, 1.0)),
        "no CURRENT_POSITION within 0.2 s",
        False,
    ),
    "CURRENT_POSITION dripped a byte at a time": (
        drip(pos(P_BAD)),
        "no CURRENT_POSITION within 0.2 s",
        False,
    ),
}


@pytest.mark.parametrize("case", list(CONNECT_CASES))
def test_robot_client_refuses_a_hostile_robot_on_connecting(case, caplog_info):
    script, says, link_failed = CONNECT_CASES[case]
    with Scripted(lambda k, s, srv: script(s, srv)) as srv:
        t0 = time.monotonic()
        with pytest.raises(RobotError, match=says):
            IgtlRobot(robot_config(srv.port, connect_timeout_s=0.2))
        elapsed = time.monotonic() - t0
    assert elapsed < (0.1 if link_failed else 0.2) + MARGIN, elapsed
    if link_failed:  # the reason is logged
        assert logged(caplog_info, f"127.0.0.1:{srv.port}: link", says)


def ack(i: int) -> bytes:
    return encode_string(f"ACK_{i}", "MOVE", time.time())


def move_ok(i: int) -> bytes:
    return encode_status(f"MOVE_{i}", 1, time.time(), message="settled")


CLOSE = b""  # in a robot end's answer: close the connection there


def on_target(respond: Callable[[int, Message], list[bytes]]) -> RobotScript:
    """A robot end that sends a good CURRENT_POSITION (P0), waits for the target and sends
    ``respond(id, target)``, then reads what the client sends until it goes."""

    def script(s: IgtlStream, srv: Scripted) -> None:
        s.send(pos(P0))
        tgt = srv.wait(s, is_target)
        for w in respond(tgt_id(tgt), tgt):
            if w == CLOSE:
                return
            s.send(w)
        srv.idle(s)

    return script


def target_of(m: Message) -> np.ndarray:
    assert isinstance(m.content, Transform)
    return m.content.matrix


#: A robot end that answers the target with bad messages: (answer, what RobotError says, whether
#: the link failed (reason logged) or the client timed out, whether it must send a STOP).
MOVE_CASES: dict[str, tuple[Callable[[int, Message], list[bytes]], str, bool, bool]] = {
    "ACK with a wrong CRC": (lambda i, m: [bad_crc(ack(i))], "CRC-64", True, False),
    "ACK echoing the target, wrong CRC": (
        lambda i, m: [bad_crc(encode_transform(f"ACK_{i}", target_of(m), 1.0))],
        "CRC-64",
        True,
        False,
    ),
    "garbage instead of the ACK": (
        lambda i, m: [b"\x00\x07" + b"x" * 60],
        "header version 7",
        True,
        False,
    ),
    "ACK, the target as CURRENT_POSITION with a wrong CRC, MOVE OK": (
        lambda i, m: [ack(i), bad_crc(pos(target_of(m))), move_ok(i)],
        "CRC-64",
        True,
        False,
    ),
    "ACK, P_BAD as CURRENT_POSITION with a wrong CRC, MOVE OK": (
        lambda i, m: [ack(i), bad_crc(pos(P_BAD)), move_ok(i)],
        "CRC-64",
        True,
        False,
    ),
    "ACK, MOVE OK with a wrong CRC": (
        lambda i, m: [ack(i), bad_crc(move_ok(i))],
        "CRC-64",
        True,
        False,
    ),
    "ACK, then garbage instead of the final status": (
        lambda i, m: [ack(i), b"\xff\xfe" + bytes(range(100))],
        "header version 65534",
        True,
        False,
    ),
    "ACK, then a header of 1 TiB": (
        lambda i, m: [
            ack(i),
            frame(b"", type_=b"STATUS", device=f"MOVE_{i}".encode(), body_size=1 << 40)[
                :HEADER_SIZE
            ],
        ],
        "refused before reading it",
        True,
        False,
    ),
    "ACK, then MOVE OK cut short and the link closed": (
        lambda i, m: [ack(i), move_ok(i)[:70], CLOSE],
        "middle of a message",
        True,
        False,
    ),
    "ACK echoing another pose": (
        lambda i, m: [encode_transform(f"ACK_{i}", P_BAD, 1.0), move_ok(i)],
        "echoes a target that differs",
        False,
        True,
    ),
    "ACK, then MOVE OK as a STRING": (
        lambda i, m: [ack(i), encode_string(f"MOVE_{i}", "OK", 1.0)],
        r"no STATUS MOVE_1 within 0\.3 s",
        False,
        True,
    ),
    "ACK, then MOVE OK of another id": (
        lambda i, m: [ack(i), encode_status(f"MOVE_{i + 6}", 1, 1.0), move_ok(i + 1)],
        r"no STATUS MOVE_1 within 0\.3 s",
        False,
        True,
    ),
}


@pytest.mark.parametrize("case", list(MOVE_CASES))
def test_robot_client_never_takes_a_pose_or_an_outcome_from_a_bad_message(case, caplog_info):
    respond, says, link_failed, stops = MOVE_CASES[case]
    with Scripted(lambda k, s, srv: on_target(respond)(s, srv)) as srv:
        robot = IgtlRobot(robot_config(srv.port, move_timeout_s=0.3, pose_timeout_s=5.0))
        try:
            assert np.allclose(robot.pose(), P0, atol=1e-4)
            t0 = time.monotonic()
            with pytest.raises(RobotError, match=says):
                robot.move(T_CMD)
            elapsed = time.monotonic() - t0
            # never the bad pose: the link is down, or the pose is still the good one
            try:
                T = robot.pose()
            except RobotError:
                assert link_failed
            else:
                assert not link_failed and np.allclose(T, P0, atol=1e-4)
            final = None if robot.last_ack is None else robot.last_ack["T_base_tcp_final"]
            assert final is None or np.allclose(final, P0, atol=1e-4)
            if stops:  # the client stops a robot it cannot trust: the robot end reads a STOP
                stop = srv.wait_received(lambda m: m.device.startswith("CMD_"))
                assert isinstance(stop.content, Text) and stop.content.text == "STOP"
        finally:
            robot.close()
    bound = 0.3 if not link_failed or case.endswith("closed") else 0.1
    assert elapsed < bound + MARGIN, elapsed
    if link_failed:
        assert logged(caplog_info, f"127.0.0.1:{srv.port}: link", says.split(r"\.")[0])


def test_robot_client_status_with_a_wrong_crc_is_a_robot_error(caplog_info):
    def script(k: int, s: IgtlStream, srv: Scripted) -> None:
        s.send(pos(P0))
        srv.wait(s, lambda m: m.type == "GET_STATUS")
        s.send(bad_crc(encode_status(CURRENT_STATUS, 1, 1.0, error_name="IDLE")))
        srv.idle(s)

    with Scripted(script) as srv, IgtlRobot(robot_config(srv.port, pose_timeout_s=5.0)) as robot:
        t0 = time.monotonic()
        with pytest.raises(RobotError, match="CRC-64"):
            robot.status()
        assert time.monotonic() - t0 < 0.3 + MARGIN
        with pytest.raises(RobotError, match="link failed"):
            robot.pose()
    assert logged(caplog_info, "link failed", "CRC-64")


# -- a hostile PLUS -------------------------------------------------------------------------

TOOL = tf.pose_from_rotvec([0.1, -0.2, 0.3], [10.0, 20.0, 300.0])
FT = 0.2


def tool_frame(n: int, T: np.ndarray = TOOL, bad: bool = False, **kw: Any) -> bytes:
    w = encode_transform("ToolToTracker", T, T_STAMP + 0.01 * n, **kw)
    return bad_crc(w) if bad else w


def streaming(frames: Callable[[int], bytes]) -> Callable[[IgtlStream, Scripted], None]:
    """A PLUS that sends ``frames(n)`` every 10 ms after the client's handshake."""

    def script(s: IgtlStream, srv: Scripted) -> None:
        srv.wait(s, lambda m: m.type == "GET_STATUS")
        n = 0
        while srv.alive():
            s.send(frames(n))
            n += 1
            time.sleep(0.01)

    return script


@contextlib.contextmanager
def hostile_plus(
    script: Callable[[int, IgtlStream, Scripted], None],
) -> Iterator[tuple[Scripted, IgtlTracker]]:
    with Scripted(script) as srv:
        tr = IgtlTracker(
            "127.0.0.1",
            srv.port,
            frame_timeout_s=FT,
            connect_timeout_s=0.5,
            reconnect_attempts=2,
            reconnect_backoff_s=0.05,
            frames=3,
        )
        try:
            yield srv, tr
        finally:
            tr.close()


def test_a_wrong_crc_pose_between_good_frames_is_never_averaged_in(caplog_info):
    def script(k: int, s: IgtlStream, srv: Scripted) -> None:
        if k > 0:  # the next link: good frames
            return streaming(lambda n: tool_frame(100 * k + n, version=2))(s, srv)
        srv.wait(s, lambda m: m.type == "GET_STATUS")
        time.sleep(0.05)  # the client is collecting now: two good frames, then a bad one
        meta = {"TransformStatus": "OK"}
        for n, T, bad in ((1, TOOL, False), (2, TOOL, False), (3, P_BAD, True)):
            s.send(tool_frame(n, T, bad, version=2, metadata=meta))
            time.sleep(0.01)
        srv.idle(s)

    with hostile_plus(script) as (srv, tr):
        t0 = time.monotonic()
        m = tr.measure()
        elapsed = time.monotonic() - t0
        assert srv.connections == 2  # the bad frame cost the first link
    assert m is not None and m.frames == 3
    expected = TOOL.astype(np.float32).astype(np.float64)
    assert np.allclose(m.T_tracker_tool, expected, atol=1e-9)  # the good pose alone
    assert elapsed < 4 * FT + MARGIN
    assert logged(caplog_info, "dropped", "ToolToTracker", "CRC-64")


#: A PLUS that only ever sends bad frames of the tool: what the stale / link error says.
TRACKER_CASES: dict[str, tuple[Callable[[int], bytes], str]] = {
    "a valid pose with a wrong CRC, v1": (lambda n: tool_frame(n, P_BAD, bad=True), "CRC-64"),
    "a valid pose with a wrong CRC, v2 status OK": (
        lambda n: tool_frame(n, P_BAD, True, version=2, metadata={"TransformStatus": "OK"}),
        "CRC-64",
    ),
    "a header of 1 TiB": (
        lambda n: frame(b"", device=b"ToolToTracker", body_size=1 << 40)[:HEADER_SIZE],
        "refused before reading it",
    ),
    "header version 3": (
        lambda n: frame(tool_frame(n, P_BAD)[HEADER_SIZE:], device=b"ToolToTracker", version=3),
        "header version 3",
    ),
    "a TRANSFORM of 47 bytes": (
        lambda n: frame(tool_frame(n, P_BAD)[HEADER_SIZE:-1], device=b"ToolToTracker"),
        "47",
    ),
    "v2 metadata naming another device": (
        lambda n: frame(
            v2_body(tool_frame(n, P_BAD)[HEADER_SIZE:], [(b"IGTL_DEVICE_NAME", 3, b"Other")]),
            device=b"ToolToTracker",
            version=2,
        ),
        "beginning with the header's device name",
    ),
    "the tool as a STATUS": (lambda n: encode_status("ToolToTracker", 1, T_STAMP + n), "stale"),
    "the tool as a STRING": (
        lambda n: encode_string("ToolToTracker", "1 0 0 0 1 0 0 0 1 10 20 300", T_STAMP + n),
        "stale",
    ),
}


@pytest.mark.parametrize("case", list(TRACKER_CASES))
def test_tracker_client_never_returns_a_pose_from_a_hostile_plus(case, caplog_info):
    frames, says = TRACKER_CASES[case]
    with hostile_plus(lambda k, s, srv: streaming(frames)(s, srv)) as (_, tr):
        t0 = time.monotonic()
        with pytest.raises(NoMeasurement) as info:
            tr.measure()
        elapsed = time.monotonic() - t0
        cfg = tr.config
    assert isinstance(info.value, TrackerLinkError)
    assert info.value.T_read is None  # nothing read as a pose
    # the documented bound: reconnecting, plus (frames + 1) frame timeouts per connection
    bound = cfg.worst_case_s() + (1 + cfg.reconnect_attempts) * (cfg.frames + 1) * FT
    assert elapsed < bound + MARGIN, (elapsed, bound)
    if says == "stale":
        assert info.value.reason == "stale" and "ToolToTracker" in str(info.value)
    else:
        assert info.value.reason == "link"
        assert logged(caplog_info, "dropped", says)
