"""``trackloop virtual-lab``: ports printed, a stream to connect to, exit 0 after --duration and
on SIGINT / SIGTERM with the sockets closed, one-line errors (exit 2), --write-calibration.

Servers listen on 127.0.0.1, port 0; every subprocess is bounded in time and killed if it hangs."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from trackloop.calibration.io import read_calibration
from trackloop.cli import main
from trackloop.geometry import transforms as tf
from trackloop.hardware.igtl import IgtlError, Transform
from trackloop.hardware.transport import connect
from trackloop.hardware.virtual_lab import calibration_error_pose, lab_scene, load_config

CONFIG = """\
[scene]
seed = 2
[calibration_error]
angle_deg = 3.0
axis = [0.0, 0.0, 1.0]
translation_mm = [0.0, 1.0, 0.0]
[tracker_server]
port = 0
rate_hz = 100.0
[robot_server]
port = 0
"""
PORTS = re.compile(r"^ports tracker=(\d+) robot=(\d+)$")


@pytest.fixture
def cfg_path(tmp_path: Path) -> Path:
    p = tmp_path / "lab.toml"
    p.write_text(CONFIG, encoding="utf-8")
    return p


class Lab:
    """``trackloop virtual-lab`` in a subprocess, its stdout read line by line."""

    def __init__(self, *args: str) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "trackloop.cli", "virtual-lab", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.out: list[str] = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def ports(self, timeout_s: float = 20.0) -> tuple[int, int]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            self.out.append(line)
            m = PORTS.match(line)
            if m:
                return int(m.group(1)), int(m.group(2))
        self.kill()
        raise AssertionError(f"no ports line within {timeout_s} s: {self.out}")

    def wait(self, timeout_s: float) -> int:
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"still running after {timeout_s} s") from None
        time.sleep(0.05)
        while not self.lines.empty():
            self.out.append(self.lines.get())
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)


def first_transform(port: int) -> str:
    with connect("127.0.0.1", port, timeout_s=2.0) as s:
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            m = s.read_message(0.5)
            if m is not None and isinstance(m.content, Transform):
                return m.device
    raise AssertionError("no TRANSFORM within 2 s")


def test_runs_for_the_duration_prints_its_ports_and_exits_0(cfg_path):
    lab = Lab("--config", str(cfg_path), "--duration", "2")
    t0 = time.monotonic()
    tracker, robot = lab.ports()
    assert tracker > 0 and robot > 0 and tracker != robot
    assert first_transform(tracker) in ("ToolToTracker", "ReferenceToTracker", "TargetToTracker")
    assert first_transform(robot) == "CURRENT_POSITION"
    rc = lab.wait(10.0)
    assert rc == 0, lab.proc.stderr.read() if lab.proc.stderr else ""
    assert time.monotonic() - t0 >= 1.9
    text = "\n".join(lab.out)
    assert "Ctrl-C to stop" in text and "duration reached after 2.0 s" in text
    assert "ToolToTracker, ReferenceToTracker, TargetToTracker" in text


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_it_cleanly_with_exit_0(cfg_path, sig):
    lab = Lab("--config", str(cfg_path))
    tracker, _ = lab.ports()
    first_transform(tracker)
    t0 = time.monotonic()
    lab.proc.send_signal(sig)
    rc = lab.wait(5.0)
    assert rc == 0 and time.monotonic() - t0 < 3.0
    assert any(line.startswith("stopped after") for line in lab.out), lab.out
    with pytest.raises(IgtlError, match="cannot connect"):  # the socket is closed
        connect("127.0.0.1", tracker, timeout_s=0.5)


def test_a_bad_config_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot_server]\nmove_duration_s = 'slow'\n", encoding="utf-8")
    assert main(["virtual-lab", "--config", str(bad), "--duration", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("trackloop virtual-lab: error: ")
    assert "robot_server.move_duration_s: expected a finite number" in err[0]


def test_a_remote_host_needs_allow_remote(tmp_path, capsys):
    p = tmp_path / "remote.toml"
    p.write_text('host = "0.0.0.0"\n', encoding="utf-8")
    assert main(["virtual-lab", "--config", str(p), "--duration", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pass --allow-remote" in err[0]


def test_write_calibration_writes_n_inverse_x(cfg_path, tmp_path, capsys):
    out = tmp_path / "calibration.json"
    args = ["virtual-lab", "--config", str(cfg_path), "--duration", "0"]
    assert main([*args, "--write-calibration", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    cfg = load_config(cfg_path)
    N = calibration_error_pose(cfg.calibration_error)
    expected = tf.compose(tf.inverse(N), lab_scene(cfg.scene).T_tcp_tool)
    back = read_calibration(out)
    assert np.allclose(back.calibration.T_tcp_tool, expected, atol=1e-12)
    assert "simulated" in back.calibration.warnings[0]
    # never over an input
    assert main([*args, "--write-calibration", str(cfg_path)]) == 2
    assert "is the input --config" in capsys.readouterr().err
    assert cfg_path.read_text(encoding="utf-8") == CONFIG


def test_help_shows_every_default(capsys):
    with pytest.raises(SystemExit):
        main(["virtual-lab", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for option in ("--config", "--duration", "--write-calibration", "--tracker-port",
                   "--robot-port", "--allow-remote"):
        assert option in text
    assert "(default off)" in text and "default: run until Ctrl-C" in text
