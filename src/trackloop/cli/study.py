"""``trackloop study``: a Monte Carlo robustness study of the loop on a user's set-up.

Parses the options, loads the config (:func:`trackloop.montecarlo.load_config`), picks the
executor, runs :func:`trackloop.montecarlo.run_study` with a progress bar on stderr, and prints
what the summary says. docs/monte-carlo.md describes the config, the outputs and the clusters.

Exit codes: 0 done; 2 a bad option or config (one line, nothing run); 7 an output that could
not be written (a full disk: the chunks written are kept whole, a rerun resumes); 130 Ctrl-C /
SIGINT, 143 SIGTERM: the run ends with every process it started (the workers, the forkserver,
a LocalCluster), the finished chunks are kept and a rerun resumes. A ``kill -9`` leaves no
process behind either: the workers end with the study's process.
"""

from __future__ import annotations

import argparse
import signal
from pathlib import Path
from typing import Any

from trackloop.cli import _args
from trackloop.errors import InputError


def _whole_at_least(minimum: int) -> Any:
    def parse(text: str) -> int:
        v = _args.count(text)
        if v < minimum:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}")
        return v

    return parse


def _width(text: str) -> float:
    v = _args.positive(text)
    if v >= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}")
    return v


def register(sub: Any) -> None:
    p = sub.add_parser(
        "study",
        help="Monte Carlo study: P(converged within k moves) on your set-up, with intervals",
        description="Draw each trial's calibration error, start and target offsets, tracker "
        "noise, true arm, frames, strategy and thresholds from the distributions of --config, "
        "run the trials through the lab twin or the paper's model in chunks, keep every row "
        "(Parquet per chunk in --out/chunks) and summarise them in --out/summary.json. A rerun "
        "with the same --out computes only the chunks it lacks. Exit 0: done; 2: bad option or "
        "config; 7: an output could not be written (a full disk; what was written is kept); "
        "130: Ctrl-C / SIGINT; 143: SIGTERM (the run ends with every process it started).",
    )
    p.add_argument(
        "--config",
        required=True,
        type=Path,
        metavar="FILE",
        help="study file, .toml or .json (docs/monte-carlo.md)",
    )
    p.add_argument(
        "--out",
        required=True,
        type=Path,
        metavar="DIR",
        help="result folder: created, or resumed when it holds this study",
    )
    p.add_argument(
        "--trials",
        type=_whole_at_least(1),
        metavar="N",
        help="trials to run, rounded up to whole chunks (default: the config's study.trials)",
    )
    p.add_argument(
        "--target-width",
        type=_width,
        metavar="W",
        help="stop once the interval of P(converged within k moves) is at most W "
        "wide, checked after each chunk in chunk order (default: the config's)",
    )
    p.add_argument(
        "--success-k",
        type=_whole_at_least(1),
        metavar="K",
        help="the k of success: of --target-width and of the sensitivity (default: "
        "the config's analysis.success_k, else k_max)",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers",
        type=_whole_at_least(1),
        metavar="N",
        help="local worker processes, at most 4 per core; 1 runs in this process "
        "(default: every core)",
    )
    where.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="a running Dask scheduler, tcp://host:port or host:port, e.g. tcp://host:8786 "
        "(dask-jobqueue, dask-kubernetes, `dask scheduler`)",
    )
    where.add_argument(
        "--dask-local",
        type=_whole_at_least(1),
        metavar="N",
        help="a Dask LocalCluster of N worker processes on 127.0.0.1, at most 4 per core",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def executor_from_args(args: argparse.Namespace) -> Any:
    """The executor the options name, each checked first (one line, exit 2): the address form
    of ``--scheduler``, the cap of ``--workers`` / ``--dask-local``."""
    from trackloop.montecarlo import DaskExecutor, InProcess, LocalProcesses
    from trackloop.montecarlo.executors import (
        check_local_workers,
        check_scheduler_address,
        cores,
    )

    if args.scheduler is not None:
        return DaskExecutor(address=check_scheduler_address(args.scheduler, "--scheduler"))
    if args.dask_local is not None:
        return DaskExecutor(local_workers=check_local_workers(args.dask_local, "--dask-local"))
    given = args.workers
    workers = cores() if given is None else check_local_workers(given, "--workers")
    return InProcess() if workers == 1 else LocalProcesses(workers)


class _Bar:
    """A rich progress bar of trials (rate and ETA), fed as chunks are written."""

    def __init__(self, enabled: bool) -> None:
        self.console = _args.console(stderr=True)
        self.enabled = enabled and self.console.is_terminal
        self.progress: Any = None
        self.task: Any = None

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        if self.progress is None:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                ProgressColumn,
                TextColumn,
                TimeRemainingColumn,
            )
            from rich.text import Text

            class Rate(ProgressColumn):
                def render(self, task: Any) -> Text:
                    s = task.speed
                    return Text(f"{s:,.0f} trials/s" if s else "… trials/s")

            self.progress = Progress(
                TextColumn("study"),
                BarColumn(),
                MofNCompleteColumn(),
                Rate(),
                TimeRemainingColumn(),
                console=self.console,
                transient=True,
            )
            self.progress.start()
            self.task = self.progress.add_task("trials", total=total, completed=done)
            return
        self.progress.update(self.task, completed=done, total=total)

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{x:.4f}"


def report(summary: dict[str, Any], out: Path, computed: int, reused: int) -> None:
    """What the run found, for a person (stdout)."""
    con = _args.console()
    t = summary["trials"]
    tim = summary["timing"]
    con.print(
        f"trackloop study {summary['label']!r} ({summary['model']} model): {t['run']:,} trials "
        f"in {t['chunks']:,} chunks of {t['chunk_size']:,} ({computed:,} computed now, "
        f"{reused:,} found done) in {tim['wall_s']:.1f} s on {tim['executor']}",
        markup=False,
    )
    con.print(f"  {t['why']}", markup=False)
    w = summary["interval_at_success_k"]
    level = f"{100 * w['confidence']:g}% {w['interval']}"
    rows = summary["p_converged_within_k"]
    K = len(rows)
    ks = sorted({k for k in (1, 2, 3, 5, 10, 20, 50, 100, 200, 500, 1000) if k <= K} | {K})
    from rich.table import Table

    table = Table(title=f"P(converged within k moves), {level} interval")
    for col in ("k", "P", "interval", "successes / n"):
        table.add_column(col, justify="right", overflow="fold")  # wrapped, never cut
    for r in rows:
        if r["k"] in ks:
            table.add_row(
                str(r["k"]),
                _pct(r["p"]),
                f"[{_pct(r['ci_low'])}, {_pct(r['ci_high'])}]",
                f"{r['successes']:,} / {r['n']:,}",
            )
    con.print(table)
    stops = ", ".join(f"{k} {v:,}" for k, v in summary["stop_reasons"].items())
    con.print(f"  stop reasons: {stops}", markup=False)
    mq = summary["moves_quantiles"]["converged"]
    if mq["n"]:
        con.print(
            f"  moves of converged trials: median {mq.get('0.5')}, 95th percentile "
            f"{mq.get('0.95')}",
            markup=False,
        )
    mm = summary["true_error_quantiles"]["mm"]["converged"]
    deg = summary["true_error_quantiles"]["deg"]["converged"]
    if mm["n"] and "0.5" in mm and "0.5" in deg:
        con.print(
            f"  true error of converged trials: median {_args.num(mm['0.5'])} mm / "
            f"{_args.num(deg['0.5'])}°"
            + (
                f", 95th percentile {_args.num(mm['0.95'])} mm / {_args.num(deg['0.95'])}°"
                if "0.95" in mm and "0.95" in deg
                else ""
            ),
            markup=False,
        )
    reach = ""
    if w["target_width"] is not None:
        reach = f" ({'reached' if w['reached'] else 'not reached'}: target {w['target_width']:g})"
    con.print(
        f"  interval at k = {w['k']}: [{_pct(w['ci_low'])}, {_pct(w['ci_high'])}], width "
        f"{w['width']:.4g}{reach}; about {w['trials_needed']:,} trials give a width of "
        f"{w['trials_needed_for']:g}",
        markup=False,
    )
    grid = summary.get("grid", {})
    if "nmax_deg" in grid:
        con.print(f"  N_MAX (calibration-angle grid): {grid['nmax_deg']}°", markup=False)
    fit = summary["sensitivity"].get("logistic_all", {})
    effects = [
        (name, d["odds_ratio_per_sd"])
        for name, d in fit.get("inputs", {}).items()
        if "odds_ratio_per_sd" in d
    ]
    if effects:
        effects.sort(key=lambda e: -abs(_log(e[1])))
        shown = ", ".join(f"{n} ×{v:.3g}" for n, v in effects[:4])
        con.print(f"  odds of success per SD of each input (logistic): {shown}", markup=False)
    elif fit.get("reason"):
        con.print(f"  logistic fit: {fit['reason']}", markup=False)
    pages = [n for n in ("report.html", "p_within_k.png") if (out / n).exists()]
    con.print(
        f"  wrote {out / 'summary.json'}, {out / 'manifest.json'}, {out / 'chunks'}/"
        + "".join(f", {n}" for n in pages),
        markup=False,
    )


def _log(x: float) -> float:
    import math

    return math.log(x) if x > 0 else math.inf


def run(args: argparse.Namespace) -> int:
    from trackloop.atomic import refuse_overwriting_inputs
    from trackloop.montecarlo import load_config, run_study

    refuse_overwriting_inputs({"--out": args.out}, {"--config": args.config})
    cfg = load_config(args.config)
    if cfg.bootstrap is not None:
        refuse_overwriting_inputs(
            {"--out": args.out},
            {
                "bootstrap calibration": cfg.bootstrap.calibration,
                "bootstrap pairs": cfg.bootstrap.pairs,
            },
        )
    if args.success_k is not None and args.success_k > cfg.k_max:
        raise InputError(f"--success-k: expected at most k_max ({cfg.k_max}), got {args.success_k}")
    executor = executor_from_args(args)
    bar = _Bar(enabled=not args.no_progress)
    try:
        # SIGTERM and SIGINT end the run as Ctrl-C does: every process it started with it
        with _args.ended_by_signals(signal.SIGTERM, signal.SIGINT):
            result = run_study(
                cfg,
                args.out,
                trials=args.trials,
                target_width=args.target_width,
                success_k=args.success_k,
                executor=executor,
                progress=bar,
            )
    except KeyboardInterrupt:
        bar.close()
        _args.console(stderr=True).print(
            f"trackloop study: interrupted; the finished chunks are kept in {args.out}: run the "
            "same command again to resume",
            markup=False,
        )
        raise
    finally:
        bar.close()
    report(result.summary, Path(args.out), result.computed, result.reused)
    return 0
