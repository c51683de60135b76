"""``trackloop calibrate`` and ``trackloop simulate-calibration`` end to end: bad data refused
with one line and exit 2 naming the cause, ``--force``, inputs never overwritten, caps, and
output a person reads."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest

import trackloop.calibration
from trackloop.calibration import PoseSamples
from trackloop.calibration import io as cio
from trackloop.cli import build_parser, main
from trackloop.geometry import transforms as tf

pytest.importorskip("cv2")


def run_cli(args, capsys):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture
def pairs(tmp_path, capsys):
    """A pose-pair file from the twin, its truth file, and the samples."""
    path = tmp_path / "pairs.csv"
    code, _out, err = run_cli(["simulate-calibration", "--out", path], capsys)
    assert code == 0 and err == ""
    return path, tmp_path / "pairs.truth.json", cio.read_pose_pairs(path)


def _write(path: Path, B, M, G) -> Path:
    return cio.write_pose_pairs(path, PoseSamples(B, M, G))


def _poses(s: PoseSamples):
    return np.array(s.T_base_tcp), np.array(s.T_tracker_tool), np.array(s.T_tracker_basedrf)


def _one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("trackloop calibrate: error: ")
    return lines[0]


def test_good_file_calibrates(pairs, capsys):
    path, truth, _ = pairs
    out_path = path.with_name("cal.json")
    code, out, err = run_cli(["calibrate", path, "--out", out_path, "--truth", truth], capsys)
    assert code == 0 and err == ""
    assert "25 samples, method shah, refined" in out and "motions: 300 pairs" in out
    assert cio.read_calibration(out_path).calibration.diversity.n_stations == 25


def test_robot_poses_in_metres_exit_2_naming_the_cause(pairs, capsys, tmp_path):
    _path, _truth, s = pairs
    B, M, G = _poses(s)
    B[:, :3, 3] /= 1000.0
    bad = _write(tmp_path / "metres.csv", B, M, G)
    code, out, err = run_cli(["calibrate", bad, "--out", tmp_path / "c.json"], capsys)
    line = _one_error_line(err)
    assert code == 2 and out == "" and not (tmp_path / "c.json").exists()
    assert "robot translations look 1000× smaller than the tracker's: T_base_tcp in metres?" in line
    assert "--force" in line


def test_swapped_columns_exit_2(pairs, capsys, tmp_path):
    _, _, s = pairs
    B, M, G = _poses(s)
    bad = _write(tmp_path / "swapped.csv", M, B, G)
    code, _, err = run_cli(["calibrate", bad, "--out", tmp_path / "c.json"], capsys)
    assert code == 2 and "tcp_ and tool_ columns look swapped" in _one_error_line(err)


def test_inverted_robot_poses_exit_2(pairs, capsys, tmp_path):
    _, _, s = pairs
    B, M, G = _poses(s)
    bad = _write(tmp_path / "inverted.csv", tf.inverse(B), M, G)
    code, _, err = run_cli(["calibrate", bad, "--out", tmp_path / "c.json"], capsys)
    line = _one_error_line(err)
    assert code == 2 and "residuals too large for the motions" in line and "T_tcp_base" in line


def test_force_calibrates_and_keeps_the_refusal_as_a_warning(pairs, capsys, tmp_path):
    _path, truth, s = pairs
    B, M, G = _poses(s)
    B[:, :3, 3] /= 1000.0
    bad = _write(tmp_path / "metres.csv", B, M, G)
    out_path = tmp_path / "c.json"
    code, out, err = run_cli(
        ["calibrate", bad, "--out", out_path, "--truth", truth, "--force"], capsys
    )
    assert code == 0 and "error against the truth" in out
    lines = err.strip().splitlines()
    assert lines and all(ln.startswith("trackloop calibrate: warning: ") for ln in lines)
    assert any("warning: forced: inconsistent units" in ln for ln in lines)
    warnings = cio.read_calibration(out_path).calibration.warnings
    assert any(w.startswith("forced: inconsistent units") for w in warnings)


def test_repeated_stations_and_duplicates_through_the_cli(pairs, capsys, tmp_path):
    _, _, s = pairs
    B, M, G = _poses(s)
    rng = np.random.default_rng(0)
    B20, M20, G20 = (np.repeat(T, 20, axis=0) for T in (B, M, G))
    jitter = tf.pose_from_rotvec(rng.normal(0, 2e-4, (500, 3)), rng.normal(0, 0.05, (500, 3)))
    rep = _write(tmp_path / "repeated.csv", B20, M20 @ jitter, G20)
    code, out, err = run_cli(["calibrate", rep, "--out", tmp_path / "c.json"], capsys)
    assert code == 0 and err == "" and "500 samples at 25 stations" in out
    dup = _write(tmp_path / "dup.csv", B[[*range(25), 4]], M[[*range(25), 4]], G[[*range(25), 4]])
    code, _, err = run_cli(["calibrate", dup, "--out", tmp_path / "d.json"], capsys)
    assert code == 0
    assert "warning: 1 duplicated sample(s)" in err and "sample 25 = sample 4" in err


# ---------------------------------------------------------------------------------------------
# Never destroy the user's data
# ---------------------------------------------------------------------------------------------


def test_out_equal_to_the_poses_file_refused(pairs, capsys):
    path, _truth, _ = pairs
    before = path.read_bytes()
    code, _, err = run_cli(["calibrate", path, "--out", path], capsys)
    assert code == 2 and "--out" in _one_error_line(err) and "destroy the input" in err
    link = path.with_name("link.json")
    link.symlink_to(path)
    code, _, err = run_cli(["calibrate", path, "--out", link], capsys)
    assert code == 2 and "is the input poses" in _one_error_line(err)
    other = path.with_name("sub") / ".." / path.name  # the same file by another path
    path.with_name("sub").mkdir()
    code, _, err = run_cli(["calibrate", path, "--out", other], capsys)
    assert code == 2
    assert path.read_bytes() == before and link.is_symlink()


def test_out_equal_to_the_truth_file_refused(pairs, capsys):
    path, truth, _ = pairs
    before = truth.read_bytes()
    code, _, err = run_cli(["calibrate", path, "--out", truth, "--truth", truth], capsys)
    assert code == 2 and "is the input --truth" in _one_error_line(err)
    assert truth.read_bytes() == before


def test_simulate_calibration_out_and_truth_must_differ(tmp_path, capsys):
    truth = tmp_path / "x.truth.json"
    truth.write_text("keep me")
    out = tmp_path / "x.csv"
    out.symlink_to(truth)  # writing x.csv would replace the truth file, and the reverse
    code, _, err = run_cli(["simulate-calibration", "--out", out], capsys)
    assert code == 2 and "same file" in err and len(err.strip().splitlines()) == 1
    assert truth.read_text() == "keep me"


# ---------------------------------------------------------------------------------------------
# Caps, checked before any work
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (
            ["--samples", "1000000"],
            r"--samples 1,000,000: a csv file of about 420 MB .*at most "
            r"100,000 \(a documented cap",
        ),
        (["--samples", "2"], r"--samples: expected at least 3"),
        (["--frames", "20000"], r"--frames: expected 1 to 10,000 frames .*got 20,000"),
        (["--frames", "0"], r"--frames: expected 1 to 10,000"),
        (["--spread-deg", "200"], r"--spread-deg: expected below 180 degrees, got 200"),
        (["--errors", "bad"], r"--errors: expected one of ideal, paper_lwr4plus"),
    ],
)
def test_simulate_calibration_caps(args, expect, tmp_path, capsys):
    out = tmp_path / "p.csv"
    code, _, err = run_cli(["simulate-calibration", "--out", out, *args], capsys)
    assert code == 2 and re.search(expect, err), err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_calibrate_sample_cap_checked_before_reading_the_numbers(pairs, capsys, monkeypatch):
    path, _, _ = pairs
    monkeypatch.setattr(trackloop.calibration, "MAX_SAMPLES", 10)
    code, _, err = run_cli(["calibrate", path, "--out", path.with_name("c.json")], capsys)
    line = _one_error_line(err)
    assert code == 2 and "25 samples, more than the documented cap of 10" in line


# ---------------------------------------------------------------------------------------------
# Output a person reads
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["calibrate", "simulate-calibration"])
def test_help_shows_every_default(command):
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    p = cast(dict[str, Any], sub.choices)[command]
    for action in p._actions:
        if not action.option_strings or action.dest == "help":
            continue
        text = p.formatter_class(command)._expand_help(action)
        assert "default" in text or "required" in text, f"{command} {action.dest}: {text}"
    assert "(default shah)" in p.format_help() or command != "calibrate"


def test_console_output_has_no_raw_numbers(pairs, capsys, tmp_path):
    path, truth, s = pairs
    B, M, G = _poses(s)
    B[:, :3, 3] /= 1000.0
    bad = _write(tmp_path / "m.csv", B, M, G)
    texts = []
    for args in (
        ["calibrate", path, "--out", tmp_path / "a.json", "--truth", truth],
        ["calibrate", bad, "--out", tmp_path / "b.json", "--force"],
        ["calibrate", bad, "--out", tmp_path / "b.json"],
        ["simulate-calibration", "--out", tmp_path / "s.json", "--samples", "5"],
    ):
        _, out, err = run_cli(args, capsys)
        texts.append(out + err)
    text = "\n".join(texts)
    assert not re.search(r"\d\.\d{7,}", text), "a float with 7+ decimals on the console"
    assert not re.search(r"\(\d+, \d+\)|\[\d+, \d+", text), "a raw tuple or list"
    assert "np.float" not in text and "array(" not in text


def test_calibration_file_is_not_written_on_refusal(pairs, capsys, tmp_path):
    _, _, s = pairs
    B, M, G = _poses(s)
    out_path = tmp_path / "c.json"
    out_path.write_text(json.dumps({"old": True}))
    B[:, :3, 3] /= 1000.0
    code, _, _ = run_cli(
        ["calibrate", _write(tmp_path / "m.csv", B, M, G), "--out", out_path], capsys
    )
    assert code == 2 and json.loads(out_path.read_text()) == {"old": True}
    assert sorted(os.listdir(tmp_path)) == sorted(
        ["c.json", "m.csv", "pairs.csv", "pairs.truth.json"]
    )


# ---------------------------------------------------------------------------------------------
# The truth file of simulate-calibration; two runs into one --out
# ---------------------------------------------------------------------------------------------


def test_simulate_calibration_never_overwrites_an_unrelated_truth_file(tmp_path, capsys):
    truth = tmp_path / "keep.truth.json"
    truth.write_text('{"mine": 1}')
    out = tmp_path / "keep.csv"
    code, _, err = run_cli(["simulate-calibration", "--out", out], capsys)
    assert code == 2
    assert err.strip() == (
        f"trackloop simulate-calibration: error: --out {out}: its truth file {truth} exists and "
        "it is not a truth file of simulate-calibration; it would be overwritten: move it "
        "away, or choose another --out"
    )
    assert truth.read_text() == '{"mine": 1}' and not out.exists()


def test_simulate_calibration_replaces_only_its_own_truth_file(tmp_path, capsys):
    out = tmp_path / "keep.csv"
    truth = tmp_path / "keep.truth.json"
    assert run_cli(["simulate-calibration", "--out", out, "--samples", "5"], capsys)[0] == 0
    assert json.loads(truth.read_text())["pairs_file"] == "keep.csv"
    code, _, err = run_cli(["simulate-calibration", "--out", out, "--seed", "3"], capsys)
    assert code == 0 and err == ""  # its own truth: replaced with the new run's
    assert json.loads(truth.read_text())["seed"] == 3
    before = truth.read_bytes()
    other = tmp_path / "keep.json"  # keep.csv and keep.json share keep.truth.json
    code, _, err = run_cli(["simulate-calibration", "--out", other], capsys)
    assert code == 2 and "it is the truth of keep.csv; it would be overwritten" in err
    assert truth.read_bytes() == before and not other.exists()


def test_a_calibration_being_written_is_neither_refused_late_nor_broken(pairs, capsys, tmp_path):
    """calibrate's clean-up used to delete another run's temporary file (that run failed with
    "cannot write (No such file or directory)"); now a live writer's file is left alone, and a
    second run into the same --out is refused at once."""
    from trackloop import atomic

    path, _, _ = pairs
    out = tmp_path / "cal.json"
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        in_progress = tmp_path / f".cal.json.{sleeper.pid}-abcdefgh.json"
        in_progress.write_text("half")
        code, _, err = run_cli(["calibrate", path, "--out", out], capsys)
        assert code == 0 and err == ""
        assert in_progress.read_text() == "half"
    finally:
        sleeper.kill()
        sleeper.wait(timeout=30)
    before = out.read_bytes()
    with atomic.output_lock(out):
        code, _, err = run_cli(["calibrate", path, "--out", out], capsys)
    assert code == 2 and _one_error_line(err).endswith(
        f"--out {out} is being written by another trackloop run (pid {os.getpid()}): wait for "
        "it to end, or choose another --out"
    )
    assert out.read_bytes() == before
