"""``trackloop predict``: before surgery, how the loop will behave (converges? moves? accuracy?).

Parses, calls :mod:`trackloop.targeting.predict`, reports. Degrees and mm here; the JSON key
set (``--json``) is documented in docs/predict.md and fixed by ``tests/cli/test_predict_cli.py``.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

from trackloop.cli import _args
from trackloop.errors import InputError
from trackloop.targeting import predict as pr
from trackloop.targeting.stopping import MAX_ITERATIONS, StopRule

#: Defaults of the options whose presence matters (argparse's default is None so that what the
#: user gave is known; these are filled in after the checks).
DEFAULT_OFFSET_MM = 100.0
DEFAULT_OFFSET_DEG = 0.0

#: Top-level keys of ``--json``, in order (docs/predict.md).
JSON_KEYS = ("trackloop_version", "seed", "inputs", *pr.PREDICTION_KEYS, "elapsed_s")
#: Keys of ``inputs`` and of its ``calibration_error`` / ``initial_residual``.
INPUT_KEYS = ("calibration_error", "initial_residual", "rule", "noise", "samples", "noise_runs")
ERROR_KEYS = (
    "kind",
    "angle_deg",
    "translation_mm",
    "calibration",
    "pose_pairs",
    "resamples",
    "solver",
)
RESIDUAL_KEYS = ("kind", "translation_mm", "rotation_deg")


def _angle_below_180(text: str) -> float:
    v = _args.non_negative(text)
    if v >= 180.0:
        raise argparse.ArgumentTypeError(f"expected an angle in [0, 180) degrees, got {text!r}")
    return v


def _pose6(text: str) -> tuple[float, ...]:
    parts = text.split(",")
    if len(parts) != 6:
        raise argparse.ArgumentTypeError(
            f"expected six numbers rx,ry,rz,x,y,z (rotation vector in degrees, mm), got {text!r}"
        )
    vals = tuple(_args.finite(p.strip()) for p in parts)
    if math.hypot(*vals[:3]) > _args.MAX_ANGLE_DEG:
        raise argparse.ArgumentTypeError(
            f"expected a rotation vector of at most {_args.MAX_ANGLE_DEG:g} degrees, got {text!r}"
        )
    if max(abs(v) for v in vals[3:]) > _args.MAX_LENGTH_MM:
        raise argparse.ArgumentTypeError(
            f"expected translations within ±{_args.MAX_LENGTH_MM:,.0f} mm, got {text!r}"
        )
    return vals


def register(sub: Any) -> None:
    p = sub.add_parser(
        "predict",
        help="predict, before the loop runs, whether it converges, in how many moves and how "
        "accurately (closed form, or a short simulation)",
        description="Predicts the targeting loop from the calibration error (a calibration file "
        "with its pose pairs, bootstrapped; or a bound with the axis unknown), the initial "
        "residual, the stop rule, the gain and the tracker noise. Degrees and mm. The closed "
        "form is used where the law is exact or linear (docs/predict.md), the engine elsewhere.",
    )
    cal = p.add_argument_group("calibration error (one of)")
    cal.add_argument(
        "--calibration",
        type=Path,
        default=None,
        metavar="FILE",
        help="a trackloop calibration file: its uncertainty, by bootstrap of its pose pairs",
    )
    cal.add_argument(
        "--pose-pairs",
        type=Path,
        default=None,
        metavar="FILE",
        help="the pose pairs the calibration was made from (default: the file it records as "
        "its source, if it exists)",
    )
    cal.add_argument(
        "--bootstrap",
        type=_args.count,
        default=pr.DEFAULT_BOOTSTRAP,
        metavar="N",
        help=f"bootstrap resamples, 1 to {pr.MAX_BOOTSTRAP:,}",
    )
    cal.add_argument(
        "--bootstrap-solver",
        choices=pr.BOOTSTRAP_SOLVERS,
        default="batched",
        help="batched Gauss-Newton over all resamples, or refine_calibration per resample "
        "(slower; the same result)",
    )
    cal.add_argument(
        "--error-bound-deg",
        type=_angle_below_180,
        default=None,
        metavar="DEG",
        help="instead of a calibration: its rotation error, axis unknown",
    )
    cal.add_argument(
        "--error-bound-mm",
        type=_args.length_mm_non_negative,
        default=None,
        metavar="MM",
        help="with --error-bound-deg: its translation error (default 0)",
    )
    res = p.add_argument_group("initial residual (offsets, or the two poses)")
    res.add_argument(
        "--offset-mm",
        type=_args.length_mm_non_negative,
        default=None,
        metavar="MM",
        help=f"distance of the start from the target, direction unknown "
        f"(default {DEFAULT_OFFSET_MM:g})",
    )
    res.add_argument(
        "--offset-deg",
        type=_angle_below_180,
        default=None,
        metavar="DEG",
        help=f"rotation of the start from the target, axis unknown "
        f"(default {DEFAULT_OFFSET_DEG:g})",
    )
    res.add_argument(
        "--start-pose",
        type=_pose6,
        default=None,
        metavar="rx,ry,rz,x,y,z",
        help="the tool as the tracker sees it at the start (T_tracker_tool: rotation vector "
        "in degrees, translation in mm)",
    )
    res.add_argument(
        "--target-pose",
        type=_pose6,
        default=None,
        metavar="rx,ry,rz,x,y,z",
        help="the target in the same frame (T_tracker_target)",
    )
    loop = p.add_argument_group("the loop")
    loop.add_argument(
        "--tol-mm",
        type=_args.length_mm_positive,
        default=0.8,
        metavar="MM",
        help="translation threshold of convergence",
    )
    loop.add_argument(
        "--tol-deg",
        type=_args.tol_deg,
        default=0.05,
        metavar="DEG",
        help="rotation threshold of convergence, below 180",
    )
    loop.add_argument(
        "--max-iterations",
        type=_args.count,
        default=100,
        metavar="N",
        help=f"most moves, at most {MAX_ITERATIONS:,}",
    )
    loop.add_argument(
        "--gain", type=_args.gain, default=1.0, help="scaling factor of each correction, in (0, 2)"
    )
    loop.add_argument(
        "--strategy",
        default="paper",
        help="targeting strategy: paper (closed form where the law allows), or adaptive / "
        "refine (simulated by the engine, noise included)",
    )
    noise = p.add_argument_group("tracker noise (one measurement, after averaging)")
    noise.add_argument(
        "--noise-mm",
        type=_args.length_mm_non_negative,
        default=0.0,
        metavar="MM",
        help="standard deviation per axis of the tool's translation (3D RMS = √3 × this)",
    )
    noise.add_argument(
        "--noise-deg",
        type=_args.angle_deg_non_negative,
        default=0.0,
        metavar="DEG",
        help="standard deviation per axis of the tool's rotation vector",
    )
    noise.add_argument(
        "--noise-runs",
        type=_args.count,
        default=pr.DEFAULT_NOISE_RUNS,
        metavar="N",
        help=f"noisy runs of the Monte Carlo, 1 to {pr.MAX_NOISE_RUNS:,}",
    )
    p.add_argument(
        "--samples",
        type=_args.count,
        default=pr.DEFAULT_SAMPLES,
        metavar="N",
        help="random axes / directions drawn where unknown (per bootstrap resample: at most 16), "
        f"1 to {pr.MAX_SAMPLES:,}",
    )
    p.add_argument("--seed", type=_args.count, default=0, metavar="N", help="seed of every draw")
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object (keys in docs/predict.md) instead of the table",
    )
    p.set_defaults(run=run)


def check_args(args: argparse.Namespace) -> None:
    """Refuse a contradictory or oversized request before any work; fill in the defaults."""
    if args.error_bound_mm is not None and args.error_bound_deg is None:
        raise InputError("--error-bound-mm: applies with --error-bound-deg only")
    if args.pose_pairs is not None and args.calibration is None:
        raise InputError("--pose-pairs: applies with --calibration only")
    if args.calibration is None and args.error_bound_deg is None:
        raise InputError(
            "--calibration FILE or --error-bound-deg DEG: expected one of them (the "
            "calibration error), got neither"
        )
    if args.calibration is not None and args.error_bound_deg is not None:
        raise InputError("--error-bound-deg: give a calibration file or a bound, not both")
    poses = (args.start_pose is not None, args.target_pose is not None)
    if any(poses) and not all(poses):
        raise InputError("--start-pose / --target-pose: expected both, got one")
    if all(poses) and (args.offset_mm is not None or args.offset_deg is not None):
        raise InputError("--offset-mm / --offset-deg: give the offsets or the poses, not both")
    _args.check_cap(
        "--max-iterations",
        args.max_iterations,
        MAX_ITERATIONS,
        f"up to {args.max_iterations:,} moves per configuration",
    )
    for opt, value, cap, what in (
        ("--samples", args.samples, pr.MAX_SAMPLES, "random configurations"),
        ("--noise-runs", args.noise_runs, pr.MAX_NOISE_RUNS, "noisy runs of the loop"),
        ("--bootstrap", args.bootstrap, pr.MAX_BOOTSTRAP, "calibrations of resampled pairs"),
    ):
        _args.check_at_least(opt, value, 1)
        _args.check_cap(opt, value, cap, f"{value:,} {what}")
    try:
        args.strategy = pr.check_strategy_name(args.strategy)
    except InputError as exc:
        raise InputError(f"--{exc}") from None
    if args.offset_mm is None:
        args.offset_mm = DEFAULT_OFFSET_MM
    if args.offset_deg is None:
        args.offset_deg = DEFAULT_OFFSET_DEG


def _pose(v: tuple[float, ...]) -> Any:
    import numpy as np

    from trackloop.geometry import transforms as tf

    return tf.pose_from_rotvec(np.radians(v[:3]), v[3:])


def _residual(args: argparse.Namespace) -> pr.InitialResidual:
    if args.start_pose is not None:
        return pr.InitialResidual.from_poses(_pose(args.start_pose), _pose(args.target_pose))
    return pr.InitialResidual.offset(args.offset_mm, math.radians(args.offset_deg))


def _pose_pairs_path(args: argparse.Namespace, source: str | None) -> Path:
    if args.pose_pairs is not None:
        return Path(args.pose_pairs)
    if source:
        for cand in (Path(source), Path(args.calibration).parent / source):
            if cand.is_file():
                return cand
    named = f" (it names {source}, which does not exist)" if source else ""
    raise InputError(
        "--pose-pairs: needed with --calibration, to bootstrap the calibration's uncertainty"
        f"{named}; or give --error-bound-deg instead"
    )


def predict_from_args(args: argparse.Namespace) -> tuple[pr.Prediction, dict[str, Any]]:
    """The prediction and the ``inputs`` record of ``--json``."""
    check_args(args)
    rule = StopRule(args.tol_mm, args.tol_deg, args.max_iterations)
    noise = pr.TrackerNoise(args.noise_mm, math.radians(args.noise_deg))
    residual = _residual(args)
    error: dict[str, Any] = dict.fromkeys(ERROR_KEYS)
    if args.calibration is not None:
        from trackloop.calibration import MAX_SAMPLES, read_calibration, read_pose_pairs

        cal = read_calibration(args.calibration)
        pairs_path = _pose_pairs_path(args, cal.source)
        pairs = read_pose_pairs(pairs_path, max_samples=MAX_SAMPLES)
        try:
            p = pr.predict_from_calibration(
                cal.calibration,
                pairs,
                residual,
                rule,
                args.gain,
                args.strategy,
                noise,
                resamples=args.bootstrap,
                samples_per_resample=min(args.samples, 16),
                noise_runs=args.noise_runs,
                seed=args.seed,
                solver=args.bootstrap_solver,
            )
        except InputError as exc:
            raise InputError(f"--pose-pairs {pairs_path}: {exc}") from None
        assert p.bootstrap is not None
        error.update(
            kind="bootstrap",
            angle_deg=p.bootstrap.error_deg.median,
            translation_mm=p.bootstrap.error_mm.median,
            calibration=str(args.calibration),
            pose_pairs=str(pairs_path),
            resamples=args.bootstrap,
            solver=args.bootstrap_solver,
        )
    else:
        bound_mm = 0.0 if args.error_bound_mm is None else args.error_bound_mm
        p = pr.predict(
            pr.CalibrationError.bound(math.radians(args.error_bound_deg), bound_mm),
            residual,
            rule,
            args.gain,
            args.strategy,
            noise,
            samples=args.samples,
            noise_runs=args.noise_runs,
            seed=args.seed,
        )
        error.update(kind="bound", angle_deg=args.error_bound_deg, translation_mm=bound_mm)
    r = residual.describe()
    inputs = {
        "calibration_error": error,
        "initial_residual": {k: r[k] for k in RESIDUAL_KEYS},
        "rule": {
            "tol_mm": rule.tol_mm,
            "tol_deg": rule.tol_deg,
            "max_iterations": rule.max_iterations,
            "divergence_factor": rule.divergence_factor,
        },
        "noise": {"sigma_mm": args.noise_mm, "sigma_deg": args.noise_deg},
        "samples": args.samples,
        "noise_runs": args.noise_runs,
    }
    return p, inputs


def result_json(p: pr.Prediction, inputs: dict[str, Any], elapsed_s: float, seed: int) -> Any:
    from trackloop import __version__

    body = {
        "trackloop_version": __version__,
        "seed": seed,
        "inputs": inputs,
        **p.as_dict(),
        "elapsed_s": elapsed_s,
    }
    extra: dict[str, str] = {}
    body = _args.finite_or_null(body, extra)  # none expected: every figure is finite or null
    body["reasons"] = {**body["reasons"], **extra}
    return body


def _q(q: pr.Quantiles, spec: str = "g", unit: str = "") -> str:
    def one(x: float | None) -> str:
        return "beyond the cap" if x is None else f"{_args.num(x, spec)}{unit}"

    return f"median {one(q.median)}, 95 % {one(q.p95)}, worst {one(q.max)}"


def _rows(p: pr.Prediction, inputs: dict[str, Any]) -> list[tuple[str, str]]:
    e, r = inputs["calibration_error"], inputs["initial_residual"]
    rows: list[tuple[str, str]] = []
    if e["kind"] == "bound":
        rows.append(
            (
                "calibration error",
                f"at most {e['angle_deg']:g}°, {e['translation_mm']:g} mm, axis unknown",
            )
        )
    else:
        b = p.bootstrap
        assert b is not None
        rows.append(
            (
                "calibration error",
                f"bootstrap of {e['calibration']} ({b.resamples} resamples"
                + (f", {b.failed} failed" if b.failed else "")
                + f"): median {_args.num(b.error_deg.median, '.3g')}° (95 % below "
                f"{_args.num(b.error_deg.p95, '.3g')}°), "
                f"{_args.num(b.error_mm.median, '.3g')} mm (95 % below "
                f"{_args.num(b.error_mm.p95, '.3g')} mm)",
            )
        )
    where = "directions unknown" if r["kind"] == "offset" else "from the start and target poses"
    rows.append(
        (
            "initial residual",
            f"{r['translation_mm']:.4g} mm, {r['rotation_deg']:.4g}° ({where})",
        )
    )
    counts = p.trials.regime_counts()
    rows.append(
        (
            "method",
            f"{p.method} over {p.trials.n:,} configuration" + ("s" if p.trials.n != 1 else "")
            + " (" + ", ".join(f"{v:,} {k}" for k, v in counts.items() if v) + ")",
        )
    )  # fmt: skip
    c = p.contraction
    rows.append(
        (
            "contraction per move",
            f"{c['perpendicular']:.4g} perpendicular to the error's axis, "
            f"{c['along_axis']:.4g} along it",
        )
    )
    rule = p.rule
    rows.append(
        (
            "converges (noise-free)",
            ("yes" if p.converges else "no")
            + f": {100 * p.converged_fraction:.4g} % of configurations within "
            f"{rule.max_iterations} moves",
        )
    )
    rows.append(("moves (noise-free)", _q(p.moves)))
    fin = p.as_dict()
    rows.append(
        (
            "final residual (noise-free)",
            f"median {_args.num(fin['final_mm']['median'], '.3g')} mm, "
            f"{_args.num(fin['final_deg']['median'], '.3g')}°",
        )
    )
    n = p.noise
    if n is not None:
        rows.append(
            (
                "with tracker noise",
                f"σ {n.sigma_mm:g} mm, {n.sigma_deg:g}° per axis, {n.runs:,} seeded runs: "
                f"{100 * n.converged_fraction:.4g} % converge",
            )
        )
        rows.append(("  moves", _q(n.moves)))
        rows.append(("  true final translation", _q(n.true_mm, ".3g", " mm")))
        rows.append(("  true final rotation", _q(n.true_deg, ".3g", "°")))
        if n.within_tolerance_fraction is not None:
            rows.append(
                (
                    "  truly within thresholds",
                    f"{100 * n.within_tolerance_fraction:.4g} % of the converged runs "
                    f"(< {rule.tol_mm:g} mm and < {rule.tol_deg:g}°)",
                )
            )
    b = p.bootstrap
    if b is not None:
        rows.append(
            (
                "over the calibration's uncertainty",
                f"{100 * b.converged_fraction:.4g} % of resamples converge; worst moves per "
                f"resample: 5 % {_args.num(b.moves.p5, 'g')}, median "
                f"{_args.num(b.moves.median, 'g', 'beyond the cap')}, 95 % "
                f"{_args.num(b.moves.p95, 'g', 'beyond the cap')}",
            )
        )
    for k, why in p.reasons.items():
        rows.append((f"note ({k})", why))
    return rows


def run(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    p, inputs = predict_from_args(args)
    elapsed = time.perf_counter() - started
    if args.json:
        print(_args.dumps(result_json(p, inputs, elapsed, args.seed)))
        return 0
    from rich.table import Table

    table = Table(title="trackloop predict: the loop before it runs", show_header=False)
    table.add_column("quantity", overflow="fold")  # a narrow terminal: wrapped, never cut
    table.add_column("prediction", overflow="fold")
    for name, value in _rows(p, inputs):
        table.add_row(name, value)
    console = _args.console(markup=False)
    console.print(table)
    console.print(f"seed {args.seed}; elapsed {elapsed:.2f} s")
    return 0
