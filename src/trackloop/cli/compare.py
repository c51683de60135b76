"""``trackloop compare``: the paper's loop, the gain variants and online refinement on the same
trials, written up as a report folder."""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path
from typing import Any

from trackloop.cli import _args
from trackloop.cli._out import out_path
from trackloop.errors import InputError
from trackloop.studies.config import MAX_FRAMES, MAX_REPETITIONS

CHOICES = ("both", "simulation", "lab")
#: The cap of --max-error-deg, trackloop.studies.compare.MAX_ERROR_DEG (not imported here, to
#: keep --help quick; a test checks that the two agree).
MAX_ERROR_DEG = 179.0

#: Options of one preset only: refused with the other (argparse's default is None, so that
#: what the user gave is known).
LAB_ONLY = ("lab_step_deg", "max_error_mm", "repetitions", "frames", "backtrack")
SIM_ONLY = ("sim_step_deg",)

#: Config field (as the library's messages name it) -> the option that sets it.
OPTION_OF = {
    "presets": "--preset",
    "seed": "--seed",
    "max_error_deg": "--max-error-deg",
    "sim_step_deg": "--sim-step-deg",
    "lab_step_deg": "--lab-step-deg",
    "max_error_mm": "--max-error-mm",
    "repetitions": "--repetitions",
    "frames": "--frames",
    "backtrack": "--backtrack",
    "max_mm": "--max-step-mm",
    "max_deg": "--max-step-deg",
    "max_iterations": "--max-iterations",
}


def register(sub: Any) -> None:
    p = sub.add_parser(
        "compare",
        help="run the paper's loop, the best fixed gain, the adaptive gain and online "
        "refinement on the same trials and write a side-by-side report",
        description="Runs the strategies paper (gain 1), paper at the best fixed gain, adaptive "
        "and refine on the same trials of the simulation preset (eq. 8, calibration error up to "
        "--max-error-deg) and of the lab preset (digital twin, random-axis calibration errors, "
        "plus the literature-size error), and writes summary.json, trials.parquet, "
        "moves_vs_error.png, report.md and report.html into --out. An option of the preset not "
        "run is refused, not ignored.",
    )
    p.add_argument("--preset", default="both", help=f"one of {', '.join(CHOICES)} (default both)")
    p.add_argument(
        "--out",
        type=out_path,
        default=Path("trackloop-compare"),
        metavar="DIR",
        help="output folder, replaced as a whole; one run at a time writes it "
        "(default ./trackloop-compare)",
    )
    p.add_argument(
        "--seed",
        type=_args.count,
        default=0,
        metavar="N",
        help="seed of the lab's arms, calibration errors and noise (default 0)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="coarse steps and one arm, for a first look and tests (default: off)",
    )
    p.add_argument(
        "--json", action="store_true", help="print the summary as one JSON object (default: off)"
    )
    p.add_argument(
        "--max-error-deg",
        type=_args.positive,
        default=170.0,
        metavar="DEG",
        help=f"largest calibration error angle of both sweeps, at most {MAX_ERROR_DEG:g} (a "
        "rotation by more is one by less about the opposite axis) (default 170)",
    )
    p.add_argument(
        "--max-step-mm",
        type=_args.positive,
        default=None,
        metavar="MM",
        help="per-move translation limit of every strategy (default: unbounded)",
    )
    p.add_argument(
        "--max-step-deg",
        type=_args.tol_deg,
        default=None,
        metavar="DEG",
        help="per-move rotation limit of every strategy (default: unbounded)",
    )
    p.add_argument(
        "--max-iterations",
        type=_args.count,
        default=100,
        metavar="N",
        help="most moves of a trial (default 100, the paper's)",
    )
    sim = p.add_argument_group("simulation preset only")
    sim.add_argument(
        "--sim-step-deg",
        type=_args.positive,
        default=None,
        metavar="DEG",
        help="step of the calibration error angle Nθ (default 5; 20 with --quick)",
    )
    lab = p.add_argument_group("lab preset only (digital twin)")
    lab.add_argument(
        "--lab-step-deg",
        type=_args.positive,
        default=None,
        metavar="DEG",
        help="step of the calibration error angle (default 10; 30 with --quick)",
    )
    lab.add_argument(
        "--max-error-mm",
        type=_args.non_negative,
        default=None,
        metavar="MM",
        help="largest translation of the calibration error (default 50)",
    )
    lab.add_argument(
        "--repetitions",
        type=_args.count,
        default=None,
        metavar="N",
        help=f"true arms drawn, 1 to {MAX_REPETITIONS:,} (default 3; 1 with --quick)",
    )
    lab.add_argument(
        "--frames",
        type=_args.count,
        default=None,
        metavar="N",
        help=f"tracker frames averaged per measurement, 1 to {MAX_FRAMES:,} (default 100)",
    )
    lab.add_argument(
        "--backtrack",
        type=_args.count,
        default=None,
        metavar="N",
        help="retries of a move the arm refuses, each half as long, 0 to 8, for every "
        "strategy (default 3)",
    )
    p.set_defaults(run=run)


def _named(exc: InputError) -> InputError:
    """The library's message with its field replaced by the option that sets it."""
    text = str(exc)
    m = re.match(r"(?:[a-z_]+\.)?([a-z_]+): ", text)
    if m and m.group(1) in OPTION_OF:
        return InputError(OPTION_OF[m.group(1)] + text[m.end(1) :])
    return exc


def build_config(args: argparse.Namespace) -> Any:
    """The :class:`~trackloop.studies.compare.CompareConfig` of the options, checked before
    any work (an option of the preset not run is refused)."""
    from trackloop.studies.compare import CompareConfig
    from trackloop.targeting.stopping import StopRule
    from trackloop.targeting.strategies import StepLimit

    if args.preset not in CHOICES:
        raise InputError(f"--preset: expected one of {', '.join(CHOICES)}, got {args.preset!r}")
    presets = ("simulation", "lab") if args.preset == "both" else (args.preset,)
    if "lab" not in presets:
        for name in LAB_ONLY:
            if getattr(args, name) is not None:
                raise InputError(f"--{name.replace('_', '-')}: applies to the lab preset only")
    if "simulation" not in presets:
        for name in SIM_ONLY:
            if getattr(args, name) is not None:
                raise InputError(
                    f"--{name.replace('_', '-')}: applies to the simulation preset only"
                )
    changes: dict[str, Any] = {"presets": presets, "seed": args.seed}
    changes["max_error_deg"] = args.max_error_deg
    for name in (*LAB_ONLY, *SIM_ONLY):
        if getattr(args, name) is not None:
            changes[name] = getattr(args, name)
    try:
        changes["step"] = StepLimit(args.max_step_mm, args.max_step_deg)
        changes["rule"] = StopRule(max_iterations=args.max_iterations)
        return CompareConfig.quick(**changes) if args.quick else CompareConfig(**changes)
    except InputError as exc:
        raise _named(exc) from None


class _Bars:
    """One progress row per run (preset, case, strategy), made on its first report."""

    def __init__(self, bar: Any) -> None:
        self.bar = bar
        self.tasks: dict[str, Any] = {}

    def __call__(self, task: str, done: int, total: int) -> None:
        if task not in self.tasks:
            self.tasks[task] = self.bar.add_task(task, total=total)
        self.bar.update(self.tasks[task], completed=done, total=total)


def _err(x: float | None) -> str:
    """An error for a person; round-off of the exact model (below 1e-9) as 0."""
    return "0" if x is not None and abs(x) < 1e-9 else _args.num(x)


def _line(label: str, s: dict[str, Any]) -> str:
    m = s["moves"]
    moves = (
        "none converged"
        if m["median"] is None
        else f"moves median {_args.num(m['median'], 'g')} "
        f"({_args.num(m['q1'], 'g')}-{_args.num(m['q3'], 'g')}), max {m['max']}"
    )
    return (
        f"    {label:18s} converged {_args.num(100 * (s['success_rate'] or 0.0), '.1f')}% "
        f"({s['converged']:,}/{s['trials']:,}), {moves}, true error median "
        f"{_err(s['true_mm']['median'])} mm / {_err(s['true_deg']['median'])}°"
    )


def run(args: argparse.Namespace) -> int:
    from trackloop.atomic import output_lock
    from trackloop.studies import compare, report

    cfg = build_config(args)
    started = time.perf_counter()
    out = report.check_output_dir(args.out, report_files=compare.REPORT_FILES)
    err = _args.console(stderr=True)
    with output_lock(out), _args.progress(err) as bar:
        result = compare.run_compare(cfg, progress=_Bars(bar))
        task = bar.add_task("report: figure, report.md", total=None)
        summary = compare.write_report(result, out, time.perf_counter() - started)
        bar.update(task, total=1, completed=1)
    elapsed = time.perf_counter() - started
    if args.json:
        print(_args.dumps(summary))
        return 0
    con = _args.console()
    labels = {k: v["label"] for k, v in summary["strategies"].items()}
    con.print(summary["best_gain"]["note"], markup=False)
    for why in summary["skipped"].items():
        con.print(f"not run: {why[0]}: {why[1]}", markup=False)
    for which, e in summary["results"].items():
        con.print(f"  {which} ({e['trials']:,} trials per strategy)", markup=False)
        for k, s in e["strategies"].items():
            con.print(_line(labels[k], s), markup=False)
        if which == "lab":
            for k, s in e["literature"]["strategies"].items():
                con.print(_line(f"{labels[k]} @lit", s), markup=False)
            for a in e["acceptance"]:
                verdict = {True: "met", False: "MISSED", None: "not computed"}[a["met"]]
                con.print(f"    acceptance {a['name']}: {verdict}", markup=False)
    files = ", ".join(n for n in compare.REPORT_FILES if (out / n).exists())
    con.print(f"wrote {out}/: {files}", markup=False)
    con.print(f"elapsed {elapsed:.1f} s", markup=False)
    return 0
