"""Distributions of the inputs of a Monte Carlo study, and the checks of their settings.

A study's input is one of

- :class:`Fixed` -- one value (a bare number or name in a config file);
- :class:`Uniform` -- ``low`` to ``high`` (whole numbers: every whole number in between, ends
  included);
- :class:`Normal` -- ``mean``, ``sd``, truncated to ``[low, high]`` (which default to the
  physical range of the input: a magnitude is never negative);
- :class:`Grid` -- a list of values (or ``start, stop, step``) swept exhaustively: the study
  runs the product of every grid, and the random inputs are drawn per trial on top;
- :class:`Choice` -- one of a list of values per trial, with optional weights.

A direction (a rotation axis, a translation direction) is :class:`RandomDirection` (uniform
on the sphere) or :class:`FixedDirection`.

Every check raises :class:`~trackloop.errors.InputError` naming the key path of the setting,
what was expected and what was given (``inputs.frames.low: expected a whole number in [1,
10,000], got 0``). Values are shown as the config file spells them (``"x"``, ``[1, 2]``).

Randomness: each draw takes an explicit :class:`numpy.random.Generator`; a grid draws nothing
(its values come from the trial's grid index).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from trackloop.errors import InputError
from trackloop.geometry.transforms import PAPER_DIRECTION_V, TRISECTRIX
from trackloop.studies.config import MAX_SWEEP_VALUES, Sweep
from trackloop.validate import is_number, is_whole

Array = NDArray[np.float64]

#: Most values a ``grid`` or ``choice`` may list explicitly (a ``start, stop, step`` grid may
#: hold up to :data:`~trackloop.studies.config.MAX_SWEEP_VALUES`).
MAX_LISTED_VALUES = 100_000


def show(value: Any, limit: int = 60) -> str:
    """A user's value as the config file spells it (JSON style), cut to ``limit`` characters.

    >>> show("x"), show([1, 2.5]), show(True)
    ('"x"', '[1, 2.5]', 'true')
    """
    try:
        text = json.dumps(value, ensure_ascii=False, allow_nan=True)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def fmt(x: float) -> str:
    """A bound for a message: ``0``, ``0.5``, ``10,000``."""
    if float(x).is_integer() and abs(x) >= 1000:
        return f"{int(x):,}"
    return f"{x:g}"


@dataclass(frozen=True, slots=True)
class Kind:
    """What values an input takes: a number within bounds (``whole`` for counts) or a name
    from ``names``. ``low_open`` / ``high_open`` make a bound strict."""

    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    high_open: bool = False
    whole: bool = False
    names: tuple[str, ...] = ()

    @property
    def is_name(self) -> bool:
        return bool(self.names)

    def expected(self) -> str:
        """``a number ≥ 0``, ``a number in (0, 180)``, ``a whole number in [1, 10,000]``."""
        if self.is_name:
            return "one of " + ", ".join(show(n) for n in self.names)
        what = "a whole number" if self.whole else "a number"
        lo, hi = math.isfinite(self.low), math.isfinite(self.high)
        if lo and hi:
            a = "(" if self.low_open else "["
            b = ")" if self.high_open else "]"
            return f"{what} in {a}{fmt(self.low)}, {fmt(self.high)}{b}"
        if lo:
            return f"{what} {'>' if self.low_open else '≥'} {fmt(self.low)}"
        if hi:
            return f"{what} {'<' if self.high_open else '≤'} {fmt(self.high)}"
        return f"a finite {what[2:]}" if not self.whole else what

    def check(self, value: Any, path: str) -> Any:
        """``value`` as a valid ``float`` / ``int`` / name, or :class:`InputError`."""
        if self.is_name:
            if not isinstance(value, str) or value not in self.names:
                raise InputError(f"{path}: expected {self.expected()}, got {show(value)}")
            return value
        ok = is_whole(value) if self.whole else is_number(value)
        if not ok or not math.isfinite(float(value)):
            raise InputError(f"{path}: expected {self.expected()}, got {show(value)}")
        v = float(value)
        if (
            v < self.low
            or v > self.high
            or (self.low_open and v == self.low)
            or (self.high_open and v == self.high)
        ):
            raise InputError(f"{path}: expected {self.expected()}, got {show(value)}")
        return int(value) if self.whole else v

    def clip(self, x: Array) -> Array:
        """``x`` moved into the closed range (rounding may step just outside it)."""
        return np.clip(x, self.low, self.high)


def number(value: Any, path: str, **bounds: Any) -> float:
    """A number within ``bounds`` (the fields of :class:`Kind`)."""
    return float(Kind(**bounds).check(value, path))


def whole(value: Any, path: str, low: int = 0, high: float = math.inf) -> int:
    return int(Kind(low=low, high=high, whole=True).check(value, path))


def table(value: Any, path: str, keys: Sequence[str], required: Sequence[str] = ()) -> dict:
    """``value`` as a table whose keys are all in ``keys`` and hold every one of
    ``required``; messages name ``path`` (empty: the top of the file)."""
    at = f"{path}: " if path else ""
    if not isinstance(value, dict):
        raise InputError(f"{at}expected a table with keys {', '.join(keys)}, got {show(value)}")
    for k in value:
        if k not in keys:
            where = f"{path}.{k}" if path else str(k)
            raise InputError(f"{where}: unknown key, expected one of {', '.join(keys)}")
    for k in required:
        if k not in value:
            raise InputError(f"{at}missing {k!r}")
    return value


# ---------------------------------------------------------------------------------------------
# Distributions
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Fixed:
    """One value for every trial."""

    value: float | int | str

    def draw(self, rng: np.random.Generator, n: int) -> NDArray[Any]:
        return np.full(n, self.value)

    def support(self) -> tuple[Any, ...] | None:
        return (self.value,)


@dataclass(frozen=True, slots=True)
class Uniform:
    """Uniform on ``[low, high]``; for a whole-number input every whole number from ``low`` to
    ``high``. ``round_to`` rounds each draw to a multiple of it (so that trials share values)."""

    low: float
    high: float
    whole: bool = False
    round_to: float | None = None

    def draw(self, rng: np.random.Generator, n: int) -> NDArray[Any]:
        if self.whole:
            return rng.integers(int(self.low), int(self.high), size=n, endpoint=True)
        x = rng.uniform(self.low, self.high, size=n)
        return _rounded(x, self.round_to, self.low, self.high)

    def support(self) -> tuple[Any, ...] | None:
        if self.whole:
            return tuple(range(int(self.low), int(self.high) + 1))
        return None


@dataclass(frozen=True, slots=True)
class Normal:
    """Normal of ``mean`` and ``sd`` truncated to ``[low, high]`` (drawn by the inverse CDF of
    :func:`scipy.stats.truncnorm`, one uniform per trial)."""

    mean: float
    sd: float
    low: float = -math.inf
    high: float = math.inf
    round_to: float | None = None

    def draw(self, rng: np.random.Generator, n: int) -> NDArray[Any]:
        u = rng.random(n)
        a, b = (self.low - self.mean) / self.sd, (self.high - self.mean) / self.sd
        x = np.asarray(stats.truncnorm.ppf(u, a, b, loc=self.mean, scale=self.sd))
        x = np.clip(x, self.low, self.high)  # ppf may round a hair outside
        return _rounded(x, self.round_to, self.low, self.high)

    def support(self) -> tuple[Any, ...] | None:
        return None


@dataclass(frozen=True, slots=True)
class Grid:
    """Values swept exhaustively: trial ``t`` of a study takes the value of its grid index."""

    values: tuple[Any, ...]

    def support(self) -> tuple[Any, ...] | None:
        return self.values


@dataclass(frozen=True, slots=True)
class Choice:
    """One of ``values`` per trial, with probabilities ``weights`` (normalised; equal when
    not given)."""

    values: tuple[Any, ...]
    weights: tuple[float, ...] | None = None

    def draw(self, rng: np.random.Generator, n: int) -> NDArray[Any]:
        p = None if self.weights is None else np.asarray(self.weights) / sum(self.weights)
        idx = rng.choice(len(self.values), size=n, p=p)
        return np.asarray(self.values, dtype=object if _names(self.values) else None)[idx]

    def support(self) -> tuple[Any, ...] | None:
        return self.values


Distribution = Fixed | Uniform | Normal | Grid | Choice


def _names(values: Sequence[Any]) -> bool:
    return any(isinstance(v, str) for v in values)


def _rounded(x: Array, step: float | None, low: float, high: float) -> Array:
    if step is None:
        return x
    return np.clip(np.round(x / step) * step, low, high)


def is_discrete(d: Distribution) -> bool:
    """True when the distribution takes a finite set of values (what a batch-level input
    needs: trials that share a value run as one batch)."""
    if isinstance(d, Uniform | Normal):
        return d.round_to is not None or (isinstance(d, Uniform) and d.whole)
    return True


def to_dict(d: Distribution) -> dict[str, Any]:
    """The normalised settings of ``d`` (what a config records and hashes)."""
    if isinstance(d, Fixed):
        return {"dist": "fixed", "value": d.value}
    if isinstance(d, Uniform):
        out: dict[str, Any] = {"dist": "uniform", "low": d.low, "high": d.high}
        if d.round_to is not None:
            out["round_to"] = d.round_to
        return out
    if isinstance(d, Normal):
        out = {"dist": "normal", "mean": d.mean, "sd": d.sd}
        out.update({k: v for k, v in (("low", d.low), ("high", d.high)) if math.isfinite(v)})
        if d.round_to is not None:
            out["round_to"] = d.round_to
        return out
    if isinstance(d, Grid):
        return {"dist": "grid", "values": list(d.values)}
    return {
        "dist": "choice",
        "values": list(d.values),
        **({} if d.weights is None else {"weights": list(d.weights)}),
    }


_KEYS: dict[str, tuple[str, ...]] = {
    "fixed": ("dist", "value"),
    "uniform": ("dist", "low", "high", "round_to"),
    "normal": ("dist", "mean", "sd", "low", "high", "round_to"),
    "grid": ("dist", "values", "start", "stop", "step"),
    "choice": ("dist", "values", "weights"),
}


def parse(value: Any, path: str, kind: Kind) -> Distribution:
    """A distribution from a config value: a bare value (fixed) or a table ``{dist = ...}``.

    Raises
    ------
    InputError
        Naming the key path (``inputs.tol_mm.low``), what was expected and what was given.
    """
    if not isinstance(value, dict):
        if kind.is_name:
            return Fixed(kind.check(value, path))
        ok = is_whole(value) if kind.whole else is_number(value)
        if not ok:
            raise InputError(
                f"{path}: expected {kind.expected()} or a table {{dist = ...}} "
                f"({', '.join(_KEYS)}), got {show(value)}"
            )
        return Fixed(kind.check(value, path))
    dist = value.get("dist")
    if dist not in _KEYS:
        raise InputError(f"{path}.dist: expected one of {', '.join(_KEYS)}, got {show(dist)}")
    table(value, path, _KEYS[dist])
    if dist == "fixed":
        table(value, path, _KEYS[dist], ("value",))
        return Fixed(kind.check(value["value"], f"{path}.value"))
    if dist == "grid":
        return Grid(_grid_values(value, path, kind))
    if dist == "choice":
        return _choice(value, path, kind)
    if kind.is_name:
        raise InputError(
            f"{path}.dist: expected fixed, grid or choice for a name, got {show(dist)}"
        )
    round_to = None
    if "round_to" in value:
        if kind.whole:
            raise InputError(f"{path}.round_to: not for a whole-number input (drawn whole)")
        round_to = number(value["round_to"], f"{path}.round_to", low=0.0, low_open=True)
    if dist == "uniform":
        table(value, path, _KEYS[dist], ("low", "high"))
        low = kind.check(value["low"], f"{path}.low")
        high = kind.check(value["high"], f"{path}.high")
        if high < low:
            raise InputError(
                f"{path}.high: expected a number ≥ low ({fmt(low)}), got {show(value['high'])}"
            )
        return Uniform(low, high, kind.whole, round_to)
    if kind.whole:
        raise InputError(
            f'{path}.dist: expected fixed, uniform, grid or choice for a whole number, got "normal"'
        )
    table(value, path, _KEYS[dist], ("mean", "sd"))
    mean = number(value["mean"], f"{path}.mean")
    sd = number(value["sd"], f"{path}.sd", low=0.0, low_open=True)
    low = kind.check(value["low"], f"{path}.low") if "low" in value else kind.low
    high = kind.check(value["high"], f"{path}.high") if "high" in value else kind.high
    if high <= low:
        raise InputError(f"{path}.high: expected a number > low ({fmt(low)}), got {fmt(high)}")
    a, b = (low - mean) / sd, (high - mean) / sd
    if float(stats.norm.cdf(b) - stats.norm.cdf(a)) < 1e-12 and not (a < 0 < b):
        raise InputError(
            f"{path}: the normal of mean {fmt(mean)} and sd {fmt(sd)} has almost no mass in "
            f"[{fmt(low)}, {fmt(high)}] (the input's range): move the mean or widen it"
        )
    return Normal(mean, sd, low, high, round_to)


def _grid_values(value: dict, path: str, kind: Kind) -> tuple[Any, ...]:
    if "values" in value:
        if any(k in value for k in ("start", "stop", "step")):
            raise InputError(f"{path}: expected either values or start, stop and step, not both")
        return _listed(value["values"], f"{path}.values", kind)
    missing = [k for k in ("start", "stop", "step") if k not in value]
    if missing:
        raise InputError(f"{path}: missing {missing[0]!r}, expected values or start, stop, step")
    if kind.is_name:
        raise InputError(f"{path}: expected values = [...] for a grid of names")
    try:
        sweep = Sweep(value["start"], value["stop"], value["step"])
    except InputError as exc:
        raise InputError(f"{path}.{exc}") from None
    vals = sweep.values()
    for end, v in (("start", vals[0]), ("stop", vals[-1])):
        kind.check(round(float(v)) if kind.whole else float(v), f"{path}.{end}")
    if kind.whole:
        if not all(float(v).is_integer() for v in (sweep.start, sweep.step)):
            raise InputError(f"{path}: expected whole-number start and step for a whole number")
        return tuple(round(float(v)) for v in vals)
    return tuple(float(v) for v in vals)


def _listed(values: Any, path: str, kind: Kind) -> tuple[Any, ...]:
    if not isinstance(values, list) or not values:
        raise InputError(f"{path}: expected a non-empty list, got {show(values)}")
    if len(values) > MAX_LISTED_VALUES:
        raise InputError(
            f"{path}: at most {MAX_LISTED_VALUES:,} values (a documented cap; a start, stop, "
            f"step grid may hold {MAX_SWEEP_VALUES:,}), got {len(values):,}"
        )
    out = tuple(kind.check(v, f"{path}[{i}]") for i, v in enumerate(values))
    if len(set(out)) != len(out):
        first = next(i for i, v in enumerate(out) if out.index(v) != i)
        raise InputError(f"{path}[{first}]: {show(values[first])} is listed twice")
    return out


def _choice(value: dict, path: str, kind: Kind) -> Choice:
    table(value, path, _KEYS["choice"], ("values",))
    vals = _listed(value["values"], f"{path}.values", kind)
    weights = None
    if "weights" in value:
        w = value["weights"]
        if not isinstance(w, list) or len(w) != len(vals):
            raise InputError(
                f"{path}.weights: expected a list of {len(vals)} numbers ≥ 0 (one per value), "
                f"got {show(w)}"
            )
        weights = tuple(number(x, f"{path}.weights[{i}]", low=0.0) for i, x in enumerate(w))
        if sum(weights) <= 0:
            raise InputError(f"{path}.weights: expected a positive sum, got {show(w)}")
    return Choice(vals, weights)


# ---------------------------------------------------------------------------------------------
# Directions
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RandomDirection:
    """Uniform on the unit sphere (normalised standard normal triples)."""

    def draw(self, rng: np.random.Generator, n: int) -> Array:
        v = rng.standard_normal((n, 3))
        norm = np.linalg.norm(v, axis=1, keepdims=True)
        bad = norm[:, 0] < 1e-12  # probability zero; kept finite anyway
        v[bad], norm[bad] = (1.0, 0.0, 0.0), 1.0
        return np.asarray(v / norm, dtype=np.float64)


@dataclass(frozen=True, slots=True)
class FixedDirection:
    """One unit vector for every trial."""

    xyz: tuple[float, float, float]

    def draw(self, rng: np.random.Generator, n: int) -> Array:
        return np.broadcast_to(np.asarray(self.xyz, dtype=np.float64), (n, 3)).copy()


Direction = RandomDirection | FixedDirection

#: Named directions of the paper (Comparetti et al. 2014, Methods): the trisectrix of the
#: first octant (every rotation axis) and ``v`` (every translation direction).
NAMED_DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "trisectrix": (float(TRISECTRIX[0]), float(TRISECTRIX[1]), float(TRISECTRIX[2])),
    "paper_v": (
        float(PAPER_DIRECTION_V[0]),
        float(PAPER_DIRECTION_V[1]),
        float(PAPER_DIRECTION_V[2]),
    ),
}


def parse_direction(value: Any, path: str) -> Direction:
    """``"random"``, a named direction (``"trisectrix"``, ``"paper_v"``) or ``[x, y, z]``
    (normalised; not zero)."""
    if value == "random":
        return RandomDirection()
    if isinstance(value, str) and value in NAMED_DIRECTIONS:
        return FixedDirection(NAMED_DIRECTIONS[value])
    expected = f'"random", {", ".join(show(n) for n in NAMED_DIRECTIONS)} or [x, y, z]'
    if (
        not isinstance(value, list)
        or len(value) != 3
        or not all(is_number(c) and math.isfinite(float(c)) for c in value)
    ):
        raise InputError(f"{path}: expected {expected}, got {show(value)}")
    a = np.asarray(value, dtype=np.float64)
    with np.errstate(over="ignore"):
        n = float(np.linalg.norm(a))
    if not math.isfinite(n):  # a length beyond a float: scale by the largest magnitude first
        a = a / float(np.max(np.abs(a)))
        n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise InputError(f"{path}: expected a non-zero vector [x, y, z], got {show(value)}")
    u = a / n
    return FixedDirection((float(u[0]), float(u[1]), float(u[2])))


def direction_to_dict(d: Direction) -> Any:
    return "random" if isinstance(d, RandomDirection) else list(d.xyz)
