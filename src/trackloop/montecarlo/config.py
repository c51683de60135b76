"""The configuration of a Monte Carlo study (``trackloop study --config FILE``), validated.

A TOML or JSON file with the tables ``[study]`` (model, seed, chunk size, trials), ``[analysis]``
(what the summary computes), ``[setup]`` (the lab model's robot, tracker and DRFs),
``[paper]`` (the paper model's nominal poses) and ``[inputs]`` (a distribution per input).
docs/monte-carlo.md lists every key. Every error names the file and the key path once, says what
was expected and what was given (``study.toml: inputs.calibration_error.angle_deg.low:
expected a number in [0, 360], got "x"``).

The *simulation* part of a config (everything that changes a trial's outcome: model, setup,
inputs, seed, chunk size) is hashed (:attr:`MonteCarloConfig.config_hash`); a result store
holds one hash. The number of trials and the ``[analysis]`` table are not part of it: a study
can be extended, or summarised again differently, in the same folder.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from trackloop.errors import InputError
from trackloop.models import robot_twin as twin
from trackloop.models.lab import LabLayout, build_scene
from trackloop.montecarlo import distributions as dist
from trackloop.montecarlo.distributions import (
    Direction,
    Distribution,
    Fixed,
    Grid,
    Kind,
    RandomDirection,
    show,
)
from trackloop.studies.config import (
    MAX_ANGLE_DEG,
    MAX_FRAMES,
    MAX_LABEL,
    MAX_LENGTH_MM,
    PoseSpec,
    read_config_file,
)
from trackloop.targeting.stopping import MAX_ITERATIONS

Model = Literal["lab", "paper"]
ArmDraw = Literal["per_trial", "one"]
IntervalMethod = Literal["wilson", "clopper-pearson"]

#: Version of the trial recipe (streams, columns, pose building); part of the config hash, so
#: a store written by another recipe is never resumed with this one.
RECIPE = "trackloop-montecarlo-1"

#: Caps, checked before any work (docs/monte-carlo.md, "Caps").
MAX_CHUNK_SIZE = 1_000_000
MAX_CHUNKS = 100_000
MAX_TRIALS = 10_000_000_000
MAX_GRID_POINTS = 1_000_000_000
MAX_NOISE_SCALE = 1_000.0
MAX_RESAMPLES = 10_000
MIN_RESAMPLES = 10

DEFAULT_TRIALS = 10_000
DEFAULT_CHUNK_SIZE = 1_000
DEFAULT_QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95, 0.99)


def available_strategies() -> tuple[str, ...]:
    """The names the ``strategy`` input accepts: those of
    ``trackloop.targeting.strategies.Strategy`` when that module exists and both engines take
    a ``strategy=`` keyword; else ``("paper",)``, the paper's law (eqs. 2-6), which the
    engines run without one."""
    from trackloop.montecarlo import strategy

    return strategy.names()


@dataclass(frozen=True, slots=True)
class InputSpec:
    """One scalar input: its key under ``[inputs]``, its column in the trial rows, the values
    it takes, its default, and whether it is *batch-level* (trials that share its value run
    through the engine as one batch: it must take finitely many values)."""

    key: str
    column: str
    kind: Kind
    default: Any
    unit: str = ""
    batch: bool = False
    lab_only: bool = False


_ANGLE = Kind(0.0, MAX_ANGLE_DEG)
_LENGTH = Kind(0.0, MAX_LENGTH_MM)


def _specs() -> tuple[InputSpec, ...]:
    out: list[InputSpec] = []
    for part, prefix in (
        ("calibration_error", "cal"),
        ("start_offset", "start"),
        ("target_offset", "target"),
    ):
        out.append(InputSpec(f"{part}.angle_deg", f"{prefix}_angle_deg", _ANGLE, 0.0, "deg"))
        out.append(InputSpec(f"{part}.translation_mm", f"{prefix}_trans_mm", _LENGTH, 0.0, "mm"))
    out += [
        InputSpec(
            "tracker_noise_scale",
            "noise_scale",
            Kind(0.0, MAX_NOISE_SCALE),
            1.0,
            batch=True,
            lab_only=True,
        ),
        InputSpec(
            "frames", "frames", Kind(1, MAX_FRAMES, whole=True), 100, batch=True, lab_only=True
        ),
        InputSpec(
            "arm_errors",
            "arm_errors",
            Kind(names=tuple(twin.ACCURACY_PRESETS)),
            "paper_lwr4plus",
            batch=True,
            lab_only=True,
        ),
        InputSpec("strategy", "strategy", Kind(names=("paper",)), "paper", batch=True),
        InputSpec(
            "tol_mm", "tol_mm", Kind(0.0, MAX_LENGTH_MM, low_open=True), 0.8, "mm", batch=True
        ),
        InputSpec("tol_deg", "tol_deg", Kind(0.0, 180.0, True, True), 0.05, "deg", batch=True),
        InputSpec(
            "max_iterations", "max_iterations", Kind(0, MAX_ITERATIONS, whole=True), 100, batch=True
        ),
        InputSpec("gain", "gain", Kind(0.0, 2.0, True, True), 1.0, batch=True),
    ]
    return tuple(out)


#: Every scalar input, in the canonical order (grids enumerate in it, last fastest; each
#: input has its own random stream, numbered by its place here).
INPUT_SPECS: tuple[InputSpec, ...] = _specs()
SPECS_BY_KEY: dict[str, InputSpec] = {s.key: s for s in INPUT_SPECS}
BATCH_KEYS: tuple[str, ...] = tuple(s.key for s in INPUT_SPECS if s.batch)
PERTURBATIONS = ("calibration_error", "start_offset", "target_offset")
_DIRECTION_KEYS = ("axis", "direction")


def spec_for(key: str) -> InputSpec:
    s = SPECS_BY_KEY[key]
    if key == "strategy":
        return InputSpec(s.key, s.column, Kind(names=available_strategies()), s.default, batch=True)
    return s


@dataclass(frozen=True, slots=True)
class Bootstrap:
    """The calibration error drawn from a calibration's bootstrap: the pose pairs are
    resampled with replacement ``resamples`` times, each resample calibrated with the file's
    method, and ``N_b = X_full X_b⁻¹`` (so that ``X_b = N_b⁻¹ X_full``, the form of
    ``X* = N⁻¹ X``) is one draw of ``N``; each trial takes one ``N_b`` at random.

    ``calibration`` and ``pairs`` are resolved paths; their contents' SHA-256 enter the config
    hash (not the paths).
    """

    calibration: Path
    pairs: Path
    resamples: int
    calibration_sha256: str
    pairs_sha256: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "calibration": str(self.calibration),
            "pairs": str(self.pairs),
            "resamples": self.resamples,
            "calibration_sha256": self.calibration_sha256,
            "pairs_sha256": self.pairs_sha256,
        }


@dataclass(frozen=True, slots=True)
class Analysis:
    """What the summary computes; not part of the config hash."""

    k_max: int | None = None  # None: the largest max_iterations
    confidence: float = 0.95
    interval: IntervalMethod = "wilson"
    target_width: float | None = None
    success_k: int | None = None  # None: k_max
    quantiles: tuple[float, ...] = DEFAULT_QUANTILES
    bins: int = 10
    fit_max_trials: int = 200_000


@dataclass(frozen=True)
class MonteCarloConfig:
    """A validated study. Build it with :func:`config_from_mapping` or :func:`load_config`.

    ``inputs`` maps every key of :data:`INPUT_SPECS` to its distribution; ``directions`` maps
    ``"calibration_error.axis"`` etc. to a direction; ``bootstrap`` replaces the calibration
    error's four entries when set.
    """

    model: Model = "lab"
    seed: int = 0
    chunk_size: int = DEFAULT_CHUNK_SIZE
    trials: int = DEFAULT_TRIALS
    side: Literal["right", "left"] = "right"
    label: str = "study"
    layout: LabLayout = field(default_factory=LabLayout)
    arm: ArmDraw = "per_trial"
    b0_nominal: PoseSpec = field(default_factory=PoseSpec)
    t_nominal: PoseSpec = field(default_factory=lambda: PoseSpec(translation_mm=(0.0, 0.0, 100.0)))
    inputs: dict[str, Distribution] = field(default_factory=dict)
    directions: dict[str, Direction] = field(default_factory=dict)
    bootstrap: Bootstrap | None = None
    analysis: Analysis = field(default_factory=Analysis)
    trials_given: bool = False

    def __post_init__(self) -> None:
        full: dict[str, Distribution] = {s.key: Fixed(s.default) for s in INPUT_SPECS}
        full.update(self.inputs)
        object.__setattr__(self, "inputs", full)
        dirs: dict[str, Direction] = {
            f"{p}.{d}": RandomDirection() for p in PERTURBATIONS for d in _DIRECTION_KEYS
        }
        dirs.update(self.directions)
        object.__setattr__(self, "directions", dirs)

    # --- grids ---------------------------------------------------------------------------

    @property
    def grid_keys(self) -> tuple[str, ...]:
        """The inputs swept as grids, in the canonical order (the last varies fastest)."""
        return tuple(s.key for s in INPUT_SPECS if isinstance(self.inputs[s.key], Grid))

    @property
    def grid_sizes(self) -> tuple[int, ...]:
        return tuple(len(self.inputs[k].support() or ()) for k in self.grid_keys)

    @property
    def grid_points(self) -> int:
        return math.prod(self.grid_sizes)

    # --- trials --------------------------------------------------------------------------

    def n_chunks(self, trials: int | None = None) -> int:
        """Chunks of a run of ``trials`` trials (default the config's): whole chunks, so
        the last trial count is rounded up to a multiple of ``chunk_size``."""
        n = self.trials if trials is None else trials
        return -(-n // self.chunk_size)

    @property
    def k_max(self) -> int:
        """``K`` of P(converged within k moves), k = 1..K."""
        if self.analysis.k_max is not None:
            return self.analysis.k_max
        support = self.inputs["max_iterations"].support() or (MAX_ITERATIONS,)
        return max(1, *(int(v) for v in support))

    @property
    def success_k(self) -> int:
        return self.analysis.success_k if self.analysis.success_k is not None else self.k_max

    def varying(self) -> tuple[str, ...]:
        """The scalar inputs that are not fixed (the bootstrap's angle and translation
        included), in the canonical order."""
        out = []
        for s in INPUT_SPECS:
            from_bootstrap = self.bootstrap is not None and s.key.startswith("calibration_error.")
            if from_bootstrap or not isinstance(self.inputs[s.key], Fixed):
                out.append(s.key)
        return tuple(out)

    # --- records -------------------------------------------------------------------------

    def simulation_dict(self) -> dict[str, Any]:
        """Everything that changes a trial's outcome (hashed)."""
        d: dict[str, Any] = {
            "recipe": RECIPE,
            "model": self.model,
            "seed": self.seed,
            "chunk_size": self.chunk_size,
            "side": self.side,
        }
        if self.model == "lab":
            d["setup"] = {**asdict(self.layout), "arm": self.arm}
        else:
            d["paper"] = {
                "b0_nominal": asdict(self.b0_nominal),
                "t_nominal": asdict(self.t_nominal),
            }
        inputs: dict[str, Any] = {}
        for s in INPUT_SPECS:
            if self.model == "paper" and s.lab_only:
                continue
            if self.bootstrap is not None and s.key.startswith("calibration_error."):
                continue
            inputs[s.key] = dist.to_dict(self.inputs[s.key])
        for k, v in self.directions.items():
            if self.bootstrap is not None and k.startswith("calibration_error."):
                continue
            inputs[k] = dist.direction_to_dict(v)
        if self.bootstrap is not None:
            b = self.bootstrap
            inputs["calibration_error.bootstrap"] = {
                "resamples": b.resamples,
                "calibration_sha256": b.calibration_sha256,
                "pairs_sha256": b.pairs_sha256,
            }
        d["inputs"] = inputs
        return d

    @property
    def config_hash(self) -> str:
        """SHA-256 of :meth:`simulation_dict` as canonical JSON."""
        text = json.dumps(self.simulation_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    def to_dict(self) -> dict[str, Any]:
        """The whole config (simulation part, trials, label, analysis, file paths)."""
        d = self.simulation_dict()
        d["trials"] = self.trials
        d["label"] = self.label
        d["analysis"] = {
            **asdict(self.analysis),
            "quantiles": list(self.analysis.quantiles),
            "k_max": self.k_max,
            "success_k": self.success_k,
        }
        if self.bootstrap is not None:
            d["inputs"]["calibration_error.bootstrap"] = self.bootstrap.to_dict()
        return d


# ---------------------------------------------------------------------------------------------
# Parsing
# ---------------------------------------------------------------------------------------------

_TOP = ("study", "analysis", "setup", "paper", "inputs")
_STUDY = ("model", "seed", "chunk_size", "trials", "side", "label")
_ANALYSIS = tuple(f.name for f in fields(Analysis))
_SETUP = (*(f.name for f in fields(LabLayout)), "arm")
_INPUTS = (*PERTURBATIONS, *(s.key for s in INPUT_SPECS if "." not in s.key))
_PERTURBATION = ("angle_deg", "axis", "translation_mm", "direction", "bootstrap")


def _choice_of(value: Any, path: str, options: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in options:
        raise InputError(
            f"{path}: expected one of {', '.join(show(o) for o in options)}, got {show(value)}"
        )
    return value


def _study(d: dict[str, Any], changes: dict[str, Any]) -> None:
    s = dist.table(d, "study", _STUDY)
    if "model" in s:
        changes["model"] = _choice_of(s["model"], "study.model", ("lab", "paper"))
    if "seed" in s:
        changes["seed"] = dist.whole(s["seed"], "study.seed", 0)
    if "chunk_size" in s:
        changes["chunk_size"] = dist.whole(s["chunk_size"], "study.chunk_size", 1, MAX_CHUNK_SIZE)
    if "trials" in s:
        changes["trials"] = dist.whole(s["trials"], "study.trials", 1, MAX_TRIALS)
        changes["trials_given"] = True
    if "side" in s:
        changes["side"] = _choice_of(s["side"], "study.side", ("right", "left"))
    if "label" in s:
        v = s["label"]
        if not isinstance(v, str) or not 0 < len(v) <= MAX_LABEL or not v.isprintable():
            raise InputError(
                f"study.label: expected a text of 1 to {MAX_LABEL} printable characters, "
                f"got {show(v)}"
            )
        changes["label"] = v


def _analysis(d: Any) -> Analysis:
    a = dist.table(d, "analysis", _ANALYSIS)
    vals: dict[str, Any] = {}
    if "k_max" in a:
        vals["k_max"] = dist.whole(a["k_max"], "analysis.k_max", 1, MAX_ITERATIONS)
    if "success_k" in a:
        vals["success_k"] = dist.whole(a["success_k"], "analysis.success_k", 1, MAX_ITERATIONS)
    if "confidence" in a:
        vals["confidence"] = dist.number(
            a["confidence"],
            "analysis.confidence",
            low=0.0,
            high=1.0,
            low_open=True,
            high_open=True,
        )
    if "interval" in a:
        vals["interval"] = _choice_of(
            a["interval"], "analysis.interval", ("wilson", "clopper-pearson")
        )
    if "target_width" in a:
        vals["target_width"] = dist.number(
            a["target_width"], "analysis.target_width", low=0.0, high=1.0, low_open=True
        )
    if "quantiles" in a:
        q = a["quantiles"]
        if not isinstance(q, list) or not q:
            raise InputError(
                f"analysis.quantiles: expected a non-empty list of numbers in [0, 1], got {show(q)}"
            )
        vals["quantiles"] = tuple(
            dist.number(x, f"analysis.quantiles[{i}]", low=0.0, high=1.0) for i, x in enumerate(q)
        )
    if "bins" in a:
        vals["bins"] = dist.whole(a["bins"], "analysis.bins", 2, 1000)
    if "fit_max_trials" in a:
        vals["fit_max_trials"] = dist.whole(
            a["fit_max_trials"], "analysis.fit_max_trials", 10, 10_000_000
        )
    return Analysis(**vals)


def _vec(value: Any, path: str, n: int | None = 3) -> tuple[float, ...]:
    if not isinstance(value, list) or (n is not None and len(value) != n):
        what = f"a list of {n} numbers" if n else "a list of numbers"
        raise InputError(f"{path}: expected {what}, got {show(value)}")
    return tuple(dist.number(c, f"{path}[{i}]") for i, c in enumerate(value))


def _setup(d: Any, changes: dict[str, Any]) -> None:
    """``[setup]``: the fields of :class:`~trackloop.models.lab.LabLayout` (each read as the
    kind of its default: a name, a number, or a list of numbers) and ``arm``."""
    s = dist.table(d, "setup", _SETUP)
    defaults = LabLayout()
    kw: dict[str, Any] = {}
    for key, v in s.items():
        if key == "arm":
            changes["arm"] = _choice_of(v, "setup.arm", ("per_trial", "one"))
            continue
        default = getattr(defaults, key)
        if isinstance(default, str):
            if not isinstance(v, str):
                raise InputError(f"setup.{key}: expected a name, got {show(v)}")
            kw[key] = v
        elif isinstance(default, tuple):
            kw[key] = _vec(v, f"setup.{key}", None if key == "q_home_deg" else len(default))
        else:
            kw[key] = dist.number(v, f"setup.{key}")
    try:
        layout = LabLayout(**kw)
        build_scene(layout)  # joint limits of q_home, DRF names
    except InputError as exc:
        text = str(exc)
        if text.startswith("DRF shape"):  # build_scene's wording names no key
            which = "tool_drf" if repr(kw.get("tool_drf")) in text else "base_drf"
            raise InputError(f"setup.{which}: {text}") from None
        raise InputError(f"setup.{text}") from None
    changes["layout"] = layout


def _paper(d: Any, changes: dict[str, Any]) -> None:
    p = dist.table(d, "paper", ("b0_nominal", "t_nominal"))
    for key in ("b0_nominal", "t_nominal"):
        if key not in p:
            continue
        t = dist.table(p[key], f"paper.{key}", ("rotvec_deg", "translation_mm"))
        was: PoseSpec = getattr(MonteCarloConfig(), key)  # a part not given keeps the default
        try:
            changes[key] = PoseSpec(
                t.get("rotvec_deg", was.rotvec_deg), t.get("translation_mm", was.translation_mm)
            )
        except InputError as exc:
            raise InputError(f"paper.{key}.{exc}") from None


def _file(value: Any, path: str, base: Path, expected: str) -> Path:
    """The existing regular file ``value`` names (relative to ``base``); ``expected`` says
    what it should be, for the message where it is something else (a folder, a device)."""
    if not isinstance(value, str) or not value:
        raise InputError(f"{path}: expected a file name, got {show(value)}")
    p = Path(value)
    p = p if p.is_absolute() else base / p
    if not p.is_file():
        from trackloop.atomic import describe

        what = describe(p)
        if what is None:
            raise InputError(f"{path}: no such file {p}")
        raise InputError(f"{path}: {p} is {what}, not a file: expected {expected}")
    return p


def _sha256(p: Path, path: str) -> str:
    try:
        return hashlib.sha256(p.read_bytes()).hexdigest()
    except OSError as exc:
        raise InputError(f"{path}: cannot read {p}: {exc.strerror or exc}") from None


def _bootstrap(value: Any, path: str, base: Path) -> Bootstrap:
    from trackloop.calibration import read_calibration

    b = dist.table(value, path, ("calibration", "pairs", "resamples"), ("calibration",))
    cal = _file(
        b["calibration"],
        f"{path}.calibration",
        base,
        "a calibration file written by trackloop calibrate",
    )
    try:
        cf = read_calibration(cal)
    except InputError as exc:
        raise InputError(f"{path}.calibration: {exc}") from None
    if "pairs" in b:
        pairs = _file(b["pairs"], f"{path}.pairs", base, "a pose-pair file (.csv or .json)")
    else:
        if not cf.source:
            raise InputError(
                f"{path}.pairs: missing, and the calibration file names no source pose pairs"
            )
        src = Path(cf.source)
        candidates = [src] if src.is_absolute() else [cal.parent / src, base / src, src]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise InputError(
                f"{path}.pairs: missing, and the calibration's source {show(cf.source)} is not "
                'found beside it: give pairs = "FILE"'
            )
        pairs = found
    resamples = 200
    if "resamples" in b:
        resamples = dist.whole(b["resamples"], f"{path}.resamples", MIN_RESAMPLES, MAX_RESAMPLES)
    return Bootstrap(
        cal.resolve(),
        pairs.resolve(),
        resamples,
        _sha256(cal, f"{path}.calibration"),
        _sha256(pairs, f"{path}.pairs"),
    )


def _inputs(d: Any, model: str, base: Path, changes: dict[str, Any]) -> None:
    ins = dist.table(d, "inputs", _INPUTS)
    inputs: dict[str, Distribution] = {}
    directions: dict[str, Direction] = {}
    for key, value in ins.items():
        if key in PERTURBATIONS:
            t = dist.table(value, f"inputs.{key}", _PERTURBATION)
            if "bootstrap" in t:
                if key != "calibration_error":
                    raise InputError(
                        f"inputs.{key}.bootstrap: only the calibration error has a bootstrap"
                    )
                others = [k for k in t if k != "bootstrap"]
                if others:
                    raise InputError(
                        f"inputs.{key}.{others[0]}: not with bootstrap (the bootstrap draws the "
                        "whole calibration error)"
                    )
                changes["bootstrap"] = _bootstrap(t["bootstrap"], f"inputs.{key}.bootstrap", base)
                continue
            for sub, v in t.items():
                full = f"{key}.{sub}"
                if sub in _DIRECTION_KEYS:
                    directions[full] = dist.parse_direction(v, f"inputs.{full}")
                else:
                    inputs[full] = dist.parse(v, f"inputs.{full}", spec_for(full).kind)
            continue
        spec = spec_for(key)
        if model == "paper" and spec.lab_only:
            raise InputError(f'inputs.{key}: applies to the lab model only (study.model = "paper")')
        d_ = dist.parse(value, f"inputs.{key}", spec.kind)
        if spec.batch and not dist.is_discrete(d_):
            raise InputError(
                f"inputs.{key}: a continuous distribution needs round_to (trials that share a "
                f"value of {key} run as one batch), got {show(value)}"
            )
        inputs[key] = d_
    changes["inputs"] = inputs
    changes["directions"] = directions


def config_from_mapping(
    data: Any, source: str = "config", base_dir: Path | None = None
) -> MonteCarloConfig:
    """A validated config from parsed TOML/JSON ``data``; relative file names (a bootstrap's
    calibration and pose pairs) are taken from ``base_dir`` (default the working folder).

    Raises
    ------
    InputError
        ``SOURCE: key.path: expected ..., got ...`` for the first bad setting.
    """
    try:
        return _from_mapping(data, base_dir if base_dir is not None else Path("."))
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None


def _from_mapping(data: Any, base: Path) -> MonteCarloConfig:
    d = dist.table(data, "", _TOP)
    changes: dict[str, Any] = {}
    if "study" in d:
        _study(d["study"], changes)
    model = changes.get("model", "lab")
    if "setup" in d:
        if model != "lab":
            raise InputError('setup: applies to the lab model only (study.model = "paper")')
        _setup(d["setup"], changes)
    if "paper" in d:
        if model != "paper":
            raise InputError(f'paper: applies to the paper model only (study.model = "{model}")')
        _paper(d["paper"], changes)
    if "analysis" in d:
        changes["analysis"] = _analysis(d["analysis"])
    if "inputs" in d:
        _inputs(d["inputs"], model, base, changes)
    cfg = MonteCarloConfig(**changes)
    _check_sizes(cfg)
    return cfg


def _check_sizes(cfg: MonteCarloConfig) -> None:
    points = cfg.grid_points
    if points > MAX_GRID_POINTS:
        sizes = " x ".join(f"{n:,}" for n in cfg.grid_sizes)
        raise InputError(
            f"inputs: the grids hold {points:,} points ({sizes}); at most {MAX_GRID_POINTS:,}"
        )
    if not cfg.trials_given and cfg.grid_keys:
        object.__setattr__(cfg, "trials", points)  # one pass over the grid by default
    check_trials(cfg, cfg.trials, "study.trials")
    a = cfg.analysis
    if a.success_k is not None and a.success_k > cfg.k_max:
        raise InputError(
            f"analysis.success_k: expected at most k_max ({cfg.k_max}), got {a.success_k}"
        )


def check_trials(cfg: MonteCarloConfig, trials: int, name: str) -> None:
    """Refuse a trial count whose chunks exceed :data:`MAX_CHUNKS`."""
    if trials > MAX_TRIALS:
        raise InputError(f"{name}: at most {MAX_TRIALS:,} trials, got {trials:,}")
    chunks = cfg.n_chunks(trials)
    if chunks > MAX_CHUNKS:
        raise InputError(
            f"{name}: {trials:,} trials make {chunks:,} chunks of {cfg.chunk_size:,}; at most "
            f"{MAX_CHUNKS:,} chunks: raise study.chunk_size"
        )


def load_config(path: str | Path) -> MonteCarloConfig:
    """Read and validate a study file (``.toml`` or ``.json``); relative file names inside it
    are taken from the file's folder.

    Raises
    ------
    InputError
        Unreadable file, syntax error, a key given twice, or a bad setting (naming the file
        and the key path).
    """
    p = Path(path)
    return config_from_mapping(read_config_file(p), str(path), p.parent)
