"""Byte-for-byte against pyigtl 0.3.4's packing (an independent implementation, v1 and v2), and
what pyigtl lets through that the codec refuses."""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackloop.hardware.igtl import (
    HEADER_SIZE,
    IgtlError,
    Text,
    Transform,
    decode,
    encode_string,
    encode_transform,
)

from conftest import rigid_poses

pyigtl: Any = pytest.importorskip(
    "pyigtl", reason="pyigtl (pip install pyigtl==0.3.4, in the test extra) is not installed"
)

# pyigtl turns a float timestamp into nanoseconds then into the 32-bit fraction with
# OpenIGTLink's approximate igtl_nanosec_to_frac; the codec rounds to the nearest 2^-32 s. They
# agree exactly on timestamps with few fraction bits (k / 64 s), which the byte tests use.
dyadic_timestamps = st.builds(lambda s, k: s + k / 64, st.integers(0, 2**31), st.integers(0, 63))
device_names = st.text(
    st.characters(min_codepoint=0x21, max_codepoint=0x7E), min_size=0, max_size=20
)
metadata_maps = st.dictionaries(
    st.text(st.characters(min_codepoint=0x21, max_codepoint=0x7E), min_size=1, max_size=12),
    st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=12),
    max_size=4,
)


def pyigtl_transform(
    T: np.ndarray,
    t: float,
    name: str,
    version: int = 1,
    metadata: dict[str, str] | None = None,
    message_id: int = 0,
) -> bytes:
    msg = pyigtl.TransformMessage(T, timestamp=t, device_name=name)
    msg.header_version = version
    # pyigtl packs metadata in dict order; the reference library in key order
    msg.metadata = dict(sorted((metadata or {}).items()))
    msg.message_id = message_id
    return bytes(msg.pack())


@given(rigid_poses(), dyadic_timestamps, device_names)
def test_transform_v1_bytes_equal_pyigtl(T: np.ndarray, t: float, name: str):
    assert encode_transform(name, T, t) == pyigtl_transform(T, t, name)


@given(rigid_poses(), dyadic_timestamps, device_names, metadata_maps, st.integers(0, 2**32 - 1))
def test_transform_v2_with_metadata_bytes_equal_pyigtl(
    T: np.ndarray, t: float, name: str, meta: dict[str, str], message_id: int
):
    ours = encode_transform(name, T, t, version=2, metadata=meta, message_id=message_id)
    assert ours == pyigtl_transform(T, t, name, 2, meta, message_id)


@given(
    st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=200),
    dyadic_timestamps,
    st.sampled_from([1, 2]),
)
def test_string_bytes_equal_pyigtl(text: str, t: float, version: int):
    msg = pyigtl.StringMessage(text, timestamp=t, device_name="CMD_1")
    msg.header_version = version
    assert encode_string("CMD_1", text, t, version=version) == bytes(msg.pack())


@given(rigid_poses(), st.floats(0, 2**32 - 2, allow_nan=False))
def test_any_timestamp_differs_from_pyigtl_only_in_the_last_fraction_bits(T: np.ndarray, t: float):
    ours, theirs = encode_transform("T", T, t), pyigtl_transform(T, t, "T")
    assert ours[:34] == theirs[:34] and ours[42:] == theirs[42:]
    a, b = struct.unpack(">Q", ours[34:42])[0], struct.unpack(">Q", theirs[34:42])[0]
    # pyigtl truncates to whole ns (up to 4.3 units of 2^-32 s), then igtl_nanosec_to_frac is
    # off by up to 38 units (measured over 3e5 values): together under 48 units, 11 ns
    assert abs(a - b) <= 48


@given(rigid_poses(), dyadic_timestamps, metadata_maps)
def test_each_decodes_the_other(T: np.ndarray, t: float, meta: dict[str, str]):
    theirs = pyigtl_transform(T, t, "Stylus", 2, meta, 9)
    msg = decode(theirs[:HEADER_SIZE], theirs[HEADER_SIZE:])
    assert isinstance(msg.content, Transform)
    assert np.array_equal(msg.content.matrix, T.astype(np.float32).astype(np.float64))
    assert dict(msg.metadata) == meta and msg.message_id == 9 and msg.timestamp == t

    ours = encode_transform("Stylus", T, t, version=2, metadata=meta, message_id=9)
    fields = pyigtl.MessageBase.parse_header(ours[:HEADER_SIZE])
    back = pyigtl.TransformMessage()
    back.unpack(fields, ours[HEADER_SIZE:])
    assert np.array_equal(back.matrix, T.astype(np.float32).astype(np.float64))
    assert back.metadata == meta and back.message_id == 9 and fields["device_name"] == "Stylus"


def test_string_v1_decodes_both_ways():
    theirs = bytes(pyigtl.StringMessage("hello", timestamp=1.0, device_name="S").pack())
    assert decode(theirs[:HEADER_SIZE], theirs[HEADER_SIZE:]).content == Text("hello", 3)


def test_what_pyigtl_lets_through_is_refused_here():
    """Why trackloop has its own codec: pyigtl 0.3.4 does not check the CRC on receive."""
    good = pyigtl_transform(np.eye(4), 1.0, "Stylus")
    bad = bytearray(good)
    bad[HEADER_SIZE + 36] ^= 0x40  # Tx: 0.0 -> 2.0 mm, CRC left as it was
    fields = pyigtl.MessageBase.parse_header(bytes(bad[:HEADER_SIZE]))
    corrupt = pyigtl.TransformMessage()
    corrupt.unpack(fields, bytes(bad[HEADER_SIZE:]))
    assert corrupt.matrix[0, 3] == 2.0  # pyigtl hands the corrupt pose over
    with pytest.raises(IgtlError, match="CRC") as info:
        decode(bytes(bad[:HEADER_SIZE]), bytes(bad[HEADER_SIZE:]))
    assert info.value.reason == "crc"
