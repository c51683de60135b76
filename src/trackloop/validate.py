"""Checks of the numbers a user hands to trackloop, written once for every layer.

Python numbers and numpy scalars (``np.float32(0.8)``, ``np.int64(5)``) are valid numbers
everywhere; ``bool`` (and ``np.bool_``), strings, ``None``, arrays and everything else are not.
Each failure raises :class:`~trackloop.errors.InputError` naming the input and what was expected.

>>> import numpy as np
>>> number(np.float32(0.8), "tol_mm", positive=True)
0.800000011920929
>>> whole(np.int64(5), "max_iterations", minimum=0)
5
>>> whole(True, "max_iterations")
Traceback (most recent call last):
...
trackloop.errors.InputError: max_iterations: expected a whole number, got True
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from trackloop.errors import InputError

#: Largest length any setting or option may give, mm (1 km): one cap for every length.
MAX_LENGTH_MM = 1_000_000.0
#: Largest angle any setting or option may give, degrees (the length of a rotation vector too).
MAX_ANGLE_DEG = 360.0


def is_number(value: object) -> bool:
    """True for a real number (Python or numpy scalar) that is not a ``bool``."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)


def is_whole(value: object) -> bool:
    """True for an integer (Python or numpy scalar) that is not a ``bool``."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool | np.bool_)


def number(
    value: object,
    name: str,
    *,
    positive: bool = False,
    non_negative: bool = False,
    below: float | None = None,
    above: float | None = None,
    at_most: float | None = None,
    at_least: float | None = None,
) -> float:
    """``value`` as a finite ``float``, or :class:`InputError` naming ``name``.

    ``positive`` requires ``> 0``, ``non_negative`` ``>= 0``; ``above`` / ``below`` are strict
    bounds; ``at_most`` / ``at_least`` are documented caps (inclusive), and the message says so.

    >>> number(60.0, "max_step_mm", positive=True, at_most=50.0)
    Traceback (most recent call last):
    ...
    trackloop.errors.InputError: max_step_mm: at most 50 (a documented cap), got 60
    """
    if not is_number(value):
        raise InputError(f"{name}: expected a number, got {value!r}")
    v = float(value)  # type: ignore[arg-type]
    if not math.isfinite(v):
        raise InputError(f"{name}: expected a finite number, got {value!r}")
    if positive and v <= 0.0:
        raise InputError(f"{name}: expected a positive number, got {v:g}")
    if non_negative and v < 0.0:
        raise InputError(f"{name}: expected a number >= 0, got {v:g}")
    if above is not None and below is not None and not above < v < below:
        raise InputError(f"{name}: expected a number in ({above:g}, {below:g}), got {v:g}")
    if above is not None and v <= above:
        raise InputError(f"{name}: expected a number above {above:g}, got {v:g}")
    if below is not None and v >= below:
        raise InputError(f"{name}: expected a number below {below:g}, got {v:g}")
    if at_most is not None and v > at_most:
        raise InputError(f"{name}: at most {at_most:g} (a documented cap), got {v:g}")
    if at_least is not None and v < at_least:
        raise InputError(f"{name}: at least {at_least:g} (a documented cap), got {v:g}")
    return v


def whole(
    value: object, name: str, *, minimum: int | None = None, maximum: int | None = None
) -> int:
    """``value`` as an ``int``, or :class:`InputError` naming ``name`` and the bounds.

    ``maximum`` is a documented cap: the message says so, so that a user who asked for too much
    work learns the limit before any work starts.
    """
    if not is_whole(value):
        raise InputError(f"{name}: expected a whole number, got {value!r}")
    v = int(value)  # type: ignore[call-overload]
    if minimum is not None and v < minimum:
        raise InputError(f"{name}: expected a whole number >= {minimum}, got {v}")
    if maximum is not None and v > maximum:
        raise InputError(f"{name}: at most {maximum:,} (a documented cap), got {v:,}")
    return v
