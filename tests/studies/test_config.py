"""Study configurations mean what they say (issue 6, part 5).

A partial nominal pose keeps the preset's other part; a file that is not UTF-8, a key given
twice, a boolean for a number, a fractional seed are refused with one line; every message reads
``FILE: key.path: what was expected, got what`` and names the key once; caps are checked before
any work, with the size asked for.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from trackloop.cli import main
from trackloop.errors import InputError
from trackloop.studies.config import (
    PoseSpec,
    StudyConfig,
    Sweep,
    config_from_mapping,
    load_config,
    preset,
)
from trackloop.studies.study import check_trial_count, run_study
from trackloop.targeting.stopping import StopRule

EXP = preset("experiment")


def refused(data, match=None) -> str:
    """The message of the InputError that ``data`` (a mapping) raises over the experiment
    preset, checked to be one line and to follow ``FILE: key.path: expected ..., got ...``."""
    with pytest.raises(InputError) as exc:
        config_from_mapping(EXP, data, "study.json")
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("study.json: "), msg
    if match is not None:
        assert match in msg, msg
    return msg


# --- (a) a partial nominal pose keeps the preset's other part ---------------------------------


def test_partial_nominal_pose_keeps_the_translation():
    cfg = config_from_mapping(EXP, {"t_nominal": {"rotvec_deg": [20, 0, 0]}})
    assert cfg.t_nominal == PoseSpec((20.0, 0.0, 0.0), (0.0, 0.0, 100.0))
    cfg = config_from_mapping(EXP, {"t_nominal": {"translation_mm": [0, 0, 50]}})
    assert cfg.t_nominal == PoseSpec((0.0, 0.0, 0.0), (0.0, 0.0, 50.0))
    rotated = EXP.with_(b0_nominal=PoseSpec((0.0, 10.0, 0.0), (1.0, 2.0, 3.0)))
    cfg = config_from_mapping(rotated, {"b0_nominal": {"translation_mm": [4, 5, 6]}})
    assert cfg.b0_nominal == PoseSpec((0.0, 10.0, 0.0), (4.0, 5.0, 6.0))


def test_partial_nominal_pose_gives_the_same_study():
    small = {
        "n_theta_deg": {"start": 40, "stop": 60, "step": 10},
        "b0_theta_deg": {"start": 0, "stop": 0, "step": 1},
        "b0_d_mm": {"start": 0, "stop": 0, "step": 1},
        "t_theta_deg": {"start": 0, "stop": 0, "step": 1},
        "t_d_mm": {"start": 0, "stop": 30, "step": 30},
    }
    part = config_from_mapping(EXP, {**small, "t_nominal": {"rotvec_deg": [20, 0, 0]}})
    full = config_from_mapping(
        EXP, {**small, "t_nominal": {"rotvec_deg": [20, 0, 0], "translation_mm": [0, 0, 100]}}
    )
    assert part == full
    a, b = run_study(part), run_study(full)
    assert {v: m.nmax_deg for v, m in a.metrics.items()} == {
        v: m.nmax_deg for v, m in b.metrics.items()
    }
    assert a.metrics["T_d"].nmax_deg == 50.0


def test_partial_rule_keeps_the_other_thresholds():
    cfg = config_from_mapping(EXP, {"rule": {"max_iterations": 200}})
    assert cfg.rule == StopRule(0.8, 0.05, 200, 10.0)


# --- (b) a file that is not UTF-8, (c) duplicate keys -------------------------------------------


def test_a_file_that_is_not_utf8_is_one_line(tmp_path, capsys):
    f = tmp_path / "study.json"
    f.write_bytes(b'{"side": "left\xff"}')
    with pytest.raises(InputError, match=r"study\.json: expected UTF-8 text, got byte 0xff"):
        load_config(f, EXP)
    code = main(
        ["reproduce", "--preset", "experiment", "--config", str(f), "--out", str(tmp_path / "o")]
    )
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_utf8_with_a_byte_order_mark_is_read(tmp_path):
    f = tmp_path / "study.json"
    f.write_bytes('\ufeff{"side": "left"}'.encode())
    assert load_config(f, EXP).side == "left"


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('{"seed": 1, "seed": 2}', "seed"),
        ('{"rule": {"tol_mm": 1, "tol_mm": 2}}', "rule.tol_mm"),
        (
            '{"t_nominal": {"rotvec_deg": [1, 0, 0], "rotvec_deg": [2, 0, 0]}}',
            "t_nominal.rotvec_deg",
        ),
    ],
)
def test_a_key_given_twice_is_refused(tmp_path, text, key):
    f = tmp_path / "study.json"
    f.write_text(text)
    with pytest.raises(InputError) as exc:
        load_config(f, EXP)
    assert str(exc.value) == f"{f}: {key}: given twice, expected each key once"


def test_toml_refuses_a_key_given_twice(tmp_path):
    f = tmp_path / "study.toml"
    f.write_text("seed = 1\nseed = 2\n")
    with pytest.raises(InputError, match="not valid TOML"):
        load_config(f, EXP)


# --- (d) every message names the key once ------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "expect"),
    [
        (
            {"b0_nominal": {"rotvec_deg": [1, 2]}},
            "study.json: b0_nominal.rotvec_deg: expected three finite numbers [x, y, z], "
            "got [1, 2]",
        ),
        ({"rule": {"tol_mm": -1}}, "study.json: rule.tol_mm: expected a positive number, got -1"),
        (
            {"rule": {"tol_deg": 200}},
            "study.json: rule.tol_deg: expected a number in (0, 180), got 200",
        ),
        (
            {"rule": {"divergence_factor": 1}},
            "study.json: rule.divergence_factor: expected a number above 1, got 1",
        ),
        (
            {"n_theta_deg": {"start": 0, "stop": 60, "step": -1}},
            "study.json: n_theta_deg.step: expected a positive number, got -1",
        ),
        (
            {"b0_d_mm": {"start": 10, "stop": 0, "step": 1}},
            "study.json: b0_d_mm.stop: expected a number >= start (10), got 0",
        ),
        (
            {"n_axis": [0, 0, 0]},
            "study.json: n_axis: expected a non-zero vector [x, y, z], got [0, 0, 0]",
        ),
        (
            {"rule": {"tol": 1}},
            "study.json: rule: unknown key 'tol', expected one of tol_mm, "
            "tol_deg, max_iterations, divergence_factor, divergence_lever_mm",
        ),
        (
            {"t_nominal": 5},
            "study.json: t_nominal: expected a table/object with keys rotvec_deg, translation_mm, "
            "got 5",
        ),
        ({"side": "up"}, "study.json: side: expected 'right' or 'left', got 'up'"),
        ({"gain": 3}, "study.json: gain: expected a number in (0, 2), got 3"),
    ],
)
def test_messages_name_the_key_once(data, expect):
    msg = refused(data)
    assert msg == expect
    key = expect.split(": ")[1].split(".")[0]
    assert msg.count(key) == 1


# --- (e) booleans are not numbers, seeds are whole numbers >= 0 --------------------------------


@pytest.mark.parametrize(
    ("data", "expect"),
    [
        ({"gain": True}, "gain: expected a number, got True"),
        ({"b0_dir": [True, 0, 0]}, "b0_dir: expected three finite numbers"),
        (
            {"n_theta_deg": {"start": True, "stop": 60, "step": 1}},
            "n_theta_deg.start: expected a number, got True",
        ),
        ({"rule": {"tol_mm": True}}, "rule.tol_mm: expected a number, got True"),
        ({"rule": {"max_iterations": True}}, "rule.max_iterations: expected a whole number"),
        ({"seed": 1.0}, "seed: expected a whole number, got 1.0"),
        ({"seed": -1}, "seed: expected a whole number >= 0, got -1"),
        ({"seed": True}, "seed: expected a whole number, got True"),
        ({"seed": "1"}, "seed: expected a whole number, got '1'"),
        ({"preset": ""}, "preset: expected a label"),
        (
            {"t_nominal": {"translation_mm": [0, 0, "100"]}},
            "t_nominal.translation_mm: expected three finite numbers",
        ),
    ],
)
def test_values_of_the_wrong_kind_are_refused(data, expect):
    refused(data, expect)


def test_dataclasses_validate_every_value():
    with pytest.raises(InputError, match="step: expected a positive number"):
        Sweep(0, 1, 0)
    with pytest.raises(InputError, match="start: expected a number, got '0'"):
        Sweep("0", 1, 1)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="step: expected a step giving at most"):
        Sweep(0, 1e308, 1e-308)
    with pytest.raises(InputError, match="rotvec_deg: expected a rotation of at most 360"):
        PoseSpec((400.0, 0.0, 0.0))
    with pytest.raises(InputError, match="translation_mm: expected three finite numbers"):
        PoseSpec(translation_mm=(0.0, float("nan"), 0.0))
    with pytest.raises(InputError, match="gain: expected a number, got True"):
        StudyConfig(gain=True)
    with pytest.raises(InputError, match=r"seed: expected a whole number, got 1\.5"):
        StudyConfig(seed=1.5)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="rule: expected a StopRule"):
        StudyConfig(rule="strict")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="n_theta_deg: expected a Sweep"):
        StudyConfig(n_theta_deg=(0, 60, 1))  # type: ignore[arg-type]
    with pytest.raises(InputError, match=r"b0_d_mm\.stop: expected a number within"):
        StudyConfig(b0_d_mm=Sweep(0, 1e7, 1e6))
    # numpy numbers are numbers
    cfg = StudyConfig(seed=np.int64(3), gain=np.float32(0.5))  # type: ignore[arg-type]
    assert cfg.seed == 3 and type(cfg.seed) is int and cfg.gain == 0.5


# --- caps: before any work, with the size ------------------------------------------------------


def test_a_huge_sweep_is_refused_without_building_it():
    t0 = time.perf_counter()
    msg = refused({"n_theta_deg": {"start": 0, "stop": 60, "step": 1e-12}})
    assert "n_theta_deg.step: expected a step giving at most 10,000,000 values" in msg
    assert "60,000,000,000,001 values" in msg and time.perf_counter() - t0 < 1.0


def test_a_study_over_the_cap_says_how_large_it_is():
    cfg = config_from_mapping(EXP, {"n_theta_deg": {"start": 0, "stop": 60, "step": 1e-5}})
    with pytest.raises(InputError) as exc:
        check_trial_count(cfg, "study.json: sweeps")
    msg = str(exc.value)
    assert msg.startswith("study.json: sweeps: 264,000,044 trials (~")
    assert "trials/s" in msg and "at most 50,000,000" in msg


def test_max_iterations_over_the_cap_says_how_much_work(tmp_path):
    msg = refused({"rule": {"max_iterations": 100_000}})
    assert msg.startswith("study.json: rule.max_iterations: expected at most 10,000, got 100,000")
    assert "30,800,000 over 308 trials" in msg


def test_config_file_round_trip(tmp_path):
    """Every setting written by summary.json's ``config`` reads back as the same config."""
    cfg = config_from_mapping(EXP, {"side": "left", "rule": {"max_iterations": 20}})
    d = cfg.to_dict()
    f = tmp_path / "again.json"
    f.write_text(json.dumps({k: v for k, v in d.items()}))
    assert load_config(f, EXP) == cfg


@pytest.mark.parametrize(
    ("kwargs", "expect"),
    [
        ({"repetitions": True}, "repetitions: expected a whole number, got True"),
        ({"repetitions": 0}, "repetitions: expected a whole number >= 1, got 0"),
        (
            {"repetitions": 100_000},
            "repetitions: expected at most 1,000, got 100,000 (30,800,000 twin trials (~4 h",
        ),
        ({"frames": 2.0}, "frames: expected a whole number, got 2.0"),
        ({"frames": 1_000_000}, "frames: expected at most 10,000 frames per measurement"),
        ({"seed": -1}, "seed: expected a whole number >= 0, got -1"),
        ({"calibration_spread_deg": 0}, "calibration_spread_deg: expected a number in (0, 180)"),
        ({"errors": None}, "errors: expected one of"),
    ],
)
def test_lab_config_validates_every_value_with_its_caps(kwargs, expect):
    from trackloop.studies.lab import LabConfig

    with pytest.raises(InputError) as exc:
        LabConfig(**kwargs)
    assert str(exc.value).startswith(expect), str(exc.value)
