"""CRC-64/ECMA-182 of OpenIGTLink bodies, compiled: :func:`trackloop.hardware.igtl.crc64`
(the pure-Python oracle) eight bytes at a time.

The oracle feeds one byte per step through a 256-entry table. This kernel uses the
"slicing-by-8" form of the same division (Kounavis and Berry, "A systematic approach to building
high performance software-based CRC generators", ISCC 2005): table ``k`` holds the CRC of a
byte followed by ``k`` zero bytes, so that the eight bytes of a word, each xored with the byte
of the register above it, are looked up in eight tables at once and their entries xored
together. The bytes that do not fill a word are done one at a time as in the oracle. The tables
are computed here from the polynomial, not copied from the oracle, and
``tests/kernels/test_kernel_crc.py`` compares the two value by value.

Which one the codec uses is :func:`trackloop.hardware.igtl.body_crc`'s choice, by the rules of
:func:`trackloop.kernels.resolve`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["POLY", "crc64_compiled", "tables", "warm_up"]

#: The CRC-64/ECMA-182 polynomial (x^64 implicit), MSB first.
POLY = 0x42F0E1EBA9EA3693
_MASK = (1 << 64) - 1


def tables() -> np.ndarray:
    """The eight slicing tables, ``(8, 256)`` uint64: row ``k``, entry ``b`` is the register
    after byte ``b`` and then ``k`` zero bytes went in from a zero register."""
    out = np.zeros((8, 256), dtype=np.uint64)
    row = []
    for b in range(256):
        c = b << 56
        for _ in range(8):
            c = ((c << 1) ^ POLY) if c & (1 << 63) else (c << 1)
        row.append(c & _MASK)
    out[0] = row
    for k in range(1, 8):
        prev = [int(v) for v in out[k - 1]]
        out[k] = [((v << 8) & _MASK) ^ row[v >> 56] for v in prev]
    return out


_TABLES = tables()


@njit(cache=True, nogil=True)
def _crc64_kernel(data: np.ndarray, crc: np.uint64, t: np.ndarray) -> np.uint64:
    n = data.shape[0]
    c = crc
    s8 = np.uint64(8)
    s16 = np.uint64(16)
    s24 = np.uint64(24)
    s32 = np.uint64(32)
    s40 = np.uint64(40)
    s48 = np.uint64(48)
    s56 = np.uint64(56)
    ff = np.uint64(0xFF)
    words = n - n % 8
    i = 0
    while i < words:
        c = (
            t[7, ((c >> s56) ^ np.uint64(data[i])) & ff]
            ^ t[6, ((c >> s48) ^ np.uint64(data[i + 1])) & ff]
            ^ t[5, ((c >> s40) ^ np.uint64(data[i + 2])) & ff]
            ^ t[4, ((c >> s32) ^ np.uint64(data[i + 3])) & ff]
            ^ t[3, ((c >> s24) ^ np.uint64(data[i + 4])) & ff]
            ^ t[2, ((c >> s16) ^ np.uint64(data[i + 5])) & ff]
            ^ t[1, ((c >> s8) ^ np.uint64(data[i + 6])) & ff]
            ^ t[0, (c ^ np.uint64(data[i + 7])) & ff]
        )
        i += 8
    while i < n:
        c = t[0, ((c >> s56) ^ np.uint64(data[i])) & ff] ^ (c << s8)
        i += 1
    return c


def crc64_compiled(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-64/ECMA-182 of ``data``, compiled; the same value as
    :func:`trackloop.hardware.igtl.crc64` for every input.

    Parameters
    ----------
    data : bytes-like
        Contiguous bytes (``bytes``, ``bytearray``, a contiguous ``memoryview``); not copied.
    crc : int
        The CRC of the bytes before ``data``, to continue a running CRC; 0 to start.

    Returns
    -------
    int
        The 64-bit CRC.

    >>> hex(crc64_compiled(b"123456789"))
    '0x6c40df5f0b497347'
    """
    arr = np.frombuffer(data, dtype=np.uint8)
    if arr.flags.writeable:  # one compiled signature (read-only) for bytes and bytearray alike
        arr.flags.writeable = False
    return int(_crc64_kernel(arr, np.uint64(crc), _TABLES))


def warm_up() -> None:
    """Compile (or load) the kernel on a few bytes."""
    crc64_compiled(b"warm up")
