"""The digital twin in process, behind the loop's Robot and Tracker protocols, with faults.

``TwinArm`` is the lab twin's arm (the controller's nominal model, the true arm with the paper's
kinematic errors, repeatability) as ``trackloop target`` sees a robot link: ``pose()``,
``joints()``, ``move()``. ``TwinTracker`` measures the tool DRF with the lab's tracker model
(marker noise, line of sight), averaging ``frames`` frames with their spread, as the tracker
link does. Both consult a fault source on every call, so that a test (or a seeded campaign)
decides what goes wrong, call by call:

robot faults (on ``move``): ``refuse`` (unreachable, not moved), ``link`` (no final status: a
robot error), ``stuck`` (from now on: reports settled, does not move, reports its old pose),
``liar`` (from now on: does not move, reports the commanded pose), ``elsewhere`` (moves 3 mm and
3° off the command, reports the command), ``intrude`` (another client moves the arm 4 mm while the
tracker measures next);
tracker faults (on ``measure``): ``freeze`` (from now on the last pose again, bit for bit),
``jump`` (one measurement 20 mm off: an outlier), ``swap`` (from now on another DRF's pose: a marker
swap, 30 mm and 10° off), ``slip`` (from now on the tool sits 2 mm / 3° off in its holder),
``stale`` (no new frame: NoMeasurement), ``lost`` (out of view: None).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trackloop.errors import NoMeasurement, RobotError, Unreachable
from trackloop.geometry import transforms as tf
from trackloop.hardware.tracker_link import averaged_measurement
from trackloop.hardware.virtual_lab import (
    CalibrationErrorSettings,
    SceneSettings,
    VirtualLabConfig,
    lab_scene,
    lab_twin,
    write_simulated_calibration,
)
from trackloop.models import tracker as trk
from trackloop.models.lab import LabScene
from trackloop.runner import RunResult, TargetConfig, run_target
from trackloop.targeting.protocols import Measurement

ROBOT_FAULTS = ("refuse", "link", "stuck", "liar", "elsewhere", "intrude")
TRACKER_FAULTS = ("freeze", "jump", "swap", "slip", "stale", "lost")
#: Faults that, once played, must stop the run at the next measurement (never two moves later).
STOPPING = {
    "link",
    "stuck",
    "liar",
    "elsewhere",
    "intrude",
    "freeze",
    "swap",
    "slip",
    "stale",
    "lost",
}

FaultSource = Callable[[str], str]  # "robot" / "tracker" -> a fault name or ""


def no_faults(_kind: str) -> str:
    return ""


@dataclass
class Scripted:
    """Faults by call number: ``{("tracker", 3): "freeze", ("robot", 2): "stuck"}``."""

    plan: dict[tuple[str, int], str] = field(default_factory=dict)
    calls: dict[str, int] = field(default_factory=lambda: {"robot": 0, "tracker": 0})

    def __call__(self, kind: str) -> str:
        self.calls[kind] += 1
        return self.plan.get((kind, self.calls[kind]), "")


class TwinArm:
    """The twin arm as a robot link; records every command it is sent (with the pose then)."""

    def __init__(self, scene: LabScene, faults: FaultSource, seed: int = 0) -> None:
        self.twin = lab_twin(scene, "paper_lwr4plus", seed)
        self.faults = faults
        self.sent: list[tuple[np.ndarray, np.ndarray]] = []  # (controller pose, command)
        self.played: list[tuple[int, str]] = []  # (commands sent before, fault)
        self._reported: np.ndarray | None = None  # a lie about the pose, when one is told
        self.intrusion: np.ndarray | None = None  # applied at the next measurement
        self.mode = ""  # a persistent fault: stuck, liar
        self.closed = False

    def pose(self) -> np.ndarray:
        return self.twin.pose() if self._reported is None else self._reported.copy()

    def joints(self) -> np.ndarray:
        return self.twin.joints()

    def move(self, T_base_tcp: np.ndarray) -> None:
        T = np.array(T_base_tcp, dtype=np.float64)
        self.sent.append((self.pose(), T))
        fault = self.faults("robot")
        if fault:
            self.played.append((len(self.sent), fault))
        if fault in ("stuck", "liar"):
            self.mode = fault
        fault = fault or self.mode
        if fault == "refuse":
            raise Unreachable("robot refused TGT_ before moving: not found (code 4) UNREACHABLE")
        if fault == "link":
            raise RobotError("no STATUS MOVE_ within 30 s of sending TGT_ (move_timeout_s)")
        if fault == "stuck":
            return
        if fault == "liar":
            self._reported = T
            return
        self._reported = None
        if fault == "elsewhere":
            self.twin.move(T @ tf.pose_from_rotvec(np.radians([0.0, 0.0, 3.0]), [3.0, 0.0, 0.0]))
            self._reported = T
            return
        self.twin.move(T)
        if fault == "intrude":
            self.intrusion = tf.make_pose(np.eye(3), [0.0, 4.0, 0.0])

    def intrude_now(self) -> None:
        """Another client's command, played while the tracker measures."""
        if self.intrusion is not None:
            self.twin.move(self.twin.pose() @ self.intrusion)
            self._reported = None
            self.intrusion = None

    def close(self) -> None:
        self.closed = True


class TwinTracker:
    """The lab's tracker measuring the twin's tool DRF, ``frames`` frames averaged."""

    def __init__(
        self,
        scene: LabScene,
        arm: TwinArm,
        faults: FaultSource,
        rng: np.random.Generator,
        frames: int = 10,
    ) -> None:
        self.scene, self.arm, self.faults, self.rng, self.frames = scene, arm, faults, rng, frames
        self.model = scene.tracker
        self.last: Measurement | None = None
        self.frozen = False
        self.offset = np.eye(4)  # a swapped marker or a slipped tool, from now on
        self.played: list[tuple[int, str]] = []
        self.true_at_fault: list[np.ndarray] = []  # the true TCP pose when each fault played
        self.reads = 0

    def measure_target(self) -> Measurement:
        return Measurement(self.scene.T_tracker_target, frames=1, source="TargetToTracker")

    def measure(self) -> Measurement | None:
        self.reads += 1
        fault = self.faults("tracker")
        if fault:
            self.played.append((len(self.arm.sent), fault))
            self.true_at_fault.append(self.arm.twin.true_pose())
        self.arm.intrude_now()
        if fault == "stale":
            raise NoMeasurement("no new frame of ToolToTracker within 0.5 s")
        if fault == "lost":
            return None
        if fault == "freeze":
            self.frozen = True
        if self.frozen and self.last is not None:
            return self.last
        if fault == "swap":
            self.offset = tf.pose_from_rotvec(np.radians([0.0, 10.0, 0.0]), [30.0, 0.0, 0.0])
        if fault == "slip":
            self.offset = tf.pose_from_rotvec(np.radians([3.0, 0.0, 0.0]), [0.0, 0.0, 2.0])
        T_true = self.scene.true_T_tracker_tool(self.arm.twin.true_pose()) @ self.offset
        if fault == "jump":
            T_true = T_true @ tf.make_pose(np.eye(3), [20.0, 0.0, 0.0])
        T_frames = np.broadcast_to(T_true, (self.frames, 4, 4))
        m = trk.measure(self.model, self.scene.tool_drf, T_frames, self.rng, 1)
        if not bool(np.all(m.valid)):
            return None
        meas = averaged_measurement(m.T_tracker_drf, None, "ToolToTracker", "frame")
        self.last = meas
        return meas

    def close(self) -> None:
        pass


@dataclass
class Setup:
    """A scene, its calibration file and a run's config, in ``folder``."""

    folder: Path
    scene: LabScene
    lab: VirtualLabConfig
    calibration: Path

    def config(self, name: str = "run", **sections: dict[str, Any]) -> TargetConfig:
        data: dict[str, Any] = {
            "calibration": str(self.calibration),
            "log": str(self.folder / f"{name}.jsonl"),
            "target": {"source": "tracker"},
            "safety": {"kinematics": "lwr4plus"},
        }
        for key, table in sections.items():
            data[key] = {**data.get(key, {}), **table}
        if data.get("loop", {}).get("strategy") == "refine":
            data["refined_calibration"] = str(self.folder / f"{name}.calibration.json")
        return TargetConfig.from_mapping(data, name, self.folder)


def setup(
    folder: Path,
    error_deg: float = 10.0,
    axis: tuple[float, float, float] = (1.0, 1.0, 1.0),
    offset_mm: tuple[float, float, float] = (0.0, 0.0, 2.0),
    seed: int = 0,
    turn_deg: tuple[float, float, float] = (0.0, 0.0, 0.0),
    error_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Setup:
    """The virtual lab's default scene with its target ``offset_mm`` ahead (turned by the
    rotation vector ``turn_deg``) and a calibration ``error_deg`` off, written to
    ``folder/cal.json``."""
    folder.mkdir(parents=True, exist_ok=True)
    lab = VirtualLabConfig(
        scene=SceneSettings(seed=seed, target_offset_mm=offset_mm, target_rotvec_deg=turn_deg),
        calibration_error=CalibrationErrorSettings(
            angle_deg=error_deg, axis=axis, translation_mm=error_mm
        ),
    )
    cal = folder / "cal.json"
    if not cal.exists():
        write_simulated_calibration(cal, lab)
    return Setup(folder, lab_scene(lab.scene), lab, cal)


def run(
    s: Setup,
    cfg: TargetConfig,
    faults: FaultSource = no_faults,
    seed: int = 0,
    frames: int = 10,
    dry_run: bool = False,
) -> tuple[RunResult, TwinArm, TwinTracker]:
    """``run_target`` on the twin in process."""
    arm = TwinArm(s.scene, faults, seed)
    tracker = TwinTracker(s.scene, arm, faults, np.random.default_rng([seed, 3]), frames)
    res = run_target(
        cfg,
        dry_run=dry_run,
        open_tracker=lambda _c, _e: tracker,
        open_robot=lambda _c, _e: arm,
    )
    return res, arm, tracker


def log_path(cfg: TargetConfig) -> Path:
    """The session log a config names (every config of ``Setup.config`` names one)."""
    assert cfg.log is not None
    return cfg.log


def log_lines(cfg: TargetConfig) -> list[dict[str, Any]]:
    """Every line of the config's session log, parsed."""
    text = log_path(cfg).read_text(encoding="utf-8")
    return [json.loads(line) for line in text.splitlines()]


# ------------------------------------------------------------------------------------------
# The fault campaign: random fault sequences against the twin, and the invariants they keep
# ------------------------------------------------------------------------------------------

#: Faults after which at most one more command may be sent (the next measurement stops the run).
STOPS_AT_NEXT_READ = {"freeze", "swap", "slip", "stale", "intrude", "link"}
BOX_MM = 60.0  # the workspace box of the campaign's runs: ±60 mm around the start


@dataclass
class Campaign:
    """What a campaign ran and saw (``counts`` of faults played, stops, commands checked)."""

    sequences: int = 0
    commands: int = 0
    faults: dict[str, int] = field(default_factory=dict)
    stops: dict[str, int] = field(default_factory=dict)
    replayed: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "sequences": self.sequences,
            "commands_checked": self.commands,
            "faults_played": dict(sorted(self.faults.items())),
            "stops": dict(sorted(self.stops.items())),
            "logs_replayed": self.replayed,
        }


def draw_plan(
    rng: np.random.Generator, calls: int = 14, p: float = 0.2
) -> dict[tuple[str, int], str]:
    """A random fault sequence: each robot and tracker call suffers a random fault with
    probability ``p``."""
    plan: dict[tuple[str, int], str] = {}
    for kind, names in (("robot", ROBOT_FAULTS), ("tracker", TRACKER_FAULTS + ("jump",) * 2)):
        for k in range(1, calls + 1):
            if rng.random() < p:
                plan[(kind, k)] = str(rng.choice(names))
    return plan


def check_invariants(
    res: RunResult, arm: TwinArm, tracker: TwinTracker, cfg: TargetConfig, where: str
) -> None:
    """The campaign's invariants for one run; an AssertionError names the run (``where``)."""
    from trackloop.runner import OUTCOMES
    from trackloop.sessionlog import read_session

    lim = cfg.safety
    assert res.loop is not None or not arm.sent, where
    if arm.sent:
        start = arm.sent[0][0]
        lo = start[:3, 3] - BOX_MM
        hi = start[:3, 3] + BOX_MM
        for before, cmd in arm.sent:
            assert tf.rigidity_error(cmd) <= 1e-5, where
            step_mm = float(np.linalg.norm(cmd[:3, 3] - before[:3, 3]))
            step_deg = float(tf.rotation_angle_deg(tf.compose(tf.inverse(before), cmd)))
            assert step_mm <= lim.max_step_mm + 1e-9, f"{where}: step {step_mm} mm"
            assert step_deg <= lim.max_step_deg + 1e-9, f"{where}: step {step_deg} deg"
            far_mm = float(np.linalg.norm(cmd[:3, 3] - start[:3, 3]))
            far_deg = float(tf.rotation_angle_deg(tf.compose(tf.inverse(start), cmd)))
            assert far_mm <= lim.max_travel_mm + 1e-9, f"{where}: {far_mm} mm from the start"
            assert far_deg <= lim.max_travel_deg + 1e-9, f"{where}: {far_deg} deg from the start"
            assert np.all(cmd[:3, 3] >= lo) and np.all(cmd[:3, 3] <= hi), f"{where}: box"
    # no command after a stop condition: every command was logged as a move before it was
    # sent, and the run's last line is its stop
    s = read_session(log_path(cfg))
    moves_logged = sum(1 for it in s.iterations if it["decision"] == "move")
    assert moves_logged == len(arm.sent), (
        f"{where}: {moves_logged} move lines, {len(arm.sent)} sent"
    )
    assert s.end is not None and s.truncated_line is None, where
    if res.loop is not None:
        last = s.iterations[-1]
        assert last["decision"] == res.loop.stop_reason.label != "move", where
        assert s.end["outcome"] == OUTCOMES[res.loop.stop_reason].label, where
    assert s.end["exit_code"] == res.outcome.exit_code and s.end["message"], where
    # a fault that stops at the next read is followed by at most one more command (a slip or a
    # swap before the first move is where the tool is: no motion can show it, none needs to)
    played = sorted(
        [(n, f) for n, f in arm.played if f in STOPS_AT_NEXT_READ]
        + [
            (n, f)
            for n, f in tracker.played
            if f in STOPS_AT_NEXT_READ and not (n == 0 and f in ("slip", "swap"))
        ]
    )
    if played:
        n0, f0 = played[0]
        assert len(arm.sent) <= n0 + 1, f"{where}: {len(arm.sent) - n0} commands after {f0}"


def campaign(folder: Path, n: int, seed: int = 2014, replay_every: int = 10) -> Campaign:
    """``n`` seeded runs of ``run_target`` on the twin, each with a random strategy,
    calibration error and fault sequence; the invariants checked after every run."""
    from trackloop.cli import main as cli_main

    out = Campaign()
    rng = np.random.default_rng(seed)
    for i in range(n):
        strategy = str(rng.choice(["paper", "adaptive", "refine"]))
        error = float(rng.uniform(0.0, 120.0 if strategy == "refine" else 30.0))
        axis = tuple(float(x) for x in rng.normal(size=3))
        scene_seed = int(rng.integers(0, 4))
        s = setup(folder / f"c{scene_seed}-{error:.3f}", error, axis, seed=scene_seed)  # type: ignore[arg-type]
        plan = draw_plan(rng)
        start = s.scene.T_base_tcp_home
        box = {
            "workspace_min_mm": (start[:3, 3] - BOX_MM).tolist(),
            "workspace_max_mm": (start[:3, 3] + BOX_MM).tolist(),
        }
        cfg = s.config(
            f"run{i}",
            loop={"strategy": strategy, "backtrack": int(rng.integers(0, 3)), "max_iterations": 12},
            safety=box,
        )
        where = f"campaign run {i} (seed {seed}): {strategy}, {error:.1f} deg, faults {plan}"
        res, arm, tracker = run(s, cfg, Scripted(plan), seed=i, frames=int(rng.choice([10, 30])))
        check_invariants(res, arm, tracker, cfg, where)
        if replay_every and i % replay_every == 0:
            assert cli_main(["replay", str(log_path(cfg)), "--no-plot"]) == 0, where
            out.replayed += 1
        out.sequences += 1
        out.commands += len(arm.sent)
        for _, f in arm.played + tracker.played:
            out.faults[f] = out.faults.get(f, 0) + 1
        label = res.loop.stop_reason.label if res.loop is not None else res.outcome.label
        out.stops[label] = out.stops.get(label, 0) + 1
    return out
