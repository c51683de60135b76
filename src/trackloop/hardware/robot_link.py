"""The robot over OpenIGTLink: :class:`IgtlRobot`, the client end of the trackloop robot protocol
(``docs/robot-protocol.md``), implementing :class:`~trackloop.targeting.protocols.Robot`.

The robot is the server (default port :data:`DEFAULT_ROBOT_PORT`, 18945). It streams
``TRANSFORM CURRENT_POSITION`` (the controller's own measured ``T_base_tcp``, mm) at 10 Hz or
more, and optionally ``STRING CURRENT_JOINTS`` (radians). A move is::

    trackloop                                  robot
    TRANSFORM TGT_<id>  (commanded T_base_tcp) ->
                                            <- STRING ACK_<id> "MOVE"     (within ack_timeout_s)
    GET_STATUS (heartbeat, every heartbeat_s)  ->
                                            <- STATUS CURRENT_STATUS
                                            <- TRANSFORM CURRENT_POSITION (settled pose)
                                            <- STATUS MOVE_<id>  code 1 OK (within move_timeout_s)

An error status instead of OK ends the move: code 4 (``not found``: the pose is out of reach,
refused before moving) raises :class:`~trackloop.errors.Unreachable`; every other code, a missing
ACK or final status, a stale pose stream and a dropped link raise
:class:`~trackloop.errors.RobotError` (code 5 ``ACCESS_DENIED``: another client controls the
robot).

One client controls the robot at a time. :class:`IgtlRobot` claims it on connecting
(``STRING SESSION CLAIM``, answered by ``STATUS SESSION``; ``claim=False`` connects as a
watcher), keeps the claim with a ``GET_STATUS`` heartbeat every ``heartbeat_s`` from a daemon
thread, between moves too (the robot ends the claim of a client silent for 2 s), and releases it
in :meth:`IgtlRobot.close`. When it gives up on a move, :meth:`IgtlRobot.move` sends
``STRING CMD_<id> STOP`` (without waiting for its answer) so that the robot does not go on moving
unsupervised.

Every wait is bounded: :meth:`IgtlRobot.move` returns or raises within ``move_timeout_s`` of
sending the target, plus at most 0.1 s to send the STOP. A background daemon thread reads the
link; nothing here prints (events go to ``on_event`` and :mod:`logging`, logger
``trackloop.hardware.robot_link``). Poses are returned as float64 without any rigidity check:
the loop checks every pose it reads (:func:`~trackloop.targeting.checks.check_pose`).

>>> cfg = RobotLinkConfig.from_mapping({"port": 18950, "ack_timeout_s": 0.2}, "robot")
>>> cfg.port, cfg.ack_timeout_s, cfg.move_timeout_s
(18950, 0.2, 30.0)
>>> RobotLinkConfig.from_mapping({"ack_timeout": 1}, "robot")
Traceback (most recent call last):
...
trackloop.errors.InputError: robot.ack_timeout: unknown setting, expected one of host, port, ...
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trackloop.errors import InputError, RobotError, Unreachable
from trackloop.hardware.hosts import check_host
from trackloop.hardware.igtl import (
    STATUS_CODES,
    ConnectionClosed,
    IgtlError,
    Message,
    Status,
    Text,
    Transform,
    encode_request,
    encode_string,
    encode_transform,
)
from trackloop.hardware.transport import SERVER_FULL, IgtlStream, connect, report_event
from trackloop.validate import is_number, is_whole

__all__ = [
    "ACCESS_DENIED",
    "ACK_PREFIX",
    "CLAIM",
    "COMMAND_PREFIX",
    "CURRENT_JOINTS",
    "CURRENT_POSITION",
    "CURRENT_STATUS",
    "DEFAULT_ROBOT_PORT",
    "MAX_ID",
    "MOVE_PREFIX",
    "RELEASE",
    "SESSION",
    "STATUS_ACCESS_DENIED",
    "STATUS_NOT_FOUND",
    "STATUS_OK",
    "TARGET_PREFIX",
    "EventCallback",
    "IgtlRobot",
    "RobotLinkConfig",
    "describe_status",
    "format_joints",
    "parse_id",
    "parse_joints",
]

log = logging.getLogger(__name__)

#: Port the robot server listens on unless told otherwise (PLUS Server, the tracker, has 18944).
DEFAULT_ROBOT_PORT: Final[int] = 18945
#: Device names of the robot's stream and of its state.
CURRENT_POSITION: Final[str] = "CURRENT_POSITION"
CURRENT_JOINTS: Final[str] = "CURRENT_JOINTS"
CURRENT_STATUS: Final[str] = "CURRENT_STATUS"
#: Device-name prefixes: a target, its acknowledgement, the final status of a move, a command.
TARGET_PREFIX: Final[str] = "TGT_"
ACK_PREFIX: Final[str] = "ACK_"
MOVE_PREFIX: Final[str] = "MOVE_"
COMMAND_PREFIX: Final[str] = "CMD_"
#: Largest id: ``MOVE_`` plus 15 digits fills the 20-byte device name.
MAX_ID: Final[int] = 10**15 - 1
#: Device name of session ownership: ``STRING SESSION CLAIM`` / ``RELEASE``, answered by
#: ``STATUS SESSION`` (docs/robot-protocol.md, "Session ownership").
SESSION: Final[str] = "SESSION"
CLAIM: Final[str] = "CLAIM"
RELEASE: Final[str] = "RELEASE"
#: STATUS codes with a meaning of their own in the protocol.
STATUS_OK: Final[int] = 1
STATUS_NOT_FOUND: Final[int] = 4  # the target is out of reach: refused before moving
STATUS_ACCESS_DENIED: Final[int] = 5  # another client controls the robot: refused, not moved
#: Error name of :data:`STATUS_ACCESS_DENIED`.
ACCESS_DENIED: Final[str] = "ACCESS_DENIED"

#: Time :meth:`IgtlRobot.move` spends sending the STOP when it gives up, seconds.
_STOP_SEND_S = 0.1
#: Longest :meth:`IgtlRobot.close` waits for the answer to its ``SESSION RELEASE``, seconds.
_RELEASE_WAIT_S = 0.25
_STATUS_TIME_OUT = 7  # STATUS SESSION code 7: the claim ended because this client fell silent
_ID = re.compile(r"[1-9][0-9]{0,14}")
_CONTROLLER = re.compile(r"controlled by ([^\s;,()]+)")

#: ``on_event(what, message)``: ``what`` is a short key (``connected``, ``sent``, ``ack``,
#: ``settled``, ``refused``, ``failed``, ``stop_sent``, ``stopped``, ``closed``).
EventCallback = Callable[[str, str], None]
Array = NDArray[np.float64]


def parse_id(device: str, prefix: str) -> int | None:
    """The id of a device name ``<prefix><id>`` (``TGT_12`` -> 12), or ``None`` when the rest is
    not a positive decimal integer of at most 15 digits.

    >>> parse_id("TGT_12", "TGT_"), parse_id("TGT_012", "TGT_"), parse_id("ACK_x", "ACK_")
    (12, None, None)
    """
    if not device.startswith(prefix):
        return None
    rest = device[len(prefix) :]
    return int(rest) if _ID.fullmatch(rest) else None


def format_joints(q: ArrayLike) -> str:
    """The text of a ``CURRENT_JOINTS`` STRING: the joint angles in radians, joint 1 first,
    separated by single spaces, each in the shortest form that reads back exactly.

    >>> format_joints([0.0, -0.5, 1.25])
    '0.0 -0.5 1.25'
    """
    return " ".join(repr(float(v)) for v in np.asarray(q, dtype=np.float64).ravel())


def parse_joints(text: str) -> Array:
    """Joint angles (rad) from the text of a ``CURRENT_JOINTS`` STRING.

    Raises
    ------
    InputError
        If the text is not one or more finite decimal numbers separated by white space (a
        decimal comma, as a German locale writes it, is refused).

    >>> parse_joints("0.0 -0.5  1.25").tolist()
    [0.0, -0.5, 1.25]
    """
    parts = text.split()
    try:
        q = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise InputError(
            f"CURRENT_JOINTS {text[:60]!r}: expected decimal numbers (radians, '.' as the "
            f"decimal point) separated by spaces"
        ) from None
    if q.size == 0 or not np.all(np.isfinite(q)):
        raise InputError(
            f"CURRENT_JOINTS {text[:60]!r}: expected one or more finite joint angles (radians)"
        )
    return q


def _controller(status: Status) -> str:
    """The client a refusal names as in control (``host:port``), or its whole message."""
    m = _CONTROLLER.search(status.message)
    return m.group(1) if m else (status.message or "unnamed")


def describe_status(status: Status) -> str:
    """``manual mode (code 14) MANUAL_MODE: the controller is in T1`` for a person."""
    text = f"{STATUS_CODES.get(status.code, '?')} (code {status.code})"
    if status.error_name:
        text += f" {status.error_name}"
    if status.message:
        text += f": {status.message}"
    return text


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------


def _seconds(value: object, name: str, *, maximum: float = 3600.0) -> float:
    if not is_number(value):
        raise InputError(f"{name}: expected a number of seconds, got {value!r}")
    v = float(value)  # type: ignore[arg-type]
    if not (math.isfinite(v) and 0.0 < v <= maximum):
        raise InputError(f"{name}: expected seconds in (0, {maximum:g}], got {v:g}")
    return v


@dataclass(frozen=True, slots=True)
class RobotLinkConfig:
    """Where the robot server is and how long to wait for it. Seconds, validated.

    Attributes
    ----------
    host : str
        The robot server's address.
    port : int
        Its port, 1-65535.
    connect_timeout_s : float
        Longest wait for the connection and for the first ``CURRENT_POSITION`` after it.
    ack_timeout_s : float
        Longest wait for ``ACK_<id>`` after sending ``TGT_<id>`` or ``CMD_<id>``.
    move_timeout_s : float
        Longest wait for ``STATUS MOVE_<id>`` after sending ``TGT_<id>``; at least
        ``ack_timeout_s``.
    pose_timeout_s : float
        Freshness: :meth:`IgtlRobot.pose` refuses a ``CURRENT_POSITION`` older than this, and a
        move fails when the stream is silent for longer.
    heartbeat_s : float
        Period of the ``GET_STATUS`` heartbeat during a move and, while the link holds the
        claim, between moves (the robot stops a move, and ends the claim, of a client silent
        for 2 s); at most 1 s.

    Raises
    ------
    InputError
        A value of the wrong type or out of range, naming the setting.
    """

    host: str = "127.0.0.1"
    port: int = DEFAULT_ROBOT_PORT
    connect_timeout_s: float = 2.0
    ack_timeout_s: float = 0.5
    move_timeout_s: float = 30.0
    pose_timeout_s: float = 0.5
    heartbeat_s: float = 0.25

    def __post_init__(self) -> None:
        check_host(self.host, "host")  # printable, no spaces: a name or an IP address
        if not is_whole(self.port) or not 1 <= int(self.port) <= 65535:
            raise InputError(f"port: expected a port number 1-65535, got {self.port!r}")
        values = {
            "connect_timeout_s": _seconds(self.connect_timeout_s, "connect_timeout_s"),
            "ack_timeout_s": _seconds(self.ack_timeout_s, "ack_timeout_s"),
            "move_timeout_s": _seconds(self.move_timeout_s, "move_timeout_s"),
            "pose_timeout_s": _seconds(self.pose_timeout_s, "pose_timeout_s"),
            "heartbeat_s": _seconds(self.heartbeat_s, "heartbeat_s", maximum=1.0),
        }
        if values["move_timeout_s"] < values["ack_timeout_s"]:
            raise InputError(
                f"move_timeout_s: expected at least ack_timeout_s "
                f"({values['ack_timeout_s']:g} s), got {values['move_timeout_s']:g}"
            )
        object.__setattr__(self, "port", int(self.port))
        for name, v in values.items():
            object.__setattr__(self, name, v)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "") -> RobotLinkConfig:
        """Settings from a config table (TOML / JSON), every key optional.

        Parameters
        ----------
        data : Mapping
            ``{"host": ..., "port": ..., "ack_timeout_s": ...}``.
        where : str
            Key path of the table, put in front of every key in messages (``"robot"`` gives
            ``robot.port: ...``).

        Raises
        ------
        InputError
            One line naming the key: an unknown key, a value of the wrong type or range.
        """
        names = [f.name for f in fields(cls)]
        if not isinstance(data, Mapping):
            raise InputError(f"{where or 'robot link'}: expected a table of settings")
        for k in data:
            if k not in names:
                path = f"{where}.{k}" if where else str(k)
                raise InputError(f"{path}: unknown setting, expected one of {', '.join(names)}")
        try:
            return cls(**{str(k): v for k, v in data.items()})
        except InputError as exc:
            raise InputError(f"{where}.{exc}" if where else str(exc)) from None


# --------------------------------------------------------------------------------------------
# The client
# --------------------------------------------------------------------------------------------


class IgtlRobot:
    """A robot behind the trackloop robot protocol: ``pose()``, ``move()``, ``joints()``,
    ``stop()``, ``status()``.

    Connects on construction and waits for the first ``CURRENT_POSITION`` (within
    ``connect_timeout_s``), so a wrong port or a server that is not a robot is found at once.

    Parameters
    ----------
    config : RobotLinkConfig, optional
        Address and timeouts (defaults: 127.0.0.1:18945, ack 0.5 s, move 30 s, pose 0.5 s).
    on_event : callable (what, message) -> None, optional
        Told of what happens on the link (for a session log), from the thread that called the
        method; what it raises is logged, not propagated.
    claim : bool
        Claim control of the robot on connecting (``SESSION CLAIM``) and keep it with a
        background heartbeat until :meth:`close` (default). False: a watcher, which reads the
        stream and may ``stop()`` the robot; its targets are refused (code 5) while another
        client controls the robot, and the first that starts a move on an uncontrolled robot
        claims it (docs/robot-protocol.md). A robot end that does not answer the claim within
        ``ack_timeout_s`` (a protocol without ownership) is used unclaimed, with a warning.

    Attributes
    ----------
    last_ack : dict or None
        The last move the robot acknowledged: ``id``, ``ack_s`` and ``settle_s`` (seconds from
        sending the target to its ACK and to its final status; ``settle_s`` is ``None`` when
        it did not settle), ``outcome`` (``settled``, ``refused``, ``failed``), ``status``
        (the final status in words, or ``None``) and ``T_base_tcp_final`` (the latest
        ``CURRENT_POSITION`` when the move ended, a 4x4 row-major list of floats, JSON-ready).

    Raises
    ------
    RobotError
        No connection, no ``CURRENT_POSITION`` within ``connect_timeout_s``, a server that is
        full, or (with ``claim``) a robot controlled by another client.
    """

    def __init__(
        self,
        config: RobotLinkConfig | None = None,
        on_event: EventCallback | None = None,
        *,
        claim: bool = True,
    ) -> None:
        self.config = config if config is not None else RobotLinkConfig()
        if not isinstance(self.config, RobotLinkConfig):
            raise InputError(f"config: expected a RobotLinkConfig, got {type(config).__name__}")
        self.on_event = on_event
        self.last_ack: dict[str, Any] | None = None
        self._name = f"robot {self.config.host}:{self.config.port}"
        self._cond = threading.Condition()
        self._ids = itertools.count(1)
        self._id_lock = threading.Lock()
        self._move_lock = threading.Lock()
        self._pending: set[int] = set()
        self._acks: dict[int, tuple[float, Message]] = {}
        self._finals: dict[str, tuple[float, Status]] = {}
        self._pose: Array | None = None
        self._pose_t = 0.0
        self._joints: Array | None = None
        self._joints_t = 0.0
        self._joints_error: str | None = None
        self._status: Status | None = None
        self._status_count = 0
        self._session: Status | None = None  # the latest STATUS SESSION
        self._session_count = 0
        self._claimed = False
        self._beat_stop = threading.Event()
        self._beat: threading.Thread | None = None
        self._link_error: str | None = None
        self._closed = False
        cfg = self.config
        t0 = time.monotonic()
        try:
            self._stream: IgtlStream = connect(cfg.host, cfg.port, timeout_s=cfg.connect_timeout_s)
        except IgtlError as exc:
            raise RobotError(f"{self._name}: {exc}") from None
        self._reader = threading.Thread(
            target=self._read_loop, name=f"igtl-robot-{cfg.port}", daemon=True
        )
        self._reader.start()
        deadline = t0 + cfg.connect_timeout_s
        with self._cond:
            while self._pose is None and self._link_error is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            pose, err = self._pose, self._link_error
        if pose is None:
            self.close()
            why = err or (
                f"no {CURRENT_POSITION} within {cfg.connect_timeout_s:g} s of connecting "
                f"(connect_timeout_s); is it a trackloop robot server (docs/robot-protocol.md)?"
            )
            raise RobotError(f"{self._name}: {why}")
        control = self._claim() if claim else "watching (not claimed)"
        self._emit("connected", f"{self._name}: {CURRENT_POSITION} streaming; {control}")

    @classmethod
    def from_config(
        cls, config: RobotLinkConfig, on_event: EventCallback | None = None, *, claim: bool = True
    ) -> IgtlRobot:
        """``IgtlRobot(config, on_event, claim=claim)``: connect with these settings."""
        return cls(config, on_event=on_event, claim=claim)

    # ---------------------------------------------------------------- session ownership

    def _ask_session(self, word: str, wait_s: float) -> Status | None:
        """Send ``SESSION <word>``; its ``STATUS SESSION`` answer, or None within ``wait_s``."""
        with self._cond:
            before = self._session_count
        t0 = time.monotonic()
        self._send(encode_string(SESSION, word, time.time()), f"{SESSION} {word}", wait_s)
        with self._cond:
            if not self._wait_for(lambda: self._session_count > before, t0 + wait_s):
                return None
            return self._session

    def _claim(self) -> str:
        """Claim control on connecting; what to say of it. Closes the link and raises
        :class:`RobotError` when another client controls the robot."""
        cfg = self.config
        try:
            answer = self._ask_session(CLAIM, cfg.ack_timeout_s)
            if answer is None:
                self._check_link("claiming control")
        except RobotError:
            self.close()
            raise
        if answer is None:
            log.warning(
                "%s: no STATUS %s within %g s of %s %s (ack_timeout_s): a robot end without "
                "session ownership; used unclaimed, other clients may move it too",
                self._name,
                SESSION,
                cfg.ack_timeout_s,
                SESSION,
                CLAIM,
            )
            return "not claimed (the robot end does not answer SESSION CLAIM)"
        if answer.code == STATUS_ACCESS_DENIED:
            self.close()
            raise RobotError(
                f"{self._name}: the robot is controlled by another client "
                f"({_controller(answer)}); stop that client or let it release the robot first "
                f"(claim=False connects to watch)"
            )
        if not answer.ok:
            self.close()
            raise RobotError(f"{self._name}: {SESSION} {CLAIM} refused: {describe_status(answer)}")
        self._claimed = True
        self._beat = threading.Thread(
            target=self._beat_loop, name=f"igtl-robot-beat-{cfg.port}", daemon=True
        )
        self._beat.start()
        return "controlling the robot (SESSION CLAIM OK)"

    def _beat_loop(self) -> None:
        """``GET_STATUS`` every ``heartbeat_s`` from the claim until :meth:`close` (the robot
        ends the claim of a silent client; after a claim lost all the same, the next target
        may claim the robot again); each send bounded, a failure left to the reader to see."""
        period = self.config.heartbeat_s
        while not self._beat_stop.wait(period):
            if self._closed or self._link_error is not None:
                return
            try:
                self._stream.send(
                    encode_request("GET_STATUS", CURRENT_STATUS, time.time()), _STOP_SEND_S
                )
            except IgtlError as exc:
                log.debug("%s: heartbeat not sent: %s", self._name, exc)

    def _release(self) -> None:
        """``SESSION RELEASE``, waiting at most :data:`_RELEASE_WAIT_S` for its answer (best
        effort: the robot also ends the claim when the link closes)."""
        self._claimed = False
        wait_s = min(self.config.ack_timeout_s, _RELEASE_WAIT_S)
        try:
            answer = self._ask_session(RELEASE, wait_s)
        except RobotError as exc:
            log.info("%s: %s %s not sent: %s", self._name, SESSION, RELEASE, exc)
            return
        if answer is None or not answer.ok:
            said = "no answer" if answer is None else describe_status(answer)
            log.info("%s: %s %s: %s", self._name, SESSION, RELEASE, said)

    @property
    def controlling(self) -> bool:
        """Whether this link claimed control of the robot and has not been told it lost it."""
        return self._claimed

    # ---------------------------------------------------------------- reading

    def _read_loop(self) -> None:
        stream = self._stream
        while not self._closed:
            try:
                msg = stream.read_message(0.05)
            except ConnectionClosed as exc:
                self._fail(f"link lost: {exc}")
                return
            except IgtlError as exc:
                self._fail(f"link failed: {exc}")
                return
            if msg is not None:
                self._dispatch(msg)

    def _fail(self, why: str) -> None:
        with self._cond:
            if self._link_error is None and not self._closed:
                self._link_error = why
                log.warning("%s: %s", self._name, why)
            self._cond.notify_all()

    def _dispatch(self, msg: Message) -> None:
        now = time.monotonic()
        dev, content = msg.device, msg.content
        with self._cond:
            if dev == CURRENT_POSITION and isinstance(content, Transform):
                self._pose, self._pose_t = content.matrix, now
            elif dev == CURRENT_JOINTS and isinstance(content, Text):
                try:
                    self._joints, self._joints_t = parse_joints(content.text), now
                    self._joints_error = None
                except InputError as exc:
                    self._joints_error = str(exc)
            elif dev == CURRENT_STATUS and isinstance(content, Status):
                self._status = content
                self._status_count += 1
            elif dev == SESSION and isinstance(content, Status):
                self._session = content
                self._session_count += 1
                if self._claimed and content.code == _STATUS_TIME_OUT:
                    self._claimed = False
                    log.warning("%s: lost control: %s", self._name, describe_status(content))
            elif isinstance(content, Status) and content.error_name == SERVER_FULL:
                self._fail(f"the robot server refused the connection: {describe_status(content)}")
            elif dev.startswith(ACK_PREFIX):
                i = parse_id(dev, ACK_PREFIX)
                if i is not None and i in self._pending:
                    self._acks.setdefault(i, (now, msg))
            elif isinstance(content, Status) and dev.startswith((MOVE_PREFIX, COMMAND_PREFIX)):
                prefix = MOVE_PREFIX if dev.startswith(MOVE_PREFIX) else COMMAND_PREFIX
                i = parse_id(dev, prefix)
                if i is not None and i in self._pending:
                    self._finals.setdefault(dev, (now, content))
            else:
                return
            self._cond.notify_all()

    # ---------------------------------------------------------------- helpers

    def _emit(self, what: str, message: str) -> None:
        report_event(log, self.on_event, what, message, self._name)

    def _next_id(self) -> int:
        with self._id_lock:
            return next(self._ids)

    def _check_link(self, what: str) -> None:
        if self._closed:
            raise RobotError(f"{self._name}: {what}: the link was closed")
        if self._link_error is not None:
            raise RobotError(f"{self._name}: {what}: {self._link_error}")

    def _send(self, data: bytes, what: str, timeout_s: float) -> None:
        try:
            self._stream.send(data, timeout_s)
        except IgtlError as exc:
            self._fail(f"sending {what} failed: {exc}")
            raise RobotError(f"{self._name}: sending {what} failed: {exc}") from None

    def _send_stop(self, why: str) -> None:
        """Send ``CMD_<id> STOP`` without waiting for its answer (best effort, 0.1 s)."""
        cid = self._next_id()
        try:
            self._stream.send(
                encode_string(f"{COMMAND_PREFIX}{cid}", "STOP", time.time()), _STOP_SEND_S
            )
        except IgtlError as exc:
            self._emit("stop_sent", f"{COMMAND_PREFIX}{cid} STOP not delivered ({why}): {exc}")
            return
        self._emit("stop_sent", f"{COMMAND_PREFIX}{cid} STOP sent: {why}")

    def _wait_for(self, ready: Callable[[], bool], deadline: float) -> bool:
        """Wait (holding ``self._cond``) until ``ready()``, a link error or ``deadline``."""
        while not ready():
            if self._link_error is not None or self._closed:
                return False
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self._cond.wait(remaining)
        return True

    def _latest_pose_list(self) -> list[list[float]] | None:
        return None if self._pose is None else [[float(x) for x in r] for r in self._pose]

    # ---------------------------------------------------------------- the Robot protocol

    def pose(self) -> Array:
        """The latest ``CURRENT_POSITION``: ``T_base_tcp`` (4, 4) float64, mm, as sent.

        Raises
        ------
        RobotError
            The link is down or closed, or the latest pose is older than ``pose_timeout_s``.
        """
        with self._cond:
            self._check_link("pose")
            age = time.monotonic() - self._pose_t
            if self._pose is None or age > self.config.pose_timeout_s:
                raise RobotError(
                    f"{self._name}: no {CURRENT_POSITION} for {age:.2f} s, expected one at "
                    f"least every {self.config.pose_timeout_s:g} s (pose_timeout_s)"
                )
            return self._pose.copy()

    def joints(self) -> Array | None:
        """The latest ``CURRENT_JOINTS`` (rad), or ``None`` when the robot does not stream them.

        Raises
        ------
        RobotError
            The link is down, the joints stopped coming (older than ``pose_timeout_s``) or the
            latest ones could not be read.
        """
        with self._cond:
            self._check_link("joints")
            if self._joints_error is not None:
                raise RobotError(f"{self._name}: {self._joints_error}")
            if self._joints is None:
                return None
            age = time.monotonic() - self._joints_t
            if age > self.config.pose_timeout_s:
                raise RobotError(
                    f"{self._name}: no {CURRENT_JOINTS} for {age:.2f} s, expected one at "
                    f"least every {self.config.pose_timeout_s:g} s (pose_timeout_s)"
                )
            return self._joints.copy()

    def move(self, T_base_tcp: ArrayLike) -> None:
        """Move to ``T_base_tcp`` (4, 4, mm) and return once the robot reports it settled.

        Raises
        ------
        Unreachable
            The robot refused the target before moving (STATUS code 4, ``not found``).
        RobotError
            No ACK within ``ack_timeout_s``, no final status within ``move_timeout_s`` of
            sending the target, a stale pose stream, any other error status, another move in
            progress on this link, or a dropped link. A STOP is sent first where the robot may
            still be moving.
        InputError
            ``T_base_tcp`` is not a 4x4 array of finite numbers with last row 0 0 0 1.
        """
        if not self._move_lock.acquire(blocking=False):
            raise RobotError(
                f"{self._name}: move: another move is in progress on this link (one at a time)"
            )
        try:
            self._move(np.asarray(T_base_tcp, dtype=np.float64))
        finally:
            self._move_lock.release()

    def _move(self, T: Array) -> None:
        cfg = self.config
        self._check_link("move")
        mid = self._next_id()
        tgt, final = f"{TARGET_PREFIX}{mid}", f"{MOVE_PREFIX}{mid}"
        wire = encode_transform(tgt, T, time.time())
        with self._cond:
            self._pending.add(mid)
        t0 = time.monotonic()
        try:
            self._send(wire, tgt, cfg.ack_timeout_s)
            self._emit("sent", f"{tgt} sent")
            with self._cond:
                got = self._wait_for(
                    lambda: mid in self._acks or final in self._finals, t0 + cfg.ack_timeout_s
                )
                ack = self._acks.get(mid)
                err = self._link_error
            if not got:
                if err is None:
                    self._send_stop(f"no ACK to {tgt}")
                    raise RobotError(
                        f"{self._name}: no {ACK_PREFIX}{mid} within {cfg.ack_timeout_s:g} s of "
                        f"sending {tgt} (ack_timeout_s); STOP sent"
                    )
                raise RobotError(f"{self._name}: {tgt}: {err}")
            ack_s = None if ack is None else ack[0] - t0
            if ack is not None and isinstance(ack[1].content, Transform):
                echo = ack[1].content.matrix
                sent = T.astype(np.float32).astype(np.float64)
                if not np.allclose(echo, sent, rtol=0.0, atol=1e-3):
                    self._send_stop(f"{ACK_PREFIX}{mid} echoes another target")
                    raise RobotError(
                        f"{self._name}: {ACK_PREFIX}{mid} echoes a target that differs from "
                        f"{tgt} by {float(np.max(np.abs(echo - sent))):.3g} (expected the same "
                        f"matrix); STOP sent"
                    )
            if ack_s is not None:
                self._emit("ack", f"{ACK_PREFIX}{mid} after {ack_s * 1000:.1f} ms")
            self._wait_settled(mid, tgt, final, t0, ack_s)
        finally:
            with self._cond:
                self._pending.discard(mid)
                self._acks.pop(mid, None)
                self._finals.pop(final, None)

    def _wait_settled(self, mid: int, tgt: str, final: str, t0: float, ack_s: float | None) -> None:
        cfg = self.config
        deadline = t0 + cfg.move_timeout_s
        next_beat = time.monotonic() + cfg.heartbeat_s
        record: dict[str, Any] = {
            "id": mid,
            "ack_s": ack_s,
            "settle_s": None,
            "outcome": "failed",
            "status": None,
            "T_base_tcp_final": None,
        }
        self.last_ack = record
        while True:
            with self._cond:
                now = time.monotonic()
                done = self._finals.get(final)
                err = self._link_error
                stale = now - self._pose_t
                if done is None and err is None and stale <= cfg.pose_timeout_s and now < deadline:
                    wake = min(deadline, next_beat, self._pose_t + cfg.pose_timeout_s + 1e-3)
                    self._cond.wait(max(0.0, wake - now))
                    done = self._finals.get(final)
                    err = self._link_error
                record["T_base_tcp_final"] = self._latest_pose_list()
            now = time.monotonic()
            if done is not None:
                break
            if err is not None:
                raise RobotError(f"{self._name}: {tgt}: {err} (while moving)")
            if now - self._pose_t > cfg.pose_timeout_s:
                self._send_stop(f"{CURRENT_POSITION} stopped during {tgt}")
                raise RobotError(
                    f"{self._name}: {tgt}: no {CURRENT_POSITION} for {now - self._pose_t:.2f} s "
                    f"while moving (pose_timeout_s {cfg.pose_timeout_s:g} s); STOP sent"
                )
            if now >= deadline:
                self._send_stop(f"no final status for {tgt}")
                raise RobotError(
                    f"{self._name}: no STATUS {final} within {cfg.move_timeout_s:g} s of sending "
                    f"{tgt} (move_timeout_s); STOP sent"
                )
            if now >= next_beat:
                next_beat = now + cfg.heartbeat_s
                with contextlib.suppress(IgtlError):
                    self._stream.send(
                        encode_request("GET_STATUS", CURRENT_STATUS, time.time()), _STOP_SEND_S
                    )
        t_status, status = done
        if ack_s is None:  # a robot that answered with the final status alone
            record["ack_s"] = t_status - t0
        record["settle_s"] = t_status - t0
        record["status"] = describe_status(status)
        if status.ok:
            record["outcome"] = "settled"
            self._emit("settled", f"{final} OK after {record['settle_s'] * 1000:.1f} ms")
            return
        if status.code == STATUS_NOT_FOUND:
            record["outcome"] = "refused"
            record["settle_s"] = None
            self._emit("refused", f"{final}: {describe_status(status)}")
            raise Unreachable(f"robot refused {tgt} before moving: {describe_status(status)}")
        record["settle_s"] = None
        self._emit("failed", f"{final}: {describe_status(status)}")
        if status.code == STATUS_ACCESS_DENIED:
            raise RobotError(
                f"{self._name}: the robot is controlled by another client "
                f"({_controller(status)}); {tgt} refused, the arm not moved"
            )
        raise RobotError(f"{self._name}: {tgt} failed: {describe_status(status)}")

    # ---------------------------------------------------------------- other commands

    def stop_now(self, why: str) -> None:
        """Send ``CMD_<id> STOP`` at once, without waiting for its answer (at most 0.1 s; best
        effort, never raises): what an operator's Ctrl-C does to a move in flight."""
        if self._closed or self._link_error is not None:
            return
        self._send_stop(why)

    def stop(self) -> None:
        """Send ``CMD_<id> STOP`` and wait until the robot reports itself at rest.

        May be called from another thread while :meth:`move` waits (that move then fails with
        the robot's ``STOPPED`` status).

        Raises
        ------
        RobotError
            No ACK within ``ack_timeout_s``, no ``STATUS CMD_<id>`` within ``move_timeout_s``,
            an error status, or a dropped link.
        """
        cfg = self.config
        self._check_link("stop")
        cid = self._next_id()
        cmd = f"{COMMAND_PREFIX}{cid}"
        with self._cond:
            self._pending.add(cid)
        t0 = time.monotonic()
        try:
            self._send(encode_string(cmd, "STOP", time.time()), cmd, cfg.ack_timeout_s)
            with self._cond:
                if not self._wait_for(
                    lambda: cid in self._acks or cmd in self._finals, t0 + cfg.ack_timeout_s
                ):
                    raise RobotError(
                        f"{self._name}: no {ACK_PREFIX}{cid} to {cmd} STOP within "
                        f"{cfg.ack_timeout_s:g} s{self._why()}"
                    )
                if not self._wait_for(lambda: cmd in self._finals, t0 + cfg.move_timeout_s):
                    raise RobotError(
                        f"{self._name}: no STATUS {cmd} within {cfg.move_timeout_s:g} s of "
                        f"STOP{self._why()}"
                    )
                status = self._finals[cmd][1]
        finally:
            with self._cond:
                self._pending.discard(cid)
                self._acks.pop(cid, None)
                self._finals.pop(cmd, None)
        if not status.ok:
            raise RobotError(f"{self._name}: {cmd} STOP failed: {describe_status(status)}")
        self._emit("stopped", f"{cmd} STOP: {describe_status(status)}")

    def _why(self) -> str:
        return f" ({self._link_error})" if self._link_error else ""

    def status(self) -> Status:
        """Ask ``GET_STATUS`` and return the robot's ``STATUS CURRENT_STATUS`` (its error name
        holds its state: ``IDLE``, ``MOVING``, ...).

        Raises
        ------
        RobotError
            No answer within ``ack_timeout_s``, or a dropped link.
        """
        cfg = self.config
        self._check_link("status")
        with self._cond:
            before = self._status_count
        t0 = time.monotonic()
        self._send(
            encode_request("GET_STATUS", CURRENT_STATUS, time.time()),
            "GET_STATUS",
            cfg.ack_timeout_s,
        )
        with self._cond:
            if not self._wait_for(lambda: self._status_count > before, t0 + cfg.ack_timeout_s):
                raise RobotError(
                    f"{self._name}: no STATUS {CURRENT_STATUS} within {cfg.ack_timeout_s:g} s "
                    f"of GET_STATUS{self._why()}"
                )
            status = self._status
        if status is None:  # pragma: no cover - the count only grows with a status
            raise RobotError(f"{self._name}: no STATUS {CURRENT_STATUS}")
        return status

    # ---------------------------------------------------------------- lifetime

    @property
    def connected(self) -> bool:
        """Whether the link is up (not closed, no error)."""
        return not self._closed and self._link_error is None

    def close(self) -> None:
        """Release control if this link holds it (best effort, at most 0.25 s), then close the
        link (idempotent); the reader and heartbeat threads end within 0.1 s."""
        if self._closed:
            return
        released = self._claimed and self._link_error is None
        self._beat_stop.set()
        if released:
            self._release()
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self._stream.close()
        for thread in (self._reader, self._beat):
            if thread is not None and thread is not threading.current_thread():
                thread.join(1.0)
        self._emit(
            "closed", f"{self._name}: link closed" + (", control released" if released else "")
        )

    def __enter__(self) -> IgtlRobot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "failed" if self._link_error else "open"
        return f"IgtlRobot({self.config.host!r}, {self.config.port}, {state})"
