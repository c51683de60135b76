"""Blocking OpenIGTLink message streams over TCP, every wait bounded.

:class:`IgtlStream` reads whole, checked messages (:func:`trackloop.hardware.igtl.decode_header`
on the 58 header bytes as soon as they are in, so an oversized body is refused before it is read;
:func:`~trackloop.hardware.igtl.decode_body` on the body) and sends bytes with a deadline.
:func:`connect` opens one as a client (to PLUS Server or Slicer); :class:`IgtlServer` accepts
clients (Slicer and trackloop may both connect, 32 by default), queues what it sends to each on
a bounded queue drained by that client's own thread (a client that stops reading is dropped,
never waited for) and hands what they send to a callback.

Deadlines
---------
``read_message(timeout_s)`` never waits longer than ``timeout_s`` (bytes already there are
still taken in): it returns the next message, or ``None`` when none has come in full by then.
Bytes of a message that has begun to arrive are kept for the next call, but a message must
arrive whole within ``message_timeout_s`` (1 s by default) of its first byte: past that (a slow
drip, a stalled peer) the call raises :class:`~trackloop.hardware.igtl.IgtlError` ``stalled``.
End of stream raises :class:`~trackloop.hardware.igtl.ConnectionClosed` (``mid_message`` tells
whether a message was cut).

After an error
--------------
Every error of a read leaves the stream failed: a bad header loses the framing, and a peer that
sends a bad CRC or a malformed message is not to be trusted for the next pose either. Later reads
raise ``failed`` naming the first error; close the stream and reconnect. A send that timed out
after part of a message was written fails the sending side the same way (a send that wrote
nothing does not).

The library installs no signal handlers, starts only daemon threads, and logs through
:mod:`logging` (logger ``trackloop.hardware.transport``); it never prints.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import math
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from trackloop.errors import InputError
from trackloop.hardware.igtl import (
    DEFAULT_MAX_BODY_SIZE,
    HEADER_SIZE,
    ConnectionClosed,
    Header,
    IgtlError,
    Message,
    decode_body,
    decode_header,
    encode_status,
    encode_string,
)

__all__ = [
    "DEFAULT_MAX_CLIENTS",
    "DEFAULT_MESSAGE_TIMEOUT_S",
    "MAX_CLIENTS_CAP",
    "SERVER_FULL",
    "SERVER_FULL_CODE",
    "DroppedClient",
    "IgtlServer",
    "IgtlStream",
    "connect",
    "report_event",
]

log = logging.getLogger(__name__)

#: Largest body of a message skipped unread (CRC-checked, never held), bytes.
DEFAULT_MAX_SKIPPED_BODY_SIZE: Final[int] = 256 << 20
#: Time a message may take to arrive whole once its first byte is in, seconds.
DEFAULT_MESSAGE_TIMEOUT_S: Final[float] = 1.0
_RECV_SIZE = 65536
_SEND_FLAGS = getattr(socket, "MSG_NOSIGNAL", 0)


def report_event(
    logger: logging.Logger,
    on_event: Callable[[str, str], None] | None,
    what: str,
    message: str,
    name: str = "",
) -> None:
    """Log a link event (``name`` before it in the log line) and hand it to the link's
    ``on_event(what, message)`` callback (a session log, a live display); what the callback
    raises is logged, never propagated into the link."""
    logger.info("%s%s: %s", f"{name}: " if name else "", what, message)
    if on_event is None:
        return
    try:
        on_event(what, message)
    except Exception:
        logger.exception("on_event raised on %s", what)


def _wait(sock: socket.socket, write: bool, timeout_s: float) -> bool:
    """Whether ``sock`` became readable (``write`` false) or writable within ``timeout_s``."""
    fd = sock.fileno()
    if fd < 0:
        return True  # closed: let the recv / send that follows raise
    if hasattr(select, "poll"):
        poller = select.poll()
        poller.register(fd, select.POLLOUT if write else select.POLLIN)
        return bool(poller.poll(max(0, math.ceil(timeout_s * 1000))))
    r, w, _ = select.select([] if write else [fd], [fd] if write else [], [], max(0.0, timeout_s))
    return bool(r or w)


def _check_count(value: object, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise InputError(f"{name}: expected a whole number {lo}-{hi}, got {value!r}")
    return value


def _check_timeout(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
        raise InputError(f"{name}: expected a number of seconds >= 0, got {value!r}")
    if not math.isfinite(value):
        raise InputError(f"{name}: expected a finite number of seconds, got {value!r}")
    return float(value)


class IgtlStream:
    """OpenIGTLink messages over a connected TCP socket.

    Reading is for one thread at a time; :meth:`send` may be called from any thread.

    Reading costs time in proportion to the bytes, with no per-byte Python work: the CRC is the
    compiled one (:func:`~trackloop.hardware.igtl.body_crc`), a body that does not fit what is
    already buffered is received straight into its own buffer, and a message that
    :attr:`decode_if` turns down is not kept at all: its body goes through the CRC piece by
    piece as it arrives and is dropped, and :meth:`read_message` returns it with
    :class:`~trackloop.hardware.igtl.Skipped` content (its CRC checked, a mismatch refused as
    for any message).

    Parameters
    ----------
    sock : socket.socket
        A connected stream socket; the stream owns it from now on (sets it non-blocking, closes
        it in :meth:`close`).
    max_body_size : int
        Largest body accepted, bytes; a header announcing more is refused before the body is read.
    max_skipped_body_size : int
        Largest body of a message that :attr:`decode_if` turns down (default 256 MiB: a
        1024x768 RGB video frame from PLUS is 2.4 MB); it goes through the CRC and is never held.
    message_timeout_s : float
        Time a message may take to arrive whole once its first byte is in (see the module
        docstring).
    name : str, optional
        For messages and logs; the peer's address by default.

    Attributes
    ----------
    decode_if : callable (Header) -> bool, or None
        Which messages to decode, asked of each header as it comes in; the others are skipped
        as above. ``None`` (the default): every message is decoded. Set it after
        :func:`connect` (``stream.decode_if = lambda h: h.type == "TRANSFORM"``); it must not
        raise.
    """

    #: Size of the piece a skipped body is received in, bytes.
    _SKIP_CHUNK: Final[int] = 1 << 18

    def __init__(
        self,
        sock: socket.socket,
        max_body_size: int = DEFAULT_MAX_BODY_SIZE,
        message_timeout_s: float = DEFAULT_MESSAGE_TIMEOUT_S,
        name: str | None = None,
        max_skipped_body_size: int = DEFAULT_MAX_SKIPPED_BODY_SIZE,
    ) -> None:
        self._sock = sock
        self.max_body_size = max_body_size
        self.max_skipped_body_size = max_skipped_body_size
        self.message_timeout_s = _check_timeout(message_timeout_s, "message_timeout_s")
        if name is None:
            try:
                peer = sock.getpeername()
                name = f"{peer[0]}:{peer[1]}"
            except (OSError, IndexError, TypeError):
                name = "igtl stream"
        self.name = name
        sock.setblocking(False)
        # Received bytes not taken yet are _buf[_pos:_end]; the buffer is never resized. While a
        # body is in, it holds nothing (the body goes to _body, or through the CRC).
        self._buf = bytearray(_RECV_SIZE)
        self._pos = 0
        self._end = 0
        self._header: Header | None = None  # of the message being read
        self._body: bytearray | None = None  # its body, when decoded and not all buffered
        self._got = 0  # bytes of that body in
        self._skipping = False  # whether that body is being skipped
        self._crc = 0  # running CRC of the skipped body
        self._scratch: bytearray | None = None  # receives skipped bodies (allocated once)
        self._started: float | None = None  # monotonic time the current message's first byte came
        self.decode_if: Callable[[Header], bool] | None = None
        self._last_recv = 0.0
        self._failed: IgtlError | None = None
        self._send_failed: IgtlError | None = None
        self._closed = False
        self._read_lock = threading.Lock()
        self._send_lock = threading.Lock()
        #: Header version of the last message received (``None`` before the first). PLUS answers
        #: a client in version 2 only once the client has sent a version 2 message.
        self.remote_version: int | None = None

    def __repr__(self) -> str:
        state = "closed" if self._closed else "failed" if self._failed else "open"
        return f"IgtlStream({self.name!r}, {state})"

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called."""
        return self._closed

    @property
    def failed(self) -> IgtlError | None:
        """The error that made reading impossible, or ``None``."""
        return self._failed

    def _fail(self, err: IgtlError) -> IgtlError:
        self._failed = err
        return err

    def read_message(self, timeout_s: float) -> Message | None:
        """The next whole, checked message, or ``None`` if none has come in full within
        ``timeout_s``.

        Parameters
        ----------
        timeout_s : float
            Longest wait, seconds (0: only what has already arrived).

        Returns
        -------
        Message or None

        Raises
        ------
        ConnectionClosed
            The peer closed or reset the connection.
        IgtlError
            A malformed message (see :func:`~trackloop.hardware.igtl.decode`), ``stalled`` (a
            message not whole within ``message_timeout_s`` of its first byte) or ``failed`` (an
            earlier error). The stream stays failed.
        """
        timeout = _check_timeout(timeout_s, "timeout_s")
        deadline = time.monotonic() + timeout
        if not self._read_lock.acquire(timeout=timeout):
            return None  # another thread was reading all along
        try:
            return self._read(deadline)
        finally:
            self._read_lock.release()

    def _read(self, deadline: float) -> Message | None:
        if self._failed is not None:
            raise IgtlError(
                "failed",
                f"{self.name}: stream unusable since an earlier error: {self._failed}",
            )
        if self._closed:
            raise self._fail(ConnectionClosed(f"{self.name}: stream was closed locally"))
        look = True  # look at the socket at least once, and again after each read that got data
        while True:
            msg = self._parse()
            if msg is not None:
                return msg
            now = time.monotonic()
            if self._started is not None:
                stall = self._started + self.message_timeout_s
                if now >= stall:
                    raise self._fail(
                        IgtlError(
                            "stalled",
                            f"{self.name}: message not whole {self.message_timeout_s:g} s "
                            f"after its first byte ({self._progress()}); expected it within "
                            f"message_timeout_s",
                        )
                    )
                until = min(deadline, stall)
            else:
                until = deadline
            if now >= deadline and not look:
                return None
            look = False
            if not _wait(self._sock, False, until - now):
                continue
            try:
                received = self._receive()
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:
                raise self._fail(
                    ConnectionClosed(
                        f"{self.name}: connection lost ({exc.strerror or exc}) {self._where()}",
                        mid_message=self._started is not None,
                    )
                ) from None
            if not received:
                raise self._fail(
                    ConnectionClosed(
                        f"{self.name}: peer closed the connection {self._where()}",
                        mid_message=self._started is not None,
                    )
                )
            look = True
            self._last_recv = time.monotonic()
            if self._started is None:
                self._started = self._last_recv

    def _receive(self) -> int:
        """One ``recv`` straight to where the bytes go: the body being decoded, the CRC of the
        body being skipped (at most to the body's end), else the buffer. Bytes received (0: the
        peer closed)."""
        header = self._header
        if header is not None and self._pos == self._end:
            if self._body is not None:
                with memoryview(self._body) as view:
                    n = self._sock.recv_into(view[self._got :])
                self._got += n
                return n
            if self._skipping:
                from trackloop.hardware.igtl import body_crc

                if self._scratch is None:
                    self._scratch = bytearray(self._SKIP_CHUNK)
                left = header.body_size - self._got
                with memoryview(self._scratch) as view:
                    n = self._sock.recv_into(view, min(left, len(view)))
                    self._crc = body_crc(view[:n], self._crc)
                self._got += n
                return n
        if self._pos:  # keep what is left (part of a header) at the front
            rest = self._end - self._pos
            self._buf[:rest] = self._buf[self._pos : self._end]
            self._pos, self._end = 0, rest
        with memoryview(self._buf) as view:
            n = self._sock.recv_into(view[self._end :])
        self._end += n
        return n

    def _progress(self) -> str:
        h = self._header
        if h is None:
            return f"{self._end - self._pos} of the {HEADER_SIZE} header bytes in"
        total = HEADER_SIZE + h.body_size
        return f"{HEADER_SIZE + self._got} of {total} bytes of a {h.type} {h.device!r} in"

    def _where(self) -> str:
        if self._started is None:
            return "between messages"
        return f"in the middle of a message ({self._progress()})"

    def _parse(self) -> Message | None:
        """The next message if the bytes in complete it, taking the buffered bytes it needs."""
        buf = self._buf
        header = self._header
        if header is None:
            pos = self._pos
            have = self._end - pos
            if have >= 2 and int.from_bytes(buf[pos : pos + 2], "big") not in (1, 2):
                try:  # refuse a non-OpenIGTLink peer at once, with the header's own message
                    raw = bytes(buf[pos : pos + 2]).ljust(HEADER_SIZE, b"\0")
                    decode_header(raw, self.max_body_size)
                except IgtlError as exc:
                    raise self._fail(IgtlError(exc.reason, f"{self.name}: {exc}")) from None
            if have < HEADER_SIZE:
                return None
            limit = self.max_body_size
            if self.decode_if is not None:  # a skipped body is never held: a larger limit
                limit = max(limit, self.max_skipped_body_size)
            try:
                header = decode_header(bytes(buf[pos : pos + HEADER_SIZE]), limit)
            except IgtlError as exc:
                raise self._fail(IgtlError(exc.reason, f"{self.name}: {exc}")) from None
            skipping = self.decode_if is not None and not self.decode_if(header)
            if not skipping and header.body_size > self.max_body_size:
                try:  # the message of the limit of decoded bodies
                    decode_header(bytes(buf[pos : pos + HEADER_SIZE]), self.max_body_size)
                except IgtlError as exc:
                    raise self._fail(IgtlError(exc.reason, f"{self.name}: {exc}")) from None
            pos += HEADER_SIZE
            self._pos = pos
            self._header = header
            self._got = 0
            self._crc = 0
            self._skipping = skipping
            size = header.body_size
            if not self._skipping:
                if self._end - pos >= size:  # all in already: one copy, decoded now
                    with memoryview(buf) as view:
                        body = bytes(view[pos : pos + size])
                    self._pos = pos + size
                    return self._finish(header, body)
                self._body = bytearray(size)
        take = min(header.body_size - self._got, self._end - self._pos)
        if take:
            with memoryview(buf) as view:
                piece = view[self._pos : self._pos + take]
                if self._skipping:
                    from trackloop.hardware.igtl import body_crc

                    self._crc = body_crc(piece, self._crc)
                else:
                    assert self._body is not None
                    self._body[self._got : self._got + take] = piece
                piece.release()
            self._pos += take
            self._got += take
        if self._got < header.body_size:
            return None
        return self._finish(header, self._body)

    def _finish(self, header: Header, body: bytes | bytearray | None) -> Message:
        """The message whose body is all in (``body``; ``None`` when skipped), checked."""
        from trackloop.hardware.igtl import skipped_message

        skipped = self._skipping
        self._header = None
        self._body = None
        self._skipping = False
        self._started = self._last_recv if self._pos < self._end else None
        try:
            if skipped:
                msg = skipped_message(header, self._crc)
            else:
                assert body is not None
                msg = decode_body(header, body)
        except IgtlError as exc:
            raise self._fail(IgtlError(exc.reason, f"{self.name}: {exc}")) from None
        self.remote_version = header.version
        return msg

    def send(self, data: bytes, timeout_s: float = 1.0) -> None:
        """Send ``data`` (one or more encoded messages) whole within ``timeout_s``.

        Raises
        ------
        ConnectionClosed
            The peer closed or reset the connection.
        IgtlError
            ``send_timeout`` if the peer did not take the bytes in time (the sending side is
            failed if part of them was written), ``failed`` after such a partial send.
        """
        timeout = _check_timeout(timeout_s, "timeout_s")
        view = memoryview(bytes(data))
        deadline = time.monotonic() + timeout
        if not self._send_lock.acquire(timeout=timeout):
            raise IgtlError(
                "send_timeout",
                f"{self.name}: another thread kept sending for {timeout:g} s, nothing sent",
            )
        try:
            self._send(view, timeout, deadline)
        finally:
            self._send_lock.release()

    def _send(self, view: memoryview, timeout: float, deadline: float) -> None:
        if self._send_failed is not None:
            raise IgtlError(
                "failed",
                f"{self.name}: cannot send since an earlier error: {self._send_failed}",
            )
        if self._closed:
            raise ConnectionClosed(f"{self.name}: stream was closed locally")
        sent = 0
        while sent < len(view):
            try:
                sent += self._sock.send(view[sent:], _SEND_FLAGS)
                continue
            except (BlockingIOError, InterruptedError):
                pass
            except OSError as exc:
                self._send_failed = ConnectionClosed(
                    f"{self.name}: connection lost while sending ({exc.strerror or exc}), "
                    f"{sent} of {len(view)} bytes sent"
                )
                raise self._send_failed from None
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not _wait(self._sock, True, remaining):
                err = IgtlError(
                    "send_timeout",
                    f"{self.name}: peer took {sent} of {len(view)} bytes in {timeout:g} s, "
                    f"expected all (is it reading?)",
                )
                if sent:
                    self._send_failed = err
                raise err

    def close(self) -> None:
        """Close the socket (idempotent); a read in another thread ends within its timeout."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        self._sock.close()

    def __enter__(self) -> IgtlStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def connect(
    host: str,
    port: int,
    timeout_s: float = 2.0,
    max_body_size: int = DEFAULT_MAX_BODY_SIZE,
    message_timeout_s: float = DEFAULT_MESSAGE_TIMEOUT_S,
) -> IgtlStream:
    """Connect to an OpenIGTLink server (PLUS Server, Slicer) as a client.

    Parameters
    ----------
    host : str
        Server address.
    port : int
        Server port (PLUS's default is 18944).
    timeout_s : float
        Longest wait for the connection, seconds.
    max_body_size, message_timeout_s
        As in :class:`IgtlStream`.

    Returns
    -------
    IgtlStream

    Raises
    ------
    IgtlError
        ``connect`` if no connection was made within ``timeout_s``, saying why.
    """
    timeout = _check_timeout(timeout_s, "timeout_s")
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except OSError as exc:
        raise IgtlError(
            "connect", f"cannot connect to {host}:{port} within {timeout:g} s: {exc}"
        ) from None
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return IgtlStream(sock, max_body_size, message_timeout_s, name=f"{host}:{port}")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


MessageCallback = Callable[[IgtlStream, Message], None]

#: Clients an :class:`IgtlServer` serves at once unless told otherwise, and the most it allows.
DEFAULT_MAX_CLIENTS: Final[int] = 32
MAX_CLIENTS_CAP: Final[int] = 1024
#: Bytes a client may have waiting in its send queue; one more message and it is dropped.
DEFAULT_SEND_QUEUE_BYTES: Final[int] = 64 * 1024
#: The kernel send buffer asked for each client's socket (``SO_SNDBUF``), bytes. Left to the
#: kernel, a loopback socket takes megabytes: a client that stopped reading would be found only
#: after half a minute of a pose stream, every pose it later reads seconds old.
DEFAULT_SEND_BUFFER_BYTES: Final[int] = 64 * 1024
#: Longest a client's writer waits for the client to take bytes before dropping it, seconds.
DEFAULT_SEND_TIMEOUT_S: Final[float] = 2.0
#: What a connection beyond ``max_clients`` is sent before it is closed: a STATUS of this device
#: name, code and error name (11: not enough resource), and a STRING of the same device name.
SERVER_DEVICE: Final[str] = "SERVER"
SERVER_FULL_CODE: Final[int] = 11
SERVER_FULL: Final[str] = "SERVER_FULL"
_REFUSED_LINGER_S = 0.5  # a refused connection is kept this long for its client to read why
_MAX_REFUSED_PENDING = 64
_WRITE_CHUNK = 64 * 1024  # a writer joins queued messages into sends of about this size


class _Outbox:
    """One client's bounded send queue, drained by its own daemon writer thread.

    :meth:`put` only appends (it never touches the socket); a put that would take the queue past
    ``limit_bytes`` drops the client instead, as does a send the client does not take within
    ``send_timeout_s``. ``on_drop(stream, why)`` is told (once) and closes the stream.
    """

    def __init__(
        self,
        stream: IgtlStream,
        limit_bytes: int,
        send_timeout_s: float,
        poll_s: float,
        on_drop: Callable[[IgtlStream, str], None],
        thread_name: str,
    ) -> None:
        self.stream = stream
        self._limit = limit_bytes
        self._timeout = send_timeout_s
        self._poll_s = poll_s
        self._on_drop = on_drop
        self._cond = threading.Condition(threading.Lock())
        self._items: deque[bytes] = deque()
        self._bytes = 0
        self._closed = False
        self.thread = threading.Thread(target=self._run, name=thread_name, daemon=True)

    @property
    def pending_bytes(self) -> int:
        """Bytes queued and not yet handed to the socket."""
        with self._cond:
            return self._bytes

    def put(self, data: bytes) -> bool:
        """Queue ``data``; False if the client is gone or was dropped (now, for overflowing)."""
        with self._cond:
            if self._closed:
                return False
            pending = self._bytes
            if not (pending and pending + len(data) > self._limit):
                self._items.append(data)
                self._bytes += len(data)
                self._cond.notify()
                return True
        self._drop(
            f"send queue full ({pending} bytes waiting, limit {self._limit}, "
            f"{len(data)} more): it stopped reading"
        )
        return False

    def close(self) -> None:
        """Discard what is queued and end the writer (within ``poll_s``, or its send)."""
        with self._cond:
            self._closed = True
            self._items.clear()
            self._bytes = 0
            self._cond.notify_all()

    def _drop(self, why: str) -> None:
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._items.clear()
            self._bytes = 0
            self._cond.notify_all()
        self._on_drop(self.stream, why)

    def _take(self) -> bytes | None:
        """The next chunk to send, or None once closed (bounded waits)."""
        with self._cond:
            while not self._items:
                if self._closed:
                    return None
                self._cond.wait(self._poll_s)
            if self._closed:
                return None
            parts = [self._items.popleft()]
            size = len(parts[0])
            while self._items and size + len(self._items[0]) <= _WRITE_CHUNK:
                parts.append(self._items.popleft())
                size += len(parts[-1])
            self._bytes -= size
        return parts[0] if len(parts) == 1 else b"".join(parts)

    def _run(self) -> None:
        while (chunk := self._take()) is not None:
            try:
                self.stream.send(chunk, self._timeout)
            except ConnectionClosed as exc:
                # gone: the reader sees the end of the stream and says so; only stop writing
                log.debug("%s: stopped sending: %s", self.stream.name, exc)
                self.close()
                return
            except IgtlError as exc:
                self._drop(str(exc).removeprefix(f"{self.stream.name}: "))
                return


@dataclass(frozen=True)
class DroppedClient:
    """A client an :class:`IgtlServer` dropped because it did not take what it was sent.

    Attributes
    ----------
    name : str
        Its address, ``host:port``.
    reason : str
        Why (the queue overflowed, or a send timed out).
    t_monotonic : float
        When, :func:`time.monotonic` seconds.
    """

    name: str
    reason: str
    t_monotonic: float


class _Client:
    __slots__ = ("outbox", "reader")

    def __init__(self, reader: threading.Thread, outbox: _Outbox) -> None:
        self.reader = reader
        self.outbox = outbox


class IgtlServer:
    """A small OpenIGTLink server: accepts clients in a background thread, sends to them through
    per-client queues, hands what they send to a callback.

    Each client has a reader thread (messages to ``on_message``) and a writer thread draining a
    send queue of at most ``send_queue_bytes``: :meth:`send` and :meth:`broadcast` only queue,
    so a client that stops reading never delays the others. A client whose queue would overflow,
    or that takes nothing for ``send_timeout_s``, is dropped and logged (:attr:`dropped`).
    A connection beyond ``max_clients`` is sent ``STATUS SERVER`` (code 11, error name
    ``SERVER_FULL``) and ``STRING SERVER`` ("server full: ...") and closed; it is logged and
    counted in :attr:`refused`.

    Listens on creation; stop it with :meth:`close` (or ``with``), which ends its threads
    within a second. Every thread is a daemon and every wait in them is bounded by ``poll_s``
    or ``send_timeout_s``.

    Parameters
    ----------
    host : str
        Address to listen on; loopback (``127.0.0.1``, ``::1``, ``localhost``) unless
        ``allow_remote``.
    port : int
        Port; 0 picks a free one (see :attr:`port`).
    allow_remote : bool
        Required to listen on anything but loopback: a tracker server on a network is reachable
        by every machine on it.
    on_message : callable (IgtlStream, Message) -> None, optional
        Called from the client's reader thread for each message a client sends; what it raises is
        logged, not propagated. Without it, received messages are dropped.
    max_clients : int
        Clients served at once, 1 to :data:`MAX_CLIENTS_CAP` (default 32); further ones are
        told the server is full and closed.
    max_body_size, message_timeout_s
        As in :class:`IgtlStream`, for every client.
    poll_s : float
        Granularity of the threads' waits, seconds (how soon they see :meth:`close`).
    send_queue_bytes : int
        Bytes a client may have queued (default 64 KiB); a message that does not fit drops it.
        A single message larger than this is still sent when the queue is empty.
    send_buffer_bytes : int or None
        ``SO_SNDBUF`` of each client socket (default 64 KiB); ``None`` leaves the kernel's.
    send_timeout_s : float
        A client that takes no bytes of a send for this long is dropped (default 2 s).

    Attributes
    ----------
    dropped : collections.deque of DroppedClient
        Clients dropped for not reading, oldest first (the last 1000).
    refused : int
        Connections refused because the server was full.

    Raises
    ------
    InputError
        A non-loopback ``host`` without ``allow_remote``, or a bad parameter.
    IgtlError
        ``connect`` if the address cannot be listened on.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        allow_remote: bool = False,
        on_message: MessageCallback | None = None,
        max_clients: int = DEFAULT_MAX_CLIENTS,
        max_body_size: int = DEFAULT_MAX_BODY_SIZE,
        message_timeout_s: float = DEFAULT_MESSAGE_TIMEOUT_S,
        poll_s: float = 0.05,
        send_queue_bytes: int = DEFAULT_SEND_QUEUE_BYTES,
        send_buffer_bytes: int | None = DEFAULT_SEND_BUFFER_BYTES,
        send_timeout_s: float = DEFAULT_SEND_TIMEOUT_S,
    ) -> None:
        if not isinstance(host, str):
            raise InputError(f"host: expected an address as a str, got {type(host).__name__}")
        if not allow_remote and not _is_loopback(host):
            raise InputError(
                f"host {host!r}: not a loopback address; listening on it exposes the tracker "
                f"stream to the network, pass allow_remote=True to mean it"
            )
        self._max_clients = _check_count(max_clients, "max_clients", 1, MAX_CLIENTS_CAP)
        self._queue_bytes = _check_count(send_queue_bytes, "send_queue_bytes", 1, 1 << 30)
        self._sndbuf = (
            None
            if send_buffer_bytes is None
            else _check_count(send_buffer_bytes, "send_buffer_bytes", 1024, 1 << 30)
        )
        self._send_timeout_s = _check_timeout(send_timeout_s, "send_timeout_s")
        if self._send_timeout_s <= 0:
            raise InputError(
                f"send_timeout_s: expected a number of seconds > 0, got {send_timeout_s!r}"
            )
        self._poll_s = _check_timeout(poll_s, "poll_s")
        self._message_timeout_s = _check_timeout(message_timeout_s, "message_timeout_s")
        self._max_body_size = max_body_size
        self._on_message = on_message
        bind_host = "127.0.0.1" if host == "localhost" else host
        family = socket.AF_INET6 if ":" in bind_host else socket.AF_INET
        try:
            self._lsock = socket.create_server((bind_host, port), family=family, backlog=128)
        except OSError as exc:
            raise IgtlError("connect", f"cannot listen on {host}:{port}: {exc}") from None
        self._lsock.setblocking(False)
        self.host = bind_host
        self.port: int = self._lsock.getsockname()[1]
        self.dropped: deque[DroppedClient] = deque(maxlen=1000)
        self.refused = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._clients: dict[IgtlStream, _Client] = {}
        self._changed = threading.Condition(self._lock)
        self._refusing: list[tuple[socket.socket, float]] = []  # accept thread only
        self._accept_thread = threading.Thread(
            target=self._accept_loop, name=f"igtl-accept-{self.port}", daemon=True
        )
        self._accept_thread.start()
        log.info("OpenIGTLink server listening on %s:%d", self.host, self.port)

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the server listens on."""
        return (self.host, self.port)

    @property
    def max_clients(self) -> int:
        """Clients served at once."""
        return self._max_clients

    @property
    def clients(self) -> list[IgtlStream]:
        """The clients connected now."""
        with self._lock:
            return list(self._clients)

    def pending_bytes(self, stream: IgtlStream) -> int:
        """Bytes queued for ``stream`` and not yet handed to its socket (0 for a non-client)."""
        with self._lock:
            c = self._clients.get(stream)
        return 0 if c is None else c.outbox.pending_bytes

    def wait_for_clients(self, n: int, timeout_s: float) -> bool:
        """Whether at least ``n`` clients are connected, waiting up to ``timeout_s`` for them."""
        deadline = time.monotonic() + _check_timeout(timeout_s, "timeout_s")
        with self._changed:
            while len(self._clients) < n:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._stop.is_set():
                    return False
                self._changed.wait(min(remaining, self._poll_s))
            return True

    def send(self, stream: IgtlStream, data: bytes) -> bool:
        """Queue ``data`` (encoded messages) for one client, after what is queued for it already;
        never waits on a socket.

        Returns
        -------
        bool
            False if ``stream`` is not a client now (gone, or dropped: also when this message
            overflowed its queue).
        """
        with self._lock:
            c = self._clients.get(stream)
        return c is not None and c.outbox.put(bytes(data))

    def broadcast(self, data: bytes) -> int:
        """Queue ``data`` (encoded messages) for every client; never waits on a socket.

        Returns
        -------
        int
            Number of clients it was queued for (a client whose queue it overflowed is dropped
            and not counted).
        """
        data = bytes(data)
        with self._lock:
            outboxes = [c.outbox for c in self._clients.values()]
        return sum(1 for box in outboxes if box.put(data))

    def _dropped(self, stream: IgtlStream, why: str) -> None:
        log.warning("dropping OpenIGTLink client: %s: %s", stream.name, why)
        self.dropped.append(DroppedClient(stream.name, why, time.monotonic()))
        stream.close()

    # ------------------------------------------------------------------ accepting

    def _accept_loop(self) -> None:
        try:
            while not self._stop.is_set():
                self._linger()
                try:
                    if not _wait(self._lsock, False, self._poll_s):
                        continue
                    conn, addr = self._lsock.accept()
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    if not self._stop.is_set():
                        log.exception(
                            "OpenIGTLink server %s:%d: accept failed", self.host, self.port
                        )
                    return
                self._admit(conn, f"{addr[0]}:{addr[1]}")
        finally:
            for conn, _ in self._refusing:
                conn.close()
            self._refusing.clear()

    def _admit(self, conn: socket.socket, name: str) -> None:
        with self._lock:
            n = len(self._clients)
        if self._stop.is_set():
            conn.close()
            return
        if n >= self._max_clients:
            self._refuse(conn, name, n)
            return
        try:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self._sndbuf is not None:
                conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self._sndbuf)
        except OSError as exc:  # reset before we got to it
            log.info("OpenIGTLink client %s gone on arrival: %s", name, exc)
            conn.close()
            return
        stream = IgtlStream(conn, self._max_body_size, self._message_timeout_s, name=name)
        outbox = _Outbox(
            stream,
            self._queue_bytes,
            self._send_timeout_s,
            self._poll_s,
            self._dropped,
            f"igtl-send-{self.port}-{name}",
        )
        reader = threading.Thread(
            target=self._client_loop,
            args=(stream, outbox),
            name=f"igtl-client-{self.port}-{name}",
            daemon=True,
        )
        with self._changed:  # started under the lock: close() joins only started threads
            self._clients[stream] = _Client(reader, outbox)
            outbox.thread.start()
            reader.start()
            self._changed.notify_all()
        log.info("OpenIGTLink client connected: %s", name)

    def _refuse(self, conn: socket.socket, name: str, n: int) -> None:
        """Tell a connection beyond ``max_clients`` why and close it (kept a moment, its input
        drained, so that it reads the message rather than a reset)."""
        self.refused += 1
        why = (
            f"server full: {n} clients connected (max_clients {self._max_clients}); "
            f"close one or try later"
        )
        log.warning("OpenIGTLink server %s:%d: refusing %s: %s", self.host, self.port, name, why)
        now = time.time()
        wire = encode_status(
            SERVER_DEVICE, SERVER_FULL_CODE, now, error_name=SERVER_FULL, message=why
        ) + encode_string(SERVER_DEVICE, why, now)
        try:
            conn.setblocking(False)
            conn.send(wire, _SEND_FLAGS)  # an empty send buffer takes it whole
            conn.shutdown(socket.SHUT_WR)
        except OSError:
            conn.close()
            return
        if len(self._refusing) >= _MAX_REFUSED_PENDING:
            conn.close()
            return
        self._refusing.append((conn, time.monotonic() + _REFUSED_LINGER_S))

    def _linger(self) -> None:
        """Drain refused connections; close each when its client closes or its time is up."""
        if not self._refusing:
            return
        now = time.monotonic()
        keep: list[tuple[socket.socket, float]] = []
        for conn, until in self._refusing:
            done = now >= until
            if not done:
                try:
                    done = not conn.recv(_RECV_SIZE)
                except (BlockingIOError, InterruptedError):
                    pass
                except OSError:
                    done = True
            if done:
                conn.close()
            else:
                keep.append((conn, until))
        self._refusing = keep

    # ------------------------------------------------------------------ reading

    def _client_loop(self, stream: IgtlStream, outbox: _Outbox) -> None:
        try:
            while not self._stop.is_set() and not stream.closed:
                try:
                    msg = stream.read_message(self._poll_s)
                except ConnectionClosed as exc:
                    if not self._stop.is_set() and not stream.closed:
                        log.info("OpenIGTLink client gone: %s", exc)
                    return
                except IgtlError as exc:
                    if not stream.closed:
                        log.warning("dropping OpenIGTLink client: %s", exc)
                    return
                if msg is None:
                    continue
                if self._on_message is None:
                    log.debug(
                        "%s: dropped %s %r (no on_message)", stream.name, msg.type, msg.device
                    )
                    continue
                try:
                    self._on_message(stream, msg)
                except Exception:
                    log.exception(
                        "%s: on_message raised on %s %r", stream.name, msg.type, msg.device
                    )
        finally:
            outbox.close()
            stream.close()
            with self._changed:
                self._clients.pop(stream, None)
                self._changed.notify_all()

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Stop listening, close every client, end the threads (within about a second)."""
        if self._stop.is_set():
            return
        self._stop.set()
        with contextlib.suppress(OSError):
            self._lsock.close()
        with self._lock:
            clients = dict(self._clients)
        for stream, c in clients.items():
            c.outbox.close()
            stream.close()
        threads = [self._accept_thread]
        for c in clients.values():
            threads += [c.reader, c.outbox.thread]
        deadline = time.monotonic() + 1.0
        for thread in threads:
            if thread is not threading.current_thread():
                thread.join(max(0.0, deadline - time.monotonic()))
        alive = [t.name for t in threads if t.is_alive()]
        if alive:
            log.warning("OpenIGTLink server: threads still running after close: %s", alive)

    def __enter__(self) -> IgtlServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
