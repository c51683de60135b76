"""The OpenIGTLink codec: CRC-64, timestamps, round trips of every message kind, and the bytes of
the reference C++ library (golden vectors, so these run without it; test_igtl_cpp.py checks the
same against the library live)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackloop.errors import InputError, TrackloopError
from trackloop.hardware import igtl
from trackloop.hardware.igtl import (
    HEADER_SIZE,
    IgtlError,
    Raw,
    Request,
    Status,
    Text,
    Transform,
    crc64,
    decode,
    decode_transform,
    encode_message,
    encode_request,
    encode_status,
    encode_string,
    encode_transform,
    fixed_to_timestamp,
    timestamp_to_fixed,
)

from conftest import rigid_poses


def split(wire: bytes) -> tuple[bytes, bytes]:
    return wire[:HEADER_SIZE], wire[HEADER_SIZE:]


def roundtrip(wire: bytes) -> igtl.Message:
    return decode(*split(wire))


def crc64_bitwise(data: bytes) -> int:
    """CRC-64/ECMA-182 bit by bit, straight from its definition (the table-free reference)."""
    poly, crc = 0x42F0E1EBA9EA3693, 0
    for byte in data:
        crc ^= byte << 56
        for _ in range(8):
            crc = ((crc << 1) ^ poly) if crc >> 63 else crc << 1
            crc &= (1 << 64) - 1
    return crc


# ---------------------------------------------------------------------------------------------
# CRC-64/ECMA-182
# ---------------------------------------------------------------------------------------------


def test_crc64_check_values():
    assert crc64(b"123456789") == 0x6C40DF5F0B497347  # the catalogue's check value
    assert crc64(b"") == 0
    assert crc64(b"\0" * 100) == 0  # init 0, no final xor


@given(st.binary(max_size=300), st.binary(max_size=50))
def test_crc64_table_matches_bitwise_definition_and_continues(a: bytes, b: bytes):
    assert crc64(a) == crc64_bitwise(a)
    assert crc64(b, crc64(a)) == crc64(a + b)


def test_crc64_golden_value_of_the_reference_library():
    # body and CRC of the TRANSFORM packed by libOpenIGTLink below (GOLDEN_TRANSFORM)
    wire = bytes.fromhex(GOLDEN_TRANSFORM)
    assert crc64(wire[HEADER_SIZE:]) == int.from_bytes(wire[50:58], "big")


# ---------------------------------------------------------------------------------------------
# Timestamps
# ---------------------------------------------------------------------------------------------


def test_timestamp_fixed_point():
    assert timestamp_to_fixed(0.0) == 0
    assert timestamp_to_fixed(1.5) == (1 << 32) | (1 << 31)
    assert timestamp_to_fixed(1700000000.25) == (1700000000 << 32) | (1 << 30)
    assert fixed_to_timestamp((7 << 32) | (3 << 30)) == 7.75
    # a fraction that rounds up to a whole second carries into the seconds
    assert timestamp_to_fixed(2.0 - 2.0**-40) == 2 << 32
    assert timestamp_to_fixed(np.float32(0.5)) == 1 << 31  # type: ignore[arg-type]


@given(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1))
def test_timestamp_round_trip(sec: int, frac: int):
    t = fixed_to_timestamp((sec << 32) | frac)
    back = timestamp_to_fixed(t)
    # float64 keeps 52 bits: the round trip is exact up to the float's resolution at sec
    resolution = max(1, round(math.ulp(float(sec) + 1.0) * 2**32))
    assert abs(back - ((sec << 32) | frac)) <= resolution
    assert fixed_to_timestamp(timestamp_to_fixed(t)) == t


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf, 2.0**32, True, "1.0", None])
def test_timestamp_refused(bad: object):
    with pytest.raises(InputError, match="timestamp"):
        timestamp_to_fixed(bad)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# Golden vectors: bytes packed by libOpenIGTLink 1.11 (Debian libopenigtlink-dev), captured with
# tests/cpp/igtl_peer (pack-* modes); test_igtl_cpp.py repeats these against the library.
# ---------------------------------------------------------------------------------------------

GOLDEN_T = np.array(
    [
        [0.36, 0.48, -0.8, 12.5],
        [-0.8, 0.6, 0.0, -7.25],
        [0.48, 0.64, 0.6, 300.125],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
GOLDEN_TRANSFORM = (  # "ToolToTracker", sec 1700000000, frac 2^30
    "00015452414e53464f524d000000546f6f6c546f547261636b6572000000000000006553f100400000000000"
    "000000000030f2b3594a25f7a6043eb851ecbf4ccccd3ef5c28f3ef5c28f3f19999a3f23d70abf4ccccd0000"
    "00003f19999a41480000c0e8000043961000"
)
GOLDEN_KEEPALIVE = (  # StatusMessage::New(), SetCode(STATUS_OK), Pack(): PLUS's keep-alive
    "0001535441545553000000000000000000000000000000000000000000000000000000000000000000000000"
    "00000000001f4eb66a467286afa6000100000000000000000000000000000000000000000000000000000000"
    "00"
)
GOLDEN_STATUS = (  # "Tracker", code 13, subcode -5, "NOT_READY", "warming up"
    "0001535441545553000000000000547261636b6572000000000000000000000000006553f100000000000000"
    "000000000029fd196b515c3856b2000dfffffffffffffffb4e4f545f52454144590000000000000000000000"
    "7761726d696e6720757000"
)
GOLDEN_STRING = (  # "CMD_0001", sec 1700000000, frac 2^31, UTF-8 "héllo"
    "0001535452494e47000000000000434d445f303030310000000000000000000000006553f100800000000000"
    "00000000000aa037bda8975dde5b006a000668c3a96c6c6f"
)
GOLDEN_GET_STATUS = (
    "00014745545f5354415455530000000000000000000000000000000000000000000000000000000000000000"
    "0000000000000000000000000000"
)
GOLDEN_NAME20 = (  # a 20-character device name fills the field, no NUL
    "00015452414e53464f524d000000313233343536373839303132333435363738393000000001000000010000"
    "000000000030b5a225f8f462b3d73f8000000000000000000000000000003f80000000000000000000000000"
    "00003f800000000000000000000000000000"
)


def test_bytes_equal_the_reference_library_transform():
    wire = encode_transform("ToolToTracker", GOLDEN_T, timestamp=1700000000.25)
    assert wire.hex() == GOLDEN_TRANSFORM
    msg = roundtrip(wire)
    assert np.array_equal(msg.content.matrix, GOLDEN_T.astype(np.float32).astype(np.float64))  # type: ignore[union-attr]
    name20 = encode_transform("12345678901234567890", np.eye(4), timestamp=1 + 2.0**-32)
    assert name20.hex() == GOLDEN_NAME20
    assert roundtrip(name20).device == "12345678901234567890"


def test_bytes_equal_the_reference_library_status_string_query():
    assert encode_status("", 1, 0.0).hex() == GOLDEN_KEEPALIVE
    wire = encode_status(
        "Tracker", 13, 1700000000.0, subcode=-5, error_name="NOT_READY", message="warming up"
    )
    assert wire.hex() == GOLDEN_STATUS
    assert encode_string("CMD_0001", "héllo", 1700000000.5).hex() == GOLDEN_STRING
    assert encode_request("GET_STATUS", "", 0.0).hex() == GOLDEN_GET_STATUS


def test_keepalive_of_plus_decodes_as_ok_status():
    msg = roundtrip(bytes.fromhex(GOLDEN_KEEPALIVE))
    assert (msg.type, msg.device, msg.header.body_size) == ("STATUS", "", 31)
    assert msg.content == Status(1, 0, "", "")
    assert isinstance(msg.content, Status) and msg.content.ok and msg.content.name == "OK"
    status = roundtrip(bytes.fromhex(GOLDEN_STATUS)).content
    assert status == Status(13, -5, "NOT_READY", "warming up")
    assert isinstance(status, Status) and status.name == "device not ready" and not status.ok


# ---------------------------------------------------------------------------------------------
# Round trips
# ---------------------------------------------------------------------------------------------


@given(rigid_poses(), st.sampled_from([1, 2]), st.integers(0, 2**32 - 1))
def test_transform_round_trip_is_the_float32_pose(T: np.ndarray, version: int, frac: int):
    t = fixed_to_timestamp((1700000000 << 32) | (frac & ~0x3FF))  # exactly representable
    meta = {"TransformStatus": "OK", "TransformValid": "1"} if version == 2 else None
    msg = roundtrip(encode_transform("StylusToTracker", T, t, version=version, metadata=meta))
    assert isinstance(msg.content, Transform)
    M = msg.content.matrix
    assert M.dtype == np.float64 and M.shape == (4, 4)
    assert np.array_equal(M, T.astype(np.float32).astype(np.float64))
    assert np.array_equal(M[3], [0, 0, 0, 1]) and msg.content.finite
    assert msg.timestamp == t and msg.version == version
    assert msg.transform_status == ("OK" if version == 2 else None)
    assert dict(msg.metadata) == (meta or {})


def test_transform_content_layout_is_columns_then_translation():
    T = np.eye(4)
    T[:3, :3] = np.arange(1, 10).reshape(3, 3)  # not a rotation: the codec does not care
    T[:3, 3] = [10, 11, 12]
    content = split(encode_transform("x", T, 0.0))[1]
    assert struct.unpack(">12f", content) == (1, 4, 7, 2, 5, 8, 3, 6, 9, 10, 11, 12)
    assert np.array_equal(decode_transform(content), T)


def test_nonfinite_transform_is_decoded_and_flagged_not_refused():
    T = np.eye(4)
    T[0, 3] = np.nan
    with pytest.raises(InputError, match="finite"):
        encode_transform("Stylus", T, 0.0)
    msg = roundtrip(encode_transform("Stylus", T, 0.0, allow_nonfinite=True))
    assert isinstance(msg.content, Transform) and not msg.content.finite
    assert np.isnan(msg.content.matrix[0, 3])


def test_v2_metadata_message_id_and_layout():
    meta = {"b": "2", "a": "1", "TransformStatus": "OUT_OF_VIEW", "unicode": "µm"}
    wire = encode_transform("Tool", np.eye(4), 3.0, version=2, metadata=meta, message_id=77)
    body = split(wire)[1]
    ext, mh, md, mid = struct.unpack_from(">HHII", body)
    assert (ext, mid) == (12, 77)
    assert mh == 2 + 8 * 4 and md == sum(len(k.encode()) + len(v.encode()) for k, v in meta.items())
    assert len(body) == 12 + 48 + mh + md
    # entries and bytes in key order (as the reference library's std::map packs them)
    entries = body[12 + 48 + 2 : 12 + 48 + mh]
    keys = body[12 + 48 + mh :]
    assert keys.startswith(b"TransformStatusOUT_OF_VIEWa1b2unicode")
    assert struct.unpack_from(">HHI", entries, 8 * 3) == (7, 106, 3)  # "unicode": UTF-8 "µm"
    msg = roundtrip(wire)
    assert dict(msg.metadata) == meta and msg.message_id == 77
    with pytest.raises(TypeError):
        msg.metadata["a"] = "x"  # type: ignore[index]


def test_v2_without_metadata_has_an_empty_metadata_header():
    body = split(encode_status("", 1, 0.0, version=2))[1]
    assert struct.unpack_from(">HHII", body) == (12, 2, 0, 0)
    assert body[-2:] == b"\0\0"
    assert roundtrip(encode_request("GET_STATUS", "", 0.0, version=2)).content == Request(
        "GET", "STATUS"
    )


def test_long_device_names_go_to_metadata_in_v2_and_are_refused_in_v1():
    name = "StylusTipToReferenceFrame"  # 25 characters
    msg = roundtrip(encode_transform(name, np.eye(4), 0.0, version=2))
    assert msg.header.device == name[:20]
    assert msg.device == name and msg.metadata["IGTL_DEVICE_NAME"] == name
    with pytest.raises(InputError, match="20"):
        encode_transform(name, np.eye(4), 0.0)
    with pytest.raises(InputError, match="IGTL_DEVICE_NAME"):
        encode_transform(name, np.eye(4), 0.0, version=2, metadata={"IGTL_DEVICE_NAME": "other"})


def test_status_round_trip_every_code():
    for code, name in igtl.STATUS_CODES.items():
        for version in (1, 2):
            wire = encode_status("Robot", code, 1.0, 2**40, "ERR", "état", version=version)
            msg = roundtrip(wire)
            assert msg.content == Status(code, 2**40, "ERR", "état")
            assert isinstance(msg.content, Status) and msg.content.name == name


def test_string_round_trip():
    for text in ["", "<Command Name='StartRecording' />", "crème brûlée"]:
        for version in (1, 2):
            msg = roundtrip(encode_string("CMD_1", text, 2.0, version=version))
            assert isinstance(msg.content, Text) and msg.content.text == text
            assert msg.content.encoding == (3 if text.isascii() else 106)
    assert roundtrip(encode_string("x", "abc", 0, encoding=106)).content == Text("abc", 106)


def test_requests_and_unknown_types():
    for type_ in ["GET_STATUS", "GET_TRANS", "STP_TDATA"]:
        msg = roundtrip(encode_request(type_, "Tracker", 0.0))
        assert msg.content == Request(type_[:3], type_[4:], b"")
    stt = roundtrip(encode_message("STT_TDATA", "", struct.pack(">I32s", 50, b"RAS"), 0.0))
    assert isinstance(stt.content, Request) and stt.content.prefix == "STT"
    assert len(stt.content.payload) == 36
    image = roundtrip(encode_message("IMAGE", "US", b"\x01\x02\x03", 0.0, version=2))
    assert image.content == Raw(b"\x01\x02\x03") and image.type == "IMAGE"


def test_message_values_are_frozen_and_errors_are_trackloop_errors():
    msg = roundtrip(encode_status("", 1, 0.0))
    with pytest.raises(AttributeError):
        msg.device = "x"  # type: ignore[misc]
    err = IgtlError("crc", "text")
    assert isinstance(err, TrackloopError) and err.reason == "crc" and str(err) == "text"
    closed = igtl.ConnectionClosed("gone", mid_message=True)
    assert closed.reason == "closed" and closed.mid_message
    import pickle

    again = pickle.loads(pickle.dumps(closed))
    assert (type(again), str(again), again.mid_message) == (igtl.ConnectionClosed, "gone", True)


# ---------------------------------------------------------------------------------------------
# Encoder refusals (values the wire cannot carry)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"T": np.eye(3)}, "4x4"),
        ({"T": np.full((4, 4), "a")}, "4x4"),
        ({"T": 2 * np.eye(4)}, "last row"),
        ({"T": np.diag([1e39, 1, 1, 1])}, "float32"),
        ({"device": "Stylus\n"}, "printable ASCII"),
        ({"device": "Stÿlus"}, "printable ASCII"),
        ({"version": 3}, "version"),
        ({"metadata": {"a": "b"}}, "version 1"),
        ({"message_id": 5}, "version 1"),
        ({"version": 2, "message_id": 2**32}, "message_id"),
        ({"version": 2, "metadata": {"": "b"}}, "metadata key"),
        ({"version": 2, "metadata": {"a": 1}}, "metadata value"),
    ],
)
def test_encode_transform_refuses(kwargs: dict, match: str):
    args: dict = {"device": "Stylus", "T": np.eye(4), "timestamp": 0.0} | kwargs
    with pytest.raises(InputError, match=match):
        encode_transform(**args)


def test_other_encoders_refuse():
    with pytest.raises(InputError, match="status code"):
        encode_status("", 20, 0.0)
    with pytest.raises(InputError, match="subcode"):
        encode_status("", 1, 0.0, subcode=2**63)
    with pytest.raises(InputError, match="error name"):
        encode_status("", 1, 0.0, error_name="x" * 21)
    with pytest.raises(InputError, match="NUL"):
        encode_status("", 1, 0.0, message="a\0b")
    with pytest.raises(InputError, match="ASCII"):
        encode_string("", "é", 0.0, encoding=3)
    with pytest.raises(InputError, match="65535"):
        encode_string("", "x" * 65536, 0.0)
    with pytest.raises(InputError, match="encoding"):
        encode_string("", "x", 0.0, encoding=4)
    with pytest.raises(InputError, match="GET_"):
        encode_request("TRANSFORM", "", 0.0)
    with pytest.raises(InputError, match="message type"):
        encode_message("A VERY LONG TYPE", "", b"", 0.0)
    with pytest.raises(InputError, match="spaces"):
        encode_message("A B", "", b"", 0.0)
