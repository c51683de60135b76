"""What the command line shows a person: bounded runs, refused options, readable output.

Issue 6 ("Nothing wrong passes silently"), parts 4 and 6: every run is bounded and checked
before any work, an option of another preset is refused, the console never shows raw tuples,
``None°`` or 15-digit floats, lines are not broken when the output is not a terminal, ``--json``
is JSON, ``trackloop`` alone lists the commands and every ``--help`` shows every default.
"""

from __future__ import annotations

import argparse
import json
import re

import pytest

from trackloop import __version__
from trackloop.cli import build_parser, main
from trackloop.studies.config import VARIATIONS

RAW_FLOAT = re.compile(r"\d\.\d{6,}")  # 0.7436217573649299, not 0.744


def run_cli(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def strict_json(text: str):
    """json.loads that fails on NaN / Infinity (not JSON, though Python writes them)."""

    def refuse(constant):
        raise AssertionError(f"{constant} in the JSON output")

    return json.loads(text, parse_constant=refuse)


def one_line_error(code: int, err: str) -> str:
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def no_work(monkeypatch):
    """Every entry point of long work raises: a test using this proves the refusal came first."""

    def started(*a, **k):
        raise AssertionError("the work started before the check")

    from trackloop.cli import simulate
    from trackloop.studies import bench, lab, lab_report, study

    for mod, name in (
        (lab_report, "run_and_write_lab"),
        (lab, "run_lab"),
        (study, "run_study"),
        (bench, "bench_engine"),
        (bench, "bench_twin"),
        (bench, "bench_lab"),
    ):
        monkeypatch.setattr(mod, name, started)

    class NoLoop:
        def __init__(self, *a, **k):
            started()

    monkeypatch.setattr(simulate, "TargetingLoop", NoLoop)


# --- 4. every run is bounded and visible ---------------------------------------------------


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (
            ["reproduce", "--preset", "lab", "--repetitions", "100000"],
            "--repetitions 100000: 30,800,000 twin trials (~4 h at ~2,000 trials/s); "
            "at most 1,000",
        ),
        (["reproduce", "--preset", "lab", "--frames", "1000000"], "; at most 10,000"),
        (["simulate", "--max-iterations", "100000"], "up to 100,000 moves (~"),
        (["bench", "--baseline-trials", "1000000"], "1,000,000 per-trial loop trials (~"),
        (["bench", "--repeat", "1000"], "102,184,000 trials (~"),
        (["bench", "--twin-repetitions", "5000"], "1,540,000 twin trials (~"),
        (["bench", "--twin-baseline-trials", "1000"], "; at most 308"),
        (["bench", "--lab-repetitions", "5000"], "; at most 1,000"),
        (["bench", "--calibration-samples", "200000"], "; at most 100,000"),
    ],
)
def test_caps_are_refused_before_any_work_with_the_size(args, expect, no_work, tmp_path, capsys):
    out = tmp_path / "out"
    code, _, err = run_cli([*args, "--out", str(out)] if args[0] == "reproduce" else args, capsys)
    line = one_line_error(code, err)
    option = next(a for a in args if a.startswith("--") and a != "--preset")
    assert expect in line and line.count(option) == 1
    assert not out.exists()


LAB_ONLY = [
    ("--repetitions", "5"),
    ("--frames", "3"),
    ("--calibration", "simulated"),
    ("--robot", "iiwa14"),
    ("--tracker", "polaris_vega"),
    ("--drf", "cross"),
    ("--errors", "ideal"),
]


@pytest.mark.parametrize("preset", ["simulation", "experiment"])
@pytest.mark.parametrize(("option", "value"), LAB_ONLY)
def test_an_option_of_another_preset_is_refused(preset, option, value, no_work, tmp_path, capsys):
    out = tmp_path / "out"
    code, _, err = run_cli(
        ["reproduce", "--preset", preset, option, value, "--out", str(out)], capsys
    )
    line = one_line_error(code, err)
    assert f"{option}: applies to the lab preset only, not {preset}" in line
    assert line.count(option) == 1 and not out.exists()


def test_config_is_refused_for_the_lab_preset(no_work, tmp_path, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text("{}")
    code, _, err = run_cli(["reproduce", "--preset", "lab", "--config", str(cfg)], capsys)
    assert "--config: applies to the simulation and experiment presets" in one_line_error(code, err)


def test_seed_and_a_config_seed_that_disagree_are_refused(no_work, tmp_path, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text('{"seed": 5}')
    args = ["reproduce", "--preset", "experiment", "--config", str(cfg), "--seed", "3"]
    code, _, err = run_cli([*args, "--out", str(tmp_path / "o")], capsys)
    assert "--seed 3:" in one_line_error(code, err) and "seed = 5" in err


@pytest.fixture(scope="module")
def lab_run(tmp_path_factory):
    """The smallest lab run with its extras (1 repetition), its console output captured."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("lab") / "report"
    err, std = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
        code = main(["reproduce", "--preset", "lab", "--repetitions", "1", "--out", str(out)])
    return code, std.getvalue(), err.getvalue(), out


def test_lab_extras_show_progress(lab_run):
    code, _, err, _ = lab_run
    assert code == 0
    for row in ("lab: 1 repetitions", "extra: 1 frame,", "extra: 10 frames", "extra: 100 frames",
                "extra: simulated calibration", "report: figures"):
        assert row in err, row


# --- 6. output a person reads --------------------------------------------------------------


def test_lab_summary_is_readable_and_unbroken_off_a_terminal(lab_run):
    code, out, err, _ = lab_run
    assert code == 0
    text = out + err
    assert not RAW_FLOAT.findall(text), RAW_FLOAT.findall(text)
    assert "None" not in text and "(0." not in text
    lines = err.splitlines()
    for var in VARIATIONS:  # each summary sentence is one line, however long
        (line,) = [x for x in lines if x.startswith(f"  {var} ")]
        assert "N_MAX median" in line and "iterations at N_MAX median" in line
    (acc,) = [x for x in lines if "technical accuracy" in x]
    assert re.search(r"accuracy: [\d.]+ / [\d.]+ / [\d.]+ mm, .* \(quartiles; paper", acc), acc
    assert not [x for x in lines if x.startswith(("N_MAX", "mm", "deg", "0."))]


def test_lab_summary_when_nothing_converged(monkeypatch, tmp_path, capsys):
    from trackloop.studies import lab_report

    def fake(cfg, out, *a, **k):
        none = {"nmax_deg": None, "iterations_at_nmax": {"median": None, "max": None},
                "over_repetitions": {"nmax_deg_quartiles": None}}
        return {
            "variations": {v: none for v in VARIATIONS},
            "technical_accuracy": {"median_mm_quartiles": None, "median_deg_quartiles": None},
            "engine_s": 0.1234567891234,
            "trials": 308,
        }

    monkeypatch.setattr(lab_report, "run_and_write_lab", fake)
    code, _, err = run_cli(["reproduce", "--preset", "lab", "--repetitions", "1",
                            "--no-alternatives", "--out", str(tmp_path / "o")], capsys)
    assert code == 0
    assert err.count("N_MAX: none converged") == 4 and "None" not in err
    assert "no measurement" in err and not RAW_FLOAT.findall(err)


@pytest.mark.filterwarnings("ignore::UserWarning")  # matplotlib: empty legends
def test_study_summary_when_nothing_converged(tmp_path, capsys):
    one = {"start": 0, "stop": 0, "step": 1}
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({
        "n_theta_deg": {"start": 30, "stop": 60, "step": 30},  # one move cannot do at 30 deg
        "b0_theta_deg": one, "b0_d_mm": one, "t_theta_deg": one, "t_d_mm": one,
        "rule": {"max_iterations": 1},
    }))
    code, _, err = run_cli(["reproduce", "--preset", "experiment", "--config", str(cfg),
                            "--no-alternatives", "--out", str(tmp_path / "o")], capsys)
    assert code == 0
    assert err.count("N_MAX: none converged") == 4 and "None" not in err


def test_simulate_json_is_json_when_the_tracker_loses_the_tool(monkeypatch, capsys):
    from trackloop.cli import simulate

    class Blind:
        def __init__(self, robot):
            pass

        def measure_tool(self):
            return None

    monkeypatch.setattr(simulate, "RigidTracker", Blind)
    code, out, _ = run_cli(["simulate", "--json"], capsys)
    res = strict_json(out)
    assert code == 0 and res["stop_reason"] == "no_measurement"
    assert res["final_mm"] is None and res["final_deg"] is None
    assert "lost the tool" in res["reasons"]["final_mm"]
    code, out, err = run_cli(["simulate"], capsys)
    assert code == 0 and "nan" not in (out + err).lower() and "lost the tool" in out


def test_simulate_refuses_values_that_overflow(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--t-trans-mm", "1e308", "--json"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--t-trans-mm: expected a length within" in err


def test_bench_json_has_no_nan(monkeypatch, capsys):
    from trackloop.studies import bench

    def engine(*a, **k):
        return {"trials": 1, "engine_s": 0.1, "baseline_trials": 1, "baseline_s": 0.0,
                "speedup": float("nan"), "engine_runs_s": [0.1]}

    monkeypatch.setattr(bench, "bench_engine", engine)
    code, out, _ = run_cli(["bench", "--json", "--twin-baseline-trials", "0",
                            "--lab-repetitions", "0", "--calibration-samples", "0",
                            "--wire-iterations", "0", "--crc-kb", "16", "--stream-seconds", "0"],
                           capsys)
    res = strict_json(out)
    assert code == 0 and res["speedup"] is None and "speedup" in res["reasons"]


def test_trackloop_alone_lists_the_commands(capsys):
    code, out, err = run_cli([], capsys)
    assert code == 0 and not err
    for command in ("simulate", "reproduce", "bench", "calibrate", "simulate-calibration"):
        assert re.search(rf"^\s+{command}\s", out, re.M), command


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"trackloop {__version__}"


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(action.choices)


@pytest.mark.parametrize("command", sorted(_subparsers(build_parser())))
def test_every_help_shows_every_default(command, capsys):
    sub = _subparsers(build_parser())[command]
    formatter = sub._get_formatter()
    for action in sub._actions:
        if not action.option_strings or action.help == argparse.SUPPRESS:
            continue
        if action.required or isinstance(action, argparse._HelpAction):
            continue
        text = formatter._expand_help(action)  # what --help prints for it
        assert "default" in text, f"{command} {action.option_strings[0]}: {text!r}"
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0 and "usage: trackloop" in capsys.readouterr().out


def test_simulate_table_has_no_raw_floats(capsys):
    code, out, err = run_cli(["simulate", "--calibration-error-deg", "60"], capsys)
    assert code == 0 and not RAW_FLOAT.findall(out + err)
    assert "more iterations" in out  # 101 rows: the middle ones are summarised
    assert max(len(x) for x in out.splitlines()) <= 80


def test_lab_help_lists_the_library_names():
    from trackloop.cli import reproduce
    from trackloop.models import kinematics, robot_twin, tracker

    assert set(reproduce.ROBOTS) == set(kinematics.ROBOTS)
    assert set(reproduce.TRACKERS) == set(tracker.TRACKERS)
    assert set(reproduce.DRFS) == set(tracker.DRF_SHAPES)
    assert set(reproduce.ERRORS) == set(robot_twin.ACCURACY_PRESETS)
