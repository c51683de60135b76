"""``trackloop reproduce``: the paper's study, written up as a report folder."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any, ClassVar

from trackloop.cli import _args
from trackloop.cli._out import out_path
from trackloop.studies.config import MAX_FRAMES, MAX_REPETITIONS, MAX_TRIALS, PRESETS

ALL_PRESETS = (*PRESETS, "lab")

#: Options of the lab preset only, with their defaults (filled in after the check that the
#: preset takes them: argparse's default is None, so that what the user gave is known).
LAB_DEFAULTS: dict[str, Any] = {
    "repetitions": 20,
    "frames": 100,
    "calibration": "injected",
    "robot": "lwr4plus",
    "tracker": "optotrak_certus",
    "drf": "optotrak_4led",
    "errors": "paper_lwr4plus",
    "scene": "shared-axis",
}
# the names of the library's registries, for --help (a test checks that they agree)
ROBOTS = ("lwr4plus", "iiwa14", "iiwa7")
TRACKERS = ("optotrak_certus", "polaris_vega", "polaris_spectra", "polaris_vicra")
DRFS = ("optotrak_4led", "polaris_passive_a", "cross", "line_and_offset")
ERRORS = ("paper_lwr4plus", "ideal")
SCENES = ("shared-axis", "face-on-2024")


def register(sub: Any) -> None:
    p = sub.add_parser(
        "reproduce",
        help="reproduce the paper's study (Table 2) and write summary, trials, figures, report",
        description="Runs a preset study and writes summary.json, trials.parquet, fig3.png, "
        "fig4.png, report.md and report.html (one self-contained page) into --out. An option of "
        "another preset than the one chosen is refused, not ignored.",
    )
    p.add_argument(
        "--preset",
        default="simulation",
        help=f"one of {', '.join(ALL_PRESETS)} (default simulation)",
    )
    p.add_argument(
        "--out",
        type=out_path,
        default=Path("trackloop-report"),
        metavar="DIR",
        help="output folder, replaced as a whole; one run at a time writes it "
        "(default ./trackloop-report)",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="JSON or TOML file of study settings applied over the preset (simulation and "
        f"experiment presets; at most {MAX_TRIALS:,} trials; see docs/study-config.md; "
        "default: none, the preset as is)",
    )
    p.add_argument(
        "--seed",
        type=_args.count,
        default=None,
        metavar="N",
        help="seed: recorded by the simulation and experiment presets (their model has no "
        "noise), the robots and noise of the lab preset (default 0, or the config's seed)",
    )
    p.add_argument(
        "--no-alternatives",
        action="store_true",
        help="skip the report's extra runs (alternative choices; for lab: the "
        "frames comparison and the other calibration mode) (default: run them)",
    )
    lab = p.add_argument_group("lab preset only (digital twin)")
    lab.add_argument(
        "--repetitions",
        type=_args.count,
        default=None,
        metavar="N",
        help="noise/robot repetitions of the 308-trial grid, "
        f"1 to {MAX_REPETITIONS:,} (default 20)",
    )
    lab.add_argument(
        "--frames",
        type=_args.count,
        default=None,
        metavar="N",
        help=f"tracker frames averaged per measurement, 1 to {MAX_FRAMES:,} (default 100)",
    )
    lab.add_argument(
        "--calibration",
        choices=("injected", "simulated"),
        default=None,
        help="X* = N^-1 X with the true X (injected), or with X from a simulated "
        "calibration (default injected)",
    )
    lab.add_argument(
        "--robot", default=None, help=f"lab robot: {', '.join(ROBOTS)} (default lwr4plus)"
    )
    lab.add_argument(
        "--tracker",
        default=None,
        help=f"lab tracker: {', '.join(TRACKERS)} (default optotrak_certus)",
    )
    lab.add_argument(
        "--drf",
        default=None,
        help=f"marker shape of both DRFs: {', '.join(DRFS)} (default optotrak_4led)",
    )
    lab.add_argument(
        "--errors",
        default=None,
        help=f"kinematic-error preset of the arm: {', '.join(ERRORS)} (default paper_lwr4plus)",
    )
    lab.add_argument(
        "--scene",
        default=None,
        help=f"where the camera and the DRFs stand: {', '.join(SCENES)} (default "
        "shared-axis, which keeps the DRF in view up to Tθ = 60° as in the paper; "
        "face-on-2024 is the earlier scene; the report shows every scene)",
    )
    p.set_defaults(run=run)


def check_args(args: argparse.Namespace) -> None:
    """Refuse, before any work, an option the chosen preset does not take, then fill in the
    lab defaults and check the caps."""
    from trackloop.errors import InputError

    if args.preset not in ALL_PRESETS:
        raise InputError(f"--preset: expected one of {', '.join(ALL_PRESETS)}, got {args.preset!r}")
    if args.preset == "lab":
        if args.config is not None:
            raise InputError("--config: applies to the simulation and experiment presets, not lab")
    else:
        for name in LAB_DEFAULTS:
            if getattr(args, name) is not None:
                raise InputError(f"--{name}: applies to the lab preset only, not {args.preset}")
        return
    for name, default in LAB_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, default)
    from trackloop.studies.lab import repetitions_size

    _args.check_at_least("--repetitions", args.repetitions, 1)
    _args.check_cap(
        "--repetitions", args.repetitions, MAX_REPETITIONS, repetitions_size(args.repetitions)
    )
    _args.check_at_least("--frames", args.frames, 1)
    _args.check_cap(
        "--frames",
        args.frames,
        MAX_FRAMES,
        f"{args.frames:,} frames per measurement (the DRF is taken as static over them)",
    )
    from trackloop.models import kinematics, robot_twin, tracker
    from trackloop.models import lab as lab_scene

    _args.check_choice("--robot", args.robot, list(kinematics.ROBOTS))
    _args.check_choice("--tracker", args.tracker, list(tracker.TRACKERS))
    _args.check_choice("--drf", args.drf, list(tracker.DRF_SHAPES))
    _args.check_choice("--errors", args.errors, list(robot_twin.ACCURACY_PRESETS))
    _args.check_choice("--scene", args.scene, list(lab_scene.SCENES))


def run(args: argparse.Namespace) -> int:
    check_args(args)
    started = time.perf_counter()
    console = _args.console(stderr=True)
    if args.preset == "lab":
        return _run_lab(args, console, started)
    from trackloop.atomic import output_lock
    from trackloop.errors import InputError
    from trackloop.studies import report
    from trackloop.studies.config import config_from_mapping, preset, read_config_file
    from trackloop.studies.study import check_trial_count, run_study

    cfg = preset(args.preset)
    if args.config is not None:
        data = read_config_file(args.config)
        cfg = config_from_mapping(cfg, data, str(args.config))
        if args.seed is not None and "seed" in data and cfg.seed != args.seed:
            raise InputError(
                f"--seed {args.seed}: {args.config} sets seed = {cfg.seed}; give the seed once"
            )
    if args.seed is not None:
        cfg = cfg.with_(seed=args.seed)
    check_trial_count(cfg, f"{args.config}: sweeps" if args.config is not None else "study")
    out = report.check_output_dir(args.out, inputs={"--config": args.config})
    with output_lock(out), _args.progress(console) as bar:
        task = bar.add_task(f"{cfg.preset}: trials", total=cfg.n_trials)
        study = run_study(cfg, progress=lambda done, n: bar.update(task, completed=done))
        bar.update(task, completed=cfg.n_trials)
        what = "report: alternatives, figures" if not args.no_alternatives else "report: figures"
        wtask = bar.add_task(what, total=None)
        summary = report.write_all(
            study, out, started, time.perf_counter, with_alternatives=not args.no_alternatives
        )
        bar.update(wtask, total=1, completed=1)
    for var, v in summary["variations"].items():
        at = v["iterations_at_nmax"]
        if v["nmax_deg"] is None:
            line = f"  {var:9s} N_MAX: none converged"
        else:
            line = (
                f"  {var:9s} N_MAX = {_args.num(v['nmax_deg'], 'g')}°, iterations at N_MAX "
                f"median {_args.num(at['median'], 'g')}, max {_args.num(at['max'], 'g')}"
            )
        console.print(line, markup=False)
    console.print(
        f"wrote {out}/summary.json, trials.parquet, fig3.png, fig4.png, report.md, report.html",
        markup=False,
    )
    console.print(
        f"elapsed {time.perf_counter() - started:.1f} s "
        f"(engine {study.engine_s:.2f} s for {study.grid.n:,} trials)",
        markup=False,
    )
    return 0


class _LabProgress:
    """One progress row per run of the twin (the main run, then the report's extra runs), and
    one for the report while no run is going; fed by trackloop.studies.lab.observe_runs."""

    PHASES: ClassVar[dict[str, str]] = {
        "start": "starting",
        "calibration": "calibrating",
        "twin": "trials",
        "accuracy": "open-loop accuracy",
    }

    def __init__(self, bar: Any) -> None:
        self.bar = bar
        self.main: Any = None  # the first run is the main one, the others the report's extras
        self.runs = 0
        self.task: Any = None
        self.writing: Any = None

    def label(self, run: Any, phase: str) -> str:
        m = self.main
        if self.runs == 1:
            what = f"lab: {run.repetitions} repetitions"
        elif run.study != m.study:
            what = (
                f"extra: Tθ to {run.study.t_theta_deg.stop:g}°, scene {run.layout.scene}, "
                f"{run.repetitions} repetitions"
            )
        elif run.layout.scene != m.layout.scene:
            what = f"extra: scene {run.layout.scene}, {run.repetitions} repetitions"
        elif run.calibration != m.calibration:
            what = f"extra: {run.calibration} calibration, {run.repetitions} repetitions"
        else:
            frames = f"{run.frames} frame" + ("s" if run.frames != 1 else "")
            what = f"extra: {frames}, {run.repetitions} repetitions"
        return f"{what}, {self.PHASES.get(phase, phase)}"

    def __call__(self, run: Any, phase: str, done: int, total: int) -> None:
        if phase == "start":
            self.runs += 1
            if self.main is None:
                self.main = run
            if self.writing is not None:
                self.bar.remove_task(self.writing)
                self.writing = None
            self.task = self.bar.add_task(self.label(run, phase), total=total)
            return
        self.bar.update(self.task, description=self.label(run, phase), completed=done, total=total)
        if phase == "accuracy" and done == total:  # the run is over
            self.bar.update(
                self.task,
                description=self.label(run, "twin"),
                completed=run.n_trials,
                total=run.n_trials,
            )
            self.writing = self.bar.add_task("report: figures, report.md", total=None)

    def finish(self) -> None:
        if self.writing is not None:
            self.bar.update(self.writing, total=1, completed=1)


def _run_lab(args: argparse.Namespace, console: Any, started: float) -> int:
    from trackloop.atomic import output_lock
    from trackloop.models.lab import LabLayout
    from trackloop.studies import report
    from trackloop.studies.lab import LabConfig, observe_runs
    from trackloop.studies.lab_report import run_and_write_lab

    layout = LabLayout(
        scene=args.scene,
        robot=args.robot,
        tracker=args.tracker,
        tool_drf=args.drf,
        base_drf=args.drf,
    )
    cfg = LabConfig(
        layout=layout,
        errors=args.errors,
        repetitions=args.repetitions,
        frames=args.frames,
        calibration=args.calibration,
        seed=0 if args.seed is None else args.seed,
    )
    out = report.check_output_dir(args.out, inputs={"--config": args.config})
    with output_lock(out), _args.progress(console) as bar:
        watch = _LabProgress(bar)
        with observe_runs(watch):
            summary = run_and_write_lab(
                cfg, out, started, time.perf_counter, extras=not args.no_alternatives
            )
        watch.finish()
    for var, v in summary["variations"].items():
        q = v["over_repetitions"]["nmax_deg_quartiles"]
        if v["nmax_deg"] is None:
            line = f"  {var:9s} N_MAX: none converged"
        else:
            line = (
                f"  {var:9s} N_MAX median {_args.num(v['nmax_deg'], 'g')}° (quartiles "
                f"{_args.quartiles(q, '°', 'g', tag=False)}), iterations at N_MAX median "
                f"{_args.num(v['iterations_at_nmax']['median'], 'g')}"
            )
        console.print(line, markup=False)
    for row in summary.get("scenes", []):
        console.print(
            f"  scene {row['scene']}{' (main run)' if row is summary['scenes'][0] else ''}: "
            f"{row['lost_trials']:,} of {row['trials']:,} trials lost the tool DRF",
            markup=False,
        )
    ta = summary["technical_accuracy"]
    mm = _args.quartiles(ta["median_mm_quartiles"], "mm", none="no measurement", tag=False)
    deg = _args.quartiles(ta["median_deg_quartiles"], "°", none="no measurement", tag=False)
    console.print(
        f"  open-loop technical accuracy: {mm}, {deg} (quartiles; paper median 1.18 mm, 0.95°)",
        markup=False,
    )
    console.print(
        f"wrote {out}/summary.json, trials.parquet, fig3.png, fig4.png, report.md, report.html",
        markup=False,
    )
    console.print(
        f"elapsed {time.perf_counter() - started:.1f} s "
        f"(twin engine {summary['engine_s']:.1f} s for {summary['trials']:,} trials)",
        markup=False,
    )
    return 0
