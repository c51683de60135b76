"""`trackloop target` against `trackloop virtual-lab`, two processes over loopback: reaching the
target, losing line of sight, a dry run, bad input, and kill -9 of either side."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from trackloop.sessionlog import read_session

TRACKLOOP = [sys.executable, "-m", "trackloop"]


class Lab:
    def __init__(self, proc: subprocess.Popen[str], tracker: int, robot: int, folder: Path):
        self.proc, self.tracker, self.robot, self.folder = proc, tracker, robot, folder

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


def start_lab(
    folder: Path,
    extra: str = "",
    move_s: float = 0.05,
    error_deg: float = 10.0,
    tracker_extra: str = "",
) -> Lab:
    folder.mkdir(parents=True, exist_ok=True)
    cfg = folder / "lab.toml"
    cfg.write_text(
        f"[calibration_error]\nangle_deg = {error_deg}\naxis = [1.0, 1.0, 1.0]\n"
        "[tracker_server]\nport = 0\nframes = 10\n"
        + tracker_extra
        + f"[robot_server]\nport = 0\nmove_duration_s = {move_s}\n"
        + extra,
        encoding="utf-8",
    )
    proc = subprocess.Popen(
        [
            *TRACKLOOP,
            "virtual-lab",
            "--config",
            str(cfg),
            "--duration",
            "120",
            "--write-calibration",
            str(folder / "cal.json"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    assert proc.stdout is not None
    lines: queue.Queue[str] = queue.Queue()
    stdout = proc.stdout

    def pump() -> None:  # the lab's output, line by line (a pipe: select cannot see buffers)
        for line in stdout:
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.5)
        except queue.Empty:
            if proc.poll() is not None:
                break
            continue
        if line.startswith("ports "):
            ports = dict(kv.split("=") for kv in line.split()[1:])
            return Lab(proc, int(ports["tracker"]), int(ports["robot"]), folder)
    proc.kill()
    raise AssertionError("the virtual lab did not print its ports within 30 s")


def target_config(lab: Lab, name: str = "target.toml", extra: str = "") -> Path:
    cfg = lab.folder / name
    cfg.write_text(
        f'calibration = "cal.json"\nlog = "{name}.jsonl"\n'
        f'[tracker]\nport = {lab.tracker}\ntarget = "TargetToTracker"\nframes = 3\n'
        f"[robot]\nport = {lab.robot}\nmove_timeout_s = 5.0\n"
        f'[safety]\nkinematics = "lwr4plus"\n' + extra,
        encoding="utf-8",
    )
    return cfg


def run_target(cfg: Path, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*TRACKLOOP, "target", "--config", str(cfg), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Lab]:
    lab = start_lab(tmp_path_factory.mktemp("lab"))
    yield lab
    lab.stop()


def test_dry_run_sends_nothing(lab: Lab) -> None:
    """First in this module: the lab's robot is still at its start."""
    proc = run_target(target_config(lab, "dry.toml"), "--dry-run")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "first command T_base_tcp (not sent)" in proc.stdout
    s = read_session(lab.folder / "dry.toml.jsonl")
    assert s.end is not None and s.end["outcome"] == "dry run"
    assert not [e for e in s.events if e["what"] in ("ack", "sent")]


def test_target_reaches_the_target_over_the_wire(lab: Lab) -> None:
    proc = run_target(target_config(lab))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "OK: reached" in proc.stdout
    s = read_session(lab.folder / "target.toml.jsonl")
    assert s.end is not None and s.end["outcome"] == "reached" and s.end["exit_code"] == 0
    assert s.iterations[-1]["decision"] == "converged"
    assert s.iterations[-1]["residual_mm"] < 0.8 and s.iterations[-1]["residual_deg"] < 0.05
    acks = [e for e in s.events if e["what"] == "move_done"]
    assert len(acks) == s.end["iterations"] >= 1
    assert s.header["calibration"]["T_tcp_tool"] and s.header["config"]["rule"]["tol_mm"] == 0.8


def test_bad_input_is_one_line_and_overwrites_nothing(lab: Lab) -> None:
    cfg = target_config(lab, "bad.toml", "[loop]\ntol_mm = -1\n")
    proc = run_target(cfg)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "loop.tol_mm" in proc.stderr and "Traceback" not in proc.stderr
    good = target_config(lab, "again.toml")
    log = lab.folder / "again.toml.jsonl"
    log.write_text("keep me\n", encoding="utf-8")
    proc = run_target(good)
    assert proc.returncode == 2 and "never overwritten" in proc.stderr
    assert log.read_text(encoding="utf-8") == "keep me\n"


def test_line_of_sight_lost_when_the_drf_turns_away(tmp_path: Path) -> None:
    """The target turned 80° about the tool axis: the tool DRF leaves the view (at ~59°) on the
    way; a refining run (its moves shortened to 30°, inside a ball raised on purpose) loses it."""
    lab = start_lab(tmp_path, "[scene]\ntarget_rotvec_deg = [0.0, 0.0, 80.0]\n")
    try:
        cfg = target_config(
            lab,
            extra="max_step_deg = 30.0\nmax_step_mm = 50.0\nmax_travel_deg = 90.0\n"
            'max_travel_mm = 80.0\n[loop]\nstrategy = "refine"\n',
        )
        proc = run_target(cfg)
    finally:
        lab.stop()
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "tracking lost" in proc.stdout
    s = read_session(tmp_path / "target.toml.jsonl")
    assert s.end is not None and s.end["outcome"] == "tracking lost"


def test_kill_9_of_target_leaves_a_log_that_replays(tmp_path: Path) -> None:
    lab = start_lab(tmp_path, move_s=0.4)
    try:
        cfg = target_config(lab, extra="", name="k.toml")
        # an unreachable threshold: the run goes on until it is killed
        cfg.write_text(cfg.read_text() + "[loop]\ntol_mm = 1e-6\n", encoding="utf-8")
        proc = subprocess.Popen(
            [*TRACKLOOP, "target", "--config", str(cfg)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        log = tmp_path / "k.toml.jsonl"
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and (
            not log.exists() or log.read_bytes().count(b'"kind":"iteration"') < 3
        ):
            time.sleep(0.01)
        time.sleep(0.2)  # mid-move
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        lab.stop()
    s = read_session(log)
    assert s.end is None and len(s.iterations) >= 3
    assert [it["moves"] for it in s.iterations] == list(range(len(s.iterations)))
    replay = subprocess.run(
        [*TRACKLOOP, "replay", str(log)], capture_output=True, text=True, timeout=60, check=False
    )
    assert replay.returncode == 0 and "no end line" in replay.stdout


def test_killing_the_lab_mid_move_ends_the_run_within_its_timeout(tmp_path: Path) -> None:
    lab = start_lab(tmp_path, move_s=1.0)
    cfg = target_config(lab, name="d.toml")
    cfg.write_text(cfg.read_text() + "[loop]\ntol_mm = 1e-6\n", encoding="utf-8")
    proc = subprocess.Popen(
        [*TRACKLOOP, "target", "--config", str(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    log = tmp_path / "d.toml.jsonl"
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and (
        not log.exists() or b'"what":"sent"' not in log.read_bytes()
    ):
        time.sleep(0.01)
    lab.proc.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    lab.proc.wait(timeout=30)
    out, err = proc.communicate(timeout=30)
    elapsed = time.monotonic() - killed
    assert proc.returncode in (3, 6), out + err
    assert elapsed < 5.0 + 5.0  # the move timeout of the config, and process exit
    s = read_session(log)
    assert s.end is not None and s.end["outcome"] in ("robot error", "tracking lost")
    n_sent = sum(1 for e in s.events if e["what"] == "sent")
    n_moves = sum(1 for it in s.iterations if it["decision"] == "move")
    assert n_sent <= n_moves  # nothing sent beyond what the log shows as commanded
    assert os.path.getsize(log) > 0


def test_refine_reaches_past_the_paper_limit_and_saves_its_calibration(tmp_path: Path) -> None:
    """A calibration 120° off: the paper's loop cannot converge (2 sin 60° > 1); the refining
    loop reaches the target and writes the calibration it ended with, which the next run
    reads as an ordinary calibration file."""
    from trackloop.calibration.io import read_calibration

    lab = start_lab(tmp_path / "far", error_deg=120.0)
    try:
        cfg = target_config(lab, "refine.toml", '[loop]\nstrategy = "refine"\n')
        proc = run_target(cfg)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        refined = lab.folder / "refine.toml.calibration.json"
        assert f"refined calibration: {refined}" in proc.stdout
        s = read_session(lab.folder / "refine.toml.jsonl")
        assert s.end is not None and s.end["outcome"] == "reached"
        # the bound on the moves of refinement; 6 or 7 here, as the frames the live
        # tracker stream happens to average (their noise) vary with timing from run to run
        assert s.end["iterations"] <= 8
        assert read_calibration(refined).calibration.T_tcp_tool.shape == (4, 4)
        import json

        doc = json.loads(refined.read_text(encoding="utf-8"))
        block = doc["online_refinement"]
        assert block["pairs"] >= 1 and len(block["sd_deg"]) == 3 and len(block["sd_mm"]) == 3
        assert 100.0 < block["change_deg"] < 140.0  # it undid most of the 120° error
        assert any("refined online" in w for w in doc["warnings"])
        # the next run starts from the refined file: the target is already reached
        again = target_config(lab, "again.toml")
        again.write_text(
            again.read_text(encoding="utf-8").replace('"cal.json"', f'"{refined.name}"'),
            encoding="utf-8",
        )
        proc = run_target(again)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        # a refine run never overwrites: the same log name again is refused before connecting
        proc = run_target(cfg)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr
    finally:
        lab.stop()


@pytest.mark.parametrize(
    ("sig", "code", "outcome"),
    [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")],
    ids=["ctrl-c", "sigterm"],
)
def test_a_signal_mid_move_stops_the_arm_and_ends_the_log(
    tmp_path: Path, sig: signal.Signals, code: int, outcome: str
) -> None:
    """Ctrl-C (SIGINT), or SIGTERM from a supervising process (systemd, a test harness), while
    the robot moves: a STOP goes to the robot, the log gets its end line with the outcome, the
    exit code is 128 + the signal, and no command follows."""
    lab = start_lab(tmp_path, move_s=1.5)
    try:
        cfg = target_config(lab, name="sig.toml")
        cfg.write_text(cfg.read_text() + "[loop]\ntol_mm = 1e-6\n", encoding="utf-8")
        proc = subprocess.Popen(
            [*TRACKLOOP, "target", "--config", str(cfg)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        log = tmp_path / "sig.toml.jsonl"
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and (
            not log.exists() or b'"what":"ack"' not in log.read_bytes()
        ):
            time.sleep(0.01)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        lab.stop()
    assert proc.returncode == code, out + err
    s = read_session(log)
    assert s.end is not None and s.end["outcome"] == outcome and s.end["exit_code"] == code
    assert "stop_sent" in [e["what"] for e in s.events]
    assert sum(1 for e in s.events if e["what"] == "sent") == 1  # nothing after the first move


def test_a_full_disk_stops_the_run_with_its_own_exit_code(tmp_path: Path) -> None:
    """`ulimit -f`: the session log cannot grow past a few lines. The run stops before it sends
    anything the log does not show, exits 7 with one line, and the log reads back whole."""
    lab = start_lab(tmp_path, move_s=0.05)
    try:
        cfg = target_config(lab, name="full.toml")
        cfg.write_text(cfg.read_text() + "[loop]\ntol_mm = 1e-6\n", encoding="utf-8")
        command = " ".join([*TRACKLOOP, "target", "--config", str(cfg)])
        proc = subprocess.run(
            ["bash", "-c", f"ulimit -f 24 && exec {command}"],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
    finally:
        lab.stop()
    assert proc.returncode == 7, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    assert "STOPPED: session log failed" in proc.stdout
    s = read_session(tmp_path / "full.toml.jsonl")
    assert s.truncated_line is None and len(s.iterations) >= 1
    assert sum(1 for e in s.events if e["what"] == "sent") <= sum(
        1 for it in s.iterations if it["decision"] == "move"
    )


def test_a_frozen_tracker_stream_stops_the_run_at_the_next_measurement(tmp_path: Path) -> None:
    """Over the wire, every strategy: the virtual lab's tool stream freezes after the robot's
    first move (today the paper's loop walked 47 mm in 40 moves): stopped `tracking_frozen`,
    exit 3, within one move of the first frozen measurement."""
    lab = start_lab(tmp_path, tracker_extra="freeze_tool_after_moves = 1\n")
    try:
        for strategy in ("paper", "adaptive", "refine"):
            cfg = target_config(
                lab, f"frozen-{strategy}.toml", f'[loop]\nstrategy = "{strategy}"\ntol_mm = 1e-6\n'
            )
            proc = run_target(cfg)
            assert proc.returncode == 3, proc.stdout + proc.stderr
            assert "tracking frozen" in proc.stdout
            s = read_session(lab.folder / f"frozen-{strategy}.toml.jsonl")
            assert s.iterations[-1]["decision"] == "tracking_frozen"
            # the stream froze while the first move settled: that move, and at most one more
            # (sent on the first frozen measurement), before the freeze is seen
            assert sum(1 for e in s.events if e["what"] == "sent") <= 2
    finally:
        lab.stop()


def test_an_intruders_target_during_a_run_is_refused_and_the_run_reaches(tmp_path: Path) -> None:
    """A second client on the robot port sends TGT_ +30 mm while `target` runs (today the robot
    ACKed and moved 30 mm): the robot refuses it (STATUS 5 ACCESS_DENIED), the arm does not go
    there, and the run reaches its target."""
    from trackloop.hardware.igtl import Status, encode_transform
    from trackloop.hardware.robot_link import CURRENT_POSITION, MOVE_PREFIX
    from trackloop.hardware.transport import connect

    lab = start_lab(tmp_path, move_s=0.4)
    try:
        cfg = target_config(lab, "intruded.toml")
        proc = subprocess.Popen(
            [*TRACKLOOP, "target", "--config", str(cfg)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        log = lab.folder / "intruded.toml.jsonl"
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and (
            not log.exists() or b'"what":"sent"' not in log.read_bytes()
        ):
            time.sleep(0.01)
        intruder = connect("127.0.0.1", lab.robot, timeout_s=2.0)
        answer = None
        try:
            T = None
            until = time.monotonic() + 5.0
            while T is None and time.monotonic() < until:
                m = intruder.read_message(0.2)
                if m is not None and m.device == CURRENT_POSITION:
                    T = m.content.matrix.copy()  # type: ignore[union-attr]
            assert T is not None
            T[2, 3] += 30.0
            intruder.send(encode_transform("TGT_1", T, time.time()), 1.0)
            until = time.monotonic() + 5.0
            while answer is None and time.monotonic() < until:
                m = intruder.read_message(0.2)
                if m is not None and m.device == f"{MOVE_PREFIX}1":
                    answer = m.content
        finally:
            intruder.close()
        out, err = proc.communicate(timeout=60)
    finally:
        lab.stop()
    assert isinstance(answer, Status) and answer.code == 5, answer
    assert proc.returncode == 0, out + err
    s = read_session(log)
    assert s.end is not None and s.end["outcome"] == "reached"
