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


def _chained(lines: list[dict]) -> bytes:
    """Lines as SessionLog writes them (with their chain), without the fsyncs."""
    from trackloop.sessionlog import chain_of

    out, chain = [], ""
    for doc in lines:
        body = json.dumps(doc, separators=(",", ":"))[:-1].encode()
        chain = chain_of(chain, body)
        out.append(body + f',"chain":"{chain}"}}\n'.encode())
    return b"".join(out)


def test_one_changed_digit_is_named_and_the_lines_before_are_shown(tmp_path, capsys):
    """Today a log with one changed digit replays as a 3.98e15 mm residual without a word."""
    log = tmp_path / "s.jsonl"
    _write_session(log)
    lines = log.read_bytes().split(b"\n")
    k = next(i for i, raw in enumerate(lines) if b'"residual_mm":' in raw and i > 1)
    lines[k] = lines[k].replace(b'"residual_mm":', b'"residual_mm":3976', 1)  # a digit more
    log.write_bytes(b"\n".join(lines))
    with pytest.raises(InputError, match=f"line {k + 1}: fails its integrity check"):
        read_session(log)
    assert main(["replay", str(log), "--no-plot"]) == 2
    out, err = capsys.readouterr()
    assert f"line {k + 1}: fails its integrity check" in err and len(err.strip().splitlines()) == 1
    assert f"the {k} lines before it are shown above" in err
    assert out.count("\n") >= k and "3976" not in out


@pytest.mark.parametrize(
    ("bad", "what"),
    [
        (b"[" * 100_000 + b"]" * 100_000, "not a session-log line"),  # RecursionError today
        (b"not json at all", "not a session-log line"),
    ],
)
def test_garbage_lines_are_named_not_a_traceback(tmp_path, capsys, bad, what):
    log = tmp_path / "s.jsonl"
    _write_session(log)
    lines = log.read_bytes().split(b"\n")
    lines[2] = bad
    log.write_bytes(b"\n".join(lines))
    assert main(["replay", str(log), "--no-plot"]) == 2
    err = capsys.readouterr().err
    assert f"line 3: {what}" in err and "Traceback" not in err


def test_odd_values_in_a_chained_line_are_shown_not_a_traceback(tmp_path, capsys):
    """A line the chain vouches for may still hold what trackloop never writes
    (``"residual_mm": "abc"``, written by another tool): shown as it is, left out of the plot."""
    head = {"kind": "session", "t_wall": 0.0, "format": "trackloop-session", "version": 2}
    odd = {"kind": "iteration", "t_wall": 1.0, "moves": "x", "decision": "move"}
    odd |= {"residual_mm": "abc", "residual_deg": [1, 2], "message": {"a": 1}}
    end = {"kind": "end", "t_wall": 2.0, "outcome": "reached", "exit_code": 0}
    end |= {"iterations": None, "final_mm": "z", "final_deg": None, "message": "x\ny"}
    log = tmp_path / "odd.jsonl"
    log.write_bytes(_chained([head, odd, end]))
    assert main(["replay", str(log), "--png", str(tmp_path / "odd.png")]) == 0
    out = capsys.readouterr().out
    assert "outcome: reached" in out and (tmp_path / "odd.png").stat().st_size > 1000


def test_replay_refuses_a_figure_in_a_missing_folder_before_reading(tmp_path, capsys):
    log = tmp_path / "s.jsonl"
    _write_session(log)
    assert main(["replay", str(log), "--png", str(tmp_path / "no" / "such" / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err and len(err.splitlines()) == 1


def test_a_version_1_log_still_replays_without_a_chain(tmp_path, capsys):
    head = {"kind": "session", "t_wall": 0.0, "format": "trackloop-session", "version": 1}
    it = {"kind": "iteration", "t_wall": 1.0, "moves": 0, "decision": "converged"}
    it |= {"residual_mm": 0.1, "residual_deg": 0.01, "message": ""}
    log = tmp_path / "v1.jsonl"
    log.write_text("\n".join(json.dumps(d) for d in (head, it)) + "\n", encoding="utf-8")
    assert read_session(log).verified is False
    assert main(["replay", str(log), "--no-plot"]) == 0
    assert "no integrity chain" in capsys.readouterr().out


# the peak resident memory of this process since its exec (VmHWM; ru_maxrss would carry the
# forking parent's over)
_BIG_REPLAY = """
import re, sys
from trackloop.cli import main
code = main(["replay", sys.argv[1], "--no-plot"])
hwm = re.search(r"VmHWM:\\s+(\\d+) kB", open("/proc/self/status").read()).group(1)
print("peak_mb", int(hwm) / 1024, file=sys.stderr)
sys.exit(code)
"""


def _replay_peak_mb(log: Path) -> tuple[float, str]:
    proc = subprocess.run(
        [sys.executable, "-c", _BIG_REPLAY, str(log)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return float(proc.stderr.split("peak_mb")[-1]), proc.stdout


def test_a_large_log_is_streamed_not_held(tmp_path):
    """A 26 MB log (today a 200 MB one took > 300 s and 2.8 GB; a 39 MB one 22 s and 240 MB more
    than a small one): replayed line by line, the memory bounded by the figure's numbers, not by
    the log."""
    head = {"kind": "session", "t_wall": 0.0, "format": "trackloop-session", "version": 2}
    T = [[1.0, 0.0, 0.0, 1.5], [0.0, 1.0, 0.0, 2.5], [0.0, 0.0, 1.0, 3.5], [0.0, 0.0, 0.0, 1.0]]
    row = {"kind": "iteration", "t_wall": 1.0, "decision": "move", "residual_deg": 0.1}
    row |= {"T_base_tcp": T, "T_tracker_tool": T, "command": T, "message": "x" * 1200}

    def log_of(n: int, name: str) -> Path:
        docs = [head] + [{**row, "moves": k, "residual_mm": 1.0 / (k + 1)} for k in range(n)]
        log = tmp_path / name
        log.write_bytes(_chained(docs))
        return log

    small, _ = _replay_peak_mb(log_of(10, "small.jsonl"))
    big_log = log_of(16_000, "big.jsonl")
    assert big_log.stat().st_size > 25e6
    big, out = _replay_peak_mb(big_log)
    assert big - small < 50, f"replay held the log: {big - small:.0f} MB more than a small one"
    assert out.count("\n") > 16_000


def test_replay_png_options_are_checked_before_reading(tmp_path, capsys):
    import os

    log = tmp_path / "s.jsonl"
    _write_session(log)
    with pytest.raises(SystemExit) as exc:  # argparse's own refusal of an option
        main(["replay", str(log), "--png", ""])
    assert exc.value.code == 2
    assert "expected a file (or folder) name, got an empty string" in capsys.readouterr().err
    fifo = tmp_path / "fig.fifo"
    os.mkfifo(fifo)
    assert main(["replay", str(log), "--png", str(fifo)]) == 2  # no process reads it
    assert "no process is reading" in capsys.readouterr().err
    assert main(["replay", str(log), "--png", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
