"""Interop with the reference C++ library (libOpenIGTLink, Debian's libopenigtlink-dev 1.11),
through the peer program tests/cpp/igtl_peer.cxx: the library's bytes equal ours, the library's
messages decode here to the same values, and ours pass the library's CRC check and decode there
to the same values.

Library 1.11 packs header version 1 only; for version 2 the peer wraps the library's content in
the OpenIGTLink 3 extended header and metadata (see igtl_peer.cxx), so the v2 checks here test
framing and CRC against the library and the layout against the peer, and test_igtl_pyigtl.py
checks the v2 layout byte for byte against pyigtl.

Without the library (or g++) these tests skip, saying why (``bash .ci/install-openigtlink``
installs both); with ``TRACKLOOP_REQUIRE_IGTL_CPP=1`` they fail instead.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from trackloop.hardware.igtl import (
    Message,
    Transform,
    encode_request,
    encode_status,
    encode_string,
    encode_transform,
    fixed_to_timestamp,
    timestamp_to_fixed,
)
from trackloop.hardware.transport import IgtlServer, IgtlStream, connect

REPO = Path(__file__).resolve().parents[2]
BUILD = REPO / "tests" / "cpp" / "build.sh"
TIMEOUT_S = 20.0  # every peer run, whatever happens


def _unavailable(reason: str) -> None:
    message = f"OpenIGTLink C++ interop tests skipped: {reason}"
    if os.environ.get("TRACKLOOP_REQUIRE_IGTL_CPP") == "1":
        pytest.fail(message + " (TRACKLOOP_REQUIRE_IGTL_CPP=1)")
    warnings.warn(message, stacklevel=2)
    pytest.skip(message)


@pytest.fixture(scope="session")
def peer(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The peer built against the installed library, once per session, in a temporary folder."""
    out = tmp_path_factory.mktemp("igtl_peer")
    try:
        run = subprocess.run(
            ["bash", str(BUILD), str(out)], check=False, capture_output=True, text=True, timeout=180
        )
    except FileNotFoundError:
        _unavailable("bash not found to run tests/cpp/build.sh")
    if run.returncode == 3:
        _unavailable(run.stderr.strip())
    assert run.returncode == 0, f"tests/cpp/build.sh failed:\n{run.stderr}"
    return out / "igtl_peer"


def raw_time(sec: int, frac: int) -> float:
    """The float seconds that the codec sends as exactly (sec, frac)."""
    t = fixed_to_timestamp((sec << 32) | frac)
    assert timestamp_to_fixed(t) == (sec << 32) | frac
    return t


def f32(values: Any) -> list[str]:
    return [repr(float(v)) for v in np.asarray(values, dtype=np.float32).ravel()]


def run_peer(peer: Path, *args: object) -> str:
    run = subprocess.run(
        [str(peer), *map(str, args)], check=False, capture_output=True, text=True, timeout=TIMEOUT_S
    )
    assert run.returncode == 0, f"igtl_peer {args[0]} failed: {run.stderr}"
    return run.stdout.strip()


def poses(n: int, seed: int = 3) -> list[np.ndarray]:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    out = []
    rotations = Rotation.random(n, random_state=seed).as_matrix()
    for R, t in zip(rotations, rng.uniform(-400, 400, (n, 3)), strict=True):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        out.append(T)
    return out


# ---------------------------------------------------------------------------------------------
# The library's bytes are ours
# ---------------------------------------------------------------------------------------------


def test_transform_bytes_equal_the_library(peer: Path):
    for i, T in enumerate(poses(12)):
        sec, frac = 1700000000 + i, (i * 0x12345) << 10
        name = ["Stylus", "", "ToolToTracker", "12345678901234567890"][i % 4]
        theirs = run_peer(peer, "pack-transform", name, sec, frac, *f32(T[:3]))
        assert encode_transform(name, T, raw_time(sec, frac)).hex() == theirs, (i, name)


def test_status_string_query_bytes_equal_the_library(peer: Path):
    for code in range(20):
        theirs = run_peer(peer, "pack-status", "Robot", 5, 7 << 20, code, -code, f"E{code}", "msg")
        ours = encode_status("Robot", code, raw_time(5, 7 << 20), -code, f"E{code}", "msg")
        assert ours.hex() == theirs, code
    assert encode_status("", 1, 0.0).hex() == run_peer(peer, "pack-status", "", 0, 0, 1, 0, "", "")
    for text, enc in [("", 3), ("<Command Name='Start'/>", 3), ("Grüße", 106)]:
        theirs = run_peer(peer, "pack-string", "CMD_7", 9, 1 << 31, enc, text)
        assert encode_string("CMD_7", text, 9.5, encoding=enc).hex() == theirs, text
    for type_ in ["GET_STATUS", "GET_TRANS", "STP_TDATA"]:
        theirs = run_peer(peer, "pack-query", type_, "Tracker", 3, 1 << 30)
        assert encode_request(type_, "Tracker", 3.25).hex() == theirs, type_


# ---------------------------------------------------------------------------------------------
# The library sends, we decode
# ---------------------------------------------------------------------------------------------


def collect(server_queue: queue.Queue[Message], n: int) -> list[Message]:
    return [server_queue.get(timeout=TIMEOUT_S) for _ in range(n)]


def test_library_client_sends_transforms_to_our_server(peer: Path):
    got: queue.Queue[Message] = queue.Queue()

    def on_message(stream: IgtlStream, msg: Message) -> None:
        got.put(msg)

    T = poses(1, seed=11)[0]
    sec, frac = 1700000123, 0x40000000
    with IgtlServer(on_message=on_message) as server:
        run_peer(
            peer,
            "send-transform",
            "127.0.0.1",
            server.port,
            "StylusToTracker",
            1,
            3,
            sec,
            frac,
            *f32(T[:3]),
        )
        v1 = collect(got, 3)
        run_peer(
            peer,
            "send-transform",
            "127.0.0.1",
            server.port,
            "StylusToTracker",
            2,
            3,
            sec,
            frac,
            *f32(T[:3]),
            "TransformStatus=OUT_OF_VIEW",
            "TransformValid=0",
            "Z=last",
        )
        v2 = collect(got, 3)
    expected = T.astype(np.float32).astype(np.float64)
    for i, msg in enumerate(v1 + v2):
        assert isinstance(msg.content, Transform)
        assert np.array_equal(msg.content.matrix, expected)
        assert msg.device == "StylusToTracker"
        assert msg.header.timestamp_raw == (sec << 32) | (frac + i % 3)
    assert [m.version for m in v1 + v2] == [1, 1, 1, 2, 2, 2]
    assert [m.message_id for m in v2] == [0, 1, 2]
    for msg in v2:
        assert dict(msg.metadata) == {
            "TransformStatus": "OUT_OF_VIEW",
            "TransformValid": "0",
            "Z": "last",
        }
        assert msg.transform_status == "OUT_OF_VIEW"


# ---------------------------------------------------------------------------------------------
# We send, the library decodes
# ---------------------------------------------------------------------------------------------


def test_our_messages_pass_the_library_crc_check_and_decode_to_the_same_values(peer: Path):
    T = poses(1, seed=5)[0]
    meta = {"TransformStatus": "OK", "TransformValid": "1"}
    wires = [
        encode_transform("Stylus", T, raw_time(10, 1 << 31)),
        encode_transform(
            "Stylus", T, raw_time(11, 1 << 30), version=2, metadata=meta, message_id=42
        ),
        encode_status("Tracker", 13, 1.0, -5, "NOT_READY", "warming up"),
        encode_status("Tracker", 1, 2.0, version=2, metadata={"a": "b"}),
        encode_status("", 1, 0.0),  # PLUS's keep-alive
        encode_string("CMD_1", "<Command Name='Start'/>", 3.0),
        encode_string("CMD_2", "Grüße", 4.0, version=2),
        encode_request("GET_STATUS", "", 5.0),
    ]
    corrupt = bytearray(encode_transform("Stylus", T, 6.0))
    corrupt[-1] ^= 1
    wires.append(bytes(corrupt))

    proc = subprocess.Popen(
        [str(peer), "receive", "127.0.0.1", "0", str(len(wires)), "5000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first, "igtl_peer receive did not start (see its stderr)"
        port = json.loads(first)["listening"]
        with connect("127.0.0.1", port, timeout_s=5.0) as stream:
            for wire in wires:
                stream.send(wire, timeout_s=5.0)
            out, err = proc.communicate(timeout=TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
    assert proc.returncode == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    assert len(lines) == len(wires)
    assert [d["crc_ok"] for d in lines] == [True] * (len(wires) - 1) + [False]

    t1, t2, s1, s2, keep, str1, str2, get, _ = lines
    for d in (t1, t2):
        assert d["type"] == "TRANSFORM" and d["device"] == "Stylus"
        # the peer prints float32 with 9 significant digits: exact once read back as float32
        assert np.array_equal(np.array(d["matrix"], dtype=np.float32), T.astype(np.float32))
    assert (t1["version"], t1["sec"], t1["frac"]) == (1, 10, 1 << 31)
    assert (t2["version"], t2["sec"], t2["frac"], t2["message_id"]) == (2, 11, 1 << 30, 42)
    assert t2["metadata"] == meta
    assert s1["status"] == {
        "code": 13,
        "subcode": -5,
        "error_name": "NOT_READY",
        "message": "warming up",
    }
    assert s2["status"]["code"] == 1 and s2["metadata"] == {"a": "b"} and s2["version"] == 2
    assert keep["status"] == {"code": 1, "subcode": 0, "error_name": "", "message": ""}
    assert str1["string"] == {"encoding": 3, "text": "<Command Name='Start'/>"}
    assert str2["string"] == {"encoding": 106, "text": "Grüße"} and str2["metadata"] == {}
    assert (get["type"], get["body_size"]) == ("GET_STATUS", 0)
