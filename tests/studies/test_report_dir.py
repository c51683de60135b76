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


# ---------------------------------------------------------------------------------------------
# Two writers: a lock on the output, and leftovers removed only when their writer is gone
# ---------------------------------------------------------------------------------------------

_SLOW_WRITER = """
import sys, time
from pathlib import Path
from trackloop import atomic
out, ready, go = (Path(a) for a in sys.argv[1:4])
with atomic.replace_dir(out) as tmp:
    (tmp / "a.txt").write_text("writer", encoding="utf-8")
    ready.write_text("", encoding="utf-8")
    deadline = time.monotonic() + 60.0
    while not go.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    (tmp / "b.txt").write_text("writer", encoding="utf-8")
"""


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait(timeout=30)
    return proc.pid


def test_a_live_writers_temporary_folder_is_not_cleaned_up_under_it(tmp_path):
    """The race of two runs: the second one's clean-up used to delete the first one's folder
    in progress, and the first failed after all its work."""
    out, ready, go = tmp_path / "rep", tmp_path / "ready", tmp_path / "go"
    proc = subprocess.Popen(
        [sys.executable, "-c", _SLOW_WRITER, str(out), str(ready), str(go)],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60.0
        while not ready.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ready.exists(), "the writer did not start"
        assert atomic.remove_leftovers(out) == []  # the writer's folder is its work
        with atomic.replace_dir(out) as tmp:  # another writer, ending first
            (tmp / "a.txt").write_text("other", encoding="utf-8")
        go.write_text("", encoding="utf-8")
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    assert proc.returncode == 0, err
    assert sorted(os.listdir(out)) == ["a.txt", "b.txt"]  # one whole set: the last writer's
    assert {(out / n).read_text(encoding="utf-8") for n in os.listdir(out)} == {"writer"}
    assert _leftovers(tmp_path, "rep") == []


def test_leftovers_of_a_dead_writer_are_removed_and_a_live_ones_kept(tmp_path):
    dead = _dead_pid()
    out = tmp_path / "rep"
    stale = [
        tmp_path / f".rep.new-{dead}-abcdefgh",  # a folder of replace_dir
        tmp_path / f".rep.{dead}-abcdefgh",  # a file of atomic_path
        tmp_path / ".rep.new-abcdefgh",  # trackloop 0.1's name, without a pid
    ]
    stale[0].mkdir()
    (stale[0] / "summary.json").write_text("{}", encoding="utf-8")
    stale[1].write_text("x", encoding="utf-8")
    stale[2].mkdir()
    live = tmp_path / f".rep.new-{os.getpid()}-abcdefgh"
    live.mkdir()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        reused = tmp_path / f".rep.new-{sleeper.pid}-reusedpi"  # older than the process
        reused.mkdir()
        os.utime(reused, (time.time() - 3600, time.time() - 3600))
        running = tmp_path / f".rep.new-{sleeper.pid}-runningx"
        running.mkdir()
        removed = atomic.remove_leftovers(out)
    finally:
        sleeper.kill()
        sleeper.wait(timeout=30)
    assert sorted(removed) == sorted([*stale, reused])
    assert live.is_dir() and running.is_dir()
    assert sorted(os.listdir(tmp_path)) == sorted([live.name, running.name])


def test_a_second_run_into_a_locked_folder_is_refused_before_any_work(tmp_path, capsys):
    out = tmp_path / "rep"
    assert _reproduce(out, 1) == 0
    before = {n: (out / n).read_bytes() for n in FILES}
    capsys.readouterr()
    cmp = tmp_path / "cmp"
    with atomic.output_lock(out), atomic.output_lock(cmp):
        assert (tmp_path / ".rep.lock").read_text().strip() == str(os.getpid())
        t0 = time.perf_counter()
        assert _reproduce(out, 2) == 2
        err = capsys.readouterr().err
        assert err.strip().splitlines() == [
            f"trackloop reproduce: error: --out {out} is being written by another trackloop "
            f"run (pid {os.getpid()}): wait for it to end, or choose another --out"
        ]
        assert time.perf_counter() - t0 < 5.0  # refused at once, not after the study
        code = main(["compare", "--quick", "--preset", "simulation", "--out", str(cmp)])
        assert code == 2 and f"--out {cmp} is being written" in capsys.readouterr().err
    assert not cmp.exists()
    assert {n: (out / n).read_bytes() for n in FILES} == before
    assert _leftovers(tmp_path, "rep") == []  # the lock file is removed with the lock


def test_a_lock_file_left_by_a_killed_run_is_taken_over(tmp_path):
    out = tmp_path / "rep"
    (tmp_path / ".rep.lock").write_text(f"{_dead_pid()}\n", encoding="utf-8")
    assert _reproduce(out, 4) == 0
    assert _seed_of_set(out) == 4
    assert _leftovers(tmp_path, "rep") == []


def test_a_users_file_named_like_the_lock_is_kept(tmp_path, capsys):
    mine = tmp_path / ".rep.lock"
    mine.write_text("my notes\n", encoding="utf-8")
    assert _reproduce(tmp_path / "rep", 1) == 2
    assert "is in the way (it is not a trackloop lock file)" in capsys.readouterr().err
    assert mine.read_text(encoding="utf-8") == "my notes\n"


def test_two_runs_into_one_folder_at_once_both_end_cleanly(tmp_path):
    out = tmp_path / "rep"

    def start(seed: int) -> subprocess.Popen[str]:
        return subprocess.Popen(
            [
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
                str(seed),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )

    procs = [start(1), start(2)]  # at once: without the lock, their writes overlap
    try:
        results = [(p.pid, p.wait(timeout=180), p.stderr.read() if p.stderr else "") for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=30)
    codes = [code for _, code, _ in results]
    for _pid, code, err in results:
        assert "Traceback" not in err and code in (0, 2), err
        if code == 2:
            other = next(pid for pid, c, _ in results if c == 0)
            assert err.strip().splitlines() == [
                f"trackloop reproduce: error: --out {out} is being written by another "
                f"trackloop run (pid {other}): wait for it to end, or choose another --out"
            ]
    assert 0 in codes
    assert _seed_of_set(out) in {1, 2}  # one whole report
    assert _leftovers(tmp_path, "rep") == []
