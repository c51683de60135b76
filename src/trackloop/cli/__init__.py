"""The ``trackloop`` command line: parse, call the library, report. One module per command.

What every command shares, here in :func:`main` (README "Exit codes"):

- a :class:`~trackloop.errors.TrackloopError` (a user's mistake) is one line on stderr, exit 2;
- an output that cannot be written (a full disk, a file-size limit, a read-only or failing
  disk: ``ENOSPC``, ``EFBIG``, ``EDQUOT``, ``EROFS``, ``EIO``) is one line, "cannot write ...:
  No space left on device; the earlier output is kept whole" (every output file is written
  beside its place and moved there only when whole), exit :data:`EXIT_WRITE`;
- stdout closed by its reader (``trackloop simulate --json | head -c 10``) ends the command
  quietly, exit :data:`EXIT_PIPE` (what a shell reports for a Unix tool that SIGPIPE ended);
- Ctrl-C is exit 130 (128 + SIGINT); ``trackloop study`` also ends on SIGTERM, exit 143
  (128 + SIGTERM), its worker processes with it;
- a terminal that cannot show a character (``PYTHONIOENCODING=ascii``, ``LC_ALL=C``) gets an
  ASCII stand-in for it (``deg`` for °, ``+/-`` for ±, ``?`` for the rest), never a crash.
"""

from __future__ import annotations

import argparse
import codecs
import io
import os
import signal
import sys
from collections.abc import Sequence
from typing import Any

from trackloop import __version__
from trackloop.cli._args import HelpFormatter, ascii_text
from trackloop.errors import WRITE_ERRNOS, OutputError, TrackloopError

#: Exit code of a bad input (an option, a config, a file): one line on stderr.
EXIT_INPUT = 2
#: Exit code of an output that could not be written (the same as ``trackloop target``'s failed
#: session log).
EXIT_WRITE = 7
#: Exit code when stdout was closed by its reader: 128 + SIGPIPE (13).
EXIT_PIPE = 141
#: The error handler of stdout / stderr for a character their encoding lacks.
ASCII_ERRORS = "trackloop-ascii"


def _ascii_stand_in(exc: UnicodeError) -> tuple[str, int]:
    """Codec error handler: an ASCII stand-in for each character the stream cannot encode."""
    if not isinstance(exc, UnicodeEncodeError):
        raise exc
    return ascii_text(exc.object[exc.start : exc.end]), exc.end


codecs.register_error(ASCII_ERRORS, _ascii_stand_in)


def survive_any_encoding() -> None:
    """Give stdout and stderr the :data:`ASCII_ERRORS` handler where they would raise
    ``UnicodeEncodeError``: an encoding other than UTF-8 with a strict handler (or the C
    locale's ``surrogateescape``, as strict for every character but the undecodable bytes)."""
    for stream in (sys.stdout, sys.stderr):
        if not isinstance(stream, io.TextIOWrapper):
            continue
        if stream.errors not in ("strict", "surrogateescape"):
            continue
        try:
            name = codecs.lookup(stream.encoding).name
        except LookupError:  # pragma: no cover - an encoding Python opened is known
            continue
        if not name.startswith("utf"):
            stream.reconfigure(errors=ASCII_ERRORS)


def _stdout_to_devnull() -> None:
    """After a broken pipe: nothing more reaches the closed pipe (Python flushes stdout once
    more at exit, which would print "Exception ignored ... BrokenPipeError")."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # not a real file (a test's capture)
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
    finally:
        os.close(devnull)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``trackloop: error: ...``), exit code 2, and every
    option's default in ``--help``."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_INPUT, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    from trackloop.cli import (
        bench,
        calibrate,
        compare,
        predict,
        replay,
        reproduce,
        simulate,
        study,
        target,
        tracker_check,
        virtual_lab,
    )

    parser = _Parser(
        prog="trackloop",
        description="Tracker-in-the-loop iterative targeting for surgical robots.",
        epilog="`trackloop COMMAND --help` shows the options of a command. Exit codes: 0 done; "
        "2 bad input; 7 an output could not be written (a full disk); 130 Ctrl-C; 141 stdout "
        "closed by its reader; some commands add their own (their --help).",
    )
    parser.add_argument("--version", action="version", version=f"trackloop {__version__}")
    sub = parser.add_subparsers(
        dest="command", metavar="COMMAND", title="commands", parser_class=_Parser
    )
    for module in (
        simulate,
        reproduce,
        bench,
        calibrate,
        replay,
        target,
        tracker_check,
        virtual_lab,
        study,
        predict,
        compare,
    ):
        module.register(sub)
    return parser


def _write_failure(exc: OSError, args: argparse.Namespace | None) -> str:
    """``cannot write OUT/summary.json: No space left on device; ...``."""
    where = exc.filename
    if where is None and args is not None:
        where = getattr(args, "out", None)
    target = f" {where}" if where is not None else " the output"
    why = os.strerror(exc.errno) if exc.errno else (exc.strerror or str(exc))
    return f"cannot write{target}: {why}; the earlier output is kept whole"


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:  # pragma: no cover - a number Python does not name
        return f"signal {signum}"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code (see the module docstring)."""
    survive_any_encoding()
    args: argparse.Namespace | None = None
    name = "trackloop"
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if args.command is None:  # `trackloop` alone: what it can do
            parser.print_help()
            sys.stdout.flush()
            return 0
        name = f"trackloop {args.command}"
        code = int(args.run(args))
        sys.stdout.flush()  # a closed pipe is found here, not at exit
        return code
    except BrokenPipeError:
        _stdout_to_devnull()
        return EXIT_PIPE
    except OutputError as exc:  # a full disk as a library raised it, named
        print(f"{name}: error: {exc}", file=sys.stderr)
        return EXIT_WRITE
    except TrackloopError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt as exc:
        signum = int(getattr(exc, "signum", signal.SIGINT))
        how = "interrupted" if signum == signal.SIGINT else f"stopped by {_signal_name(signum)}"
        print(f"{name}: {how}", file=sys.stderr)
        return 128 + signum
    except OSError as exc:
        if exc.errno not in WRITE_ERRNOS:
            raise
        print(f"{name}: error: {_write_failure(exc, args)}", file=sys.stderr)
        return EXIT_WRITE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
