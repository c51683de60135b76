"""An NDI tracker (Polaris, Vega, Aurora) read directly through scikit-surgerynditracker, as a
:class:`~trackloop.targeting.protocols.Tracker` for the targeting loop.

The package is optional (``pip install "trackloop[ndi]"``) and imported only when a tracker is
opened. :class:`NdiTracker` follows the rules of
:class:`~trackloop.hardware.tracker_link.IgtlTracker` where they apply:

- a tool is chosen by its port handle or by its ROM index (the order of ``romfiles``, or of the
  wired ports of an Aurora);
- NaN in the tool's matrix (the package's way of saying ``MISSING`` / ``DISABLED``) is *not
  measured*: :meth:`NdiTracker.measure` returns ``None``;
- a finite matrix that is not rigid within :data:`~trackloop.targeting.checks.POSE_ATOL` is
  refused: :class:`~trackloop.hardware.tracker_link.TrackerLinkError` (``refused``);
- only new frames count: a frame is new when its frame number (the tracker's 60 Hz counter)
  differs from the last one read; the frame current when :meth:`NdiTracker.measure` is called
  is not used (it may predate the call), so a measurement takes ``frames`` frames after it;
- no new frame within ``frame_timeout_s``: ``TrackerLinkError`` (``stale``);
- ``frames`` > 1 are averaged by the same function as the OpenIGTLink tracker
  (:func:`~trackloop.hardware.tracker_link.average_poses`).

The package's ``"dummy"`` tracker type has no device: it is not started, its frame numbers are
all 0 (so every read counts as new) and every tool is NaN (not measured). The timestamp of a
measurement is the host clock at the read, as the package reports it (NDI's own clock is the
frame number). A device error during a read raises ``TrackerLinkError`` (``link``); nothing
reconnects the serial or network link: :meth:`NdiTracker.close` and :meth:`NdiTracker.open`
again. The library never prints (the package itself prints nothing unless its ``verbose``
setting is on).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trackloop.errors import InputError, NotRigidError
from trackloop.hardware.tracker_link import (
    EventCallback,
    TrackerLinkError,
    average_poses,
    averaged_measurement,
)
from trackloop.hardware.transport import report_event
from trackloop.targeting import checks
from trackloop.targeting.protocols import Measurement
from trackloop.validate import is_number, is_whole

__all__ = ["INSTALL_HINT", "NdiTracker", "average_poses"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
#: What to do when scikit-surgerynditracker is missing.
INSTALL_HINT = (
    "NdiTracker needs the optional package scikit-surgerynditracker: "
    "install trackloop[ndi] (pip install 'trackloop[ndi]')"
)
#: Tracker types the package knows.
TRACKER_TYPES = ("vega", "polaris", "aurora", "dummy")


def _default_factory(settings: dict[str, Any]) -> Any:
    try:
        from sksurgerynditracker.nditracker import NDITracker
    except ImportError as exc:
        raise InputError(f"{INSTALL_HINT} ({exc})") from None
    return NDITracker(settings)


class NdiTracker:
    """One tool of an NDI tracker, measured through scikit-surgerynditracker.

    Parameters
    ----------
    settings : Mapping
        The package's configuration: ``{"tracker type": "vega", "ip address": ...,
        "romfiles": [...]}``, ``{"tracker type": "polaris", "romfiles": [...]}``,
        ``{"tracker type": "aurora"}``, ``{"tracker type": "dummy"}``. trackloop averages
        frames itself: a ``"smoothing buffer"`` other than 1 and ``"use quaternions"`` are
        refused.
    port_handle : int, optional
        The tool's port handle.
    rom_index : int, optional
        The tool's index among the package's tools (the order of ``romfiles``); used when
        ``port_handle`` is not given, 0 (the first tool) by default.
    frames : int
        New frames averaged per measurement, 1..1000 (default 1).
    frame_timeout_s : float
        Longest wait for each new frame, seconds (default 0.5).
    poll_s : float
        Pause between two reads that gave the same frame, seconds (default 0.005; the tracker
        makes a frame every 1/60 s).
    on_event : callable (what, message) -> None, optional
        Told of ``opened``, ``stale``, ``not_measured``, ``refused`` and ``link`` events; what
        it raises is logged, not propagated.
    factory : callable (settings dict) -> tracker, optional
        Makes the package's tracker (``NDITracker`` by default); for tests, an object with the
        same ``get_tool_descriptions``, ``start_tracking``, ``get_frame``, ``stop_tracking``
        and ``close``.

    Raises
    ------
    InputError
        A bad setting, naming it.
    """

    def __init__(
        self,
        settings: Mapping[str, Any],
        port_handle: int | None = None,
        rom_index: int | None = None,
        frames: int = 1,
        frame_timeout_s: float = 0.5,
        poll_s: float = 0.005,
        *,
        on_event: EventCallback | None = None,
        factory: Callable[[dict[str, Any]], Any] | None = None,
    ) -> None:
        if not isinstance(settings, Mapping):
            raise InputError(
                f"settings: expected the package's configuration as a mapping, got "
                f"{type(settings).__name__}"
            )
        kind = settings.get("tracker type")
        if kind not in TRACKER_TYPES:
            raise InputError(
                f"settings['tracker type']: expected one of {', '.join(TRACKER_TYPES)}, "
                f"got {kind!r}"
            )
        if settings.get("smoothing buffer", 1) != 1:
            raise InputError(
                f"settings['smoothing buffer']: trackloop averages frames itself (frames=k); "
                f"expected 1 or absent, got {settings['smoothing buffer']!r}"
            )
        if settings.get("use quaternions", False):
            raise InputError("settings['use quaternions']: expected false or absent (4x4 poses)")
        if port_handle is not None and rom_index is not None:
            raise InputError(
                f"port_handle / rom_index: give one of them, got port_handle={port_handle!r} "
                f"and rom_index={rom_index!r}"
            )
        if port_handle is not None and not is_whole(port_handle):
            raise InputError(f"port_handle: expected a whole number, got {port_handle!r}")
        if rom_index is not None and not (is_whole(rom_index) and int(rom_index) >= 0):
            raise InputError(f"rom_index: expected a whole number >= 0, got {rom_index!r}")
        if not is_whole(frames) or not 1 <= int(frames) <= 1000:
            raise InputError(f"frames: expected a whole number in 1..1,000, got {frames!r}")
        for name, value in (("frame_timeout_s", frame_timeout_s), ("poll_s", poll_s)):
            ok = is_number(value) and math.isfinite(float(value)) and 0 < float(value) <= 60
            if not ok:
                raise InputError(f"{name}: expected seconds > 0 and <= 60, got {value!r}")
        self.settings = dict(settings)
        self.settings["smoothing buffer"] = 1
        self.kind: str = str(kind)
        self.port_handle = None if port_handle is None else int(port_handle)
        self.rom_index = 0 if rom_index is None and port_handle is None else rom_index
        self.frames = int(frames)
        self.frame_timeout_s = float(frame_timeout_s)
        self.poll_s = float(poll_s)
        self._on_event = on_event
        self._factory = factory if factory is not None else _default_factory
        self._device: Any = None
        self._index: int | None = None  # position of the tool in get_frame's lists
        self._last_frame_number: float | None = None
        self.source = ""

    def __repr__(self) -> str:
        state = "open" if self._device is not None else "closed"
        return f"NdiTracker({self.kind}, tool={self.source or '?'}, {state})"

    def _event(self, what: str, message: str) -> None:
        report_event(log, self._on_event, what, message)

    # -- device -------------------------------------------------------------------------------

    def open(self) -> NdiTracker:
        """Connect to the tracker, find the tool, start tracking; idempotent.

        Raises
        ------
        InputError
            The package is missing (install ``trackloop[ndi]``), a setting is refused by it, a
            ROM file is missing, or the tool is not among the tracker's.
        TrackerLinkError
            ``link``: the device cannot be reached or started.
        """
        if self._device is not None:
            return self
        try:
            device = self._factory(dict(self.settings))
        except InputError:
            raise
        except FileNotFoundError as exc:
            raise InputError(f"settings['romfiles']: {exc}") from None
        except (KeyError, ValueError) as exc:
            raise InputError(f"settings: the NDI package refused them: {exc}") from None
        except OSError as exc:
            raise TrackerLinkError("link", f"NDI {self.kind}: cannot connect: {exc}") from None
        try:
            handles, descriptions = device.get_tool_descriptions()
            handles, descriptions = list(handles), list(descriptions)
            if not handles:
                raise InputError(
                    f"NDI {self.kind}: no tools (give settings['romfiles'], or plug a tool "
                    f"into an Aurora)"
                )
            if self.port_handle is not None:
                if self.port_handle not in handles:
                    raise InputError(
                        f"port_handle: expected one of the tracker's {handles}, got "
                        f"{self.port_handle}"
                    )
                index = handles.index(self.port_handle)
            else:
                index = int(self.rom_index or 0)
                if index >= len(handles):
                    raise InputError(
                        f"rom_index: expected 0..{len(handles) - 1} (the tracker has "
                        f"{len(handles)} tools: {descriptions}), got {index}"
                    )
            if self.kind != "dummy":
                device.start_tracking()
        except InputError:
            self._close_device(device)
            raise
        except (OSError, ValueError) as exc:
            self._close_device(device)
            raise TrackerLinkError("link", f"NDI {self.kind}: cannot start: {exc}") from None
        self._device = device
        self._index = index
        self._last_frame_number = None
        self.source = f"NDI {self.kind} tool {descriptions[index]} (port handle {handles[index]})"
        self._event("opened", self.source)
        return self

    def _close_device(self, device: Any) -> None:
        try:
            device.close()
        except Exception as exc:  # the package raises ValueError on a dummy, IOError, ...
            log.debug("NDI close: %s", exc)

    def close(self) -> None:
        """Stop tracking and close the device (idempotent)."""
        device, self._device = self._device, None
        if device is not None:
            if self.kind != "dummy":
                try:
                    device.stop_tracking()
                except Exception as exc:
                    log.debug("NDI stop_tracking: %s", exc)
            self._close_device(device)

    def __enter__(self) -> NdiTracker:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- reading ------------------------------------------------------------------------------

    def _read(self) -> tuple[Array, float | None, float | None]:
        """(matrix, frame number, timestamp) of the tool in the tracker's current frame."""
        assert self._device is not None and self._index is not None
        try:
            _handles, stamps, numbers, tracking, _quality = self._device.get_frame()
        except (OSError, ValueError) as exc:
            message = f"{self.source}: reading a frame failed: {exc}"
            self._event("link", message)
            raise TrackerLinkError("link", message) from None
        i = self._index
        try:
            T = np.array(tracking[i], dtype=np.float64).reshape(4, 4)
        except (IndexError, TypeError, ValueError) as exc:
            message = f"{self.source}: expected a 4x4 matrix from get_frame, got {exc}"
            self._event("refused", message)
            raise TrackerLinkError("refused", message) from None
        number = None if self.kind == "dummy" else _float_or_none(numbers, i)
        return T, number, _float_or_none(stamps, i)

    def _next_new(self, until: float) -> tuple[Array, float | None]:
        """The tool's matrix and timestamp in the next new frame, or ``stale``."""
        while True:
            T, number, stamp = self._read()
            if number is None or number != self._last_frame_number:
                self._last_frame_number = number
                return T, stamp
            if time.monotonic() >= until:
                message = (
                    f"no new frame of {self.source} within {self.frame_timeout_s:g} s "
                    f"(frame number stuck at {number:g})"
                )
                self._event("stale", message)
                raise TrackerLinkError("stale", message, self.source)
            time.sleep(self.poll_s)

    def measure(self) -> Measurement | None:
        """The tool's pose ``T_tracker_tool`` from ``frames`` new frames, averaged, or ``None``
        when not measured (NaN: out of view, disabled).

        Raises
        ------
        TrackerLinkError
            A :class:`~trackloop.errors.NoMeasurement`: ``stale``, ``refused`` (a finite
            matrix that is not rigid), ``link`` (a device error).
        InputError
            As :meth:`open`, which is called when the tracker is not open.
        """
        self.open()
        if self.kind != "dummy":  # the frame current now may predate the call: not used
            _T, self._last_frame_number, _stamp = self._read()
        poses: list[Array] = []
        stamp: float | None = None
        for _ in range(self.frames):
            T, stamp = self._next_new(time.monotonic() + self.frame_timeout_s)
            if not np.isfinite(T).all():
                self._event("not_measured", f"{self.source}: NaN (missing or disabled)")
                return None
            try:
                poses.append(checks.check_pose(T, self.source))
            except NotRigidError as exc:
                message = f"{self.source}: refused: {exc}"
                self._event("refused", message)
                raise TrackerLinkError("refused", message, self.source, T_read=T) from None
        return averaged_measurement(np.stack(poses), stamp, self.source, "NDI frame")

    def measure_tool(self) -> Array | None:
        """:meth:`measure`'s pose alone (the :class:`~trackloop.targeting.protocols.Tracker`
        protocol)."""
        m = self.measure()
        return None if m is None else m.T_tracker_tool


def _float_or_none(values: Any, i: int) -> float | None:
    try:
        v = float(values[i])
    except (IndexError, TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None
