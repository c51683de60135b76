"""IgtlTracker against a fake PLUS Server: the v2 handshake, SendValidTransformsOnly on (stale)
and off (status not OK), repeated frames, refused matrices, k-frame averaging against scipy,
reference-relative poses, planned targets, dropped links, CRC failures, a server gone for good,
garbage and slow peers, and the targeting loop on top.

Every server listens on 127.0.0.1, port 0; every streamer and peer thread stops by itself
within a few seconds; every wait is bounded and the bounds are measured."""

from __future__ import annotations

import inspect
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import fields
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trackloop.errors import InputError, NoMeasurement, NotRigidError
from trackloop.geometry import pose_from_rotvec
from trackloop.geometry import transforms as tf
from trackloop.hardware import tracker_link
from trackloop.hardware.igtl import (
    HEADER_SIZE,
    IgtlError,
    Message,
    encode_status,
    encode_transform,
)
from trackloop.hardware.tracker_link import (
    IgtlTracker,
    TrackerLinkConfig,
    TrackerLinkError,
    average_poses,
)
from trackloop.hardware.transport import IgtlServer, IgtlStream, connect
from trackloop.models.paper import IdealRobot
from trackloop.targeting import TargetingLoop
from trackloop.targeting.stopping import Decision, StopRule

from conftest import assert_pose_close

T0 = 1_700_000_000.0  # tracker clock of frame 0, UTC seconds
PERIOD = 0.01  # 100 Hz
FT = 0.2  # frame timeout of the trackers under test, s
MARGIN = 0.6  # slack for a loaded CI machine, s
TOOL = pose_from_rotvec([0.1, -0.2, 0.3], [10.0, 20.0, 300.0])
REF = pose_from_rotvec([-0.3, 0.1, 0.05], [-50.0, 40.0, 900.0])
CORRUPT = pose_from_rotvec([0.0, 0.0, 0.0], [500.0, 0.0, 0.0])


def f32(T: np.ndarray) -> np.ndarray:
    """What a pose becomes on the wire (12 float32)."""
    return np.asarray(T, dtype=np.float32).astype(np.float64)


#: frame number -> {device: (T, TransformStatus or None)}
Content = Callable[[int], Mapping[str, tuple[Any, ...]]]


class FakePlus:
    """A fake PLUS Server driven by the test: streams, every ``PERIOD``, the transforms that
    ``content(n)`` gives for frame ``n`` (device -> (T, TransformStatus)), stamped
    ``T0 + n PERIOD`` (plus a third element, seconds, when given); an empty STATUS keep-alive
    when there is nothing to send.

    Like PLUS, it answers a client in version 2 (with TransformStatus) only once that client has
    sent a version 2 message (``upgrade=False``: never, an old server). ``corrupt_first``: every
    message to the first client has a bad CRC. Stops by itself after ``max_s``."""

    def __init__(
        self,
        content: Content | None = None,
        upgrade: bool = True,
        corrupt_first: bool = False,
        max_s: float = 8.0,
    ) -> None:
        self.content: Content = content or (lambda n: {"ToolToTracker": (TOOL, "OK")})
        self.upgrade = upgrade
        self.corrupt_first = corrupt_first
        self.lock = threading.Lock()
        self.got: list[tuple[int, int, str]] = []  # (client number, version, type) received
        self.v2: set[IgtlStream] = set()
        self.order: dict[IgtlStream, int] = {}
        self.sent_v: list[tuple[int, int]] = []  # (client number, version) of each send
        self.frames: dict[int, Mapping[str, tuple[Any, ...]]] = {}
        self.stamp: Callable[[int], float] = lambda n: T0 + n * PERIOD
        self.streaming = threading.Event()
        self.streaming.set()
        self.server = IgtlServer("127.0.0.1", 0, on_message=self._got, poll_s=0.02)
        self.port = self.server.port
        self._stop = threading.Event()
        self._end = time.monotonic() + max_s
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _number(self, stream: IgtlStream) -> int:
        with self.lock:
            return self.order.setdefault(stream, len(self.order))

    def _got(self, stream: IgtlStream, msg: Message) -> None:
        k = self._number(stream)
        with self.lock:
            self.got.append((k, msg.version, msg.type))
            if msg.version == 2 and self.upgrade:
                self.v2.add(stream)

    def _run(self) -> None:
        n = 0
        while not self._stop.is_set() and time.monotonic() < self._end:
            if self.streaming.is_set():
                items = self.content(n)
                with self.lock:
                    self.frames[n] = items
                t = self.stamp(n)
                for client in self.server.clients:
                    k = self._number(client)
                    with self.lock:
                        v = 2 if client in self.v2 else 1
                    wire = b""
                    for dev, (T, status, *dt) in items.items():
                        meta = {"TransformStatus": status} if v == 2 and status else None
                        name = dev if v == 2 else dev[:20]
                        t_dev = t + (dt[0] if dt else 0.0)
                        if self.corrupt_first and k == 0:  # a pose that must never come out
                            one = encode_transform(name, CORRUPT, t_dev, version=v, metadata=meta)
                            one = one[:-1] + bytes([one[-1] ^ 0xFF])  # CRC mismatch
                        else:
                            one = encode_transform(
                                name, T, t_dev, version=v, metadata=meta, allow_nonfinite=True
                            )
                        wire += one
                    if not items:
                        wire = encode_status("", 1, t)  # PLUS's keep-alive
                    try:
                        client.send(wire, 0.2)
                        with self.lock:
                            self.sent_v.append((k, v))
                    except IgtlError:
                        client.close()
                n += 1
            time.sleep(PERIOD)

    def drop_clients(self) -> None:
        for c in self.server.clients:
            c.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.server.close()

    def __enter__(self) -> FakePlus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def tracker(port: int, events: list | None = None, **kw) -> IgtlTracker:
    kw.setdefault("frame_timeout_s", FT)
    kw.setdefault("connect_timeout_s", 0.5)
    kw.setdefault("reconnect_backoff_s", 0.05)
    on_event = None if events is None else (lambda what, msg: events.append((what, msg)))
    return IgtlTracker("127.0.0.1", port, on_event=on_event, **kw)


def measure_until_v2(tr: IgtlTracker, within_s: float = 2.0) -> bool:
    """Whether a measurement came in version 2 within ``within_s`` (PLUS may send a few frames
    in version 1 before it has read the client's version 2 message)."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        if tr.measure() is not None and tr.remote_version == 2:
            return True
    return False


def kinds(events: list) -> list[str]:
    return [what for what, _ in events]


# ---------------------------------------------------------------------------------------------
# Settings
# ---------------------------------------------------------------------------------------------


def test_constructor_defaults_are_the_config_defaults():
    params = inspect.signature(IgtlTracker.__init__).parameters
    cfg = TrackerLinkConfig()
    for f in fields(TrackerLinkConfig):
        assert params[f.name].default == getattr(cfg, f.name), f.name
    assert (cfg.host, cfg.port, cfg.tool, cfg.frames) == ("127.0.0.1", 18944, "ToolToTracker", 1)
    assert cfg.target is None and cfg.reference is None


def test_config_from_a_toml_section_names_the_field():
    cfg = TrackerLinkConfig.from_mapping(
        {"host": "10.0.0.2", "tool": "StylusToTracker", "reference": "ReferenceToTracker"},
        "session.toml [tracker]",
    )
    assert cfg.reference == "ReferenceToTracker" and cfg.port == 18944
    tr = IgtlTracker.from_config(cfg)
    assert tr.config == cfg
    bad = [
        ({"port": 0}, "session.toml [tracker]: port: expected a whole number in 1..65,535"),
        ({"port": "18944"}, "port: expected a whole number, got '18944'"),
        ({"frames": 0}, "frames: expected a whole number in 1..1,000, got 0"),
        ({"frame_timeout_s": -1}, "frame_timeout_s: expected seconds > 0"),
        ({"frame_timeout_s": float("nan")}, "frame_timeout_s: expected seconds"),
        ({"tool": ""}, "tool: expected a device name"),
        ({"reference": "ToolToTracker"}, "expected three different device names"),
        ({"target_mode": "static"}, "target_mode: expected 'tracked' or 'planned'"),
        ({"prot": 1}, "unknown key 'prot', expected one of host, port"),
        ({"reconnect_attempts": True}, "reconnect_attempts: expected a whole number"),
    ]
    for data, message in bad:
        with pytest.raises(InputError) as exc:
            TrackerLinkConfig.from_mapping(data, "session.toml [tracker]")
        text = str(exc.value)
        assert message in text and "\n" not in text, text
        assert text.startswith("session.toml [tracker]: ")
    with pytest.raises(InputError, match="expected a table"):
        TrackerLinkConfig.from_mapping([1, 2], "x")
    with pytest.raises(InputError, match=r"^port: "):
        IgtlTracker(port=70000)


# ---------------------------------------------------------------------------------------------
# Averaging
# ---------------------------------------------------------------------------------------------


def noisy_static_tool(rng: np.random.Generator, k: int, deg: float = 0.3, mm: float = 0.2):
    """k frames of a static tool: TOOL perturbed by small rotations and translations."""
    out = []
    for _ in range(k):
        dR = Rotation.from_rotvec(rng.normal(0.0, np.radians(deg), 3)).as_matrix()
        T = TOOL.copy()
        T[:3, :3] = TOOL[:3, :3] @ dR
        T[:3, 3] += rng.normal(0.0, mm, 3)
        out.append(T)
    return np.stack(out)


def reference_average(Ts: np.ndarray) -> tuple[np.ndarray, float, float]:
    """scipy's quaternion mean and numpy's mean translation, RMS spreads about them."""
    R_mean = Rotation.from_matrix(Ts[:, :3, :3]).mean()
    t_mean = Ts[:, :3, 3].mean(axis=0)
    T = np.eye(4)
    T[:3, :3] = R_mean.as_matrix()
    T[:3, 3] = t_mean
    mm = float(np.sqrt(np.mean(np.sum((Ts[:, :3, 3] - t_mean) ** 2, axis=1))))
    ang = (R_mean.inv() * Rotation.from_matrix(Ts[:, :3, :3])).magnitude()
    return T, mm, float(np.degrees(np.sqrt(np.mean(ang**2))))


def test_average_equals_scipy_value_by_value(rng):
    for k in (2, 5, 40):
        Ts = noisy_static_tool(rng, k)
        avg = average_poses(Ts)
        T_ref, mm_ref, deg_ref = reference_average(Ts)
        assert avg.frames == k
        np.testing.assert_allclose(avg.T_mean, T_ref, rtol=0, atol=1e-12)
        assert avg.spread_mm == pytest.approx(mm_ref, rel=1e-12)
        assert avg.spread_deg == pytest.approx(deg_ref, rel=1e-9)
        assert avg.spread_mm is not None and avg.spread_deg is not None
        assert 0.05 < avg.spread_mm < 1.0 and 0.05 < avg.spread_deg < 1.0
    one = average_poses(Ts[:1])
    assert np.array_equal(one.T_mean, Ts[0]) or np.allclose(one.T_mean, Ts[0], atol=1e-15)
    assert (one.spread_mm, one.spread_deg, one.frames) == (None, None, 1)
    # a wide spread (60 deg apart) still averages to the scipy mean
    wide = np.stack([pose_from_rotvec([0.0, 0.0, a], [0.0, 0.0, 0.0]) for a in (-0.5, 0.0, 0.5)])
    np.testing.assert_allclose(average_poses(wide).T_mean, np.eye(4), atol=1e-12)


def test_a_bad_pose_is_never_averaged_in(rng):
    Ts = noisy_static_tool(rng, 4)
    for bad in (2.0 * Ts[1], np.full((4, 4), np.nan), np.diag([1.0, 1.0, -1.0, 1.0])):
        stack = Ts.copy()
        stack[2] = bad
        with pytest.raises(NotRigidError, match="frame 3 of 4"):
            average_poses(stack)
    with pytest.raises(InputError, match=r"expected a stack \(k, 4, 4\)"):
        average_poses(np.zeros((0, 4, 4)))


# ---------------------------------------------------------------------------------------------
# The link: handshake, validity, staleness
# ---------------------------------------------------------------------------------------------


def test_v2_handshake_then_v2_frames_with_status():
    with FakePlus() as plus, tracker(plus.port) as tr:
        m = tr.measure()
        assert m is not None
        assert_pose_close(m.T_tracker_tool, f32(TOOL), atol_mm=1e-12, atol_deg=1e-9)
        assert m.source == "ToolToTracker" and m.frames == 1 and m.spread_mm is None
        assert m.timestamp is not None and m.timestamp > T0
        assert measure_until_v2(tr)
        with plus.lock:
            got, sent = list(plus.got), list(plus.sent_v)
        assert got[0] == (0, 2, "GET_STATUS")  # the client's first message is version 2
        versions = [v for k, v in sent if k == 0]  # the server: version 1 until it read it,
        assert versions == sorted(versions) and versions[-1] == 2  # version 2 from then on
    # a client that sends nothing gets version 1 from the same server (no status)
    with FakePlus() as plus, connect("127.0.0.1", plus.port, 1.0) as raw:
        msg = None
        deadline = time.monotonic() + 2.0
        while msg is None and time.monotonic() < deadline:
            msg = raw.read_message(0.5)
        assert msg is not None and msg.version == 1 and msg.transform_status is None


@pytest.mark.parametrize("status", ["MISSING", "OUT_OF_VIEW", "OUT_OF_VOLUME", "INVALID"])
def test_send_valid_only_off_identity_with_status_is_not_measured(status):
    # PLUS with SendValidTransformsOnly="FALSE": an invalid tool comes as identity + status
    events: list = []
    content = lambda n: {"ToolToTracker": (np.eye(4), status)}  # noqa: E731
    with FakePlus(content) as plus, tracker(plus.port, events) as tr:
        assert tr.measure() is None
        assert tr.measure_tool() is None
        frame = tr.read_frame()
        assert frame is not None and not frame.valid and frame.reason == f"TransformStatus {status}"
    assert ("not_measured", f"ToolToTracker: TransformStatus {status}") in events


def test_transform_valid_false_and_v1_identity_are_not_measured(monkeypatch):
    monkeypatch.setattr(tracker_link, "_UPGRADE_GRACE_S", 0.05)
    events: list = []
    with FakePlus(lambda n: {"ToolToTracker": (np.eye(4), None)}, upgrade=False) as plus:
        with tracker(plus.port, events) as tr:
            time.sleep(0.1)
            assert tr.measure() is None  # an old server: identity without status
        assert "version" in kinds(events)  # told once it kept to version 1 past the grace
    srv_events: list = []

    def on_msg(stream: IgtlStream, msg: Message) -> None:
        srv_events.append(msg.type)
        meta = {"TransformValid": "false"}
        for i in range(60):
            stream.send(encode_transform("ToolToTracker", TOOL, T0 + i, version=2, metadata=meta))

    with (
        IgtlServer("127.0.0.1", 0, on_message=on_msg, poll_s=0.02) as srv,
        tracker(srv.port, frame_timeout_s=1.0) as tr,
    ):
        f = tr.read_frame(timeout_s=1.0)
        assert f is not None and f.reason == "TransformValid false" and not f.valid
    assert srv_events == ["GET_STATUS"]


def test_send_valid_only_on_tool_stops_coming_then_stale():
    # PLUS's default SendValidTransformsOnly: the tool out of view is simply not sent; the
    # reference still comes, and the link stays alive
    visible = threading.Event()
    visible.set()

    def content(n):
        items = {"ReferenceToTracker": (REF, "OK")}
        if visible.is_set():
            items["ToolToTracker"] = (TOOL, "OK")
        return items

    events: list = []
    with FakePlus(content) as plus, tracker(plus.port, events) as tr:
        assert tr.measure() is not None
        visible.clear()
        time.sleep(0.05)
        t = time.monotonic()
        with pytest.raises(TrackerLinkError) as exc:
            tr.measure()
        elapsed = time.monotonic() - t
        assert exc.value.reason == "stale" and isinstance(exc.value, NoMeasurement)
        text = str(exc.value)
        assert text.startswith("no new frame of ToolToTracker within 0.2 s; ")
        assert "the link is alive" in text and "ReferenceToTracker" in text
        assert FT <= elapsed <= 2 * FT + MARGIN  # drain (<= FT) + one frame timeout
        visible.set()
        assert tr.measure() is not None  # back in view: measured again
    assert "stale" in kinds(events)


def test_nothing_at_all_is_stale_too():
    with (
        FakePlus(lambda n: {}) as plus,  # keep-alives only
        tracker(plus.port) as tr,
        pytest.raises(TrackerLinkError, match="no new frame of ToolToTracker within"),
    ):
        tr.measure()


def test_repeated_timestamp_is_not_a_new_frame():
    frozen: dict[str, int | None] = {"at": None}

    def stamp(n: int) -> float:
        at = frozen["at"]
        return T0 + (n if at is None else at) * PERIOD

    with FakePlus() as plus:
        plus.stamp = stamp
        with tracker(plus.port) as tr:
            m = tr.measure()
            assert m is not None and m.timestamp is not None
            frozen["at"] = round((m.timestamp - T0) / PERIOD) + 1000  # the server sends one
            time.sleep(0.05)  # frame again and again (its first copy arrives before the call)
            t = time.monotonic()
            with pytest.raises(TrackerLinkError) as exc:
                tr.measure()  # the same frame again and again: nothing new
            assert time.monotonic() - t <= 2 * FT + MARGIN
            assert exc.value.reason == "stale"
            assert "repeats of an old frame ignored" in str(exc.value)
            frozen.clear()
            frozen["at"] = None
            m = tr.measure()
            assert m is not None and m.timestamp is not None and m.timestamp < T0 + 1000 * PERIOD


@pytest.mark.parametrize(
    ("bad", "why"),
    [
        (np.full((4, 4), np.nan), "expected finite numbers"),
        (np.diag([2.0, 2.0, 2.0, 1.0]) @ TOOL, "expected a rigid transform"),  # x2 rotation
        (np.diag([1.0, 1.0, -1.0, 1.0]), "a reflection"),
        (tf.make_pose(np.array([[1.0, 0.01, 0], [0, 1, 0], [0, 0, 1]]), [0, 0, 0]), "rigid"),
    ],
    ids=["nan", "x2", "reflection", "shear"],
)
def test_bad_matrices_are_never_returned(bad, why):
    bad = bad.copy()
    bad[3] = [0.0, 0.0, 0.0, 1.0]
    # frames 0..: good, good, bad, good ...: a bad one among the frames to average refuses all
    content = lambda n: {"ToolToTracker": (bad if n % 3 == 2 else TOOL, "OK")}  # noqa: E731
    events: list = []
    with FakePlus(content) as plus, tracker(plus.port, events, frames=5) as tr:
        for _ in range(3):
            with pytest.raises(TrackerLinkError) as exc:
                tr.measure()
            assert exc.value.reason == "refused" and why in str(exc.value)
            assert exc.value.T_read is not None
            np.testing.assert_array_equal(exc.value.T_read[:3], f32(bad)[:3])
        f = None
        for _ in range(10):
            f = tr.read_frame()
            if f is not None and not f.valid:
                break
        assert f is not None and f.kind == "refused" and why in f.reason
    assert "refused" in kinds(events)


# ---------------------------------------------------------------------------------------------
# Averaging through the link, reference, target
# ---------------------------------------------------------------------------------------------


def test_k_frame_average_through_the_link_equals_scipy(rng):
    noisy = noisy_static_tool(rng, 50)
    content = lambda n: {"ToolToTracker": (noisy[n % 50], "OK")}  # noqa: E731
    with FakePlus(content) as plus, tracker(plus.port, frames=7) as tr:
        for _ in range(2):
            m = tr.measure()
            assert m is not None and m.frames == 7 and m.timestamp is not None
            last = round((m.timestamp - T0) / PERIOD)
            sent = np.stack([f32(noisy[n % 50]) for n in range(last - 6, last + 1)])
            T_ref, mm_ref, deg_ref = reference_average(sent)
            np.testing.assert_allclose(m.T_tracker_tool, T_ref, rtol=0, atol=1e-6)
            assert m.spread_mm == pytest.approx(mm_ref, rel=1e-5)
            assert m.spread_deg == pytest.approx(deg_ref, rel=1e-4)
            assert tf.rigidity_error(m.T_tracker_tool) < 1e-12


def test_reference_relative_pose_from_frames_of_the_same_timestamp(rng):
    noisy = noisy_static_tool(rng, 50)
    content = lambda n: {  # noqa: E731
        "ReferenceToTracker": (REF, "OK"),
        "ToolToTracker": (noisy[n % 50], "OK"),
    }
    with (
        FakePlus(content) as plus,
        tracker(plus.port, reference="ReferenceToTracker", frames=4) as tr,
    ):
        m = tr.measure()
    assert m is not None and m.source == "ToolToTracker relative to ReferenceToTracker"
    assert m.timestamp is not None
    last = round((m.timestamp - T0) / PERIOD)
    rel = np.stack(
        [np.linalg.inv(f32(REF)) @ f32(noisy[n % 50]) for n in range(last - 3, last + 1)]
    )
    T_ref, _, _ = reference_average(rel)
    assert_pose_close(m.T_tracker_tool, T_ref, atol_mm=1e-4, atol_deg=1e-5)
    # T_reference_tool, not T_tracker_tool
    assert np.linalg.norm(m.T_tracker_tool[:3, 3] - TOOL[:3, 3]) > 100.0


def test_reference_out_of_view_or_out_of_step():
    # the reference MISSING (SendValidTransformsOnly off): not measured
    content = lambda n: {  # noqa: E731
        "ReferenceToTracker": (np.eye(4), "OUT_OF_VIEW"),
        "ToolToTracker": (TOOL, "OK"),
    }
    with FakePlus(content) as plus, tracker(plus.port, reference="ReferenceToTracker") as tr:
        assert tr.measure() is None
    # the reference not sent (SendValidTransformsOnly on), or stamped half a frame (5 ms) off
    # the tool, beyond the 2 ms tolerance (never paired): stale, within the bound
    cases: list[tuple[Mapping[str, tuple[Any, ...]], str]] = [
        ({"ToolToTracker": (TOOL, "OK")}, "no ReferenceToTracker frame received yet"),
        (
            {"ToolToTracker": (TOOL, "OK"), "ReferenceToTracker": (REF, "OK", 0.005)},
            "last ReferenceToTracker frame",
        ),
    ]
    for items, detail in cases:

        def content(n: int, items: Mapping[str, tuple[Any, ...]] = items) -> Any:
            return items

        with (
            FakePlus(content) as plus,
            tracker(plus.port, reference="ReferenceToTracker") as tr,
        ):
            t = time.monotonic()
            with pytest.raises(TrackerLinkError) as exc:
                tr.measure()
            assert time.monotonic() - t <= 2 * FT + MARGIN
        assert "with a ReferenceToTracker frame of the same timestamp" in str(exc.value)
        assert detail in str(exc.value)


def test_targets_tracked_and_planned():
    TARGET = pose_from_rotvec([0.0, 0.2, 0.0], [0.0, 0.0, 100.0])
    content = lambda n: {  # noqa: E731
        "ReferenceToTracker": (REF, "OK"),
        "ToolToTracker": (TOOL, "OK"),
        "TargetToTracker": (TARGET, "OK"),
    }
    with FakePlus(content) as plus:
        tr = tracker(plus.port, target="TargetToTracker", reference="ReferenceToTracker", frames=3)
        with tr:
            m = tr.measure_target()
            assert m is not None and m.frames == 3
            expected = np.linalg.inv(f32(REF)) @ f32(TARGET)
            assert_pose_close(m.T_tracker_tool, expected, atol_mm=1e-4, atol_deg=1e-5)
        with tracker(plus.port) as tr, pytest.raises(InputError, match="no target"):
            tr.measure_target()
    # a planned target (Slicer sends a transform node when it changes): sent once, kept
    sent_once = {"done": False}

    def on_msg(stream: IgtlStream, msg: Message) -> None:
        if not sent_once["done"]:
            sent_once["done"] = True
            stream.send(encode_transform("PlanToReference", np.eye(4), T0, version=2))

    with (
        IgtlServer("127.0.0.1", 0, on_message=on_msg, poll_s=0.02) as srv,
        tracker(srv.port, target="PlanToReference", target_mode="planned") as tr,
    ):
        m = tr.measure_target()  # the identity is a fine plan: no placeholder rule here
        assert m is not None and np.array_equal(m.T_tracker_tool, np.eye(4))
        m2 = tr.measure_target()  # nothing new came: still the latest value
        assert m2 is not None and m2.timestamp == T0


def test_long_device_names_match_through_metadata():
    name = "NeedleTipToReferenceCoordinates"  # 31 > 20 bytes: cut in the header
    with FakePlus(lambda n: {name: (TOOL, "OK")}) as plus, tracker(plus.port, tool=name) as tr:
        m = tr.measure()
        assert m is not None and m.source == name


# ---------------------------------------------------------------------------------------------
# Dropped links, bad peers
# ---------------------------------------------------------------------------------------------


def test_link_dropped_by_the_server_reconnects_and_measures_again():
    events: list = []
    with FakePlus() as plus, tracker(plus.port, events) as tr:
        assert tr.measure() is not None
        plus.drop_clients()
        time.sleep(0.05)
        m = tr.measure()
        assert m is not None
        assert_pose_close(m.T_tracker_tool, f32(TOOL), atol_mm=1e-12, atol_deg=1e-9)
        assert measure_until_v2(tr)  # the handshake was sent again
    assert kinds(events)[:1] == ["connected"]
    assert "dropped" in kinds(events) and "reconnected" in kinds(events)
    with plus.lock:
        hellos = [g for g in plus.got if g[2] == "GET_STATUS"]
    assert hellos == [(0, 2, "GET_STATUS"), (1, 2, "GET_STATUS")]


def test_server_gone_for_good_no_measurement_within_the_bound():
    events: list = []
    plus = FakePlus()
    tr = tracker(plus.port, events, reconnect_attempts=3, reconnect_backoff_s=0.05)
    with tr:
        assert tr.measure() is not None
        plus.close()
        t = time.monotonic()
        with pytest.raises(TrackerLinkError) as exc:
            tr.measure()
        elapsed = time.monotonic() - t
    bound = tr.config.worst_case_s() + 2 * FT
    assert exc.value.reason == "link"
    assert "3 connection attempts failed" in str(exc.value)
    assert elapsed <= bound + MARGIN, (elapsed, bound)
    assert "reconnect_failed" in kinds(events)


def test_crc_failure_never_gives_a_pose_and_reconnects():
    events: list = []
    with FakePlus(corrupt_first=True) as plus, tracker(plus.port, events) as tr:
        m = tr.measure()
        # the first link got only corrupted messages (of the pose CORRUPT); the pose comes from
        # the second link
        assert m is not None
        assert_pose_close(m.T_tracker_tool, f32(TOOL), atol_mm=1e-12, atol_deg=1e-9)
        with plus.lock:
            assert len(plus.order) >= 2  # a second connection
    dropped = [msg for what, msg in events if what == "dropped"]
    assert dropped and "CRC-64" in dropped[0]


def raw_peer(behaviour: Callable[[socket.socket], None], max_s: float = 4.0):
    """A TCP server on 127.0.0.1 that runs ``behaviour`` on each connection; stops by itself."""
    lsock = socket.create_server(("127.0.0.1", 0))
    lsock.settimeout(0.1)
    stop = threading.Event()
    end = time.monotonic() + max_s

    def run():
        conns: list[socket.socket] = []
        while not stop.is_set() and time.monotonic() < end and len(conns) < 20:
            try:
                conn, _ = lsock.accept()
            except TimeoutError:
                continue
            conns.append(conn)
            threading.Thread(target=behaviour, args=(conn,), daemon=True).start()
        lsock.close()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return lsock.getsockname()[1], stop, thread


def test_garbage_peer_gives_no_pose_and_no_hang():
    def garbage(conn):
        try:
            conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n" * 4)
            time.sleep(0.5)
        except OSError:
            pass
        finally:
            conn.close()

    port, stop, thread = raw_peer(garbage)
    events: list = []
    tr = tracker(port, events, reconnect_attempts=2)
    try:
        t = time.monotonic()
        with pytest.raises(NoMeasurement) as exc:
            tr.measure()
        elapsed = time.monotonic() - t
    finally:
        tr.close()
        stop.set()
        thread.join(2.0)
    assert elapsed <= tr.config.worst_case_s() + 3 * FT + MARGIN
    assert "header version" in str(exc.value) or "header version" in " ".join(m for _, m in events)


def test_slow_peer_gives_no_pose_and_no_hang():
    wire = encode_transform("ToolToTracker", TOOL, T0 + 1.0)

    def drip(conn):
        try:
            conn.sendall(wire[:HEADER_SIZE])
            for b in wire[HEADER_SIZE:]:
                time.sleep(0.05)
                conn.sendall(bytes([b]))
        except OSError:
            pass
        finally:
            conn.close()

    port, stop, thread = raw_peer(drip)
    tr = tracker(port, reconnect_attempts=1)
    try:
        for _ in range(2):
            t = time.monotonic()
            with pytest.raises(NoMeasurement):
                tr.measure()
            assert time.monotonic() - t <= tr.config.worst_case_s() + 3 * FT + MARGIN
    finally:
        tr.close()
        stop.set()
        thread.join(2.0)


def test_unreachable_server_and_closed_tracker():
    with FakePlus() as plus:
        port = plus.port
    t = time.monotonic()
    tr = tracker(port)
    with pytest.raises(TrackerLinkError) as exc:
        tr.open()
    assert exc.value.reason == "link" and "cannot connect" in str(exc.value)
    assert time.monotonic() - t < 0.5 + MARGIN
    tr.close()
    with pytest.raises(TrackerLinkError, match="after close"):
        tr.measure()


# ---------------------------------------------------------------------------------------------
# The targeting loop on top
# ---------------------------------------------------------------------------------------------


def test_the_loop_stops_on_each_kind_of_no_measurement():
    target = pose_from_rotvec([0.0, 0.0, 0.0], [0.0, 0.0, 100.0])
    cases = [
        (lambda n: {"ToolToTracker": (np.eye(4), "OUT_OF_VIEW")}, "no valid tool measurement"),
        (lambda n: {}, "tracking lost: no new frame of ToolToTracker"),
        (lambda n: {"ToolToTracker": (2 * np.eye(4) - np.diag([0, 0, 0, 1.0]), "OK")}, "refused"),
    ]
    for content, message in cases:
        with FakePlus(content) as plus, tracker(plus.port) as tr:
            result = TargetingLoop(np.eye(4), StopRule(max_iterations=2)).run(
                IdealRobot(np.eye(4)), tr, target
            )
        assert result.stop_reason is Decision.NO_MEASUREMENT, result.message
        assert message in result.message
    # and a valid tool: the loop reads it (and moves: the fake tool does not follow the robot)
    with FakePlus() as plus, tracker(plus.port) as tr:
        result = TargetingLoop(np.eye(4), StopRule(max_iterations=2)).run(
            IdealRobot(np.eye(4)), tr, target
        )
    assert result.records[0].measurement is not None
    assert result.records[0].measurement.source == "ToolToTracker"
