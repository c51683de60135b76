"""``trackloop reproduce``: the paper's simulation study, written up as a report folder."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from trackloop.studies.config import PRESETS


def register(sub: Any) -> None:
    p = sub.add_parser(
        "reproduce",
        help="reproduce the paper's study (Table 2) and write summary, trials, figures, report",
    )
    p.add_argument(
        "--preset", default="simulation", help=f"one of {', '.join(PRESETS)} (default simulation)"
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("trackloop-report"),
        help="output folder (default ./trackloop-report)",
    )
    p.add_argument(
        "--no-alternatives",
        action="store_true",
        help="skip the report's runs of the alternative choices (faster)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from trackloop.studies import report
    from trackloop.studies.config import preset
    from trackloop.studies.study import run_study

    started = time.perf_counter()
    cfg = preset(args.preset)  # validates the name before any work
    out = report.check_output_dir(args.out)
    console = Console(stderr=True)
    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as bar:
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
            f"median {v['iterations_at_nmax']['median']}, max {v['iterations_at_nmax']['max']}"
        )
    console.print(f"wrote {out}/summary.json, trials.parquet, fig3.png, fig4.png, report.md")
    console.print(
        f"elapsed {time.perf_counter() - started:.1f} s "
        f"(engine {study.engine_s:.2f} s for {study.grid.n:,} trials)"
    )
    return 0
