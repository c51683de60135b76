"""A report folder is replaced as a set: never half old, half new, never a user's other files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from trackloop import atomic
from trackloop.cli import main
from trackloop.errors import InputError
from trackloop.studies import report

FILES = sorted(report.REPORT_FILES)


def _seed_of_set(out: Path) -> int:
    """The seed the whole set was written with; fails if the files disagree or one is missing."""
    assert sorted(os.listdir(out)) == FILES, f"incomplete report: {sorted(os.listdir(out))}"
    summary_seed = json.loads((out / "summary.json").read_text(encoding="utf-8"))["seed"]
    meta = pq.read_schema(out / "trials.parquet").metadata[b"trackloop"]
    assert json.loads(meta)["seed"] == summary_seed
    assert f"seed {summary_seed}" in (out / "report.md").read_text(encoding="utf-8")
    return int(summary_seed)


def _reproduce(out: Path, seed: int) -> int:
    return main(
        [
            "reproduce",
            "--preset",
            "experiment",
            "--no-alternatives",
            "--out",
            str(out),
            "--seed",
            str(seed),
        ]
    )


def _leftovers(folder: Path, name: str) -> list[str]:
    return [n for n in os.listdir(folder) if n.startswith(f".{name}.")]


def test_interrupted_write_keeps_the_old_report_and_the_next_run_cleans_up(tmp_path, monkeypatch):
    out = tmp_path / "rep"
    assert _reproduce(out, 1) == 0
    before = {n: (out / n).read_bytes() for n in FILES}

    def ctrl_c(*_args: object, **_kw: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "plot_fig4", ctrl_c)  # the third file of five
    assert _reproduce(out, 2) == 130
    assert {n: (out / n).read_bytes() for n in FILES} == before
    assert _leftovers(tmp_path, "rep") == []
    monkeypatch.undo()
    assert _reproduce(out, 2) == 0
    assert _seed_of_set(out) == 2
    assert _leftovers(tmp_path, "rep") == []


def test_replace_dir_failure_leaves_the_folder_untouched(tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "summary.json").write_text("old", encoding="utf-8")
    with pytest.raises(RuntimeError), atomic.replace_dir(out) as tmp:
        (tmp / "summary.json").write_text("new", encoding="utf-8")
        raise RuntimeError("writer failed")
    assert (out / "summary.json").read_text(encoding="utf-8") == "old"
    assert _leftovers(tmp_path, "r") == []
    with atomic.replace_dir(out) as tmp:
        (tmp / "summary.json").write_text("new", encoding="utf-8")
    assert (out / "summary.json").read_text(encoding="utf-8") == "new"
    assert sorted(os.listdir(tmp_path)) == ["r"]


def test_kill_9_at_any_moment_leaves_a_whole_report(tmp_path):
    """Kill the writer at several moments of its write phase; the folder is always one set."""
    out = tmp_path / "rep"
    assert _reproduce(out, 1) == 0
    cmd = [
        sys.executable,
        "-m",
        "trackloop",
        "reproduce",
        "--preset",
        "experiment",
        "--no-alternatives",
        "--out",
        str(out),
        "--seed",
        "2",
    ]

    def files_in_new() -> int:
        new = [tmp_path / n for n in _leftovers(tmp_path, "rep") if ".new-" in n]
        return max((len(os.listdir(d)) for d in new if d.is_dir()), default=-1)

    seeds = set()
    mid_write = 0
    for wait_for in (0, 1, 2, 3, 4):  # kill once the new set holds this many files
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60.0
        try:
            while proc.poll() is None and time.monotonic() < deadline:
                if files_in_new() >= wait_for:
                    break
                time.sleep(0.002)
        finally:
            mid_write += proc.poll() is None and files_in_new() >= wait_for
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
        seeds.add(_seed_of_set(out))
    assert seeds <= {1, 2}
    assert mid_write >= 3, "the writer finished before it could be killed: the test saw nothing"
    assert _reproduce(out, 3) == 0  # the next run removes what the killed ones left
    assert _seed_of_set(out) == 3
    assert _leftovers(tmp_path, "rep") == []


def test_a_folder_with_other_files_is_refused_not_deleted(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me", encoding="utf-8")
    assert _reproduce(out, 0) == 2
    assert "not a trackloop report (it holds notes.txt)" in capsys.readouterr().err
    assert (out / "notes.txt").read_text(encoding="utf-8") == "keep me"
    (out / "notes.txt").unlink()
    (out / "summary.json").write_text("{}", encoding="utf-8")  # not a trackloop summary
    with pytest.raises(InputError, match=r"no trackloop summary\.json"):
        report.check_output_dir(out)


def test_an_input_inside_the_output_folder_is_refused(tmp_path):
    out = tmp_path / "rep"
    out.mkdir()
    cfg = out / "study.toml"
    cfg.write_text("", encoding="utf-8")
    with pytest.raises(InputError, match="holds the input --config"):
        report.check_output_dir(out, inputs={"--config": cfg})
    link = tmp_path / "link"
    link.symlink_to(out)
    with pytest.raises(InputError, match="is the input"):
        atomic.refuse_overwriting_inputs({"--out": link}, {"--in": out})
    assert cfg.exists()


def test_a_study_where_nothing_converges_writes_its_report_quietly(tmp_path, recwarn):
    """max_iterations = 0: no trial converges; the report says so without crashing or warning."""
    cfg = tmp_path / "zero.toml"
    cfg.write_text("[rule]\nmax_iterations = 0\n", encoding="utf-8")
    out = tmp_path / "rep"
    assert (
        main(["reproduce", "--preset", "experiment", "--config", str(cfg), "--out", str(out)]) == 0
    )
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert all(v["nmax_deg"] is None for v in summary["variations"].values())
    assert not [w for w in recwarn if "legend" in str(w.message)]
    assert report.predicted_nmax_deg(10.0, 0.8, 0) == 0.0
