"""A study leaves no process behind: SIGTERM and SIGINT end it with every process it started
(workers, forkserver, resource tracker, a LocalCluster), with exit 143 / 130, and so does a
``kill -9`` of the study alone (its workers follow it within seconds), so that a caller waiting
for the study's output (a pipe) never hangs.

Each run is a study of its own session (its own process group); the processes are listed
from /proc while it runs (children by parent pid, recursively, and the members of its group),
and after the signal every one of them must be gone within 5 s. Whatever happens, the test
kills what is left of the group at the end."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mc_support import ROOT, fast_mapping

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")

#: Seconds after the signal by which every process of the study must be gone.
GONE_WITHIN_S = 5.0


def _stat(pid: int) -> tuple[str, int, int, str] | None:
    """(state, ppid, pgid, start time) of a process, or None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()
    return fields[0], int(fields[1]), int(fields[2]), fields[19]


def _descendants(root: int) -> dict[int, str]:
    """Every process below ``root`` (by parent pid) or in its process group: pid -> start."""
    table = {}
    for name in os.listdir("/proc"):
        if name.isdigit() and (st := _stat(int(name))) is not None:
            table[int(name)] = st
    found: dict[int, str] = {}
    frontier = [root]
    while frontier:
        parent = frontier.pop()
        for pid, (_, ppid, _, start) in table.items():
            if ppid == parent and pid not in found:
                found[pid] = start
                frontier.append(pid)
    for pid, (_, _, pgid, start) in table.items():
        if pgid == root and pid != root:
            found[pid] = start
    return found


def _alive(pid: int, start: str) -> bool:
    st = _stat(pid)
    return st is not None and st[3] == start and st[0] not in ("Z", "X")


@pytest.mark.parametrize(
    ("where", "sig", "code"),
    [
        (["--workers", "2"], signal.SIGTERM, 143),
        (["--workers", "2"], signal.SIGINT, 130),
        (["--workers", "2"], signal.SIGKILL, -signal.SIGKILL),
        (["--dask-local", "2"], signal.SIGTERM, 143),
        (["--dask-local", "2"], signal.SIGKILL, -signal.SIGKILL),
    ],
    ids=["workers-TERM", "workers-INT", "workers-KILL", "dask-TERM", "dask-KILL"],
)
def test_a_signalled_study_leaves_no_process_behind(
    tmp_path: Path, where: list[str], sig: int, code: int
) -> None:
    cfg = tmp_path / "study.json"
    # far more trials than the test waits for: the study is busy when the signal comes
    cfg.write_text(json.dumps(fast_mapping(chunk_size=20, trials=200_000)), encoding="utf-8")
    out = tmp_path / "out"
    env = dict(os.environ, TRACKLOOP_KERNELS="numpy")  # fresh processes: no numba compile
    env["PYTHONPATH"] = str(ROOT / "src") + os.pathsep + env.get("PYTHONPATH", "")
    args = ["study", "--config", str(cfg), "--out", str(out), *where, "--no-progress"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "trackloop", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,  # its own process group: nothing of it outlives the test
        env=env,
    )
    seen: dict[int, str] = {}
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            seen.update(_descendants(proc.pid))
            done = list((out / "chunks").glob("chunk-*.parquet")) if out.exists() else []
            if len(done) >= 2 and len(seen) >= 2:  # workers up and computing
                break
            time.sleep(0.1)
        assert proc.poll() is None, proc.communicate(timeout=10)[1].decode()[-2000:]
        seen.update(_descendants(proc.pid))
        assert len(seen) >= 2, seen  # two workers at least (forkserver, tracker, nannies ...)
        os.kill(proc.pid, sig)
        t0 = time.monotonic()
        # a caller reading the output is not kept waiting: the pipes close within the bound
        _, err = proc.communicate(timeout=GONE_WITHIN_S)
        while time.monotonic() - t0 < GONE_WITHIN_S and any(_alive(p, s) for p, s in seen.items()):
            time.sleep(0.05)
        left = {p: _stat(p) for p, s in seen.items() if _alive(p, s)}
        assert not left, f"alive {time.monotonic() - t0:.1f} s after {sig!r}: {left}"
        assert proc.returncode == code, err.decode()[-2000:]
        if sig != signal.SIGKILL:
            text = err.decode()
            assert "Traceback" not in text, text
            assert "the finished chunks are kept" in text
    finally:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        for pid, start in seen.items():
            if _alive(pid, start):
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.communicate(timeout=10)
    assert any(out.glob("chunks/chunk-*.parquet"))  # what was finished is kept
