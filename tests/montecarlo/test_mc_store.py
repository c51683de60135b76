"""The result store: resume, extend, refuse another config or another writer; the summary
equals what the stored rows say."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mc_support import lab_mapping, write_json

from trackloop.cli import main
from trackloop.errors import InputError
from trackloop.montecarlo import config_from_mapping, read_trials, run_study
from trackloop.montecarlo.store import StudyStore, read_chunk_metadata


def test_a_different_config_in_the_same_folder_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "out"
    run_study(config_from_mapping(lab_mapping(trials=40)), out)
    with pytest.raises(InputError) as err:
        run_study(config_from_mapping(lab_mapping(trials=40, seed=12)), out)
    msg = str(err.value)
    assert msg.startswith(f"--out: {out} holds a study of another configuration (config hash ")
    assert "seed: 12 here, 11 there" in msg and "\n" not in msg


def test_the_cli_refuses_another_config_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = write_json(tmp_path / "a.json", lab_mapping(trials=40))
    b = write_json(tmp_path / "b.json", lab_mapping(trials=40, chunk_size=20))
    out = tmp_path / "out"
    assert (
        main(["study", "--config", str(a), "--out", str(out), "--workers", "1", "--no-progress"])
        == 0
    )
    before = sorted(p.name for p in (out / "chunks").iterdir())
    capsys.readouterr()
    assert main(["study", "--config", str(b), "--out", str(out), "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith(
            f"trackloop study: error: --out: {out} holds a study of another configuration"
        )
        and err.count("\n") == 1
    )
    assert "chunk_size: 20 here, 40 there" in err
    assert sorted(p.name for p in (out / "chunks").iterdir()) == before


def test_a_folder_that_is_not_a_study_is_refused(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine", encoding="utf-8")
    with pytest.raises(InputError, match="is not a trackloop study folder"):
        run_study(config_from_mapping(lab_mapping(trials=40)), tmp_path)
    assert (tmp_path / "notes.txt").read_text(encoding="utf-8") == "mine"


def test_a_second_writer_is_refused(tmp_path: Path) -> None:
    cfg = config_from_mapping(lab_mapping(trials=40))
    with (
        StudyStore(tmp_path / "out", cfg),
        pytest.raises(InputError, match=r"is being written by another trackloop run \(pid \d+\)"),
    ):
        StudyStore(tmp_path / "out", cfg)
    StudyStore(tmp_path / "out", cfg).close()  # free again once the first one closed


def test_more_trials_extend_the_study_and_fewer_summarise_a_prefix(tmp_path: Path) -> None:
    cfg = config_from_mapping(lab_mapping(trials=80))
    out = tmp_path / "out"
    first = run_study(cfg, out)
    assert (first.computed, first.reused) == (2, 0)
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").iterdir()}
    more = run_study(cfg, out, trials=190)  # rounded up to 5 chunks of 40
    assert (more.computed, more.reused, more.summary["trials"]["run"]) == (3, 2, 200)
    assert all((out / "chunks" / n).stat().st_mtime_ns == t for n, t in stamps.items())
    fresh = run_study(cfg, tmp_path / "fresh", trials=200)
    pd.testing.assert_frame_equal(
        read_trials(out), read_trials(tmp_path / "fresh"), check_exact=True
    )
    assert more.summary["p_converged_within_k"] == fresh.summary["p_converged_within_k"]
    fewer = run_study(cfg, out, trials=40)
    assert (fewer.computed, fewer.summary["trials"]["run"]) == (0, 40)
    manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
    assert manifest["config_hash"] == cfg.config_hash and manifest["seed"] == 11
    states = {e["id"]: e["state"] for e in manifest["chunks"]}
    assert states == dict.fromkeys(range(5), "done")
    assert [e["seed"] for e in manifest["chunks"]] == [[11, 0, c] for c in range(5)]
    meta = read_chunk_metadata(out / "chunks" / "chunk-0000003.parquet")
    assert meta["run"] == manifest["runs"][1]["id"] and meta["config_hash"] == cfg.config_hash
    assert [r["computed"] for r in manifest["runs"]] == [2, 3, 0]


def test_the_summary_says_what_the_rows_say(tmp_path: Path) -> None:
    cfg = config_from_mapping(lab_mapping(trials=200))
    res = run_study(cfg, tmp_path / "out")
    s = res.summary
    rows = read_trials(tmp_path / "out")
    assert len(rows) == 200 and rows["trial"].tolist() == list(range(200))
    conv = rows["converged"].to_numpy()
    moves = rows["moves"].to_numpy()
    for r in s["p_converged_within_k"]:
        assert r["successes"] == int(np.sum(conv & (moves <= r["k"])))
        assert r["ci_low"] <= r["p"] <= r["ci_high"]
    assert s["stop_reasons"] == rows["stop_reason"].value_counts().sort_index().to_dict()
    qs = cfg.analysis.quantiles
    got = [s["moves_quantiles"]["converged"][f"{q:g}"] for q in qs]
    np.testing.assert_allclose(got, np.quantile(moves[conv], qs))
    for col, key in (("true_mm", "mm"), ("true_deg", "deg")):
        v = rows.loc[conv, col].to_numpy()
        got = [s["true_error_quantiles"][key]["converged"][f"{q:g}"] for q in qs]
        np.testing.assert_allclose(got, np.quantile(v, qs), rtol=1e-12)
    sens = s["sensitivity"]["inputs"]
    assert set(sens) == {
        "calibration_error.angle_deg",
        "calibration_error.translation_mm",
        "start_offset.translation_mm",
        "tracker_noise_scale",
    }
    success = conv & (moves <= 2)
    noise = {b["value"]: b for b in sens["tracker_noise_scale"]["bins"]}
    for scale in (1.0, 2.0):
        sel = rows["noise_scale"].to_numpy() == scale
        assert (noise[scale]["n"], noise[scale]["successes"]) == (sel.sum(), success[sel].sum())
    assert sum(b["n"] for b in sens["calibration_error.angle_deg"]["bins"]) == 200
    for key in ("trackloop_version", "seed", "config", "config_hash"):
        assert key in s
    on_disk = json.loads((tmp_path / "out" / "summary.json").read_text(encoding="utf-8"))
    assert on_disk == s
