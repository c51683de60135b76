"""Large messages through IgtlStream: ultrasound-sized IMAGEs between poses, decoded or skipped
(``decode_if``) however the bytes are cut, corrupted ones refused, a stalled or cut one
reported with its progress.

Every socket is a socketpair; every sender thread ends with its data, every read is bounded."""

from __future__ import annotations

import contextlib
import socket
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trackloop.hardware.igtl import (
    HEADER_SIZE,
    ConnectionClosed,
    Header,
    IgtlError,
    Message,
    Raw,
    Skipped,
    Status,
    Transform,
    encode_message,
    encode_request,
    encode_status,
    encode_transform,
)
from trackloop.hardware.plus_peer import encode_image
from trackloop.hardware.transport import IgtlStream

POSE = np.array(
    [[0.0, -1.0, 0.0, 10.0], [1.0, 0.0, 0.0, 20.0], [0.0, 0.0, 1.0, 30.0], [0.0, 0.0, 0.0, 1.0]]
)
PIXELS = np.random.default_rng(5).integers(0, 256, (480, 640), dtype=np.uint8)


def transforms_only(h: Header) -> bool:
    return h.type == "TRANSFORM"


def pose(k: int) -> np.ndarray:
    T = POSE.copy()
    T[0, 3] = k
    return T


def stream_of(k0: int = 0) -> list[bytes]:
    """Poses k0.. with two 307 kB IMAGEs (v1, and v2 with metadata), a 700 kB POLYDATA,
    a STATUS and an empty query between them."""
    return [
        encode_transform("Tool", pose(k0), 1.0),
        encode_image("Probe", PIXELS, 1.01, version=1),
        encode_transform("Tool", pose(k0 + 1), 1.02, version=2, metadata={"TransformStatus": "OK"}),
        encode_image("Probe", PIXELS[::-1].copy(), 1.03, metadata={"ImageStatus": "OK"}),
        encode_status("", 1, 1.04),
        encode_message("POLYDATA", "Model", bytes(range(256)) * 2800, 1.05, version=2),
        encode_request("GET_STATUS", "", 1.06),
        encode_transform("Tool", pose(k0 + 2), 1.07),
    ]


def pair(message_timeout_s: float = 2.0) -> tuple[IgtlStream, socket.socket]:
    a, b = socket.socketpair()
    return IgtlStream(a, message_timeout_s=message_timeout_s, name="test"), b


def send_in_pieces(sock: socket.socket, data: bytes, cuts: list[int]) -> threading.Thread:
    """Send ``data`` cut at ``cuts`` (sorted offsets), in a thread of its own that ends with it."""

    def run() -> None:
        a = 0
        for b in [*cuts, len(data)]:
            if b > a:
                sock.sendall(data[a:b])
                a = b

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def read_all(stream: IgtlStream, n: int) -> list[Message]:
    out: list[Message] = []
    deadline = time.monotonic() + 10.0
    while len(out) < n and time.monotonic() < deadline:
        m = stream.read_message(1.0)
        if m is not None:
            out.append(m)
    return out


def check(messages: list[Message], wires: list[bytes], skipping: bool) -> None:
    assert [m.type for m in messages] == [
        "TRANSFORM", "IMAGE", "TRANSFORM", "IMAGE", "STATUS", "POLYDATA", "GET_STATUS", "TRANSFORM"
    ]  # fmt: skip
    poses = [m for m in messages if m.type == "TRANSFORM"]
    for k, m in enumerate(poses):
        assert isinstance(m.content, Transform) and np.array_equal(m.content.matrix, pose(k))
    assert poses[1].transform_status == "OK"
    for m, wire in zip(messages, wires, strict=True):
        if m.type == "TRANSFORM":
            continue
        if skipping:
            assert m.content == Skipped(len(wire) - HEADER_SIZE)
            assert m.metadata == {}
        elif m.type == "IMAGE":
            assert isinstance(m.content, Raw)
            assert m.content.payload[72:] in (PIXELS.tobytes(), PIXELS[::-1].tobytes())
        elif m.type == "STATUS":
            assert isinstance(m.content, Status) and m.content.ok


@settings(max_examples=25)
@given(st.data(), st.booleans())
def test_large_messages_skipped_or_decoded_however_the_bytes_are_cut(data, skipping):
    wires = stream_of()
    wire = b"".join(wires)
    # cuts anywhere, and right around the message boundaries and the buffer's 64 KiB
    ends = np.cumsum([len(w) for w in wires]).tolist()
    near = [e + d for e in ends[:-1] for d in (-HEADER_SIZE, -1, 0, 1, 2, HEADER_SIZE - 1)]
    near += [65536 * i + d for i in range(1, 20) for d in (-1, 0, 1)]
    cuts = data.draw(
        st.lists(
            st.one_of(st.integers(0, len(wire)), st.sampled_from([c for c in near if c > 0])),
            max_size=40,
        )
    )
    stream, peer = pair()
    stream.decode_if = transforms_only if skipping else None
    with stream, peer:
        sender = send_in_pieces(peer, wire, sorted(set(cuts)))
        got = read_all(stream, len(wires))
        sender.join(5.0)
    check(got, wires, skipping)
    assert stream.remote_version == 1


def test_many_poses_and_images_in_one_send_come_out_in_order():
    wires = stream_of(0) + stream_of(3) + stream_of(6)
    stream, peer = pair()
    stream.decode_if = transforms_only
    with stream, peer:
        sender = send_in_pieces(peer, b"".join(wires), [])
        got = read_all(stream, len(wires))
        sender.join(5.0)
    poses = [m.content.matrix[0, 3] for m in got if isinstance(m.content, Transform)]
    assert poses == list(range(9)) and len(got) == len(wires)


@pytest.mark.parametrize("where", ["first", "middle", "last"])
@pytest.mark.parametrize("skipping", [True, False])
def test_a_corrupted_large_body_is_refused_and_nothing_after_it_read(where, skipping):
    image = bytearray(encode_image("Probe", PIXELS, 1.0))
    at = {"first": HEADER_SIZE, "middle": len(image) // 2, "last": len(image) - 1}[where]
    image[at] ^= 0x10
    wire = encode_transform("Tool", pose(0), 0.9) + bytes(image) + encode_transform("Tool", POSE, 2)
    stream, peer = pair()
    stream.decode_if = transforms_only if skipping else None
    with stream, peer:
        sender = send_in_pieces(peer, wire, [1000, 70_000, 200_000])
        first = stream.read_message(2.0)
        assert first is not None and first.type == "TRANSFORM"
        with pytest.raises(IgtlError) as info:
            stream.read_message(2.0)
        sender.join(5.0)
        assert info.value.reason == "crc" and "IMAGE 'Probe'" in str(info.value)
        with pytest.raises(IgtlError, match="earlier error"):
            stream.read_message(0.5)


def test_a_skipped_body_that_stalls_or_is_cut_says_how_far_it_got():
    image = encode_image("Probe", PIXELS, 1.0)
    stream, peer = pair(message_timeout_s=0.3)
    stream.decode_if = transforms_only
    with stream, peer:
        peer.sendall(image[:100_000])
        t = time.monotonic()
        with pytest.raises(IgtlError) as info:
            while time.monotonic() - t < 3.0:
                stream.read_message(0.1)
        assert info.value.reason == "stalled"
        assert f"100000 of {len(image)} bytes of a IMAGE 'Probe'" in str(info.value)
    stream, peer = pair()
    stream.decode_if = transforms_only
    with stream:
        peer.sendall(image[:200_001])
        peer.close()
        with pytest.raises(ConnectionClosed) as closed:
            for _ in range(10):
                stream.read_message(0.5)
        assert closed.value.mid_message
        assert f"200001 of {len(image)} bytes" in str(closed.value)


def test_a_body_over_the_limit_is_refused_before_it_is_read_even_when_skipped():
    """Skipped bodies have a limit of their own (``max_skipped_body_size``, 256 MiB by
    default): a header announcing more is refused before anything of its body is read."""
    big = encode_message("IMAGE", "Probe", bytes(2 << 20), 1.0)
    stream, peer = pair()
    stream.decode_if = transforms_only
    stream.max_skipped_body_size = 1 << 20
    with stream, peer:
        peer.sendall(big[: HEADER_SIZE + 10])
        with pytest.raises(IgtlError) as info:
            stream.read_message(1.0)
        assert info.value.reason == "body_size" and "refused before reading it" in str(info.value)


def test_a_skipped_body_may_be_larger_than_the_limit_of_decoded_ones() -> None:
    """A 1024x768 RGB-sized (2.4 MB) IMAGE from PLUS passes through a link that skips it; the
    same body is refused before it is read by a stream that would decode (hold) it."""
    big = encode_message("IMAGE", "Video", bytes(2_400_000), 2.0)
    tail = encode_transform("Tool", pose(7), 2.1)
    for decode_if, ok in ((transforms_only, True), (None, False)):
        stream, peer = pair(message_timeout_s=5.0)
        stream.decode_if = decode_if
        def send(data: bytes = big + tail, sock: socket.socket = peer) -> None:
            with contextlib.suppress(OSError):  # the refusing stream closes before the end
                sock.sendall(data)

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        try:
            if ok:
                first = stream.read_message(5.0)
                assert first is not None and isinstance(first.content, Skipped)
                second = stream.read_message(5.0)
                assert second is not None and isinstance(second.content, Transform)
            else:
                with pytest.raises(IgtlError) as exc:
                    stream.read_message(5.0)
                assert exc.value.reason == "body_size" and "over the limit" in str(exc.value)
        finally:
            stream.close()
            peer.close()
            sender.join(5.0)
