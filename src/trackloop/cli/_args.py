"""Shared by the commands: argument types (each failure names the option and what it expects),
caps, the help formatter, the console and the formatting of numbers a person reads."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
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
    """A length in mm, within ±1 km."""
    v = finite(text)
    if abs(v) > MAX_LENGTH_MM:
        raise argparse.ArgumentTypeError(
            f"expected a length within ±{MAX_LENGTH_MM:,.0f} mm, got {text!r}"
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
    v = vec3(text)
    if float(np.linalg.norm(v)) < 1e-12:
        raise argparse.ArgumentTypeError(f"expected a non-zero vector x,y,z, got {text!r}")
    return v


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


def console(stderr: bool = False, markup: bool = True) -> Any:
    """A rich console that does not break lines when the output is not a terminal (a pipe, a
    file, a CI log): rich would otherwise wrap at 80 columns. ``markup=False`` for text that
    holds device messages (``[tracker]`` must not be read as a style)."""
    from rich.console import Console

    c = Console(stderr=stderr, highlight=False, markup=markup)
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
            k: finite_or_null(v, reasons, f"{path}.{k}" if path else str(k))
            for k, v in obj.items()
        }
    if isinstance(obj, list | tuple):
        return [finite_or_null(v, reasons, f"{path}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, float | np.floating) and not math.isfinite(float(obj)):
        reasons[path] = f"not a finite number ({float(obj)})"
        return None
    return obj


def num(x: float | None, spec: str = ".3g", none: str = "—") -> str:
    """A number for a person: 3 significant digits by default, ``none`` for None / NaN."""
    if x is None or not math.isfinite(float(x)):
        return none
    return f"{float(x):{spec}}"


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
