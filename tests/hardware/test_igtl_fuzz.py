"""Malformed input never crashes, never hangs past its deadline, never comes out as a Message:
hand-made cases for every check (each with its reason), hypothesis on headers, bodies and
mutations of valid messages, and byte streams cut, dripped and closed at random."""

from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackloop.hardware.igtl import (
    HEADER_SIZE,
    ConnectionClosed,
    IgtlError,
    Message,
    Transform,
    crc64,
    decode,
    decode_header,
    encode_request,
    encode_status,
    encode_string,
    encode_transform,
)
from trackloop.hardware.transport import IgtlStream

from conftest import rigid_poses


def frame(
    body: bytes,
    type_: bytes = b"TRANSFORM",
    device: bytes = b"Stylus",
    version: int = 1,
    crc: int | None = None,
    body_size: int | None = None,
) -> bytes:
    """A message with any fields, the CRC right unless given."""
    header = struct.pack(
        ">H12s20sQQQ",
        version,
        type_,
        device,
        0,
        len(body) if body_size is None else body_size,
        crc64(body) if crc is None else crc,
    )
    return header + body


def v2_body(
    content: bytes,
    meta: list[tuple[bytes, int, bytes]] = (),  # type: ignore[assignment]
    ext_size: int = 12,
    meta_head_size: int | None = None,
    meta_size: int | None = None,
    count: int | None = None,
) -> bytes:
    """A version 2 body with any extended header and metadata fields."""
    head = struct.pack(">H", len(meta) if count is None else count)
    head += b"".join(struct.pack(">HHI", len(k), e, len(v)) for k, e, v in meta)
    data = b"".join(k + v for k, _, v in meta)
    ext = struct.pack(
        ">HHII",
        ext_size,
        len(head) if meta_head_size is None else meta_head_size,
        len(data) if meta_size is None else meta_size,
        0,
    )
    return ext + content + head + data


EYE = struct.pack(">12f", 1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0)
STATUS_OK = struct.pack(">Hq20s", 1, 0, b"")


def reason_of(wire: bytes) -> str:
    with pytest.raises(IgtlError) as info:
        decode(wire[:HEADER_SIZE], wire[HEADER_SIZE:])
    assert str(info.value)  # a message for people, always
    return info.value.reason


CASES = {
    # header
    "version 0": (frame(EYE, version=0), "version"),
    "version 3": (frame(EYE, version=3), "version"),
    "an HTTP request": (b"GET / HTTP/1.1\r\nHost: x\r\n\r\n".ljust(HEADER_SIZE, b"x"), "version"),
    "empty type": (frame(EYE, type_=b""), "type"),
    "type with a space": (frame(EYE, type_=b"TRANS FORM"), "type"),
    "type not ASCII": (frame(EYE, type_=b"TRANSF\xc3\x96RM"), "type"),
    "type garbage after NUL": (frame(EYE, type_=b"TRANSFORM\0xy"), "type"),
    "device control char": (frame(EYE, device=b"Sty\x01us"), "device_name"),
    "device not ASCII": (frame(EYE, device=b"St\xffylus"), "device_name"),
    "device garbage after NUL": (frame(EYE, device=b"Stylus\0\0\0junk"), "device_name"),
    "body size 2^64-1": (frame(EYE, body_size=2**64 - 1), "body_size"),
    "body size 2 MiB": (frame(b"", type_=b"IMAGE", body_size=2 << 20), "body_size"),
    "TRANSFORM of 47": (frame(EYE[:47]), "body_size"),
    "TRANSFORM of 49": (frame(EYE + b"\0"), "body_size"),
    "STATUS of 29": (frame(STATUS_OK[:29], type_=b"STATUS"), "body_size"),
    "STRING of 3": (frame(b"\0\3\0", type_=b"STRING"), "body_size"),
    "GET_STATUS with content": (frame(b"x", type_=b"GET_STATUS"), "body_size"),
    "v2 body of 11": (frame(b"\0" * 11, type_=b"IMAGE", version=2), "body_size"),
    "v2 TRANSFORM without ext header": (frame(EYE, version=2), "body_size"),
    # body
    "CRC off by one": (frame(EYE, crc=crc64(EYE) ^ 1), "crc"),
    "CRC zero": (frame(EYE, crc=0), "crc"),
    "truncated body": (frame(EYE)[:-5], "body_size"),
    "trailing bytes": (frame(EYE) + b"\0", "body_size"),
    # version 2
    "ext header size 10": (frame(v2_body(EYE, ext_size=10), version=2), "extended_header"),
    "ext header size 14": (frame(v2_body(EYE, ext_size=14), version=2), "extended_header"),
    "metadata sizes past the body": (
        frame(v2_body(EYE, meta_size=10**6), version=2),
        "metadata",
    ),
    "metadata header size 1": (
        frame(v2_body(EYE + b"\0", meta_head_size=1)[:-2] + b"\0", version=2),
        "metadata",
    ),
    "metadata without a metadata header": (
        frame(v2_body(EYE + b"ab", meta_head_size=0, meta_size=2)[:-2], version=2),
        "metadata",
    ),
    "metadata count says 2, holds 1": (
        frame(v2_body(EYE, [(b"k", 3, b"v")], count=2), version=2),
        "metadata",
    ),
    "metadata size says 3, entries 2": (
        frame(v2_body(EYE + b"\0", [(b"k", 3, b"v")], meta_size=3), version=2),
        "metadata",
    ),
    "metadata key twice": (
        frame(v2_body(EYE, [(b"k", 3, b"1"), (b"k", 3, b"2")]), version=2),
        "metadata",
    ),
    "metadata empty key": (frame(v2_body(EYE, [(b"", 3, b"v")]), version=2), "metadata"),
    "metadata key not UTF-8": (frame(v2_body(EYE, [(b"\xff", 3, b"v")]), version=2), "metadata"),
    "metadata value encoding 4": (frame(v2_body(EYE, [(b"k", 4, b"v")]), version=2), "metadata"),
    "metadata ASCII value > 0x7f": (
        frame(v2_body(EYE, [(b"k", 3, b"\xe9")]), version=2),
        "metadata",
    ),
    "metadata UTF-8 value invalid": (
        frame(v2_body(EYE, [(b"k", 106, b"\xc3")]), version=2),
        "metadata",
    ),
    "metadata device name not the header's": (
        frame(v2_body(EYE, [(b"IGTL_DEVICE_NAME", 3, b"Other")]), version=2),
        "device_name",
    ),
    "metadata device name, header not 20": (
        frame(v2_body(EYE, [(b"IGTL_DEVICE_NAME", 3, b"Stylus" + b"x" * 20)]), version=2),
        "device_name",
    ),
    "v2 content of 47": (frame(v2_body(EYE[:47] + b"\0")[:-1], version=2), "body_size"),
    # contents
    "status code 20": (frame(struct.pack(">Hq20s", 20, 0, b""), type_=b"STATUS"), "content"),
    "status message without NUL": (frame(STATUS_OK + b"abc", type_=b"STATUS"), "content"),
    "status message with NUL inside": (frame(STATUS_OK + b"a\0b\0", type_=b"STATUS"), "content"),
    "status message not UTF-8": (frame(STATUS_OK + b"\xff\0", type_=b"STATUS"), "content"),
    "status error name garbage": (
        frame(struct.pack(">Hq20s", 1, 0, b"ERR\0x"), type_=b"STATUS"),
        "content",
    ),
    "string length too long": (frame(b"\0\3\0\5abc", type_=b"STRING"), "body_size"),
    "string length too short": (frame(b"\0\3\0\1abc", type_=b"STRING"), "body_size"),
    "string encoding 5": (frame(b"\0\5\0\3abc", type_=b"STRING"), "content"),
    "string ASCII > 0x7f": (frame(b"\0\3\0\3a\xe9c", type_=b"STRING"), "content"),
    "string UTF-8 invalid": (frame(b"\0\x6a\0\2\xc3(", type_=b"STRING"), "content"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_hand_made_malformed_messages(case: str):
    wire, reason = CASES[case]
    assert reason_of(wire) == reason


def test_hand_made_cases_differ_from_good_ones_only_in_the_defect():
    """The builders make good messages when not told otherwise (so each case tests its defect)."""
    assert isinstance(decode(*split(frame(EYE))), Message)
    assert isinstance(decode(*split(frame(v2_body(EYE, [(b"k", 3, b"v")]), version=2))), Message)
    assert decode(*split(frame(STATUS_OK + b"\0", type_=b"STATUS"))).content is not None
    assert decode(*split(frame(b"\0\3\0\3abc", type_=b"STRING"))).content is not None
    with pytest.raises(IgtlError) as info:
        decode_header(frame(EYE)[: HEADER_SIZE - 1])
    assert info.value.reason == "header"


def split(wire: bytes) -> tuple[bytes, bytes]:
    return wire[:HEADER_SIZE], wire[HEADER_SIZE:]


# ---------------------------------------------------------------------------------------------
# Hypothesis: headers, bodies, mutations
# ---------------------------------------------------------------------------------------------


@given(st.binary(min_size=HEADER_SIZE, max_size=HEADER_SIZE))
def test_random_headers_decode_or_raise_igtl_error(raw: bytes):
    try:
        h = decode_header(raw)
    except IgtlError as exc:
        assert exc.reason in {"version", "type", "device_name", "body_size"}
        return
    assert h.version in (1, 2) and h.type.isascii() and h.device.isascii()
    assert h.body_size <= 1 << 20


type_names = st.sampled_from(
    [b"TRANSFORM", b"STATUS", b"STRING", b"GET_STATUS", b"STP_TDATA", b"STT_TDATA", b"IMAGE"]
)


@given(type_names, st.sampled_from([1, 2]), st.binary(max_size=120))
def test_random_bodies_with_a_right_crc_decode_or_raise_igtl_error(
    type_: bytes, version: int, body: bytes
):
    wire = frame(body, type_=type_, version=version)
    try:
        msg = decode(*split(wire))
    except IgtlError:
        return
    assert msg.type == type_.decode() and msg.header.body_size == len(body)


def valid_messages() -> st.SearchStrategy[bytes]:
    meta = st.dictionaries(st.text(min_size=1, max_size=8), st.text(max_size=8), max_size=3)
    versions = st.sampled_from([1, 2])
    return st.one_of(
        st.builds(
            lambda T, v, m: encode_transform(
                "Stylus", T, 1.0, version=v, metadata=m if v == 2 else None
            ),
            rigid_poses(),
            versions,
            meta,
        ),
        st.builds(
            lambda c, s, v: encode_status("Robot", c, 2.0, message=s, version=v),
            st.integers(0, 19),
            st.text(max_size=20).map(lambda s: s.replace("\0", "")),
            versions,
        ),
        st.builds(
            lambda s, v: encode_string("CMD", s, 3.0, version=v), st.text(max_size=30), versions
        ),
        st.builds(lambda v: encode_request("GET_STATUS", "", 0.0, version=v), versions),
    )


@given(valid_messages(), st.data())
def test_any_corruption_of_the_body_is_refused(wire: bytes, data: st.DataObject):
    body_len = len(wire) - HEADER_SIZE
    if body_len == 0:
        return
    pos = data.draw(st.integers(HEADER_SIZE, len(wire) - 1))
    flip = data.draw(st.integers(1, 255))
    bad = bytearray(wire)
    bad[pos] ^= flip
    with pytest.raises(IgtlError) as info:
        decode(*split(bytes(bad)))
    assert info.value.reason == "crc"  # CRC-64 catches every burst of up to 64 bits


@given(valid_messages(), st.data())
def test_any_corruption_of_the_header_is_refused_or_changes_only_that_field(
    wire: bytes, data: st.DataObject
):
    pos = data.draw(st.integers(0, HEADER_SIZE - 1))
    flip = data.draw(st.integers(1, 255))
    bad = bytearray(wire)
    bad[pos] ^= flip
    good = decode(*split(wire))
    try:
        msg = decode(*split(bytes(bad)))
    except IgtlError:
        return
    # The CRC does not cover the header: a flipped byte can make another valid header (another
    # timestamp, device name, type, version). It never goes unseen: the decoded header differs,
    # and with the same type and version the content is the one that was sent.
    assert pos not in range(42, 58), f"body size or CRC byte {pos} changed and was not noticed"
    assert msg.header != good.header
    if (msg.type, msg.version) == (good.type, good.version):
        assert msg.content == good.content


@given(valid_messages(), st.data())
def test_truncated_or_extended_messages_are_refused(wire: bytes, data: st.DataObject):
    header, body = split(wire)
    if body:
        cut = data.draw(st.integers(0, len(body) - 1))
        with pytest.raises(IgtlError):
            decode(header, body[:cut])
    with pytest.raises(IgtlError):
        decode(header[: data.draw(st.integers(0, HEADER_SIZE - 1))], body)
    extra = data.draw(st.binary(min_size=1, max_size=8))
    with pytest.raises(IgtlError):
        decode(wire[:HEADER_SIZE], wire[HEADER_SIZE:] + extra)


# ---------------------------------------------------------------------------------------------
# Streams: random bytes, cuts, drips, closes
# ---------------------------------------------------------------------------------------------


def stream_pair(message_timeout_s: float = 0.3) -> tuple[IgtlStream, socket.socket]:
    a, b = socket.socketpair()
    return IgtlStream(a, message_timeout_s=message_timeout_s, name="fuzz"), b


def drain(stream: IgtlStream, limit_s: float) -> tuple[list[Message], IgtlError | None]:
    """Read until an error or ``limit_s``; every read bounded."""
    got: list[Message] = []
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        try:
            msg = stream.read_message(0.05)
        except IgtlError as exc:
            return got, exc
        if msg is not None:
            got.append(msg)
    return got, None


@given(st.lists(st.binary(min_size=1, max_size=80), min_size=1, max_size=6))
def test_random_byte_streams_end_in_an_igtl_error_not_a_crash(chunks: list[bytes]):
    stream, peer = stream_pair()
    with stream, peer:
        for chunk in chunks:
            peer.sendall(chunk)
        peer.shutdown(socket.SHUT_WR)
        start = time.monotonic()
        got, err = drain(stream, 2.0)
        assert time.monotonic() - start < 1.0
        assert isinstance(err, IgtlError)  # garbage, or the end of the stream
        assert all(isinstance(msg, Message) for msg in got)


@given(valid_messages(), st.data())
def test_valid_message_cut_anywhere_then_closed(wire: bytes, data: st.DataObject):
    cut = data.draw(st.integers(1, len(wire) - 1))
    stream, peer = stream_pair()
    with stream, peer:
        peer.sendall(wire + wire[:cut])
        peer.shutdown(socket.SHUT_WR)
        got, err = drain(stream, 2.0)
        assert len(got) == 1 and got[0].content == decode(*split(wire)).content
        assert isinstance(err, ConnectionClosed) and err.mid_message
        assert "middle of a message" in str(err)


def test_oversized_body_refused_on_the_header_alone():
    stream, peer = stream_pair(message_timeout_s=5.0)
    with stream, peer:
        peer.sendall(frame(b"", type_=b"IMAGE", body_size=1 << 40)[:HEADER_SIZE])
        start = time.monotonic()
        with pytest.raises(IgtlError) as info:
            stream.read_message(5.0)
        assert info.value.reason == "body_size" and time.monotonic() - start < 0.5
        assert "before reading" in str(info.value)


def test_non_openigtlink_peer_refused_on_its_first_two_bytes():
    stream, peer = stream_pair(message_timeout_s=5.0)
    with stream, peer:
        peer.sendall(b"GE")  # an HTTP client, say
        with pytest.raises(IgtlError) as info:
            stream.read_message(5.0)
        assert info.value.reason == "version"


def test_slow_drip_raises_stalled_within_the_message_timeout():
    wire = encode_transform("Stylus", np.eye(4), 1.0)
    stream, peer = stream_pair(message_timeout_s=0.25)
    stop = threading.Event()

    def drip() -> None:  # one byte every 20 ms: the message would take 2 s
        for i in range(len(wire)):
            if stop.wait(0.02):
                return
            try:
                peer.send(wire[i : i + 1])
            except OSError:
                return

    thread = threading.Thread(target=drip, daemon=True)
    with stream, peer:
        thread.start()
        start = time.monotonic()
        with pytest.raises(IgtlError) as info:
            while stream.read_message(5.0) is None:
                pass
        elapsed = time.monotonic() - start
        stop.set()
        thread.join(1.0)
    assert info.value.reason == "stalled"
    assert 0.25 <= elapsed < 0.6, elapsed
    assert "after its first byte" in str(info.value)


def test_short_polls_keep_a_partial_message_and_still_catch_the_stall():
    wire = encode_transform("Stylus", np.eye(4), 1.0)
    stream, peer = stream_pair(message_timeout_s=0.2)
    with stream, peer:
        peer.sendall(wire[:30])
        assert stream.read_message(0.0) is None  # partial: kept, not an error yet
        assert stream.read_message(0.05) is None
        peer.sendall(wire[30:])
        msg = stream.read_message(0.5)
        assert msg is not None and isinstance(msg.content, Transform)
        peer.sendall(wire[:10])
        start = time.monotonic()
        with pytest.raises(IgtlError, match="not whole"):
            while True:
                stream.read_message(0.03)
        assert time.monotonic() - start < 0.4
