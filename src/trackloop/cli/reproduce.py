"""``trackloop reproduce``: the paper's study, written up as a report folder."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from trackloop.cli import _args
from trackloop.studies.config import PRESETS

ALL_PRESETS = (*PRESETS, "lab")


def register(sub: Any) -> None:
    p = sub.add_parser(
        "reproduce",
        help="reproduce the paper's study (Table 2) and write summary, trials, figures, report",
    )
    p.add_argument(
        "--preset",
        default="simulation",
        help=f"one of {', '.join(ALL_PRESETS)} (default simulation)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("trackloop-report"),
        help="output folder (default ./trackloop-report)",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="JSON or TOML file of study settings applied over the preset (simulation, "
        "experiment; see docs/study-config.md)",
    )
    p.add_argument(
        "--no-alternatives",
        action="store_true",
        help="skip the report's extra runs (alternative choices; for lab: the "
        "frames comparison and the other calibration mode)",
    )
    lab = p.add_argument_group("lab preset (digital twin)")
    lab.add_argument(
        "--repetitions",
        type=_args.count,
        default=20,
        help="noise/robot repetitions per grid point (default 20)",
    )
    lab.add_argument(
        "--frames",
        type=_args.count,
        default=100,
        help="tracker frames averaged per measurement (default 100)",
    )
    lab.add_argument(
        "--calibration",
        choices=("injected", "simulated"),
        default="injected",
        help="X* = N^-1 X with the true X, or with X from a simulated calibration",
    )
    lab.add_argument("--seed", type=_args.count, default=0, help="seed (default 0)")
    lab.add_argument(
        "--robot", default="lwr4plus", help="lab robot: lwr4plus, iiwa14, iiwa7 (default lwr4plus)"
    )
    lab.add_argument(
        "--tracker",
        default="optotrak_certus",
        help="lab tracker: optotrak_certus, polaris_vega, polaris_spectra, "
        "polaris_vicra (default optotrak_certus)",
    )
    lab.add_argument(
        "--drf", default="optotrak_4led", help="marker shape of both DRFs (default optotrak_4led)"
    )
    lab.add_argument(
        "--errors",
        default="paper_lwr4plus",
        help="kinematic-error preset of the arm (default paper_lwr4plus)",
    )
    p.set_defaults(run=run)


def _progress(console: Any) -> Any:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    return Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )


def run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from trackloop.errors import InputError
    from trackloop.studies import report

    started = time.perf_counter()
    if args.preset not in ALL_PRESETS:
        raise InputError(f"preset: expected one of {', '.join(ALL_PRESETS)}, got {args.preset!r}")
    console = Console(stderr=True)
    if args.preset == "lab":
        if args.config is not None:
            raise InputError(
                "--config: applies to the simulation and experiment presets; "
                "the lab preset takes --repetitions, --frames, --calibration, --seed"
            )
        return _run_lab(args, console, started)
    from trackloop.studies.config import load_config, preset
    from trackloop.studies.study import check_trial_count, run_study

    cfg = preset(args.preset).with_(seed=args.seed)
    if args.config is not None:
        cfg = load_config(args.config, cfg)
    check_trial_count(cfg)
    out = report.check_output_dir(args.out)
    with _progress(console) as bar:
        task = bar.add_task(f"{cfg.preset}: trials", total=cfg.n_trials)
        study = run_study(cfg, progress=lambda done, n: bar.update(task, completed=done))
        bar.update(task, completed=cfg.n_trials)
        wtask = bar.add_task("report (alternatives, figures)", total=None)
        summary = report.write_all(
            study, out, started, time.perf_counter, with_alternatives=not args.no_alternatives
        )
        bar.update(wtask, total=1, completed=1)
    for var, v in summary["variations"].items():
        console.print(
            f"  {var:9s} N_MAX = {v['nmax_deg']}°, iterations at N_MAX "
            f"median {v['iterations_at_nmax']['median']}, "
            f"max {v['iterations_at_nmax']['max']}"
        )
    console.print(f"wrote {out}/summary.json, trials.parquet, fig3.png, fig4.png, report.md")
    console.print(
        f"elapsed {time.perf_counter() - started:.1f} s "
        f"(engine {study.engine_s:.2f} s for {study.grid.n:,} trials)"
    )
    return 0


def _run_lab(args: argparse.Namespace, console: Any, started: float) -> int:
    from trackloop.models.lab import LabLayout
    from trackloop.models.tracker import drf_shape
    from trackloop.studies import report
    from trackloop.studies.lab import LabConfig
    from trackloop.studies.lab_report import run_and_write_lab

    drf_shape(args.drf)  # refuses an unknown shape before any work
    layout = LabLayout(robot=args.robot, tracker=args.tracker, tool_drf=args.drf, base_drf=args.drf)
    cfg = LabConfig(
        layout=layout,
        errors=args.errors,
        repetitions=args.repetitions,
        frames=args.frames,
        calibration=args.calibration,
        seed=args.seed,
    )
    out = report.check_output_dir(args.out)
    with _progress(console) as bar:
        total = cfg.repetitions * cfg.study.n_trials
        task = bar.add_task(f"lab: {cfg.repetitions} repetitions", total=total)
        summary = run_and_write_lab(
            cfg,
            out,
            started,
            time.perf_counter,
            progress=lambda done, n: bar.update(task, completed=done),
            extras=not args.no_alternatives,
        )
        bar.update(task, completed=total)
    for var, v in summary["variations"].items():
        q = v["over_repetitions"]["nmax_deg_quartiles"]
        console.print(
            f"  {var:9s} N_MAX median {v['nmax_deg']}° (quartiles {q}), iterations "
            f"at N_MAX median {v['iterations_at_nmax']['median']}"
        )
    ta = summary["technical_accuracy"]
    console.print(
        f"  open-loop technical accuracy: {ta['median_mm_quartiles']} mm, "
        f"{ta['median_deg_quartiles']} deg (paper 1.18 mm, 0.95 deg)"
    )
    console.print(f"wrote {out}/summary.json, trials.parquet, fig3.png, fig4.png, report.md")
    console.print(
        f"elapsed {time.perf_counter() - started:.1f} s "
        f"(twin engine {summary['engine_s']:.1f} s for {summary['trials']:,} trials)"
    )
    return 0
