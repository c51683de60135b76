"""``trackloop target --config FILE``: the clinical-style run on a real (or virtual) set-up."""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import Any

from trackloop.cli import _args
from trackloop.cli._out import out_path


def register(sub: Any) -> None:
    p = sub.add_parser(
        "target",
        help="drive the robot onto the target under the safety supervisor (tracker + robot "
        "over OpenIGTLink)",
        description="Loads the calibration, connects to the tracker (PLUS Server, Slicer or "
        "trackloop virtual-lab) and the robot, runs the loop with the safety supervisor in "
        "front of every command, shows each iteration and writes the session log. Exit codes: "
        "0 reached (or dry run), 2 bad input, 3 tracking lost, 4 not converged, 5 stopped by "
        "safety, 6 robot error, 7 session log failed, 130 interrupted, 143 terminated. "
        "Settings: docs/target.md.",
    )
    p.add_argument("--config", type=Path, required=True, help="TOML or JSON run settings")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="measure, compute and check the first move, show it, send nothing",
    )
    p.add_argument(
        "--log",
        type=out_path,
        default=None,
        help="session log to create (default: the config's `log`, else "
        "trackloop-session-<UTC time>.jsonl)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from trackloop.atomic import refuse_overwriting_inputs
    from trackloop.runner import Outcome, load_target_config, run_target

    t0 = time.perf_counter()
    cfg = load_target_config(args.config)
    if args.log is not None:
        cfg = replace(cfg, log=args.log)
    if cfg.log is not None:
        refuse_overwriting_inputs(
            {"--log": cfg.log}, {"--config": args.config, "calibration": cfg.calibration}
        )
    from trackloop.calibration.io import read_calibration

    read_calibration(cfg.calibration)  # a bad file is refused before anything is shown
    console = _args.console(markup=False)
    console.print(
        f"trackloop target: calibration {cfg.calibration}, tracker {_where(cfg.tracker)}, "
        f"robot {_where(cfg.robot)}" + (" (dry run: nothing is sent)" if args.dry_run else "")
    )
    try:
        # SIGTERM ends the run as Ctrl-C does: a STOP for a move in flight, the end line
        with _args.ended_by_signals(signal.SIGTERM):
            res = run_target(cfg, dry_run=args.dry_run, on_line=console.print)
    except KeyboardInterrupt as exc:
        if getattr(exc, "signum", None) == signal.SIGTERM:
            print(
                "trackloop target: terminated (SIGTERM): no further command sent", file=sys.stderr
            )
            return Outcome.TERMINATED.exit_code
        print("trackloop target: interrupted: no further command sent", file=sys.stderr)
        return Outcome.INTERRUPTED.exit_code
    if res.first_command is not None:
        T = res.first_command
        console.print("  first command T_base_tcp (not sent):")
        for row in T:
            console.print("    " + "  ".join(f"{x:10.3f}" for x in row))
    status = "OK" if res.outcome.exit_code == 0 else "STOPPED"
    console.print(f"{status}: {res.outcome.label}: {res.message}")
    console.print(f"session log {res.log}  (elapsed {time.perf_counter() - t0:.1f} s)")
    return res.outcome.exit_code


def _where(link_cfg: Any) -> str:
    host = getattr(link_cfg, "host", "?")
    port = getattr(link_cfg, "port", "?")
    return f"{host}:{port}"
