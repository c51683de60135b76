"""Outputs that are not regular files: a device or a FIFO is written into, never renamed over;
a FIFO no one reads, a socket, a block device and a folder are refused in one line.

Every node here is a private one made in a temporary folder (never the system's /dev/null):
``os.mknod`` of a character device needs root (CAP_MKNOD), so those tests skip without it.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from trackloop import atomic
from trackloop.calibration import io as cio
from trackloop.cli import main
from trackloop.errors import InputError

pytest.importorskip("cv2")


def _node(path: Path, kind: int, major: int, minor: int) -> Path:
    try:
        os.mknod(path, kind | 0o666, os.makedev(major, minor))
    except PermissionError:
        pytest.skip("making a device node needs root")
    return path


def _same_node(path: Path, kind: int, major: int, minor: int) -> bool:
    st = os.lstat(path)
    return (
        stat.S_IFMT(st.st_mode) == kind
        and os.major(st.st_rdev) == major
        and os.minor(st.st_rdev) == minor
    )


@pytest.fixture
def pairs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    path = tmp_path / "pairs.csv"
    assert main(["simulate-calibration", "--out", str(path), "--samples", "6"]) == 0
    capsys.readouterr()
    return path


def _one_error(err: str, command: str = "calibrate") -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"trackloop {command}: error: "), err
    return lines[0]


def test_a_null_device_as_output_discards_and_stays_a_device(tmp_path, pairs, capsys):
    null = _node(tmp_path / "null", stat.S_IFCHR, 1, 3)
    assert main(["calibrate", str(pairs), "--out", str(null)]) == 0
    assert "wrote" in capsys.readouterr().out
    assert _same_node(null, stat.S_IFCHR, 1, 3), "the device was replaced"
    atomic.write_text(null, "discarded\n")  # the library, without the command's claim
    assert _same_node(null, stat.S_IFCHR, 1, 3)
    assert sorted(os.listdir(tmp_path)) == ["null", "pairs.csv", "pairs.truth.json"]


def test_a_full_device_is_a_one_line_error_and_stays_a_device(tmp_path, pairs, capsys):
    full = _node(tmp_path / "full", stat.S_IFCHR, 1, 7)
    # the CLI's exit code of a failed write, whatever layer met it
    assert main(["calibrate", str(pairs), "--out", str(full)]) == 7
    line = _one_error(capsys.readouterr().err)
    assert "cannot write" in line and "No space left on device" in line
    assert _same_node(full, stat.S_IFCHR, 1, 7)
    with pytest.raises(OSError) as exc:
        atomic.write_text(full, "x")
    assert exc.value.errno == errno.ENOSPC
    assert _same_node(full, stat.S_IFCHR, 1, 7)


def test_a_fifo_with_a_reader_gets_the_whole_file(tmp_path, pairs, capsys):
    fifo = tmp_path / "cal.fifo"
    os.mkfifo(fifo)
    got = bytearray()
    fd = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)  # a reader from now on

    def read_all() -> None:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            try:
                chunk = os.read(fd, 65536)
            except BlockingIOError:
                time.sleep(0.01)
                continue
            if chunk:
                got.extend(chunk)
            elif got:
                return  # end of file: the writer closed
            else:
                time.sleep(0.01)  # no writer yet

    reader = threading.Thread(target=read_all, daemon=True)
    reader.start()
    try:
        assert main(["calibrate", str(pairs), "--out", str(fifo)]) == 0
        reader.join(timeout=60.0)
    finally:
        os.close(fd)
    assert not reader.is_alive()
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode), "the FIFO was replaced by a file"
    assert json.loads(got.decode())["format"] == "trackloop-calibration"
    capsys.readouterr()


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    """The command in its own process, so that a write that would block cannot hang the
    tests (timeout)."""
    return subprocess.run(
        [sys.executable, "-m", "trackloop", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_a_fifo_no_one_reads_is_refused_before_any_work(tmp_path, pairs):
    fifo = tmp_path / "cal.json"
    os.mkfifo(fifo)
    for command in (["calibrate", str(pairs)], ["simulate-calibration"]):
        out = fifo if command[0] == "calibrate" else tmp_path / "sim.csv"
        if command[0] != "calibrate":
            os.mkfifo(out)
        r = _cli(*command, "--out", str(out))
        assert r.returncode == 2, r.stderr
        line = _one_error(r.stderr, command[0])
        assert f"--out: {out} is a FIFO (named pipe) that no process is reading" in line
        assert stat.S_ISFIFO(os.lstat(out).st_mode)
    assert not (tmp_path / "sim.truth.json").exists()


def test_a_socket_a_block_device_and_a_folder_are_refused(tmp_path, pairs, capsys):
    sock_path = tmp_path / "s.json"
    with socket.socket(socket.AF_UNIX) as sock:
        sock.bind(str(sock_path))
        assert main(["calibrate", str(pairs), "--out", str(sock_path)]) == 2
        assert "is a socket, which cannot be opened" in _one_error(capsys.readouterr().err)
        assert stat.S_ISSOCK(os.lstat(sock_path).st_mode)
    folder = tmp_path / "d.json"
    folder.mkdir()
    assert main(["calibrate", str(pairs), "--out", str(folder)]) == 2
    assert f"--out: {folder} is a folder: expected a file name" in _one_error(
        capsys.readouterr().err
    )
    # major 240: "local/experimental use", no driver: nothing could be written even if it were
    blk = _node(tmp_path / "b.json", stat.S_IFBLK, 240, 0)
    assert main(["calibrate", str(pairs), "--out", str(blk)]) == 2
    assert "is a block device (a disk)" in _one_error(capsys.readouterr().err)
    assert _same_node(blk, stat.S_IFBLK, 240, 0)
    with pytest.raises(InputError, match="block device"):
        atomic.write_text(blk, "x")
    assert _same_node(blk, stat.S_IFBLK, 240, 0)


def test_describe_names_each_kind(tmp_path):
    (tmp_path / "f").write_text("x")
    os.mkfifo(tmp_path / "p")
    assert atomic.describe(tmp_path / "f") == "a file"
    assert atomic.describe(tmp_path) == "a folder"
    assert atomic.describe(tmp_path / "p") == "a FIFO (named pipe)"
    assert atomic.describe(tmp_path / "missing") is None


def test_a_link_to_a_device_writes_the_device(tmp_path):
    null = _node(tmp_path / "null", stat.S_IFCHR, 1, 3)
    link = tmp_path / "out.json"
    link.symlink_to(null)
    cio._atomic_write_text(link, "{}")
    assert link.is_symlink() and _same_node(null, stat.S_IFCHR, 1, 3)


def test_replay_png_into_a_null_device_keeps_the_device(tmp_path, capsys):
    import numpy as np

    from trackloop.geometry import transforms as tf
    from trackloop.models.paper import IdealRobot, RigidTracker
    from trackloop.sessionlog import SessionLog, record_fields
    from trackloop.targeting import TargetingLoop

    null = _node(tmp_path / "null", stat.S_IFCHR, 1, 3)
    log_path = tmp_path / "s.jsonl"
    robot = IdealRobot(np.eye(4))
    N = tf.make_pose(tf.rotation_about_axis([1, 1, 1], np.radians(40.0)), [0, 0, 0])
    with SessionLog.create(log_path, config={}, calibration={"T_tcp_tool": N}) as log:
        res = TargetingLoop(tf.inverse(N)).run(
            robot,
            RigidTracker(robot),
            tf.make_pose(np.eye(3), [20.0, 0.0, 0.0]),
            on_record=lambda r: log.iteration(**record_fields(r)),
        )
        log.end(res.stop_reason.label, 0, iterations=res.iterations)
    assert main(["replay", str(log_path), "--png", str(null)]) == 0
    capsys.readouterr()
    assert _same_node(null, stat.S_IFCHR, 1, 3)
