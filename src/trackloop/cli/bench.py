"""``trackloop bench``: the engine's speed against the per-trial loop."""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from trackloop import __version__
from trackloop.cli import _args


def register(sub: Any) -> None:
    p = sub.add_parser("bench", help="time the batched engine against the per-trial loop")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--baseline-trials",
        type=_args.count,
        default=1000,
        help="trials of the grid sampled for the per-trial baseline (default 1000)",
    )
    p.add_argument(
        "--repeat",
        type=_args.count,
        default=3,
        help="engine runs; the median is reported (default 3)",
    )
    p.add_argument("--seed", type=_args.count, default=0, help="seed of the baseline's sample")
    p.add_argument(
        "--twin-repetitions",
        type=_args.count,
        default=3,
        help="repetitions of the lab grid for the batched twin (default 3)",
    )
    p.add_argument(
        "--twin-baseline-trials",
        type=_args.count,
        default=30,
        help="trials of the per-trial Pinocchio twin loop (default 30; 0 skips the twin entry)",
    )
    p.add_argument(
        "--lab-repetitions",
        type=_args.count,
        default=20,
        help="time the lab preset with this many repetitions (default 20; 0 skips)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from trackloop.errors import InputError
    from trackloop.studies.bench import bench_engine, bench_lab, bench_twin

    if args.repeat < 1 or args.baseline_trials < 1:
        raise InputError("--repeat and --baseline-trials: expected whole numbers >= 1")
    if args.twin_baseline_trials > 0 and args.twin_repetitions < 1:
        raise InputError("--twin-repetitions: expected a whole number >= 1")
    t0 = time.perf_counter()

    def note(msg: str) -> None:
        if not args.json:
            print(f"  {msg} ...", file=sys.stderr)

    res = bench_engine(args.baseline_trials, args.repeat, args.seed, progress=note)
    twin = None
    if args.twin_baseline_trials > 0:
        twin = bench_twin(args.twin_repetitions, args.twin_baseline_trials, args.seed, note)
    lab = None
    if args.lab_repetitions > 0:
        note(f"lab preset, {args.lab_repetitions} repetitions")
        lab = bench_lab(args.lab_repetitions, args.seed)
    if args.json:
        keys = ("trials", "engine_s", "baseline_trials", "baseline_s", "speedup")
        out: dict[str, Any] = {k: res[k] for k in keys}
        if twin is not None:
            out["twin"] = twin
        if lab is not None:
            out["lab"] = lab
        print(json.dumps(out))
        return 0
    print(f"trackloop {__version__} bench")
    print(
        f"  engine: {res['trials']:,} trials in {res['engine_s']:.3f} s "
        f"(median of {len(res['engine_runs_s'])})"
    )
    print(f"  per-trial loop: {res['baseline_trials']:,} trials in {res['baseline_s']:.2f} s")
    print(f"  speedup per trial: {res['speedup']:.0f}x")
    if twin is not None:
        print(
            f"  twin, batched: {twin['batched_moves']:,} targeting iterations in "
            f"{twin['batched_s']:.2f} s = {twin['batched_iterations_per_s']:,.0f} /s"
        )
        print(
            f"  twin, per-trial Pinocchio loop: {twin['baseline_moves']:,} in "
            f"{twin['baseline_s']:.2f} s = {twin['baseline_iterations_per_s']:,.0f} /s"
        )
        print(f"  twin speedup: {twin['speedup']:.0f}x")
    if lab is not None:
        print(
            f"  lab preset: {lab['trials']:,} trials ({lab['repetitions']} repetitions) in "
            f"{lab['elapsed_s']:.1f} s (twin engine {lab['engine_s']:.1f} s)"
        )
    print(f"elapsed {time.perf_counter() - t0:.1f} s")
    return 0
