"""Study configuration: the paper's Table 2 and every choice the paper leaves unstated.

All configs are frozen dataclasses validated on construction; degrees and millimetres appear
here (the edge) and are converted to radians where poses are built.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal, get_args

import numpy as np

from trackloop.errors import InputError
from trackloop.geometry.transforms import PAPER_DIRECTION_V, TRISECTRIX, unit_vector
from trackloop.targeting.stopping import StopRule

Variation = Literal["B0_theta", "B0_d", "T_theta", "T_d"]
VARIATIONS: tuple[Variation, ...] = get_args(Variation)
Side = Literal["right", "left"]
PresetName = Literal["simulation", "experiment"]
PRESETS: tuple[PresetName, ...] = get_args(PresetName)

#: Units of each variation (for labels and files).
UNITS: dict[Variation, str] = {"B0_theta": "deg", "B0_d": "mm", "T_theta": "deg", "T_d": "mm"}


def _vec3(v: Any, name: str) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"{name}: expected three finite numbers x,y,z, got {v!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


def _axis(v: Any, name: str) -> tuple[float, float, float]:
    u = unit_vector(_vec3(v, name), name)
    return (float(u[0]), float(u[1]), float(u[2]))


@dataclass(frozen=True, slots=True)
class Sweep:
    """Values ``start, start + step, ..., stop`` (inclusive), in the variation's unit."""

    start: float
    stop: float
    step: float

    def __post_init__(self) -> None:
        for name in ("start", "stop", "step"):
            if not math.isfinite(getattr(self, name)):
                raise InputError(f"sweep {name}: expected a finite number")
        if self.step <= 0:
            raise InputError(f"sweep step: expected a positive number, got {self.step!r}")
        if self.stop < self.start:
            raise InputError(f"sweep: expected stop >= start, got {self.start}..{self.stop}")

    def values(self) -> np.ndarray:
        n = math.floor((self.stop - self.start) / self.step + 1e-9) + 1
        return np.asarray(self.start + self.step * np.arange(n), dtype=np.float64)


@dataclass(frozen=True, slots=True)
class PoseSpec:
    """A nominal pose: rotation vector in degrees and translation in mm."""

    rotvec_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotvec_deg", _vec3(self.rotvec_deg, "nominal rotvec_deg"))
        object.__setattr__(
            self, "translation_mm", _vec3(self.translation_mm, "nominal translation_mm")
        )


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

    def __post_init__(self) -> None:
        for name in ("n_axis", "b0_axis", "t_axis", "b0_dir", "t_dir"):
            object.__setattr__(self, name, _axis(getattr(self, name), name))
        if self.side not in get_args(Side):
            raise InputError(f"side: expected 'right' or 'left', got {self.side!r}")
        if not (math.isfinite(self.gain) and 0.0 < self.gain < 2.0):
            raise InputError(f"gain: expected a number in (0, 2), got {self.gain!r}")

    def sweep(self, variation: Variation) -> Sweep:
        return {
            "B0_theta": self.b0_theta_deg,
            "B0_d": self.b0_d_mm,
            "T_theta": self.t_theta_deg,
            "T_d": self.t_d_mm,
        }[variation]

    @property
    def n_trials(self) -> int:
        n = len(self.n_theta_deg.values())
        return n * sum(len(self.sweep(v).values()) for v in VARIATIONS)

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
    raise InputError(f"preset: expected one of {', '.join(PRESETS)}, got {name!r}")


_SWEEPS = ("n_theta_deg", "b0_theta_deg", "b0_d_mm", "t_theta_deg", "t_d_mm")
_POSES = ("b0_nominal", "t_nominal")
_VECTORS = ("n_axis", "b0_axis", "t_axis", "b0_dir", "t_dir")
_RULE_KEYS = ("tol_mm", "tol_deg", "max_iterations", "divergence_factor")


def _expect_mapping(value: Any, where: str, keys: tuple[str, ...]) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise InputError(f"{where}: expected a table/object with keys {', '.join(keys)}")
    unknown = sorted(set(value) - set(keys))
    if unknown:
        raise InputError(f"{where}: unknown key {unknown[0]!r}; expected one of {', '.join(keys)}")
    return value


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{where}: expected a number, got {value!r}")
    return float(value)


def config_from_mapping(base: StudyConfig, data: Any, source: str = "config") -> StudyConfig:
    """``base`` with the settings of ``data`` (parsed JSON/TOML) applied, validated.

    Keys: ``n_theta_deg``, ``b0_theta_deg``, ``b0_d_mm``, ``t_theta_deg``, ``t_d_mm`` (each
    ``{start, stop, step}``); ``b0_nominal``, ``t_nominal`` (``{rotvec_deg, translation_mm}``);
    ``side``; ``n_axis``, ``b0_axis``, ``t_axis``, ``b0_dir``, ``t_dir`` (``[x, y, z]``);
    ``rule`` (``{tol_mm, tol_deg, max_iterations, divergence_factor}``); ``gain``; ``seed``;
    ``preset`` (a label). Every error names the key and what was expected.
    """
    allowed = ("preset", *_SWEEPS, *_POSES, "side", *_VECTORS, "rule", "gain", "seed")
    d = _expect_mapping(data, source, allowed)
    changes: dict[str, Any] = {}
    for key in _SWEEPS:
        if key in d:
            s = _expect_mapping(d[key], f"{source}: {key}", ("start", "stop", "step"))
            missing = [k for k in ("start", "stop", "step") if k not in s]
            if missing:
                raise InputError(f"{source}: {key}: missing {missing[0]!r} (start, stop, step)")
            try:
                changes[key] = Sweep(
                    *(_number(s[k], f"{source}: {key}.{k}") for k in ("start", "stop", "step"))
                )
            except InputError as exc:
                raise InputError(f"{source}: {key}: {exc}") from None
    for key in _POSES:
        if key in d:
            p = _expect_mapping(d[key], f"{source}: {key}", ("rotvec_deg", "translation_mm"))
            try:
                changes[key] = PoseSpec(
                    _vec3(p.get("rotvec_deg", (0.0, 0.0, 0.0)), f"{key}.rotvec_deg"),
                    _vec3(p.get("translation_mm", (0.0, 0.0, 0.0)), f"{key}.translation_mm"),
                )
            except (InputError, TypeError, ValueError) as exc:
                raise InputError(f"{source}: {key}: {exc}") from None
    for key in _VECTORS:
        if key in d:
            changes[key] = _axis(d[key], f"{source}: {key}")
    if "rule" in d:
        r = _expect_mapping(d["rule"], f"{source}: rule", _RULE_KEYS)
        vals = {k: getattr(base.rule, k) for k in _RULE_KEYS}
        vals.update(r)
        try:
            changes["rule"] = StopRule(**vals)
        except InputError as exc:
            raise InputError(f"{source}: rule.{exc}") from None
    if "side" in d:
        changes["side"] = d["side"]
    if "gain" in d:
        changes["gain"] = _number(d["gain"], f"{source}: gain")
    if "seed" in d:
        if isinstance(d["seed"], bool) or not isinstance(d["seed"], int) or d["seed"] < 0:
            raise InputError(f"{source}: seed: expected a whole number >= 0, got {d['seed']!r}")
        changes["seed"] = d["seed"]
    if "preset" in d:
        if not isinstance(d["preset"], str) or not d["preset"]:
            raise InputError(f"{source}: preset: expected a name, got {d['preset']!r}")
        changes["preset"] = d["preset"]
    try:
        return replace(base, **changes)
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None


def load_config(path: Any, base: StudyConfig) -> StudyConfig:
    """Read a study configuration file (``.json`` or ``.toml``) over ``base``.

    Raises
    ------
    InputError
        Unreadable file, a syntax error (with its line), or a bad setting.
    """
    import json
    import tomllib
    from pathlib import Path

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"--config: cannot read {p}: {exc.strerror or exc}") from None
    try:
        if p.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        elif p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise InputError(f"--config: expected a .json or .toml file, got {p.name}")
    except json.JSONDecodeError as exc:
        raise InputError(f"--config: {p}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"--config: {p}: not valid TOML ({exc})") from None
    return config_from_mapping(base, data, str(p))
