"""What a study refuses before any work, in one line: a scheduler address Dask would answer
with a ValueError, a worker count over the cap; and what a refused resume says: the settings
that really differ, not those that only look different (a tuple and a list, 100 and 100.0)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from mc_support import lab_mapping, write_json

from trackloop.cli import main
from trackloop.errors import InputError
from trackloop.montecarlo import DaskExecutor, LocalProcesses, config_from_mapping, run_study
from trackloop.montecarlo.executors import MAX_WORKERS_PER_CORE, cores, max_local_workers
from trackloop.montecarlo.store import config_difference, same_value

PAPER: dict[str, Any] = {
    "study": {"model": "paper", "seed": 1, "chunk_size": 10, "trials": 10},
    "inputs": {"calibration_error": {"angle_deg": 5.0}},
}


def _study(tmp_path: Path, *extra: str) -> list[str]:
    cfg = write_json(tmp_path / "study.json", lab_mapping(trials=40))
    return ["study", "--config", str(cfg), "--out", str(tmp_path / "out"), *extra]


@pytest.mark.parametrize(
    "address",
    ["not-an-address", "http://localhost:8786", "tcp://localhost", "tcp://a b:8786", "::1:8786"],
)
def test_a_scheduler_address_of_another_form_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], address: str
) -> None:
    assert main(_study(tmp_path, "--scheduler", address)) == 2
    err = capsys.readouterr().err
    assert err.startswith(
        "trackloop study: error: --scheduler: expected tcp://host:port or host:port"
    )
    assert repr(address) in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()
    with pytest.raises(InputError, match="address: expected tcp://host:port"):
        DaskExecutor(address=address)


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:8786", "localhost:8786", "tcp://[::1]:1"])
def test_a_scheduler_address_of_the_right_form_is_taken(address: str) -> None:
    assert DaskExecutor(address=address).address == address


@pytest.mark.parametrize("option", ["--workers", "--dask-local"])
def test_worker_counts_have_a_documented_cap(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str
) -> None:
    cap = max_local_workers()
    assert cap == MAX_WORKERS_PER_CORE * cores()
    assert main(_study(tmp_path, option, "100000")) == 2
    err = capsys.readouterr().err
    assert err == (
        f"trackloop study: error: {option} 100000: 100,000 worker processes for {cores()} "
        f"cores (the cap is {MAX_WORKERS_PER_CORE} per core); at most {cap:,}\n"
    )
    assert not (tmp_path / "out").exists()
    with pytest.raises(InputError, match="at most"):
        LocalProcesses(cap + 1)
    with pytest.raises(InputError, match="at most"):
        DaskExecutor(local_workers=cap + 1)
    assert LocalProcesses(cap).workers == cap


def test_a_refused_resume_names_only_what_really_changed(tmp_path: Path) -> None:
    out = tmp_path / "out"
    run_study(config_from_mapping(PAPER), out)
    other = {**PAPER, "study": {**PAPER["study"], "seed": 2}}
    with pytest.raises(InputError) as err:
        run_study(config_from_mapping(other), out)
    msg = str(err.value)
    # the nominal poses are a tuple here and a list in the manifest: the same values
    assert "rotvec_deg" not in msg and "translation_mm" not in msg and "more" not in msg
    assert "; seed: 2 here, 1 there)" in msg


def test_a_refused_lab_resume_names_only_the_seed(tmp_path: Path) -> None:
    out = tmp_path / "out"
    run_study(config_from_mapping(lab_mapping(trials=40)), out)
    with pytest.raises(InputError) as err:
        run_study(config_from_mapping(lab_mapping(trials=40, seed=12)), out)
    msg = str(err.value)
    assert "target_offset_mm" not in msg and "q_home_deg" not in msg
    assert "; seed: 12 here, 11 there)" in msg


def test_values_are_compared_not_their_text_or_type() -> None:
    assert same_value((0.0, 0.0, 100), [0, 0, 100.0])
    assert same_value({"a": (1, 2)}, {"a": [1.0, 2.0]})
    assert same_value(float("nan"), float("nan"))
    assert not same_value(True, 1) and not same_value([1, 2], [1, 2, 3])
    assert not same_value(10**400, 1e308) and same_value(10**400, 10**400)
    mine = {"a": (0.0, 0.0, 100), "b": {"c": 1, "d": 0.5}, "new": 3}
    theirs = {"a": [0, 0, 100.0], "b": {"c": 1.0, "d": 0.8}, "gone": 4}
    assert config_difference(mine, theirs) == (
        "b.d: 0.5 here, 0.8 there; gone: (none) here, 4 there; new: 3 here, (none) there"
    )
    assert config_difference(mine, theirs, limit=1) == "b.d: 0.5 here, 0.8 there and 2 more"
