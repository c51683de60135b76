"""``trackloop simulate``: one trial of the paper's model (eq. 8), every quantity an option."""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from trackloop.cli import _args
from trackloop.geometry.transforms import PAPER_DIRECTION_V, TRISECTRIX
from trackloop.models.paper import IdealRobot, RigidTracker
from trackloop.studies.config import StudyConfig
from trackloop.studies.grid import TrialSpec, trial_poses
from trackloop.targeting.loop import LoopResult, TargetingLoop
from trackloop.targeting.stopping import StopRule

TRI = _args.fmt_vec(TRISECTRIX)
V = _args.fmt_vec(PAPER_DIRECTION_V)


def register(sub: Any) -> None:
    p = sub.add_parser(
        "simulate",
        help="run one targeting trial of the paper's model (eq. 8) and print its iterations",
        description="One trial of eq. 8: B_{j+1} = B_j N^-1 R_j N. Angles in degrees, "
        "lengths in mm; axes default to the trisectrix, directions to the paper's v.",
    )
    p.add_argument(
        "--calibration-error-deg",
        type=_args.finite,
        default=50.0,
        metavar="A",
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
            type=_args.finite,
            default=0.0,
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
            type=_args.finite,
            default=0.0,
            help=f"translation perturbation of the {what} (default 0)",
        )
        p.add_argument(
            f"--{who}-trans-dir",
            type=_args.axis,
            default=PAPER_DIRECTION_V,
            metavar="x,y,z",
            help=f"its direction (default v = {V})",
        )
    p.add_argument("--tol-mm", type=_args.positive, default=0.8, help="translation threshold")
    p.add_argument("--tol-deg", type=_args.positive, default=0.05, help="rotation threshold")
    p.add_argument("--max-iterations", type=_args.count, default=100, help="most moves")
    p.add_argument("--gain", type=_args.gain, default=1.0, help="scaling factor of the correction")
    p.add_argument(
        "--side",
        choices=("right", "left"),
        default="right",
        help="side on which a perturbation multiplies its nominal pose",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.set_defaults(run=run)


def trial_from_args(args: argparse.Namespace) -> tuple[LoopResult, float]:
    cfg = StudyConfig(
        n_axis=args.calibration_error_axis,
        b0_axis=args.b0_rot_axis,
        t_axis=args.t_rot_axis,
        b0_dir=args.b0_trans_dir,
        t_dir=args.t_trans_dir,
        side=args.side,
        gain=args.gain,
        rule=StopRule(args.tol_mm, args.tol_deg, args.max_iterations),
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
    result = TargetingLoop(X_est, cfg.rule, cfg.gain).run(robot, RigidTracker(robot), T)
    return result, time.perf_counter() - t0


def run(args: argparse.Namespace) -> int:
    result, elapsed = trial_from_args(args)
    if args.json:
        print(json.dumps(result.as_dict()))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title="trackloop simulate: iterations of eq. 8")
    for col in ("moves", "residual mm", "residual deg", "decision"):
        table.add_column(col, justify="right" if col != "decision" else "left")
    for rec in result.records:
        table.add_row(
            str(rec.moves), f"{rec.residual_mm:.4f}", f"{rec.residual_deg:.5f}", rec.decision.label
        )
    console = Console()
    console.print(table)
    console.print(
        f"{result.stop_reason.label} after {result.iterations} moves: "
        f"{result.final_mm:.4f} mm, {result.final_deg:.5f} deg  (elapsed {elapsed:.3f} s)"
    )
    return 0
