"""Blocking OpenIGTLink message streams over TCP, every wait bounded.

:class:`IgtlStream` reads whole, checked messages (:func:`trackloop.hardware.igtl.decode_header`
on the 58 header bytes as soon as they are in, so an oversized body is refused before it is read;
:func:`~trackloop.hardware.igtl.decode_body` on the body) and sends bytes with a deadline.
:func:`connect` opens one as a client (to PLUS Server or Slicer); :class:`IgtlServer` accepts
clients (Slicer and trackloop may both connect), broadcasts to all of them and hands what they
send to a callback.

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
from collections.abc import Callable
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
)

__all__ = ["DEFAULT_MESSAGE_TIMEOUT_S", "IgtlServer", "IgtlStream", "connect", "report_event"]

log = logging.getLogger(__name__)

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


def _check_timeout(value: float, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
        raise InputError(f"{name}: expected a number of seconds >= 0, got {value!r}")
    if not math.isfinite(value):
        raise InputError(f"{name}: expected a finite number of seconds, got {value!r}")
    return float(value)


class IgtlStream:
    """OpenIGTLink messages over a connected TCP socket.

    Reading is for one thread at a time; :meth:`send` may be called from any thread.

    Parameters
    ----------
    sock : socket.socket
        A connected stream socket; the stream owns it from now on (sets it non-blocking, closes
        it in :meth:`close`).
    max_body_size : int
        Largest body accepted, bytes; a header announcing more is refused before the body is read.
    message_timeout_s : float
        Time a message may take to arrive whole once its first byte is in (see the module
        docstring).
    name : str, optional
        For messages and logs; the peer's address by default.
    """

    def __init__(
        self,
        sock: socket.socket,
        max_body_size: int = DEFAULT_MAX_BODY_SIZE,
        message_timeout_s: float = DEFAULT_MESSAGE_TIMEOUT_S,
        name: str | None = None,
    ) -> None:
        self._sock = sock
        self.max_body_size = max_body_size
        self.message_timeout_s = _check_timeout(message_timeout_s, "message_timeout_s")
        if name is None:
            try:
                peer = sock.getpeername()
                name = f"{peer[0]}:{peer[1]}"
            except (OSError, IndexError, TypeError):
                name = "igtl stream"
        self.name = name
        sock.setblocking(False)
        self._buf = bytearray()
        self._header: Header | None = None
        self._started: float | None = None  # monotonic time the current message's first byte came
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
                data = self._sock.recv(_RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:
                raise self._fail(
                    ConnectionClosed(
                        f"{self.name}: connection lost ({exc.strerror or exc}) {self._where()}",
                        mid_message=self._started is not None,
                    )
                ) from None
            if not data:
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
            self._buf += data

    def _progress(self) -> str:
        h = self._header
        if h is None:
            return f"{len(self._buf)} of the {HEADER_SIZE} header bytes in"
        total = HEADER_SIZE + h.body_size
        return f"{len(self._buf)} of {total} bytes of a {h.type} {h.device!r} in"

    def _where(self) -> str:
        if self._started is None:
            return "between messages"
        return f"in the middle of a message ({self._progress()})"

    def _parse(self) -> Message | None:
        buf = self._buf
        if self._header is None:
            if len(buf) >= 2 and int.from_bytes(buf[:2], "big") not in (1, 2):
                try:  # refuse a non-OpenIGTLink peer at once, with the header's own message
                    decode_header(bytes(buf[:2]).ljust(HEADER_SIZE, b"\0"), self.max_body_size)
                except IgtlError as exc:
                    raise self._fail(IgtlError(exc.reason, f"{self.name}: {exc}")) from None
            if len(buf) < HEADER_SIZE:
                return None
            try:
                self._header = decode_header(bytes(buf[:HEADER_SIZE]), self.max_body_size)
            except IgtlError as exc:
                raise self._fail(IgtlError(exc.reason, f"{self.name}: {exc}")) from None
        header = self._header
        end = HEADER_SIZE + header.body_size
        if len(buf) < end:
            return None
        body = bytes(buf[HEADER_SIZE:end])
        del buf[:end]
        self._header = None
        self._started = self._last_recv if buf else None
        try:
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


class IgtlServer:
    """A small OpenIGTLink server: accepts clients in a background thread, broadcasts to them,
    hands what they send to a callback.

    Listens on creation; stop it with :meth:`close` (or ``with``), which ends its threads
    within a second.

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
        Clients served at once; further ones are closed on arrival (and logged).
    max_body_size, message_timeout_s
        As in :class:`IgtlStream`, for every client.
    poll_s : float
        Granularity of the threads' waits, seconds (how soon they see :meth:`close`).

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
        max_clients: int = 8,
        max_body_size: int = DEFAULT_MAX_BODY_SIZE,
        message_timeout_s: float = DEFAULT_MESSAGE_TIMEOUT_S,
        poll_s: float = 0.05,
    ) -> None:
        if not isinstance(host, str):
            raise InputError(f"host: expected an address as a str, got {type(host).__name__}")
        if not allow_remote and not _is_loopback(host):
            raise InputError(
                f"host {host!r}: not a loopback address; listening on it exposes the tracker "
                f"stream to the network, pass allow_remote=True to mean it"
            )
        if isinstance(max_clients, bool) or not isinstance(max_clients, int) or max_clients < 1:
            raise InputError(f"max_clients: expected an int >= 1, got {max_clients!r}")
        self._poll_s = _check_timeout(poll_s, "poll_s")
        self._message_timeout_s = _check_timeout(message_timeout_s, "message_timeout_s")
        self._max_body_size = max_body_size
        self._max_clients = max_clients
        self._on_message = on_message
        bind_host = "127.0.0.1" if host == "localhost" else host
        family = socket.AF_INET6 if ":" in bind_host else socket.AF_INET
        try:
            self._lsock = socket.create_server((bind_host, port), family=family, backlog=8)
        except OSError as exc:
            raise IgtlError("connect", f"cannot listen on {host}:{port}: {exc}") from None
        self._lsock.setblocking(False)
        self.host = bind_host
        self.port: int = self._lsock.getsockname()[1]
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._clients: dict[IgtlStream, threading.Thread] = {}
        self._changed = threading.Condition(self._lock)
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
    def clients(self) -> list[IgtlStream]:
        """The clients connected now."""
        with self._lock:
            return list(self._clients)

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

    def broadcast(self, data: bytes, timeout_s: float = 0.5) -> int:
        """Send ``data`` (encoded messages) to every client; a client that fails is dropped.

        Parameters
        ----------
        data : bytes
            One or more encoded messages.
        timeout_s : float
            Longest wait for each client, seconds.

        Returns
        -------
        int
            Number of clients that took the data.
        """
        reached = 0
        for client in self.clients:
            try:
                client.send(data, timeout_s)
                reached += 1
            except IgtlError as exc:
                log.warning("dropping OpenIGTLink client %s: %s", client.name, exc)
                client.close()
        return reached

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                if not _wait(self._lsock, False, self._poll_s):
                    continue
                conn, addr = self._lsock.accept()
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                if not self._stop.is_set():
                    log.exception("OpenIGTLink server %s:%d: accept failed", self.host, self.port)
                return
            name = f"{addr[0]}:{addr[1]}"
            with self._lock:
                full = len(self._clients) >= self._max_clients
            if full or self._stop.is_set():
                log.warning(
                    "OpenIGTLink server: refusing %s (%d clients already)", name, self._max_clients
                )
                conn.close()
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            stream = IgtlStream(conn, self._max_body_size, self._message_timeout_s, name=name)
            thread = threading.Thread(
                target=self._client_loop,
                args=(stream,),
                name=f"igtl-client-{self.port}-{name}",
                daemon=True,
            )
            with self._changed:  # started under the lock: close() joins only started threads
                self._clients[stream] = thread
                thread.start()
                self._changed.notify_all()
            log.info("OpenIGTLink client connected: %s", name)

    def _client_loop(self, stream: IgtlStream) -> None:
        try:
            while not self._stop.is_set() and not stream.closed:
                try:
                    msg = stream.read_message(self._poll_s)
                except ConnectionClosed as exc:
                    if not self._stop.is_set() and not stream.closed:
                        log.info("OpenIGTLink client gone: %s", exc)
                    return
                except IgtlError as exc:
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
            stream.close()
            with self._changed:
                self._clients.pop(stream, None)
                self._changed.notify_all()

    def close(self) -> None:
        """Stop listening, close every client, end the threads (within about a second)."""
        if self._stop.is_set():
            return
        self._stop.set()
        with contextlib.suppress(OSError):
            self._lsock.close()
        with self._lock:
            clients = dict(self._clients)
        for stream in clients:
            stream.close()
        deadline = time.monotonic() + 1.0
        for thread in [self._accept_thread, *clients.values()]:
            if thread is not threading.current_thread():
                thread.join(max(0.0, deadline - time.monotonic()))
        alive = [t.name for t in [self._accept_thread, *clients.values()] if t.is_alive()]
        if alive:
            log.warning("OpenIGTLink server: threads still running after close: %s", alive)

    def __enter__(self) -> IgtlServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
