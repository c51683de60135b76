"""The second hostile round: nothing lost, nothing silently wrong. Each test is one way the
command line used to end in a traceback, a wrong exit code, a cut number or a silent wrong
answer: a whole number of 5,000 digits in a file, a full disk, a closed pipe, an ASCII
terminal, a length of 1e300 mm, an axis of 1e308, a host with a newline, a 100-character tool
name, a 40-column terminal."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from trackloop.cli import EXIT_PIPE, EXIT_WRITE, _args, build_parser, main

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "montecarlo"))
from mc_support import fast_mapping  # noqa: E402

BIG = "9" * 5000  # Python refuses to convert it: ValueError "Exceeds the limit (4300 digits)"
HUGE = "9" * 400  # converts, but no float holds it: OverflowError in every number check


def call(args: list[str]) -> int:
    """``main(args)``, with argparse's exit (a bad option's type) as its code."""
    try:
        return main(args)
    except SystemExit as exc:
        return int(exc.code or 0)


def one_line(err: str) -> str:
    text = err.strip()
    assert len(text.splitlines()) == 1 and "Traceback" not in text, err
    return text


def env(**extra: str) -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT / "src") + os.pathsep + e.get("PYTHONPATH", "")
    e.setdefault("TRACKLOOP_KERNELS", "numpy")  # fresh processes: no numba compile
    e.update(extra)
    return e


def run(args: list[str], timeout: float = 120.0, **kwargs: Any) -> subprocess.CompletedProcess[str]:
    """``python -m trackloop ARGS`` in a process of its own, bounded in time."""
    kwargs.setdefault("env", env())
    kwargs.setdefault("capture_output", True)
    return subprocess.run(
        [sys.executable, "-m", "trackloop", *args],
        text=True,
        timeout=timeout,
        check=False,
        **kwargs,
    )


# --- (a) a whole number no setting can hold ------------------------------------------------


def _config(path: Path, number: str) -> Path:
    if path.suffix == ".toml":
        path.write_text(f"[outer]\nkey = {number}\n", encoding="utf-8")
    else:
        path.write_text('{"outer": {\n  "key": ' + number + "}}", encoding="utf-8")
    return path


@pytest.mark.parametrize(
    "command",
    [
        ["study", "--out", "OUT"],
        ["reproduce", "--out", "OUT"],
        ["target"],
        ["virtual-lab"],
    ],
)
@pytest.mark.parametrize(("suffix", "number"), [(".json", BIG), (".toml", BIG), (".json", HUGE)])
def test_a_huge_whole_number_in_a_config_is_one_line_naming_file_key_and_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: list[str], suffix: str, number: str
) -> None:
    cfg = _config(tmp_path / f"cfg{suffix}", number)
    args = [a.replace("OUT", str(tmp_path / "out")) for a in command]
    assert call([args[0], "--config", str(cfg), *args[1:]]) == 2
    err = one_line(capsys.readouterr().err)
    assert f"{cfg}: outer.key: a whole number of {len(number):,} digits (line 2)" in err, err
    assert "expected at most 308 digits" in err
    assert not (tmp_path / "out").exists()


def test_a_huge_whole_number_in_a_pose_pair_or_calibration_file_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from trackloop.calibration import read_calibration, read_pose_pairs
    from trackloop.errors import InputError

    f = tmp_path / "pairs.json"
    f.write_text('{"format": "trackloop-pose-pairs",\n "version": ' + BIG + "}", encoding="utf-8")
    assert call(["calibrate", str(f), "--out", str(tmp_path / "cal.json")]) == 2
    err = one_line(capsys.readouterr().err)
    assert f"{f}: version: a whole number of 5,000 digits (line 2)" in err
    for read in (read_pose_pairs, read_calibration):
        with pytest.raises(InputError, match="version: a whole number of 5,000 digits"):
            read(f)


# --- (b) a write that fails ------------------------------------------------------------------


def _file_size_limit(limit: int) -> Any:
    def set_limit() -> None:  # in the child: Python ignores SIGXFSZ, so writes fail with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return set_limit


def test_a_study_under_a_file_size_limit_says_so_and_keeps_its_earlier_output(
    tmp_path: Path,
) -> None:
    cfg = tmp_path / "study.json"
    cfg.write_text(json.dumps(fast_mapping(chunk_size=20, trials=40)), encoding="utf-8")
    out = tmp_path / "out"
    base = ["study", "--config", str(cfg), "--out", str(out), "--workers", "1", "--no-progress"]
    assert run(base).returncode == 0
    before = {p: p.read_bytes() for p in [out / "summary.json", *(out / "chunks").iterdir()]}
    res = run([*base, "--trials", "400"], preexec_fn=_file_size_limit(2048))
    assert res.returncode == EXIT_WRITE == 7, res.stderr
    err = one_line(res.stderr)
    assert err.startswith(f"trackloop study: error: cannot write {out}")
    assert err.endswith(": File too large; the earlier output is kept whole")
    for p, data in before.items():
        assert p.read_bytes() == data  # nothing written over, nothing cut
    assert not [p for p in out.rglob("*.tmp")]


@pytest.mark.parametrize(
    "args",
    [
        ["reproduce", "--preset", "experiment", "--no-alternatives"],
        ["compare", "--preset", "simulation", "--quick", "--max-iterations", "30", "--seed", "3"],
    ],
    ids=["reproduce", "compare"],
)
def test_a_report_under_a_file_size_limit_is_one_line_exit_7(
    tmp_path: Path, args: list[str]
) -> None:
    res = run([*args, "--out", str(tmp_path / "out")], preexec_fn=_file_size_limit(20_000))
    assert res.returncode == EXIT_WRITE, res.stderr[-2000:]
    last = res.stderr.strip().splitlines()[-1]  # after the progress bars
    assert "Traceback" not in res.stderr
    assert last.startswith(f"trackloop {args[0]}: error: cannot write ")
    assert last.endswith("File too large; the earlier output is kept whole")


# --- (d) stdout closed by its reader ------------------------------------------------------


@pytest.mark.parametrize(
    "args",
    [
        ["simulate", "--json"],
        ["simulate"],
        ["predict", "--error-bound-deg", "5", "--samples", "16", "--json"],
        ["predict", "--error-bound-deg", "5", "--samples", "16"],
    ],
)
def test_a_closed_stdout_ends_the_command_quietly_with_141(args: list[str]) -> None:
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the first byte: `trackloop ... | true`
    try:
        res = subprocess.run(
            [sys.executable, "-m", "trackloop", *args],
            stdout=w,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
            env=env(),
            check=False,
        )
    finally:
        os.close(w)
    assert res.returncode == EXIT_PIPE == 141
    assert res.stderr == ""


# --- (e) a terminal that cannot show a character --------------------------------------------


ASCII_ENVS = [{"PYTHONIOENCODING": "ascii"}, {"LC_ALL": "C", "PYTHONUTF8": "0"}]


@pytest.mark.parametrize("extra", ASCII_ENVS, ids=["PYTHONIOENCODING", "LC_ALL=C"])
def test_predict_prints_on_an_ascii_terminal(extra: dict[str, str]) -> None:
    res = run(
        ["predict", "--error-bound-deg", "5", "--noise-mm", "0.1", "--samples", "16"],
        env=env(PYTHONIOENCODING="", **extra) if "LC_ALL" in extra else env(**extra),
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.isascii() and "at most 5 deg" in res.stdout and res.stderr == ""


def test_replay_prints_on_an_ascii_terminal(tmp_path: Path) -> None:
    from trackloop.sessionlog import SessionLog

    log = tmp_path / "s.jsonl"
    with SessionLog.create(log, config={"tol_mm": 0.8}, calibration={}) as s:
        s.iteration(moves=0, residual_mm=2.0, residual_deg=0.5, decision="move")
        s.event("supervisor", "step", "step of 5.2° refused: at most 5° — max_step_deg")
        s.end("safety_stop", 5, iterations=0, message="stopped: 0.5° over the cap ±0.1°")
    res = run(["replay", str(log), "--no-plot"], env=env(PYTHONIOENCODING="ascii"))
    assert res.returncode == 0, res.stderr
    assert res.stdout.isascii() and "Traceback" not in res.stderr
    assert "step of 5.2 deg refused: at most 5 deg - max_step_deg" in res.stdout
    assert "0.5 deg over the cap +/-0.1 deg" in res.stdout


def test_study_prints_on_an_ascii_terminal(tmp_path: Path) -> None:
    cfg = tmp_path / "study.json"
    cfg.write_text(json.dumps(fast_mapping(chunk_size=20, trials=40)), encoding="utf-8")
    res = run(
        ["study", "--config", str(cfg), "--out", str(tmp_path / "o"), "--workers", "1"],
        env=env(PYTHONIOENCODING="ascii"),
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.isascii() and "P(converged within k moves)" in res.stdout
    assert " deg" in res.stdout and "Traceback" not in res.stderr


def test_ascii_stand_ins() -> None:
    assert _args.ascii_text("0.05°, ±360 mm, σ 0.1, 3 × 2, …") == (
        "0.05 deg, +/-360 mm, sigma  0.1, 3 x 2, ..."
    )
    assert _args.ascii_text("⊕") == "?"


# --- (h) one cap for every length and angle -------------------------------------------------


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["predict", "--error-bound-deg", "5", "--offset-mm", "1e300"], "--offset-mm"),
        (["predict", "--error-bound-deg", "5", "--error-bound-mm", "1e300"], "--error-bound-mm"),
        (["predict", "--error-bound-deg", "5", "--error-bound-mm", "1e17"], "--error-bound-mm"),
        (["predict", "--error-bound-deg", "5", "--noise-mm", "1e300"], "--noise-mm"),
        (["predict", "--error-bound-deg", "5", "--tol-mm", "1e300"], "--tol-mm"),
        (["predict", "--error-bound-deg", "5", "--noise-deg", "1e300"], "--noise-deg"),
        (["simulate", "--tol-mm", "1e300"], "--tol-mm"),
    ],
)
def test_every_length_and_angle_option_has_the_one_cap(
    args: list[str], expect: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow warning either
        assert call(args) == 2
    err = one_line(capsys.readouterr().err)
    assert f"argument {expect}: expected" in err
    assert ("1,000,000 mm" in err) if expect != "--noise-deg" else ("360 degrees" in err)


def test_the_largest_length_still_runs(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["predict", "--error-bound-deg", "5", "--error-bound-mm", "1e6", "--offset-mm", "1e6"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert call([*args, "--samples", "16", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["inputs"]["initial_residual"]["translation_mm"] == 1e6


# --- (j) an axis whose length overflows -----------------------------------------------------


def test_an_axis_of_1e308_is_the_direction_it_names(capsys: pytest.CaptureFixture[str]) -> None:
    def simulate(axis: str) -> Any:
        assert call(["simulate", "--calibration-error-axis", axis, "--json"]) == 0
        return json.loads(capsys.readouterr().out)

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "overflow encountered" is an error here
        assert simulate("1e308,1e308,0") == simulate("1,1,0")
    assert call(["simulate", "--calibration-error-axis", "0,0,0"]) == 2
    assert "expected a non-zero vector x,y,z, got '0,0,0'" in one_line(capsys.readouterr().err)


def test_an_axis_of_1e308_in_a_config(tmp_path: Path) -> None:
    from trackloop.geometry.transforms import unit_vector
    from trackloop.montecarlo.distributions import FixedDirection, parse_direction
    from trackloop.studies.config import config_from_mapping, preset

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = parse_direction([1e308, 1e308, 0], "inputs.calibration_error.axis")
        assert isinstance(d, FixedDirection) and np.allclose(d.xyz, [2**-0.5, 2**-0.5, 0.0])
        c = config_from_mapping(preset("experiment"), {"n_axis": [1e308, 1e308, 0]}, "r.json")
        assert np.allclose(c.n_axis, [2**-0.5, 2**-0.5, 0.0])
        u = unit_vector(np.array([[1e308, -1e308, 0.0], [0.0, 0.0, 3.0]]))
        assert np.allclose(u, [[0.5**0.5, -(0.5**0.5), 0], [0, 0, 1]])


# --- (k) hosts, (l) device names ------------------------------------------------------------


@pytest.mark.parametrize("host", ["a\nb", "a b", "http://x", "", "tracker\x00"])
def test_tracker_check_refuses_a_host_that_is_not_one(
    host: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert call(["tracker-check", "--host", host, "--timeout", "0.1"]) == 2
    err = one_line(capsys.readouterr().err)
    assert "argument --host: expected a host name" in err and repr(host) in err


def test_tracker_check_tool_names_have_a_documented_cap(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from trackloop.cli.tracker_check import MAX_TOOL_CHARS

    assert call(["tracker-check", "--tool", "a" * 100, "--timeout", "0.1"]) == 2
    err = one_line(capsys.readouterr().err)
    assert f"at most {MAX_TOOL_CHARS} characters" in err and "got 100 characters" in err
    ok = build_parser().parse_args(["tracker-check", "--tool", "T" * MAX_TOOL_CHARS])
    assert ok.tool == "T" * MAX_TOOL_CHARS  # over 20: matched through the v2 metadata


# --- (m) a narrow terminal ------------------------------------------------------------------


def _table_cells(out: str) -> list[list[str]]:
    """The body rows of the first rich table in ``out``, each cell's folded lines joined."""
    rows: list[list[str]] = []
    body = False
    for line in out.splitlines():
        if line.startswith(("┡", "├")):
            body = True
            continue
        if line.startswith("└"):
            break
        if body and line.startswith("│"):
            cells = [c.strip() for c in line.split("│")[1:-1]]
            if cells[0] or not rows:
                rows.append(cells)
            else:
                rows[-1] = [a + b for a, b in zip(rows[-1], cells, strict=True)]
    return rows


def test_simulate_numbers_are_never_cut_at_40_columns(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from trackloop.cli import simulate

    args = ["simulate", "--max-iterations", "5", "--b0-trans-mm", "12345.678"]
    records = simulate.trial_from_args(build_parser().parse_args(args))[0].records
    monkeypatch.setenv("COLUMNS", "40")
    assert call(args) == 0
    out = capsys.readouterr().out
    assert "…" not in out
    rows = _table_cells(out)
    assert len(rows) == len(records) == 6
    for row, rec in zip(rows, records, strict=True):
        assert row[1] == _args.num(rec.residual_mm, ".4f")
        assert row[2] == _args.num(rec.residual_deg, ".5f")


@pytest.mark.parametrize("columns", ["40", "30"])
def test_predict_and_study_are_never_cut_on_a_narrow_terminal(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    columns: str,
) -> None:
    monkeypatch.setenv("COLUMNS", columns)
    assert call(["predict", "--error-bound-deg", "5", "--noise-mm", "0.1", "--samples", "16"]) == 0
    out = capsys.readouterr().out
    assert "…" not in out
    cfg = tmp_path / "study.json"
    cfg.write_text(json.dumps(fast_mapping(chunk_size=20, trials=40)), encoding="utf-8")
    assert (
        call(["study", "--config", str(cfg), "--out", str(tmp_path / "o"), "--workers", "1"]) == 0
    )
    out = capsys.readouterr().out
    assert "…" not in out
    summary = json.loads((tmp_path / "o" / "summary.json").read_text(encoding="utf-8"))
    rows = {r[0]: r for r in _table_cells(out)}
    shown = [r for r in summary["p_converged_within_k"] if str(r["k"]) in rows]
    assert shown
    for r in shown:
        _, p, interval, counts = (c.replace(" ", "") for c in rows[str(r["k"])])
        assert p == f"{r['p']:.4f}"
        assert interval == f"[{r['ci_low']:.4f},{r['ci_high']:.4f}]"
        assert counts == f"{r['successes']:,}/{r['n']:,}"


def test_huge_and_tiny_values_are_scientific() -> None:
    assert _args.num(3976144916313140.0, ".4f") == "3.9761e+15"
    assert _args.num(-2.5e-9, ".5f") == "-2.5000e-09"
    assert _args.num(123.456, ".4f") == "123.4560"
    assert _args.num(0.0, ".4f") == "0.0000"
    assert _args.num(1234567.0, ",.0f") == "1,234,567"  # a grouped spec is left as it is
