"""JSON and TOML text a user gives (configs, calibration and pose-pair files), read without a
whole number that no setting can hold.

Python converts a decimal whole number of at most :data:`MAX_INT_DIGITS` digits
(``sys.get_int_max_str_digits``): :func:`json.loads` and :func:`tomllib.loads` meet a longer
one with ``ValueError: Exceeds the limit (4300 digits) for integer string conversion``; and a
whole number beyond the range of a float (about 1.8e308, 309 digits) makes every check that
takes it as a number raise ``OverflowError``. :func:`loads` (JSON) and :func:`check_whole_numbers`
(a parsed TOML document) refuse both in one line naming the file, the key path and the line:

>>> loads('{"a": [1, 2]}', "study.json")
{'a': [1, 2]}
>>> try:
...     loads('{"study": {\\n "seed": ' + "9" * 5000 + "}}", "study.json")
... except InputError as exc:
...     print(exc)
study.json: study.seed: a whole number of 5,000 digits (line 2); expected at most 308 digits
"""

from __future__ import annotations

import json
import re
import sys
from typing import Any

from trackloop.errors import InputError

#: Longest whole number Python converts, decimal digits (its default limit).
MAX_INT_DIGITS = 4300
#: Largest whole number read: the largest float (a number beyond it is no setting's value).
MAX_WHOLE = int(sys.float_info.max)
#: Digits of the longest whole number read.
MAX_WHOLE_DIGITS = len(str(MAX_WHOLE)) - 1  # every number of this many digits fits


class _TooLong:
    """Stands for a whole number that is too long, until the parse ends."""

    __slots__ = ("text",)

    def __init__(self, text: str) -> None:
        self.text = text


def _parse_int(text: str) -> Any:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        return _TooLong(text)
    v = int(text)
    return _TooLong(text) if abs(v) > MAX_WHOLE else v


def _find(value: Any, path: str = "") -> tuple[str, str] | None:
    """``(key path, number text)`` of the first number that is too long, or None."""
    if isinstance(value, _TooLong):
        return path, value.text
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > MAX_WHOLE:
        return path, str(value)
    if isinstance(value, dict):
        for k, v in value.items():
            found = _find(v, f"{path}.{k}" if path else str(k))
            if found:
                return found
    if isinstance(value, list):
        for i, v in enumerate(value):
            found = _find(v, f"{path}[{i}]")
            if found:
                return found
    return None


def _line_of(text: str, digits: str | None) -> int | None:
    """The line of the whole number ``digits`` in ``text`` (the first long one when None)."""
    if digits is None:
        pattern = r"(?<![\w.])[+-]?\d{" + str(MAX_INT_DIGITS + 1) + ",}"
    else:
        pattern = r"(?<![\w.])[+-]?" + re.escape(digits.lstrip("+-")) + r"(?![\w.])"
    m = re.search(pattern, text)
    return None if m is None else text.count("\n", 0, m.start()) + 1


def too_long(where: str, path: str, digits: int, line: int | None) -> InputError:
    """``WHERE: KEY.PATH: a whole number of N digits (line L); expected at most 308 digits``."""
    at = f" (line {line})" if line is not None else ""
    key = f"{path}: " if path else ""
    return InputError(
        f"{where}: {key}a whole number of {digits:,} digits{at}; expected at most "
        f"{MAX_WHOLE_DIGITS} digits"
    )


def _ndigits(number_text: str) -> int:
    return len(number_text.lstrip("+-"))


def check_whole_numbers(data: Any, text: str, where: str) -> Any:
    """``data`` (parsed from ``text``) if it holds no whole number beyond :data:`MAX_WHOLE`,
    else :class:`InputError` naming ``where``, the key path and the line."""
    found = _find(data)
    if found is None:
        return data
    path, number = found
    raise too_long(where, path, _ndigits(number), _line_of(text, number))


def loads(text: str, where: str, **kwargs: Any) -> Any:
    """:func:`json.loads` of ``text`` (keyword arguments passed on, e.g. ``object_pairs_hook``),
    with a whole number over :data:`MAX_WHOLE` (or too long for Python to convert) refused as
    :class:`InputError`. Syntax errors are :class:`json.JSONDecodeError` as from
    :func:`json.loads`."""
    long: list[_TooLong] = []

    def parse_int(number: str) -> Any:
        v = _parse_int(number)
        if isinstance(v, _TooLong):
            long.append(v)
        return v

    data = json.loads(text, parse_int=parse_int, **kwargs)
    if not long:  # the usual case: no walk over a large document
        return data
    return check_whole_numbers(data, text, where)


def refuse_unconvertible(text: str, where: str, error: ValueError) -> InputError:
    """The :class:`InputError` for a TOML ``text`` that :func:`tomllib.loads` refused with
    ``error`` because of a whole number over :data:`MAX_INT_DIGITS` digits: its line and its
    key (as written on that line); or a syntax error quoting ``error`` if there is no such
    number."""
    line = _line_of(text, None)
    if line is None:
        return InputError(f"{where}: not valid TOML ({error})")
    lines = text.splitlines()
    here = lines[line - 1]
    key = re.match(r"\s*([^=\s]+)\s*=", here)
    path = key.group(1) if key else ""
    for before in reversed(lines[: line - 1]):  # the table the key is in
        table = re.match(r"\s*\[+\s*([^\]\s]+)\s*\]+", before)
        if table:
            path = f"{table.group(1)}.{path}" if path else table.group(1)
            break
    digits = max(len(d) for d in re.findall(r"\d+", here))
    return too_long(where, path, digits, line)
