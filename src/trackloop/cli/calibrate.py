"""``trackloop calibrate`` and ``trackloop simulate-calibration``: the hand-eye / robot-world
calibration from a pose-pair file, and such a file recorded from the digital twin."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from trackloop import __version__
from trackloop.cli import _args
from trackloop.errors import InputError


def register(sub: Any) -> None:
    p = sub.add_parser(
        "calibrate",
        help="estimate X (TCP->tool DRF) and Y (base DRF->base) from a pose-pair file",
        description="Reads a pose-pair file (CSV or JSON, see docs/calibration.md), solves "
        "AX = YB with an OpenCV closed form, refines over all samples and writes the "
        "calibration JSON.",
    )
    p.add_argument("poses", type=Path, help="pose-pair file (.csv or .json)")
    p.add_argument("--out", type=Path, required=True, help="calibration JSON to write")
    p.add_argument(
        "--method",
        default="shah",
        help="closed form: shah, li (robot-world), tsai, park, horaud, andreff, "
        "daniilidis (hand-eye); default shah",
    )
    p.add_argument("--no-refine", action="store_true", help="skip the least-squares refinement")
    p.add_argument(
        "--truth",
        type=Path,
        default=None,
        help="truth file written by simulate-calibration: print the estimate's error",
    )
    p.set_defaults(run=run_calibrate)

    s = sub.add_parser(
        "simulate-calibration",
        help="record a pose-pair file from the digital twin of the lab (and its truth)",
    )
    s.add_argument("--out", type=Path, required=True, help="pose-pair file to write (.csv/.json)")
    s.add_argument("--samples", type=_args.count, default=25, help="valid samples (default 25)")
    s.add_argument(
        "--spread-deg",
        type=_args.positive,
        default=25.0,
        help="joint spread about home, degrees (default 25)",
    )
    s.add_argument(
        "--frames",
        type=_args.count,
        default=100,
        help="tracker frames averaged per sample (default 100)",
    )
    s.add_argument("--errors", default="paper_lwr4plus", help="kinematic-error preset")
    s.add_argument("--seed", type=_args.count, default=0, help="seed of robot and noise")
    s.set_defaults(run=run_simulate_calibration)


def _truth_path(poses: Path) -> Path:
    return poses.with_name(poses.stem + ".truth.json")


def _read_truth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from trackloop.geometry.transforms import check_rigid

    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        X = check_rigid(doc["T_tcp_tool"], f"{path}: T_tcp_tool")
        Y = check_rigid(doc["T_basedrf_base"], f"{path}: T_basedrf_base")
    except OSError as exc:
        raise InputError(f"--truth: cannot read {path}: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(
            f"--truth: {path} is not a truth file (expected JSON with T_tcp_tool and "
            f"T_basedrf_base 4x4): {exc}"
        ) from None
    return X, Y


def run_calibrate(args: argparse.Namespace) -> int:
    from trackloop.calibration import calibrate, parse_method, pose_error
    from trackloop.calibration.io import read_pose_pairs, write_calibration

    t0 = time.perf_counter()
    method = parse_method(args.method)
    truth = _read_truth(args.truth) if args.truth is not None else None
    samples = read_pose_pairs(args.poses)
    cal = calibrate(samples, method, refine=not args.no_refine)
    write_calibration(args.out, cal, source=args.poses)
    print(
        f"trackloop {__version__} calibrate: {cal.n_samples} samples, method {cal.method}"
        f"{', refined' if cal.refined else ''}"
    )
    print(
        f"  residual per sample: rms {cal.residual_mm.rms:.3f} mm / "
        f"{cal.residual_deg.rms:.3f} deg, max {cal.residual_mm.max:.3f} mm / "
        f"{cal.residual_deg.max:.3f} deg"
    )
    for w in cal.warnings:
        print(f"  warning: {w}", file=sys.stderr)
    if truth is not None:
        ex = pose_error(cal.T_tcp_tool, truth[0])
        ey = pose_error(cal.T_basedrf_base, truth[1])
        print(
            f"  error against the truth: X {ex[0]:.3f} mm, {ex[1]:.3f} deg; "
            f"Y {ey[0]:.3f} mm, {ey[1]:.3f} deg"
        )
    print(f"wrote {args.out}  (elapsed {time.perf_counter() - t0:.2f} s)")
    return 0


def run_simulate_calibration(args: argparse.Namespace) -> int:
    from trackloop.atomic import atomic_path
    from trackloop.calibration.io import write_pose_pairs
    from trackloop.models import robot_twin as twin
    from trackloop.models.lab import build_scene
    from trackloop.studies.lab import simulate_calibration_samples

    t0 = time.perf_counter()
    if args.errors not in twin.ACCURACY_PRESETS:
        raise InputError(
            f"--errors: expected one of {', '.join(twin.ACCURACY_PRESETS)}, got {args.errors!r}"
        )
    if args.samples < 3 or args.frames < 1:
        raise InputError("--samples: expected at least 3; --frames: expected at least 1")
    if args.out.suffix.lower() not in (".csv", ".json"):
        raise InputError(f"--out: expected a .csv or .json file name, got {args.out}")
    if not args.out.parent.exists():
        raise InputError(f"--out: folder {args.out.parent} does not exist")
    scene = build_scene()
    errors = twin.ACCURACY_PRESETS[args.errors]
    arm = twin.sample_true_robot(scene.robot, errors, np.random.default_rng([args.seed, 0, 1]))
    samples = simulate_calibration_samples(
        scene,
        arm,
        np.random.default_rng([args.seed, 0, 2]),
        args.samples,
        args.spread_deg,
        args.frames,
        errors.repeat_sigma_mm,
        errors.repeat_sigma_deg,
    )
    config = {
        k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "run"
    }
    write_pose_pairs(
        args.out,
        samples,
        metadata={
            "source": "trackloop simulate-calibration",
            "trackloop_version": __version__,
            "seed": args.seed,
            "config": config,
        },
    )
    truth = {
        "format": "trackloop-calibration-truth",
        "version": 1,
        "trackloop_version": __version__,
        "seed": args.seed,
        "config": {
            k: (str(v) if isinstance(v, Path) else v)
            for k, v in vars(args).items()
            if k not in ("run",)
        },
        "T_tcp_tool": np.asarray(scene.T_tcp_tool).tolist(),
        "T_basedrf_base": np.asarray(scene.T_basedrf_base).tolist(),
    }
    tpath = _truth_path(args.out)
    with atomic_path(tpath) as tmp:
        tmp.write_text(json.dumps(truth, indent=2), encoding="utf-8")
    print(
        f"trackloop {__version__} simulate-calibration: {samples.n} samples from the lab twin "
        f"(seed {args.seed}, {args.frames} frames each)"
    )
    print(f"wrote {args.out} and {tpath}  (elapsed {time.perf_counter() - t0:.2f} s)")
    return 0
