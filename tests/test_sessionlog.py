"""Session logs: every line fsynced as it happens, a kill -9 loses at most the line being
written, a truncated last line is reported, `trackloop replay` prints and plots."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from trackloop.cli import main
from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.models.paper import IdealRobot, RigidTracker
from trackloop.sessionlog import SessionLog, read_session, record_fields
from trackloop.targeting import TargetingLoop


def _write_session(path: Path) -> int:
    robot = IdealRobot(np.eye(4))
    N = tf.make_pose(tf.rotation_about_axis([1, 1, 1], np.radians(40.0)), [0, 0, 0])
    target = tf.make_pose(np.eye(3), [20.0, 0.0, 0.0])
    with SessionLog.create(path, config={"tol_mm": 0.8}, calibration={"T_tcp_tool": N}) as log:
        res = TargetingLoop(tf.inverse(N)).run(
            robot,
            RigidTracker(robot),
            target,
            on_record=lambda r: log.iteration(**record_fields(r)),
        )
        log.end(
            res.stop_reason.label,
            0,
            iterations=res.iterations,
            final_mm=res.final_mm,
            final_deg=res.final_deg,
        )
    return res.iterations


def test_a_session_reads_back_and_replays(tmp_path, capsys):
    log = tmp_path / "s.jsonl"
    n = _write_session(log)
    s = read_session(log)
    assert s.truncated_line is None and s.end is not None and s.end["outcome"] == "converged"
    assert [it["moves"] for it in s.iterations] == list(range(n + 1))
    assert np.asarray(s.header["calibration"]["T_tcp_tool"]).shape == (4, 4)
    assert main(["replay", str(log)]) == 0
    out = capsys.readouterr().out
    assert "outcome: converged" in out and (tmp_path / "s.png").stat().st_size > 1000


def test_a_truncated_last_line_is_reported_not_fatal(tmp_path, capsys):
    log = tmp_path / "s.jsonl"
    _write_session(log)
    raw = log.read_bytes()
    log.write_bytes(raw[: len(raw) - 25])  # killed while writing the end line
    s = read_session(log)
    assert s.end is None and s.truncated_line == raw.count(b"\n")
    assert main(["replay", str(log), "--no-plot"]) == 0
    out = capsys.readouterr().out
    assert "truncated" in out and "no end line" in out


def test_bad_logs_are_refused_in_one_line(tmp_path, capsys):
    log = tmp_path / "s.jsonl"
    _write_session(log)
    lines = log.read_text(encoding="utf-8").splitlines(keepends=True)
    lines[2] = "{garbage\n"
    bad = tmp_path / "bad.jsonl"
    bad.write_text("".join(lines), encoding="utf-8")
    assert main(["replay", str(bad)]) == 2
    assert "line 3: not a session-log line" in capsys.readouterr().err
    other = tmp_path / "other.jsonl"
    other.write_text('{"kind": "session", "format": "x"}\n', encoding="utf-8")
    with pytest.raises(InputError, match="not a trackloop session log"):
        read_session(other)
    with pytest.raises(InputError, match="never overwritten"):
        SessionLog.create(log, config={}, calibration=None)
    assert main(["replay", str(log), "--png", str(log)]) == 2


_WRITER = """
import sys, itertools
from trackloop.sessionlog import SessionLog
with SessionLog.create(sys.argv[1], config={"n": 1}, calibration=None) as log:
    for k in itertools.count():
        log.iteration(moves=k, decision="move", residual_mm=1.0 / (k + 1), residual_deg=0.1,
                      T_base_tcp=[[1.0, 0, 0, k], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]],
                      message="x" * 2000)
"""


def test_kill_9_mid_session_leaves_every_completed_line_readable(tmp_path):
    for k in range(3):
        log = tmp_path / f"k{k}.jsonl"
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(log)])
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and (not log.exists() or log.stat().st_size < 20_000):
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        s = read_session(log)
        assert len(s.iterations) >= 5
        assert [it["moves"] for it in s.iterations] == list(range(len(s.iterations)))
        raw = log.read_bytes()
        whole = raw.count(b"\n")
        assert len(s.iterations) + 1 == whole  # every complete line is there
        assert (s.truncated_line is not None) == (not raw.endswith(b"\n"))
        if s.truncated_line is not None:
            json.loads(raw.split(b"\n")[-2])  # the line before the truncated one is whole
