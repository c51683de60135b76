"""A crowd of OpenIGTLink clients for the servers' tests: readers that read everything (one
thread for all of them, headers parsed only, so that the test itself costs little CPU) and hung
clients that connect and never read (a small receive buffer, so that they fill quickly).

Everything connects to 127.0.0.1 and is bounded: the reading thread ends by itself after
``max_s``, and :meth:`Crowd.close` closes every socket."""

from __future__ import annotations

import itertools
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field

HEADER_SIZE = 58


@dataclass
class Reader:
    """One reading client: its address as the server names it, and what it got."""

    sock: socket.socket
    name: str
    times: list[float] = field(default_factory=list)  # arrival of each counted message
    messages: int = 0
    closed: bool = False
    buf: bytearray = field(default_factory=bytearray)
    first: list[bytes] = field(default_factory=list)  # the first few messages, whole

    def longest_wait(self, t0: float, t1: float) -> float:
        """Longest time in [t0, t1] without a counted message, seconds (the span from t0 to
        the first and from the last to t1 included)."""
        inside = [t for t in self.times if t0 <= t <= t1]
        edges = [t0, *inside, t1]
        return max(b - a for a, b in itertools.pairwise(edges))


def connect_hung(port: int, rcvbuf: int = 4096) -> socket.socket:
    """A client that connects and never reads (receive buffer asked to be ``rcvbuf`` bytes)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.settimeout(2.0)
    s.connect(("127.0.0.1", port))
    return s


def name_of(s: socket.socket) -> str:
    host, port = s.getsockname()[:2]
    return f"{host}:{port}"


class Crowd:
    """``readers`` reading clients and ``hung`` clients that never read, on ``port``.

    Parameters
    ----------
    port : int
        The server, on 127.0.0.1.
    readers, hung : int
        How many of each (the hung ones connect first).
    count : tuple of bytes
        Message types whose arrival a reader records (``b"TRANSFORM"``).
    max_s : float
        The reading thread stops by itself after this long, seconds.
    """

    def __init__(
        self,
        port: int,
        readers: int = 8,
        hung: int = 4,
        count: tuple[bytes, ...] = (b"TRANSFORM",),
        max_s: float = 60.0,
        rcvbuf: int = 4096,
    ) -> None:
        self.count = count
        self.hung = [connect_hung(port, rcvbuf) for _ in range(hung)]
        #: The hung clients' addresses, as the server names them.
        self.hung_names = {name_of(s) for s in self.hung}
        self.readers: list[Reader] = []
        for _ in range(readers):
            s = socket.create_connection(("127.0.0.1", port), timeout=2.0)
            s.setblocking(False)
            self.readers.append(Reader(s, name_of(s)))
        self._stop = threading.Event()
        self._end = time.monotonic() + max_s
        self._thread = threading.Thread(target=self._run, name="crowd-readers", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        for reader in self.readers:
            sel.register(reader.sock, selectors.EVENT_READ, reader)
        try:
            while not self._stop.is_set() and time.monotonic() < self._end:
                for key, _ in sel.select(0.05):
                    r: Reader = key.data
                    try:
                        data = r.sock.recv(65536)
                    except (BlockingIOError, InterruptedError):
                        continue
                    except OSError:
                        data = b""
                    if not data:
                        r.closed = True
                        sel.unregister(r.sock)
                        continue
                    self._take(r, data, time.monotonic())
        finally:
            sel.close()

    def _take(self, r: Reader, data: bytes, now: float) -> None:
        r.buf += data
        while len(r.buf) >= HEADER_SIZE:
            size = int.from_bytes(r.buf[42:50], "big")
            end = HEADER_SIZE + size
            if len(r.buf) < end:
                return
            if len(r.first) < 4:
                r.first.append(bytes(r.buf[:end]))
            if bytes(r.buf[2:14]).rstrip(b"\0") in self.count:
                r.times.append(now)
            r.messages += 1
            del r.buf[:end]

    def longest_waits(self, t0: float, t1: float) -> list[float]:
        """Each reader's longest wait for a counted message within [t0, t1], seconds."""
        return [r.longest_wait(t0, t1) for r in self.readers]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for s in [*self.hung, *(r.sock for r in self.readers)]:
            s.close()

    def __enter__(self) -> Crowd:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
