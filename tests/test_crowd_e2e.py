"""`trackloop target` reaches its target on a crowded `trackloop virtual-lab`: two processes over
loopback, 8 reading clients and 4 that never read on each of the lab's ports (the tracker
stream and the robot), the robot claimed by `trackloop target` while the others watch.

The lab listens on 127.0.0.1, port 0, and stops by itself (`--duration`, then SIGINT, then
kill); the crowd's reading thread stops by itself; the run is bounded by its timeout."""

from __future__ import annotations

import time
from pathlib import Path

from crowd import Crowd
from test_target_e2e import run_target, start_lab, target_config
from trackloop.sessionlog import read_session


def test_target_reaches_the_target_on_a_crowded_lab(tmp_path: Path) -> None:
    lab = start_lab(tmp_path)
    try:
        with (
            Crowd(lab.tracker, max_s=90.0) as trackers,
            Crowd(lab.robot, max_s=90.0) as robots,
        ):
            time.sleep(0.5)  # the crowd in place (and the hung clients filling up)
            t0 = time.monotonic()
            proc = run_target(target_config(lab), timeout=90.0)
            took_s = time.monotonic() - t0
            t1 = time.monotonic()
            waits = trackers.longest_waits(t0, t1) + robots.longest_waits(t0, t1)
            readers_kept = not any(r.closed for r in trackers.readers + robots.readers)
    finally:
        lab.stop()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "OK: reached" in proc.stdout
    s = read_session(lab.folder / "target.toml.jsonl")
    assert s.end is not None and s.end["outcome"] == "reached"
    connected = [e["message"] for e in s.events if e["what"] == "connected"]
    assert any("controlling the robot" in m for m in connected), connected
    print(  # the measured figures (pytest -s)
        f"\ncrowded lab: target reached in {took_s:.1f} s ({s.end['iterations']} moves), "
        f"longest watcher wait {max(waits) * 1000:.0f} ms"
    )
    assert readers_kept  # the watchers were served all along
    assert max(waits) < 2.0, waits  # never stalled (a process starting on 2 cores is slow)
