"""NdiTracker: the package is optional (a clear InputError without it), the package's dummy
mode (skipped, with the reason, when scikit-surgerynditracker is not installed), and a mocked
NDITracker for what a dummy cannot show: tool by port handle or ROM index, NaN -> not measured,
refused matrices, new frames by frame number, stale, device errors, and k-frame averaging by the
very function IgtlTracker uses."""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from trackloop.errors import InputError, NoMeasurement
from trackloop.geometry import pose_from_rotvec
from trackloop.hardware import ndi, tracker_link
from trackloop.hardware.ndi import NdiTracker
from trackloop.hardware.tracker_link import TrackerLinkError
from trackloop.models.paper import IdealRobot
from trackloop.targeting import StopRule, TargetingLoop
from trackloop.targeting.stopping import Decision

TOOL = pose_from_rotvec([0.1, -0.2, 0.3], [10.0, 20.0, -1500.0])
NAN = np.full((4, 4), np.nan)
NAN[3] = [0.0, 0.0, 0.0, 1.0]  # what the package returns for a MISSING tool


class FakeNDI:
    """The part of sksurgerynditracker's NDITracker that NdiTracker uses, scripted: two tools
    (port handles 10 and 11); ``script`` gives, per read, (frame number, T of tool 10, T of tool
    11); the last entry repeats once the script is used up."""

    def __init__(self, settings: dict[str, Any], script: list[tuple[int, Any, Any]]) -> None:
        self.settings = settings
        self.script = script
        self.reads = 0
        self.calls: list[str] = []
        self.fail_on_read: int | None = None

    def get_tool_descriptions(self):
        return [10, 11], ["a.rom", "b.rom"]

    def start_tracking(self):
        self.calls.append("start")

    def stop_tracking(self):
        self.calls.append("stop")

    def close(self):
        self.calls.append("close")

    def get_frame(self):
        if self.fail_on_read is not None and self.reads >= self.fail_on_read:
            raise OSError("error when reading. the error was: ERROR: timeout")
        number, a, b = self.script[min(self.reads, len(self.script) - 1)]
        self.reads += 1
        stamp = 1_700_000_000.0 + number / 60.0
        return [10, 11], [stamp, stamp], [float(number), float(number)], [a, b], [0.1, 0.1]


def make(script, **kw) -> tuple[NdiTracker, list[FakeNDI]]:
    made: list[FakeNDI] = []

    def factory(settings):
        made.append(FakeNDI(settings, script))
        return made[-1]

    kw.setdefault("frame_timeout_s", 0.1)
    settings = kw.pop("settings", {"tracker type": "polaris", "romfiles": ["a.rom", "b.rom"]})
    return NdiTracker(settings, factory=factory, **kw), made


def noisy(rng, k):
    out = []
    for _ in range(k):
        T = TOOL.copy()
        T[:3, :3] = TOOL[:3, :3] @ Rotation.from_rotvec(rng.normal(0, 0.005, 3)).as_matrix()
        T[:3, 3] += rng.normal(0.0, 0.2, 3)
        out.append(T)
    return out


def test_without_the_package_a_clear_input_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "sksurgerynditracker", None)
    monkeypatch.setitem(sys.modules, "sksurgerynditracker.nditracker", None)
    tr = NdiTracker({"tracker type": "dummy"})  # constructing needs nothing
    with pytest.raises(InputError, match=r"install trackloop\[ndi\]"):
        tr.measure()


def test_settings_are_checked_before_anything_is_opened():
    bad: list[tuple[dict[str, Any], dict[str, Any], str]] = [
        ({"tracker type": "optotrak"}, {}, "settings['tracker type']: expected one of vega"),
        ({"tracker type": "vega", "smoothing buffer": 5}, {}, "trackloop averages frames"),
        ({"tracker type": "vega", "use quaternions": True}, {}, "use quaternions"),
        ({"tracker type": "vega"}, {"port_handle": 1, "rom_index": 0}, "give one of them"),
        ({"tracker type": "vega"}, {"rom_index": -1}, "rom_index: expected a whole number"),
        ({"tracker type": "vega"}, {"frames": 0}, "frames: expected a whole number in 1..1,000"),
        ({"tracker type": "vega"}, {"frame_timeout_s": 0}, "frame_timeout_s: expected seconds"),
    ]
    for settings, kw, message in bad:
        with pytest.raises(InputError) as exc:
            NdiTracker(settings, factory=lambda s: pytest.fail("opened"), **kw)
        assert message in str(exc.value) and "\n" not in str(exc.value)


def test_dummy_mode_of_the_real_package(tmp_path):
    pytest.importorskip(
        "sksurgerynditracker.nditracker",
        reason="scikit-surgerynditracker is not installed (pip install 'trackloop[ndi]')",
        exc_type=ImportError,  # a broken install (its compiled ndicapi) skips too
    )
    rom = tmp_path / "tool.rom"
    rom.write_bytes(b"")
    events: list = []
    with NdiTracker(
        {"tracker type": "dummy", "romfiles": [str(rom)]},
        on_event=lambda w, m: events.append(w),
    ) as tr:
        assert tr.measure() is None  # the dummy's tools are NaN: not measured
        assert tr.measure_tool() is None
        assert "tool.rom" in tr.source
    assert events == ["opened", "not_measured", "not_measured"]
    with pytest.raises(InputError, match="no tools"):
        NdiTracker({"tracker type": "dummy"}).open()
    with pytest.raises(InputError, match="romfiles"):
        NdiTracker({"tracker type": "dummy", "romfiles": [str(tmp_path / "none.rom")]}).open()


def test_k_frames_averaged_by_the_shared_function(rng):
    assert ndi.average_poses is tracker_link.average_poses  # shared, not copied
    poses = noisy(rng, 6)
    script = [(100 + i, poses[i], NAN) for i in range(6)]
    tr, made = make(script, frames=5)
    with tr:
        m = tr.measure()
    assert m is not None and m.frames == 5
    # frame 100 was current when measure() was called: not used; 101..105 are
    used = np.stack(poses[1:6])
    avg = tracker_link.average_poses(used)
    np.testing.assert_array_equal(m.T_tracker_tool, avg.T_mean)
    assert (m.spread_mm, m.spread_deg) == (avg.spread_mm, avg.spread_deg)
    R_ref = Rotation.from_matrix(used[:, :3, :3]).mean().as_matrix()
    np.testing.assert_allclose(m.T_tracker_tool[:3, :3], R_ref, atol=1e-12)
    np.testing.assert_allclose(m.T_tracker_tool[:3, 3], used[:, :3, 3].mean(axis=0), atol=1e-12)
    assert m.timestamp == pytest.approx(1_700_000_000.0 + 105 / 60.0)
    assert "a.rom" in m.source and "port handle 10" in m.source
    assert made[0].calls == ["start", "stop", "close"]
    assert made[0].settings["smoothing buffer"] == 1


def test_tool_by_port_handle_or_rom_index():
    script = [(1, TOOL, NAN), (2, TOOL, NAN), (3, NAN, TOOL), (4, NAN, TOOL)]
    tr, _ = make(script, port_handle=11)
    with tr:
        assert tr.measure() is None  # tool 11 is NaN in frame 2
        m = tr.measure()  # frames 3 (current, unused) and 4
        assert m is not None and "port handle 11" in m.source
    tr, _ = make(script, rom_index=1)
    with tr:
        assert tr.measure() is None
    for kw, message in (
        ({"port_handle": 12}, "port_handle: expected one of the tracker's"),
        ({"rom_index": 2}, "rom_index: expected 0..1"),
    ):
        tr, made = make(script, **kw)
        with pytest.raises(InputError, match=message):
            tr.open()
        assert made[0].calls == ["close"]


def test_nan_is_not_measured_and_bad_matrices_are_refused(rng):
    good = noisy(rng, 4)
    script = [(1, good[0], NAN), (2, good[1], NAN), (3, NAN, NAN), (4, good[2], NAN)]
    tr, _ = make(script, frames=3)
    with tr:
        assert tr.measure() is None  # one NaN frame among the three: the whole is not measured
    x2 = TOOL.copy()
    x2[:3, :3] *= 2.0
    script = [(1, TOOL, NAN), (2, TOOL, NAN), (3, x2, NAN), (4, TOOL, NAN)]
    tr, _ = make(script, frames=3)
    with tr, pytest.raises(TrackerLinkError) as exc:
        tr.measure()
    assert exc.value.reason == "refused" and "expected a rigid transform" in str(exc.value)
    assert exc.value.T_read is not None and np.array_equal(exc.value.T_read, x2)


def test_a_stuck_frame_number_is_stale_within_the_timeout():
    tr, _ = make([(7, TOOL, NAN)], frame_timeout_s=0.1)
    with tr:
        t = time.monotonic()
        with pytest.raises(TrackerLinkError) as exc:
            tr.measure()
        elapsed = time.monotonic() - t
    assert exc.value.reason == "stale" and isinstance(exc.value, NoMeasurement)
    assert str(exc.value).startswith("no new frame of NDI polaris tool a.rom")
    assert "frame number stuck at 7" in str(exc.value)
    assert 0.1 <= elapsed < 0.6


def test_a_device_error_is_no_measurement():
    tr, made = make([(1, TOOL, NAN), (2, TOOL, NAN)])
    with tr:
        made[0].fail_on_read = 1
        with pytest.raises(TrackerLinkError, match="reading a frame failed: error when reading"):
            tr.measure()


def test_the_loop_stops_on_an_ndi_tool_out_of_view():
    tr, _ = make([(1, NAN, NAN), (2, NAN, NAN)])
    target = pose_from_rotvec([0.0, 0.0, 0.0], [0.0, 0.0, 100.0])
    with tr:
        result = TargetingLoop(np.eye(4), StopRule(max_iterations=2)).run(
            IdealRobot(np.eye(4)), tr, target
        )
    assert result.stop_reason is Decision.NO_MEASUREMENT
