"""The study config: every mistake is one line naming the file and the key path."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
from mc_support import LAB, ROOT, lab_mapping, write_json

from trackloop.cli import main
from trackloop.errors import InputError
from trackloop.montecarlo import config_from_mapping, load_config
from trackloop.montecarlo.distributions import Fixed, Grid, Normal, RandomDirection, Uniform
from trackloop.montecarlo.strategy import names as strategy_names


def _with(path: str, value: Any) -> dict[str, Any]:
    """:data:`LAB` with the value at dotted ``path`` replaced (tables created as needed)."""
    m = copy.deepcopy(LAB)
    node = m
    parts = path.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return m


BAD = [
    (
        "inputs.calibration_error.angle_deg",
        {"dist": "uniform", "low": "x", "high": 2},
        'inputs.calibration_error.angle_deg.low: expected a number in [0, 360], got "x"',
    ),
    (
        "inputs.calibration_error.angle_deg",
        {"dist": "uniform", "low": -1, "high": 2},
        "inputs.calibration_error.angle_deg.low: expected a number in [0, 360], got -1",
    ),
    (
        "inputs.calibration_error.angle_deg",
        {"dist": "uniform", "low": 3, "high": 2},
        "inputs.calibration_error.angle_deg.high: expected a number ≥ low (3), got 2",
    ),
    (
        "inputs.calibration_error.angle_deg",
        {"dist": "gauss", "mean": 1},
        "inputs.calibration_error.angle_deg.dist: expected one of fixed, uniform, normal, grid, "
        'choice, got "gauss"',
    ),
    (
        "inputs.calibration_error.angle_deg",
        {"dist": "normal", "mean": 1, "sd": 0.5, "spread": 2},
        "inputs.calibration_error.angle_deg.spread: unknown key, expected one of dist, mean, sd, "
        "low, high, round_to",
    ),
    (
        "inputs.calibration_error.angle_deg",
        {"dist": "normal", "mean": -100, "sd": 1},
        "inputs.calibration_error.angle_deg: the normal of mean -100 and sd 1 has almost no mass "
        "in [0, 360] (the input's range): move the mean or widen it",
    ),
    (
        "inputs.calibration_error.translation_mm",
        "big",
        "inputs.calibration_error.translation_mm: expected a number in [0, 1,000,000] or a table "
        '{dist = ...} (fixed, uniform, normal, grid, choice), got "big"',
    ),
    (
        "inputs.frames",
        {"dist": "normal", "mean": 10, "sd": 1},
        "inputs.frames.dist: expected fixed, uniform, grid or choice for a whole number, got "
        '"normal"',
    ),
    ("inputs.frames", 0, "inputs.frames: expected a whole number in [1, 10,000], got 0"),
    (
        "inputs.frames",
        2.5,
        "inputs.frames: expected a whole number in [1, 10,000] or a table "
        "{dist = ...} (fixed, uniform, normal, grid, choice), got 2.5",
    ),
    (
        "inputs.tracker_noise_scale",
        {"dist": "uniform", "low": 0.5, "high": 2},
        "inputs.tracker_noise_scale: a continuous distribution needs round_to (trials that share "
        'a value of tracker_noise_scale run as one batch), got {"dist": "uniform", "low": 0.5, '
        '"high": 2}',
    ),
    ("inputs.tol_deg", 180, "inputs.tol_deg: expected a number in (0, 180), got 180"),
    (
        "inputs.gain",
        {"dist": "grid", "values": [0.5, 0.5]},
        "inputs.gain.values[1]: 0.5 is listed twice",
    ),
    (
        "inputs.gain",
        {"dist": "choice", "values": [0.5, 1.0], "weights": [1]},
        "inputs.gain.weights: expected a list of 2 numbers ≥ 0 (one per value), got [1]",
    ),
    (
        "inputs.arm_errors",
        "bad",
        'inputs.arm_errors: expected one of "ideal", "paper_lwr4plus", got "bad"',
    ),
    (
        "inputs.start_offset.axis",
        [0, 0, 0],
        "inputs.start_offset.axis: expected a non-zero vector [x, y, z], got [0, 0, 0]",
    ),
    (
        "inputs.start_offset.direction",
        "up",
        'inputs.start_offset.direction: expected "random", "trisectrix", "paper_v" or [x, y, z], '
        'got "up"',
    ),
    (
        "inputs.target_offset.bootstrap",
        {"calibration": "c.json"},
        "inputs.target_offset.bootstrap: only the calibration error has a bootstrap",
    ),
    (
        "inputs.calibration_eror",
        {},
        "inputs.calibration_eror: unknown key, expected one of "
        "calibration_error, start_offset, target_offset, tracker_noise_scale, frames, arm_errors, "
        "strategy, tol_mm, tol_deg, max_iterations, gain",
    ),
    ("study.seed", 1.5, "study.seed: expected a whole number ≥ 0, got 1.5"),
    ("study.model", "twin", 'study.model: expected one of "lab", "paper", got "twin"'),
    ("study.chunk_size", 0, "study.chunk_size: expected a whole number in [1, 1,000,000], got 0"),
    ("analysis.confidence", 1, "analysis.confidence: expected a number in (0, 1), got 1"),
    ("analysis.success_k", 11, "analysis.success_k: expected at most k_max (10), got 11"),
    ("setup.robot", "ur5", "setup.robot: expected one of lwr4plus, iiwa14, iiwa7, got 'ur5'"),
    (
        "setup.target_offset_mm",
        [1, 2],
        "setup.target_offset_mm: expected a list of 3 numbers, got [1, 2]",
    ),
    ("paper", {}, 'paper: applies to the paper model only (study.model = "lab")'),
]


@pytest.mark.parametrize(("path", "value", "message"), BAD, ids=[b[0] for b in BAD])
def test_a_bad_setting_is_named_by_its_key_path(path: str, value: Any, message: str) -> None:
    with pytest.raises(InputError) as err:
        config_from_mapping(_with(path, value), "study.json")
    assert str(err.value) == f"study.json: {message}"


def test_lab_only_inputs_are_refused_for_the_paper_model() -> None:
    m = {"study": {"model": "paper"}, "inputs": {"frames": 10}}
    with pytest.raises(
        InputError,
        match=r"^s: inputs.frames: applies to the lab model only "
        r'\(study.model = "paper"\)$',
    ):
        config_from_mapping(m, "s")
    with pytest.raises(InputError, match=r"^s: setup: applies to the lab model only"):
        config_from_mapping({"study": {"model": "paper"}, "setup": {"robot": "iiwa7"}}, "s")


def test_a_strategy_this_build_does_not_run_is_refused() -> None:
    if "adaptive" in strategy_names():
        cfg = config_from_mapping(_with("inputs.strategy", "adaptive"))
        assert cfg.inputs["strategy"] == Fixed("adaptive")
    else:
        with pytest.raises(
            InputError,
            match=r'inputs.strategy: expected one of "paper", got '
            r'"adaptive"',
        ):
            config_from_mapping(_with("inputs.strategy", "adaptive"))


def test_the_cli_prints_one_line_and_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "study.toml"
    bad.write_text(
        '[inputs.calibration_error]\nangle_deg = { dist = "uniform", low = "x", high = 2 }\n',
        encoding="utf-8",
    )
    code = main(["study", "--config", str(bad), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert err == (
        f"trackloop study: error: {bad}: inputs.calibration_error.angle_deg.low: expected a "
        'number in [0, 360], got "x"\n'
    )
    assert not (tmp_path / "out").exists()  # refused before anything was created


def test_toml_syntax_errors_and_unknown_files_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "study.toml"
    bad.write_text("[study\nseed = 1\n", encoding="utf-8")
    assert main(["study", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"trackloop study: error: --config: {bad}: not valid TOML")
    assert err.count("\n") == 1


def test_a_nominal_pose_given_in_part_keeps_the_rest() -> None:
    cfg = config_from_mapping(
        {"study": {"model": "paper"}, "paper": {"t_nominal": {"rotvec_deg": [20, 0, 0]}}}
    )
    assert cfg.t_nominal.rotvec_deg == (20.0, 0.0, 0.0)
    assert cfg.t_nominal.translation_mm == (0.0, 0.0, 100.0)


def test_values_and_defaults_are_parsed_as_written() -> None:
    cfg = config_from_mapping(LAB)
    assert cfg.inputs["calibration_error.angle_deg"] == Uniform(0.0, 4.0)
    assert cfg.inputs["calibration_error.translation_mm"] == Normal(0.5, 0.3, 0.0, 1_000_000.0)
    assert cfg.inputs["frames"] == Fixed(10)
    assert cfg.inputs["tol_mm"] == Fixed(0.8)  # default
    assert cfg.directions["start_offset.axis"] == RandomDirection()
    assert cfg.k_max == 10 and cfg.success_k == 2
    grid = config_from_mapping(
        {
            "inputs": {
                "start_offset": {"angle_deg": {"dist": "grid", "start": 0, "stop": 1, "step": 0.25}}
            }
        }
    )
    assert grid.inputs["start_offset.angle_deg"] == Grid((0.0, 0.25, 0.5, 0.75, 1.0))
    assert grid.trials == 5  # one pass over the grid by default


def test_the_hash_covers_what_changes_outcomes_only() -> None:
    base = config_from_mapping(LAB).config_hash
    assert config_from_mapping(lab_mapping(trials=10_000, label="other")).config_hash == base
    assert config_from_mapping(_with("analysis.k_max", 5)).config_hash == base
    assert config_from_mapping(lab_mapping(seed=12)).config_hash != base
    assert config_from_mapping(lab_mapping(chunk_size=41)).config_hash != base
    assert config_from_mapping(_with("inputs.frames", 11)).config_hash != base
    assert config_from_mapping(_with("setup.target_offset_mm", [0, 0, 90])).config_hash != base


@pytest.mark.parametrize("name", ["study.toml", "study-paper.toml"])
def test_the_examples_load(name: str) -> None:
    cfg = load_config(ROOT / "examples" / name)
    assert cfg.n_chunks() >= 1


def test_a_config_file_is_read_relative_to_its_folder(tmp_path: Path) -> None:
    p = write_json(
        tmp_path / "s.json",
        {"inputs": {"calibration_error": {"bootstrap": {"calibration": "missing.json"}}}},
    )
    with pytest.raises(InputError) as err:
        load_config(p)
    assert str(err.value) == (
        f"{p}: inputs.calibration_error.bootstrap.calibration: no such file "
        f"{tmp_path / 'missing.json'}"
    )


@pytest.mark.parametrize(("kind", "what"), [("folder", "a folder"), ("null", "a character device")])
def test_a_bootstrap_calibration_that_is_not_a_file_says_what_it_is(
    tmp_path: Path, kind: str, what: str
) -> None:
    import os
    import stat

    target = tmp_path / kind
    if kind == "folder":
        target.mkdir()
    else:
        try:  # a private null device (root only), never the system's
            os.mknod(target, stat.S_IFCHR | 0o666, os.makedev(1, 3))
        except PermissionError:
            pytest.skip("making a device node needs root")
    p = write_json(
        tmp_path / "s.json",
        {"inputs": {"calibration_error": {"bootstrap": {"calibration": str(target)}}}},
    )
    with pytest.raises(InputError) as err:
        load_config(p)
    assert str(err.value) == (
        f"{p}: inputs.calibration_error.bootstrap.calibration: {target} is {what}, not a file: "
        "expected a calibration file written by trackloop calibrate"
    )
