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

import json
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from trackloop import __version__
from trackloop.errors import InputError

FORMAT = "trackloop-session"
VERSION = 1
KINDS = ("session", "iteration", "event", "end")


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


class SessionLog:
    """An open session log; use :meth:`create`. Each call writes, flushes and fsyncs a line."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self._fd = fd

    @classmethod
    def create(
        cls, path: Path, *, config: dict[str, Any], calibration: dict[str, Any] | None
    ) -> SessionLog:
        """Start a new log at ``path`` (refused if it exists: a log is never overwritten).

        Raises
        ------
        InputError
            If ``path`` exists or cannot be created.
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
        log.write(
            "session",
            format=FORMAT,
            version=VERSION,
            trackloop_version=__version__,
            started=datetime.now(UTC).isoformat(timespec="milliseconds"),
            config=config,
            calibration=calibration,
        )
        return log

    def write(self, kind: str, **fields: Any) -> None:
        """Append one line ``{"kind": kind, "t_wall": ..., **fields}`` and fsync it."""
        if kind not in KINDS:
            raise ValueError(f"kind: expected one of {', '.join(KINDS)}, got {kind!r}")
        doc = {"kind": kind, "t_wall": time.time(), **to_json(fields)}
        line = json.dumps(doc, allow_nan=False, ensure_ascii=False, separators=(",", ":"))
        data = (line + "\n").encode("utf-8")
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        os.fsync(self._fd)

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

    def lines(self) -> Iterator[dict[str, Any]]:
        """Iterations and events in the order they were written."""
        return iter(sorted([*self.iterations, *self.events], key=lambda d: d["_line"]))


def read_session(path: str | os.PathLike[str]) -> Session:
    """Read a session log; a truncated or garbled *last* line is reported, not fatal.

    Raises
    ------
    InputError
        Missing or unreadable file, not a trackloop session log, or a bad line before the
        last (naming the line).
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{p}: expected a session log file, got a directory") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from None
    chunks = raw.split(b"\n")
    complete = raw.endswith(b"\n")
    if complete:
        chunks = chunks[:-1]
    docs: list[dict[str, Any]] = []
    truncated: int | None = None
    for k, chunk in enumerate(chunks, start=1):
        last = k == len(chunks)
        try:
            doc = json.loads(chunk.decode("utf-8"))
            if not isinstance(doc, dict) or doc.get("kind") not in KINDS:
                raise ValueError("not a log line")
        except (UnicodeDecodeError, ValueError):
            if k == 1:
                raise InputError(
                    f"{p}: not a trackloop session log (line 1 is not a JSON session header)"
                ) from None
            if last:  # the line being written when the run was killed
                truncated = k
                break
            raise InputError(f"{p}, line {k}: not a session-log line (garbled JSON)") from None
        doc["_line"] = k  # a whole last object that only lost its newline is kept
        docs.append(doc)
    if not docs or docs[0].get("kind") != "session" or docs[0].get("format") != FORMAT:
        raise InputError(f"{p}: not a trackloop session log (no {FORMAT} header on line 1)")
    if docs[0].get("version") != VERSION:
        raise InputError(
            f"{p}: session log version {docs[0].get('version')!r}; this trackloop reads "
            f"version {VERSION}"
        )
    s = Session(p, docs[0], truncated_line=truncated)
    for d in docs[1:]:
        if d["kind"] == "iteration":
            s.iterations.append(d)
        elif d["kind"] == "event":
            s.events.append(d)
        elif d["kind"] == "end":
            s.end = d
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
