"""Two ways a calibration went silently wrong, end to end through the CLI and in the library.

1. A pose-pair file entirely in metres (robot *and* tracker, as ROS tools write them) used to
   calibrate to an ``X`` 1000x too small in a file saying ``"units": "mm"``.
2. ``trackloop predict --pose-pairs`` with another recording of the same count and labels used
   to bootstrap a calibration error of 1.3° for 0.015°. The pairs are now checked against the
   calibration by the fingerprint of their numbers and by its residuals on them.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from trackloop.calibration import PoseSamples, calibrate
from trackloop.calibration import io as cio
from trackloop.calibration.handeye import check_pose_pairs
from trackloop.cli import main
from trackloop.errors import InputError
from trackloop.geometry import transforms as tf

pytest.importorskip("cv2")


def run_cli(args, capsys):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def one_error_line(err: str, command: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"trackloop {command}: error: "), lines[0]
    return lines[0]


def simulate(folder: Path, name: str, capsys, *extra: str) -> Path:
    folder.mkdir(exist_ok=True)
    path = folder / name
    code, _, err = run_cli(["simulate-calibration", "--out", path, *extra], capsys)
    assert code == 0 and err == "", err
    return path


def predict(cal: Path, pairs: Path, capsys):
    args = ["predict", "--calibration", cal, "--pose-pairs", pairs, "--bootstrap", "30"]
    return run_cli([*args, "--offset-deg", "5", "--samples", "4", "--json"], capsys)


@pytest.fixture
def recorded(tmp_path, capsys):
    """A twin recording, its calibration by ``trackloop calibrate``, and a second recording
    of the same 25 stations (same seed, 99 frames averaged instead of 100: same count and
    labels, noise nearly the same) and one of another seed."""
    pairs = simulate(tmp_path, "pairs.csv", capsys)
    again = simulate(tmp_path / "again", "pairs.csv", capsys, "--frames", "99")
    other = simulate(tmp_path / "other", "pairs.csv", capsys, "--seed", "1")
    cal = tmp_path / "cal.json"
    code, _, err = run_cli(["calibrate", pairs, "--out", cal], capsys)
    assert code == 0 and err == ""
    return cal, pairs, again, other


# ---------------------------------------------------------------------------------------------
# 1. A whole file in metres
# ---------------------------------------------------------------------------------------------


def test_the_twins_file_in_metres_is_refused_by_calibrate_and_can_be_forced(tmp_path, capsys):
    pairs = simulate(tmp_path, "pairs.csv", capsys)
    s = cio.read_pose_pairs(pairs)
    T = [np.array(a) for a in (s.T_base_tcp, s.T_tracker_tool, s.T_tracker_basedrf)]
    for a in T:
        a[:, :3, 3] /= 1000.0
    metres = cio.write_pose_pairs(tmp_path / "ros.csv", PoseSamples(T[0], T[1], T[2], s.labels))
    out = tmp_path / "cal.json"
    code, _, err = run_cli(["calibrate", metres, "--out", out], capsys)
    line = one_error_line(err, "calibrate")
    assert code == 2 and not out.exists()
    assert re.fullmatch(
        r"trackloop calibrate: error: robot and tracker poses both look like metres \(a ROS "
        r"tool\?\): the TCP positions spread 0\.\d+ mm RMS and the tracker sees the tool DRF "
        r"[12]\.\d+ mm away \(median\), but a calibration moves the arm hundreds of mm and a "
        r"tracker sees its DRFs hundreds to thousands of mm away \(refused below 5 mm and 20 mm "
        r"together\); multiply every translation, robot and tracker, by 1000 \(expected mm\); "
        r"if the data are right, force it \(calibrate --force, or calibrate\(\.\.\., "
        r"force=True\)\)",
        line,
    ), line
    # the same data in mm calibrate; forced, the refusal is a warning in the file
    assert run_cli(["calibrate", pairs, "--out", tmp_path / "mm.json"], capsys)[0] == 0
    code, _, err = run_cli(["calibrate", metres, "--out", out, "--force"], capsys)
    assert code == 0 and "warning: forced: robot and tracker poses both look like metres" in err
    doc = json.loads(out.read_text())
    assert next(w for w in doc["warnings"] if "both look like metres" in w).startswith("forced: ")
    mm = json.loads((tmp_path / "mm.json").read_text())
    t_m, t_mm = (np.linalg.norm(np.array(d["T_tcp_tool"])[:3, 3]) for d in (doc, mm))
    assert t_m == pytest.approx(t_mm / 1000.0, rel=1e-2)  # what forcing gives: X in metres


# ---------------------------------------------------------------------------------------------
# 2. The pairs of predict must be the calibration's own
# ---------------------------------------------------------------------------------------------


def test_predict_takes_the_calibrations_own_pairs(recorded, capsys):
    cal, pairs, _, _ = recorded
    fp = json.loads(cal.read_text())["pose_pairs_fingerprint"]
    assert re.fullmatch(r"sha256:[0-9a-f]{64}", fp)
    assert cio.read_pose_pairs(pairs).fingerprint == fp
    assert cio.read_calibration(cal).calibration.pose_pairs_fingerprint == fp
    code, out, err = predict(cal, pairs, capsys)
    assert code == 0 and err == ""
    res = json.loads(out)
    assert "bootstrap" not in res["reasons"]  # checked by the fingerprint: no note
    assert res["bootstrap"]["error_deg"]["median"] < 0.1


@pytest.mark.parametrize("which", ["again", "other"])
def test_predict_refuses_another_recording_of_the_same_count_and_labels(recorded, which, capsys):
    cal, pairs, again, other = recorded
    theirs = {"again": again, "other": other}[which]
    mine, wrong = cio.read_pose_pairs(pairs), cio.read_pose_pairs(theirs)
    assert wrong.n == mine.n and wrong.labels == mine.labels
    assert mine.fingerprint is not None and wrong.fingerprint is not None
    code, out, err = predict(cal, theirs, capsys)
    line = one_error_line(err, "predict")
    assert code == 2 and out == ""
    assert line.startswith(
        f"trackloop predict: error: --pose-pairs {theirs}: pose pairs: not those the "
        "calibration was made from: the same 25 samples and labels, but other numbers "
        f"(fingerprint {wrong.fingerprint[:19]}…, calibrate recorded {mine.fingerprint[:19]}…), "
        "and the calibration's residuals on them differ from those it records in "
    ), line
    assert line.endswith("another recording? pass the pose-pair file the calibration was made from")


def test_a_csv_resaved_with_the_same_numbers_keeps_its_fingerprint(recorded, tmp_path, capsys):
    """Other spacing, quoting, CRLF, no comments, columns in another order with an extra one,
    every number written another way (``1.50000000000000000e+02`` for ``150.0``): the same
    numbers, the same fingerprint."""
    cal, pairs, _, _ = recorded
    rows = [r for r in pairs.read_text().splitlines() if not r.startswith("#")]
    table = [r.split(",") for r in rows]
    order = [0, *reversed(range(1, len(table[0])))]

    def number(x: str) -> str:
        return f"{float(x):.17e}"  # 18 significant digits: the same binary64

    text = ['"note", ' + ", ".join(f'"{table[0][k]}"' for k in order)]
    for r in table[1:]:
        text.append("x, " + ", ".join(r[0] if k == 0 else number(r[k]) for k in order))
    resaved = tmp_path / "resaved.csv"
    resaved.write_bytes(("\r\n".join(text) + "\r\n").encode())
    assert resaved.read_bytes() != pairs.read_bytes()
    assert cio.read_pose_pairs(resaved).fingerprint == cio.read_pose_pairs(pairs).fingerprint
    assert predict(cal, resaved, capsys)[0] == 0
    # fewer digits are other numbers: refused, saying the residuals still agree when they do
    digits = tmp_path / "digits.csv"
    digits.write_text(
        "\n".join(
            [rows[0]] + [",".join([f[0], *(f"{float(x):.15g}" for x in f[1:])]) for f in table[1:]]
        )
    )
    code, _, err = predict(cal, digits, capsys)
    line = one_error_line(err, "predict")
    assert code == 2 and "but other numbers (fingerprint" in line
    assert line.endswith(
        "though the calibration's residuals on them agree within 1e-06 mm / 1e-06°: the same "
        "recording re-saved with other digits, or converted to another format or layout? pass "
        "the very file the calibration was made from, or calibrate this one again"
    )


def test_an_old_calibration_file_without_the_fingerprint_still_works(recorded, tmp_path, capsys):
    cal, pairs, again, _ = recorded
    doc = json.loads(cal.read_text())
    del doc["pose_pairs_fingerprint"]  # a file written before it was recorded
    old = tmp_path / "old.json"
    old.write_text(json.dumps(doc, indent=2))
    assert cio.read_calibration(old).calibration.pose_pairs_fingerprint is None
    code, out, err = predict(old, pairs, capsys)
    assert code == 0 and err == ""
    res = json.loads(out)
    assert res["reasons"]["bootstrap"].startswith(
        "the calibration records no fingerprint of its pose pairs"
    )
    assert res["reasons"]["bootstrap"].endswith(
        "the pairs were matched by the calibration's residuals alone"
    )
    assert res["bootstrap"]["error_deg"]["median"] < 0.1
    # the residuals alone still refuse the nearly identical recording
    code, _, err = predict(old, again, capsys)
    line = one_error_line(err, "predict")
    assert code == 2
    assert re.search(
        r"pose pairs: not those the calibration was made from: the same 25 samples and labels, "
        r"but the calibration's residuals on them differ from those it records in \d+ of 25 "
        r"samples, by up to \S+ mm / \S+° \(sample \d+: .* recorded; its own pairs agree within "
        r"1e-06 mm / 1e-06°\): another recording\? pass the pose-pair file the calibration was "
        r"made from$",
        line,
    ), line


def test_a_calibration_changed_after_calibrate_is_refused_with_its_own_pairs(
    recorded, tmp_path, capsys
):
    """A refined calibration (a targeting session's) or an edited file: bootstrapping the
    original pairs from its X would measure the change, not the uncertainty."""
    cal, pairs, _, _ = recorded
    doc = json.loads(cal.read_text())
    X = np.array(doc["T_tcp_tool"]) @ tf.pose_from_rotvec([0.0, 0.0, 0.01], [0.5, 0.0, 0.0])
    doc["T_tcp_tool"] = X.tolist()
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps(doc))
    code, _, err = predict(edited, pairs, capsys)
    line = one_error_line(err, "predict")
    assert code == 2 and "pose pairs: the calibration's own (the same fingerprint), but" in line
    assert line.endswith(
        "its T_tcp_tool or T_basedrf_base changed after calibrate (an edited file, an online "
        "refinement)? use the calibration file calibrate wrote"
    )


def test_bad_fingerprints_in_a_calibration_file_are_one_line(recorded, tmp_path):
    cal, _, _, _ = recorded
    doc = json.loads(cal.read_text())
    doc["pose_pairs_fingerprint"] = None
    ok = tmp_path / "null.json"
    ok.write_text(json.dumps(doc))
    assert cio.read_calibration(ok).calibration.pose_pairs_fingerprint is None
    for bad in ("md5:abc", "sha256:" + "G" * 64, 7):
        doc["pose_pairs_fingerprint"] = bad
        ok.write_text(json.dumps(doc))
        with pytest.raises(InputError, match=r"^\S+null\.json: pose_pairs_fingerprint: expected "):
            cio.read_calibration(ok)
    with pytest.raises(InputError, match="fingerprint: expected"):
        PoseSamples(np.eye(4), np.eye(4), np.eye(4), fingerprint="abc")


# ---------------------------------------------------------------------------------------------
# The fingerprint itself
# ---------------------------------------------------------------------------------------------


def _samples(n: int = 6, seed: int = 0) -> PoseSamples:
    rng = np.random.default_rng(seed)
    X = tf.pose_from_rotvec([0.1, -0.2, 0.3], [5.0, -10.0, 120.0])
    Y = tf.pose_from_rotvec([0.0, 0.4, 3.0], [200.0, -50.0, -30.0])
    B = tf.pose_from_rotvec(rng.uniform(-0.6, 0.6, (n, 3)), rng.uniform(-300, 300, (n, 3)))
    G = np.broadcast_to(tf.pose_from_rotvec([0.0, 0.0, 0.2], [1000.0, 0.0, 0.0]), (n, 4, 4))
    noise = tf.pose_from_rotvec(rng.normal(0, 0.002, (n, 3)), rng.normal(0, 0.3, (n, 3)))
    return PoseSamples(B, G @ Y @ B @ X @ noise, G)


def test_the_fingerprint_is_of_the_numbers_of_the_file(tmp_path):
    s = _samples()
    assert s.fingerprint is None  # built in code: no file, no fingerprint
    as_json = cio.read_pose_pairs(cio.write_pose_pairs(tmp_path / "p.json", s))
    as_matrix = cio.read_pose_pairs(
        cio.write_pose_pairs(tmp_path / "m.csv", s, csv_layout="matrix")
    )
    as_quat = cio.read_pose_pairs(cio.write_pose_pairs(tmp_path / "q.csv", s))
    # a JSON file and a matrix CSV hold the same numbers; a quaternion CSV other ones
    assert as_json.fingerprint == as_matrix.fingerprint != as_quat.fingerprint
    assert as_json.validated().fingerprint == as_json.fingerprint
    expected = cio.numbers_fingerprint(
        [(k, "matrix", np.asarray(getattr(s, k)).reshape(-1, 16)) for k in cio._SAMPLE_KEYS]
    )
    assert as_json.fingerprint == expected
    # -0 is 0; one number changed in its last bit is another fingerprint
    zeros = [("T_base_tcp", "matrix", np.zeros((1, 16)))]
    assert cio.numbers_fingerprint(zeros) == cio.numbers_fingerprint(
        [("T_base_tcp", "matrix", -np.zeros((1, 16)))]
    )
    B = np.array(s.T_base_tcp)
    B[3, 0, 3] = np.nextafter(B[3, 0, 3], np.inf)
    changed = PoseSamples(B, s.T_tracker_tool, s.T_tracker_basedrf)
    moved = cio.read_pose_pairs(cio.write_pose_pairs(tmp_path / "b.json", changed))
    assert moved.fingerprint != as_json.fingerprint
    # calibrate keeps it, the file records it
    cal = calibrate(as_json)
    assert cal.pose_pairs_fingerprint == as_json.fingerprint
    assert calibrate(s).pose_pairs_fingerprint is None
    back = cio.read_calibration(cio.write_calibration(tmp_path / "cal.json", cal)).calibration
    assert back.pose_pairs_fingerprint == as_json.fingerprint


def test_check_pose_pairs_in_the_library(tmp_path):
    s = _samples(8, 1)
    mine = cio.read_pose_pairs(cio.write_pose_pairs(tmp_path / "p.csv", s))
    cal = calibrate(mine)
    assert check_pose_pairs(cal, mine) == ""
    # samples built in code: matched by the residuals, with a note
    assert "not read from a file" in check_pose_pairs(cal, s)
    other = _samples(8, 2)
    with pytest.raises(InputError, match=r"^pose pairs: not those .* residuals on them differ"):
        check_pose_pairs(cal, other)
    relabelled = PoseSamples(s.T_base_tcp, s.T_tracker_tool, s.T_tracker_basedrf, tuple("abcdefgh"))
    with pytest.raises(
        InputError,
        match=r"got 8 samples with other labels \(sample 0 is 'a', the calibration's '0'\)$",
    ):
        check_pose_pairs(cal, relabelled)
