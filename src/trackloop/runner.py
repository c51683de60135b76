"""The clinical-style run of ``trackloop target``: calibration, tracker and robot links, the loop
under the safety supervisor, a session log that loses nothing.

:class:`TargetConfig` is the validated config (TOML/JSON, ``docs/target.md``);
:func:`run_target` connects, reads the target, runs
:class:`~trackloop.targeting.loop.TargetingLoop` with a
:class:`~trackloop.targeting.supervisor.Supervisor` in front of every command, writes every
iteration and event to the session log (:mod:`trackloop.sessionlog`) as it happens, and returns
a :class:`RunResult` whose :class:`Outcome` has its own exit code. Nothing is printed here: the
caller gets each line to show through ``on_line``.
"""

from __future__ import annotations

import contextlib
import math
import signal
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from trackloop.errors import InputError, NoMeasurement, RobotError, TrackloopError
from trackloop.geometry import transforms as tf
from trackloop.sessionlog import LogWriteError
from trackloop.targeting import checks
from trackloop.targeting.loop import IterationRecord, LoopResult, TargetingLoop
from trackloop.targeting.stopping import Decision, StopRule
from trackloop.targeting.strategies import RefinedCalibration, Strategy
from trackloop.targeting.supervisor import (
    SafetyLimits,
    Supervisor,
    check_rule,
    check_workspace_reach,
)
from trackloop.validate import MAX_ANGLE_DEG, MAX_LENGTH_MM, number, whole

Array = NDArray[np.float64]


class Outcome(Enum):
    """How a run ended, each with its exit code (``docs/target.md``)."""

    REACHED = ("reached", 0)
    DRY_RUN = ("dry run", 0)
    BAD_INPUT = ("bad input", 2)
    TRACKING_LOST = ("tracking lost", 3)
    NOT_CONVERGED = ("not converged", 4)
    SAFETY = ("stopped by safety", 5)
    ROBOT_ERROR = ("robot error", 6)
    LOG_FAILED = ("session log failed", 7)
    INTERRUPTED = ("interrupted", 130)
    TERMINATED = ("terminated", 143)

    @property
    def label(self) -> str:
        return self.value[0]

    @property
    def exit_code(self) -> int:
        return self.value[1]


#: Stop reasons after which a refining run's calibration is not written: the motions it was
#: refined from are the ones the run stopped on, with why they are not trusted.
UNTRUSTED_MOTIONS: dict[Decision, str] = {
    Decision.TRACKING_FROZEN: "the last measurements were not live",
    Decision.ROBOT_DID_NOT_FOLLOW: "the robot did not make the motions it reported",
    Decision.TOOL_MOVED: "the tool moved in its holder, or the motions were not the commanded ones",
    Decision.UNCOMMANDED_MOTION: "the arm moved without a command",
    Decision.MODEL_MISMATCH: "the measured motions do not match the commanded ones",
}

#: The outcome of each stop reason of the loop.
OUTCOMES: dict[Decision, Outcome] = {
    Decision.CONVERGED: Outcome.REACHED,
    Decision.DIVERGED: Outcome.NOT_CONVERGED,
    Decision.MAX_ITERATIONS: Outcome.NOT_CONVERGED,
    Decision.NO_MEASUREMENT: Outcome.TRACKING_LOST,
    Decision.BAD_MEASUREMENT: Outcome.TRACKING_LOST,
    Decision.UNREACHABLE: Outcome.ROBOT_ERROR,
    Decision.BAD_ROBOT_POSE: Outcome.ROBOT_ERROR,
    Decision.ROBOT_ERROR: Outcome.ROBOT_ERROR,
    Decision.BAD_COMMAND: Outcome.SAFETY,
    Decision.SAFETY_STOP: Outcome.SAFETY,
    Decision.TRACKING_FROZEN: Outcome.TRACKING_LOST,
    Decision.ROBOT_DID_NOT_FOLLOW: Outcome.ROBOT_ERROR,
    Decision.TOOL_MOVED: Outcome.SAFETY,
    Decision.UNCOMMANDED_MOTION: Outcome.SAFETY,
    Decision.MODEL_MISMATCH: Outcome.SAFETY,
    Decision.DRY_RUN: Outcome.DRY_RUN,
}

_TOP_KEYS = (
    "calibration",
    "log",
    "refined_calibration",
    "tracker",
    "robot",
    "target",
    "loop",
    "safety",
)
_RULE_KEYS = ("tol_mm", "tol_deg", "max_iterations", "divergence_factor", "divergence_lever_mm")
_LOOP_KEYS = (*_RULE_KEYS, "gain", "strategy", "backtrack", "noise_mm", "noise_deg")
_TARGET_KEYS = ("source", "rotvec_deg", "translation_mm", "frames")
_SAFETY_KEYS = (*SafetyLimits.__dataclass_fields__, "kinematics", "tool_length_mm")


def _table(value: Any, where: str, keys: tuple[str, ...]) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise InputError(f"{where}: expected a table with keys {', '.join(keys)}, got {value!r}")
    unknown = sorted(set(value) - set(keys))
    if unknown:
        raise InputError(f"{where}.{unknown[0]}: unknown key; expected one of {', '.join(keys)}")
    return value


def _prefixed(where: str, build: Callable[[], Any]) -> Any:
    """Run ``build``; an InputError gets ``where.`` before the key it names."""
    try:
        return build()
    except InputError as exc:
        raise InputError(f"{where}.{exc}") from None


@dataclass(frozen=True)
class TargetConfig:
    """Every setting of a run; built by :meth:`from_mapping` (one-line errors naming the key).

    ``calibration``: the calibration file (``trackloop calibrate`` JSON; required). ``log``:
    the session log to create (default ``trackloop-session-<UTC time>.jsonl``). ``tracker``,
    ``robot``: the link settings (:class:`~trackloop.hardware.tracker_link.TrackerLinkConfig`,
    :class:`~trackloop.hardware.robot_link.RobotLinkConfig`). ``target``: where the target pose
    comes from: ``source = "tracker"`` (default: the tracker's target stream, averaged over
    ``frames``) or ``"pose"`` (``rotvec_deg`` and ``translation_mm``, in the tracker's frame, or
    the reference DRF's when the tracker link has one). ``loop``: the stop rule, gain and
    strategy (``paper``, ``adaptive``, ``refine``; ``backtrack``; for ``refine`` the
    measurement noise ``noise_mm`` / ``noise_deg``). ``refined_calibration``: where a ``refine``
    run writes the calibration it ended with (default: beside the log,
    ``<log>.calibration.json``).
    ``safety``: :class:`~trackloop.targeting.supervisor.SafetyLimits`, and ``kinematics`` (a
    robot model name, with ``tool_length_mm``) for the reachability check.
    """

    calibration: Path
    log: Path | None
    tracker: Any
    robot: Any
    target_source: str = "tracker"
    target_pose: Array | None = None
    target_frames: int = 10
    rule: StopRule = field(default_factory=StopRule)
    gain: float = 1.0
    strategy: Strategy = field(default_factory=Strategy)
    refined_calibration: Path | None = None
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    kinematics: str | None = None
    tool_length_mm: float = 100.0
    source: str = "config"

    @staticmethod
    def from_mapping(
        data: Any, source: str = "config", base_dir: Path | None = None
    ) -> TargetConfig:
        from trackloop.hardware.robot_link import RobotLinkConfig
        from trackloop.hardware.tracker_link import TrackerLinkConfig
        from trackloop.models import kinematics as kin

        d = _table(data, source, _TOP_KEYS)
        if "calibration" not in d:
            raise InputError(f"{source}: calibration: missing; expected the calibration file")
        here = base_dir if base_dir is not None else Path(".")

        def path(key: str) -> Path | None:
            v = d.get(key)
            if v is None:
                return None
            if not isinstance(v, str) or not v:
                raise InputError(f"{source}: {key}: expected a file name, got {v!r}")
            p = Path(v)
            return p if p.is_absolute() else here / p

        calibration = path("calibration")
        assert calibration is not None
        tracker = TrackerLinkConfig.from_mapping(d.get("tracker", {}), f"{source}: tracker")
        robot = RobotLinkConfig.from_mapping(d.get("robot", {}), f"{source}: robot")
        t = _table(d.get("target", {}), f"{source}: target", _TARGET_KEYS)
        target_source = t.get("source", "tracker")
        if target_source not in ("tracker", "pose"):
            raise InputError(
                f"{source}: target.source: expected 'tracker' or 'pose', got {target_source!r}"
            )
        pose = None
        if target_source == "pose":
            missing = [k for k in ("rotvec_deg", "translation_mm") if k not in t]
            if missing:
                raise InputError(f"{source}: target.{missing[0]}: missing (source = 'pose')")
            rv = _vec(t["rotvec_deg"], f"{source}: target.rotvec_deg", MAX_ANGLE_DEG)
            tr = _vec(t["translation_mm"], f"{source}: target.translation_mm", MAX_LENGTH_MM)
            pose = tf.pose_from_rotvec(np.radians(rv), tr)
        elif "rotvec_deg" in t or "translation_mm" in t:
            raise InputError(
                f"{source}: target.rotvec_deg / translation_mm: only with source = 'pose'"
            )
        frames = t.get("frames", 10)
        frames = _prefixed(
            f"{source}: target", lambda: whole(frames, "frames", minimum=1, maximum=10_000)
        )
        lp = _table(d.get("loop", {}), f"{source}: loop", _LOOP_KEYS)
        rule = _prefixed(
            f"{source}: loop",
            lambda: check_rule(StopRule(**{k: lp[k] for k in _RULE_KEYS if k in lp})),
        )
        gain = _prefixed(
            f"{source}: loop",
            lambda: number(lp.get("gain", 1.0), "gain", above=0.0, below=2.0),
        )
        strategy = _prefixed(f"{source}: loop", lambda: _strategy(lp, gain))
        sf = dict(_table(d.get("safety", {}), f"{source}: safety", _SAFETY_KEYS))
        kinematics = sf.pop("kinematics", None)
        tool_length = sf.pop("tool_length_mm", 100.0)
        if kinematics is not None and kinematics not in kin.ROBOTS:
            raise InputError(
                f"{source}: safety.kinematics: expected one of {', '.join(kin.ROBOTS)}, got "
                f"{kinematics!r}"
            )
        tool_length = _prefixed(
            f"{source}: safety",
            lambda: number(tool_length, "tool_length_mm", non_negative=True),
        )
        safety = _prefixed(f"{source}: safety", lambda: SafetyLimits(**sf))
        if kinematics is not None:
            model = kin.ROBOTS[kinematics].with_tool(kin.straight_tool(tool_length))
            reach = abs(float(model.d_mm[0])) + model.reach_bound_mm
            _prefixed(f"{source}: safety", lambda: check_workspace_reach(safety, reach))
        return TargetConfig(
            calibration=calibration,
            log=path("log"),
            tracker=tracker,
            robot=robot,
            target_source=target_source,
            target_pose=pose,
            target_frames=frames,
            rule=rule,
            gain=gain,
            strategy=strategy,
            refined_calibration=path("refined_calibration"),
            safety=safety,
            kinematics=kinematics,
            tool_length_mm=tool_length,
            source=source,
        )

    def to_dict(self) -> dict[str, Any]:
        """Every setting, JSON-ready (written into the session log's header)."""

        def plain(v: Any) -> Any:
            if hasattr(v, "to_dict"):
                return v.to_dict()
            if hasattr(v, "__dataclass_fields__"):
                return asdict(v)
            if isinstance(v, Path):
                return str(v)
            if isinstance(v, np.ndarray):
                return v.tolist()
            return v

        return {k: plain(getattr(self, k)) for k in self.__dataclass_fields__}


def _vec(value: Any, where: str, cap: float) -> tuple[float, float, float]:
    """Three finite numbers whose length is at most ``cap``."""
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise InputError(f"{where}: expected three numbers [x, y, z], got {_short(value)}")
    a, b, c = (number(x, where) for x in value)
    if not math.hypot(a, b, c) <= cap:
        raise InputError(
            f"{where}: at most {cap:g} in length (a documented cap), got [{a:g}, {b:g}, {c:g}]"
        )
    return (a, b, c)


def _short(value: Any) -> str:
    r = repr(value)
    return r if len(r) <= 80 else r[:77] + "..."


def load_target_config(path: Path) -> TargetConfig:
    """Read and validate a ``trackloop target`` config file (TOML or JSON); relative file names
    in it are relative to its folder."""
    from trackloop.studies.config import read_config_file

    p = Path(path)
    return TargetConfig.from_mapping(read_config_file(p), str(p), p.parent)


@dataclass
class RunResult:
    """What :func:`run_target` did."""

    outcome: Outcome
    message: str
    loop: LoopResult | None
    log: Path
    first_command: Array | None = None
    refined_calibration: Path | None = None


class _Robot:
    """The robot link as the loop sees it: logs each acknowledged move."""

    def __init__(self, link: Any, log: Any) -> None:
        self.link, self.log = link, log

    def pose(self) -> Any:
        return self.link.pose()

    def joints(self) -> Any:
        joints = getattr(self.link, "joints", None)
        return joints() if callable(joints) else None

    def move(self, T_base_tcp: Array) -> None:
        self.link.move(T_base_tcp)
        self.log.event(
            "robot", "move_done", "move settled", ack=getattr(self.link, "last_ack", None)
        )


def _strategy(lp: dict[str, Any], gain: float) -> Strategy:
    from trackloop.targeting.strategies import RefineOptions

    name = lp.get("strategy", "paper")
    if not isinstance(name, str):
        raise InputError(f"strategy: expected paper, adaptive or refine, got {name!r}")
    noise = {k: lp[k] for k in ("noise_mm", "noise_deg") if k in lp}
    if noise and name != "refine":
        raise InputError(f"{next(iter(noise))}: applies to strategy = 'refine' only")
    for k, v in noise.items():  # a huge noise would switch the refinement's guards off
        number(v, k, positive=True, at_most=1.0)
    return Strategy(
        name,
        gain=gain,
        backtrack=lp.get("backtrack", 0),
        refine=RefineOptions(**noise),
    )


def refined_calibration_path(cfg: TargetConfig, log_path: Path) -> Path:
    """Where a ``refine`` run writes its calibration: the configured file or
    ``<log stem>.calibration.json`` beside the session log."""
    if cfg.refined_calibration is not None:
        return cfg.refined_calibration
    return log_path.with_name(log_path.stem + ".calibration.json")


def write_refined_calibration(
    path: Path, calibration_path: Path, refined: RefinedCalibration, log_path: Path
) -> Path:
    """Write the calibration a ``refine`` run ended with, in the ``trackloop-calibration``
    format (so the next run can use it), with its uncertainty under ``online_refinement``.

    ``T_tcp_tool`` is the refined one; ``T_basedrf_base`` and the residuals are the initial
    calibration's (the loop does not see the base DRF), a warning says so. Never overwrites.
    """
    import json
    from dataclasses import replace

    from trackloop import atomic
    from trackloop.calibration.io import calibration_to_json, read_calibration

    if path.exists():
        raise InputError(f"{path}: exists; the refined calibration never overwrites a file")
    cf = read_calibration(calibration_path)
    note = (
        "T_tcp_tool refined online from the moves of a targeting session "
        f"({refined.pairs} pairs; log {log_path.name}); T_basedrf_base and the residuals are "
        f"those of {calibration_path.name}"
    )
    cal = replace(
        cf.calibration,
        T_tcp_tool=refined.T_tcp_tool,
        warnings=(*cf.calibration.warnings, note),
    )
    doc = calibration_to_json(cal, source=str(log_path))
    err_deg, err_mm = _pose_change(np.asarray(cf.calibration.T_tcp_tool), refined.T_tcp_tool)
    doc["online_refinement"] = {
        **refined.as_dict(),
        "initial_calibration": str(calibration_path),
        "initial_T_tcp_tool": np.asarray(cf.calibration.T_tcp_tool).tolist(),
        "change_deg": err_deg,
        "change_mm": err_mm,
        "session_log": str(log_path),
    }
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    atomic.write_text(path, text)
    return path


def _pose_change(a: Array, b: Array) -> tuple[float, float]:
    d = tf.compose(tf.inverse(a), b)
    return float(tf.rotation_angle_deg(d)), float(tf.translation_norm(d))


def _calibration_doc(path: Path) -> tuple[Array, dict[str, Any]]:
    from trackloop.calibration.io import calibration_to_json, read_calibration

    cf = read_calibration(path)
    doc = calibration_to_json(cf.calibration, source=cf.source, created=cf.created)
    doc["file"] = str(path)
    return np.asarray(cf.calibration.T_tcp_tool), doc


def default_log_path() -> Path:
    return Path(f"trackloop-session-{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}.jsonl")


def run_target(
    cfg: TargetConfig,
    *,
    dry_run: bool = False,
    on_line: Callable[[str], None] | None = None,
    open_tracker: Callable[[Any, Callable[[str, str], None]], Any] | None = None,
    open_robot: Callable[[Any, Callable[[str, str], None]], Any] | None = None,
) -> RunResult:
    """Run the loop on the configured tracker and robot; see the module docstring.

    ``open_tracker`` / ``open_robot`` (config, on_event) -> link build the links (default: the
    OpenIGTLink links); tests pass doubles.

    Raises
    ------
    InputError
        A bad calibration file, or a session log that exists or cannot be created (before
        anything is connected or moved).
    """
    from trackloop.sessionlog import SessionLog, record_fields

    say = on_line if on_line is not None else (lambda _line: None)
    X_est, cal_doc = _calibration_doc(cfg.calibration)
    log_path = cfg.log if cfg.log is not None else default_log_path()
    strategy = cfg.strategy
    if strategy.name == "refine" and not strategy.step.bounded:
        # a refining run expects large first corrections from a poor calibration: its moves are
        # shortened to the supervisor's step limits (and into its travel ball) rather than
        # refused by them
        from dataclasses import replace

        from trackloop.targeting.strategies import StepLimit

        limits = cfg.safety
        step = StepLimit(0.999 * limits.max_step_mm, 0.999 * limits.max_step_deg)
        strategy = replace(strategy, step=step)
    loop = TargetingLoop(X_est, cfg.rule, strategy=strategy)  # checks X* before connecting
    refined_path = None
    _check_output("log", log_path)
    if cfg.strategy.name == "refine":
        from trackloop.atomic import refuse_overwriting_inputs

        refined_path = refined_calibration_path(cfg, log_path)
        refuse_overwriting_inputs(
            {"refined_calibration": refined_path, "log": log_path},
            {"calibration": cfg.calibration},
        )
        if refined_path.exists():
            raise InputError(
                f"refined_calibration: {refined_path} exists; expected a new file name"
            )
        if refined_path.resolve() == log_path.resolve():
            raise InputError(
                f"refined_calibration: {refined_path} is the session log's file; expected "
                "another file name"
            )
        _check_output("refined_calibration", refined_path)
    with SessionLog.create(
        log_path, config={**cfg.to_dict(), "dry_run": dry_run}, calibration=cal_doc
    ) as log:
        tracker = robot_link = None

        def event(source: str) -> Callable[[str, str], None]:
            def on_event(what: str, message: str) -> None:
                with contextlib.suppress(LogWriteError):  # the loop's next line stops the run
                    log.event(source, what, message)
                say(f"  [{source}] {what}: {message}")

            return on_event

        closed: list[Any] = []

        def close_links() -> None:
            for link in (robot_link, tracker):
                close = getattr(link, "close", None)
                if callable(close) and not any(link is c for c in closed):
                    closed.append(link)
                    close()

        def finish(outcome: Outcome, message: str, res: LoopResult | None, **kw: Any) -> RunResult:
            close_links()  # their last events go before the end line, which is the last
            refined = None if res is None or dry_run else res.refined
            if refined_path is not None and res is not None and refined and refined.pairs > 0:
                suspect = UNTRUSTED_MOTIONS.get(res.stop_reason)
                if suspect is not None:  # its pairs may hold the fault itself
                    why = f"not written: the run stopped on {res.stop_reason.label} ({suspect})"
                    log.event("session", "refined_calibration", why)
                    say(f"  refined calibration {why}")
                else:
                    try:
                        write_refined_calibration(refined_path, cfg.calibration, refined, log_path)
                        log.event(
                            "session",
                            "refined_calibration",
                            f"written to {refined_path}",
                            **refined.as_dict(),
                        )
                        say(f"  refined calibration: {refined_path}")
                        kw["refined_calibration"] = refined_path
                    except (TrackloopError, OSError) as exc:
                        log.event("session", "refined_calibration", f"not written: {exc}")
                        say(f"  refined calibration not written: {exc}")
            log.end(
                outcome.label,
                outcome.exit_code,
                iterations=None if res is None else res.iterations,
                final_mm=None if res is None else res.final_mm,
                final_deg=None if res is None else res.final_deg,
                message=message,
            )
            return RunResult(outcome, message, res, log_path, **kw)

        try:
            try:
                tracker = (open_tracker or _open_tracker)(cfg.tracker, event("tracker"))
                robot_link = (open_robot or _open_robot)(cfg.robot, event("robot"))
            except (TrackloopError, OSError) as exc:
                kind = Outcome.ROBOT_ERROR if tracker is not None else Outcome.TRACKING_LOST
                return finish(kind, f"cannot connect: {exc}", None)
            if cfg.kinematics is not None:
                missing = _joints_missing(robot_link)
                if missing:
                    return finish(Outcome.ROBOT_ERROR, missing, None)
            try:
                target = _read_target(cfg, tracker)
            except NoMeasurement as exc:
                return finish(Outcome.TRACKING_LOST, f"target: {exc}", None)
            log.event("session", "target", "target pose read", T_tracker_target=target)
            supervisor = Supervisor(cfg.safety, _model(cfg))
            robot = _Robot(robot_link, log)
            seen_events = 0

            def on_record(rec: IterationRecord) -> None:
                nonlocal seen_events
                for ev in supervisor.events[seen_events:]:
                    log.event("supervisor", ev.kind, ev.message, moves=ev.moves)
                    if ev.kind == "remeasured":
                        say(f"  [supervisor] {ev.kind}: {ev.message}")
                seen_events = len(supervisor.events)
                log.iteration(**record_fields(rec))
                say(_line(rec))

            res = loop.run(
                robot,
                tracker,
                target,
                supervisor=supervisor,
                on_record=on_record,
                dry_run=dry_run,
            )
            outcome = OUTCOMES[res.stop_reason]
            message = res.message or res.stop_reason.label
            if res.stop_reason is Decision.DRY_RUN:
                return finish(
                    outcome,
                    "the first move was computed and checked, not sent",
                    res,
                    first_command=res.records[-1].T_base_tcp_next,
                )
            if outcome is Outcome.REACHED:
                message = (
                    f"reached after {res.iterations} moves: {res.final_mm:.3f} mm, "
                    f"{res.final_deg:.4f}°"
                )
            return finish(outcome, message, res)
        except LogWriteError as exc:
            # the log cannot be written: nothing more is sent (every command is logged before
            # it is sent), the links close, and the end line is tried (the disk may be full)
            close_links()
            message = f"{exc}: the run stopped, nothing was sent after the last line written"
            with contextlib.suppress(LogWriteError):
                log.end(Outcome.LOG_FAILED.label, Outcome.LOG_FAILED.exit_code, message=message)
            return RunResult(Outcome.LOG_FAILED, message, None, log_path)
        except KeyboardInterrupt as exc:  # Ctrl-C, or a signal the CLI turned into one
            term = getattr(exc, "signum", None) == signal.SIGTERM
            why = "ended by SIGTERM" if term else "the operator pressed Ctrl-C"
            stop_now = getattr(robot_link, "stop_now", None)
            if callable(stop_now):  # a move may be in flight: the arm stops where it is
                stop_now(why)
            outcome = Outcome.TERMINATED if term else Outcome.INTERRUPTED
            finish(outcome, f"{outcome.label} ({why}): no further command sent", None)
            raise
        finally:
            close_links()


def _check_output(key: str, path: Path) -> None:
    """An output file a run will create: its folder must exist (checked before connecting)."""
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"{key}: {path}: the folder {folder} does not exist")


def _joints_missing(robot_link: Any) -> str:
    """Why the reachability check cannot work on this robot (``""`` when it can)."""
    joints = getattr(robot_link, "joints", None)
    try:
        q = joints() if callable(joints) else None
    except RobotError as exc:
        return f"safety.kinematics is set, but the robot's joints cannot be read: {exc}"
    if q is not None:
        return ""
    return (
        "safety.kinematics is set (the reachability check of every command), but the robot "
        "streams no CURRENT_JOINTS: turn on its joint stream (docs/robot-protocol.md), or "
        "remove safety.kinematics to leave reachability to the robot's own check"
    )


def _model(cfg: TargetConfig) -> Any:
    if cfg.kinematics is None:
        return None
    from trackloop.models import kinematics as kin

    return kin.ROBOTS[cfg.kinematics].with_tool(kin.straight_tool(cfg.tool_length_mm))


def _read_target(cfg: TargetConfig, tracker: Any) -> Array:
    if cfg.target_source == "pose":
        assert cfg.target_pose is not None
        return cfg.target_pose
    measure_target = getattr(tracker, "measure_target", None)
    if not callable(measure_target):
        raise NoMeasurement("the tracker link has no target stream (set target.source)")
    m = measure_target()
    if m is None:
        raise NoMeasurement("the target is not measured (out of view, or not streamed)")
    T = m.T_tracker_tool if hasattr(m, "T_tracker_tool") else m
    try:
        return checks.check_pose(T, "target pose T_tracker_target")
    except InputError as exc:
        raise NoMeasurement(str(exc)) from None


def _line(rec: IterationRecord) -> str:
    mm = "—" if not math.isfinite(rec.residual_mm) else f"{rec.residual_mm:8.3f} mm"
    deg = "—" if not math.isfinite(rec.residual_deg) else f"{rec.residual_deg:7.3f}°"
    text = f"  move {rec.moves:3d}: residual {mm} {deg}  {rec.decision.label}"
    if rec.T_base_tcp_next is not None and rec.T_base_tcp is not None:
        step = float(np.linalg.norm(rec.T_base_tcp_next[:3, 3] - rec.T_base_tcp[:3, 3]))
        text += f" (step {step:.2f} mm)"
    if rec.message:
        text += f": {rec.message}"
    return text


def _open_tracker(cfg: Any, on_event: Callable[[str, str], None]) -> Any:
    from trackloop.hardware.tracker_link import IgtlTracker

    return IgtlTracker.from_config(cfg, on_event=on_event)


def _open_robot(cfg: Any, on_event: Callable[[str, str], None]) -> Any:
    from trackloop.hardware.robot_link import IgtlRobot

    return IgtlRobot.from_config(cfg, on_event=on_event)
