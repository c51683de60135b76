"""Shared by the commands: argument types (each failure names the option and what it expects),
caps, the help formatter, the console and the formatting of numbers a person reads."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from trackloop.errors import InputError
from trackloop.validate import MAX_ANGLE_DEG, MAX_LENGTH_MM  # the caps of every option


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter that adds ``(default X)`` to an option whose help does not say its
    default (``none`` for an option that is off unless given, ``off`` for a flag), so that
    every ``--help`` shows every default."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        d = action.default
        if (
            not action.option_strings
            or action.required
            or "default" in text
            or d is argparse.SUPPRESS  # --help, --version
        ):
            return text
        if d is None or d is False:
            shown = "none" if d is None else "off"
        elif isinstance(d, tuple | np.ndarray):
            shown = fmt_vec(d)
        else:
            shown = str(d)
        return f"{text} (default {shown.replace('%', '%%')})"


def finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def non_negative(text: str) -> float:
    v = finite(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def positive(text: str) -> float:
    v = finite(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def angle_deg(text: str) -> float:
    """An angle in degrees, within ±360."""
    v = finite(text)
    if abs(v) > MAX_ANGLE_DEG:
        raise argparse.ArgumentTypeError(
            f"expected an angle within ±{MAX_ANGLE_DEG:g} degrees, got {text!r}"
        )
    return v


def length_mm(text: str) -> float:
    """A length in mm, within ±1 km (:data:`~trackloop.validate.MAX_LENGTH_MM`)."""
    v = finite(text)
    if abs(v) > MAX_LENGTH_MM:
        raise argparse.ArgumentTypeError(
            f"expected a length within ±{MAX_LENGTH_MM:,.0f} mm, got {text!r}"
        )
    return v


def length_mm_non_negative(text: str) -> float:
    """A length in mm, in [0, 1 km]."""
    v = finite(text)
    if not 0.0 <= v <= MAX_LENGTH_MM:
        raise argparse.ArgumentTypeError(
            f"expected a number >= 0 (a length of at most {MAX_LENGTH_MM:,.0f} mm), got {text!r}"
        )
    return v


def length_mm_positive(text: str) -> float:
    """A length in mm, in (0, 1 km]."""
    v = finite(text)
    if not 0.0 < v <= MAX_LENGTH_MM:
        raise argparse.ArgumentTypeError(
            f"expected a positive number (a length of at most {MAX_LENGTH_MM:,.0f} mm), got "
            f"{text!r}"
        )
    return v


def angle_deg_non_negative(text: str) -> float:
    """An angle in degrees, in [0, 360]."""
    v = finite(text)
    if not 0.0 <= v <= MAX_ANGLE_DEG:
        raise argparse.ArgumentTypeError(
            f"expected a number >= 0 (an angle of at most {MAX_ANGLE_DEG:g} degrees), got {text!r}"
        )
    return v


def tol_deg(text: str) -> float:
    v = positive(text)
    if v >= 180.0:
        raise argparse.ArgumentTypeError(f"expected a number below 180 (degrees), got {text!r}")
    return v


def count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return v


def gain(text: str) -> float:
    v = finite(text)
    if not 0.0 < v < 2.0:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 2), got {text!r}")
    return v


def vec3(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three numbers x,y,z, got {text!r}")
    vals = tuple(finite(p.strip()) for p in parts)
    return (vals[0], vals[1], vals[2])


def axis(text: str) -> tuple[float, float, float]:
    """A direction: three finite numbers, not all zero. One whose length overflows a float
    (``1e308,1e308,0``) is returned divided by its largest magnitude (``1,1,0``: the same
    direction); any other as given.

    >>> axis("1e308,1e308,0"), axis("0,0,2")
    ((1.0, 1.0, 0.0), (0.0, 0.0, 2.0))
    """
    v = vec3(text)
    scale = max(abs(c) for c in v)
    if scale < 1e-12 and math.hypot(*v) < 1e-12:
        raise argparse.ArgumentTypeError(f"expected a non-zero vector x,y,z, got {text!r}")
    if math.isfinite(sum(c * c for c in v)):  # the sum numpy's norm computes: no overflow
        return v
    return (v[0] / scale, v[1] / scale, v[2] / scale)


def fmt_vec(v: tuple[float, ...] | np.ndarray) -> str:
    return ",".join(f"{float(c):.6g}" for c in v)


def check_cap(option: str, value: int, maximum: int, size: str) -> None:
    """Refuse ``option value`` over its documented cap, saying what it would cost:
    ``--repetitions 100000: 30,800,000 twin trials (~4 h at ~2,000 trials/s); at most 1,000``.
    """
    if value > maximum:
        raise InputError(f"{option} {value}: {size}; at most {maximum:,}")


def check_at_least(option: str, value: int, minimum: int) -> None:
    if value < minimum:
        raise InputError(f"{option}: expected a whole number >= {minimum}, got {value}")


def check_choice(option: str, value: str, names: Sequence[str]) -> None:
    if value not in names:
        raise InputError(f"{option}: expected one of {', '.join(names)}, got {value!r}")


#: ASCII stand-ins of the characters trackloop prints, for a terminal that cannot show them.
ASCII_STAND_INS = {
    "°": " deg",
    "±": "+/-",
    "…": "...",
    "—": "-",
    "–": "-",
    "−": "-",
    "×": "x",
    "·": ".",
    "σ": "sigma ",
    "√": "sqrt",
    "≤": "<=",
    "≥": ">=",
    "≈": "~",
    "→": "->",
    "µ": "u",
    "μ": "u",
    "⁻": "^-",
    "¹": "1",
    "²": "2",
    "³": "3",
    "θ": "theta",
}


def ascii_text(text: str) -> str:
    """``text`` with every character outside ASCII replaced by its stand-in
    (:data:`ASCII_STAND_INS`), or ``?``.

    >>> ascii_text("0.05°, ±360, 3×, 0.7…")
    '0.05 deg, +/-360, 3x, 0.7...'
    """
    if text.isascii():
        return text
    return "".join(c if c.isascii() else ASCII_STAND_INS.get(c, "?") for c in text)


def console(stderr: bool = False, markup: bool = True) -> Any:
    """A rich console that does not break lines when the output is not a terminal (a pipe, a
    file, a CI log): rich would otherwise wrap at 80 columns. ``markup=False`` for text that
    holds device messages (``[tracker]`` must not be read as a style). A closed pipe raises
    ``BrokenPipeError`` (rich's own answer is ``SystemExit(1)``), which ``main`` turns into a
    quiet exit 141 as for every command."""
    from rich.console import Console

    class _Console(Console):
        def on_broken_pipe(self) -> None:
            self.quiet = True
            raise BrokenPipeError(32, "Broken pipe")

        def render_str(self, text: str, **kwargs: Any) -> Any:
            # an ASCII terminal: the stand-ins before rich measures the text, so that tables
            # stay aligned (rich draws their boxes in ASCII there itself)
            if not self.encoding.startswith("utf"):
                text = ascii_text(text)
            return super().render_str(text, **kwargs)

    c = _Console(stderr=stderr, highlight=False, markup=markup)
    if not c.is_terminal:
        c.soft_wrap = True
    return c


def dumps(obj: Any, **kwargs: Any) -> str:
    """JSON text with no ``NaN`` / ``Infinity`` (they are not JSON): a non-finite number is a
    bug of the caller, who must write ``null`` and say why."""
    return json.dumps(obj, allow_nan=False, **kwargs)


def finite_or_null(obj: Any, reasons: dict[str, str], path: str = "") -> Any:
    """``obj`` with every non-finite number replaced by ``None``, and ``reasons[path]`` saying
    so (``path`` in dots: ``twin.speedup``), so that the JSON written is JSON."""
    if isinstance(obj, dict):
        return {
            k: finite_or_null(v, reasons, f"{path}.{k}" if path else str(k)) for k, v in obj.items()
        }
    if isinstance(obj, list | tuple):
        return [finite_or_null(v, reasons, f"{path}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, float | np.floating) and not math.isfinite(float(obj)):
        reasons[path] = f"not a finite number ({float(obj)})"
        return None
    return obj


#: Magnitudes from which :func:`num` writes a fixed-point spec (``.4f``) in scientific form.
FIXED_POINT_MAX = 1e6


def num(x: float | None, spec: str = ".3g", none: str = "—") -> str:
    """A number for a person: 3 significant digits by default, ``none`` for None / NaN.

    A fixed-point ``spec`` (``.4f``) keeps its digits for the values it suits and turns to the
    scientific form (at most 5 significant digits) for those of a million or more and for those
    it would show as zero, so that a runaway value stays short and whole:

    >>> num(0.73684, ".4f"), num(3976144916313140.0, ".4f"), num(2.5e-9, ".4f"), num(0.0, ".4f")
    ('0.7368', '3.9761e+15', '2.5000e-09', '0.0000')
    """
    if x is None or not math.isfinite(float(x)):
        return none
    v = float(x)
    if spec.endswith("f") and not any(c in spec for c in ",_"):
        digits = spec[:-1].rsplit(".", 1)[-1] if "." in spec else "6"
        places = int(digits) if digits.isdigit() else 6
        if abs(v) >= FIXED_POINT_MAX or (v != 0.0 and abs(v) < 0.5 * 10.0**-places):
            return f"{v:.{min(places, 4)}e}"
    return f"{v:{spec}}"


def quartiles(
    q: Sequence[float] | None,
    unit: str,
    spec: str = ".3g",
    none: str = "none converged",
    tag: bool = True,
) -> str:
    """``0.744 / 1.17 / 1.52 mm (quartiles)`` (``tag=False``: without the tag), or ``none``
    when there is nothing."""
    if q is None or len(q) != 3 or any(v is None or not math.isfinite(v) for v in q):
        return none
    sep = "" if unit.startswith("°") else " "
    text = f"{' / '.join(num(v, spec) for v in q)}{sep}{unit}"
    return f"{text} (quartiles)" if tag else text


def progress(console: Any) -> Any:
    """The progress display of the long commands (``rich``): description, bar, done/total and
    elapsed time, one row per task, kept on screen when done."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    return Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )


class Terminated(KeyboardInterrupt):
    """A run ended by a signal (SIGTERM, SIGINT): handled as Ctrl-C is (every ``finally`` runs,
    every worker process is ended), exit ``128 + signum``."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


@contextlib.contextmanager
def ended_by_signals(*signums: int) -> Iterator[None]:
    """Within the block, each of ``signums`` raises :class:`Terminated` in the main thread, so
    that the run cleans up (its worker processes first) and ``main`` exits ``128 + signum``.
    The first signal restores the system's default action: a second one ends the process at
    once (its workers still follow it, :mod:`trackloop.montecarlo.executors`). Outside the main
    thread (which alone may set handlers) the block runs with the handlers as they are."""
    import threading

    if threading.current_thread() is not threading.main_thread():  # only it may set handlers
        yield
        return
    old = {s: signal.getsignal(s) for s in signums}

    def handler(signum: int, frame: Any) -> None:
        for s in signums:
            signal.signal(s, signal.SIG_DFL)
        raise Terminated(signum)

    for s in signums:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
