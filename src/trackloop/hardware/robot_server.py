"""The robot end of the trackloop robot protocol (``docs/robot-protocol.md``) for the digital twin:
:class:`RobotServer` puts a :class:`~trackloop.models.robot_twin.TwinRobot` behind an OpenIGTLink
server, as a robot controller application would put a real arm.

What it does, as the protocol asks of a robot:

* streams ``TRANSFORM CURRENT_POSITION`` (the controller's pose: nominal FK of the current
  joints) and, unless told not to, ``STRING CURRENT_JOINTS`` (radians) to every client at
  ``rate_hz``;
* answers ``TRANSFORM TGT_<id>`` with ``STRING ACK_<id> "MOVE"`` at once, checks the target with
  the controller's nominal IK before moving (a pose it cannot reach: ``STATUS MOVE_<id>`` code 4
  ``UNREACHABLE``, the arm not moved), then moves in joint space for ``move_duration_s`` (the
  streamed pose follows the motion) and reports ``STATUS MOVE_<id>`` OK once settled within the
  settle tolerance, after a ``CURRENT_POSITION`` of the settled pose;
* refuses a second target while moving (code 6 ``BUSY``), a target that is not rigid or an id
  not above the connection's last one (code 12);
* ``STRING CMD_<id> STOP`` stops the arm where it is (the move ends with code 2 ``STOPPED``);
  ``GET_STATUS`` is answered with ``STATUS CURRENT_STATUS``;
* stops a move whose client disconnects or stays silent for ``client_timeout_s``, and tells the
  next client that connects;
* lets one client control the arm at a time (session ownership): ``STRING SESSION CLAIM`` /
  ``RELEASE``, or the first target that starts a move on an uncontrolled robot, claims it; a
  target or command from any other client is refused with code 5 ``ACCESS_DENIED`` after its
  ACK (logged, and kept in :attr:`RobotServer.refusals`), except ``STOP``, honoured from
  anyone. The claim ends when its client releases it, disconnects or stays silent for
  ``client_timeout_s``, the arm stopped first if it is moving.

Faults for tests (:meth:`RobotServer.inject`): no ACK, no final status, an error status before
or during the move, the server dying mid-move. Ids, replies and the final status go to the
client that sent the command; every client gets the stream, in the header version (1 or 2) of
the last message it sent. Everything is sent through the server's per-client queues
(:class:`~trackloop.hardware.transport.IgtlServer`): a client that stops reading is dropped and
never holds up the others. Nothing here prints; logs go to logger
``trackloop.hardware.robot_server``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Final, Literal, get_args

import numpy as np
from numpy.typing import NDArray

from trackloop.errors import InputError, Unreachable
from trackloop.geometry import transforms as tf
from trackloop.hardware.igtl import (
    STATUS_CODES,
    Message,
    Request,
    Text,
    Transform,
    encode_status,
    encode_string,
    encode_transform,
)
from trackloop.hardware.robot_link import (
    ACCESS_DENIED,
    ACK_PREFIX,
    CLAIM,
    COMMAND_PREFIX,
    CURRENT_JOINTS,
    CURRENT_POSITION,
    CURRENT_STATUS,
    DEFAULT_ROBOT_PORT,
    MOVE_PREFIX,
    RELEASE,
    SESSION,
    STATUS_ACCESS_DENIED,
    STATUS_NOT_FOUND,
    STATUS_OK,
    TARGET_PREFIX,
    format_joints,
    parse_id,
)
from trackloop.hardware.transport import DEFAULT_MAX_CLIENTS, IgtlServer, IgtlStream
from trackloop.models.kinematics import fk, ik
from trackloop.models.robot_twin import TwinRobot
from trackloop.validate import is_number

__all__ = ["FAULT_KINDS", "Fault", "FaultKind", "MoveOutcome", "Refusal", "RobotServer"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Status codes the server sends besides OK (1) and not found (4).
STATUS_STOPPED: Final[int] = 2  # unknown error, error name STOPPED
STATUS_BUSY: Final[int] = 6
STATUS_TIME_OUT: Final[int] = 7
STATUS_ILLEGAL: Final[int] = 12
STATUS_HARDWARE: Final[int] = 18

#: A received target is accepted this far from rigid (float32 on the wire is ~1e-7) and
#: re-orthonormalised; beyond it the target is refused with code 12.
TARGET_RIGID_ATOL: Final[float] = 1e-4

FaultKind = Literal["no_ack", "no_status", "error_status", "die_mid_move"]
FAULT_KINDS: tuple[FaultKind, ...] = get_args(FaultKind)


@dataclass(frozen=True)
class Fault:
    """A fault the server plays on the next target it receives (tests only).

    Attributes
    ----------
    kind : {"no_ack", "no_status", "error_status", "die_mid_move"}
        ``no_ack``: the target is dropped, unanswered and not executed. ``no_status``: ACK,
        the arm moves and settles, but no final status is ever sent. ``error_status``: ACK,
        then ``STATUS MOVE_<id>`` with ``code`` / ``error_name`` / ``message``, before moving
        (``mid_move`` false: the arm does not move) or halfway through the move (the arm stops
        there). ``die_mid_move``: ACK, and halfway through the move the server closes every
        connection and its listening socket, as a crashed controller application would.
    code, error_name, message
        The status of ``error_status``.
    mid_move : bool
        For ``error_status``: fail halfway through the move instead of before it.
    """

    kind: FaultKind
    code: int = STATUS_HARDWARE
    error_name: str = "INJECTED"
    message: str = "fault injected by the test"
    mid_move: bool = False

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise InputError(
                f"fault kind: expected one of {', '.join(FAULT_KINDS)}, got {self.kind!r}"
            )
        if self.code not in STATUS_CODES or self.code == STATUS_OK:
            raise InputError(
                f"fault code: expected an error status code (0, 2..19), got {self.code!r}"
            )


@dataclass(frozen=True)
class MoveOutcome:
    """How a target ended, as the server reported it (``code`` 1 for settled)."""

    id: int
    code: int
    error_name: str
    message: str


@dataclass(frozen=True)
class Refusal:
    """A target or command refused because another client controls the robot.

    Attributes
    ----------
    client : str
        Who sent it, ``host:port`` as the server names the connection.
    device : str
        What it sent: ``TGT_<id>``, ``CMD_<id>`` or ``SESSION``.
    what : str
        The command word (``MOVE`` for a target, ``CLAIM``, ``RELEASE``, ...).
    controller : str
        The client in control then.
    t_monotonic : float
        When, :func:`time.monotonic` seconds.
    """

    client: str
    device: str
    what: str
    controller: str
    t_monotonic: float


@dataclass
class _Motion:
    id: int
    client: IgtlStream
    q0: Array
    q1: Array
    T_cmd: Array
    t_start: float
    duration_s: float
    fault: Fault | None = None

    def s(self, now: float) -> float:
        """Progress along the path, 0..1 (a smooth start and stop)."""
        if self.duration_s <= 0:
            return 1.0
        u = min(1.0, max(0.0, (now - self.t_start) / self.duration_s))
        return u * u * (3.0 - 2.0 * u)

    def q(self, now: float) -> Array:
        return np.asarray(self.q0 + self.s(now) * (self.q1 - self.q0), dtype=np.float64)


def _positive(value: object, name: str, *, allow_zero: bool = False) -> float:
    if not is_number(value):
        raise InputError(f"{name}: expected a number, got {value!r}")
    v = float(value)  # type: ignore[arg-type]
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise InputError(
            f"{name}: expected a {'' if allow_zero else 'positive '}finite number"
            f"{' >= 0' if allow_zero else ''}, got {value!r}"
        )
    return v


class RobotServer:
    """A :class:`~trackloop.models.robot_twin.TwinRobot` behind the trackloop robot protocol.

    Listens and streams on creation; stop it with :meth:`close` (or ``with``).

    Parameters
    ----------
    twin : TwinRobot
        The arm (nominal controller model, true kinematics, repeatability). The server owns it
        from now on: read it through :meth:`pose`, :meth:`true_pose`, :meth:`joints`.
    host : str
        Address to listen on; loopback unless ``allow_remote``.
    port : int
        Port; 0 picks a free one (see :attr:`port`). Default 18945.
    allow_remote : bool
        Required to listen on anything but loopback: whoever connects can move the arm.
    rate_hz : float
        Rate of ``CURRENT_POSITION`` (and ``CURRENT_JOINTS``), Hz, at most 1000.
    move_duration_s : float
        Time a move takes, from the ACK to at rest at the target, seconds (0: at once).
    stream_joints : bool
        Stream ``CURRENT_JOINTS`` too.
    settle_tol_mm, settle_tol_deg : float
        Settle tolerance: a move ends OK only with the controller's pose within these of the
        commanded pose (the twin's controller reaches it to ~1e-7 mm).
    client_timeout_s : float or None
        Stop a move whose client has sent nothing for this long, and end the claim of a
        controlling client silent for this long (the protocol's heartbeat rule); ``None``
        never.
    max_clients : int
        Clients served at once (the controller and its watchers); further ones are told the
        server is full and closed.

    Attributes
    ----------
    outcomes : collections.deque of MoveOutcome
        Final statuses of targets sent (or due), newest last; at most 1000 kept.
    refusals : collections.deque of Refusal
        Targets and commands refused because another client was in control, newest last; at
        most 1000 kept (:attr:`refused_count` counts them all).

    Raises
    ------
    InputError
        A bad parameter, or a non-loopback ``host`` without ``allow_remote``.
    IgtlError
        ``connect`` if the address cannot be listened on.
    """

    def __init__(
        self,
        twin: TwinRobot,
        host: str = "127.0.0.1",
        port: int = DEFAULT_ROBOT_PORT,
        *,
        allow_remote: bool = False,
        rate_hz: float = 50.0,
        move_duration_s: float = 0.05,
        stream_joints: bool = True,
        settle_tol_mm: float = 0.1,
        settle_tol_deg: float = 0.05,
        client_timeout_s: float | None = 2.0,
        max_clients: int = DEFAULT_MAX_CLIENTS,
    ) -> None:
        if not isinstance(twin, TwinRobot):
            raise InputError(f"twin: expected a TwinRobot, got {type(twin).__name__}")
        self.twin = twin
        self.rate_hz = _positive(rate_hz, "rate_hz")
        if self.rate_hz > 1000:
            raise InputError(f"rate_hz: expected at most 1000 Hz, got {self.rate_hz:g}")
        self.move_duration_s = _positive(move_duration_s, "move_duration_s", allow_zero=True)
        self.stream_joints = bool(stream_joints)
        self.settle_tol_mm = _positive(settle_tol_mm, "settle_tol_mm")
        self.settle_tol_deg = _positive(settle_tol_deg, "settle_tol_deg")
        self.client_timeout_s = (
            None if client_timeout_s is None else _positive(client_timeout_s, "client_timeout_s")
        )
        self.outcomes: deque[MoveOutcome] = deque(maxlen=1000)
        self.refusals: deque[Refusal] = deque(maxlen=1000)
        #: Targets and commands refused for access so far.
        self.refused_count = 0
        self._owner: IgtlStream | None = None
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._motion: _Motion | None = None
        self._faults: deque[Fault] = deque()
        self._streaming = True
        self._dead = False
        self._last_id: dict[IgtlStream, int] = {}
        self._last_rx: dict[IgtlStream, float] = {}
        self._greeted: set[IgtlStream] = set()
        self._note = ""  # what the next client to connect is told (a move stopped for its client)
        self._server = IgtlServer(
            host,
            port,
            allow_remote=allow_remote,
            on_message=self._on_message,
            max_clients=max_clients,
        )
        self.host, self.port = self._server.host, self._server.port
        self._thread = threading.Thread(
            target=self._run, name=f"robot-server-{self.port}", daemon=True
        )
        self._thread.start()

    # ---------------------------------------------------------------- public state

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

    @property
    def controller(self) -> str | None:
        """The client in control (``host:port``), or ``None`` when none is."""
        with self._lock:
            return None if self._owner is None else self._owner.name

    @property
    def moving(self) -> bool:
        """Whether a move is in progress."""
        with self._lock:
            return self._motion is not None

    @property
    def streaming(self) -> bool:
        """Whether ``CURRENT_POSITION`` is being streamed (set False to play a stalled
        controller: nothing else changes)."""
        return self._streaming

    @streaming.setter
    def streaming(self, on: bool) -> None:
        self._streaming = bool(on)

    def joints(self) -> Array:
        """The joints now (rad), following a move in progress."""
        with self._lock:
            m = self._motion
            return m.q(time.monotonic()) if m is not None else self.twin.joints()

    def pose(self) -> Array:
        """The controller's pose ``T_base_tcp`` now (nominal FK), mm."""
        with self._lock:
            m = self._motion
            if m is None:
                return self.twin.pose()
            return np.asarray(fk(self.twin.nominal, m.q(time.monotonic())), dtype=np.float64)

    def true_pose(self) -> Array:
        """Where the TCP really is now, ``T_base_tcp`` (4, 4), mm: the true kinematics of the
        joints (during a move, without the repeatability scatter it gets on arrival)."""
        with self._lock:
            m = self._motion
            if m is None:
                return self.twin.true_pose()
            return np.asarray(fk(self.twin.true_robot, m.q(time.monotonic())), dtype=np.float64)

    def inject(self, fault: Fault) -> None:
        """Play ``fault`` on the next target received (faults queue up, one per target)."""
        if not isinstance(fault, Fault):
            raise InputError(f"fault: expected a Fault, got {type(fault).__name__}")
        with self._lock:
            self._faults.append(fault)

    # ---------------------------------------------------------------- sending

    def _send(self, stream: IgtlStream, build: Any) -> None:
        """Queue ``build(version)`` for ``stream`` in the header version it last used (after
        what is queued for it already; a client whose queue overflows is dropped)."""
        if stream.closed:  # gone between the list of clients and now
            return
        self._server.send(stream, build(2 if stream.remote_version == 2 else 1))

    def _status(
        self,
        stream: IgtlStream,
        device: str,
        code: int,
        name: str = "",
        message: str = "",
        subcode: int = 0,
    ) -> None:
        self._send(
            stream,
            lambda v: encode_status(
                device,
                code,
                time.time(),
                subcode=subcode,
                error_name=name[:20],
                message=message,
                version=v,
            ),
        )

    def _final(self, m_id: int, stream: IgtlStream, code: int, name: str, message: str) -> None:
        self.outcomes.append(MoveOutcome(m_id, code, name, message))
        log.info("robot server: MOVE_%d %s %s: %s", m_id, STATUS_CODES[code], name, message)
        if not stream.closed:
            self._status(stream, f"{MOVE_PREFIX}{m_id}", code, name, message)

    def _stream_state(self, now: float) -> None:
        """``CURRENT_POSITION`` (and joints) to every client (holding the lock)."""
        m = self._motion
        q = m.q(now) if m is not None else self.twin.joints()
        T = np.asarray(fk(self.twin.nominal, q), dtype=np.float64)
        t = time.time()
        joints = format_joints(q)
        wire: dict[int, bytes] = {}

        def build(v: int) -> bytes:  # joints first: with the pose, they are in
            if v not in wire:
                pose = encode_transform(CURRENT_POSITION, T, t, version=v)
                if self.stream_joints:
                    pose = encode_string(CURRENT_JOINTS, joints, t, version=v) + pose
                wire[v] = pose
            return wire[v]

        for client in self._server.clients:
            self._send(client, build)

    def _current_status(self, stream: IgtlStream) -> None:
        m = self._motion
        owner = "" if self._owner is None else f"; controlled by {self._owner.name}"
        if m is not None:
            self._status(
                stream,
                CURRENT_STATUS,
                STATUS_BUSY,
                "MOVING",
                f"moving to TGT_{m.id}{owner}",
                subcode=m.id,
            )
            return
        last = self.outcomes[-1] if self.outcomes else None
        text = "at rest"
        if last is not None:
            text += f"; last move {last.id}: {last.error_name or STATUS_CODES[last.code]}"
        if self._note:
            text += f"; {self._note}"
        text += owner
        self._status(
            stream, CURRENT_STATUS, STATUS_OK, "IDLE", text, subcode=0 if last is None else last.id
        )

    # ---------------------------------------------------------------- motion

    def _settle(self, m: _Motion) -> None:
        """The move ``m`` reached its end: the twin moves there (holding the lock)."""
        self._motion = None
        try:
            self.twin.move(m.T_cmd)
        except (Unreachable, InputError) as exc:  # cannot happen: checked before moving
            self._stream_state(time.monotonic())
            self._final(m.id, m.client, STATUS_HARDWARE, "CONTROLLER", f"controller failed: {exc}")
            return
        self._stream_state(time.monotonic())
        if m.fault is not None and m.fault.kind == "no_status":
            log.info("robot server: MOVE_%d settled, final status withheld (fault)", m.id)
            return
        D = tf.compose(tf.inverse(m.T_cmd), self.twin.pose())
        err_mm = float(tf.translation_norm(D))
        err_deg = float(tf.rotation_angle_deg(D))
        text = f"settled {err_mm:.2g} mm / {err_deg:.2g} deg from TGT_{m.id}"
        if err_mm <= self.settle_tol_mm and err_deg <= self.settle_tol_deg:
            self._final(m.id, m.client, STATUS_OK, "", text)
        else:
            self._final(
                m.id,
                m.client,
                STATUS_STOPPED,
                "OUT_OF_TOLERANCE",
                f"{text}, beyond the settle tolerance {self.settle_tol_mm:g} mm / "
                f"{self.settle_tol_deg:g} deg",
            )

    def _halt(self, now: float) -> None:
        """Stop the move in progress where the arm is now (holding the lock)."""
        m = self._motion
        if m is None:
            return
        self._motion = None
        q = m.q(now)
        if m.s(now) > 0.0:
            with contextlib.suppress(Unreachable):  # stays at the start if even that fails
                self.twin.move(fk(self.twin.nominal, q))
        self._stream_state(now)

    # ---------------------------------------------------------------- the background thread

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_frame = time.monotonic()
        while not self._stop.is_set():
            die = False
            with self._lock:
                now = time.monotonic()
                die = self._advance(now)
                if not die:
                    self._check_owner(now)
                    self._greet()
                    if now >= next_frame:
                        if self._streaming:
                            self._stream_state(now)
                        next_frame = max(next_frame + period, now + 0.2 * period)
                    wake = next_frame
                    if self._owner is not None and self.client_timeout_s is not None:
                        heard = self._last_rx.get(self._owner, now)
                        wake = min(wake, heard + self.client_timeout_s + 1e-3)
                    m = self._motion
                    if m is not None:
                        end = m.t_start + m.duration_s
                        if m.fault is not None and m.fault.kind in ("die_mid_move", "error_status"):
                            end = m.t_start + 0.5 * m.duration_s
                        wake = min(wake, end)
            if die:
                log.info("robot server %d: dying mid-move (injected fault)", self.port)
                self._server.close()
                return
            self._wake.wait(max(0.0, wake - time.monotonic()))
            self._wake.clear()

    def _advance(self, now: float) -> bool:
        """Move the motion on; True when the server is to die now (holding the lock)."""
        m = self._motion
        if m is None:
            return False
        f = m.fault
        half = m.t_start + 0.5 * m.duration_s
        if f is not None and f.kind == "die_mid_move" and now >= half:
            self._dead = True
            return True
        if f is not None and f.kind == "error_status" and f.mid_move and now >= half:
            self._halt(now)
            self._final(m.id, m.client, f.code, f.error_name, f.message)
            return False
        if m.client.closed or m.client not in self._server.clients:
            self._halt(now)
            self._note = f"move {m.id} was stopped because its client disconnected"
            self.outcomes.append(MoveOutcome(m.id, STATUS_STOPPED, "CLIENT_LOST", self._note))
            log.warning("robot server: %s", self._note)
            return False
        silent = now - self._last_rx.get(m.client, m.t_start)
        if self.client_timeout_s is not None and silent > self.client_timeout_s:
            self._halt(now)
            self._note = f"move {m.id} was stopped because its client was silent for {silent:.1f} s"
            self._final(m.id, m.client, STATUS_TIME_OUT, "CLIENT_SILENT", self._note)
            return False
        if now >= m.t_start + m.duration_s:
            self._settle(m)
        return False

    def _greet(self) -> None:
        """Send ``CURRENT_STATUS`` to clients that just connected (holding the lock)."""
        clients = set(self._server.clients)
        for gone in [s for s in self._greeted if s not in clients]:
            self._greeted.discard(gone)
            self._last_id.pop(gone, None)
            self._last_rx.pop(gone, None)
        for client in clients - self._greeted:
            self._greeted.add(client)
            self._current_status(client)
            self._note = ""

    # ---------------------------------------------------------------- session ownership

    def _claim(self, stream: IgtlStream, how: str) -> None:
        """``stream`` controls the robot from now on (holding the lock)."""
        self._owner = stream
        self._last_rx[stream] = time.monotonic()
        log.info("robot server: %s controls the robot (%s)", stream.name, how)

    def _release(self, why: str) -> None:
        """End the claim, stopping the arm first if it is moving (holding the lock)."""
        owner = self._owner
        if owner is None:
            return
        m = self._motion
        stopped = ""
        if m is not None:
            self._halt(time.monotonic())
            stopped = f"; move {m.id} stopped"
            self._final(
                m.id, m.client, STATUS_STOPPED, "STOPPED", f"stopped before TGT_{m.id}: {why}"
            )
        self._owner = None
        log.warning("robot server: %s no longer controls the robot: %s%s", owner.name, why, stopped)

    def _check_owner(self, now: float) -> None:
        """End the claim of a client that is gone or silent (holding the lock)."""
        owner = self._owner
        if owner is None:
            return
        if owner.closed or owner not in self._server.clients:
            self._release("its client disconnected")
            return
        if self.client_timeout_s is None:
            return
        silent = now - self._last_rx.get(owner, now)
        if silent > self.client_timeout_s:
            why = (
                f"silent for {silent:.1f} s (client_timeout_s {self.client_timeout_s:g} s); "
                f"a controlling client must send at least a GET_STATUS every "
                f"{self.client_timeout_s:g} s"
            )
            self._release(why)
            self._status(
                owner, SESSION, STATUS_TIME_OUT, "CLIENT_SILENT", f"control released: {why}"
            )

    def _denied(self, stream: IgtlStream, device: str, what: str) -> str | None:
        """Why ``stream`` may not send ``device`` (another client controls the robot), logged
        and recorded, or ``None`` when it may (holding the lock)."""
        owner = self._owner
        if owner is None or owner is stream:
            return None
        self.refused_count += 1
        self.refusals.append(Refusal(stream.name, device, what, owner.name, time.monotonic()))
        log.warning(
            "robot server: refused %s %s from %s: the robot is controlled by %s",
            device,
            what,
            stream.name,
            owner.name,
        )
        return f"the robot is controlled by {owner.name}"

    def _on_session(self, stream: IgtlStream, text: str) -> None:
        word = text.strip().upper()
        if word not in (CLAIM, RELEASE):
            self._status(
                stream,
                SESSION,
                STATUS_ILLEGAL,
                "UNKNOWN_COMMAND",
                f"unknown session command {text[:40]!r}; expected {CLAIM} or {RELEASE}",
            )
            return
        if word == RELEASE and self._owner is None:
            self._status(stream, SESSION, STATUS_OK, "RELEASED", "the robot is not controlled")
            return
        why = self._denied(stream, SESSION, word)
        if why is not None:
            self._status(stream, SESSION, STATUS_ACCESS_DENIED, ACCESS_DENIED, why)
            return
        if word == CLAIM:
            if self._owner is None:
                self._claim(stream, f"{SESSION} {CLAIM}")
            self._status(
                stream, SESSION, STATUS_OK, "CONTROLLING", f"controlled by {stream.name} (you)"
            )
            return
        self._release(f"released by its client ({SESSION} {RELEASE})")
        self._status(stream, SESSION, STATUS_OK, "RELEASED", "the robot is not controlled")

    # ---------------------------------------------------------------- messages from clients

    def _on_message(self, stream: IgtlStream, msg: Message) -> None:
        with self._lock:
            if self._dead:
                return
            self._last_rx[stream] = time.monotonic()
            dev, content = msg.device, msg.content
            if isinstance(content, Transform) and dev.startswith(TARGET_PREFIX):
                self._on_target(stream, dev, content)
            elif isinstance(content, Text) and dev.startswith(COMMAND_PREFIX):
                self._on_command(stream, dev, content.text)
            elif isinstance(content, Text) and dev == SESSION:
                self._on_session(stream, content.text)
            elif isinstance(content, Request) and msg.type == "GET_STATUS":
                self._current_status(stream)
            else:
                log.debug("robot server: ignoring %s %r from %s", msg.type, dev, stream.name)

    def _check_id(self, stream: IgtlStream, dev: str, prefix: str) -> int | None:
        """The id of ``dev``, or None (logged: such a message is ignored) when it has none."""
        i = parse_id(dev, prefix)
        if i is None:
            log.warning(
                "robot server: ignoring %r from %s: expected %s<positive integer>",
                dev,
                stream.name,
                prefix,
            )
            return None
        return i

    def _on_target(self, stream: IgtlStream, dev: str, content: Transform) -> None:
        i = self._check_id(stream, dev, TARGET_PREFIX)
        if i is None:
            return
        watcher = self._owner is not None and self._owner is not stream
        fault = self._faults.popleft() if self._faults and not watcher else None
        if fault is not None and fault.kind == "no_ack":
            log.info("robot server: dropping %s unanswered (fault)", dev)
            return
        self._send(
            stream, lambda v: encode_string(f"{ACK_PREFIX}{i}", "MOVE", time.time(), version=v)
        )
        last = self._last_id.get(stream, 0)
        if i <= last:
            self._final(
                i,
                stream,
                STATUS_ILLEGAL,
                "BAD_ID",
                f"id {i} is not above the last id {last} of this connection",
            )
            return
        self._last_id[stream] = i
        denied = self._denied(stream, dev, "MOVE")
        if denied is not None:  # before BUSY: a watcher is told it may not, not to wait
            self._final(
                i, stream, STATUS_ACCESS_DENIED, ACCESS_DENIED, f"refused, not moved: {denied}"
            )
            return
        if self._motion is not None:
            self._final(
                i,
                stream,
                STATUS_BUSY,
                "BUSY",
                f"refused: moving to TGT_{self._motion.id}; one move at a time",
            )
            return
        T = content.matrix
        if not content.finite or float(tf.rigidity_error(T)) > TARGET_RIGID_ATOL:
            self._final(
                i,
                stream,
                STATUS_ILLEGAL,
                "BAD_TARGET",
                f"refused: TGT_{i} is not a rigid transform within {TARGET_RIGID_ATOL:g}",
            )
            return
        T = tf.orthonormalize(T)
        if fault is not None and fault.kind == "error_status" and not fault.mid_move:
            self._final(i, stream, fault.code, fault.error_name, fault.message)
            return
        o = self.twin.ik_options
        q0 = self.twin.joints()
        try:
            q1 = ik(
                self.twin.nominal, T, q0, tol_mm=o.tol_mm, tol_rad=o.tol_rad, max_steps=o.max_steps
            )
        except Unreachable as exc:
            self._final(i, stream, STATUS_NOT_FOUND, "UNREACHABLE", f"refused, not moved: {exc}")
            return
        if self._owner is None:
            self._claim(stream, f"its {dev} started a move")
        self._motion = _Motion(
            i,
            stream,
            q0,
            np.asarray(q1, dtype=np.float64),
            T,
            time.monotonic(),
            self.move_duration_s,
            fault,
        )
        self._wake.set()

    def _on_command(self, stream: IgtlStream, dev: str, text: str) -> None:
        i = self._check_id(stream, dev, COMMAND_PREFIX)
        if i is None:
            return
        word = text.strip().upper()
        self._send(
            stream, lambda v: encode_string(f"{ACK_PREFIX}{i}", word or "?", time.time(), version=v)
        )
        last = self._last_id.get(stream, 0)
        if i <= last:
            self._status(
                stream,
                dev,
                STATUS_ILLEGAL,
                "BAD_ID",
                f"id {i} is not above the last id {last} of this connection",
            )
            return
        self._last_id[stream] = i
        if word != "STOP":  # STOP is honoured from anyone: it cannot move the arm
            denied = self._denied(stream, dev, word or "?")
            if denied is not None:
                self._status(stream, dev, STATUS_ACCESS_DENIED, ACCESS_DENIED, denied)
                return
            self._status(
                stream,
                dev,
                STATUS_ILLEGAL,
                "UNKNOWN_COMMAND",
                f"unknown command {text[:40]!r}; expected STOP",
            )
            return
        m = self._motion
        if m is not None:
            if m.client is not stream:
                log.warning(
                    "robot server: %s STOP from %s (not in control) stops move %d of %s",
                    dev,
                    stream.name,
                    m.id,
                    m.client.name,
                )
            self._halt(time.monotonic())
            by = dev if m.client is stream else f"{dev} of {stream.name}"
            self._final(
                m.id,
                m.client,
                STATUS_STOPPED,
                "STOPPED",
                f"stopped by {by} before reaching TGT_{m.id}",
            )
        self._status(
            stream,
            dev,
            STATUS_OK,
            "STOPPED" if m is not None else "IDLE",
            "at rest" + (f"; move {m.id} stopped" if m is not None else ""),
        )

    # ---------------------------------------------------------------- lifetime

    def close(self) -> None:
        """Stop streaming and listening, close every client (idempotent, within ~1 s)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake.set()
        if self._thread is not threading.current_thread():
            self._thread.join(1.0)
        self._server.close()

    def __enter__(self) -> RobotServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"RobotServer({self.host!r}, {self.port}, {'moving' if self.moving else 'idle'})"
