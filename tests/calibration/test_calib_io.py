"""Pose-pair files (CSV, JSON) and calibration files: round trips, bad files, atomic writes."""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import trackloop
from trackloop.calibration import Method, PoseSamples, calibrate
from trackloop.calibration import io as cio
from trackloop.errors import InputError, NotRigidError, OutputError
from trackloop.geometry import transforms as tf


def _samples(n: int = 6, seed: int = 0, labels: tuple[str, ...] = ()) -> PoseSamples:
    rng = np.random.default_rng(seed)

    def poses():
        return tf.pose_from_rotvec(
            Rotation.random(n, random_state=rng).as_rotvec(), rng.uniform(-900.0, 900.0, (n, 3))
        )

    return PoseSamples(poses(), poses(), poses(), labels)


def _calibration_samples(seed: int = 1) -> PoseSamples:
    rng = np.random.default_rng(seed)
    X = tf.pose_from_rotvec([0.1, -0.2, 0.3], [5.0, -10.0, 120.0])
    Y = tf.pose_from_rotvec([0.0, 0.4, 3.0], [200.0, -50.0, -30.0])
    B = tf.pose_from_rotvec(rng.uniform(-0.6, 0.6, (8, 3)), rng.uniform(-300, 300, (8, 3)))
    G = tf.pose_from_rotvec(rng.uniform(-1, 1, (8, 3)), rng.uniform(-900, 900, (8, 3)))
    M = G @ Y @ B @ X @ tf.pose_from_rotvec(rng.normal(0, 1e-3, (8, 3)), rng.normal(0, 0.1, (8, 3)))
    return PoseSamples(B, M, G, tuple(f"p{j:02d}" for j in range(8)))


# ---------------------------------------------------------------------------------------------
# Round trips
# ---------------------------------------------------------------------------------------------

FIELDS = ("T_base_tcp", "T_tracker_tool", "T_tracker_basedrf")


def test_csv_quaternion_round_trip(tmp_path):
    s = _samples(labels=("a", "b", "c,d", "e", "f", "g"))
    path = cio.write_pose_pairs(tmp_path / "pairs.csv", s)
    back = cio.read_pose_pairs(path)
    assert back.labels == s.labels
    for name in FIELDS:
        np.testing.assert_allclose(getattr(back, name), getattr(s, name), rtol=0, atol=1e-12)


def test_csv_matrix_and_json_round_trips_are_exact(tmp_path):
    s = _samples(labels=("a", "[3,4]", "x, y", "ü", "5", ""))
    for path in (
        cio.write_pose_pairs(tmp_path / "pairs.csv", s, csv_layout="matrix"),
        cio.write_pose_pairs(tmp_path / "pairs.json", s),
    ):
        back = cio.read_pose_pairs(path)
        for name in FIELDS:  # shortest round-trip floats: bit for bit
            np.testing.assert_array_equal(getattr(back, name), getattr(s, name))
        assert back.labels == s.labels


def test_written_csv_has_the_documented_header(tmp_path):
    path = cio.write_pose_pairs(tmp_path / "p.csv", _samples(n=3))
    first, header = path.read_text().splitlines()[:2]
    assert first.startswith("# trackloop-pose-pairs version 1; units mm; quaternions scalar first")
    expected = ["sample"] + [
        f"{p}_{s}"
        for p in ("tcp", "tool", "basedrf")
        for s in ("x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz")
    ]
    assert header.split(",") == expected


def test_written_json_has_the_documented_layout(tmp_path):
    path = cio.write_pose_pairs(tmp_path / "p.json", _samples(n=3))
    doc = json.loads(path.read_text())
    assert (doc["format"], doc["version"], doc["units"]) == ("trackloop-pose-pairs", 1, "mm")
    assert set(doc["samples"][0]) == {"label", *FIELDS}
    assert np.asarray(doc["samples"][0]["T_base_tcp"]).shape == (4, 4)


def test_hand_written_csv_mixed_layouts_comments_and_extra_columns(tmp_path):
    R = tf.rotation_about_axis([0, 0, 1], math.radians(90.0))
    T = tf.make_pose(R, [1.0, 2.0, 3.0])
    m = ", ".join(f"{v:.6f}" for v in T.ravel())
    path = tmp_path / "hand.csv"
    matrix_cols = ", ".join(f"tcp_m{r}{c}" for r in range(4) for c in range(4))

    def quat_cols(p: str) -> str:
        return ", ".join(f"{p}_{s}" for s in cio.QUATERNION_SUFFIXES)

    q = f"1, 2, 3, {math.cos(math.pi / 4):.6f}, 0, 0, {math.sin(math.pi / 4):.6f}"
    path.write_text(
        "# recorded on the bench\n"
        f"sample, time_s, {matrix_cols}, {quat_cols('tool')}, {quat_cols('basedrf')}\n"
        "\n"
        f"first, 0.0, {m}, {q}, 0, 0, 0, 1, 0, 0, 0\n"
        "# a comment between rows\n"
        f"second, 3.1, {m}, {q}, 0, 0, 0, -1, 0, 0, 0\n"
    )
    s = cio.read_pose_pairs(path)
    assert s.n == 2 and s.labels == ("first", "second")
    np.testing.assert_allclose(s.T_base_tcp[0], T, atol=1e-6)
    np.testing.assert_allclose(s.T_tracker_tool[1], T, atol=1e-6)
    np.testing.assert_allclose(s.T_tracker_basedrf[1], np.eye(4), atol=1e-15)  # q and -q
    assert tf.rigidity_error(s.T_base_tcp).max() < 1e-15  # re-orthonormalised


def test_format_override(tmp_path):
    path = cio.write_pose_pairs(tmp_path / "pairs.txt", _samples(n=3), format="json")
    assert cio.read_pose_pairs(path, format="json").n == 3


# ---------------------------------------------------------------------------------------------
# Bad pose-pair files
# ---------------------------------------------------------------------------------------------


def _csv_text(tmp_path: Path) -> list[str]:
    path = cio.write_pose_pairs(tmp_path / "good.csv", _samples(n=3, labels=("a", "b", "c")))
    return path.read_text().splitlines()


def _replace_field(lines: list[str], line_no: int, column: str, value: str) -> list[str]:
    header = lines[1].split(",")
    fields = lines[line_no - 1].split(",")
    fields[header.index(column)] = value
    return [*lines[: line_no - 1], ",".join(fields), *lines[line_no:]]


CSV_CASES = {
    "missing column": (
        lambda L: [L[0], L[1].replace(",tool_qz", ",tool_qzz"), *L[2:]],
        r"line 2 \(header\): missing column\(s\) tool_qz of T_tracker_tool: expected tool_x_mm",
    ),
    "NaN": (
        lambda L: _replace_field(L, 4, "tcp_y_mm", "nan"),
        r"line 4 \(sample 'b'\), column tcp_y_mm: expected a finite number, got 'nan'",
    ),
    "not a number": (
        lambda L: _replace_field(L, 3, "basedrf_qx", "abc"),
        r"line 3 \(sample 'a'\), column basedrf_qx: expected a number, got 'abc'",
    ),
    "empty field": (
        lambda L: _replace_field(L, 5, "tool_z_mm", ""),
        r"line 5 \(sample 'c'\), column tool_z_mm: expected a number, got an empty field",
    ),
    "short row": (
        lambda L: [*L[:2], L[2].rsplit(",", 1)[0], *L[3:]],
        r"line 3: expected 22 fields \(as in the header\), got 21",
    ),
    "non-unit quaternion": (
        lambda L: _replace_field(L, 4, "tool_qw", "3.0"),
        r"line 4 \(sample 'b'\): T_tracker_tool: expected a unit quaternion in tool_qw, tool_qx,"
        r" tool_qy, tool_qz \(scalar first\), its norm is",
    ),
    "duplicate column": (
        lambda L: [L[0], L[1].replace("sample", "tcp_qw"), *L[2:]],
        r"line 2: duplicate column\(s\) tcp_qw",
    ),
    "header only": (lambda L: L[:2], r"no samples \(a header but no data rows\)"),
    "empty": (lambda L: ["# nothing here"], r"empty file; expected a header line"),
}


@pytest.mark.parametrize("case", list(CSV_CASES))
def test_bad_csv_gives_input_error_naming_file_line_and_field(case, tmp_path):
    edit, message = CSV_CASES[case]
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(edit(_csv_text(tmp_path))) + "\n")
    with pytest.raises(InputError, match=re.escape(str(path)) + ".*" + message):
        cio.read_pose_pairs(path)


def test_non_rigid_matrix_in_csv(tmp_path):
    s = _samples(n=3, labels=("a", "b", "c"))
    path = cio.write_pose_pairs(tmp_path / "m.csv", s, csv_layout="matrix")
    lines = path.read_text().splitlines()
    value = float(_field(lines, 4, "basedrf_m11"))
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(_replace_field(lines, 4, "basedrf_m11", repr(value * 1.01))) + "\n")
    with pytest.raises(
        NotRigidError,
        match=re.escape(str(bad)) + r", line 4 \(sample 'b'\): "
        r"T_tracker_basedrf \(basedrf_m00 \.\.\. basedrf_m33\): expected a rigid",
    ):
        cio.read_pose_pairs(bad)


def _field(lines: list[str], line_no: int, column: str) -> str:
    return lines[line_no - 1].split(",")[lines[1].split(",").index(column)]


def _json_doc() -> dict:
    s = _samples(n=3)
    return {
        "format": "trackloop-pose-pairs",
        "version": 1,
        "units": "mm",
        "samples": [{k: getattr(s, k)[j].tolist() for k in FIELDS} for j in range(3)],
    }


def _edit(doc: dict, fn) -> dict:
    fn(doc)
    return doc


JSON_CASES = {
    "wrong format": (
        lambda d: d.update(format="trackloop-calibration"),
        r'expected "format": "trackloop-pose-pairs", got \'trackloop-calibration\' '
        r"\(this is a trackloop-calibration file\)",
    ),
    "no format": (
        lambda d: d.pop("format"),
        r'expected "format": "trackloop-pose-pairs", got nothing',
    ),
    "version": (lambda d: d.update(version=2), r"unsupported version 2 .*reads version 1"),
    "units": (lambda d: d.update(units="m"), r'units: expected "mm", got \'m\''),
    "samples not a list": (lambda d: d.update(samples={}), r"samples: expected a list of samples"),
    "no samples": (lambda d: d.update(samples=[]), r'no samples \("samples" is empty\)'),
    "missing key": (
        lambda d: d["samples"][1].pop("T_tracker_tool"),
        r"samples\[1\] \(label '1'\): missing T_tracker_tool",
    ),
    "unknown key": (
        lambda d: d["samples"][0].update(T_tcp_base=d["samples"][0]["T_base_tcp"]),
        r"samples\[0\]: unknown key\(s\) T_tcp_base; expected T_base_tcp",
    ),
    "wrong shape": (
        lambda d: d["samples"][2].update(T_base_tcp=d["samples"][2]["T_base_tcp"][:3]),
        r"samples\[2\]: T_base_tcp: expected a 4x4 array \(4 rows of 4 numbers\), "
        r"got shape \(3, 4\)",
    ),
    "string entry": (
        lambda d: d["samples"][0]["T_tracker_basedrf"][1].__setitem__(2, "0.5"),
        r"samples\[0\]: T_tracker_basedrf: expected numbers, got '0.5' at \[1\]\[2\]",
    ),
    "null entry": (
        lambda d: d["samples"][0]["T_base_tcp"][0].__setitem__(0, None),
        r"samples\[0\]: T_base_tcp: expected numbers, got None at \[0\]\[0\]",
    ),
    "NaN": (
        lambda d: d["samples"][1]["T_tracker_tool"][0].__setitem__(3, math.nan),
        r"samples\[1\]: T_tracker_tool: expected finite numbers, got nan at \[0\]\[3\]",
    ),
    "non-rigid": (
        lambda d: d["samples"][1]["T_tracker_tool"][3].__setitem__(3, 2.0),
        r"samples\[1\]: T_tracker_tool: expected a rigid transform",
    ),
}


@pytest.mark.parametrize("case", list(JSON_CASES))
def test_bad_json_gives_input_error_naming_file_sample_and_field(case, tmp_path):
    edit, message = JSON_CASES[case]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_edit(_json_doc(), edit)))  # NaN is written as NaN
    with pytest.raises(InputError, match=re.escape(str(path)) + ".*" + message):
        cio.read_pose_pairs(path)


def test_invalid_json_names_line_and_column(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"format": "trackloop-pose-pairs",\n "version": 1 "units": "mm"}')
    with pytest.raises(
        InputError,
        match=r"broken\.json: not valid JSON \(Expecting ',' delimiter "
        r"at line 2, column 15\)",
    ):
        cio.read_pose_pairs(path)


def test_unknown_extension_and_missing_file(tmp_path):
    with pytest.raises(InputError, match=r"pairs\.txt: unknown pose-pair file format '\.txt'"):
        cio.read_pose_pairs(tmp_path / "pairs.txt")
    with pytest.raises(InputError, match=r"nope\.csv: no such file"):
        cio.read_pose_pairs(tmp_path / "nope.csv")
    with pytest.raises(InputError, match="format: expected 'csv' or 'json'"):
        cio.read_pose_pairs(tmp_path / "x.csv", format="xml")
    binary = tmp_path / "bin.csv"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(InputError, match=r"bin\.csv: not a UTF-8 text file"):
        cio.read_pose_pairs(binary)


# ---------------------------------------------------------------------------------------------
# Calibration files
# ---------------------------------------------------------------------------------------------


def test_calibration_round_trip(tmp_path):
    cal = calibrate(_calibration_samples(), Method.PARK)
    path = cio.write_calibration(tmp_path / "cal.json", cal, source=tmp_path / "pairs.csv")
    doc = json.loads(path.read_text())
    assert doc["format"] == "trackloop-calibration" and doc["version"] == 1
    assert doc["trackloop_version"] == trackloop.__version__
    assert doc["source"] == str(tmp_path / "pairs.csv")
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", doc["created"])
    assert set(doc["residuals"]["translation_mm"]) == {"rms", "median", "max", "per_sample"}
    back = cio.read_calibration(path)
    assert back.source == str(tmp_path / "pairs.csv") and back.created == doc["created"]
    c = back.calibration
    np.testing.assert_array_equal(c.T_tcp_tool, cal.T_tcp_tool)
    np.testing.assert_array_equal(c.T_basedrf_base, cal.T_basedrf_base)
    for name in (
        "method",
        "refined",
        "n_samples",
        "sample_labels",
        "residual_mm",
        "residual_deg",
        "closed_form_rms_mm",
        "closed_form_rms_deg",
        "warnings",
        "diversity",
        "rotation_weight_mm_per_rad",
        "loss",
        "loss_scale_mm",
    ):
        assert getattr(c, name) == getattr(cal, name), name


def test_calibration_file_is_readable_json_with_one_line_matrix_rows(tmp_path):
    cal = calibrate(_calibration_samples())
    text = cio.write_calibration(tmp_path / "cal.json", cal, created="2024-01-02T03:04:05+00:00")
    lines = text.read_text().splitlines()
    i = lines.index('  "T_tcp_tool": [')
    row = lines[i + 1].strip().rstrip(",")
    assert row.startswith("[") and row.endswith("]") and row.count(",") == 3


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("T_basedrf_base"), r"missing T_basedrf_base"),
        (lambda d: d.update(T_basedrf_base=None), r"T_basedrf_base: expected a 4x4 array .*null"),
        (lambda d: d.pop("n_samples"), r"missing n_samples"),
        (lambda d: d["residuals"].pop("rotation_deg"), r"missing residuals\.rotation_deg"),
        (lambda d: d.update(method="magic"), r"method: expected one of shah, li"),
        (lambda d: d.update(refined="yes"), r"refined: expected true or false, got 'yes'"),
        (
            lambda d: d["residuals"]["translation_mm"].update(per_sample=[1.0]),
            r"residuals\.translation_mm\.per_sample: expected a list of 8 finite numbers",
        ),
        (
            lambda d: d.update(format="trackloop-pose-pairs"),
            r'expected "format": "trackloop-calibration", got \'trackloop-pose-pairs\'',
        ),
        (lambda d: d["T_tcp_tool"][0].__setitem__(0, 5.0), r"T_tcp_tool: expected a rigid"),
    ],
)
def test_bad_calibration_file(edit, message, tmp_path):
    path = cio.write_calibration(tmp_path / "cal.json", calibrate(_calibration_samples()))
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=re.escape(str(path)) + ".*" + message):
        cio.read_calibration(path)


# ---------------------------------------------------------------------------------------------
# Atomic writes
# ---------------------------------------------------------------------------------------------


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "cal.json"
    path.write_text("old content")

    def failing_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OutputError, match=r"cal\.json: cannot write \(No space left on device\)"):
        cio.write_calibration(path, calibrate(_calibration_samples()))
    assert path.read_text() == "old content"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json"]


def test_interrupted_write_cleans_up(tmp_path, monkeypatch):
    path = tmp_path / "pairs.csv"

    def interrupted(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupted)
    with pytest.raises(KeyboardInterrupt):
        cio.write_pose_pairs(path, _samples(n=3))
    assert list(tmp_path.iterdir()) == []


def test_write_into_missing_folder(tmp_path):
    with pytest.raises(InputError, match=r"cannot write \(No such file or directory\)"):
        cio.write_pose_pairs(tmp_path / "no" / "pairs.csv", _samples(n=3))


def test_write_keeps_permissions_of_existing_file(tmp_path):
    path = tmp_path / "pairs.json"
    path.write_text("{}")
    path.chmod(0o640)
    cio.write_pose_pairs(path, _samples(n=3))
    assert path.stat().st_mode & 0o777 == 0o640
    fresh = cio.write_pose_pairs(tmp_path / "fresh.json", _samples(n=3))
    assert fresh.stat().st_mode & 0o777 == 0o644
