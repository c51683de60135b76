"""The digital twin served over the network: a PLUS-style tracker server and a robot server, so
that ``trackloop target``, 3D Slicer or any OpenIGTLink client can work against the twin as
against the real lab (``docs/virtual-lab.md``).

* :class:`PlusTrackerServer` streams TRANSFORMs as PLUS Server does (port 18944; ``ToolToTracker``,
  ``ReferenceToTracker``, ... in mm, UTC-second timestamps): each frame measures every DRF with
  the tracker model (marker noise, measurement volume, line of sight,
  :func:`trackloop.models.tracker.measure`). A DRF that is not seen is not sent
  (``send_valid_only``, PLUS's SendValidTransformsOnly default) or sent as an identity whose v2
  metadata ``TransformStatus`` says why (``OUT_OF_VIEW``, ``OUT_OF_VOLUME``; ``OK`` when valid).
  A client gets version 2 headers only after it has sent a version 2 message; a link idle for
  ``keepalive_s`` gets an empty STATUS keep-alive.
* :class:`VirtualLab` builds the twin from a :class:`VirtualLabConfig` (the lab scene, a true arm
  drawn from an error preset, the tracker) and serves it: the tracker stream with
  ``ToolToTracker`` (the tool DRF), ``ReferenceToTracker`` (the base DRF) and
  ``TargetToTracker`` (where the tool DRF should end, noise-free), and the robot on a
  :class:`~trackloop.hardware.robot_server.RobotServer` (port 18945). Its
  :meth:`~VirtualLab.calibration` is the calibration a user would have, ``X* = N⁻¹ X`` with the
  twin's true ``X`` and the configured error ``N``.

Both servers listen on 127.0.0.1 unless ``allow_remote``. Nothing here prints.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, ClassVar, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trackloop import atomic
from trackloop.calibration.handeye import Calibration, Method, MotionDiversity, ResidualStats
from trackloop.calibration.io import calibration_to_json
from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.hardware.hosts import check_host
from trackloop.hardware.igtl import Message, Request, encode_status, encode_transform
from trackloop.hardware.robot_link import DEFAULT_ROBOT_PORT
from trackloop.hardware.robot_server import RobotServer
from trackloop.hardware.transport import DEFAULT_MAX_CLIENTS, IgtlServer, IgtlStream
from trackloop.models import kinematics as kin
from trackloop.models import robot_twin as twin
from trackloop.models import tracker as trk
from trackloop.models.lab import LabLayout, LabScene, build_scene
from trackloop.validate import is_number, is_whole

__all__ = [
    "DEFAULT_TRACKER_PORT",
    "MAX_CLIENTS_LIMIT",
    "TRANSFORM_STATUS",
    "CalibrationErrorSettings",
    "PlusTrackerServer",
    "RobotServerSettings",
    "SceneSettings",
    "TrackedTool",
    "TrackerServerSettings",
    "VirtualLab",
    "VirtualLabConfig",
    "calibration_error_pose",
    "lab_scene",
    "load_config",
    "simulated_calibration",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: PLUS Server's default port.
DEFAULT_TRACKER_PORT: Final[int] = 18944
#: PLUS's ``TransformStatus`` metadata value for each :class:`~trackloop.models.tracker.Reason`.
TRANSFORM_STATUS: Final[Mapping[int, str]] = {
    int(trk.Reason.OK): "OK",
    int(trk.Reason.NOT_VISIBLE): "OUT_OF_VIEW",
    int(trk.Reason.OUT_OF_VOLUME): "OUT_OF_VOLUME",
}
#: Angle the target is turned about the tool axis with ``drf_faces_away``, degrees.
FACES_AWAY_DEG: Final[float] = 90.0
#: Most clients a virtual-lab server may be configured to serve at once.
MAX_CLIENTS_LIMIT: Final[int] = 256
_MAX_RATE_HZ = 1000.0
_MAX_LENGTH_MM = 10_000.0


# --------------------------------------------------------------------------------------------
# Validation helpers: each message starts with the key, so a caller can put the table in front
# --------------------------------------------------------------------------------------------


def _show(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def _flag(v: Any, key: str) -> bool:
    if not isinstance(v, bool | np.bool_):
        raise InputError(f"{key}: expected true or false, got {_show(v)}")
    return bool(v)


def _num(v: Any, key: str, lo: float, hi: float, *, lo_open: bool = False) -> float:
    if not is_number(v) or not math.isfinite(float(v)):
        raise InputError(f"{key}: expected a finite number, got {_show(v)}")
    x = float(v)
    if x > hi or x < lo or (lo_open and x == lo):
        bound = f"({lo:g}, {hi:g}]" if lo_open else f"[{lo:g}, {hi:g}]"
        raise InputError(f"{key}: expected a number in {bound}, got {x:g}")
    return x


def _int(v: Any, key: str, lo: int, hi: int) -> int:
    if not is_whole(v) or not lo <= int(v) <= hi:
        raise InputError(f"{key}: expected a whole number {lo}-{hi}, got {_show(v)}")
    return int(v)


def _vec3(v: Any, key: str, limit: float) -> tuple[float, float, float]:
    items = v.tolist() if isinstance(v, np.ndarray) else v
    if (
        not isinstance(items, list | tuple)
        or len(items) != 3
        or not all(is_number(c) and math.isfinite(float(c)) for c in items)
    ):
        raise InputError(f"{key}: expected three finite numbers [x, y, z], got {_show(v)}")
    out = (float(items[0]), float(items[1]), float(items[2]))
    if max(abs(c) for c in out) > limit:
        raise InputError(f"{key}: expected components within ±{limit:g}, got {list(out)}")
    return out


def _choice(v: Any, key: str, names: Sequence[str]) -> str:
    if not isinstance(v, str) or v not in names:
        raise InputError(f"{key}: expected one of {', '.join(names)}, got {_show(v)}")
    return v


def _device(v: Any, key: str) -> str:
    if not (isinstance(v, str) and 0 < len(v) <= 20 and v.isascii() and v.isprintable()):
        raise InputError(
            f"{key}: expected a device name of 1-20 printable ASCII characters, got {_show(v)}"
        )
    return v


def _set(obj: Any, **values: Any) -> None:
    for k, v in values.items():
        object.__setattr__(obj, k, v)


def _from_table(cls: Any, data: Any, where: str) -> Any:
    """``cls(**data)`` with every error naming ``where.key``."""
    if not isinstance(data, Mapping):
        raise InputError(f"{where}: expected a table of settings, got {_show(data)}")
    names = [f.name for f in fields(cls)]
    for k in data:
        if k not in names:
            raise InputError(f"{where}.{k}: unknown setting, expected one of {', '.join(names)}")
    try:
        return cls(**{str(k): v for k, v in data.items()})
    except InputError as exc:
        raise InputError(f"{where}.{exc}") from None


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneSettings:
    """The twin: which robot, tracker and DRFs, the arm's errors, the target (``[scene]``).

    Lengths in mm, angles in degrees. The layout is :class:`~trackloop.models.lab.LabLayout`'s
    (``docs/digital-twin.md``); the target is the home TCP pose moved by ``target_offset_mm``
    (TCP frame), turned by the rotation vector ``target_rotvec_deg`` about its own axes, and
    with ``drf_faces_away`` turned 90° more about the tool axis, so that the tool DRF's markers
    face away from the camera as the robot approaches the target. The default offset, 2 mm
    along the tool, keeps the first correction within the default per-move limits of the
    safety supervisor (5 mm, 5°) for every arm of the error preset; the study presets' target
    lies 100 mm ahead.
    """

    robot: str = "lwr4plus"
    tool_length_mm: float = 100.0
    tracker: str = "optotrak_certus"
    tool_drf: str = "optotrak_4led"
    base_drf: str = "optotrak_4led"
    errors: str = "paper_lwr4plus"
    seed: int = 0
    target_offset_mm: tuple[float, float, float] = (0.0, 0.0, 2.0)
    target_rotvec_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    drf_faces_away: bool = False

    def __post_init__(self) -> None:
        _set(
            self,
            robot=_choice(self.robot, "robot", list(kin.ROBOTS)),
            tool_length_mm=_num(self.tool_length_mm, "tool_length_mm", 0.0, 1000.0),
            tracker=_choice(self.tracker, "tracker", list(trk.TRACKERS)),
            tool_drf=_choice(self.tool_drf, "tool_drf", sorted(trk.DRF_SHAPES)),
            base_drf=_choice(self.base_drf, "base_drf", sorted(trk.DRF_SHAPES)),
            errors=_choice(self.errors, "errors", list(twin.ACCURACY_PRESETS)),
            seed=_int(self.seed, "seed", 0, 2**63 - 1),
            target_offset_mm=_vec3(self.target_offset_mm, "target_offset_mm", _MAX_LENGTH_MM),
            target_rotvec_deg=_vec3(self.target_rotvec_deg, "target_rotvec_deg", 360.0),
            drf_faces_away=_flag(self.drf_faces_away, "drf_faces_away"),
        )
        if float(np.linalg.norm(self.target_rotvec_deg)) > 360.0:
            raise InputError(
                f"target_rotvec_deg: expected a rotation of at most 360 degrees, got "
                f"{float(np.linalg.norm(self.target_rotvec_deg)):g}"
            )


@dataclass(frozen=True)
class CalibrationErrorSettings:
    """The calibration error ``N`` of ``X* = N⁻¹ X`` (``[calibration_error]``): a rotation of
    ``angle_deg`` about ``axis`` and a translation ``translation_mm``, in the TCP frame."""

    angle_deg: float = 5.0
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        axis = _vec3(self.axis, "axis", 1e6)
        if float(np.linalg.norm(axis)) < 1e-12:
            raise InputError(f"axis: expected a non-zero vector [x, y, z], got {list(axis)}")
        _set(
            self,
            angle_deg=_num(self.angle_deg, "angle_deg", -180.0, 180.0),
            axis=axis,
            translation_mm=_vec3(self.translation_mm, "translation_mm", 1000.0),
        )


@dataclass(frozen=True)
class TrackerServerSettings:
    """The PLUS-style tracker stream (``[tracker_server]``).

    ``freeze_tool_after_moves``: a rehearsal fault. Once the robot has made that many moves,
    the tool's last measured pose is sent again and again, bit for bit, with fresh timestamps,
    as a hung tracking pipeline does (0: never); ``trackloop target`` must stop with
    ``tracking_frozen`` (docs/safety.md).
    """

    port: int = DEFAULT_TRACKER_PORT
    rate_hz: float = 50.0
    frames: int = 1
    noise: bool = True
    send_valid_only: bool = True
    keepalive_s: float = 0.25
    tool_name: str = "ToolToTracker"
    reference_name: str = "ReferenceToTracker"
    target_name: str = "TargetToTracker"
    max_clients: int = DEFAULT_MAX_CLIENTS
    freeze_tool_after_moves: int = 0

    def __post_init__(self) -> None:
        _set(
            self,
            port=_int(self.port, "port", 0, 65535),
            max_clients=_int(self.max_clients, "max_clients", 1, MAX_CLIENTS_LIMIT),
            freeze_tool_after_moves=_int(
                self.freeze_tool_after_moves, "freeze_tool_after_moves", 0, 10_000
            ),
            rate_hz=_num(self.rate_hz, "rate_hz", 0.0, _MAX_RATE_HZ, lo_open=True),
            frames=_int(self.frames, "frames", 1, 10_000),
            noise=_flag(self.noise, "noise"),
            send_valid_only=_flag(self.send_valid_only, "send_valid_only"),
            keepalive_s=_num(self.keepalive_s, "keepalive_s", 0.0, 60.0, lo_open=True),
            tool_name=_device(self.tool_name, "tool_name"),
            reference_name=_device(self.reference_name, "reference_name"),
            target_name=_device(self.target_name, "target_name"),
        )
        names = [self.tool_name, self.reference_name, self.target_name]
        if len(set(names)) != 3:
            raise InputError(
                f"tool_name: expected tool_name, reference_name and target_name to differ, "
                f"got {names}"
            )


@dataclass(frozen=True)
class RobotServerSettings:
    """The robot server (``[robot_server]``, ``docs/robot-protocol.md``)."""

    port: int = DEFAULT_ROBOT_PORT
    rate_hz: float = 50.0
    move_duration_s: float = 0.5
    stream_joints: bool = True
    client_timeout_s: float = 2.0
    max_clients: int = DEFAULT_MAX_CLIENTS

    def __post_init__(self) -> None:
        _set(
            self,
            port=_int(self.port, "port", 0, 65535),
            max_clients=_int(self.max_clients, "max_clients", 1, MAX_CLIENTS_LIMIT),
            rate_hz=_num(self.rate_hz, "rate_hz", 0.0, _MAX_RATE_HZ, lo_open=True),
            move_duration_s=_num(self.move_duration_s, "move_duration_s", 0.0, 60.0),
            stream_joints=_flag(self.stream_joints, "stream_joints"),
            client_timeout_s=_num(
                self.client_timeout_s, "client_timeout_s", 0.0, 3600.0, lo_open=True
            ),
        )
        if self.rate_hz < 10.0:
            raise InputError(
                f"rate_hz: expected at least 10 Hz (the protocol's minimum for "
                f"CURRENT_POSITION), got {self.rate_hz:g}"
            )


@dataclass(frozen=True)
class VirtualLabConfig:
    """Everything :class:`VirtualLab` depends on; every setting has a default
    (``docs/virtual-lab.md``). ``host`` is where both servers listen."""

    host: str = "127.0.0.1"
    scene: SceneSettings = field(default_factory=SceneSettings)
    calibration_error: CalibrationErrorSettings = field(default_factory=CalibrationErrorSettings)
    tracker_server: TrackerServerSettings = field(default_factory=TrackerServerSettings)
    robot_server: RobotServerSettings = field(default_factory=RobotServerSettings)

    _SECTIONS: ClassVar[dict[str, type]] = {
        "scene": SceneSettings,
        "calibration_error": CalibrationErrorSettings,
        "tracker_server": TrackerServerSettings,
        "robot_server": RobotServerSettings,
    }

    def __post_init__(self) -> None:
        check_host(self.host, "host")  # the address to listen on: a name or an IP address
        for name, cls in self._SECTIONS.items():
            if not isinstance(getattr(self, name), cls):
                raise InputError(f"{name}: expected a {cls.__name__}")
        if self.tracker_server.port and self.tracker_server.port == self.robot_server.port:
            raise InputError(
                f"robot_server.port: expected a port other than tracker_server.port "
                f"({self.tracker_server.port})"
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "") -> VirtualLabConfig:
        """A config from parsed TOML / JSON: ``host`` and the tables ``scene``,
        ``calibration_error``, ``tracker_server``, ``robot_server``, every key optional.

        Raises
        ------
        InputError
            One line: ``WHERE: section.key: expected ..., got ...``.
        """
        pre = f"{where}: " if where else ""
        if not isinstance(data, Mapping):
            raise InputError(f"{pre}expected a table of settings, got {_show(data)}")
        known = ["host", *cls._SECTIONS]
        kwargs: dict[str, Any] = {}
        try:
            for k, v in data.items():
                if k not in known:
                    raise InputError(f"{k}: unknown setting, expected one of {', '.join(known)}")
                kwargs[k] = v if k == "host" else _from_table(cls._SECTIONS[k], v, k)
            return cls(**kwargs)
        except InputError as exc:
            raise InputError(f"{pre}{exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """Every setting, as plain JSON types."""
        return {
            "host": self.host,
            **{name: asdict(getattr(self, name)) for name in self._SECTIONS},
        }


def load_config(path: str | os.PathLike[str]) -> VirtualLabConfig:
    """Read a ``.toml`` or ``.json`` virtual-lab config.

    Raises
    ------
    InputError
        Unreadable file, not UTF-8, a syntax error, a key given twice or a bad setting, in one
        line naming the file and the key.
    """
    from trackloop.studies.config import read_config_file

    return VirtualLabConfig.from_mapping(read_config_file(path), str(path))


# --------------------------------------------------------------------------------------------
# The scene and the calibration a user would have
# --------------------------------------------------------------------------------------------


def lab_twin(scene: LabScene, errors: str = "paper_lwr4plus", seed: int = 0) -> twin.TwinRobot:
    """The twin arm of ``scene`` at its home joints: a true arm drawn from the kinematic-error
    preset ``errors`` (seed ``[seed, 1]``) and its repeatability scatter (seed ``[seed, 2]``)."""
    e = twin.ACCURACY_PRESETS[errors]
    arm = twin.sample_true_robot(scene.robot, e, np.random.default_rng([seed, 1]))
    return twin.TwinRobot(
        scene.robot,
        arm,
        scene.q_home,
        np.random.default_rng([seed, 2]),
        e.repeat_sigma_mm,
        e.repeat_sigma_deg,
    )


def lab_scene(settings: SceneSettings | None = None) -> LabScene:
    """The lab scene of ``settings``, its target moved and turned as they say."""
    s = settings if settings is not None else SceneSettings()
    scene = build_scene(
        LabLayout(
            robot=s.robot,
            tool_length_mm=s.tool_length_mm,
            tracker=s.tracker,
            tool_drf=s.tool_drf,
            base_drf=s.base_drf,
            target_offset_mm=s.target_offset_mm,
        )
    )
    turn = tf.pose_from_rotvec(np.radians(s.target_rotvec_deg), [0.0, 0.0, 0.0])
    if s.drf_faces_away:
        away = tf.make_pose(
            tf.rotation_about_axis([0.0, 0.0, 1.0], math.radians(FACES_AWAY_DEG)), [0, 0, 0]
        )
        turn = tf.compose(turn, away)
    return replace(scene, T_base_tcp_target=tf.compose(scene.T_base_tcp_target, turn))


def calibration_error_pose(settings: CalibrationErrorSettings | None = None) -> Array:
    """``N`` (4, 4): the rotation and translation of the calibration error, mm."""
    s = settings if settings is not None else CalibrationErrorSettings()
    R = tf.rotation_about_axis(s.axis, math.radians(s.angle_deg))
    return tf.make_pose(R, s.translation_mm)


def simulated_calibration(
    config: VirtualLabConfig | None = None, scene: LabScene | None = None
) -> Calibration:
    """The calibration a user of the virtual lab would have: ``X* = N⁻¹ X`` with the twin's
    true ``X`` and the configured error ``N``, and the true ``Y``.

    No pose pairs were recorded: the residual statistics are empty, ``n_samples`` is 0, and the
    warnings say that the calibration is simulated.
    """
    cfg = config if config is not None else VirtualLabConfig()
    sc = scene if scene is not None else lab_scene(cfg.scene)
    N = calibration_error_pose(cfg.calibration_error)
    e = cfg.calibration_error
    none = ResidualStats(per_sample=(), rms=0.0, median=0.0, max=0.0)
    note = (
        f"simulated by trackloop virtual-lab: X* = N^-1 X with the twin's true X, N = "
        f"{e.angle_deg:g} deg about {list(e.axis)} and {list(e.translation_mm)} mm; no pose "
        f"pairs were recorded (residuals empty)"
    )
    return Calibration(
        T_tcp_tool=tf.compose(tf.inverse(N), sc.T_tcp_tool),
        T_basedrf_base=sc.T_basedrf_base,
        method=Method.SHAH,
        refined=False,
        n_samples=0,
        sample_labels=(),
        residual_mm=none,
        residual_deg=none,
        closed_form_rms_mm=0.0,
        closed_form_rms_deg=0.0,
        warnings=(note,),
        diversity=MotionDiversity(0, 0.0, 0, 0.0, 0.0, (0, 0), 0.0, 0),
    )


def write_simulated_calibration(
    path: str | os.PathLike[str],
    config: VirtualLabConfig | None = None,
    *,
    source: str | None = None,
) -> Path:
    """Write :func:`simulated_calibration` as a ``trackloop-calibration`` file, atomically.

    The file is what :func:`trackloop.calibration.io.read_calibration` reads, plus a top-level
    ``simulated`` object (ignored by the reader) with the calibration error, the seed, the
    error preset and the true ``X``.

    Raises
    ------
    InputError
        The file cannot be written.
    """
    cfg = config if config is not None else VirtualLabConfig()
    sc = lab_scene(cfg.scene)
    doc = calibration_to_json(simulated_calibration(cfg, sc), source=source)
    doc["simulated"] = {
        "by": "trackloop virtual-lab",
        "calibration_error": asdict(cfg.calibration_error),
        "scene": asdict(cfg.scene),
        "T_tcp_tool_true": [[float(x) for x in row] for row in sc.T_tcp_tool],
    }
    p = Path(path)
    try:
        return atomic.write_text(p, json.dumps(doc, indent=2, allow_nan=False) + "\n")
    except OSError as exc:
        raise InputError(f"{p}: cannot write ({exc.strerror})") from None


# --------------------------------------------------------------------------------------------
# The PLUS-style tracker server
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrackedTool:
    """One TRANSFORM of the tracker stream.

    Attributes
    ----------
    name : str
        Device name (``ToolToTracker``).
    true_pose : callable () -> array_like (4, 4)
        The true pose in the tracker frame now, mm (``T_tracker_tool``).
    drf : DRF, optional
        The marker body measured there (noise, volume, line of sight); ``None`` sends the pose
        as it is, always valid (a planned target, not a DRF).
    """

    name: str
    true_pose: Callable[[], ArrayLike]
    drf: trk.DRF | None = None
    #: When it returns true, the tool's last measured pose is sent again and again, bit for bit,
    #: with fresh timestamps (a hung tracking pipeline: a rehearsal fault); ``None``: never.
    frozen: Callable[[], bool] | None = None


class PlusTrackerServer:
    """A tracker streamed the way PLUS Server streams it.

    Parameters
    ----------
    model : TrackerModel
        The tracker (noise, volume, view angle).
    tools : sequence of TrackedTool
        What each frame sends, in order.
    rng : numpy.random.Generator
        Source of the marker noise.
    host, port, allow_remote
        As :class:`~trackloop.hardware.transport.IgtlServer` (loopback unless allowed; port 0
        picks one). Default port 18944.
    rate_hz : float
        Frames per second.
    frames : int
        Tracker frames averaged into each pose sent (1: raw frames, as PLUS sends them).
    send_valid_only : bool
        PLUS's SendValidTransformsOnly: a DRF not seen is not sent; when false it is sent as an
        identity with ``TransformStatus`` (v2 clients) saying why.
    keepalive_s : float
        A client sent nothing for this long gets an empty STATUS keep-alive (PLUS: 0.25 s).
    max_clients : int
        Clients served at once (Slicer connectors, loggers, ``trackloop target``); further ones
        are told the server is full and closed.

    Every message goes through the server's per-client send queues
    (:class:`~trackloop.hardware.transport.IgtlServer`): a frame is encoded once per header
    version and queued for every client, so a client that stops reading is dropped (logged)
    and never delays the stream to the others.

    Attributes
    ----------
    frame_count : int
        Frames streamed so far.
    """

    def __init__(
        self,
        model: trk.TrackerModel,
        tools: Sequence[TrackedTool],
        rng: np.random.Generator,
        host: str = "127.0.0.1",
        port: int = DEFAULT_TRACKER_PORT,
        *,
        allow_remote: bool = False,
        rate_hz: float = 50.0,
        frames: int = 1,
        send_valid_only: bool = True,
        keepalive_s: float = 0.25,
        max_clients: int = DEFAULT_MAX_CLIENTS,
    ) -> None:
        self.model = model
        self.tools = tuple(tools)
        if not self.tools or not all(isinstance(t, TrackedTool) for t in self.tools):
            raise InputError("tools: expected one or more TrackedTool")
        self.rng = rng
        self.rate_hz = _num(rate_hz, "rate_hz", 0.0, _MAX_RATE_HZ, lo_open=True)
        self.frames = _int(frames, "frames", 1, 10_000)
        self.send_valid_only = bool(send_valid_only)
        self.keepalive_s = _num(keepalive_s, "keepalive_s", 0.0, 60.0, lo_open=True)
        self.frame_count = 0
        self._held: dict[str, tuple[Array, int]] = {}  # each tool's last pose, for a freeze
        self._last_sent: dict[IgtlStream, float] = {}
        self._stop = threading.Event()
        self._server = IgtlServer(
            host, port, allow_remote=allow_remote, on_message=self._reply, max_clients=max_clients
        )
        self.host, self.port = self._server.host, self._server.port
        self._thread = threading.Thread(
            target=self._run, name=f"tracker-server-{self.port}", daemon=True
        )
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the server listens on."""
        return (self.host, self.port)

    @property
    def clients(self) -> list[IgtlStream]:
        """The clients connected now."""
        return self._server.clients

    @property
    def server(self) -> IgtlServer:
        """The OpenIGTLink server underneath (its clients, the ones it dropped or refused)."""
        return self._server

    def _reply(self, stream: IgtlStream, msg: Message) -> None:
        """PLUS answers ``GET_STATUS`` (queued after the frames already queued for that client);
        everything else a client sends only sets the header version it gets (read by the
        stream itself)."""
        if isinstance(msg.content, Request) and msg.type == "GET_STATUS":
            v = 2 if stream.remote_version == 2 else 1
            self._server.send(stream, encode_status(msg.device, 1, time.time(), version=v))

    def _frame(self) -> tuple[bytes, bytes]:
        """One frame of every tool, as (version 1, version 2) wire bytes."""
        t = time.time()
        v1: list[bytes] = []
        v2: list[bytes] = []
        for tool in self.tools:
            held = self._held.get(tool.name)
            if held is not None and tool.frozen is not None and tool.frozen():
                T, reason = held
            else:
                T_true = np.asarray(tool.true_pose(), dtype=np.float64)
                if tool.drf is None:
                    T, reason = T_true, int(trk.Reason.OK)
                else:
                    m = trk.measure(self.model, tool.drf, T_true, self.rng, self.frames)
                    reason = int(m.reason)
                    T = np.asarray(m.T_tracker_drf) if bool(m.valid) else np.eye(4)
                self._held[tool.name] = (T, reason)
            ok = reason == int(trk.Reason.OK)
            if not ok and self.send_valid_only:
                continue
            v1.append(encode_transform(tool.name, T, t))
            v2.append(
                encode_transform(
                    tool.name,
                    T,
                    t,
                    version=2,
                    metadata={"TransformStatus": TRANSFORM_STATUS[reason]},
                )
            )
        self.frame_count += 1
        return b"".join(v1), b"".join(v2)

    def _send(self, client: IgtlStream, data: bytes, now: float) -> None:
        """Queue ``data`` for ``client`` (never waits on its socket)."""
        if not data or client.closed:
            return
        if self._server.send(client, data):
            self._last_sent[client] = now

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_frame = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            clients = self._server.clients
            for gone in [c for c in self._last_sent if c not in clients]:
                del self._last_sent[gone]
            for c in clients:
                self._last_sent.setdefault(c, now)
            if now >= next_frame:
                try:
                    v1, v2 = self._frame()
                except Exception:  # a pose source that fails must not kill the stream
                    log.exception("tracker server: frame failed")
                    v1 = v2 = b""
                for c in clients:
                    self._send(c, v2 if c.remote_version == 2 else v1, now)
                next_frame = max(next_frame + period, now + 0.2 * period)
            for c in clients:
                if now - self._last_sent.get(c, now) >= self.keepalive_s:
                    v = 2 if c.remote_version == 2 else 1
                    self._send(c, encode_status("", 1, time.time(), version=v), now)
            wake = min([next_frame, *(t + self.keepalive_s for t in self._last_sent.values())])
            self._stop.wait(max(0.0, min(wake - time.monotonic(), 0.05)))

    def close(self) -> None:
        """Stop streaming and listening, close every client (idempotent, within ~1 s)."""
        if self._stop.is_set():
            return
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(1.0)
        self._server.close()

    def __enter__(self) -> PlusTrackerServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# The virtual lab
# --------------------------------------------------------------------------------------------


class VirtualLab:
    """The digital twin on the network: a PLUS-style tracker server and a robot server.

    Both servers listen and stream from construction until :meth:`close` (or ``with``).

    Parameters
    ----------
    config : VirtualLabConfig, optional
        Every setting (defaults: ``docs/virtual-lab.md``).
    allow_remote : bool
        Required for a ``host`` other than loopback: the robot server moves the (twin) robot
        for anyone who connects.

    Attributes
    ----------
    config, scene
        The settings and the lab scene built from them.
    twin : TwinRobot
        The arm (true kinematics drawn from ``scene.errors`` with ``scene.seed``).
    robot_server : RobotServer
    tracker_server : PlusTrackerServer
    N : ndarray (4, 4)
        The calibration error; ``T_tcp_tool_est = N⁻¹ X``.

    Raises
    ------
    InputError
        A bad config, or a non-loopback host without ``allow_remote``.
    IgtlError
        ``connect`` if a port cannot be listened on (in use).
    """

    def __init__(self, config: VirtualLabConfig | None = None, *, allow_remote: bool = False):
        cfg = config if config is not None else VirtualLabConfig()
        if not isinstance(cfg, VirtualLabConfig):
            raise InputError(f"config: expected a VirtualLabConfig, got {type(cfg).__name__}")
        self.config = cfg
        s = cfg.scene
        self.scene = lab_scene(s)
        self.twin = lab_twin(self.scene, s.errors, s.seed)
        self.N = calibration_error_pose(cfg.calibration_error)
        r = cfg.robot_server
        self.robot_server = RobotServer(
            self.twin,
            cfg.host,
            r.port,
            allow_remote=allow_remote,
            rate_hz=r.rate_hz,
            move_duration_s=r.move_duration_s,
            stream_joints=r.stream_joints,
            client_timeout_s=r.client_timeout_s,
            max_clients=r.max_clients,
        )
        t = cfg.tracker_server
        model = self.scene.tracker if t.noise else replace(self.scene.tracker, fle_sigma_mm=0.0)
        G = self.scene.T_tracker_basedrf
        target = self.scene.T_tracker_target
        k = t.freeze_tool_after_moves
        frozen = (lambda: self.twin.moves >= k) if k else None
        tools = [
            TrackedTool(t.tool_name, self.true_T_tracker_tool, self.scene.tool_drf, frozen),
            TrackedTool(t.reference_name, lambda: G, self.scene.base_drf),
            TrackedTool(t.target_name, lambda: target, None),
        ]
        try:
            self.tracker_server = PlusTrackerServer(
                model,
                tools,
                np.random.default_rng([s.seed, 3]),
                cfg.host,
                t.port,
                allow_remote=allow_remote,
                rate_hz=t.rate_hz,
                frames=t.frames,
                send_valid_only=t.send_valid_only,
                keepalive_s=t.keepalive_s,
                max_clients=t.max_clients,
            )
        except BaseException:
            self.robot_server.close()
            raise

    # ---------------------------------------------------------------- what the twin knows

    @property
    def tracker_port(self) -> int:
        """Port of the tracker stream."""
        return self.tracker_server.port

    @property
    def robot_port(self) -> int:
        """Port of the robot server."""
        return self.robot_server.port

    @property
    def devices(self) -> dict[str, str]:
        """Device names of the tracker stream: ``tool``, ``reference``, ``target``."""
        t = self.config.tracker_server
        return {"tool": t.tool_name, "reference": t.reference_name, "target": t.target_name}

    @property
    def T_tcp_tool(self) -> Array:
        """The true ``X`` (tool DRF in the TCP frame), mm."""
        return self.scene.T_tcp_tool.copy()

    @property
    def T_tcp_tool_est(self) -> Array:
        """``X* = N⁻¹ X``: the calibration the user has."""
        return tf.compose(tf.inverse(self.N), self.scene.T_tcp_tool)

    @property
    def T_tracker_target(self) -> Array:
        """The target of the tool DRF in the tracker frame (what ``TargetToTracker`` sends)."""
        return self.scene.T_tracker_target.copy()

    def true_T_tracker_tool(self) -> Array:
        """Where the tool DRF really is now, ``T_tracker_tool`` (4, 4), mm, noise-free."""
        return self.scene.true_T_tracker_tool(self.robot_server.true_pose())

    def calibration(self) -> Calibration:
        """:func:`simulated_calibration` of this lab."""
        return simulated_calibration(self.config, self.scene)

    def write_calibration(self, path: str | os.PathLike[str], *, source: str | None = None) -> Path:
        """:func:`write_simulated_calibration` of this lab."""
        return write_simulated_calibration(path, self.config, source=source)

    # ---------------------------------------------------------------- lifetime

    def close(self) -> None:
        """Stop both servers and close every connection (idempotent, within ~2 s)."""
        self.tracker_server.close()
        self.robot_server.close()

    def __enter__(self) -> VirtualLab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
