"""The session log of a clinical-style run: JSON Lines, appended and fsynced as things happen.

One JSON object per line, each with a ``"kind"``; the format is documented in
``docs/session-log.md``:

- ``session`` (first line): format name and version, trackloop version, start time, the
  config and the calibration used;
- ``iteration``: one read of robot and tracker and what was decided (a ``move`` line is
  written *before* its command is sent);
- ``event``: what happened besides (a command acknowledged, a supervisor refusal, a link
  dropped and reconnected);
- ``end`` (last line): the outcome, its exit code and the final residual.

Every line is written whole, flushed and ``fsync``-ed before the run goes on, so a ``kill -9``
at any moment loses at most the line being written; :func:`read_session` reports a truncated
last line instead of failing on it. Non-finite numbers are written as ``null``.

Integrity: every line ends with ``"chain"``, the first 32 hex digits of the SHA-256 of the
previous line's chain and this line's text before the field (the first line's previous chain
is empty). A line changed after it was written (one digit) breaks the chain there:
:class:`SessionScan` reads up to it, names it, and stops. A write that fails (a full disk) is
undone to the last whole line, and every later write refuses at once (:class:`LogWriteError`):
the log stays readable and the run stops.

>>> import tempfile, pathlib
>>> with tempfile.TemporaryDirectory() as d:
...     path = pathlib.Path(d) / "s.jsonl"
...     with SessionLog.create(path, config={"x": 1}, calibration=None) as log:
...         log.event("robot", "ack", "move 0 settled")
...         log.end("reached", 0, iterations=0, final_mm=0.1, final_deg=0.01)
...     back = read_session(path)
>>> back.header["config"], [e["what"] for e in back.events], back.end["outcome"]
({'x': 1}, ['ack'], 'reached')
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np

from trackloop import __version__
from trackloop.errors import InputError, OutputError

FORMAT = "trackloop-session"
VERSION = 2
#: Versions this trackloop reads (version 1 has no integrity chain).
READABLE = (1, 2)
KINDS = ("session", "iteration", "event", "end")
#: Longest line read, bytes (a header with a 100,000-sample calibration is a few MB).
MAX_LINE_BYTES = 64 << 20
_CHAIN_HEX = 32
_TAIL = re.compile(rb',"chain":"([0-9a-f]{32})"\}$')


class LogWriteError(OutputError):
    """A session-log line could not be written (a full disk, a file-size limit): the log holds
    every line before it, whole, and the run must stop before it sends anything more."""


def to_json(value: Any) -> Any:
    """``value`` with numpy arrays and scalars as lists and numbers, non-finite as ``None``."""
    if isinstance(value, dict):
        return {str(k): to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json(value.tolist())
    if isinstance(value, np.generic):
        return to_json(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def chain_of(previous: str, body: bytes) -> str:
    """The chain value of a line: SHA-256 of the previous line's chain and of this line's text
    before its ``chain`` field (``body``, ending before ``,"chain"``), first 32 hex digits."""
    return hashlib.sha256(previous.encode("ascii") + body).hexdigest()[:_CHAIN_HEX]


class SessionLog:
    """An open session log; use :meth:`create`. Each call writes, flushes and fsyncs a line."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self._fd = fd
        self._chain = ""
        self._size = 0
        #: The error of the first write that failed; every write after it refuses at once.
        self.failed: LogWriteError | None = None

    @classmethod
    def create(
        cls, path: Path, *, config: dict[str, Any], calibration: dict[str, Any] | None
    ) -> SessionLog:
        """Start a new log at ``path`` (refused if it exists: a log is never overwritten).

        Raises
        ------
        InputError
            If ``path`` exists or cannot be created, or its first line cannot be written.
        """
        path = Path(path)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        except FileExistsError:
            raise InputError(
                f"session log: {path} exists; a log is never overwritten, choose a new name"
            ) from None
        except OSError as exc:
            raise InputError(f"session log: cannot create {path}: {exc.strerror}") from None
        log = cls(path, fd)
        try:
            log.write(
                "session",
                format=FORMAT,
                version=VERSION,
                trackloop_version=__version__,
                started=datetime.now(UTC).isoformat(timespec="milliseconds"),
                config=config,
                calibration=calibration,
            )
        except LogWriteError as exc:
            log.close()
            raise InputError(str(exc)) from None
        return log

    def write(self, kind: str, **fields: Any) -> None:
        """Append one line ``{"kind": kind, "t_wall": ..., **fields, "chain": ...}`` and fsync
        it.

        Raises
        ------
        LogWriteError
            The line could not be written whole (the file is cut back to the line before), or
            an earlier write failed.
        """
        if kind not in KINDS:
            raise ValueError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
        if self.failed is not None:
            raise LogWriteError(f"{self.failed} (no line written since)")
        if self._fd < 0:
            raise LogWriteError(f"session log {self.path}: written after it was closed")
        doc = {"kind": kind, "t_wall": time.time(), **to_json(fields)}
        text = json.dumps(doc, allow_nan=False, ensure_ascii=False, separators=(",", ":"))
        body = text[:-1].encode("utf-8")  # without the closing brace
        chain = chain_of(self._chain, body)
        data = body + f',"chain":"{chain}"}}\n'.encode("ascii")
        view = memoryview(data)
        try:
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            os.fsync(self._fd)
        except OSError as exc:
            self.failed = LogWriteError(
                f"session log: cannot write {self.path} ({exc.strerror or exc}); it ends "
                f"with the last whole line"
            )
            try:  # undo the part of the line that was written
                os.ftruncate(self._fd, self._size)
                os.fsync(self._fd)
            except OSError:
                pass
            raise self.failed from None
        self._size += len(data)
        self._chain = chain

    def iteration(self, **fields: Any) -> None:
        self.write("iteration", **fields)

    def event(self, source: str, what: str, message: str, **fields: Any) -> None:
        self.write("event", source=source, what=what, message=message, **fields)

    def end(self, outcome: str, exit_code: int, **fields: Any) -> None:
        self.write("end", outcome=outcome, exit_code=exit_code, **fields)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> SessionLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _open(p: Path) -> IO[bytes]:
    try:
        if p.exists() and not p.is_file() and not p.is_dir():
            raise InputError(f"{p}: expected a session log file, got a device, FIFO or socket")
        return p.open("rb")
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{p}: expected a session log file, got a directory") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from None


class SessionScan:
    """A session log read line by line (a large log is never held whole), its integrity
    chain checked as it goes.

    Opening it reads and checks the header (line 1: :attr:`header`); iterating yields the
    other lines as dicts (with ``"_line"``, their line number), in order, and stops at the
    first line that cannot be trusted: a truncated last line (:attr:`truncated_line`: the run
    was killed while writing it), or a garbled line or a broken chain anywhere before
    (:attr:`bad_line`, :attr:`problem`: the file was damaged or changed after it was written).
    :attr:`end` is the end line when one was read; :attr:`verified` is false for a version 1
    log, which has no chain.

    Raises
    ------
    InputError
        On opening: a missing or unreadable file, not a trackloop session log, an unknown
        version.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.end: dict[str, Any] | None = None
        self.truncated_line: int | None = None
        self.bad_line: int | None = None
        self.problem: str | None = None
        self.lines_read = 0
        self._file = _open(self.path)
        self._chain = ""
        try:
            first = self._next_raw()
            doc = None if first is None else self._parse(first[0])
            if (
                doc is None
                or doc.get("kind") != "session"
                or doc.get("format") != FORMAT
                or first is None
            ):
                raise InputError(
                    f"{self.path}: not a trackloop session log (line 1 is not a JSON "
                    f"{FORMAT} header)"
                )
            version = doc.get("version")
            if version not in READABLE:
                raise InputError(
                    f"{self.path}: session log version {version!r}; this trackloop reads "
                    f"versions {', '.join(map(str, READABLE))}"
                )
            self.verified = version != 1
            if self.verified and not self._check(first[0]):
                raise InputError(
                    f"{self.path}, line 1: the header fails its integrity check (changed "
                    "after it was written)"
                )
            doc["_line"] = 1
            self.lines_read = 1
            self.header: dict[str, Any] = doc
        except BaseException:
            self._file.close()
            raise

    def _next_raw(self) -> tuple[bytes, bool] | None:
        """The next line (without its newline) and whether it was whole, or None at the end."""
        raw = self._file.readline(MAX_LINE_BYTES + 1)
        if not raw:
            return None
        whole = raw.endswith(b"\n")
        if len(raw) > MAX_LINE_BYTES and not whole:
            return raw, False  # longer than any line trackloop writes
        return (raw[:-1] if whole else raw), whole

    @staticmethod
    def _parse(raw: bytes) -> dict[str, Any] | None:
        try:
            doc = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError):
            return None
        if not isinstance(doc, dict) or doc.get("kind") not in KINDS:
            return None
        return doc

    def _check(self, raw: bytes) -> bool:
        """Whether the line continues the chain (and move the chain on)."""
        m = _TAIL.search(raw)
        if m is None:
            return False
        chain = m.group(1).decode("ascii")
        if chain_of(self._chain, raw[: m.start()]) != chain:
            return False
        self._chain = chain
        return True

    def __iter__(self) -> Iterator[dict[str, Any]]:
        k = 1
        try:
            while True:
                got = self._next_raw()
                if got is None:
                    return
                raw, whole = got
                k += 1
                doc = self._parse(raw)
                if doc is None or (self.verified and not self._check(raw)):
                    if not whole:  # the last bytes of the file, without their newline
                        self.truncated_line = k  # the line being written when it was killed
                        return
                    self.bad_line = k
                    self.problem = (
                        "not a session-log line (garbled JSON)"
                        if doc is None
                        else "fails its integrity check (the line was changed after it was written)"
                    )
                    return
                doc["_line"] = k
                self.lines_read = k
                if doc["kind"] == "end":
                    self.end = doc
                yield doc
        finally:
            self._file.close()

    def close(self) -> None:
        self._file.close()


@dataclass
class Session:
    """A session log read back: its header, iterations, events, end (``None`` when the run
    did not finish), and the line number of a truncated last line (``None`` when whole)."""

    path: Path
    header: dict[str, Any]
    iterations: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    end: dict[str, Any] | None = None
    truncated_line: int | None = None
    verified: bool = True

    def lines(self) -> Iterator[dict[str, Any]]:
        """Iterations and events in the order they were written."""
        return iter(sorted([*self.iterations, *self.events], key=lambda d: d["_line"]))


def read_session(path: str | os.PathLike[str]) -> Session:
    """Read a whole session log (:class:`SessionScan`); a truncated *last* line is reported,
    not fatal.

    Raises
    ------
    InputError
        Missing or unreadable file, not a trackloop session log, or a line before the last
        that is garbled or fails the integrity chain (naming the line).
    """
    scan = SessionScan(path)
    s = Session(scan.path, scan.header, verified=scan.verified)
    for d in scan:
        if d["kind"] == "iteration":
            s.iterations.append(d)
        elif d["kind"] == "event":
            s.events.append(d)
        elif d["kind"] == "end":
            s.end = d
    if scan.bad_line is not None:
        raise InputError(f"{scan.path}, line {scan.bad_line}: {scan.problem}")
    s.truncated_line = scan.truncated_line
    return s


def record_fields(record: Any) -> dict[str, Any]:
    """The fields of an ``iteration`` line from a loop's
    :class:`~trackloop.targeting.loop.IterationRecord`."""
    m = record.measurement
    return {
        "moves": record.moves,
        "decision": record.decision.label,
        "residual_mm": record.residual_mm,
        "residual_deg": record.residual_deg,
        "T_base_tcp": record.T_base_tcp,
        "T_tracker_tool": record.T_tracker_tool,
        "command": record.T_base_tcp_next,
        "message": record.message,
        "measurement": None
        if m is None
        else {
            "timestamp": m.timestamp,
            "frames": m.frames,
            "spread_mm": m.spread_mm,
            "spread_deg": m.spread_deg,
            "markers": m.markers,
            "source": m.source,
        },
    }
