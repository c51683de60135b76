"""``trackloop tracker-check`` against a fake PLUS Server: exit 0 with K valid frames (the
--json lines parsed strictly), 1 with fewer, 3 when nothing (or nothing valid) came or nothing
listens, 2 for bad arguments; readable output; every option's default in --help.

Servers listen on 127.0.0.1, port 0, and stop by themselves; every run has a short --timeout."""

from __future__ import annotations

import itertools
import json
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from trackloop.cli import main
from trackloop.geometry import pose_from_rotvec
from trackloop.hardware.igtl import IgtlError, Message, encode_status, encode_transform
from trackloop.hardware.transport import IgtlServer, IgtlStream

TOOL = pose_from_rotvec([0.1, -0.2, 0.3], [10.0, 20.0, 300.0])
T0 = 1_700_000_000.0


class Plus:
    """A fake PLUS Server: ``frame(n)`` -> (device, T, TransformStatus) or None (send a
    keep-alive), every 10 ms, in version 2 once the client sent version 2; at most ``limit``
    frames; stops by itself after ``max_s``."""

    def __init__(
        self,
        frame: Callable[[int], tuple[str, Any, str] | None],
        limit: int = 10_000,
        max_s: float = 6.0,
    ) -> None:
        self.frame = frame
        self.limit = limit
        self.v2: set[IgtlStream] = set()
        self.server = IgtlServer("127.0.0.1", 0, on_message=self._got, poll_s=0.02)
        self.port = self.server.port
        self._stop = threading.Event()
        self._end = time.monotonic() + max_s
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _got(self, stream: IgtlStream, msg: Message) -> None:
        if msg.version == 2:
            self.v2.add(stream)

    def _run(self) -> None:
        n = 0
        while not self._stop.is_set() and time.monotonic() < self._end:
            clients = [c for c in self.server.clients if c in self.v2]  # after the handshake
            if clients and n < self.limit:
                item = self.frame(n)
                t = T0 + n * 0.01
                if item is None:
                    wire = encode_status("", 1, t)
                else:
                    dev, T, status = item
                    meta = {"TransformStatus": status}
                    wire = encode_transform(
                        dev, T, t, version=2, metadata=meta, allow_nonfinite=True
                    )
                for c in clients:
                    try:
                        c.send(wire, 0.2)
                    except IgtlError:
                        c.close()
                n += 1
            time.sleep(0.01)

    def __enter__(self) -> Plus:
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.server.close()


def run_cli(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def strict_json(text: str):
    def refuse(constant):
        raise AssertionError(f"{constant} in the JSON output")

    return json.loads(text, parse_constant=refuse)


def test_k_valid_frames_exit_0_json(capsys):
    with Plus(lambda n: ("ToolToTracker", TOOL, "OK")) as plus:
        t = time.monotonic()
        code, out, err = run_cli(
            ["tracker-check", "--port", str(plus.port), "--count", "5", "--json", "--timeout", "3"],
            capsys,
        )
        elapsed = time.monotonic() - t
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 5 and err == ""
    rows = [strict_json(line) for line in lines]
    expected = np.asarray(TOOL, dtype=np.float32).astype(np.float64)
    stamps = []
    for row in rows:
        assert set(row) == {"device", "valid", "reason", "T", "timestamp"}
        assert row["device"] == "ToolToTracker" and row["valid"] is True
        assert row["reason"] is None
        np.testing.assert_array_equal(np.array(row["T"]), expected)
        stamps.append(row["timestamp"])
    assert all(b > a for a, b in itertools.pairwise(stamps))  # new frames only
    assert elapsed < 2.0


def test_human_output_shows_the_pose_with_3_decimals(capsys):
    with Plus(lambda n: ("ToolToTracker", TOOL, "OK")) as plus:
        code, out, _ = run_cli(
            ["tracker-check", "--port", str(plus.port), "--count", "2", "--timeout", "3"], capsys
        )
    assert code == 0
    assert "frame 1  ToolToTracker  valid  timestamp 1700000000." in out
    assert f"{TOOL[0, 3]:10.3f}" in out and f"{TOOL[2, 3]:.3f}" in out
    assert "2 valid frames of ToolToTracker (server speaks OpenIGTLink v2)" in out


def test_fewer_valid_frames_exit_1(capsys):
    with Plus(lambda n: ("ToolToTracker", TOOL, "OK"), limit=3) as plus:
        code, out, err = run_cli(
            [
                "tracker-check",
                "--port",
                str(plus.port),
                "--count",
                "5",
                "--json",
                "--timeout",
                "0.6",
            ],
            capsys,
        )
    assert code == 1
    assert len(out.strip().splitlines()) == 3
    (line,) = err.strip().splitlines()
    assert "only 3 of 5 valid frames of ToolToTracker within 0.6 s" in line


def test_invalid_frames_are_shown_with_why_and_null_not_nan(capsys):
    nan = np.full((4, 4), np.nan)
    nan[3] = [0.0, 0.0, 0.0, 1.0]

    def frame(n):
        return (
            ("ToolToTracker", np.eye(4), "OUT_OF_VIEW") if n % 2 else ("ToolToTracker", nan, "OK")
        )

    with Plus(frame) as plus:
        code, out, err = run_cli(
            [
                "tracker-check",
                "--port",
                str(plus.port),
                "--count",
                "2",
                "--json",
                "--timeout",
                "0.4",
            ],
            capsys,
        )
    assert code == 3
    rows = [strict_json(line) for line in out.strip().splitlines()]
    assert rows and all(r["valid"] is False for r in rows)
    reasons = {r["reason"].split(":")[0] for r in rows}
    assert reasons == {"TransformStatus OUT_OF_VIEW", "refused"}
    refused = next(r for r in rows if r["reason"].startswith("refused"))
    assert refused["T"][0] == [None, None, None, None] and refused["T"][3] == [0, 0, 0, 1]
    (line,) = err.strip().splitlines()
    assert "no valid frame of ToolToTracker" in line and "not valid" in line


def test_nothing_sent_exit_3_one_line(capsys):
    with Plus(lambda n: None) as plus:  # keep-alives only
        t = time.monotonic()
        code, out, err = run_cli(
            ["tracker-check", "--port", str(plus.port), "--timeout", "0.3", "--json"], capsys
        )
        elapsed = time.monotonic() - t
    assert code == 3 and out == ""
    (line,) = err.strip().splitlines()
    assert line.startswith("trackloop tracker-check: no frame of ToolToTracker from 127.0.0.1:")
    assert 0.3 <= elapsed < 1.5


def test_wrong_tool_name_lists_what_was_seen(capsys):
    with Plus(lambda n: ("StylusToTracker", TOOL, "OK")) as plus:
        code, _, err = run_cli(
            ["tracker-check", "--port", str(plus.port), "--timeout", "0.3"], capsys
        )
    assert code == 3
    assert "other transforms seen: StylusToTracker" in err


def test_nothing_listening_exit_3_one_line(capsys):
    with Plus(lambda n: None) as plus:
        port = plus.port
    code, out, err = run_cli(["tracker-check", "--port", str(port), "--timeout", "0.5"], capsys)
    assert code == 3 and out == ""
    (line,) = err.strip().splitlines()
    assert "cannot connect to 127.0.0.1" in line and "no frame read" in line


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--port", "0"], "argument --port: expected a port in 1..65535"),
        (["--port", "x"], "argument --port: expected a port number"),
        (["--count", "0"], "argument --count: expected a whole number in 1..100,000"),
        (["--timeout", "-1"], "argument --timeout: expected a positive number"),
        (["--timeout", "nan"], "argument --timeout: expected a finite number"),
        (["--tool", ""], "argument --tool: expected a printable ASCII device name"),
        (["--frames", "3"], "unrecognized arguments: --frames 3"),
    ],
)
def test_bad_arguments_exit_2_one_line(args, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["tracker-check", *args])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert exc.value.code == 2 and "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith("trackloop") and ": error: " in lines[0]
    assert message in lines[0]


def test_help_shows_every_default(capsys):
    with pytest.raises(SystemExit):
        main(["tracker-check", "--help"])
    out = capsys.readouterr().out
    for default in (
        "(default 127.0.0.1)",
        "(default 18944)",
        "(default ToolToTracker)",
        "(default 10)",
        "(default 5.0)",
        "(default off)",
    ):
        assert default in " ".join(out.split()), default
