"""Tracker and robot clocks drifting apart (docs/safety.md): trackloop never compares the two
clocks. A measurement is made of frames that arrive after the call (after the robot reported
its move settled); a frame is new when its tracker timestamp differs from the last one, so a
tracker clock that is hours off, runs at another rate or steps back changes nothing."""

from __future__ import annotations

import time

import numpy as np
import pytest
from test_tracker_link import PERIOD, TOOL, FakePlus, tracker

from trackloop.geometry import transforms as tf


def _numbered(n: int) -> dict[str, tuple[np.ndarray, str]]:
    """Frame ``n`` carries its own number in the tool's x translation (1 µm per frame)."""
    return {"ToolToTracker": (TOOL @ tf.make_pose(np.eye(3), [n * 1e-3, 0.0, 0.0]), "OK")}


@pytest.mark.parametrize(
    "clock",
    [
        lambda n: 3600.0 + n * PERIOD,  # an hour ahead of the epoch the host uses
        lambda n: 1_700_000_000.0 + n * PERIOD * 3.7,  # a tracker clock 3.7x too fast
        lambda n: 1_700_000_000.0 - n * PERIOD,  # running backwards
    ],
    ids=["hour-off", "fast", "backwards"],
)
def test_a_measurement_uses_only_frames_that_arrive_after_the_call(clock) -> None:
    with FakePlus(_numbered, max_s=6.0) as plus:
        plus.stamp = clock
        with tracker(plus.port, frames=5) as tr:
            for _ in range(4):
                assert tr.measure() is not None
                time.sleep(0.1)  # frames pile up in the socket, as during a move
                with plus.lock:
                    sent_before = max(plus.frames)  # the newest frame sent before the call
                m = tr.measure()
                assert m is not None and m.frames == 5
                # the mean of five consecutive new frames: all after the call
                local = tf.compose(tf.inverse(TOOL), m.T_tracker_tool)
                first = local[0, 3] / 1e-3 - 2.0
                assert first > sent_before - 1.0, (first, sent_before)


def test_a_backlog_the_link_cannot_read_in_time_is_never_taken_for_new_frames(monkeypatch) -> None:
    """If what piled up during a move cannot be read within the bounds, the old frames could no
    longer be told from new ones: the measurement is refused (stale), not made of them."""
    from trackloop.hardware import tracker_link
    from trackloop.hardware.tracker_link import TrackerLinkError

    with FakePlus(_numbered, max_s=6.0) as plus, tracker(plus.port, frames=2) as tr:
        assert tr.measure() is not None
        monkeypatch.setattr(tracker_link, "_DRAIN_MAX_MESSAGES", 3)
        time.sleep(0.2)  # ~20 frames pile up, more than the link may read before measuring
        with pytest.raises(TrackerLinkError) as exc:
            tr.measure()
        assert exc.value.reason == "stale" and "piled up" in str(exc.value)
        monkeypatch.setattr(tracker_link, "_DRAIN_MAX_MESSAGES", 100_000)
        assert tr.measure() is not None  # with the bound back, the same link measures again
