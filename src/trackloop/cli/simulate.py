"""``trackloop simulate``: one trial of the paper's model (eq. 8), every quantity an option."""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

from trackloop.cli import _args
from trackloop.geometry.transforms import PAPER_DIRECTION_V, TRISECTRIX
from trackloop.models.paper import IdealRobot, RigidTracker
from trackloop.studies.config import StudyConfig, about
from trackloop.studies.grid import TrialSpec, trial_poses
from trackloop.targeting.loop import LoopResult, TargetingLoop
from trackloop.targeting.stopping import MAX_ITERATIONS, Decision, StopRule
from trackloop.targeting.strategies import STRATEGIES

TRI = _args.fmt_vec(TRISECTRIX)
V = _args.fmt_vec(PAPER_DIRECTION_V)
#: Rough speed of the per-trial loop (one core), for the --max-iterations cap message.
LOOP_MOVES_PER_S = 2_500
#: A longer run prints its first and last rows only (all of them are in the library's result).
TABLE_ROWS = 40


def register(sub: Any) -> None:
    p = sub.add_parser(
        "simulate",
        help="run one targeting trial of the paper's model (eq. 8) and print its iterations",
        description="One trial of eq. 8: B_{j+1} = B_j N^-1 R_j N. Angles in degrees (within "
        "±360), lengths in mm (within ±1,000,000); axes default to the trisectrix, directions "
        "to the paper's v.",
    )
    p.add_argument(
        "--calibration-error-deg",
        type=_args.angle_deg,
        default=50.0,
        metavar="DEG",
        help="rotation angle of the calibration error N (default 50, the paper's "
        "experimental N_MAX)",
    )
    p.add_argument(
        "--calibration-error-axis",
        type=_args.axis,
        default=TRISECTRIX,
        metavar="x,y,z",
        help=f"axis of N (default trisectrix {TRI})",
    )
    for who, what in (("b0", "initial robot pose B0"), ("t", "target pose T")):
        p.add_argument(
            f"--{who}-rot-deg",
            type=_args.angle_deg,
            default=0.0,
            metavar="DEG",
            help=f"rotation perturbation of the {what} (default 0)",
        )
        p.add_argument(
            f"--{who}-rot-axis",
            type=_args.axis,
            default=TRISECTRIX,
            metavar="x,y,z",
            help=f"its axis (default {TRI})",
        )
        p.add_argument(
            f"--{who}-trans-mm",
            type=_args.length_mm,
            default=0.0,
            metavar="MM",
            help=f"translation perturbation of the {what} (default 0)",
        )
        p.add_argument(
            f"--{who}-trans-dir",
            type=_args.axis,
            default=PAPER_DIRECTION_V,
            metavar="x,y,z",
            help=f"its direction (default v = {V})",
        )
    p.add_argument(
        "--tol-mm",
        type=_args.length_mm_positive,
        default=0.8,
        metavar="MM",
        help="translation threshold of convergence (default 0.8)",
    )
    p.add_argument(
        "--tol-deg",
        type=_args.tol_deg,
        default=0.05,
        metavar="DEG",
        help="rotation threshold of convergence, below 180 (default 0.05)",
    )
    p.add_argument(
        "--max-iterations",
        type=_args.count,
        default=100,
        metavar="N",
        help=f"most moves, at most {MAX_ITERATIONS:,} (default 100)",
    )
    p.add_argument(
        "--gain",
        type=_args.gain,
        default=1.0,
        help="scaling factor of each correction, in (0, 2) (default 1)",
    )
    p.add_argument(
        "--strategy",
        choices=STRATEGIES,
        default="paper",
        help="how residuals become moves: the paper's loop (with --gain), an adaptive gain, or "
        "online calibration refinement (default paper)",
    )
    p.add_argument(
        "--side",
        choices=("right", "left"),
        default="right",
        help="side on which a perturbation multiplies its nominal pose (default right)",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object instead of a table (default: the table)",
    )
    p.set_defaults(run=run)


def check_args(args: argparse.Namespace) -> None:
    """The caps, before any work."""
    n = args.max_iterations
    _args.check_cap(
        "--max-iterations",
        n,
        MAX_ITERATIONS,
        f"up to {n:,} moves ({about(n / LOOP_MOVES_PER_S)} at ~{LOOP_MOVES_PER_S:,} moves/s)",
    )


def trial_from_args(args: argparse.Namespace) -> tuple[LoopResult, float]:
    check_args(args)
    cfg = StudyConfig(
        n_axis=args.calibration_error_axis,
        b0_axis=args.b0_rot_axis,
        t_axis=args.t_rot_axis,
        b0_dir=args.b0_trans_dir,
        t_dir=args.t_trans_dir,
        side=args.side,
        gain=args.gain,
        rule=StopRule(args.tol_mm, args.tol_deg, args.max_iterations),
        strategy=args.strategy,
    )
    spec = TrialSpec(
        args.calibration_error_deg,
        args.b0_rot_deg,
        args.b0_trans_mm,
        args.t_rot_deg,
        args.t_trans_mm,
    )
    B0, T, X_est = trial_poses(cfg, spec)
    robot = IdealRobot(B0)
    t0 = time.perf_counter()
    loop = TargetingLoop(X_est, cfg.rule, strategy=cfg.loop_strategy())
    result = loop.run(robot, RigidTracker(robot), T)
    return result, time.perf_counter() - t0


def _why_missing(result: LoopResult) -> str:
    if result.stop_reason is Decision.NO_MEASUREMENT:
        return "the tracker lost the tool before any residual was measured"
    if result.stop_reason is Decision.DIVERGED:
        return "the residual is not a finite number (the loop diverged)"
    return result.message or f"no finite residual ({result.stop_reason.label})"


def result_json(result: LoopResult) -> dict[str, Any]:
    """``as_dict()`` with ``null`` and a reason where a residual is not a finite number."""
    d: dict[str, Any] = dict(result.as_dict())
    reasons: dict[str, str] = {}
    for key in ("final_mm", "final_deg"):
        v = d.get(key)
        if v is None or not math.isfinite(float(v)):
            d[key] = None
            reasons[key] = _why_missing(result)
    if result.message and not result.converged:
        reasons.setdefault("stop_reason", result.message)
    d = _args.finite_or_null(d, reasons)  # whatever else the result may hold
    d["reasons"] = reasons
    return d


def run(args: argparse.Namespace) -> int:
    result, elapsed = trial_from_args(args)
    if args.json:
        print(_args.dumps(result_json(result)))
        return 0
    from rich.table import Table

    table = Table(title="trackloop simulate: iterations of eq. 8")
    for col in ("moves", "residual mm", "residual deg", "decision"):
        # fold: a narrow terminal wraps a number onto two lines, never cuts it to "100.00…"
        table.add_column(col, justify="right" if col != "decision" else "left", overflow="fold")
    records = result.records
    skip = (TABLE_ROWS // 2, len(records) - TABLE_ROWS // 2) if len(records) > TABLE_ROWS else None
    for i, rec in enumerate(records):
        if skip is not None and skip[0] <= i < skip[1]:
            if i == skip[0]:
                table.add_row("…", "", "", f"{skip[1] - skip[0]:,} more iterations")
            continue
        table.add_row(
            str(rec.moves),
            _args.num(rec.residual_mm, ".4f"),
            _args.num(rec.residual_deg, ".5f"),
            rec.decision.label,
        )
    console = _args.console()
    console.print(table)
    if math.isfinite(result.final_mm) and math.isfinite(result.final_deg):
        where = f"{_args.num(result.final_mm, '.4f')} mm, {_args.num(result.final_deg, '.5f')} deg"
    else:
        where = _why_missing(result)
    console.print(
        f"{result.stop_reason.label} after {result.iterations} moves: {where}"
        f"  (elapsed {elapsed:.3f} s)",
        markup=False,
    )
    if result.message and not result.converged:
        console.print(f"  {result.message}", markup=False)
    return 0
