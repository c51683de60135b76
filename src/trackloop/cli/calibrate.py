"""``trackloop calibrate`` and ``trackloop simulate-calibration``: the hand-eye / robot-world
calibration from a pose-pair file, and such a file recorded from the digital twin."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from trackloop import __version__
from trackloop.cli import _args
from trackloop.cli._out import out_path
from trackloop.errors import InputError

#: Caps of ``simulate-calibration`` (documented in docs/calibration.md): samples as many as
#: ``calibrate`` takes (trackloop.calibration.MAX_SAMPLES); frames averaged per sample, the
#: lab study's cap (a DRF held static for 10,000 frames is 2 s at the Certus' 4,600 Hz).
MAX_SIMULATED_SAMPLES = 100_000
MAX_FRAMES = 10_000
# Measured (simulate-calibration --samples 100000: 6.2 s, 42 MB of CSV): for the size estimate
# of a refusal. Bytes per sample of the written file, seconds per sample of the whole run.
_BYTES_PER_SAMPLE = {".csv": 420, ".json": 1_100}
_SECONDS_PER_SAMPLE = 7e-5


def register(sub: Any) -> None:
    p = sub.add_parser(
        "calibrate",
        help="estimate X (TCP->tool DRF) and Y (base DRF->base) from a pose-pair file",
        description="Reads a pose-pair file (CSV or JSON, see docs/calibration.md), checks it "
        "(units, swapped or inverted poses, motion diversity), solves AX = YB with an OpenCV "
        "closed form, refines over all samples and writes the calibration JSON.",
    )
    p.add_argument(
        "poses",
        type=Path,
        help="pose-pair file (.csv or .json; at most 100,000 samples)",
    )
    p.add_argument(
        "--out",
        type=out_path,
        required=True,
        help="calibration JSON to write (required; not the poses or --truth file; "
        "/dev/null discards it)",
    )
    p.add_argument(
        "--method",
        default="shah",
        help="closed form: shah, li (robot-world), tsai, park, horaud, andreff, "
        "daniilidis (hand-eye) (default shah)",
    )
    p.add_argument(
        "--no-refine",
        action="store_true",
        help="skip the least-squares refinement (default: refine)",
    )
    p.add_argument(
        "--truth",
        type=Path,
        default=None,
        help="truth file written by simulate-calibration: print the estimate's error "
        "(default none)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="calibrate data that look wrong in a typical way (one side in metres, tcp_ and "
        "tool_ columns swapped, inverted poses); each refusal is kept as a warning in the "
        "calibration file (default: refuse)",
    )
    p.set_defaults(run=run_calibrate)

    s = sub.add_parser(
        "simulate-calibration",
        help="record a pose-pair file from the digital twin of the lab (and its truth)",
        description="Records pose pairs from the digital twin of the lab (KUKA LWR 4+ with "
        "kinematic errors, Optotrak Certus) and writes them with a truth file "
        "(<out stem>.truth.json) holding the true X and Y. An existing truth file is "
        "replaced only if this command wrote it for the same pose-pair file name.",
    )
    s.add_argument(
        "--out",
        type=out_path,
        required=True,
        help="pose-pair file to write, .csv or .json (required; the truth file goes beside it)",
    )
    s.add_argument(
        "--samples",
        type=_args.count,
        default=25,
        help=f"valid samples, 3 to {MAX_SIMULATED_SAMPLES:,} (default 25)",
    )
    s.add_argument(
        "--spread-deg",
        type=_args.positive,
        default=25.0,
        help="joint spread about home, degrees, below 180 (default 25)",
    )
    s.add_argument(
        "--frames",
        type=_args.count,
        default=100,
        help=f"tracker frames averaged per sample, 1 to {MAX_FRAMES:,} (default 100)",
    )
    s.add_argument(
        "--errors",
        default="paper_lwr4plus",
        help="kinematic-error preset: paper_lwr4plus or ideal (default paper_lwr4plus)",
    )
    s.add_argument(
        "--seed", type=_args.count, default=0, help="seed of robot and noise (default 0)"
    )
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


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _check_out_file(out: Path) -> None:
    """An output file name, before any work: its folder exists, and it is a file name (or a
    device or FIFO to write into: trackloop.atomic.check_output_file)."""
    from trackloop.atomic import check_output_file

    folder = out.parent if str(out.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"--out: folder {folder} does not exist")
    check_output_file(out, "--out")


def run_calibrate(args: argparse.Namespace) -> int:
    from trackloop.atomic import output_lock, refuse_overwriting_inputs
    from trackloop.calibration import MAX_SAMPLES, calibrate, parse_method, pose_error
    from trackloop.calibration.io import read_pose_pairs, write_calibration

    t0 = time.perf_counter()
    method = parse_method(args.method)
    refuse_overwriting_inputs({"--out": args.out}, {"poses": args.poses, "--truth": args.truth})
    _check_out_file(args.out)
    with output_lock(args.out):  # a second run into the same --out is refused meanwhile
        truth = _read_truth(args.truth) if args.truth is not None else None
        samples = read_pose_pairs(args.poses, max_samples=MAX_SAMPLES)
        cal = calibrate(samples, method, refine=not args.no_refine, force=args.force)
        write_calibration(args.out, cal, source=args.poses)
    d = cal.diversity
    stations = "" if d.n_stations in (None, cal.n_samples) else f" at {d.n_stations:,} stations"
    print(
        f"trackloop {__version__} calibrate: {cal.n_samples:,} samples{stations}, method "
        f"{cal.method.value}{', refined' if cal.refined else ''}"
    )
    print(
        f"  motions: {d.n_pairs:,} pairs, largest rotation {d.max_rotation_deg:.1f} deg, axes "
        f"up to {d.axis_separation_deg:.1f} deg apart"
    )
    print(
        f"  residual per sample: rms {cal.residual_mm.rms:.3f} mm / "
        f"{cal.residual_deg.rms:.3f} deg, max {cal.residual_mm.max:.3f} mm / "
        f"{cal.residual_deg.max:.3f} deg"
    )
    for w in cal.warnings:
        print(f"trackloop calibrate: warning: {_one_line(w)}", file=sys.stderr)
    if truth is not None:
        ex = pose_error(cal.T_tcp_tool, truth[0])
        ey = pose_error(cal.T_basedrf_base, truth[1])
        print(
            f"  error against the truth: X {ex[0]:.3f} mm, {ex[1]:.3f} deg; "
            f"Y {ey[0]:.3f} mm, {ey[1]:.3f} deg"
        )
    print(f"wrote {args.out}  (elapsed {time.perf_counter() - t0:.2f} s)")
    return 0


def _same_file(a: Path, b: Path) -> bool:
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _check_simulate_args(args: argparse.Namespace) -> None:
    """Every count and choice of simulate-calibration, before any work."""
    from trackloop.models import robot_twin as twin

    if args.errors not in twin.ACCURACY_PRESETS:
        raise InputError(
            f"--errors: expected one of {', '.join(twin.ACCURACY_PRESETS)}, got {args.errors!r}"
        )
    suffix = args.out.suffix.lower()
    if suffix not in _BYTES_PER_SAMPLE:
        raise InputError(f"--out: expected a .csv or .json file name, got {args.out}")
    if args.samples < 3:
        raise InputError(
            f"--samples: expected at least 3 (a calibration needs 3), got {args.samples}"
        )
    if args.samples > MAX_SIMULATED_SAMPLES:
        mb = args.samples * _BYTES_PER_SAMPLE[suffix] / 1e6
        s = args.samples * _SECONDS_PER_SAMPLE
        took = f"{s:,.0f} s" if s < 120 else f"{s / 60:,.0f} min"
        raise InputError(
            f"--samples {args.samples:,}: a {suffix[1:]} file of about {mb:,.0f} MB and about "
            f"{took} of simulation; at most {MAX_SIMULATED_SAMPLES:,} (a documented cap: "
            "calibrate takes at most that many)"
        )
    if not 1 <= args.frames <= MAX_FRAMES:
        raise InputError(
            f"--frames: expected 1 to {MAX_FRAMES:,} frames averaged per sample (a documented "
            f"cap), got {args.frames:,}"
        )
    if not args.spread_deg < 180.0:
        raise InputError(f"--spread-deg: expected below 180 degrees, got {args.spread_deg:g}")
    _check_out_file(args.out)
    truth = _truth_path(args.out)
    if _same_file(args.out, truth):
        raise InputError(
            f"--out: {args.out} and its truth file {truth} are the same file (a link?); "
            "writing one would destroy the other: choose another --out"
        )


#: The ``format`` of a truth file.
TRUTH_FORMAT = "trackloop-calibration-truth"


def _truth_pairs_name(doc: Any) -> str | None:
    """The name of the pose-pair file a truth file was written with (its key ``pairs_file``;
    in files of trackloop 0.1, the name of its ``config.out``); None if it is not a truth
    file."""
    if not isinstance(doc, dict) or doc.get("format") != TRUTH_FORMAT:
        return None
    name = doc.get("pairs_file")
    if isinstance(name, str):
        return name
    cfg = doc.get("config")
    out = cfg.get("out") if isinstance(cfg, dict) else None
    return Path(out).name if isinstance(out, str) and out else None


def _check_truth_target(out: Path, truth: Path) -> None:
    """Refuse, before any work, to overwrite a truth file that this command did not write for
    the same pose-pair file name (``keep.csv`` and ``keep.json`` share ``keep.truth.json``)."""
    if not os.path.lexists(truth):
        return
    why = "it is not a truth file of simulate-calibration"
    if truth.is_file():
        try:
            name = _truth_pairs_name(json.loads(truth.read_text(encoding="utf-8")))
        except (OSError, UnicodeDecodeError, ValueError):
            name = None
        if name == out.name:
            return
        if name is not None:
            why = f"it is the truth of {name}"
    else:
        from trackloop.atomic import describe

        what = describe(truth) or "a link to nothing"
        why = f"it is {what}"
    raise InputError(
        f"--out {out}: its truth file {truth} exists and {why}; it would be overwritten: "
        "move it away, or choose another --out"
    )


def run_simulate_calibration(args: argparse.Namespace) -> int:
    from trackloop.atomic import output_lock

    t0 = time.perf_counter()
    _check_simulate_args(args)
    tpath = _truth_path(args.out)
    # both files locked (keep.csv and keep.json share keep.truth.json), then the truth file
    # checked under the lock, before any work
    with output_lock(args.out), output_lock(tpath):
        _check_truth_target(args.out, tpath)
        samples = _simulate_and_write(args, tpath)
    print(
        f"trackloop {__version__} simulate-calibration: {samples.n:,} samples from the lab twin "
        f"(seed {args.seed}, {args.frames:,} frames each)"
    )
    print(f"wrote {args.out} and {tpath}  (elapsed {time.perf_counter() - t0:.2f} s)")
    return 0


def _simulate_and_write(args: argparse.Namespace, tpath: Path) -> Any:
    """Record the samples and write them and their truth file ``tpath``; return them."""
    from trackloop.atomic import atomic_path
    from trackloop.calibration.io import write_pose_pairs
    from trackloop.models import robot_twin as twin
    from trackloop.models.lab import build_scene
    from trackloop.studies.lab import simulate_calibration_samples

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
        "format": TRUTH_FORMAT,
        "version": 1,
        "trackloop_version": __version__,
        "seed": args.seed,
        "pairs_file": args.out.name,  # which pose-pair file this is the truth of
        "config": config,
        "T_tcp_tool": np.asarray(scene.T_tcp_tool).tolist(),
        "T_basedrf_base": np.asarray(scene.T_basedrf_base).tolist(),
    }
    try:
        with atomic_path(tpath) as tmp:
            tmp.write_text(json.dumps(truth, indent=2), encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{tpath}: cannot write ({exc.strerror or exc})") from None
    return samples
