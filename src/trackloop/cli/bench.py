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
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from trackloop.errors import InputError
    from trackloop.studies.bench import bench_engine

    if args.repeat < 1 or args.baseline_trials < 1:
        raise InputError("--repeat and --baseline-trials: expected whole numbers >= 1")
    t0 = time.perf_counter()

    def note(msg: str) -> None:
        if not args.json:
            print(f"  {msg} ...", file=sys.stderr)

    res = bench_engine(args.baseline_trials, args.repeat, args.seed, progress=note)
    if args.json:
        out = {
            k: res[k] for k in ("trials", "engine_s", "baseline_trials", "baseline_s", "speedup")
        }
        print(json.dumps(out))
        return 0
    print(f"trackloop {__version__} bench")
    print(
        f"  engine:   {res['trials']:,} trials in {res['engine_s']:.3f} s "
        f"(median of {len(res['engine_runs_s'])})"
    )
    print(f"  per-trial loop: {res['baseline_trials']:,} trials in {res['baseline_s']:.2f} s")
    print(
        f"  speedup per trial: {res['speedup']:.0f}x   (elapsed {time.perf_counter() - t0:.1f} s)"
    )
    return 0
