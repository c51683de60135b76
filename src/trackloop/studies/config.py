"""Study configuration: the paper's Table 2 and every choice the paper leaves unstated.

All configs are frozen dataclasses validated on construction; degrees and millimetres appear
here (the edge) and are converted to radians where poses are built.

Every error names the setting by its key path (``t_nominal.rotvec_deg``, ``rule.tol_mm``) once,
says what was expected and what was given; :func:`load_config` puts the file in front
(``study.json: rule.tol_mm: expected a positive number, got -1``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal, get_args

import numpy as np

from trackloop.errors import InputError
from trackloop.geometry.transforms import PAPER_DIRECTION_V, TRISECTRIX
from trackloop.targeting.stopping import MAX_ITERATIONS, StopRule
from trackloop.validate import MAX_ANGLE_DEG, MAX_LENGTH_MM, is_number, number, whole

Variation = Literal["B0_theta", "B0_d", "T_theta", "T_d"]
VARIATIONS: tuple[Variation, ...] = get_args(Variation)
Side = Literal["right", "left"]
PresetName = Literal["simulation", "experiment"]
PRESETS: tuple[PresetName, ...] = get_args(PresetName)

#: Units of each variation (for labels and files).
UNITS: dict[Variation, str] = {"B0_theta": "deg", "B0_d": "mm", "T_theta": "deg", "T_d": "mm"}

# --- documented caps (docs/study-config.md), checked before any work --------------------------

# MAX_ITERATIONS (trackloop.targeting.stopping): most moves one trial may command.
#: Largest study of one run (trackloop.studies.study): its per-trial results stay in memory.
MAX_TRIALS = 50_000_000
#: Most values one sweep may hold.
MAX_SWEEP_VALUES = 10_000_000
# MAX_ANGLE_DEG, MAX_LENGTH_MM (trackloop.validate): the largest angle (sweep ends, the length
# of a rotation vector) and length (sweep ends, translation components) a setting may give.
#: Longest label (``preset``).
MAX_LABEL = 64
#: Lab preset (trackloop.studies.lab): repetitions of its grid, tracker frames averaged per
#: measurement, pose pairs of a simulated calibration.
MAX_REPETITIONS = 1_000
MAX_FRAMES = 10_000
MAX_CALIBRATION_SAMPLES = 1_000

#: Rough speeds of the batched engine on one core, for the size estimates of cap messages.
ENGINE_TRIALS_PER_S = 100_000
ENGINE_MOVES_PER_S = 5_000_000


def about(seconds: float) -> str:
    """A rough duration for a size estimate: ``~40 s``, ``~12 min``, ``~4 h``, ``~3 days``.

    >>> about(15_400), about(95), about(0.2)
    ('~4 h', '~2 min', '~1 s')
    """
    if not math.isfinite(seconds) or seconds > 1e12:
        return "longer than anyone waits"
    if seconds < 90:
        return f"~{max(1, round(seconds))} s"
    if seconds < 90 * 60:
        return f"~{round(seconds / 60)} min"
    if seconds < 48 * 3600:
        return f"~{round(seconds / 3600)} h"
    return f"~{round(seconds / 86400):,} days"


def show(value: Any, limit: int = 60) -> str:
    """``repr`` of a user's value for a one-line message, cut to ``limit`` characters."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def _vec3(v: Any, name: str) -> tuple[float, float, float]:
    """Three finite numbers (not booleans) from a list, tuple or array."""
    items = v.tolist() if isinstance(v, np.ndarray) and v.ndim == 1 else v
    if (
        not isinstance(items, list | tuple)
        or len(items) != 3
        or not all(is_number(c) and math.isfinite(float(c)) for c in items)
    ):
        raise InputError(f"{name}: expected three finite numbers [x, y, z], got {show(v)}")
    return (float(items[0]), float(items[1]), float(items[2]))


def _axis(v: Any, name: str) -> tuple[float, float, float]:
    a = np.asarray(_vec3(v, name))
    with np.errstate(over="ignore"):
        n = float(np.linalg.norm(a))
    if not math.isfinite(n):  # a length beyond a float: scale by the largest magnitude first
        a = a / float(np.max(np.abs(a)))
        n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise InputError(f"{name}: expected a non-zero vector [x, y, z], got {show(v)}")
    u = a / n
    return (float(u[0]), float(u[1]), float(u[2]))


def check_max_iterations(value: Any, name: str, n_trials: int | None = None) -> int:
    """``value`` as a move cap in ``[0, MAX_ITERATIONS]``; the message of a too-large one gives
    the work it would allow (over ``n_trials`` trials when given)."""
    v = whole(value, name, minimum=0)
    if v > MAX_ITERATIONS:
        size = f"up to {v:,} moves per trial"
        if n_trials:
            moves = v * n_trials
            size += (
                f", {moves:,} over {n_trials:,} trials, {about(moves / ENGINE_MOVES_PER_S)} "
                f"at ~{ENGINE_MOVES_PER_S:,} moves/s"
            )
        raise InputError(f"{name}: expected at most {MAX_ITERATIONS:,}, got {v:,} ({size})")
    return v


@dataclass(frozen=True, slots=True)
class Sweep:
    """Values ``start, start + step, ..., stop`` (inclusive), in the variation's unit."""

    start: float
    stop: float
    step: float

    def __post_init__(self) -> None:
        for name in ("start", "stop", "step"):
            object.__setattr__(self, name, number(getattr(self, name), name))
        if self.step <= 0:
            raise InputError(f"step: expected a positive number, got {self.step:g}")
        if self.stop < self.start:
            raise InputError(
                f"stop: expected a number >= start ({self.start:g}), got {self.stop:g}"
            )
        n = (self.stop - self.start) / self.step
        if not math.isfinite(n) or n + 1 > MAX_SWEEP_VALUES:
            many = f"{math.floor(n + 1e-9) + 1:,}" if math.isfinite(n) else "too many"
            raise InputError(
                f"step: expected a step giving at most {MAX_SWEEP_VALUES:,} values from "
                f"{self.start:g} to {self.stop:g}, got {self.step:g} ({many} values)"
            )

    @property
    def count(self) -> int:
        """Number of values (without building them)."""
        return math.floor((self.stop - self.start) / self.step + 1e-9) + 1

    def values(self) -> np.ndarray:
        return np.asarray(self.start + self.step * np.arange(self.count), dtype=np.float64)


@dataclass(frozen=True, slots=True)
class PoseSpec:
    """A nominal pose: rotation vector in degrees and translation in mm."""

    rotvec_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        rv = _vec3(self.rotvec_deg, "rotvec_deg")
        angle = math.hypot(*rv)
        if angle > MAX_ANGLE_DEG:
            raise InputError(
                f"rotvec_deg: expected a rotation of at most {MAX_ANGLE_DEG:g} degrees (the "
                f"vector's length), got {show(list(rv))} ({angle:.4g} degrees)"
            )
        t = _vec3(self.translation_mm, "translation_mm")
        if max(abs(c) for c in t) > MAX_LENGTH_MM:
            raise InputError(
                f"translation_mm: expected components within ±{MAX_LENGTH_MM:,.0f} mm, "
                f"got {show(list(t))}"
            )
        object.__setattr__(self, "rotvec_deg", rv)
        object.__setattr__(self, "translation_mm", t)


_SWEEPS = ("n_theta_deg", "b0_theta_deg", "b0_d_mm", "t_theta_deg", "t_d_mm")
_POSES = ("b0_nominal", "t_nominal")
_VECTORS = ("n_axis", "b0_axis", "t_axis", "b0_dir", "t_dir")
_RULE_KEYS = ("tol_mm", "tol_deg", "max_iterations", "divergence_factor", "divergence_lever_mm")


def _n_trials(sweeps: dict[str, Sweep]) -> int:
    return sweeps["n_theta_deg"].count * sum(sweeps[k].count for k in _SWEEPS[1:])


def _check_rule(rule: Any, n_trials: int) -> None:
    if not isinstance(rule, StopRule):
        raise InputError(f"rule: expected a StopRule, got {show(rule)}")
    number(rule.tol_mm, "rule.tol_mm", positive=True)
    number(rule.tol_deg, "rule.tol_deg", above=0.0, below=180.0)
    check_max_iterations(rule.max_iterations, "rule.max_iterations", n_trials)
    number(rule.divergence_factor, "rule.divergence_factor", above=1.0)
    number(rule.divergence_lever_mm, "rule.divergence_lever_mm", non_negative=True)


@dataclass(frozen=True, slots=True)
class StudyConfig:
    """One sweep study of eq. 8 (Table 2), with the choices the paper leaves open.

    ``b0_nominal`` / ``t_nominal`` are the poses that the variations perturb; ``side`` says
    whether a perturbation ``P`` multiplies on the right (``B0 = B0_nom P``: rotate about and
    translate along the pose's own axes) or on the left (``B0 = P B0_nom``: in base/tracker axes).
    Our default puts the target 100 mm ahead of the start along the tool's z (approach) axis;
    the report explains why, and what the alternatives give.
    """

    preset: str = "simulation"
    n_theta_deg: Sweep = Sweep(0.0, 60.0, 0.25)
    b0_theta_deg: Sweep = Sweep(0.0, 60.0, 1.0)
    b0_d_mm: Sweep = Sweep(0.0, 150.0, 1.0)
    t_theta_deg: Sweep = Sweep(0.0, 60.0, 1.0)
    t_d_mm: Sweep = Sweep(0.0, 150.0, 1.0)
    b0_nominal: PoseSpec = PoseSpec()
    t_nominal: PoseSpec = PoseSpec(translation_mm=(0.0, 0.0, 100.0))
    side: Side = "right"
    n_axis: tuple[float, float, float] = tuple(TRISECTRIX.tolist())
    b0_axis: tuple[float, float, float] = tuple(TRISECTRIX.tolist())
    t_axis: tuple[float, float, float] = tuple(TRISECTRIX.tolist())
    b0_dir: tuple[float, float, float] = tuple(PAPER_DIRECTION_V.tolist())
    t_dir: tuple[float, float, float] = tuple(PAPER_DIRECTION_V.tolist())
    rule: StopRule = field(default_factory=StopRule)
    gain: float = 1.0
    seed: int = 0
    strategy: str = "paper"

    def __post_init__(self) -> None:
        if (
            not isinstance(self.preset, str)
            or not 0 < len(self.preset) <= MAX_LABEL
            or not self.preset.isprintable()
        ):
            raise InputError(
                f"preset: expected a label of 1 to {MAX_LABEL} printable characters, "
                f"got {show(self.preset)}"
            )
        for name in _SWEEPS:
            s = getattr(self, name)
            if not isinstance(s, Sweep):
                raise InputError(f"{name}: expected a Sweep(start, stop, step), got {show(s)}")
            bound, unit = (MAX_LENGTH_MM, "mm") if name.endswith("_mm") else (MAX_ANGLE_DEG, "deg")
            for end in ("start", "stop"):
                v = getattr(s, end)
                if abs(v) > bound:
                    raise InputError(
                        f"{name}.{end}: expected a number within ±{bound:,.0f} {unit}, got {v:g}"
                    )
        for name in _POSES:
            if not isinstance(getattr(self, name), PoseSpec):
                raise InputError(
                    f"{name}: expected a PoseSpec(rotvec_deg, translation_mm), "
                    f"got {show(getattr(self, name))}"
                )
        if self.side not in get_args(Side):
            raise InputError(f"side: expected 'right' or 'left', got {show(self.side)}")
        for name in _VECTORS:
            object.__setattr__(self, name, _axis(getattr(self, name), name))
        _check_rule(self.rule, _n_trials({k: getattr(self, k) for k in _SWEEPS}))
        object.__setattr__(self, "gain", number(self.gain, "gain", above=0.0, below=2.0))
        object.__setattr__(self, "seed", whole(self.seed, "seed", minimum=0))
        from trackloop.targeting.strategies import STRATEGIES

        if self.strategy not in STRATEGIES:
            raise InputError(
                f"strategy: expected one of {', '.join(STRATEGIES)}, got {show(self.strategy)}"
            )

    def loop_strategy(self) -> Any:
        """The :class:`~trackloop.targeting.strategies.Strategy` the engines run: ``strategy``
        with ``gain``."""
        from trackloop.targeting.strategies import Strategy

        return Strategy(self.strategy, gain=self.gain)

    def sweep(self, variation: Variation) -> Sweep:
        return {
            "B0_theta": self.b0_theta_deg,
            "B0_d": self.b0_d_mm,
            "T_theta": self.t_theta_deg,
            "T_d": self.t_d_mm,
        }[variation]

    @property
    def n_trials(self) -> int:
        return _n_trials({k: getattr(self, k) for k in _SWEEPS})

    def with_(self, **changes: Any) -> StudyConfig:
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record of every setting (written into every output file)."""
        return asdict(self)


def preset(name: str) -> StudyConfig:
    """The paper's Table 2 at its simulation or experiment steps.

    Raises
    ------
    InputError
        For an unknown preset name.
    """
    if name == "simulation":
        return StudyConfig()
    if name == "experiment":
        return StudyConfig(
            preset="experiment",
            n_theta_deg=Sweep(0.0, 60.0, 10.0),
            b0_theta_deg=Sweep(0.0, 60.0, 6.0),
            b0_d_mm=Sweep(0.0, 150.0, 15.0),
            t_theta_deg=Sweep(0.0, 60.0, 6.0),
            t_d_mm=Sweep(0.0, 150.0, 15.0),
        )
    raise InputError(f"preset: expected one of {', '.join(PRESETS)}, got {show(name)}")


def _table(value: Any, where: str, keys: tuple[str, ...]) -> dict[str, Any]:
    """``value`` as a mapping with no keys but ``keys``; ``where`` is its key path."""
    at = f"{where}: " if where else ""
    if not isinstance(value, dict):
        raise InputError(
            f"{at}expected a table/object with keys {', '.join(keys)}, got {show(value)}"
        )
    unknown = [k for k in value if k not in keys]
    if unknown:
        raise InputError(f"{at}unknown key {unknown[0]!r}, expected one of {', '.join(keys)}")
    return value


def _under(prefix: str, build: Any) -> Any:
    """``build()``, with ``prefix.`` put in front of the key its error names."""
    try:
        return build()
    except InputError as exc:
        raise InputError(f"{prefix}.{exc}") from None


def _from_mapping(base: StudyConfig, data: Any) -> StudyConfig:
    allowed = (
        "preset",
        *_SWEEPS,
        *_POSES,
        "side",
        *_VECTORS,
        "rule",
        "gain",
        "seed",
        "strategy",
    )
    d = _table(data, "", allowed)
    changes: dict[str, Any] = {}
    for key in _SWEEPS:
        if key in d:
            s = _table(d[key], key, ("start", "stop", "step"))
            missing = [k for k in ("start", "stop", "step") if k not in s]
            if missing:
                raise InputError(f"{key}: missing {missing[0]!r}, expected start, stop and step")
            changes[key] = _under(key, lambda s=s: Sweep(s["start"], s["stop"], s["step"]))
    for key in _POSES:
        if key in d:
            p = _table(d[key], key, ("rotvec_deg", "translation_mm"))
            was: PoseSpec = getattr(base, key)  # a part not given keeps the base's value
            changes[key] = _under(
                key,
                lambda p=p, was=was: PoseSpec(
                    p.get("rotvec_deg", was.rotvec_deg),
                    p.get("translation_mm", was.translation_mm),
                ),
            )
    for key in _VECTORS:
        if key in d:
            changes[key] = _axis(d[key], key)
    if "rule" in d:
        r = _table(d["rule"], "rule", _RULE_KEYS)
        sweeps = {k: changes.get(k, getattr(base, k)) for k in _SWEEPS}
        vals = {k: getattr(base.rule, k) for k in _RULE_KEYS}
        if "tol_mm" in r:
            vals["tol_mm"] = number(r["tol_mm"], "rule.tol_mm", positive=True)
        if "tol_deg" in r:
            vals["tol_deg"] = number(r["tol_deg"], "rule.tol_deg", above=0.0, below=180.0)
        if "max_iterations" in r:
            vals["max_iterations"] = check_max_iterations(
                r["max_iterations"], "rule.max_iterations", _n_trials(sweeps)
            )
        if "divergence_factor" in r:
            vals["divergence_factor"] = number(
                r["divergence_factor"], "rule.divergence_factor", above=1.0
            )
        if "divergence_lever_mm" in r:
            vals["divergence_lever_mm"] = number(
                r["divergence_lever_mm"], "rule.divergence_lever_mm", non_negative=True
            )
        changes["rule"] = _under("rule", lambda: StopRule(**vals))
    for key in ("side", "gain", "seed", "preset", "strategy"):
        if key in d:
            changes[key] = d[key]  # checked by StudyConfig, which names the key
    return replace(base, **changes)


def config_from_mapping(base: StudyConfig, data: Any, source: str = "config") -> StudyConfig:
    """``base`` with the settings of ``data`` (parsed JSON/TOML) applied, validated.

    Keys: ``n_theta_deg``, ``b0_theta_deg``, ``b0_d_mm``, ``t_theta_deg``, ``t_d_mm`` (each
    ``{start, stop, step}``); ``b0_nominal``, ``t_nominal`` (``{rotvec_deg, translation_mm}``;
    a part not given keeps ``base``'s); ``side``; ``n_axis``, ``b0_axis``, ``t_axis``,
    ``b0_dir``, ``t_dir`` (``[x, y, z]``); ``rule`` (``{tol_mm, tol_deg, max_iterations,
    divergence_factor, divergence_lever_mm}``; keys not given keep ``base``'s); ``gain``;
    ``seed``; ``preset`` (a label). Every error reads ``SOURCE: key.path: what was expected,
    got what``.
    """
    try:
        return _from_mapping(base, data)
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None


class _Duplicated(dict[str, Any]):
    """A JSON object that gave the key ``duplicate`` more than once."""

    duplicate: str = ""


def _pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    duplicate = None
    for k, v in pairs:
        if k in out and duplicate is None:
            duplicate = k
        out[k] = v
    if duplicate is None:
        return out
    marked = _Duplicated(out)
    marked.duplicate = duplicate
    return marked


def _find_duplicate(value: Any, path: str = "") -> str | None:
    """Key path of the first key given twice in a parsed JSON document, or None."""
    if isinstance(value, _Duplicated):
        return f"{path}.{value.duplicate}" if path else value.duplicate
    if isinstance(value, dict):
        for k, v in value.items():
            found = _find_duplicate(v, f"{path}.{k}" if path else k)
            if found:
                return found
    if isinstance(value, list):
        for i, v in enumerate(value):
            found = _find_duplicate(v, f"{path}[{i}]")
            if found:
                return found
    return None


def read_config_file(path: Any) -> Any:
    """The parsed content of a ``.json`` or ``.toml`` study configuration file.

    Raises
    ------
    InputError
        Unreadable file, not UTF-8, a syntax error (with its line), a key given twice, or a
        whole number beyond the range of a float (with its key and line,
        :mod:`trackloop.jsontext`).
    """
    import json
    import tomllib
    from pathlib import Path

    from trackloop import jsontext

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".json", ".toml"):
        raise InputError(f"--config: expected a .json or .toml file, got {p.name}")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise InputError(f"--config: cannot read {p}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(
            f"--config: {p}: expected UTF-8 text, got byte 0x{raw[exc.start]:02x} at "
            f"position {exc.start}"
        ) from None
    if suffix == ".toml":
        try:
            data = tomllib.loads(text)  # refuses a key given twice itself
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"--config: {p}: not valid TOML ({exc})") from None
        except RecursionError:
            raise InputError(f"--config: {p}: not valid TOML (nested too deeply)") from None
        except ValueError as exc:  # a whole number Python refuses to convert
            raise jsontext.refuse_unconvertible(text, f"--config: {p}", exc) from None
        return jsontext.check_whole_numbers(data, text, f"--config: {p}")
    try:
        data = jsontext.loads(text, f"--config: {p}", object_pairs_hook=_pairs)
    except json.JSONDecodeError as exc:
        raise InputError(f"--config: {p}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except RecursionError:
        raise InputError(f"--config: {p}: not valid JSON (nested too deeply)") from None
    dup = _find_duplicate(data)
    if dup is not None:
        raise InputError(f"{p}: {dup}: given twice, expected each key once")
    return data


def load_config(path: Any, base: StudyConfig) -> StudyConfig:
    """Read a study configuration file (``.json`` or ``.toml``) over ``base``.

    Raises
    ------
    InputError
        Unreadable file, not UTF-8, a syntax error (with its line), a key given twice, or a
        bad setting.
    """
    return config_from_mapping(base, read_config_file(path), str(path))
