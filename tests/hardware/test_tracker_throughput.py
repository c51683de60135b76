"""IgtlTracker keeps up with a PLUS Server that streams an ultrasound IMAGE beside the tool.

The peer is :mod:`trackloop.hardware.plus_peer` in a process of its own (so that the reader
competes with it only for the CPU, as with a real PLUS Server on the machine): the tool's
TRANSFORM at 200 Hz and a 640x480 8-bit IMAGE (307 kB) at 30 fps on one connection, about
9 MB/s, for 3 s: 600 tool frames and 90 images, 28 MB. It listens on 127.0.0.1 and stops by
itself (its sends give up after 2 s without progress, everything ends 2 s after the stream).

What the main test asserts, and why:

1. The server sent every tool frame and every image. A reader that falls behind fills the
   socket; the server's sends then block, and it gives up or runs out of time.
2. ``read_frame`` hands out every tool frame the server sent, each once, in order: none is lost
   because the link fell behind.
3. No gap over 20 ms between consecutive tool frames as ``read_frame`` hands them out (the
   stream's period is 5 ms), once the time either process spent waiting for a core during that
   gap is taken off (their run-queue wait, ``/proc/thread-self/schedstat``; the server puts its
   own in each pose). The machine has 2 cores shared with other work: another process may hold
   the reader's or the server's core for a while, which delays a frame through no fault of the
   link; the CPU the link itself needs is counted in full. The suite's heap is frozen out of the
   garbage collector for the 3 s (``gc.freeze``): a full collection of a long test session's
   objects is the test's, not the link's.

With the pure-Python CRC (7 MB/s here) the link needs 40 ms of CPU per image: the gaps grow past
20 ms at the first image, and the server stops, short of frames. Speed figures are the bench's
(``trackloop bench``), not this test's.
"""

from __future__ import annotations

import gc
import threading
import time

import numpy as np
import pytest

from trackloop.hardware.igtl import IgtlError, encode_transform
from trackloop.hardware.plus_peer import StreamPlan, encode_image, run_queue_wait_s, start
from trackloop.hardware.tracker_link import IgtlTracker, TrackerLinkError
from trackloop.hardware.transport import IgtlServer

MAX_GAP_MS = 20.0
PLAN = StreamPlan(seconds=3.0, tool_hz=200.0, image_fps=30.0)


def read_tool_frames(tracker: IgtlTracker, n: int, until: float) -> tuple[list, str | None]:
    """(hand-out time, reader's run-queue wait, frame) of up to ``n`` tool frames, and why the
    reading stopped short (``None`` when it did not)."""
    out: list = []
    while len(out) < n:
        if time.monotonic() >= until:
            return out, "out of time"
        try:
            f = tracker.read_frame(timeout_s=1.0)
        except TrackerLinkError as exc:
            return out, str(exc)
        if f is None:
            return out, "no tool frame for 1 s"
        out.append((time.monotonic(), run_queue_wait_s(), f))
    return out, None


def test_every_tool_frame_arrives_beside_a_30_fps_image_with_no_gap_over_20_ms():
    with start(PLAN) as peer:
        tracker = IgtlTracker(port=peer.port, reconnect_attempts=0, frame_timeout_s=1.0)
        gc.collect()
        gc.freeze()
        try:
            with tracker:
                until = time.monotonic() + PLAN.seconds + PLAN.grace_s + 2.0
                got, short = read_tool_frames(tracker, PLAN.tool_frames, until)
        finally:
            gc.unfreeze()
        sent = peer.result()
    assert sent["stopped"] is None, sent
    assert sent["tool_sent"] == PLAN.tool_frames and sent["images_sent"] == PLAN.images, sent
    assert sent["bytes_sent"] > PLAN.images * PLAN.image_bytes

    frames = [f for _, _, f in got]
    numbers = [round(f.T[0, 3]) - 1 for f in frames]
    assert short is None and numbers == list(range(PLAN.tool_frames)), (short, len(numbers))
    assert all(f.valid and f.status == "OK" for f in frames)

    handed = np.array([t for t, _, _ in got])
    reader_wait = np.array([w for _, w, _ in got])
    server_wait = np.array([f.T[1, 3] for f in frames]) / 1e3
    gap = np.diff(handed)
    excused = np.diff(reader_wait) + np.maximum(np.diff(server_wait), 0.0)
    link_gap_ms = (gap - excused) * 1e3
    worst = int(np.argmax(link_gap_ms))
    assert link_gap_ms[worst] <= MAX_GAP_MS, (
        f"frame {worst + 1} handed out {gap[worst] * 1e3:.1f} ms after the one before, "
        f"{excused[worst] * 1e3:.1f} ms of it waiting for a core; longest raw gap "
        f"{gap.max() * 1e3:.1f} ms, median {np.median(gap) * 1e3:.1f} ms"
    )


def test_a_corrupted_image_drops_the_link_and_the_pose_comes_from_the_next():
    pixels = np.zeros((480, 640), dtype=np.uint8)
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    stop = threading.Event()
    clients: list = []

    def stream() -> None:
        end = time.monotonic() + 6.0
        k = 0
        while not stop.is_set() and time.monotonic() < end:
            for c in server.clients:
                if c not in clients:
                    clients.append(c)
                first = c is clients[0]
                image = bytearray(encode_image("Probe", pixels, 1.0 + k * 0.01))
                if first:
                    image[-1] ^= 1  # the first client's images have a bad CRC
                pose = encode_transform("ToolToTracker", T, 1.0 + k * 0.01)
                try:
                    c.send(bytes(image) + pose, 0.5)
                except IgtlError:
                    c.close()
            k += 1
            time.sleep(0.01)

    events: list = []
    with IgtlServer("127.0.0.1", 0, poll_s=0.02) as server:
        thread = threading.Thread(target=stream, daemon=True)
        thread.start()
        try:
            with IgtlTracker(
                port=server.port,
                frame_timeout_s=0.5,
                reconnect_backoff_s=0.05,
                on_event=lambda what, msg: events.append((what, msg)),
            ) as tracker:
                m = tracker.measure()
        finally:
            stop.set()
            thread.join(2.0)
    assert m is not None and np.allclose(m.T_tracker_tool[:3, 3], [1.0, 2.0, 3.0])
    dropped = [msg for what, msg in events if what == "dropped"]
    assert dropped and "IMAGE 'Probe'" in dropped[0] and "CRC-64" in dropped[0], events
    assert len(clients) >= 2


@pytest.mark.parametrize("bad", [{"seconds": 0.0}, {"tool_hz": 0}, {"image_rows": 0}])
def test_the_plan_refuses_what_it_cannot_stream(bad):
    from trackloop.errors import InputError

    with pytest.raises(InputError):
        StreamPlan(**bad)
