"""The compiled CRC-64/ECMA-182 against the pure-Python one (its oracle), value by value; the
codec's choice between them; a corrupted body refused with the compiled one."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trackloop import kernels
from trackloop.hardware import igtl
from trackloop.hardware.igtl import (
    HEADER_SIZE,
    IgtlError,
    Skipped,
    body_crc,
    crc64,
    decode,
    decode_header,
    encode_message,
    skipped_message,
)
from trackloop.kernels.crc import crc64_compiled, tables

#: CRC-64/ECMA-182 of b"123456789" (the catalogue's check value, Greg Cook's CRC RevEng).
CHECK = 0x6C40DF5F0B497347
MASK = (1 << 64) - 1


def random_bytes(n: int, seed: int) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


def test_the_check_value():
    assert crc64(b"123456789") == CHECK
    assert crc64_compiled(b"123456789") == CHECK
    assert body_crc(b"123456789", backend="compiled") == CHECK
    assert body_crc(b"123456789", backend="numpy") == CHECK


@given(st.binary(max_size=300), st.integers(0, MASK))
def test_equals_the_pure_crc_on_random_bytes_and_start_values(data, start):
    assert crc64_compiled(data, start) == crc64(data, start)


@given(st.integers(0, 70_000), st.integers(0, 2**32 - 1))
def test_equals_the_pure_crc_at_random_lengths(n, seed):
    data = random_bytes(n, seed)
    assert crc64_compiled(data) == crc64(data)


def test_every_length_up_to_three_words_and_the_empty_input():
    data = random_bytes(40, 7)
    for n in range(41):  # every remainder modulo 8, on either side of whole words
        assert crc64_compiled(data[:n]) == crc64(data[:n]), n
    assert crc64_compiled(b"") == 0 == crc64(b"")
    assert crc64_compiled(b"", 12345) == 12345 == crc64(b"", 12345)


@given(st.binary(max_size=200), st.data())
def test_a_running_crc_continues_across_any_split(data, draw):
    cuts = sorted(draw.draw(st.lists(st.integers(0, len(data)), max_size=4)))
    crc = 0
    for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True):
        crc = crc64_compiled(memoryview(data)[a:b], crc)
    assert crc == crc64(data)


def test_bytes_bytearray_and_memoryview_alike_and_untouched():
    data = random_bytes(1001, 3)
    buf = bytearray(data)
    want = crc64(data)
    assert crc64_compiled(data) == crc64_compiled(buf) == want
    assert crc64_compiled(memoryview(buf)[1:]) == crc64(data[1:])
    assert buf == data
    buf[0] ^= 1  # still writable after the kernel saw it
    assert crc64_compiled(buf) != want


def test_the_first_table_is_the_oracle_table():
    t = tables()
    assert t.shape == (8, 256) and t.dtype == np.uint64
    assert [int(v) for v in t[0]] == list(igtl._CRC_TABLE)


def test_the_codec_uses_the_chosen_backend(monkeypatch: pytest.MonkeyPatch):
    calls: list[int] = []
    pure = igtl.crc64

    def spy(data, crc=0):
        calls.append(len(data))
        return pure(data, crc)

    monkeypatch.setattr(igtl, "crc64", spy)
    with kernels.using("numpy"):
        wire = encode_message("IMAGE", "Probe", bytes(500), 1.0)
    assert calls == [500]
    with kernels.using("compiled"):
        calls.clear()
        assert decode(wire[:HEADER_SIZE], wire[HEADER_SIZE:]).type == "IMAGE"
    assert calls == []
    monkeypatch.setenv(kernels.ENV_BACKEND, "numpy")
    body_crc(b"abc")
    assert calls == [3]


@pytest.mark.parametrize("backend", ["compiled", "numpy"])
@given(st.integers(0, 4095), st.integers(0, 7), st.integers(0, 2**32 - 1))
def test_a_corrupted_body_is_refused(backend, where, bit, seed):
    wire = bytearray(encode_message("IMAGE", "Probe", random_bytes(4096, seed), 2.0, version=2))
    wire[HEADER_SIZE + 12 + where] ^= 1 << bit  # one bit of the content
    header = decode_header(wire[:HEADER_SIZE])
    with kernels.using(backend):
        with pytest.raises(IgtlError) as info:
            decode(wire[:HEADER_SIZE], wire[HEADER_SIZE:])
        assert info.value.reason == "crc" and "does not match" in str(info.value)
        with pytest.raises(IgtlError) as skipped:
            skipped_message(header, body_crc(wire[HEADER_SIZE:]))
        assert skipped.value.reason == "crc"


def test_an_intact_body_skipped_in_pieces_is_accepted():
    wire = encode_message("IMAGE", "Probe", random_bytes(100_000, 1), 3.0, version=2)
    header = decode_header(wire[:HEADER_SIZE])
    crc = 0
    body = memoryview(wire)[HEADER_SIZE:]
    for a in range(0, len(body), 65536):
        crc = body_crc(body[a : a + 65536], crc)
    msg = skipped_message(header, crc)
    assert msg.content == Skipped(header.body_size) and msg.device == "Probe"
    assert msg.metadata == {} and msg.timestamp == 3.0
