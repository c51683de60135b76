"""The optical tracker seen through PLUS Server or 3D Slicer over OpenIGTLink, as a
:class:`~trackloop.targeting.protocols.Tracker` for the targeting loop.

:class:`IgtlTracker` connects as a client (:func:`trackloop.hardware.transport.connect`), sends
one version 2 message at once so that PLUS answers in version 2 with ``TransformStatus``
metadata, and turns the TRANSFORM messages of the tool (and of an optional reference DRF and
target) into :class:`~trackloop.targeting.protocols.Measurement` values. Its rules, all of them
documented in ``docs/tracker-link.md``:

New frames only
    :meth:`IgtlTracker.measure` first discards what piled up in the socket since the last call
    (frames taken while the robot moved), then waits for ``frames`` new frames of the tool. A
    frame is new when its tracker timestamp differs from the last one of the same device: the
    same frame sent again is not a new frame (a timestamp of exactly 0, i.e. a sender that
    stamps nothing, makes every message new).
Stale
    No new frame within ``frame_timeout_s`` (of the call, then of the previous frame) raises
    :class:`TrackerLinkError` (a :class:`~trackloop.errors.NoMeasurement`, reason ``stale``):
    ``no new frame of ToolToTracker within 0.5 s; ...``. That is how a tool out of view looks
    with PLUS's default ``SendValidTransformsOnly``: it is simply not sent.
Not measured
    A TRANSFORM whose ``TransformStatus`` is not ``OK`` (``MISSING``, ``OUT_OF_VIEW``,
    ``OUT_OF_VOLUME``, ``INVALID``), whose ``TransformValid`` is false, or that is exactly the
    identity with no status at all (PLUS's placeholder for an invalid tool when it talks
    version 1) is *not measured*: :meth:`~IgtlTracker.measure` returns ``None``, the loop's
    ``no_measurement`` (line of sight lost). One such frame among the ``frames`` to average
    makes the whole measurement not measured.
Refused
    A matrix with NaN / inf or not rigid within
    :data:`~trackloop.targeting.checks.POSE_ATOL` (a ``x2`` matrix, a reflection) is refused:
    :meth:`~IgtlTracker.measure` raises :class:`TrackerLinkError` (reason ``refused``, the
    matrix in :attr:`TrackerLinkError.T_read`) and never returns it, alone or averaged in.
Averaged
    ``frames`` > 1 new frames of a static tool are averaged by :func:`average_poses` (chordal
    mean rotation, mean translation) with their RMS spread; the timestamp is the last frame's.
Reference
    With ``reference`` set, each tool frame is paired with the reference frame of the same
    tracker timestamp (within ``sync_tolerance_s``) and the pose returned is
    ``T_reference_tool = T_tracker_reference^-1 T_tracker_tool``.
Link
    A dropped link, a stalled message or a malformed one (a CRC mismatch: its pose is never
    used) closes the stream; the call reconnects, at most ``reconnect_attempts`` times, and
    raises :class:`TrackerLinkError` (reason ``link``) with the reason when it cannot. Every
    wait has a deadline (see :meth:`TrackerLinkConfig.worst_case_s`).
Other messages
    Only TRANSFORMs are decoded. Every other message on the connection (STATUS keep-alives, an
    ultrasound IMAGE that PLUS streams beside the poses) is read and its CRC checked as it
    arrives, then dropped undecoded: it only tells that the link is alive. A PLUS stream of a
    640x480 IMAGE at 30 fps beside the tool at 200 Hz is followed with every tool frame
    handed out (``trackloop bench``, ``docs/tracker-link.md``).

Events (``on_event(what, message)``, for the session log): ``connected``, ``dropped``,
``reconnected``, ``reconnect_failed``, ``stale``, ``not_measured``, ``refused``, ``version``
(the server answers in version 1: no ``TransformStatus``). The library never prints; it logs to
the logger ``trackloop.hardware.tracker_link``. A tracker is used from one thread at a time.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any, Final, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trackloop.errors import InputError, NoMeasurement, NotRigidError
from trackloop.geometry import transforms as tf
from trackloop.hardware.hosts import check_host
from trackloop.hardware.igtl import (
    Header,
    IgtlError,
    Message,
    Transform,
    body_crc,
    encode_request,
)
from trackloop.hardware.transport import IgtlStream, connect, report_event
from trackloop.targeting import checks
from trackloop.targeting.protocols import Measurement
from trackloop.validate import is_number, is_whole

__all__ = [
    "DEFAULT_PORT",
    "DEFAULT_TOOL",
    "EventCallback",
    "Frame",
    "IgtlTracker",
    "PoseAverage",
    "TrackerLinkConfig",
    "TrackerLinkError",
    "average_poses",
    "averaged_measurement",
    "classify",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]
#: ``on_event(what, message)``: a link event for the session log.
EventCallback = Callable[[str, str], None]

#: PLUS Server's default OpenIGTLink port.
DEFAULT_PORT: Final[int] = 18944
#: Default tool device name (PLUS names transforms ``<From>To<To>``).
DEFAULT_TOOL: Final[str] = "ToolToTracker"
#: Largest number of frames one measurement may average (a documented cap).
MAX_FRAMES: Final[int] = 1000
#: Values of ``TransformValid`` metadata that mean "not valid" (compared in lower case).
_FALSE = frozenset({"false", "0", "no", "off"})
_NAME_SIZE = 20
_HISTORY = 64  # frames kept per device
_MAX_SEEN = 32  # other device names remembered, for the stale message
_DRAIN_MAX_MESSAGES = 100_000
_MAX_BACKOFF_S = 2.0
#: Time a server may go on sending version 1 after the handshake (PLUS switches a client to
#: version 2 once it has read the client's version 2 message), seconds.
_UPGRADE_GRACE_S = 1.0


def _transforms_only(header: Header) -> bool:
    """Which messages the link decodes: TRANSFORMs. The others (PLUS's STATUS keep-alives, an
    ultrasound IMAGE on the same connection, ...) only tell that the link is alive: the stream
    checks their CRC and drops them undecoded."""
    return header.type == "TRANSFORM"


class TrackerLinkError(NoMeasurement):
    """No measurement, and why: the loop stops with ``no_measurement`` and this message.

    Parameters
    ----------
    reason : str
        ``"stale"`` (no new frame within the frame timeout), ``"refused"`` (a non-finite or
        non-rigid matrix), ``"link"`` (no connection, or lost and not restored), ``"closed"``
        (used after :meth:`IgtlTracker.close`).
    message : str
        For people: what happened and what was expected.
    device : str
        The device (transform name) it is about, ``""`` for the link as a whole.
    T_read : ndarray (4, 4), optional
        For ``refused``: the matrix as received (for the record; never use it as a pose).
    """

    def __init__(
        self, reason: str, message: str, device: str = "", T_read: Array | None = None
    ) -> None:
        super().__init__(message)
        self.reason = reason
        self.device = device
        self.T_read = T_read

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.reason, str(self), self.device, self.T_read))


# --------------------------------------------------------------------------------------------
# Averaging, shared by every tracker of trackloop.hardware
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PoseAverage:
    """The mean of ``frames`` poses and their RMS spread about it.

    Attributes
    ----------
    T_mean : ndarray (4, 4)
        Chordal mean rotation (the rotation nearest, in Frobenius norm, to the sum of the
        rotation blocks; the same as the quaternion mean of Markley et al. 2007 and
        :meth:`scipy.spatial.transform.Rotation.mean`) and mean translation, mm.
    spread_mm : float or None
        RMS distance of the frames' origins from the mean origin, mm; ``None`` for one frame.
    spread_deg : float or None
        RMS rotation angle between each frame and the mean rotation, degrees; ``None`` for
        one frame.
    frames : int
        Number of poses averaged.
    """

    T_mean: Array
    spread_mm: float | None
    spread_deg: float | None
    frames: int


def average_poses(T_frames: ArrayLike, name: str = "frame") -> PoseAverage:
    """Average the poses of a static tool: chordal mean rotation, mean translation, RMS spread.

    Every pose is checked (:func:`~trackloop.targeting.checks.check_pose`) before any
    arithmetic, so a bad pose is never averaged in.

    Parameters
    ----------
    T_frames : array_like (k, 4, 4)
        The poses, k >= 1, mm.
    name : str
        What they are, for the error message.

    Returns
    -------
    PoseAverage

    Raises
    ------
    NotRigidError
        If one pose is not a finite rigid transform within
        :data:`~trackloop.targeting.checks.POSE_ATOL` (the message names which).
    InputError
        If ``T_frames`` is not a non-empty stack of 4x4 matrices.

    >>> import numpy as np
    >>> from trackloop.geometry import pose_from_rotvec
    >>> a = pose_from_rotvec([0.0, 0.0, 0.01], [1.0, 0.0, 0.0])
    >>> b = pose_from_rotvec([0.0, 0.0, -0.01], [-1.0, 0.0, 0.0])
    >>> avg = average_poses([a, b])
    >>> bool(np.allclose(avg.T_mean, np.eye(4))), round(avg.spread_mm, 9), avg.frames
    (True, 1.0, 2)
    """
    stack = np.asarray(T_frames)
    if stack.ndim != 3 or stack.shape[1:] != (4, 4) or stack.shape[0] < 1:
        raise InputError(
            f"{name}s to average: expected a stack (k, 4, 4) with k >= 1, got shape {stack.shape}"
        )
    k = stack.shape[0]
    poses = np.stack([checks.check_pose(stack[i], f"{name} {i + 1} of {k}") for i in range(k)])
    R = tf.project_to_so3(poses[:, :3, :3].sum(axis=0))
    t = poses[:, :3, 3].mean(axis=0)
    T_mean = tf.make_pose(R, t)
    if k == 1:
        return PoseAverage(T_mean, None, None, 1)
    d_mm = np.linalg.norm(poses[:, :3, 3] - t, axis=-1)
    D = np.swapaxes(R, -1, -2)[None] @ poses[:, :3, :3]  # R_mean^T R_i
    cos = np.clip((np.trace(D, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    # arccos loses precision near 0; the chordal angle from the skew part does not
    sin = (
        np.linalg.norm(
            np.stack(
                [D[:, 2, 1] - D[:, 1, 2], D[:, 0, 2] - D[:, 2, 0], D[:, 1, 0] - D[:, 0, 1]], -1
            ),
            axis=-1,
        )
        / 2.0
    )
    ang = np.arctan2(sin, cos)
    return PoseAverage(
        T_mean,
        float(np.sqrt(np.mean(d_mm**2))),
        float(np.degrees(np.sqrt(np.mean(ang**2)))),
        k,
    )


def averaged_measurement(
    T_frames: ArrayLike, timestamp: float | None, source: str, name: str = "frame"
) -> Measurement:
    """A :class:`~trackloop.targeting.protocols.Measurement` of the mean of ``T_frames``
    (:func:`average_poses`), with ``timestamp`` (the last frame's) and ``source``."""
    avg = average_poses(T_frames, name)
    return Measurement(
        T_tracker_tool=avg.T_mean,
        timestamp=timestamp,
        frames=avg.frames,
        spread_mm=avg.spread_mm,
        spread_deg=avg.spread_deg,
        source=source,
    )


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------


#: Longest device name, characters (a documented cap). OpenIGTLink's header holds 20 bytes of a
#: device name; a longer name arrives whole only in a version 2 message's ``IGTL_DEVICE_NAME``
#: metadata (PLUS and Slicer send it so), which the link matches (:meth:`IgtlTracker._match`).
#: PLUS's ``<From>To<To>`` names and Slicer's node names are far shorter: a longer one is a
#: mistake (a path, a pose pasted in the wrong place).
MAX_NAME_CHARS: Final[int] = 64


def _name(value: object, field: str, optional: bool) -> str | None:
    if value is None and optional:
        return None
    if not isinstance(value, str) or not value:
        what = "a device name (str) or none" if optional else "a device name (a non-empty str)"
        raise InputError(f"{field}: expected {what}, got {value!r}")
    if not (value.isascii() and value.isprintable()):
        raise InputError(f"{field}: expected printable ASCII (an OpenIGTLink name), got {value!r}")
    if len(value) > MAX_NAME_CHARS:
        raise InputError(
            f"{field}: expected a device name of at most {MAX_NAME_CHARS} characters, got "
            f"{len(value)} ({value[:24]!r}...)"
        )
    return value


def _seconds(value: object, field: str, lo: float, hi: float, lo_open: bool = True) -> float:
    if not is_number(value):
        raise InputError(f"{field}: expected a number of seconds, got {value!r}")
    v = float(value)  # type: ignore[arg-type]
    ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi
    if not ok:
        bound = f"{'>' if lo_open else '>='} {lo:g} and <= {hi:g}"
        raise InputError(f"{field}: expected seconds {bound}, got {value!r}")
    return v


def _int(value: object, field: str, lo: int, hi: int) -> int:
    if not is_whole(value):
        raise InputError(f"{field}: expected a whole number, got {value!r}")
    v = int(value)  # type: ignore[call-overload]
    if not lo <= v <= hi:
        raise InputError(f"{field}: expected a whole number in {lo}..{hi:,}, got {v}")
    return v


@dataclass(frozen=True, slots=True)
class TrackerLinkConfig:
    """Settings of an :class:`IgtlTracker`, validated on creation (each error names its field).

    Attributes
    ----------
    host : str
        Address of PLUS Server or Slicer (default ``127.0.0.1``).
    port : int
        Its OpenIGTLink port, 1..65535 (default 18944, PLUS's).
    tool : str
        Device (transform) name of the tool DRF (default ``ToolToTracker``).
    target : str or None
        Device name of the target: a target DRF (``TargetToTracker``) or a planned target
        transform (see ``target_mode``); ``None``: :meth:`IgtlTracker.measure_target` is off.
    reference : str or None
        Device name of a reference DRF (``ReferenceToTracker``); when set, the tool (and a
        tracked target) is returned relative to it. ``None``: poses in the tracker frame.
    frames : int
        New frames averaged per measurement, 1..1000 (default 1).
    frame_timeout_s : float
        Longest wait for each new frame, seconds (default 0.5): past it, the stream is stale.
    connect_timeout_s : float
        Longest wait for one connection attempt, seconds (default 2).
    reconnect_attempts : int
        Connection attempts after a dropped link, within one call, 0..100 (default 3).
    reconnect_backoff_s : float
        Wait before the second attempt, doubled before each next one up to 2 s, seconds
        (default 0.2); the first attempt is immediate.
    sync_tolerance_s : float
        Largest difference of the tracker timestamps of a tool frame and the reference frame
        it is paired with, seconds (default 0.002; PLUS stamps one tracker frame's transforms
        alike).
    target_mode : str
        ``"tracked"`` (default): the target is a DRF streamed like the tool (new frames,
        averaged, relative to the reference). ``"planned"``: a transform sent when it changes
        (Slicer sends a transform node when it is modified): its latest value, as sent, in the
        frame the tool is returned in.
    """

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    tool: str = DEFAULT_TOOL
    target: str | None = None
    reference: str | None = None
    frames: int = 1
    frame_timeout_s: float = 0.5
    connect_timeout_s: float = 2.0
    reconnect_attempts: int = 3
    reconnect_backoff_s: float = 0.2
    sync_tolerance_s: float = 0.002
    target_mode: Literal["tracked", "planned"] = "tracked"

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        check_host(self.host, "host")  # printable, no spaces: a name or an IP address
        set_(self, "port", _int(self.port, "port", 1, 65535))
        set_(self, "tool", _name(self.tool, "tool", optional=False))
        set_(self, "target", _name(self.target, "target", optional=True))
        set_(self, "reference", _name(self.reference, "reference", optional=True))
        names = [n for n in (self.tool, self.target, self.reference) if n is not None]
        if len(set(names)) != len(names):
            raise InputError(
                f"tool / target / reference: expected three different device names, got "
                f"tool={self.tool!r}, target={self.target!r}, reference={self.reference!r}"
            )
        set_(self, "frames", _int(self.frames, "frames", 1, MAX_FRAMES))
        set_(self, "frame_timeout_s", _seconds(self.frame_timeout_s, "frame_timeout_s", 0, 60))
        set_(
            self,
            "connect_timeout_s",
            _seconds(self.connect_timeout_s, "connect_timeout_s", 0, 60),
        )
        set_(
            self,
            "reconnect_attempts",
            _int(self.reconnect_attempts, "reconnect_attempts", 0, 100),
        )
        set_(
            self,
            "reconnect_backoff_s",
            _seconds(self.reconnect_backoff_s, "reconnect_backoff_s", 0, 10, lo_open=False),
        )
        set_(
            self,
            "sync_tolerance_s",
            _seconds(self.sync_tolerance_s, "sync_tolerance_s", 0, 1, lo_open=False),
        )
        if self.target_mode not in ("tracked", "planned"):
            raise InputError(
                f"target_mode: expected 'tracked' or 'planned', got {self.target_mode!r}"
            )

    @classmethod
    def from_mapping(cls, data: object, where: str = "tracker") -> TrackerLinkConfig:
        """Settings from a parsed TOML / JSON table; keys as the attributes, all optional.

        Parameters
        ----------
        data : Mapping
            E.g. the ``[tracker]`` section of a session file.
        where : str
            Where it comes from, put in front of every error (``"session.toml [tracker]"``).

        Raises
        ------
        InputError
            ``WHERE: FIELD: expected ..., got ...``, or an unknown key, or not a table.

        >>> TrackerLinkConfig.from_mapping({"port": 18945, "frames": 5}).frames
        5
        >>> TrackerLinkConfig.from_mapping({"prot": 1}, "s.toml [tracker]")
        Traceback (most recent call last):
        ...
        trackloop.errors.InputError: s.toml [tracker]: unknown key 'prot', expected one of ...
        """
        keys = [f.name for f in fields(cls)]
        if not isinstance(data, Mapping):
            raise InputError(
                f"{where}: expected a table with keys {', '.join(keys)}, got {type(data).__name__}"
            )
        unknown = [k for k in data if k not in keys]
        if unknown:
            raise InputError(
                f"{where}: unknown key {unknown[0]!r}, expected one of {', '.join(keys)}"
            )
        try:
            return cls(**dict(data))
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None

    def worst_case_s(self) -> float:
        """Upper bound on the time one call spends reconnecting before it gives up, seconds:
        ``reconnect_attempts`` connection attempts of ``connect_timeout_s`` each and the waits
        between them (a refused connection fails at once, so the waits dominate on a local
        host). A whole :meth:`IgtlTracker.measure` is bounded by this plus
        ``(frames + 1) * frame_timeout_s`` per connection it gets."""
        waits = sum(_backoff(self.reconnect_backoff_s, i) for i in range(self.reconnect_attempts))
        return self.reconnect_attempts * self.connect_timeout_s + waits


def _backoff(first_s: float, attempt: int) -> float:
    """Wait before connection attempt ``attempt`` (0-based) of a reconnection."""
    if attempt == 0:
        return 0.0
    return float(min(first_s * 2.0 ** (attempt - 1), _MAX_BACKOFF_S))


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Frame:
    """One TRANSFORM of a device as received, and what trackloop makes of it.

    Attributes
    ----------
    device : str
        The device (transform) name.
    T : ndarray (4, 4)
        The matrix as sent (float32 values as float64, mm); meaningful only when ``valid``.
    timestamp : float or None
        The tracker's timestamp, seconds (UTC for PLUS); ``None`` when the sender put 0.
    status : str or None
        ``TransformStatus`` metadata (``None`` when absent: version 1, other senders).
    kind : str
        ``"ok"``, ``"not_measured"`` (status not OK, ``TransformValid`` false, or an identity
        without status) or ``"refused"`` (NaN / inf, or not rigid).
    reason : str
        Why it is not valid (``""`` when it is).
    version : int
        The message's header version.
    received : float
        ``time.monotonic()`` when it was read.
    seq : int
        Its arrival number on this tracker (frames of all devices counted together).
    """

    device: str
    T: Array
    timestamp: float | None
    status: str | None
    kind: Literal["ok", "not_measured", "refused"]
    reason: str
    version: int
    received: float
    seq: int = 0

    @property
    def valid(self) -> bool:
        """Whether the frame is a measured, finite, rigid pose."""
        return self.kind == "ok"


def classify(msg: Message, device: str, tracked: bool = True, seq: int = 0) -> Frame:
    """The :class:`Frame` of a TRANSFORM message (see the module docstring for the rules).

    Parameters
    ----------
    msg : Message
        A decoded TRANSFORM.
    device : str
        The configured name it was matched to.
    tracked : bool
        Whether it is a tracked DRF (an exact identity with no status is then PLUS's
        placeholder for an invalid tool, not a pose); false for a planned target.
    seq : int
        Arrival number, for ordering.
    """
    content = msg.content
    if not isinstance(content, Transform):
        raise InputError(f"{msg.type} {msg.device!r}: expected a TRANSFORM message")
    T = content.matrix
    status = msg.transform_status
    valid_meta = msg.metadata.get("TransformValid")
    raw = msg.header.timestamp_raw
    stamp = None if raw == 0 else msg.timestamp
    kind: Literal["ok", "not_measured", "refused"] = "ok"
    reason = ""
    if status is not None and status.strip().upper() != "OK":
        kind, reason = "not_measured", f"TransformStatus {status}"
    elif valid_meta is not None and valid_meta.strip().lower() in _FALSE:
        kind, reason = "not_measured", f"TransformValid {valid_meta}"
    else:
        try:
            checks.check_pose(T, device)
        except NotRigidError as exc:
            kind, reason = "refused", f"refused: {exc}"
        else:
            if tracked and status is None and valid_meta is None and np.array_equal(T, np.eye(4)):
                kind = "not_measured"
                reason = (
                    "identity matrix without TransformStatus (PLUS's placeholder for an "
                    "invalid tool in version 1)"
                )
    return Frame(device, T, stamp, status, kind, reason, msg.version, time.monotonic(), seq)


# --------------------------------------------------------------------------------------------
# The tracker
# --------------------------------------------------------------------------------------------


class IgtlTracker:
    """The tool (and target) as measured by a tracker behind PLUS Server or Slicer.

    Implements :class:`~trackloop.targeting.protocols.Tracker` (``measure()`` /
    ``measure_tool()``), plus :meth:`measure_target`, :meth:`read_frame` (one frame as
    received, for ``trackloop tracker-check``) and :meth:`close`; a context manager
    (``with IgtlTracker(...) as tracker:`` connects, and closes on exit).

    Parameters
    ----------
    host, port, tool, target, reference, frames, frame_timeout_s, connect_timeout_s,
    reconnect_attempts, reconnect_backoff_s, sync_tolerance_s, target_mode
        As in :class:`TrackerLinkConfig` (the same defaults: ``127.0.0.1``, 18944,
        ``ToolToTracker``, no target, no reference, 1 frame, 0.5 s, 2 s, 3 attempts, 0.2 s,
        0.002 s, ``"tracked"``).
    on_event : callable (what, message) -> None, optional
        Told of link events (see the module docstring); what it raises is logged, not
        propagated.

    Raises
    ------
    InputError
        A bad setting, naming it.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        tool: str = DEFAULT_TOOL,
        target: str | None = None,
        reference: str | None = None,
        frames: int = 1,
        frame_timeout_s: float = 0.5,
        connect_timeout_s: float = 2.0,
        reconnect_attempts: int = 3,
        reconnect_backoff_s: float = 0.2,
        sync_tolerance_s: float = 0.002,
        target_mode: Literal["tracked", "planned"] = "tracked",
        *,
        on_event: EventCallback | None = None,
    ) -> None:
        self.config = TrackerLinkConfig(
            host=host,
            port=port,
            tool=tool,
            target=target,
            reference=reference,
            frames=frames,
            frame_timeout_s=frame_timeout_s,
            connect_timeout_s=connect_timeout_s,
            reconnect_attempts=reconnect_attempts,
            reconnect_backoff_s=reconnect_backoff_s,
            sync_tolerance_s=sync_tolerance_s,
            target_mode=target_mode,
        )
        self._on_event = on_event
        self._stream: IgtlStream | None = None
        self._closed = False
        self._ever_connected = False
        self._seq = 0
        names = [n for n in (tool, target, reference) if n is not None]
        self._history: dict[str, deque[Frame]] = {n: deque(maxlen=_HISTORY) for n in names}
        self._last_stamp: dict[str, float] = {}
        self._cursor: dict[str, int] = dict.fromkeys(names, 0)
        self._repeats: dict[str, int] = dict.fromkeys(names, 0)
        self._seen: dict[str, float] = {}  # other devices seen -> monotonic time
        self._last_message = -math.inf  # monotonic time of the last message of any kind
        self._version_told = False
        self._v2_seen = False
        self._connected_at = -math.inf
        self._attempts_left = 0
        self._last_drop = "not connected"

    @classmethod
    def from_config(
        cls, config: TrackerLinkConfig, on_event: EventCallback | None = None
    ) -> IgtlTracker:
        """A tracker with the settings of ``config``."""
        if not isinstance(config, TrackerLinkConfig):
            raise InputError(f"config: expected a TrackerLinkConfig, got {type(config).__name__}")
        kwargs = {f.name: getattr(config, f.name) for f in fields(config)}
        return cls(**kwargs, on_event=on_event)

    def __repr__(self) -> str:
        c = self.config
        state = "closed" if self._closed else "connected" if self._stream else "not connected"
        return f"IgtlTracker({c.host}:{c.port}, tool={c.tool!r}, {state})"

    # -- events -------------------------------------------------------------------------------

    def _event(self, what: str, message: str) -> None:
        report_event(log, self._on_event, what, message)

    # -- connection ---------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        """Whether a stream is open now."""
        return self._stream is not None

    @property
    def remote_version(self) -> int | None:
        """Header version of the last message from the server (``None`` before the first)."""
        return None if self._stream is None else self._stream.remote_version

    @property
    def devices_seen(self) -> tuple[str, ...]:
        """Names of the other TRANSFORM devices the server sent (to find a mistyped name)."""
        return tuple(sorted(self._seen))

    def open(self) -> IgtlTracker:
        """Connect now (one attempt) and send the version 2 handshake; idempotent.

        Raises
        ------
        TrackerLinkError
            ``link``: the server cannot be reached within ``connect_timeout_s``.
        """
        if self._closed:
            raise TrackerLinkError("closed", f"{self!r}: used after close()")
        if self._stream is None:
            err = self._try_connect()
            if err is not None:
                c = self.config
                raise TrackerLinkError("link", f"tracker link {c.host}:{c.port}: {err}")
        return self

    def _try_connect(self) -> str | None:
        """Connect and handshake; ``None`` on success, else why not."""
        c = self.config
        # Load the compiled CRC (numba, from its disk cache) now rather than on the first message,
        # inside a frame's deadline; after the first time, a call of a few microseconds.
        body_crc(b"")
        try:
            stream = connect(c.host, c.port, timeout_s=c.connect_timeout_s)
        except IgtlError as exc:
            return str(exc)
        stream.decode_if = _transforms_only
        try:
            # PLUS answers a client in version 2 (with TransformStatus) only once the client
            # has sent a version 2 message itself.
            hello = encode_request("GET_STATUS", "", time.time(), version=2)
            stream.send(hello, c.connect_timeout_s)
        except IgtlError as exc:
            stream.close()
            return f"connected to {c.host}:{c.port} but the handshake failed: {exc}"
        self._stream = stream
        self._connected_at = time.monotonic()
        self._v2_seen = False
        what = "reconnected" if self._ever_connected else "connected"
        self._ever_connected = True
        self._event(what, f"{c.host}:{c.port} (sent a version 2 GET_STATUS)")
        return None

    def _drop(self, why: str) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None
            self._last_drop = why
            self._event("dropped", why)

    def _ensure(self) -> None:
        """A connected stream: the first connection (one attempt, as :meth:`open`), or a
        reconnection within this call's remaining attempts."""
        if self._closed:
            raise TrackerLinkError("closed", f"{self!r}: used after close()")
        if self._stream is not None:
            return
        if not self._ever_connected:
            self.open()
            return
        c = self.config
        last = self._last_drop
        tried = 0
        while self._attempts_left > 0:
            wait = _backoff(c.reconnect_backoff_s, tried)
            if wait:
                time.sleep(wait)
            self._attempts_left -= 1
            tried += 1
            err = self._try_connect()
            if err is None:
                return
            last = err
        if tried:
            message = (
                f"tracker link {c.host}:{c.port} lost and not restored: {tried} connection "
                f"attempt{'s' if tried != 1 else ''} failed, the last: {last}"
            )
        else:
            message = (
                f"tracker link {c.host}:{c.port} lost ({last}) and no reconnection attempt "
                f"left in this call (reconnect_attempts={c.reconnect_attempts})"
            )
        self._event("reconnect_failed", message)
        raise TrackerLinkError("link", message)

    def close(self) -> None:
        """Close the link (idempotent); later calls raise :class:`TrackerLinkError`."""
        self._closed = True
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def __enter__(self) -> IgtlTracker:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- reading ------------------------------------------------------------------------------

    def _match(self, device: str) -> str | None:
        """The configured name a message's device name stands for (a v1 sender cuts names over
        20 characters to their first 20)."""
        if device in self._history:
            return device
        if len(device) == _NAME_SIZE:
            hits = [n for n in self._history if len(n) > _NAME_SIZE and n.startswith(device)]
            if len(hits) == 1:
                return hits[0]
        return None

    def _read_one(self, until: float) -> bool:
        """Read at most one message before ``until`` (monotonic) and file it; whether one came.

        A failed stream (closed by the peer, stalled, malformed, CRC mismatch) is dropped and
        reconnected (:meth:`_ensure`); what it was reading is lost."""
        self._ensure()
        stream = self._stream
        assert stream is not None
        try:
            msg = stream.read_message(max(0.0, until - time.monotonic()))
        except IgtlError as exc:
            self._drop(str(exc))
            self._ensure()
            return False
        if msg is None:
            return False
        self._file(msg)
        return True

    def _file(self, msg: Message) -> None:
        now = time.monotonic()
        self._last_message = now
        if msg.type != "TRANSFORM":
            return  # STATUS keep-alives and answers, STRINGs, ...: the link is alive
        name = self._match(msg.device)
        if name is None:
            if msg.device in self._seen or len(self._seen) < _MAX_SEEN:
                self._seen[msg.device] = now
            return
        raw = msg.header.timestamp_raw
        if raw != 0:
            if self._last_stamp.get(name) == msg.timestamp:
                self._repeats[name] += 1  # the same frame again: not a new frame
                return
            self._last_stamp[name] = msg.timestamp
        if msg.version == 2:
            self._v2_seen = True
        elif (
            not self._v2_seen
            and not self._version_told
            and now - self._connected_at >= _UPGRADE_GRACE_S
        ):
            self._version_told = True
            self._event(
                "version",
                f"{self.config.host}:{self.config.port} answers in OpenIGTLink version 1: no "
                f"TransformStatus; an identity matrix without status is taken as not measured",
            )
        self._seq += 1
        planned = name == self.config.target and self.config.target_mode == "planned"
        self._history[name].append(classify(msg, name, tracked=not planned, seq=self._seq))

    def _drain(self) -> None:
        """Read and file what has already arrived (frames from before this call), bounded in
        time and count, and mark it as old.

        Raises
        ------
        TrackerLinkError
            ``stale``: what piled up could not be read within ``frame_timeout_s`` (or
            :data:`_DRAIN_MAX_MESSAGES` messages): frames from before the call could no longer
            be told from new ones, so none is used.
        """
        self._ensure()
        t0 = time.monotonic()
        until = t0 + self.config.frame_timeout_s
        emptied = False
        for _ in range(_DRAIN_MAX_MESSAGES):
            stream = self._stream
            assert stream is not None
            try:
                msg = stream.read_message(0.0)
            except IgtlError as exc:
                self._drop(str(exc))
                self._ensure()
                continue
            if msg is None:
                emptied = True
                break
            self._file(msg)
            if time.monotonic() >= until:
                break
        for name in self._cursor:
            self._cursor[name] = self._seq
        if not emptied:
            c = self.config
            message = (
                f"the link could not read what piled up before this measurement within "
                f"{c.frame_timeout_s:g} s (frame_timeout_s; {time.monotonic() - t0:.2f} s, at "
                f"most {_DRAIN_MAX_MESSAGES:,} messages): frames from before the call could no "
                "longer be told from new ones, so none is used (the stream is faster than the "
                "link reads)"
            )
            self._event("stale", message)
            raise TrackerLinkError("stale", message, c.tool)

    def _next_new(self, device: str) -> Frame | None:
        """The oldest frame of ``device`` after its cursor, advancing the cursor; or None."""
        cursor = self._cursor[device]
        for f in self._history[device]:
            if f.seq > cursor:
                self._cursor[device] = f.seq
                return f
        return None

    def _stale(self, device: str, waited_s: float, partner: str | None = None) -> TrackerLinkError:
        c = self.config
        head = f"no new frame of {device} within {waited_s:g} s"
        if partner is not None:
            head = (
                f"no new frame of {device} within {waited_s:g} s with a {partner} frame of the "
                f"same timestamp (within {c.sync_tolerance_s:g} s)"
            )
        details = []
        now = time.monotonic()
        if partner is not None:
            hist = self._history[partner]
            if hist:
                details.append(f"last {partner} frame {now - hist[-1].received:.2f} s ago")
            else:
                details.append(f"no {partner} frame received yet")
        if self._repeats[device]:
            details.append(f"{self._repeats[device]} repeats of an old frame ignored")
        if now - self._last_message <= waited_s:
            details.append(f"the link is alive (last message {now - self._last_message:.2f} s ago)")
        else:
            details.append("nothing at all received in that time")
        if self._seen:
            details.append(f"other transforms seen: {', '.join(self.devices_seen)}")
        self._repeats[device] = 0
        message = f"{head}; " + "; ".join(details)
        self._event("stale", message)
        return TrackerLinkError("stale", message, device)

    def _begin(self) -> None:
        """Start a call: a fresh budget of reconnection attempts."""
        self._attempts_left = self.config.reconnect_attempts
        if self._closed:
            raise TrackerLinkError("closed", f"{self!r}: used after close()")

    def read_frame(self, device: str | None = None, timeout_s: float | None = None) -> Frame | None:
        """The next new frame of ``device`` as received, valid or not (it does not discard what
        arrived before; :meth:`measure` does).

        Parameters
        ----------
        device : str, optional
            One of the configured names; the tool by default.
        timeout_s : float, optional
            Longest wait, seconds; ``frame_timeout_s`` by default.

        Returns
        -------
        Frame or None
            ``None`` when no new frame came within ``timeout_s``.

        Raises
        ------
        TrackerLinkError
            ``link`` when the link is lost and not restored.
        """
        name = self.config.tool if device is None else device
        if name not in self._history:
            raise InputError(
                f"device: expected one of the configured names {', '.join(self._history)}, "
                f"got {name!r}"
            )
        wait = self.config.frame_timeout_s
        if timeout_s is not None:
            wait = _seconds(timeout_s, "timeout_s", 0.0, 86400.0, lo_open=False)
        self._begin()
        until = time.monotonic() + max(0.0, wait)
        while True:
            f = self._next_new(name)
            if f is not None:
                return f
            if time.monotonic() >= until:
                return None
            self._read_one(until)

    def _not_measured(self, f: Frame) -> None:
        self._event("not_measured", f"{f.device}: {f.reason}")

    def _refuse(self, f: Frame) -> TrackerLinkError:
        message = f"{f.device} at t={f.timestamp}: {f.reason}"
        self._event("refused", message)
        return TrackerLinkError("refused", message, f.device, T_read=f.T.copy())

    def _partner(self, f: Frame, ref: str) -> Frame | Literal["none"] | None:
        """The reference frame paired with tool frame ``f``: a Frame, ``None`` (not yet
        arrived) or ``"none"`` (it will not come: a later reference frame is already in)."""
        hist = self._history[ref]
        if f.timestamp is None:  # no timestamps: the latest reference frame not older than f's
            for r in reversed(hist):
                if r.received >= f.received - self.config.frame_timeout_s:
                    return r
            return None
        tol = self.config.sync_tolerance_s
        best: Frame | None = None
        best_dt = math.inf
        for r in hist:
            dt = math.inf if r.timestamp is None else abs(r.timestamp - f.timestamp)
            if dt <= tol and dt < best_dt:
                best, best_dt = r, dt
        if best is not None:
            return best
        if hist and hist[-1].timestamp is not None and hist[-1].timestamp > f.timestamp + tol:
            return "none"
        return None

    def _collect(self, device: str, frames: int, relative: bool) -> Measurement | None:
        """``frames`` new frames of ``device`` (relative to the reference when ``relative``),
        averaged; ``None`` when one is not measured."""
        c = self.config
        ref = c.reference if relative else None
        self._begin()
        self._drain()
        poses: list[Array] = []
        last_stamp: float | None = None
        until = time.monotonic() + c.frame_timeout_s
        pending: Frame | None = None
        while len(poses) < frames:
            stream_before = self._stream
            f = pending if pending is not None else self._next_new(device)
            pending = None
            if f is not None:
                if f.kind == "not_measured":
                    self._not_measured(f)
                    return None
                if f.kind == "refused":
                    raise self._refuse(f)
                T = f.T
                if ref is not None:
                    r = self._partner(f, ref)
                    if r is None:  # wait for it
                        pending = f
                    elif isinstance(r, str):
                        continue  # this tool frame has no reference frame: the next one
                    else:
                        assert isinstance(r, Frame)
                        if r.kind == "not_measured":
                            self._not_measured(r)
                            return None
                        if r.kind == "refused":
                            raise self._refuse(r)
                        # both passed check_pose: their product is rigid to ~2 POSE_ATOL,
                        # projected back onto SE(3) so that it passes the same check
                        T = tf.orthonormalize(tf.inverse(r.T) @ f.T)
                if pending is None:
                    poses.append(T)
                    last_stamp = f.timestamp
                    until = time.monotonic() + c.frame_timeout_s
                    continue
            if time.monotonic() >= until:
                raise self._stale(device, c.frame_timeout_s, ref)
            self._read_one(until)
            if self._stream is not stream_before:  # reconnected: start again on the new link
                poses.clear()
                pending = None
                for name in self._cursor:
                    self._cursor[name] = self._seq
                until = time.monotonic() + c.frame_timeout_s
        source = device if ref is None else f"{device} relative to {ref}"
        try:
            return averaged_measurement(np.stack(poses), last_stamp, source, f"{device} frame")
        except NotRigidError as exc:  # cannot happen: every pose passed check_pose; kept safe
            raise TrackerLinkError("refused", str(exc), device) from None

    def measure(self) -> Measurement | None:
        """The tool's pose from ``frames`` new frames, averaged (``T_tracker_tool``, or
        ``T_reference_tool`` when a reference is set), or ``None`` when not measured.

        Returns
        -------
        Measurement or None
            ``None``: a frame was not measured (status not OK: out of view or volume).

        Raises
        ------
        TrackerLinkError
            A :class:`~trackloop.errors.NoMeasurement`: ``stale`` (no new frame within
            ``frame_timeout_s``), ``refused`` (NaN / inf or not rigid), ``link`` (lost and not
            restored), ``closed``.
        """
        return self._collect(self.config.tool, self.config.frames, relative=True)

    def measure_tool(self) -> Array | None:
        """:meth:`measure`'s pose alone (the :class:`~trackloop.targeting.protocols.Tracker`
        protocol)."""
        m = self.measure()
        return None if m is None else m.T_tracker_tool

    def measure_target(self) -> Measurement | None:
        """The target's pose, in the frame the tool is returned in.

        ``target_mode="tracked"``: as :meth:`measure`, for the target DRF. ``"planned"``: the
        latest value received (after reading what has arrived), as sent; if none has come yet,
        waits ``frame_timeout_s`` for one.

        Raises
        ------
        InputError
            No ``target`` configured.
        TrackerLinkError
            As :meth:`measure`.
        """
        c = self.config
        if c.target is None:
            raise InputError("target: no target device name configured (target=None)")
        if c.target_mode == "tracked":
            return self._collect(c.target, c.frames, relative=True)
        self._begin()
        self._drain()
        until = time.monotonic() + c.frame_timeout_s
        hist = self._history[c.target]
        while not hist:
            if time.monotonic() >= until:
                raise self._stale(c.target, c.frame_timeout_s)
            self._read_one(until)
        f = hist[-1]
        if f.kind == "not_measured":
            self._not_measured(f)
            return None
        if f.kind == "refused":
            raise self._refuse(f)
        return Measurement(f.T.copy(), timestamp=f.timestamp, frames=1, source=c.target)
