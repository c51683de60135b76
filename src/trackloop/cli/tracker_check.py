"""``trackloop tracker-check``: read a few frames of a tool from PLUS Server or Slicer and say
whether they are valid, the first thing to run on a new set-up.

Exit codes: 0 when ``--count`` valid frames arrived; 1 when some valid frames, but fewer, arrived
before ``--timeout``; 3 when none did (nothing at all, only invalid frames, or no connection:
an unreachable host or a refused port is reported in one line, exit 3); 2 for bad arguments,
before any connection: a ``--host`` that is not a host name or an IP address (a newline, a
space, a URL), a ``--tool`` that is not 1 to :data:`MAX_TOOL_CHARS` printable ASCII characters.
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

from trackloop.cli import _args
from trackloop.hardware.tracker_link import (
    DEFAULT_PORT,
    DEFAULT_TOOL,
    MAX_NAME_CHARS,
    Frame,
    IgtlTracker,
    TrackerLinkError,
)

#: Largest --count (a documented cap) and --timeout, seconds.
MAX_COUNT = 100_000
MAX_TIMEOUT_S = 3600.0
EXIT_ALL, EXIT_SOME, EXIT_NONE = 0, 1, 3


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 1 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port in 1..65535, got {text!r}")
    return v


def _count(text: str) -> int:
    v = _args.count(text)
    if not 1 <= v <= MAX_COUNT:
        raise argparse.ArgumentTypeError(f"expected a whole number in 1..{MAX_COUNT:,}, got {v}")
    return v


def _timeout(text: str) -> float:
    v = _args.positive(text)
    if v > MAX_TIMEOUT_S:
        raise argparse.ArgumentTypeError(f"expected at most {MAX_TIMEOUT_S:g} s, got {text!r}")
    return v


#: Longest ``--tool`` name, characters: the tracker link's cap (a documented cap).
MAX_TOOL_CHARS = MAX_NAME_CHARS


def _name(text: str) -> str:
    if not text or not (text.isascii() and text.isprintable()):
        raise argparse.ArgumentTypeError(f"expected a printable ASCII device name, got {text!r}")
    if len(text) > MAX_TOOL_CHARS:
        raise argparse.ArgumentTypeError(
            f"expected a device name of at most {MAX_TOOL_CHARS} characters (names over 20 "
            f"arrive whole only in OpenIGTLink v2 metadata), got {len(text)} characters: "
            f"{text[:24]!r}..."
        )
    return text


def _host(text: str) -> str:
    from trackloop.hardware.hosts import is_host

    if not is_host(text):
        raise argparse.ArgumentTypeError(
            f"expected a host name (letters, digits, '-', '_', '.') or an IP address, got {text!r}"
        )
    return text


def register(sub: Any) -> None:
    p = sub.add_parser(
        "tracker-check",
        help="read a few frames of a tool from PLUS Server or Slicer and check them",
        description="Connects to an OpenIGTLink server (PLUS Server, 3D Slicer) as trackloop "
        "does, reads new frames of the tool until --count valid ones arrived or --timeout "
        "passed, and prints each: device, valid (and why not), the 4x4 pose (mm) and the "
        "tracker timestamp. Exit 0: all valid frames arrived; 1: some, but fewer; 3: none "
        "(or no connection); 2: bad arguments (nothing connected). See docs/tracker-link.md.",
    )
    p.add_argument(
        "--host", type=_host, default="127.0.0.1", help="server address: a host name or an IP"
    )
    p.add_argument("--port", type=_port, default=DEFAULT_PORT, help="server port")
    p.add_argument(
        "--tool",
        type=_name,
        default=DEFAULT_TOOL,
        metavar="NAME",
        help=f"transform (device) name, 1 to {MAX_TOOL_CHARS} printable ASCII characters",
    )
    p.add_argument("--count", type=_count, default=10, metavar="K", help="valid frames to read")
    p.add_argument(
        "--timeout",
        type=_timeout,
        default=5.0,
        metavar="S",
        help="longest time for the whole check, connecting included, seconds",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="one JSON object per frame and line (device, valid, reason, T, timestamp)",
    )
    p.set_defaults(run=run)


def frame_dict(f: Frame) -> dict[str, Any]:
    """A frame as the ``--json`` line: non-finite matrix entries and a missing timestamp are
    ``null`` (the reason says why)."""
    T = [[float(x) if math.isfinite(x) else None for x in row] for row in f.T.tolist()]
    return {
        "device": f.device,
        "valid": f.valid,
        "reason": f.reason or None,
        "T": T,
        "timestamp": f.timestamp,
    }


def _pose_lines(f: Frame) -> list[str]:
    return ["    " + " ".join(f"{x:>10.3f}" for x in row) for row in f.T.tolist()]


def run(args: argparse.Namespace) -> int:
    con = _args.console()
    err = _args.console(stderr=True)
    deadline = time.monotonic() + args.timeout
    tracker = IgtlTracker(
        args.host,
        args.port,
        args.tool,
        frame_timeout_s=min(args.timeout, 60.0),
        connect_timeout_s=min(args.timeout, 60.0),
        reconnect_attempts=1,
    )
    valid = invalid = 0
    reasons: dict[str, int] = {}
    try:
        try:
            tracker.open()
        except TrackerLinkError as exc:
            err.print(
                f"trackloop tracker-check: {exc}; no frame read", markup=False, soft_wrap=True
            )
            return EXIT_NONE
        if not args.json:
            con.print(
                f"connected to {args.host}:{args.port}; reading {args.count} valid frames of "
                f"{args.tool} (timeout {args.timeout:g} s)",
                markup=False,
            )
        while valid < args.count:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            try:
                f = tracker.read_frame(timeout_s=remaining)
            except TrackerLinkError as exc:
                err.print(f"trackloop tracker-check: {exc}", markup=False, soft_wrap=True)
                break
            if f is None:
                break
            if f.valid:
                valid += 1
            else:
                invalid += 1
                key = f.reason.split(":")[0]
                reasons[key] = reasons.get(key, 0) + 1
            if args.json:
                con.print(_args.dumps(frame_dict(f)), markup=False, soft_wrap=True)
            else:
                n = valid + invalid
                stamp = "none" if f.timestamp is None else f"{f.timestamp:.3f}"
                flag = "valid" if f.valid else f"NOT VALID: {f.reason}"
                con.print(f"frame {n}  {f.device}  {flag}  timestamp {stamp} s", markup=False)
                for line in _pose_lines(f):
                    con.print(line, markup=False)
        version = tracker.remote_version
        seen = tracker.devices_seen
    finally:
        tracker.close()
    about = f" (server speaks OpenIGTLink v{version})" if version else ""
    if valid >= args.count:
        if not args.json:
            con.print(f"{valid} valid frames of {args.tool}{about}", markup=False)
        return EXIT_ALL
    why = ""
    if invalid:
        why = f"; {invalid} not valid: " + ", ".join(f"{k} x{v}" for k, v in reasons.items())
    if seen:
        why += f"; other transforms seen: {', '.join(seen)}"
    if valid:
        err.print(
            f"trackloop tracker-check: only {valid} of {args.count} valid frames of "
            f"{args.tool} within {args.timeout:g} s{why}{about}",
            markup=False,
            soft_wrap=True,
        )
        return EXIT_SOME
    nothing = "no valid frame" if invalid else "no frame"
    err.print(
        f"trackloop tracker-check: {nothing} of {args.tool} from {args.host}:{args.port} "
        f"within {args.timeout:g} s{why}{about}",
        markup=False,
        soft_wrap=True,
    )
    return EXIT_NONE
