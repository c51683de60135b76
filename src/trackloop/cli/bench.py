"""``trackloop bench``: the engine's speed against the per-trial loop, and the compiled kernels
against the numpy oracle."""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

from trackloop import __version__
from trackloop.calibration.handeye import CalibrationOptions
from trackloop.cli import _args
from trackloop.studies.bench import DEFAULT_THREADS, TWIN_REPETITIONS
from trackloop.studies.config import ENGINE_TRIALS_PER_S, MAX_REPETITIONS, about, preset

MAX_CALIBRATION_SAMPLES = CalibrationOptions().max_samples
MAX_WIRE_ITERATIONS = 10_000
MAX_CRC_KIB = 65_536
PYTHON_CRC_MB_S = 7
MAX_STREAM_SECONDS = 60
MAX_STUDY_TRIALS = 10_000_000
MAX_HAZARD_SEQUENCES = 100_000

#: Documented caps (docs/study-config.md) and the rough speeds (one core) of their estimates.
MAX_BASELINE_TRIALS = 10_000
MAX_REPEAT = 100
MAX_TWIN_BASELINE_TRIALS = 308  # the lab grid's trials: the sample is drawn without replacement
LOOP_TRIALS_PER_S = 130
PINOCCHIO_TRIALS_PER_S = 15


def thread_list(text: str) -> tuple[int, ...]:
    """``1,2`` -> (1, 2): whole numbers >= 1."""
    out = []
    for part in text.split(","):
        v = _args.count(part.strip())
        if v < 1:
            raise argparse.ArgumentTypeError(f"expected thread counts >= 1, got {text!r}")
        out.append(v)
    return tuple(out)


def register(sub: Any) -> None:
    p = sub.add_parser(
        "bench",
        help="time the batched engine against the per-trial loop",
        description="Times the batched engine on the simulation grid (102,184 trials) against "
        "the per-trial loop, the batched twin against a per-trial Pinocchio twin loop, and the "
        "lab preset; the compiled kernels (numba) side by side with the numpy oracle on the "
        "paper grid and the twin, at each thread count, with their compile time and a "
        "trial-by-trial check of their results; the CRC-64 of OpenIGTLink bodies, compiled and "
        "pure Python, and the tracker link on a PLUS-like stream of an ultrasound image beside "
        "the tool. Progress goes to stderr, results to stdout.",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object (default: a summary)")
    p.add_argument(
        "--baseline-trials",
        type=_args.count,
        default=1000,
        metavar="N",
        help="trials of the grid sampled for the per-trial baseline, 1 to "
        f"{MAX_BASELINE_TRIALS:,} (default 1000)",
    )
    p.add_argument(
        "--repeat",
        type=_args.count,
        default=3,
        metavar="N",
        help=f"engine runs (and CRC runs), 1 to {MAX_REPEAT}; the median is reported (default 3)",
    )
    p.add_argument(
        "--seed", type=_args.count, default=0, metavar="N", help="seed of the samples (default 0)"
    )
    p.add_argument(
        "--twin-repetitions",
        type=_args.count,
        default=TWIN_REPETITIONS,
        metavar="N",
        help="repetitions of the lab grid (308 trials) for the batched twin, 1 to "
        f"{MAX_REPETITIONS:,} (default {TWIN_REPETITIONS}: {308 * TWIN_REPETITIONS:,} trials, a "
        "study's size)",
    )
    p.add_argument(
        "--threads",
        type=thread_list,
        default=DEFAULT_THREADS,
        metavar="LIST",
        help="thread counts to time the compiled kernels at, comma-separated, each at most "
        "NUMBA_NUM_THREADS (larger ones are left out; default 1,2)",
    )
    p.add_argument(
        "--no-compiled",
        action="store_true",
        help="leave out the compiled kernels (numpy only, as before they existed)",
    )
    p.add_argument(
        "--twin-baseline-trials",
        type=_args.count,
        default=30,
        metavar="N",
        help="trials of the per-trial Pinocchio twin loop, at most "
        f"{MAX_TWIN_BASELINE_TRIALS} (default 30; 0 skips the twin entry)",
    )
    p.add_argument(
        "--lab-repetitions",
        type=_args.count,
        default=20,
        metavar="N",
        help=f"time the lab preset with this many repetitions, at most {MAX_REPETITIONS:,} "
        "(default 20; 0 skips)",
    )
    p.add_argument(
        "--calibration-samples",
        type=_args.count,
        default=100_000,
        metavar="N",
        help="time `calibrate` on this many simulated pose samples, at most "
        f"{MAX_CALIBRATION_SAMPLES:,} (default 100,000; 0 skips)",
    )
    p.add_argument(
        "--wire-iterations",
        type=_args.count,
        default=200,
        metavar="N",
        help="measure + command iterations over loopback against an in-process virtual lab, "
        f"at most {MAX_WIRE_ITERATIONS:,} (default 200; 0 skips)",
    )
    p.add_argument(
        "--crc-kb",
        type=_args.count,
        default=2048,
        metavar="N",
        help="time the CRC-64 of OpenIGTLink bodies, compiled and pure Python, on N KiB of "
        f"random bytes, at most {MAX_CRC_KIB:,} (default 2048; 0 skips)",
    )
    p.add_argument(
        "--stream-seconds",
        type=_args.count,
        default=3,
        metavar="S",
        help="run the tracker link for S seconds on a PLUS-like stream from a process of its "
        "own: a 640x480 8-bit IMAGE at 30 fps beside the tool's TRANSFORM at 200 Hz on one "
        f"connection, at most {MAX_STREAM_SECONDS} (default 3; 0 skips)",
    )
    p.add_argument(
        "--study-trials",
        type=_args.count,
        default=0,
        metavar="N",
        help="time `trackloop study` on a built-in lab Monte Carlo of N trials in a process of "
        f"its own (wall time, peak memory), at most {MAX_STUDY_TRIALS:,} (default 0: skipped; "
        "1000000 is the issue's 10^6-trial figure, about 2 minutes)",
    )
    p.add_argument(
        "--hazards",
        type=_args.count,
        default=0,
        metavar="N",
        help="run the safety issue's hostile scenarios on the twin in process (a frozen "
        "tracker, a far target, a far calibration, absurd settings) and a fault campaign of N "
        f"random fault sequences, at most {MAX_HAZARD_SEQUENCES:,} (default 0: skipped; "
        "docs/safety.md)",
    )
    p.add_argument(
        "--study-workers",
        type=_args.count,
        default=1,
        metavar="N",
        help="processes of that study (default 1: in one process)",
    )
    p.set_defaults(run=run)


def check_args(args: argparse.Namespace) -> None:
    """Bounds and caps of every count, before any work."""
    from trackloop.studies.lab import repetitions_size

    _args.check_at_least("--baseline-trials", args.baseline_trials, 1)
    n = args.baseline_trials
    _args.check_cap(
        "--baseline-trials",
        n,
        MAX_BASELINE_TRIALS,
        f"{n:,} per-trial loop trials ({about(n / LOOP_TRIALS_PER_S)} at "
        f"~{LOOP_TRIALS_PER_S} trials/s)",
    )
    _args.check_at_least("--repeat", args.repeat, 1)
    n = args.repeat * preset("simulation").n_trials
    _args.check_cap(
        "--repeat",
        args.repeat,
        MAX_REPEAT,
        f"{args.repeat:,} engine runs, {n:,} trials ({about(n / ENGINE_TRIALS_PER_S)} at "
        f"~{ENGINE_TRIALS_PER_S:,} trials/s)",
    )
    if args.twin_baseline_trials > 0:
        _args.check_at_least("--twin-repetitions", args.twin_repetitions, 1)
    _args.check_cap(
        "--twin-repetitions",
        args.twin_repetitions,
        MAX_REPETITIONS,
        repetitions_size(args.twin_repetitions),
    )
    n = args.twin_baseline_trials
    _args.check_cap(
        "--twin-baseline-trials",
        n,
        MAX_TWIN_BASELINE_TRIALS,
        f"{n:,} per-trial Pinocchio twin trials ({about(n / PINOCCHIO_TRIALS_PER_S)} at "
        f"~{PINOCCHIO_TRIALS_PER_S} trials/s), more than the lab grid holds",
    )
    _args.check_cap(
        "--lab-repetitions",
        args.lab_repetitions,
        MAX_REPETITIONS,
        repetitions_size(args.lab_repetitions),
    )
    n = args.calibration_samples
    _args.check_cap(
        "--calibration-samples",
        n,
        MAX_CALIBRATION_SAMPLES,
        f"{n:,} pose samples (the most one calibration takes)",
    )
    if 0 < n < 3:
        _args.check_at_least("--calibration-samples", n, 3)
    n = args.wire_iterations
    _args.check_cap(
        "--wire-iterations",
        n,
        MAX_WIRE_ITERATIONS,
        f"{n:,} loopback iterations ({about(n * 0.01)} at ~10 ms each)",
    )
    n = args.crc_kb
    _args.check_cap(
        "--crc-kb",
        n,
        MAX_CRC_KIB,
        f"{n:,} KiB through the pure-Python CRC {args.repeat} times "
        f"({about(args.repeat * n * 1024 / (PYTHON_CRC_MB_S * 1e6))} at ~{PYTHON_CRC_MB_S} MB/s)",
    )
    _args.check_cap(
        "--stream-seconds",
        args.stream_seconds,
        MAX_STREAM_SECONDS,
        f"a {args.stream_seconds} s stream",
    )
    _args.check_cap(
        "--hazards",
        args.hazards,
        MAX_HAZARD_SEQUENCES,
        f"{args.hazards:,} fault sequences ({about(args.hazards / 17)} at ~17 sequences/s)",
    )
    n = args.study_trials
    _args.check_cap(
        "--study-trials",
        n,
        MAX_STUDY_TRIALS,
        f"{n:,} lab Monte Carlo trials ({about(n / 8_000)} at ~8,000 trials/s)",
    )


def run(args: argparse.Namespace) -> int:
    from trackloop.studies.bench import (
        bench_calibration,
        bench_engine,
        bench_lab,
        bench_twin,
        bench_wire,
    )

    check_args(args)
    t0 = time.perf_counter()

    def note(msg: str) -> None:  # progress, on stderr (with --json too: stdout is the JSON)
        print(f"  {msg} ...", file=sys.stderr, flush=True)

    compiled = not args.no_compiled
    kern: dict[str, Any] | None = None
    if compiled:
        import numba

        from trackloop import kernels
        from trackloop.studies.bench import thread_counts, warm_up_kernels

        note("compiling the kernels (or loading them from numba's cache)")
        kern = {
            "numba": numba.__version__,
            "max_threads": kernels.max_threads(),
            "threads": list(thread_counts(args.threads)),
            "warm_up": warm_up_kernels(),
        }
    res = bench_engine(args.baseline_trials, args.repeat, args.seed, note, compiled, args.threads)
    if kern is not None:
        kern["paper_grid"] = res.get("compiled")
    twin = None
    if args.twin_baseline_trials > 0:
        twin = bench_twin(
            args.twin_repetitions,
            args.twin_baseline_trials,
            args.seed,
            note,
            compiled,
            args.threads,
        )
    lab = None
    if args.lab_repetitions > 0:
        note(f"lab preset, {args.lab_repetitions} repetitions")
        lab = bench_lab(args.lab_repetitions, args.seed)
    cal = None
    if args.calibration_samples > 0:
        note(f"calibration, {args.calibration_samples:,} samples")
        cal = bench_calibration(args.calibration_samples, args.seed)
    study = None
    if args.study_trials > 0:
        from trackloop.studies.bench import bench_study

        note(f"study, {args.study_trials:,} lab Monte Carlo trials")
        study = bench_study(args.study_trials, max(1, args.study_workers))
    wire = None
    if args.wire_iterations > 0:
        note(f"wire, {args.wire_iterations} iterations over loopback")
        wire = bench_wire(args.wire_iterations)
    crc = None
    if args.crc_kb > 0:
        from trackloop.studies.bench import bench_crc

        note(f"CRC-64 on {args.crc_kb:,} KiB")
        crc = bench_crc(args.crc_kb, args.repeat, args.seed, compiled)
    stream = None
    if args.stream_seconds > 0:
        from trackloop.studies.bench import bench_tracker_stream

        note(f"tracker link on an IMAGE + TRANSFORM stream, {args.stream_seconds} s")
        stream = bench_tracker_stream(float(args.stream_seconds), compiled=compiled)
    hazards = None
    if args.hazards > 0:
        from trackloop.testing.hazards import hazard_table

        note(f"hazards: the hostile scenarios and {args.hazards:,} fault sequences")
        hazards = hazard_table(args.hazards)
    if args.json:
        keys = ("trials", "engine_s", "baseline_trials", "baseline_s", "speedup")
        out: dict[str, Any] = {k: res[k] for k in keys}
        if twin is not None:
            out["twin"] = twin
        if lab is not None:
            out["lab"] = lab
        if cal is not None:
            out["calibration"] = cal
        if wire is not None:
            out["wire"] = wire
        if crc is not None:
            out["crc"] = crc
        if stream is not None:
            out["tracker_stream"] = stream
        if study is not None:
            out["study"] = study
        if hazards is not None:
            out["hazards"] = hazards
        if kern is not None:
            out["kernels"] = kern
        reasons: dict[str, str] = {}
        out = _args.finite_or_null(out, reasons)
        out["reasons"] = reasons
        print(_args.dumps(out))
        return 0
    print(f"trackloop {__version__} bench")
    print(
        f"  engine: {res['trials']:,} trials in {res['engine_s']:.3f} s "
        f"(median of {len(res['engine_runs_s'])})"
    )
    print(f"  per-trial loop: {res['baseline_trials']:,} trials in {res['baseline_s']:.2f} s")
    print(f"  speedup per trial: {_args.num(res['speedup'], '.0f')}x")
    if kern is not None:
        w = kern["warm_up"]
        groups = ", ".join(f"{k} {v:.1f}" for k, v in w["groups_s"].items())
        print(
            f"  kernels: numba {kern['numba']}, up to {kern['max_threads']} threads; compile or "
            f"cache load {w['total_s']:.1f} s ({groups}), not in the times below"
        )
        paper = kern["paper_grid"]
        if paper is not None:
            print(f"  paper grid (numpy): {res['trials']:,} trials in {res['engine_s']:.3f} s")
            for t, row in paper["threads"].items():
                print(
                    f"  paper grid (compiled, {_threads(t)}): {row['s']:.3f} s, "
                    f"{_args.num(row['ratio'], '.1f')}x numpy"
                )
            print(f"  paper grid, compiled = numpy: {_equal(paper['equal'])}")
    if twin is not None:
        print(
            f"  twin (numpy oracle), batched: {twin['batched_moves']:,} targeting iterations "
            f"({twin['batched_trials']:,} trials) in {twin['batched_s']:.2f} s = "
            f"{twin['batched_iterations_per_s']:,.0f} /s"
        )
        if twin.get("compiled") is not None:
            for t, row in twin["compiled"]["threads"].items():
                print(
                    f"  twin (compiled, {_threads(t)}): {row['s']:.2f} s = "
                    f"{row['iterations_per_s']:,.0f} /s, {_args.num(row['ratio'], '.1f')}x "
                    "numpy"
                )
            print(f"  twin, compiled = numpy: {_equal(twin['compiled']['equal'])}")
        print(
            f"  twin, per-trial Pinocchio loop: {twin['baseline_moves']:,} in "
            f"{twin['baseline_s']:.2f} s = {twin['baseline_iterations_per_s']:,.0f} /s"
        )
        print(
            f"  twin speedup (numpy batched over per-trial): {_args.num(twin['speedup'], '.0f')}x"
        )
    if lab is not None:
        print(
            f"  lab preset: {lab['trials']:,} trials ({lab['repetitions']} repetitions) in "
            f"{lab['elapsed_s']:.1f} s (twin engine {lab['engine_s']:.1f} s)"
        )
    if cal is not None:
        print(
            f"  calibration: {cal['samples']:,} samples ({cal['stations']:,} stations) in "
            f"{cal['elapsed_s']:.1f} s, peak memory {cal['peak_rss_mb']:,.0f} MB; X off by "
            f"{cal['x_error_mm']:.3f} mm / {cal['x_error_deg']:.3f} deg"
        )
    if wire is not None:
        print(
            f"  wire: measure + command over loopback, median {wire['round_trip_median_ms']:.1f}"
            f" ms, p99 {wire['round_trip_p99_ms']:.1f} ms ({wire['iterations']} iterations, "
            f"tracker at {wire['tracker_rate_hz']:g} Hz); supervisor "
            f"{wire['supervisor_median_ms']:.2f} ms median, p99 "
            f"{wire['supervisor_p99_ms']:.2f} ms"
        )
    if crc is not None:
        compiled_part = (
            f"compiled {crc['compiled_mb_s']:,.0f} MB/s, "
            if crc["compiled_mb_s"] is not None
            else "compiled left out, "
        )
        same = (
            f" ({_args.num(crc['ratio'], '.0f')}x), same value: {'yes' if crc['equal'] else 'NO'}"
            if crc["equal"] is not None
            else ""
        )
        print(
            f"  CRC-64 on {crc['bytes'] // 1024:,} KiB: {compiled_part}pure Python "
            f"{crc['python_mb_s']:.1f} MB/s{same}"
        )
    if stream is not None:
        print(
            f"  tracker link, {stream['image_cols']}x{stream['image_rows']} 8-bit IMAGE at "
            f"{stream['image_fps']:g} fps "
            f"+ tool at {stream['tool_hz']:g} Hz ({stream['stream_mb_s']:.1f} MB/s, "
            f"{stream['seconds']:g} s, {stream['crc']} CRC): {stream['tool_received']:,} of "
            f"{stream['tool_sent']:,} tool frames"
            f"{'' if stream['in_order'] else ' (NOT in order)'}, longest gap "
            f"{stream['longest_gap_ms']:.1f} ms (median {stream['median_gap_ms']:.1f}, p99 "
            f"{stream['p99_gap_ms']:.1f}; {stream['longest_own_gap_ms']:.1f} without the waits "
            f"for a core), reader CPU {stream['reader_cpu_percent']:.0f} %"
            + (f"; stopped: {stream['stopped']}" if stream["stopped"] else "")
        )
    if study is not None:
        print(
            f"  study: {study['trials']:,} lab Monte Carlo trials ({study['workers']} process"
            f"{'' if study['workers'] == 1 else 'es'}) in {study['elapsed_s']:.1f} s = "
            f"{study['trials_per_s']:,.0f} trials/s, peak memory {study['peak_rss_mb']:,.0f} MB"
            + (
                f" (largest worker {study['worker_peak_rss_mb']:,.0f} MB)"
                if study.get("worker_peak_rss_mb")
                else ""
            )
        )
    if hazards is not None:
        _print_hazards(hazards)
    print(f"elapsed {time.perf_counter() - t0:.1f} s")
    return 0


def _print_hazards(h: dict[str, Any]) -> None:
    for name, row in h["frozen_tracker"].items():
        stops = ", ".join(f"{k} {v}" for k, v in row["stops"].items())
        print(
            f"  hazards, frozen tracker ({name}, {row['runs']} runs): {stops}; at most "
            f"{row['moves_after_freeze_max']} move(s) and {row['walk_after_freeze_mm_max']:.2f} "
            "mm after the freeze"
        )
    for key in ("target_100_mm_away", "target_900_mm_away"):
        rows = h[key]
        said = ", ".join(
            f"{k} exit {r['exit_code']} ({r['commands_sent']} sent)" for k, r in rows.items()
        )
        print(f"  hazards, {key.replace('_', ' ')}: {said}")
    r = h["refine_at_120_deg"]
    print(
        f"  hazards, refine at 120 deg: {r['reached']} of {r['runs']} reached, moves median "
        f"{r['moves_median']:g}, max {r['moves_max']}; farthest command "
        f"{r['farthest_command_from_start_mm']:.1f} mm from the start"
    )
    a = h["absurd_settings"]
    print(f"  hazards, absurd settings: {a['refused']} of {a['tried']} refused")
    c = h.get("campaign")
    if c is not None:
        faults = ", ".join(f"{k} {v}" for k, v in c["faults_played"].items())
        stops = ", ".join(f"{k} {v}" for k, v in c["stops"].items())
        print(
            f"  hazards, fault campaign: {c['sequences']:,} sequences, {c['commands_checked']:,}"
            f" commands checked, every invariant held; faults {faults}; stops {stops}"
        )


def _threads(t: str) -> str:
    return f"{t} thread" + ("" if t == "1" else "s")


def _equal(eq: dict[str, Any]) -> str:
    """``yes (stop codes, iterations; residuals within 3e-12)`` or what differs."""
    same = [k.removesuffix("_equal") for k, v in eq.items() if k.endswith("_equal") and v]
    differ = [k.removesuffix("_equal") for k, v in eq.items() if k.endswith("_equal") and not v]
    diffs = [float(v) for k, v in eq.items() if k.endswith("_max_diff")]
    worst = max(diffs) if diffs and all(math.isfinite(d) for d in diffs) else float("nan")
    tail = f"residuals within {worst:.1g}" if math.isfinite(worst) else "residuals differ in NaN"
    if differ:
        return f"NO: {', '.join(differ)} differ ({tail})"
    return f"yes ({', '.join(same)} equal trial by trial; {tail})"
