"""Benchmarks: the batched engine against the straightforward per-trial loop, and the compiled
kernels against the numpy code they were checked against.

The per-trial baseline is :class:`~trackloop.targeting.loop.TargetingLoop` driving the paper's
ideal robot and noise-free tracker, one trial after another: the same algorithm, 4x4 matrices,
SVD re-orthonormalisation, input checks on every move, as a user's own script would be.

The compiled kernels (:mod:`trackloop.kernels`) are timed side by side with the numpy oracle on
the same input, at each thread count asked for, after :func:`trackloop.kernels.warm_up` (its
time is reported apart), and their results are compared with the oracle's trial by trial.

The tracker link's reading is timed twice: the CRC-64 of OpenIGTLink bodies, compiled beside the
pure-Python oracle (:func:`bench_crc`), and the link itself following a PLUS-like stream of an
ultrasound IMAGE beside the tool, served from a process of its own (:func:`bench_tracker_stream`).
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from trackloop import kernels
from trackloop.models.paper import IdealRobot, RigidTracker
from trackloop.studies.config import preset
from trackloop.studies.engine import BatchResult, run_batch
from trackloop.studies.grid import Grid, build_grid
from trackloop.targeting.loop import LoopResult, TargetingLoop
from trackloop.targeting.stopping import Decision, StopRule


def per_trial(grid: Grid, rows: np.ndarray, rule: StopRule, gain: float = 1.0) -> list[LoopResult]:
    """Run trials ``rows`` of ``grid`` one by one through the single-trial loop."""
    out = []
    for i in rows:
        robot = IdealRobot(grid.T_base_tcp0[i])
        loop = TargetingLoop(grid.T_tcp_tool_est[i], rule, gain)
        out.append(loop.run(robot, RigidTracker(robot), grid.T_tracker_target[i]))
    return out


#: Thread counts the compiled kernels are timed at by default.
DEFAULT_THREADS = (1, 2)

#: Repetitions of the lab grid (308 trials each) in the twin entry: 100,100 trials, the size
#: of a study.
TWIN_REPETITIONS = 325


def thread_counts(threads: tuple[int, ...] | None) -> tuple[int, ...]:
    """The thread counts to time: ``threads`` (default :data:`DEFAULT_THREADS`) without those
    above :func:`trackloop.kernels.max_threads`, at least ``(1,)``."""
    top = kernels.max_threads()
    asked = DEFAULT_THREADS if threads is None else threads
    return tuple(sorted({t for t in asked if 1 <= t <= top})) or (1,)


def warm_up_kernels() -> dict[str, Any]:
    """:func:`trackloop.kernels.warm_up` timed: seconds per kernel group and in all."""
    per = kernels.warm_up()
    return {"total_s": sum(per.values()), "groups_s": per}


def _median_time(run: Callable[[], Any], repeat: int) -> tuple[float, list[float], Any]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = run()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times, out


def _max_abs(a: np.ndarray, b: np.ndarray) -> float:
    """Largest ``|a - b|`` where both are finite (0 if none); NaN where only one is."""
    fa, fb = np.isfinite(a), np.isfinite(b)
    if not np.array_equal(fa, fb):
        return float("nan")
    return float(np.max(np.abs(a[fa] - b[fa]), initial=0.0))


def compare_batch(ref: BatchResult, res: BatchResult) -> dict[str, Any]:
    """Trial-by-trial agreement of two engine results: codes and iterations equal, largest
    differences of the final residuals."""
    return {
        "stop_equal": bool(np.array_equal(ref.stop, res.stop)),
        "iterations_equal": bool(np.array_equal(ref.iterations, res.iterations)),
        "final_mm_max_diff": _max_abs(ref.final_mm, res.final_mm),
        "final_deg_max_diff": _max_abs(ref.final_deg, res.final_deg),
    }


def bench_paper_compiled(
    grid: Grid,
    rule: StopRule,
    reference: BatchResult,
    numpy_s: float,
    repeat: int = 3,
    threads: tuple[int, ...] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The fused paper kernel (:func:`trackloop.kernels.paper.run_batch_compiled`) on ``grid``
    at each thread count (median of ``repeat`` runs), against the numpy engine's time
    ``numpy_s`` and result ``reference`` on the same grid."""
    from trackloop.kernels.paper import run_batch_compiled

    out: dict[str, Any] = {"threads": {}}
    res = None
    for t in thread_counts(threads):
        if progress:
            progress(f"paper grid, compiled, {t} thread{'s' if t > 1 else ''}")
        with kernels.threads(t):
            med, times, res = _median_time(
                lambda: run_batch_compiled(
                    grid.T_base_tcp0, grid.T_tracker_target, grid.T_tcp_tool_est, rule
                ),
                repeat,
            )
        out["threads"][str(t)] = {"s": med, "runs_s": times, "ratio": numpy_s / med}
    assert res is not None
    out["equal"] = compare_batch(reference, res)
    return out


def bench_engine(
    baseline_trials: int = 1000,
    repeat: int = 3,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
    compiled: bool = True,
    threads: tuple[int, ...] | None = None,
) -> dict[str, Any]:
    """Time the engine on the whole simulation grid (median of ``repeat`` runs) and the
    per-trial loop on a uniform random sample of it; compare time per trial. With
    ``compiled``, also the fused compiled kernel on the grid (``"compiled"``: see
    :func:`bench_paper_compiled`)."""
    cfg = preset("simulation")
    grid = build_grid(cfg)
    times = []
    ref = None
    for k in range(repeat):
        if progress:
            progress(f"engine run {k + 1}/{repeat}")
        t0 = time.perf_counter()
        ref = run_batch(
            grid.T_base_tcp0,
            grid.T_tracker_target,
            grid.T_tcp_tool_est,
            cfg.rule,
            backend="numpy",  # the oracle, timed beside the compiled kernel
        )
        times.append(time.perf_counter() - t0)
    engine_s = statistics.median(times)
    assert ref is not None
    comp = (
        bench_paper_compiled(grid, cfg.rule, ref, engine_s, repeat, threads, progress)
        if compiled
        else None
    )
    rows = np.random.default_rng(seed).choice(
        grid.n, size=min(baseline_trials, grid.n), replace=False
    )
    if progress:
        progress(f"per-trial loop on {rows.size} sampled trials")
    t0 = time.perf_counter()
    per_trial(grid, rows, cfg.rule)
    baseline_s = time.perf_counter() - t0
    speedup = (baseline_s / rows.size) / (engine_s / grid.n)
    return {
        "trials": grid.n,
        "engine_s": engine_s,
        "baseline_trials": int(rows.size),
        "baseline_s": baseline_s,
        "speedup": speedup,
        "engine_runs_s": times,
        "seed": seed,
        "compiled": comp,
    }


class PinocchioTwinRobot:
    """The per-trial baseline of the twin: the same controller behaviour as
    :class:`~trackloop.models.robot_twin.TwinRobot` (nominal IK from the current joints, same
    method and tolerances, true FK for where the arm ends), with Pinocchio doing every forward
    kinematics and Jacobian. Used by the benchmark only."""

    def __init__(self, nominal: Any, true_robot: Any, q_start: np.ndarray) -> None:
        import pinocchio as pin

        from trackloop.models import kinematics as kin

        self._pin = pin
        self._kin = kin
        self.nominal_model = kin.to_pinocchio(nominal)
        self.nominal_data = self.nominal_model.createData()
        self.true_model = kin.to_pinocchio(true_robot)
        self.true_data = self.true_model.createData()
        self.q = np.array(q_start, dtype=np.float64)
        self.moves = 0

    def _fk(self, model: Any, data: Any) -> np.ndarray:
        pin = self._pin
        pin.forwardKinematics(model, data, self.q)
        fid = model.getFrameId(self._kin.PIN_TCP_FRAME)
        pin.updateFramePlacement(model, data, fid)
        T = np.array(data.oMf[fid].homogeneous)
        T[:3, 3] *= 1000.0
        return T

    def pose(self) -> np.ndarray:
        return self._fk(self.nominal_model, self.nominal_data)

    def true_pose(self) -> np.ndarray:
        return self._fk(self.true_model, self.true_data)

    def move(self, T_base_tcp: np.ndarray) -> None:
        from trackloop.errors import Unreachable

        q, ok, status = self._kin.ik_single_pinocchio(
            self.nominal_model, self.nominal_data, T_base_tcp, self.q
        )
        if not ok:
            raise Unreachable(f"IK {status.label}")
        self.q = q
        self.moves += 1


def _true_tool_pose(scene: Any, robot: PinocchioTwinRobot) -> np.ndarray:
    return np.asarray(scene.true_T_tracker_tool(robot.true_pose()))


def twin_moves(res: Any) -> int:
    """Targeting iterations (moves) of a twin run: every move after ``B0`` plus the move to
    ``B0`` of each trial that reached it."""
    return int(res.moves_total + np.count_nonzero(res.stop != Decision.UNREACHABLE))


def compare_twin(ref: Any, res: Any) -> dict[str, Any]:
    """Trial-by-trial agreement of two twin results (:class:`TwinBatchResult`)."""
    return {
        "stop_equal": bool(np.array_equal(ref.stop, res.stop)),
        "iterations_equal": bool(np.array_equal(ref.iterations, res.iterations)),
        "moves_equal": ref.moves_total == res.moves_total,
        "final_mm_max_diff": _max_abs(ref.final_mm, res.final_mm),
        "final_deg_max_diff": _max_abs(ref.final_deg, res.final_deg),
        "true_mm_max_diff": _max_abs(ref.true_mm, res.true_mm),
        "true_deg_max_diff": _max_abs(ref.true_deg, res.true_deg),
    }


def bench_twin(
    repetitions: int = TWIN_REPETITIONS,
    baseline_trials: int = 30,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
    compiled: bool = True,
    threads: tuple[int, ...] | None = None,
) -> dict[str, Any]:
    """Targeting iterations (moves) per second: the batched twin on ``repetitions`` copies of
    the lab grid (default 100,100 trials, a study's size) against a per-trial loop
    (``TargetingLoop`` + Pinocchio twin robot + ``TwinTracker``) on a uniform sample of the same
    trials. Both without repeatability noise, same frames and tracker.

    The batched figures (``batched_*``) are the numpy oracle's (every kernel on numpy); with
    ``compiled``, ``"compiled"`` holds :func:`trackloop.kernels.twin.run_twin_batch_compiled`
    on the same trials and random stream at each thread count, its ratio to the oracle and the
    trial-by-trial comparison with it.
    """
    from trackloop.errors import Unreachable
    from trackloop.models import tracker as trk
    from trackloop.models.lab import build_scene
    from trackloop.studies.lab import LabConfig, true_arms
    from trackloop.studies.lab_engine import run_twin_batch

    cfg = LabConfig(repetitions=repetitions, seed=seed)
    scene = build_scene(cfg.layout)
    arm = true_arms(scene, LabConfig(repetitions=1, seed=seed))[0]
    g = build_grid(
        cfg.study,
        T_base_tcp_nominal=scene.T_base_tcp_home,
        T_tracker_target_nominal=scene.T_tracker_target,
        T_tcp_tool=scene.T_tcp_tool,
    )
    rows = np.tile(np.arange(g.n), repetitions)
    dh = np.broadcast_to(arm.dh, (rows.size, *arm.dh.shape))
    tool = np.broadcast_to(arm.T_flange_tcp, (rows.size, 4, 4))
    args = (scene, dh, tool, g.T_base_tcp0[rows], g.T_tracker_target[rows], g.T_tcp_tool_est[rows])
    if progress:
        progress(f"batched twin (numpy oracle) on {rows.size:,} trials")
    t0 = time.perf_counter()
    with kernels.using("numpy"):
        res = run_twin_batch(*args, np.random.default_rng(seed), cfg.study.rule, frames=cfg.frames)
    batched_s = time.perf_counter() - t0
    batched_moves = twin_moves(res)
    comp: dict[str, Any] | None = None
    if compiled:
        from trackloop.kernels.twin import run_twin_batch_compiled

        comp = {"threads": {}}
        out = None
        for t in thread_counts(threads):
            if progress:
                progress(f"batched twin (compiled, {t} thread{'s' if t > 1 else ''})")
            with kernels.threads(t):
                t0 = time.perf_counter()
                out = run_twin_batch_compiled(
                    *args, np.random.default_rng(seed), cfg.study.rule, frames=cfg.frames
                )
                s_t = time.perf_counter() - t0
            comp["threads"][str(t)] = {
                "s": s_t,
                "iterations_per_s": twin_moves(out) / s_t,
                "ratio": batched_s / s_t,
            }
        assert out is not None
        comp["equal"] = compare_twin(res, out)
    sample = np.random.default_rng(seed).choice(g.n, size=min(baseline_trials, g.n), replace=False)
    if progress:
        progress(f"per-trial Pinocchio loop on {sample.size} trials")
    moves = 0
    t0 = time.perf_counter()
    for i in sample:
        robot = PinocchioTwinRobot(scene.robot, arm, scene.q_home)
        try:
            robot.move(g.T_base_tcp0[i])
        except Unreachable:  # an unreachable start: no trial, as in the batched run
            continue
        robot.moves = 0
        tracker = trk.TwinTracker(
            scene.tracker,
            scene.tool_drf,
            partial(_true_tool_pose, scene, robot),
            np.random.default_rng([seed, int(i)]),
            frames=cfg.frames,
        )
        TargetingLoop(g.T_tcp_tool_est[i], cfg.study.rule).run(
            robot, tracker, g.T_tracker_target[i]
        )
        moves += robot.moves + 1  # + the move to B0, as the batched count includes it
    baseline_s = time.perf_counter() - t0
    return {
        "batched_trials": int(rows.size),
        "batched_moves": batched_moves,
        "batched_s": batched_s,
        "batched_iterations_per_s": batched_moves / batched_s,
        "baseline_trials": int(sample.size),
        "baseline_moves": moves,
        "baseline_s": baseline_s,
        "baseline_iterations_per_s": moves / baseline_s,
        "speedup": (batched_moves / batched_s) / (moves / baseline_s),
        "compiled": comp,
    }


def bench_lab(repetitions: int = 20, seed: int = 0) -> dict[str, Any]:
    """Wall time of the lab preset's main run (all repetitions of the grid through the twin,
    calibration, metrics and technical accuracy; the report files not counted)."""
    from trackloop.studies.lab import LabConfig, run_lab

    t0 = time.perf_counter()
    res = run_lab(LabConfig(repetitions=repetitions, seed=seed))
    return {
        "repetitions": repetitions,
        "trials": int(res.result.stop.size),
        "elapsed_s": time.perf_counter() - t0,
        "engine_s": res.engine_s,
    }


def calibration_samples(n: int, seed: int = 0) -> Any:
    """``n`` pose samples of the lab scene's ``X`` and ``Y``: robot poses spread ±25° and
    ±300 mm about home, tracker noise of 0.1 mm and 0.02° per axis on each DRF pose."""
    from trackloop.calibration import PoseSamples
    from trackloop.geometry import transforms as tf
    from trackloop.models.lab import build_scene

    scene = build_scene()
    rng = np.random.default_rng([seed, 4])
    B = tf.compose(
        scene.T_base_tcp_home,
        tf.pose_from_rotvec(
            rng.uniform(-np.radians(25), np.radians(25), (n, 3)), rng.uniform(-300, 300, (n, 3))
        ),
    )

    def noisy(T: np.ndarray) -> np.ndarray:
        e = tf.pose_from_rotvec(rng.normal(0, np.radians(0.02), (n, 3)), rng.normal(0, 0.1, (n, 3)))
        return tf.compose(T, e)

    G = np.broadcast_to(scene.T_tracker_basedrf, (n, 4, 4))
    M = tf.compose(G, scene.T_basedrf_base, B, scene.T_tcp_tool)
    return PoseSamples(B, noisy(M), noisy(np.array(G))), scene


def bench_calibration(n: int = 100_000, seed: int = 0) -> dict[str, Any]:
    """Time and peak memory (the process's, ``ru_maxrss``) of :func:`calibrate` on ``n``
    samples, with the estimate's error against the scene's true ``X``."""
    import resource

    from trackloop.calibration import calibrate, pose_error

    samples, scene = calibration_samples(n, seed)
    t0 = time.perf_counter()
    cal = calibrate(samples)
    elapsed = time.perf_counter() - t0
    mm, deg = pose_error(cal.T_tcp_tool, scene.T_tcp_tool)
    return {
        "samples": n,
        "elapsed_s": elapsed,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "x_error_mm": mm,
        "x_error_deg": deg,
        "stations": cal.diversity.n_stations,
    }


def bench_wire(iterations: int = 200, rate_hz: float = 200.0) -> dict[str, Any]:
    """One measure + command iteration over loopback, and the supervisor's overhead.

    A :class:`~trackloop.hardware.virtual_lab.VirtualLab` (in this process, ports 0, moves that
    take no time, the tracker stream at ``rate_hz``) serves the tracker and the robot; the
    iteration is ``IgtlTracker.measure()`` (waits for the next new frame) then
    ``IgtlRobot.move()`` of a 0.1 mm step (TGT, ACK, settled STATUS). The supervisor's time is
    its three checks per iteration (measurement gate, divergence, command with the kinematic
    model's reachability), measured apart from the wire.
    """
    from dataclasses import replace

    from trackloop.geometry import transforms as tf
    from trackloop.hardware.robot_link import IgtlRobot, RobotLinkConfig
    from trackloop.hardware.tracker_link import IgtlTracker
    from trackloop.hardware.virtual_lab import VirtualLab, VirtualLabConfig
    from trackloop.targeting.supervisor import SafetyLimits, Supervisor

    base = VirtualLabConfig()
    cfg = replace(
        base,
        tracker_server=replace(base.tracker_server, port=0, rate_hz=rate_hz),
        robot_server=replace(base.robot_server, port=0, move_duration_s=0.0, rate_hz=rate_hz),
    )
    lab = VirtualLab(cfg)
    try:
        tracker = IgtlTracker(port=lab.tracker_port)
        robot = IgtlRobot(RobotLinkConfig(port=lab.robot_port))
        try:
            wire: list[float] = []
            B = robot.pose()
            for k in range(iterations):
                step = tf.make_pose(np.eye(3), [0.1 if k % 2 == 0 else -0.1, 0.0, 0.0])
                t0 = time.perf_counter()
                m = tracker.measure()
                robot.move(B @ step)
                wire.append(time.perf_counter() - t0)
                B = robot.pose()
                if m is None:
                    raise RuntimeError("bench: the virtual lab's tool went out of view")
            assert m is not None
            sup = Supervisor(SafetyLimits(), lab.scene.robot)
            q = robot.joints()
            checks: list[float] = []
            for k in range(iterations):
                step = tf.make_pose(np.eye(3), [0.1 if k % 2 == 0 else -0.1, 0.0, 0.0])
                t0 = time.perf_counter()
                sup.check_measurement(m, k)
                sup.observe_residual(1.0, k)
                sup.check_command(B, B @ step, k, q)
                checks.append(time.perf_counter() - t0)
        finally:
            tracker.close()
            robot.close()
    finally:
        lab.close()
    w = np.asarray(wire) * 1e3
    c = np.asarray(checks) * 1e3
    return {
        "iterations": iterations,
        "tracker_rate_hz": rate_hz,
        "round_trip_median_ms": float(np.median(w)),
        "round_trip_p99_ms": float(np.percentile(w, 99)),
        "supervisor_median_ms": float(np.median(c)),
        "supervisor_p99_ms": float(np.percentile(c, 99)),
        "supervisor_share": float(np.median(c) / np.median(w)),
    }


#: The Monte Carlo study the bench times: a user's lab set-up (the twin of a KUKA LWR 4+ with
#: a 100 mm tool, an Optotrak Certus, 4-LED DRFs), a calibration about 1° / 0.5 mm off about
#: random axes, starts up to 30 mm / 5° from the target, a new true arm per trial, 100 frames.
BENCH_STUDY: dict[str, Any] = {
    "study": {"model": "lab", "label": "bench", "seed": 1, "chunk_size": 20_000},
    "analysis": {"k_max": 30, "success_k": 3},
    "setup": {"arm": "per_trial"},
    "inputs": {
        "arm_errors": "paper_lwr4plus",
        "frames": 100,
        "max_iterations": 30,
        "calibration_error": {
            "angle_deg": {"dist": "normal", "mean": 1.0, "sd": 0.5},
            "axis": "random",
            "translation_mm": {"dist": "normal", "mean": 0.5, "sd": 0.3},
            "direction": "random",
        },
        "start_offset": {
            "translation_mm": {"dist": "uniform", "low": 0.0, "high": 30.0},
            "angle_deg": {"dist": "uniform", "low": 0.0, "high": 5.0},
        },
    },
}


#: Run inside the bench study's own process: the CLI, then its memory high-water marks (its
#: own, from /proc after exec, and those of the worker processes it waited for).
_STUDY_CHILD = """
import resource, sys
from trackloop.cli import main
code = main(sys.argv[1:])
hwm = 0.0
with open('/proc/self/status', encoding='ascii') as f:
    for line in f:
        if line.startswith('VmHWM:'):
            hwm = float(line.split()[1]) / 1024.0
workers = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
print(f'peak_mb {hwm} {workers}', file=sys.stderr)
sys.exit(code)
"""


def bench_study(trials: int, workers: int = 1, timeout_s: float = 3600.0) -> dict[str, Any]:
    """``trackloop study`` on :data:`BENCH_STUDY` with ``trials`` trials, in a process of its
    own, into a temporary folder: wall time, trials per second, and the peak memory of that
    process (its ``VmHWM``) and of its largest worker process, if any (the bench's own memory
    is not counted)."""
    import json as _json
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory(prefix="trackloop-bench-study-") as tmp:
        cfg = Path(tmp) / "study.json"
        cfg.write_text(_json.dumps(BENCH_STUDY), encoding="utf-8")
        out = Path(tmp) / "out"
        cmd = [sys.executable, "-c", _STUDY_CHILD, "study", "--config", str(cfg), "--out"]
        cmd += [str(out), "--trials", str(trials), "--workers", str(workers), "--no-progress"]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"the bench study failed: {proc.stderr.strip()[-400:]}")
        summary = _json.loads((out / "summary.json").read_text(encoding="utf-8"))
    peaks = [ln.split()[1:] for ln in proc.stderr.splitlines() if ln.startswith("peak_mb ")]
    own, largest_worker = (float(peaks[-1][0]), float(peaks[-1][1])) if peaks else (0.0, 0.0)
    done = int(summary["trials"]["run"])
    return {
        "trials": done,
        "workers": workers,
        "elapsed_s": wall,
        "trials_per_s": done / wall if wall > 0 else float("nan"),
        "peak_rss_mb": own,
        "worker_peak_rss_mb": largest_worker if workers > 1 and largest_worker > 0 else None,
    }


def bench_crc(
    kib: int = 2048, repeat: int = 3, seed: int = 0, compiled: bool = True
) -> dict[str, Any]:
    """CRC-64/ECMA-182 throughput on ``kib`` KiB of random bytes: the pure-Python
    :func:`~trackloop.hardware.igtl.crc64` and, with ``compiled``, the compiled
    :func:`~trackloop.kernels.crc.crc64_compiled` (after a warm-up call), each the median of
    ``repeat`` runs, in MB/s (10^6 bytes per second); the compiled one passes over the bytes as
    many times as it takes to run for 0.1 s at least. ``equal``: the two gave the same value."""
    from trackloop.hardware.igtl import crc64

    data = np.random.default_rng([seed, 64]).integers(0, 256, kib * 1024, dtype=np.uint8).tobytes()
    n = len(data)
    py_s, py_runs, py_value = _median_time(lambda: crc64(data), repeat)
    out: dict[str, Any] = {
        "bytes": n,
        "python_mb_s": n / py_s / 1e6,
        "python_runs_s": py_runs,
        "compiled_mb_s": None,
        "ratio": None,
        "equal": None,
    }
    if compiled:
        from trackloop.kernels.crc import crc64_compiled

        value = crc64_compiled(data)
        t0 = time.perf_counter()
        crc64_compiled(data)
        passes = max(1, int(0.1 / max(time.perf_counter() - t0, 1e-9)) + 1)

        def run() -> None:
            for _ in range(passes):
                crc64_compiled(data)

        c_s, c_runs, _ = _median_time(run, repeat)
        out["compiled_mb_s"] = passes * n / c_s / 1e6
        out["compiled_passes"] = passes
        out["compiled_runs_s"] = c_runs
        out["ratio"] = out["compiled_mb_s"] / out["python_mb_s"]
        out["equal"] = value == py_value
    return out


def bench_tracker_stream(
    seconds: float = 3.0,
    tool_hz: float = 200.0,
    image_fps: float = 30.0,
    compiled: bool = True,
) -> dict[str, Any]:
    """:class:`~trackloop.hardware.tracker_link.IgtlTracker` on a PLUS-like stream: the tool's
    TRANSFORM at ``tool_hz`` and a 640x480 8-bit IMAGE at ``image_fps`` on one connection for
    ``seconds``, from :mod:`trackloop.hardware.plus_peer` in a process of its own.

    The tracker hands out tool frames (``read_frame``) as fast as they come; the figures are
    those of the hand-outs: tool frames received of those
    sent, whether in order with none missing, the gaps between consecutive ones (longest,
    median, 99th percentile, ms; ``longest_own_gap_ms``: the longest once the time the reader
    or the server waited for a core in it is taken off, the link's own share on a loaded
    machine), how late each was handed out after its scheduled time
    (latency, ms), the reader's CPU time over the stream (percent of one core) and both
    processes' time waiting for a core (run-queue wait, ms). Without ``compiled``, the link
    reads with the pure-Python CRC (as before the compiled one).
    """
    import contextlib

    from trackloop.hardware.plus_peer import StreamPlan, run_queue_wait_s, start
    from trackloop.hardware.tracker_link import IgtlTracker, TrackerLinkError

    plan = StreamPlan(seconds=seconds, tool_hz=tool_hz, image_fps=image_fps)
    handed: list[float] = []
    numbers: list[int] = []
    stamps: list[float] = []
    reader_waits: list[float] = []
    server_waits: list[float] = []
    stopped: str | None = None
    backend = contextlib.nullcontext() if compiled else kernels.using("numpy")
    with start(plan) as peer, backend:
        tracker = IgtlTracker(port=peer.port, tool=plan.tool, reconnect_attempts=0)
        with tracker:
            until = time.monotonic() + plan.seconds + 2 * plan.grace_s + 1.0
            wait0, cpu0, wall0 = run_queue_wait_s(), time.process_time(), time.monotonic()
            while len(handed) < plan.tool_frames:
                if time.monotonic() >= until:
                    stopped = "out of time"
                    break
                try:
                    f = tracker.read_frame(timeout_s=1.0)
                except TrackerLinkError as exc:
                    stopped = str(exc)
                    break
                if f is None:
                    stopped = "no tool frame for 1 s"
                    break
                handed.append(time.monotonic())
                reader_waits.append(run_queue_wait_s())
                numbers.append(round(float(f.T[0, 3])) - 1)
                server_waits.append(float(f.T[1, 3]) / 1e3)
                stamps.append(f.timestamp if f.timestamp is not None else math.nan)
            cpu = time.process_time() - cpu0
            wall = time.monotonic() - wall0
            reader_wait = run_queue_wait_s() - wait0
        sent = peer.result()
    h = np.asarray(handed)
    gaps = np.diff(h) * 1e3 if h.size > 1 else np.array([math.nan])
    # the part of each gap that either process spent waiting for a core (another process had
    # it): the rest is the link's own
    waited = np.diff(reader_waits) + np.maximum(np.diff(server_waits), 0.0) if h.size > 1 else 0
    own = gaps - np.asarray(waited) * 1e3
    late = (h - np.asarray(stamps)) * 1e3 if h.size else np.array([math.nan])
    return {
        "seconds": plan.seconds,
        "tool_hz": plan.tool_hz,
        "image_fps": plan.image_fps,
        "image_rows": plan.image_rows,
        "image_cols": plan.image_cols,
        "image_bytes": plan.image_bytes,
        "stream_mb_s": sent["bytes_sent"] / max(sent["elapsed_s"], 1e-9) / 1e6,
        "tool_sent": sent["tool_sent"],
        "tool_planned": plan.tool_frames,
        "images_sent": sent["images_sent"],
        "tool_received": len(handed),
        "in_order": numbers == list(range(len(numbers))),
        "longest_gap_ms": float(np.max(gaps)),
        "median_gap_ms": float(np.median(gaps)),
        "p99_gap_ms": float(np.percentile(gaps, 99)),
        "longest_own_gap_ms": float(np.max(own)),
        "latency_max_ms": float(np.max(late)),
        "latency_median_ms": float(np.median(late)),
        "reader_cpu_percent": 100.0 * cpu / wall if wall > 0 else math.nan,
        "reader_run_queue_wait_ms": reader_wait * 1e3,
        "server_run_queue_wait_ms": sent["run_queue_wait_ms"],
        "crc": "compiled" if compiled else "python",
        "stopped": stopped or sent["stopped"],
    }
