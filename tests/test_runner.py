"""`trackloop target`'s run (``run_target``) on the twin in process: every hazard of the clinical
run is detected, stopped with its own reason and exit code, and logged (docs/safety.md).

The twin here is the virtual lab's (the LWR 4+ with the paper's kinematic errors, the Optotrak's
marker noise), behind the same Robot / Tracker protocols as the OpenIGTLink links; the faults
are played by ``trackloop.testing.faults``. The same scenarios over the wire are in
test_target_e2e.py."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.runner import OUTCOMES, Outcome, TargetConfig
from trackloop.sessionlog import read_session
from trackloop.targeting import Decision
from trackloop.targeting.protocols import Measurement
from trackloop.testing.faults import Scripted, TwinArm, TwinTracker, log_lines, log_path, run, setup

STRATEGIES = ("paper", "adaptive", "refine")


def _true_travel(arm: TwinArm, start: np.ndarray) -> float:
    return float(np.linalg.norm(arm.twin.true_pose()[:3, 3] - start[:3, 3]))


@pytest.mark.parametrize("strategy", STRATEGIES)
@pytest.mark.parametrize("at", [2, 3])
def test_a_frozen_tracker_is_stopped_within_one_move(
    tmp_path: Path, strategy: str, at: int
) -> None:
    """Today: 40 moves and 47 mm of walk (paper), 37 mm (refine), exit 4 after the cap."""
    s = setup(tmp_path, error_deg=10.0, seed=at)
    cfg = s.config("frozen", loop={"strategy": strategy, "tol_mm": 0.01})  # never reached
    faults = Scripted({("tracker", at): "freeze"})
    res, arm, tracker = run(s, cfg, faults, seed=at)
    assert res.loop is not None and res.loop.stop_reason is Decision.TRACKING_FROZEN
    assert res.outcome is Outcome.TRACKING_LOST and res.outcome.exit_code == 3
    assert "did not change by a single bit" in res.message
    frozen_after = tracker.played[0][0]  # commands sent before the frozen read
    assert len(arm.sent) <= frozen_after + 1, "more than one move after the freeze"
    end = read_session(log_path(cfg)).end
    assert end is not None and end["outcome"] == "tracking lost"


@pytest.mark.parametrize("strategy", STRATEGIES)
@pytest.mark.parametrize(
    ("offset", "turn", "words"),
    [
        ((0.0, 0.0, 100.0), (0.0, 0.0, 0.0), "mm away: that is an approach, not a correction"),
        ((0.0, 0.0, 900.0), (0.0, 0.0, 0.0), "mm away: that is an approach, not a correction"),
        ((0.0, 0.0, 2.0), (0.0, 0.0, 25.0), "from the tool: that is an approach"),
    ],
)
def test_a_far_target_is_refused_before_the_first_move(
    tmp_path: Path,
    strategy: str,
    offset: tuple[float, float, float],
    turn: tuple[float, float, float],
    words: str,
) -> None:
    """Today refine walks 100 mm in 5 mm steps and reports "reached" (exit 0)."""
    s = setup(tmp_path, offset_mm=offset, turn_deg=turn)
    cfg = s.config("far", loop={"strategy": strategy})
    res, arm, _ = run(s, cfg)
    assert res.outcome is Outcome.SAFETY and arm.sent == []
    assert words in res.message and "max_travel" in res.message
    assert res.loop is not None and res.loop.records[-1].T_base_tcp_next is None


@pytest.mark.parametrize("seed", range(4))
def test_refine_at_120_degrees_reaches_inside_the_travel_ball(tmp_path: Path, seed: int) -> None:
    """The paper's loop cannot converge at 120° (2 sin 60° > 1); refine reaches under the
    default settings, every command inside the 20 mm / 20° ball around the start."""
    s = setup(tmp_path, error_deg=120.0, seed=seed)
    cfg = s.config("far-cal", loop={"strategy": "refine"})
    res, arm, _ = run(s, cfg, seed=seed, frames=50)
    assert res.outcome is Outcome.REACHED, res.message
    assert res.loop is not None and res.loop.iterations <= 8
    start = arm.sent[0][0]
    for _, cmd in arm.sent:
        assert np.linalg.norm(cmd[:3, 3] - start[:3, 3]) <= 20.0
        assert tf.rotation_angle_deg(tf.compose(tf.inverse(start), cmd)) <= 20.0


def test_refine_shortens_its_moves_into_the_travel_ball(tmp_path: Path) -> None:
    """A travel ball of 3 mm with a 2.7 mm first residual: the refining loop's moves are
    shortened to stay inside it (never refused for leaving it)."""
    s = setup(tmp_path, error_deg=120.0, seed=1)
    cfg = s.config(
        "ball", loop={"strategy": "refine", "max_iterations": 12}, safety={"max_travel_mm": 4.0}
    )
    res, arm, _ = run(s, cfg, seed=1, frames=50)
    assert res.loop is not None and "travel" not in res.message
    start = arm.sent[0][0]
    far = max(float(np.linalg.norm(c[:3, 3] - start[:3, 3])) for _, c in arm.sent)
    assert far <= 4.0 and len(arm.sent) >= 2


@pytest.mark.parametrize(
    ("fault", "kind", "decision", "outcome"),
    [
        ("stuck", "robot", Decision.ROBOT_DID_NOT_FOLLOW, Outcome.ROBOT_ERROR),
        ("liar", "robot", Decision.ROBOT_DID_NOT_FOLLOW, Outcome.ROBOT_ERROR),
        ("elsewhere", "robot", Decision.TOOL_MOVED, Outcome.SAFETY),
        ("intrude", "robot", Decision.UNCOMMANDED_MOTION, Outcome.SAFETY),
        ("swap", "tracker", Decision.TOOL_MOVED, Outcome.SAFETY),
        ("slip", "tracker", Decision.TOOL_MOVED, Outcome.SAFETY),
    ],
)
@pytest.mark.parametrize("strategy", STRATEGIES)
def test_a_motion_not_seen_as_commanded_stops_at_once(
    tmp_path: Path, fault: str, kind: str, decision: Decision, outcome: Outcome, strategy: str
) -> None:
    """A robot that reports "settled" without moving (or moved elsewhere), an intruder, a marker
    swap, a tool slipping in its holder: stopped at the next measurement, with its reason."""
    s = setup(tmp_path, error_deg=5.0, seed=1)
    cfg = s.config("motion", loop={"strategy": strategy, "tol_mm": 0.01})
    at = 1 if kind == "robot" else 2  # the first move, or the read after it
    res, arm, _ = run(s, cfg, Scripted({(kind, at): fault}), seed=1, frames=30)
    assert res.loop is not None and res.loop.stop_reason is decision, res.message
    assert res.outcome is outcome and len(arm.sent) == 1
    events = [e for e in log_lines(cfg) if e.get("source") == "supervisor"]
    assert events and events[-1]["what"] == decision.label


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_one_bad_frame_is_measured_again_and_the_run_goes_on(tmp_path: Path, strategy: str) -> None:
    s = setup(tmp_path, error_deg=5.0, seed=1)
    cfg = s.config("jump", loop={"strategy": strategy})
    res, _, _ = run(s, cfg, Scripted({("tracker", 2): "jump"}), seed=1, frames=30)
    assert res.outcome is Outcome.REACHED, res.message
    whats = [e["what"] for e in log_lines(cfg) if e.get("source") == "supervisor"]
    assert "tool_moved" in whats and ("remeasured" in whats or "outlier" in whats)


def test_a_bad_frame_cannot_fake_an_arrival(tmp_path: Path) -> None:
    """The converged measurement is repeated before "reached"; an outlier on the repeat is
    settled by a third measurement."""
    s = setup(tmp_path, error_deg=5.0, seed=1)
    cfg = s.config("confirm")
    # reads: 1 start, 2 after move 1, ... the run converges after 2 moves: read 3 converges,
    # read 4 confirms
    res, arm, _ = run(s, cfg, Scripted({("tracker", 4): "jump"}), seed=1, frames=30)
    assert res.outcome is Outcome.REACHED, res.message
    whats = [e["what"] for e in log_lines(cfg) if e.get("what") == "outlier"]
    assert whats == ["outlier"] and len(arm.sent) == 2


def test_a_robot_without_joints_and_a_kinematic_model_says_what_to_do(tmp_path: Path) -> None:
    """Today: every command fails with "q_seed: expected shape (7,), got ()"."""

    class NoJoints(TwinArm):
        def joints(self) -> None:  # type: ignore[override]
            return None

    s = setup(tmp_path)
    cfg = s.config("nojoints")
    arm = NoJoints(s.scene, lambda _k: "")

    from trackloop.runner import run_target

    tracker = TwinTracker(s.scene, arm, lambda _k: "", np.random.default_rng(0))
    res = run_target(cfg, open_tracker=lambda _c, _e: tracker, open_robot=lambda _c, _e: arm)
    assert res.outcome is Outcome.ROBOT_ERROR and arm.sent == []
    assert "streams no CURRENT_JOINTS" in res.message and "remove safety.kinematics" in res.message


def test_a_dry_run_is_one_dry_run_record_and_no_robot_error(tmp_path: Path) -> None:
    s = setup(tmp_path)
    cfg = s.config("dry")
    res, arm, _ = run(s, cfg, dry_run=True)
    assert res.outcome is Outcome.DRY_RUN and arm.sent == [] and res.first_command is not None
    assert "dry run" not in res.message  # the outcome's label says it once
    decisions = [it["decision"] for it in read_session(log_path(cfg)).iterations]
    assert decisions == ["dry_run"]


def test_the_end_line_is_the_last_line(tmp_path: Path) -> None:
    """Today a `closed` event of the robot link follows `end`."""
    s = setup(tmp_path)
    cfg = s.config("end")

    from trackloop.runner import run_target

    arm = TwinArm(s.scene, lambda _k: "")
    tracker = TwinTracker(s.scene, arm, lambda _k: "", np.random.default_rng(0), 30)

    def open_robot(_c: object, on_event: Callable[[str, str], None]) -> TwinArm:
        arm.close = lambda: on_event("closed", "robot link closed")  # type: ignore[method-assign]
        return arm

    res = run_target(cfg, open_tracker=lambda _c, _e: tracker, open_robot=open_robot)
    assert res.outcome is Outcome.REACHED
    lines = log_lines(cfg)
    assert lines[-1]["kind"] == "end"
    assert any(x.get("what") == "closed" for x in lines[:-1])


CAPPED = [
    ("safety", "max_step_mm", 1e9, "at most 50"),
    ("safety", "max_step_deg", 45.0, "at most 30"),
    ("safety", "max_travel_mm", 1e9, "at most 200"),
    ("safety", "max_travel_deg", 120.0, "at most 90"),
    ("safety", "divergence_min_growth_mm", 1e9, "at most 5"),
    ("safety", "max_spread_mm", 1e9, "at most 5"),
    ("safety", "settle_tol_mm", 10.0, "at most 2"),
    ("safety", "tracker_noise_mm", 5.0, "at most 1"),
    ("safety", "motion_sigma", 100.0, "at most 10"),
    ("safety", "motion_sigma", 1.0, "at least 3"),
    ("safety", "calibration_margin_mm", 1e9, "at most 200"),
    ("safety", "divergence_moves", 50, "at most 10"),
    ("loop", "tol_mm", 1e9, "at most 5"),
    ("loop", "tol_deg", 10.0, "at most 5"),
    ("loop", "max_iterations", 0, ">= 1"),
    ("loop", "max_iterations", 5000, "at most 1,000"),
    ("loop", "divergence_factor", 1e9, "at most 100"),
]


@pytest.mark.parametrize(("table", "key", "value", "words"), CAPPED)
def test_every_safety_setting_has_a_cap(
    tmp_path: Path, table: str, key: str, value: float, words: str
) -> None:
    """Today `max_step_mm = 1e9`, a ±1e9 mm box, `tol_mm = 1e9` and `max_iterations = 0`
    are accepted, and a 101 mm command was sent."""
    s = setup(tmp_path)
    with pytest.raises(InputError) as exc:
        s.config("caps", **{table: {key: value}})
    msg = str(exc.value)
    assert f"{table}.{key}" in msg and words in msg and "\n" not in msg


def test_the_workspace_box_must_lie_inside_the_arm_reach(tmp_path: Path) -> None:
    s = setup(tmp_path)
    huge = {"workspace_min_mm": [-1e9, -1e9, -1e9], "workspace_max_mm": [1e9, 1e9, 1e9]}
    with pytest.raises(InputError, match="at most ±3000 mm"):
        s.config("box", safety=huge)
    wide = {"workspace_min_mm": [-1500, -1500, 0], "workspace_max_mm": [1500, 1500, 1500]}
    with pytest.raises(InputError, match="beyond the arm's reach"):
        s.config("box", safety=wide)
    ok = {"workspace_min_mm": [-600, -600, 0], "workspace_max_mm": [600, 600, 900]}
    assert s.config("box", safety=ok).safety.workspace_max_mm == (600.0, 600.0, 900.0)
    # without a kinematic model only the ±3000 mm cap applies
    cfg = TargetConfig.from_mapping(
        {"calibration": str(s.calibration), "safety": {**wide}}, "box", s.folder
    )
    assert cfg.safety.workspace_min_mm == (-1500.0, -1500.0, 0.0)


def test_refine_noise_settings_are_capped(tmp_path: Path) -> None:
    s = setup(tmp_path)
    with pytest.raises(InputError, match=r"loop\.noise_mm: at most 1"):
        s.config("noise", loop={"strategy": "refine", "noise_mm": 1e9})


def test_every_stop_reason_has_an_outcome() -> None:
    assert set(OUTCOMES) == set(Decision) - {Decision.MOVE}


@pytest.mark.parametrize("strategy", STRATEGIES)
@pytest.mark.parametrize(("angle", "mm"), [(3.0, 120.0), (90.0, 120.0), (150.0, 60.0)])
def test_the_calibration_of_another_tool_moves_nothing_outside_the_limits(
    tmp_path: Path, strategy: str, angle: float, mm: float
) -> None:
    """A calibration file of another tool or robot (60-120 mm and up to 150° off): the loop is
    closed on the tool's own DRF, so it either reaches the target (a measured result, not an
    assumed one) or stops with its reason — the paper's loop past its limit, or the motion
    check once a move shows that the tool is not where that calibration says (its translation
    beyond calibration_margin_mm, 50 mm) — and no command leaves the step limit or the ball."""
    s = setup(tmp_path, error_deg=angle, axis=(0.2, 1.0, -0.4), error_mm=(0.0, mm, 0.0))
    cfg = s.config("other-tool", loop={"strategy": strategy})
    res, arm, _ = run(s, cfg, frames=30)
    assert res.loop is not None and res.message
    if angle < 10.0:
        assert res.outcome is Outcome.REACHED, res.message
    elif strategy != "refine":  # 90° and 150°: beyond the paper's and the adaptive gain's reach
        assert res.outcome is not Outcome.REACHED
    if res.loop.stop_reason is Decision.TOOL_MOVED:
        assert "the calibration is another tool's" in res.message
    start = arm.sent[0][0] if arm.sent else None
    for before, cmd in arm.sent:
        assert np.linalg.norm(cmd[:3, 3] - before[:3, 3]) <= 5.0
        assert start is not None and np.linalg.norm(cmd[:3, 3] - start[:3, 3]) <= 20.0


def test_ctrl_c_writes_the_end_line_and_sends_nothing_more(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    s = setup(tmp_path)
    cfg = s.config("ctrl-c")
    arm = TwinArm(s.scene, lambda _k: "")

    class Interrupted(TwinTracker):
        def measure(self) -> Measurement | None:
            if self.reads == 1:  # the operator presses Ctrl-C while the tracker measures
                raise KeyboardInterrupt
            return super().measure()

    tracker = Interrupted(s.scene, arm, lambda _k: "", np.random.default_rng(0))
    stops: list[str] = []
    arm.stop_now = stops.append  # type: ignore[attr-defined]
    from trackloop.runner import run_target

    with pytest.raises(KeyboardInterrupt):
        run_target(cfg, open_tracker=lambda _c, _e: tracker, open_robot=lambda _c, _e: arm)
    end = read_session(log_path(cfg)).end
    assert end is not None and end["outcome"] == "interrupted" and end["exit_code"] == 130
    assert len(arm.sent) == 1 and arm.closed
    assert stops == ["the operator pressed Ctrl-C"]  # a STOP for a move that may be in flight
    from trackloop.cli import main

    capsys.readouterr()
    assert main(["replay", str(log_path(cfg)), "--no-plot"]) == 0
    out = capsys.readouterr().out
    assert "after 1 move commanded (counted from the log)" in out and "None" not in out


def test_the_example_config_is_valid_and_within_its_caps() -> None:
    from trackloop.runner import load_target_config

    cfg = load_target_config(Path(__file__).parent.parent / "examples" / "target.toml")
    assert cfg.tracker.frames == 50 and cfg.safety.max_travel_mm == 20.0
    assert cfg.kinematics == "lwr4plus"


@pytest.mark.parametrize("fail_after", [1, 3, 6])
def test_a_log_that_cannot_be_written_stops_the_robot_first(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fail_after: int
) -> None:
    """A full disk mid-run (today: a traceback mid-move, exit 1, the log ending in half a line):
    no command after the failed line, exit 7 with one line, the log whole up to there."""
    import errno
    import os

    import trackloop.sessionlog as sl

    s = setup(tmp_path, error_deg=10.0)
    cfg = s.config("full", loop={"tol_mm": 0.01, "max_iterations": 10})
    real_write = os.write
    lines = {"n": 0}

    def write(fd: int, data: bytes | memoryview) -> int:
        if lines["n"] >= fail_after:  # half the line goes in, then the disk is full
            if len(data) > 8:
                return real_write(fd, bytes(data)[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")
        lines["n"] += 1
        return real_write(fd, data)

    monkeypatch.setattr(sl.os, "write", write)
    res, arm, _ = run(s, cfg, frames=10)
    monkeypatch.setattr(sl.os, "write", real_write)
    assert res.outcome is Outcome.LOG_FAILED and res.outcome.exit_code == 7
    assert "No space left on device" in res.message and "\n" not in res.message
    log = read_session(log_path(cfg))  # whole lines only: the half line was undone
    assert log.truncated_line is None and log.end is None
    moves_logged = sum(1 for it in log.iterations if it["decision"] == "move")
    assert len(arm.sent) <= moves_logged  # nothing sent that the log does not show


@pytest.mark.parametrize(
    ("target", "words"),
    [
        ({"rotvec_deg": [1e308, 0.0, 0.0], "translation_mm": [0, 0, 0]}, "at most 360 in length"),
        ({"rotvec_deg": [0, 0, 0], "translation_mm": [1e308, 1e308, 0]}, r"at most 1e\+06"),
        ({"rotvec_deg": [0, 0, float("nan")], "translation_mm": [0, 0, 0]}, "finite number"),
    ],
)
def test_a_target_pose_beyond_its_caps_connects_nothing(
    tmp_path: Path, target: dict[str, object], words: str
) -> None:
    """Today `rotvec_deg = [1e308, 0, 0]` passes validation, connects, and fails on NaN."""
    s = setup(tmp_path)
    with pytest.raises(InputError, match=words):
        s.config("far", target={"source": "pose", **target})


def test_output_paths_are_checked_before_connecting(tmp_path: Path) -> None:
    """Today `refined_calibration` equal to the log path moves the robot, then says the
    refined calibration was "not written"."""
    s = setup(tmp_path)
    same = TargetConfig.from_mapping(
        {
            "calibration": str(s.calibration),
            "log": str(tmp_path / "one.jsonl"),
            "refined_calibration": str(tmp_path / "one.jsonl"),
            "loop": {"strategy": "refine"},
        },
        "same",
        tmp_path,
    )
    opened: list[str] = []

    def never(_c: object, _e: object) -> None:
        opened.append("link")
        raise AssertionError("connected")

    from trackloop.runner import run_target

    with pytest.raises(InputError, match="is the session log's file"):
        run_target(same, open_tracker=never, open_robot=never)
    missing = TargetConfig.from_mapping(
        {"calibration": str(s.calibration), "log": str(tmp_path / "no" / "dir" / "x.jsonl")},
        "missing",
        tmp_path,
    )
    with pytest.raises(InputError, match="does not exist"):
        run_target(missing, open_tracker=never, open_robot=never)
    assert opened == [] and not (tmp_path / "one.jsonl").exists()


def test_a_refined_calibration_is_not_written_from_motions_the_run_stopped_on(
    tmp_path: Path,
) -> None:
    """A refining run stopped because a move was not seen as commanded (here a slip in the
    holder) does not hand its pairs on as the next run's calibration."""
    s = setup(tmp_path, error_deg=30.0, seed=1)
    cfg = s.config("slip", loop={"strategy": "refine", "tol_mm": 0.01})
    res, _, _ = run(s, cfg, Scripted({("tracker", 3): "slip"}), seed=1, frames=30)
    assert res.loop is not None and res.loop.stop_reason is Decision.TOOL_MOVED
    assert res.refined_calibration is None and cfg.refined_calibration is not None
    assert not cfg.refined_calibration.exists()
    notes = [e["message"] for e in log_lines(cfg) if e.get("what") == "refined_calibration"]
    assert notes and notes[0].startswith("not written: the run stopped on tool_moved")
