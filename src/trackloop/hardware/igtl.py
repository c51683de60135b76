"""OpenIGTLink codec: pure functions from values to wire bytes and back, refusing every malformed
message with an :class:`IgtlError` that says what was wrong and what was expected.

Wire format (OpenIGTLink ``Documents/Protocol/header.md``, ``transform.md``, ``status.md``,
``string.md``; layout of version 2 as packed by the reference library, OpenIGTLink 3
``igtlMessageBase.cxx``)
----------------------------------------------------------------------------------------------
Every message is a 58-byte big-endian header and a body of ``body_size`` bytes:

====== ======== ==============================================================================
offset size     field
====== ======== ==============================================================================
0      uint16   header version, 1 or 2
2      char[12] type (``TRANSFORM``, ``STATUS``, ...), NUL-padded ASCII
14     char[20] device name, NUL-padded ASCII
34     uint64   timestamp, 32.32 fixed point: seconds (upper 32 bits), fraction (lower 32)
42     uint64   body size
50     uint64   CRC-64/ECMA-182 of the body (polynomial 0x42F0E1EBA9EA3693, init 0, no
                reflection, no final xor); the header itself is not covered
====== ======== ==============================================================================

A version 1 body is the content. A version 2 body is a 12-byte extended header (extended header
size uint16 = 12, metadata header size uint16, metadata size uint32, message id uint32), the
content, the metadata header (entry count uint16, then per entry key size uint16, value encoding
uint16, value size uint32: ``2 + 8 n`` bytes) and the metadata (each key then its value). The
encoder writes the entries in key order (byte order of the UTF-8 keys), as the reference
library's ``std::map`` does.

Contents: TRANSFORM is 12 float32 (R11 R21 R31 R12 R22 R32 R13 R23 R33 Tx Ty Tz, rotation by
columns then translation, mm); STATUS is code uint16, subcode int64, error name char[20] and a
NUL-terminated message (30 bytes when the message is absent); STRING is encoding uint16 (MIBenum:
3 US-ASCII, 106 UTF-8), length uint16 and the bytes; the queries ``GET_*`` and ``STP_*`` have no
content. Other types are kept as :class:`Raw` bytes (their CRC still checked), not refused.

CRC: :func:`crc64` is the definition, in pure Python (one table look-up per byte, a few MB/s);
the codec computes it through :func:`body_crc`, which uses the compiled twin
:func:`trackloop.kernels.crc.crc64_compiled` (over 1 GB/s; chosen as every kernel is, by
:func:`trackloop.kernels.resolve`: ``TRACKLOOP_KERNELS=numpy`` picks the pure one). A reader
that does not need a message's content can check its CRC on the bytes as they arrive and keep
nothing (:func:`skipped_message`; :class:`trackloop.hardware.transport.IgtlStream` does so for
the types it is not told to decode).

What :func:`decode` refuses
---------------------------
A header version other than 1 or 2; a type or device name that is not NUL-padded printable ASCII;
a body over the size limit (checked on the header alone, before the body is read) or of the wrong
size for its type; a CRC mismatch; a version 2 extended header or metadata whose sizes do not add
up, duplicate or undecodable keys and values; a status code outside 0..19, an undecodable status
message or string. It never refuses a pose for its values: a TRANSFORM with NaN is decoded, with
:attr:`Transform.finite` false, and rigidity is the business of
:func:`trackloop.targeting.checks.check_pose` in the layers above.

Device names over 20 bytes: PLUS cuts the header's name to 20 bytes and puts the whole name in
the metadata key ``IGTL_DEVICE_NAME``. :func:`encode_message` does the same in version 2 (and
refuses such a name in version 1); :attr:`Message.device` is the whole name, and a metadata name
that does not begin with the header's name is refused as inconsistent.

>>> import numpy as np
>>> wire = encode_transform("Stylus", np.eye(4), timestamp=1.5)
>>> msg = decode(wire[:HEADER_SIZE], wire[HEADER_SIZE:])
>>> msg.type, msg.device, msg.timestamp, msg.content.finite
('TRANSFORM', 'Stylus', 1.5, True)
>>> bad = wire[:-1] + b"\\x01"
>>> decode(bad[:HEADER_SIZE], bad[HEADER_SIZE:])
Traceback (most recent call last):
...
trackloop.hardware.igtl.IgtlError: TRANSFORM 'Stylus': body CRC-64 ... does not match ...
"""

from __future__ import annotations

import functools
import math
import re
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Final

import numpy as np
from numpy.typing import NDArray

from trackloop import kernels
from trackloop.errors import InputError, TrackloopError

__all__ = [
    "DEFAULT_MAX_BODY_SIZE",
    "DEVICE_NAME_KEY",
    "ENCODING_US_ASCII",
    "ENCODING_UTF8",
    "HEADER_SIZE",
    "STATUS_CODES",
    "ConnectionClosed",
    "Header",
    "IgtlError",
    "Message",
    "Raw",
    "Request",
    "Skipped",
    "Status",
    "Text",
    "Transform",
    "body_crc",
    "crc64",
    "decode",
    "decode_body",
    "decode_header",
    "decode_transform",
    "encode_message",
    "encode_request",
    "encode_status",
    "encode_string",
    "encode_transform",
    "fixed_to_timestamp",
    "skipped_message",
    "timestamp_to_fixed",
]

#: Size of the OpenIGTLink header, bytes.
HEADER_SIZE: Final[int] = 58
#: Size of the version 2 extended header, bytes.
EXT_HEADER_SIZE: Final[int] = 12
#: Largest body :func:`decode_header` accepts unless told otherwise (1 MiB): a pose, a status or
#: a command string is well under 64 KiB.
DEFAULT_MAX_BODY_SIZE: Final[int] = 1 << 20
#: Metadata key under which PLUS and Slicer put a device name longer than 20 bytes.
DEVICE_NAME_KEY: Final[str] = "IGTL_DEVICE_NAME"
#: MIBenum of US-ASCII.
ENCODING_US_ASCII: Final[int] = 3
#: MIBenum of UTF-8.
ENCODING_UTF8: Final[int] = 106

#: STATUS codes of the protocol (``status.md``), code -> name.
STATUS_CODES: Final[Mapping[int, str]] = MappingProxyType(
    {
        0: "invalid",
        1: "OK",
        2: "unknown error",
        3: "panic",
        4: "not found",
        5: "access denied",
        6: "busy",
        7: "time out",
        8: "overflow",
        9: "checksum error",
        10: "configuration error",
        11: "not enough resource",
        12: "illegal/unknown instruction",
        13: "device not ready",
        14: "manual mode",
        15: "device disabled",
        16: "device not present",
        17: "unknown version",
        18: "hardware failure",
        19: "shutting down",
    }
)

_TYPE_SIZE = 12
_NAME_SIZE = 20
_TRANSFORM_SIZE = 48
_STATUS_HEADER_SIZE = 30
_STRING_HEADER_SIZE = 4
_TWO32 = 1 << 32
_MASK64 = (1 << 64) - 1

_HEADER = struct.Struct(">H12s20sQQQ")
_EXT_HEADER = struct.Struct(">HHII")
_META_ENTRY = struct.Struct(">HHI")
_TRANSFORM = struct.Struct(">12f")
_STATUS_HEAD = struct.Struct(">Hq20s")
_STRING_HEAD = struct.Struct(">HH")
_U16 = struct.Struct(">H")

_PRINTABLE = re.compile(rb"[\x20-\x7e]*")
_PRINTABLE_NO_SPACE = re.compile(rb"[\x21-\x7e]*")
_QUERY_PREFIXES = ("GET_", "STP_")  # no content
_REQUEST_PREFIXES = ("GET_", "STP_", "STT_", "RTS_")


class IgtlError(TrackloopError):
    """An OpenIGTLink message or stream is not what the protocol allows.

    Parameters
    ----------
    reason : str
        A short, stable code for programs: ``"header"``, ``"version"``, ``"type"``,
        ``"device_name"``, ``"body_size"``, ``"crc"``, ``"extended_header"``, ``"metadata"``,
        ``"content"`` (decoding); ``"stalled"``, ``"closed"``, ``"send_timeout"``,
        ``"connect"``, ``"failed"`` (streams, :mod:`trackloop.hardware.transport`).
    message : str
        For people: what was wrong, and what was expected.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason

    def __reduce__(self) -> tuple[type[IgtlError], tuple[str, str]]:
        return (type(self), (self.reason, str(self)))


class ConnectionClosed(IgtlError):
    """The peer closed the connection (or reset it); ``mid_message`` tells whether a message had
    begun to arrive, and so was lost."""

    def __init__(self, message: str, mid_message: bool = False) -> None:
        super().__init__("closed", message)
        self.mid_message = mid_message

    def __reduce__(self) -> tuple[type[ConnectionClosed], tuple[str, bool]]:  # type: ignore[override]
        return (type(self), (str(self), self.mid_message))


# --------------------------------------------------------------------------------------------
# CRC-64/ECMA-182
# --------------------------------------------------------------------------------------------


def _crc_table() -> tuple[int, ...]:
    poly = 0x42F0E1EBA9EA3693
    table = []
    for byte in range(256):
        crc = byte << 56
        for _ in range(8):
            crc = ((crc << 1) ^ poly) if crc & (1 << 63) else (crc << 1)
        table.append(crc & _MASK64)
    return tuple(table)


_CRC_TABLE: Final[tuple[int, ...]] = _crc_table()


def crc64(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-64/ECMA-182 of ``data`` as OpenIGTLink computes it (MSB first, init 0, no final xor).

    Parameters
    ----------
    data : bytes-like
        The bytes (a message body).
    crc : int
        The CRC of the bytes before ``data``, to continue a running CRC; 0 to start.

    Returns
    -------
    int
        The 64-bit CRC.

    >>> hex(crc64(b"123456789"))
    '0x6c40df5f0b497347'
    """
    table = _CRC_TABLE
    for b in bytes(data):
        crc = table[(crc >> 56) ^ b] ^ ((crc << 8) & _MASK64)
    return crc


@functools.cache
def _compiled_crc64() -> Callable[[bytes | bytearray | memoryview, int], int]:
    """The compiled CRC, imported on first use (numba loads then, not with the codec)."""
    from trackloop.kernels.crc import crc64_compiled

    return crc64_compiled


def body_crc(
    data: bytes | bytearray | memoryview, crc: int = 0, backend: str | None = None
) -> int:
    """CRC-64/ECMA-182 of ``data``, as :func:`crc64`, by the chosen implementation.

    Parameters
    ----------
    data : bytes-like
        Contiguous bytes (not copied by the compiled one).
    crc : int
        The CRC of the bytes before ``data``, to continue a running CRC; 0 to start.
    backend : {"numpy", "compiled"}, optional
        ``"compiled"``: :func:`trackloop.kernels.crc.crc64_compiled` (numba, loaded on the
        first call: about 0.3 s for numba's import, and its disk cache); ``"numpy"``: the pure
        :func:`crc64`; ``None``: :func:`trackloop.kernels.resolve`'s default.

    Returns
    -------
    int
        The 64-bit CRC, the same whichever computes it.

    >>> hex(body_crc(b"123456789")) == hex(crc64(b"123456789"))
    True
    """
    if kernels.resolve(backend) == "numpy":
        return crc64(data, crc)
    return _compiled_crc64()(data, crc)


# --------------------------------------------------------------------------------------------
# Timestamps
# --------------------------------------------------------------------------------------------


def timestamp_to_fixed(t: float) -> int:
    """Seconds as the header's 64-bit 32.32 fixed point (fraction rounded to the nearest 2^-32 s).

    Raises
    ------
    InputError
        If ``t`` is not a finite number in [0, 2^32) seconds.

    >>> hex(timestamp_to_fixed(1.5))
    '0x180000000'
    """
    if isinstance(t, bool) or not isinstance(t, int | float | np.integer | np.floating):
        raise InputError(f"timestamp: expected seconds as a number, got {type(t).__name__}")
    t = float(t)
    if not (math.isfinite(t) and 0.0 <= t < _TWO32):
        raise InputError(f"timestamp: expected finite seconds in [0, 2^32), got {t!r}")
    sec = math.floor(t)
    frac = round((t - sec) * _TWO32)
    if frac == _TWO32:
        sec, frac = sec + 1, 0
        if sec == _TWO32:
            raise InputError(f"timestamp: {t!r} s rounds to 2^32 s, past the 32-bit seconds field")
    return (sec << 32) | frac


def fixed_to_timestamp(value: int) -> float:
    """The header's 32.32 fixed-point timestamp as float seconds.

    >>> fixed_to_timestamp(0x180000000)
    1.5
    """
    return (value >> 32) + (value & 0xFFFFFFFF) / _TWO32


# --------------------------------------------------------------------------------------------
# Values
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Header:
    """The 58-byte header, decoded and checked by :func:`decode_header`.

    Attributes
    ----------
    version : int
        Header version, 1 or 2.
    type : str
        Message type (``"TRANSFORM"``).
    device : str
        Device name as in the header (at most 20 characters; see :attr:`Message.device`).
    timestamp_raw : int
        The 64-bit 32.32 fixed-point timestamp as sent.
    body_size : int
        Bytes of body that follow.
    crc : int
        CRC-64 of the body, as sent.
    """

    version: int
    type: str
    device: str
    timestamp_raw: int
    body_size: int
    crc: int

    @property
    def timestamp(self) -> float:
        """The timestamp in seconds (``timestamp_raw`` as float)."""
        return fixed_to_timestamp(self.timestamp_raw)


@dataclass(frozen=True)
class Transform:
    """Content of a TRANSFORM message.

    Attributes
    ----------
    values : tuple of 12 float
        The float32 values in wire order (R11 R21 R31 R12 R22 R32 R13 R23 R33 Tx Ty Tz), mm.
    """

    values: tuple[float, ...]

    @property
    def matrix(self) -> NDArray[np.float64]:
        """The pose as a new float64 4x4 (last row ``0 0 0 1``); not checked for rigidity."""
        return _matrix_from_values(self.values)

    @property
    def finite(self) -> bool:
        """Whether all 12 values are finite (no NaN, no inf)."""
        return all(math.isfinite(v) for v in self.values)


@dataclass(frozen=True)
class Status:
    """Content of a STATUS message.

    Attributes
    ----------
    code : int
        Status code, 0..19 (:data:`STATUS_CODES`).
    subcode : int
        Device-specific subcode (int64).
    error_name : str
        Error name, at most 20 ASCII characters.
    message : str
        Status message (UTF-8).
    """

    code: int
    subcode: int = 0
    error_name: str = ""
    message: str = ""

    @property
    def name(self) -> str:
        """The code's name (``"OK"``, ``"busy"``, ...)."""
        return STATUS_CODES[self.code]

    @property
    def ok(self) -> bool:
        """Whether the code is 1 (OK)."""
        return self.code == 1


@dataclass(frozen=True)
class Text:
    """Content of a STRING message.

    Attributes
    ----------
    text : str
        The string.
    encoding : int
        Its MIBenum on the wire: :data:`ENCODING_US_ASCII` or :data:`ENCODING_UTF8`.
    """

    text: str
    encoding: int = ENCODING_US_ASCII


@dataclass(frozen=True)
class Request:
    """A query or command: ``GET_*`` and ``STP_*`` (no content), ``STT_*`` and ``RTS_*`` (content
    kept as bytes).

    Attributes
    ----------
    prefix : str
        ``"GET"``, ``"STP"``, ``"STT"`` or ``"RTS"``.
    target : str
        What it is about: ``"STATUS"`` for ``GET_STATUS``, ``"TRANS"`` for ``GET_TRANS`` (the
        12-byte type field cannot hold ``GET_TRANSFORM``).
    payload : bytes
        The content (empty for ``GET_*`` and ``STP_*``).
    """

    prefix: str
    target: str
    payload: bytes = b""


@dataclass(frozen=True)
class Raw:
    """Content of a message type this codec does not decode (IMAGE, TDATA, ...), CRC checked.

    Attributes
    ----------
    payload : bytes
        The content (without the version 2 extended header and metadata).
    """

    payload: bytes


@dataclass(frozen=True)
class Skipped:
    """Content of a message whose body was read and CRC-checked but not decoded or kept (see
    :func:`skipped_message`).

    Attributes
    ----------
    size : int
        Body size, bytes (the whole body: a version 2 extended header and metadata included,
        neither of them looked at).
    """

    size: int


Content = Transform | Status | Text | Request | Raw | Skipped


@dataclass(frozen=True)
class Message:
    """A decoded, checked message.

    Attributes
    ----------
    header : Header
        The header as received.
    content : Transform, Status, Text, Request or Raw
        The content, by type.
    metadata : Mapping[str, str]
        Version 2 metadata (empty in version 1); read-only.
    message_id : int
        Version 2 message id (0 in version 1).
    device : str
        The device name: the metadata's ``IGTL_DEVICE_NAME`` when present (PLUS's way to send a
        name over 20 bytes), else the header's.
    """

    header: Header
    content: Content
    metadata: Mapping[str, str] = field(default_factory=lambda: MappingProxyType({}))
    message_id: int = 0
    device: str = ""

    @property
    def type(self) -> str:
        """Message type (``"TRANSFORM"``)."""
        return self.header.type

    @property
    def version(self) -> int:
        """Header version, 1 or 2."""
        return self.header.version

    @property
    def timestamp(self) -> float:
        """Timestamp in seconds."""
        return self.header.timestamp

    @property
    def transform_status(self) -> str | None:
        """PLUS's ``TransformStatus`` metadata (``OK``, ``MISSING``, ``OUT_OF_VIEW``,
        ``OUT_OF_VOLUME``, ``INVALID``), or ``None`` when absent (version 1, other senders)."""
        return self.metadata.get("TransformStatus")


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def _matrix_from_values(values: tuple[float, ...]) -> NDArray[np.float64]:
    m = np.zeros((4, 4))
    m[:3, :] = np.array(values, dtype=np.float64).reshape(4, 3).T
    m[3, 3] = 1.0
    return m


def _describe_bytes(raw: bytes) -> str:
    text = repr(raw.rstrip(b"\0"))
    return text if len(text) <= 50 else text[:47] + "..."


def _padded_ascii(
    raw: bytes,
    what: str,
    reason: str,
    allow_space: bool,
    allow_empty: bool,
    owner: str | Header = "",
) -> str:
    """The NUL-padded ASCII field ``raw`` as a str, or :class:`IgtlError` naming what is wrong
    (``owner``: the message type or header it belongs to, for the message)."""
    end = raw.find(b"\0")
    text, pad = (raw, b"") if end < 0 else (raw[:end], raw[end:])
    ok = (_PRINTABLE if allow_space else _PRINTABLE_NO_SPACE).fullmatch(text) is not None
    if ok and pad.count(0) == len(pad) and (text or allow_empty):
        return text.decode("ascii")
    prefix = _label(owner) if isinstance(owner, Header) else owner
    what = f"{prefix}: {what}" if prefix else what
    if not ok:
        raise IgtlError(
            reason,
            f"{what} {_describe_bytes(raw)}: expected printable ASCII"
            f"{'' if allow_space else ' without spaces'}, NUL-padded to {len(raw)} bytes",
        )
    if not text:
        raise IgtlError(reason, f"{what}: expected a non-empty name, got {len(raw)} NUL bytes")
    raise IgtlError(
        reason,
        f"{what} {_describe_bytes(raw)}: expected NUL padding after the name, found other "
        f"bytes after the first NUL",
    )


def _err(reason: str, header: Header, message: str) -> IgtlError:
    """An :class:`IgtlError` whose message starts with the message's type and device."""
    return IgtlError(reason, f"{_label(header)}: {message}")


def _label(header: Header) -> str:
    return f"{header.type} {header.device!r}"


def _decode_text(raw: bytes, encoding: int, what: str, reason: str, header: Header) -> str:
    if encoding == ENCODING_US_ASCII:
        codec = "ascii"
    elif encoding == ENCODING_UTF8:
        codec = "utf-8"
    else:
        raise _err(
            reason,
            header,
            f"{what}: expected encoding 3 (US-ASCII) or 106 (UTF-8), got MIBenum {encoding}",
        )
    try:
        return raw.decode(codec)
    except UnicodeDecodeError as exc:
        raise _err(
            reason,
            header,
            f"{what}: bytes are not valid {codec.upper()} ({exc.reason} at byte {exc.start})",
        ) from None


# --------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------


def _min_body(version: int, type_: str) -> tuple[int, int | None]:
    """(smallest, largest or None) body size a header of this version and type may announce."""
    if type_ == "TRANSFORM":
        lo, hi = _TRANSFORM_SIZE, _TRANSFORM_SIZE
    elif type_ == "STATUS":
        lo, hi = _STATUS_HEADER_SIZE, None
    elif type_ == "STRING":
        lo, hi = _STRING_HEADER_SIZE, _STRING_HEADER_SIZE + 0xFFFF
    elif type_.startswith(_QUERY_PREFIXES):
        lo, hi = 0, 0
    else:
        lo, hi = 0, None
    if version == 2:
        return lo + EXT_HEADER_SIZE, None
    return lo, hi


def decode_header(
    data: bytes | bytearray | memoryview, max_body_size: int = DEFAULT_MAX_BODY_SIZE
) -> Header:
    """Decode and check a 58-byte header, before its body is read.

    Parameters
    ----------
    data : bytes-like
        Exactly :data:`HEADER_SIZE` bytes.
    max_body_size : int
        Largest body size accepted, bytes.

    Returns
    -------
    Header

    Raises
    ------
    IgtlError
        ``header`` (not 58 bytes), ``version`` (not 1 or 2), ``type`` or ``device_name`` (not
        NUL-padded printable ASCII), ``body_size`` (over ``max_body_size``, or impossible for the
        type, e.g. a TRANSFORM v1 body other than 48 bytes).
    """
    raw = bytes(data)
    if len(raw) != HEADER_SIZE:
        raise IgtlError("header", f"header: expected {HEADER_SIZE} bytes, got {len(raw)}")
    version, type_raw, name_raw, stamp, body_size, crc = _HEADER.unpack(raw)
    if version not in (1, 2):
        raise IgtlError(
            "version",
            f"header version {version} (bytes {raw[:2].hex()}): expected 1 or 2 (not an "
            f"OpenIGTLink stream, or a newer protocol)",
        )
    type_ = _padded_ascii(type_raw, "message type", "type", allow_space=False, allow_empty=False)
    device = _padded_ascii(name_raw, "device name", "device_name", True, True, type_)
    if body_size > max_body_size:
        raise IgtlError(
            "body_size",
            f"{type_} {device!r}: body size {body_size} bytes is over the limit of "
            f"{max_body_size} bytes (refused before reading it)",
        )
    lo, hi = _min_body(version, type_)
    if body_size < lo or (hi is not None and body_size > hi):
        expected = f"{lo}" if hi == lo else f"at least {lo}" if hi is None else f"{lo} to {hi}"
        raise IgtlError(
            "body_size",
            f"{type_} {device!r} (v{version}): body size {body_size} bytes, expected {expected}",
        )
    return Header(version, type_, device, stamp, body_size, crc)


def _split_v2(header: Header, body: bytes) -> tuple[bytes, dict[str, str], int]:
    """(content, metadata, message id) of a version 2 body, every size checked."""
    if len(body) < EXT_HEADER_SIZE:
        raise _err(
            "extended_header",
            header,
            f"v2 body of {len(body)} bytes, expected at least the 12-byte extended header",
        )
    ext_size, meta_head_size, meta_size, message_id = _EXT_HEADER.unpack_from(body)
    if ext_size != EXT_HEADER_SIZE:
        raise _err(
            "extended_header",
            header,
            f"extended header size {ext_size}, expected {EXT_HEADER_SIZE}",
        )
    if EXT_HEADER_SIZE + meta_head_size + meta_size > len(body):
        raise _err(
            "metadata",
            header,
            f"extended header ({EXT_HEADER_SIZE}) + metadata header ({meta_head_size}) + "
            f"metadata ({meta_size}) = {EXT_HEADER_SIZE + meta_head_size + meta_size} bytes, more "
            f"than the body's {len(body)}",
        )
    content_end = len(body) - meta_head_size - meta_size
    content = body[EXT_HEADER_SIZE:content_end]
    metadata: dict[str, str] = {}
    if meta_head_size == 0:
        if meta_size != 0:
            raise _err(
                "metadata",
                header,
                f"metadata size {meta_size} with a metadata header size of 0, expected "
                f"a metadata header of 2 + 8 n bytes",
            )
        return content, metadata, message_id
    if meta_head_size < 2:
        raise _err(
            "metadata",
            header,
            f"metadata header size {meta_head_size}, expected 2 + 8 n bytes",
        )
    (count,) = _U16.unpack_from(body, content_end)
    if meta_head_size != 2 + 8 * count:
        raise _err(
            "metadata",
            header,
            f"metadata header size {meta_head_size} for {count} entries, expected "
            f"2 + 8 * {count} = {2 + 8 * count}",
        )
    entries = [_META_ENTRY.unpack_from(body, content_end + 2 + 8 * i) for i in range(count)]
    total = sum(k + v for k, _, v in entries)
    if total != meta_size:
        raise _err(
            "metadata",
            header,
            f"metadata entries add up to {total} bytes, the extended header says {meta_size}",
        )
    pos = content_end + meta_head_size
    for key_size, encoding, value_size in entries:
        key_raw = body[pos : pos + key_size]
        value_raw = body[pos + key_size : pos + key_size + value_size]
        pos += key_size + value_size
        if not key_raw:
            raise _err("metadata", header, "metadata key of 0 bytes, expected a name")
        try:
            key = key_raw.decode("utf-8")
        except UnicodeDecodeError:
            raise _err(
                "metadata", header, f"metadata key {key_raw[:40]!r} is not valid UTF-8"
            ) from None
        if key in metadata:
            raise _err("metadata", header, f"metadata key {key!r} appears twice")
        metadata[key] = _decode_text(
            value_raw, encoding, f"metadata value of {key!r}", "metadata", header
        )
    return content, metadata, message_id


def decode_transform(content: bytes | bytearray | memoryview) -> NDArray[np.float64]:
    """The 48-byte TRANSFORM content as a float64 4x4 pose with last row ``0 0 0 1``.

    Values are the float32 values sent, exactly; NaN and inf are kept (see
    :attr:`Transform.finite`), and rigidity is not checked (that is
    :func:`~trackloop.targeting.checks.check_pose`'s job).

    Raises
    ------
    IgtlError
        ``body_size`` if ``content`` is not 48 bytes.
    """
    raw = bytes(content)
    if len(raw) != _TRANSFORM_SIZE:
        raise IgtlError(
            "body_size", f"TRANSFORM content: expected {_TRANSFORM_SIZE} bytes, got {len(raw)}"
        )
    return _matrix_from_values(_TRANSFORM.unpack(raw))


def _decode_content(header: Header, content: bytes) -> Content:
    type_ = header.type
    if type_ == "TRANSFORM":
        if len(content) != _TRANSFORM_SIZE:
            raise _err(
                "body_size",
                header,
                f"content of {len(content)} bytes, expected {_TRANSFORM_SIZE} (12 float32)",
            )
        return Transform(_TRANSFORM.unpack(content))
    if type_ == "STATUS":
        if len(content) < _STATUS_HEADER_SIZE:
            raise _err(
                "body_size",
                header,
                f"content of {len(content)} bytes, expected at least {_STATUS_HEADER_SIZE}",
            )
        code, subcode, name_raw = _STATUS_HEAD.unpack_from(content)
        if code not in STATUS_CODES:
            raise _err("content", header, f"status code {code}, expected 0..19")
        error_name = _padded_ascii(name_raw, "error name", "content", True, True, header)
        tail = content[_STATUS_HEADER_SIZE:]
        if tail:
            if tail[-1] != 0:
                raise _err(
                    "content",
                    header,
                    f"status message of {len(tail)} bytes does not end with NUL",
                )
            tail = tail[:-1]
            if b"\0" in tail:
                raise _err(
                    "content",
                    header,
                    f"status message has a NUL at byte {tail.index(0)} before its end",
                )
        text = _decode_text(tail, ENCODING_UTF8, "status message", "content", header)
        return Status(code, subcode, error_name, text)
    if type_ == "STRING":
        if len(content) < _STRING_HEADER_SIZE:
            raise _err(
                "body_size",
                header,
                f"content of {len(content)} bytes, expected at least {_STRING_HEADER_SIZE}",
            )
        encoding, length = _STRING_HEAD.unpack_from(content)
        if len(content) != _STRING_HEADER_SIZE + length:
            raise _err(
                "body_size",
                header,
                f"string length field says {length} bytes, the content holds "
                f"{len(content) - _STRING_HEADER_SIZE}",
            )
        text = _decode_text(content[_STRING_HEADER_SIZE:], encoding, "string", "content", header)
        return Text(text, encoding)
    if type_.startswith(_REQUEST_PREFIXES):
        if type_.startswith(_QUERY_PREFIXES) and content:
            raise _err(
                "body_size",
                header,
                f"query with {len(content)} bytes of content, expected none",
            )
        return Request(type_[:3], type_[4:], content)
    return Raw(content)


def decode_body(header: Header, body: bytes | bytearray | memoryview) -> Message:
    """Check ``body`` against ``header`` (size, CRC) and decode it.

    Parameters
    ----------
    header : Header
        From :func:`decode_header`.
    body : bytes-like
        The ``header.body_size`` bytes that followed it.

    Returns
    -------
    Message

    Raises
    ------
    IgtlError
        ``body_size``, ``crc``, ``extended_header``, ``metadata``, ``content`` or
        ``device_name``, saying what was found and what was expected.
    """
    raw = bytes(body)
    if len(raw) != header.body_size:
        raise _err(
            "body_size",
            header,
            f"body of {len(raw)} bytes, the header says {header.body_size}",
        )
    _check_crc(header, body_crc(raw))
    if header.version == 2:
        content, metadata, message_id = _split_v2(header, raw)
    else:
        content, metadata, message_id = raw, {}, 0
    device = header.device
    full = metadata.get(DEVICE_NAME_KEY)
    if full is not None:
        if not (full.isascii() and full.isprintable() and full.startswith(header.device)):
            raise _err(
                "device_name",
                header,
                f"metadata {DEVICE_NAME_KEY} {full[:60]!r}, expected printable ASCII "
                f"beginning with the header's device name {header.device!r}",
            )
        if len(full) > _NAME_SIZE and len(header.device) != _NAME_SIZE:
            raise _err(
                "device_name",
                header,
                f"metadata {DEVICE_NAME_KEY} {full[:60]!r} is longer than 20 bytes but "
                f"the header holds only {len(header.device)} of them, expected its first 20",
            )
        if len(full) <= _NAME_SIZE and full != header.device:
            raise _err(
                "device_name",
                header,
                f"metadata {DEVICE_NAME_KEY} {full!r} differs from the header's device name",
            )
        device = full
    return Message(
        header=header,
        content=_decode_content(header, content),
        metadata=MappingProxyType(metadata),
        message_id=message_id,
        device=device,
    )


def _check_crc(header: Header, crc: int) -> None:
    if crc != header.crc:
        raise _err(
            "crc",
            header,
            f"body CRC-64 0x{crc:016x} does not match the header's 0x{header.crc:016x} "
            f"(corrupted or truncated body)",
        )


def skipped_message(header: Header, crc: int) -> Message:
    """The :class:`Message` of a body that was read but not kept, once its CRC is known.

    For a reader that has no use for a message's content (an ultrasound IMAGE beside the poses
    it reads): it computes the CRC of the body piece by piece as the bytes arrive
    (:func:`body_crc` with the running value) and drops them, and this checks the result. The
    message has :class:`Skipped` content, no metadata, message id 0 and the header's device
    name (a version 2 name over 20 characters is not looked up in the metadata).

    Parameters
    ----------
    header : Header
        From :func:`decode_header`.
    crc : int
        CRC-64 of the ``header.body_size`` bytes that followed it.

    Returns
    -------
    Message

    Raises
    ------
    IgtlError
        ``crc`` if ``crc`` is not the header's, as :func:`decode_body` says it.

    >>> wire = encode_message("IMAGE", "Probe", bytes(1000), timestamp=1.0)
    >>> h = decode_header(wire[:HEADER_SIZE])
    >>> skipped_message(h, body_crc(wire[HEADER_SIZE:])).content
    Skipped(size=1000)
    """
    _check_crc(header, crc)
    return Message(header=header, content=Skipped(header.body_size), device=header.device)


def decode(
    header_bytes: bytes | bytearray | memoryview,
    body_bytes: bytes | bytearray | memoryview,
    max_body_size: int = DEFAULT_MAX_BODY_SIZE,
) -> Message:
    """Decode and check one message: :func:`decode_header` then :func:`decode_body`.

    Parameters
    ----------
    header_bytes : bytes-like
        The 58 header bytes.
    body_bytes : bytes-like
        The body.
    max_body_size : int
        Largest body size accepted, bytes.

    Returns
    -------
    Message

    Raises
    ------
    IgtlError
        For anything the protocol does not allow; never returns a message that failed a check.
    """
    return decode_body(decode_header(header_bytes, max_body_size), body_bytes)


# --------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _ascii_field(value: object, what: str, size: int, allow_empty: bool = True) -> bytes:
    if not isinstance(value, str):
        raise InputError(f"{what}: expected a str, got {type(value).__name__}")
    if not (value.isascii() and value.isprintable()):
        raise InputError(f"{what} {value[:40]!r}: expected printable ASCII")
    raw = value.encode("ascii")
    if len(raw) > size:
        raise InputError(
            f"{what} {value[:40]!r}: expected at most {size} characters, got {len(raw)}"
        )
    if not raw and not allow_empty:
        raise InputError(f"{what}: expected a non-empty name")
    return raw


def _pack_metadata(metadata: Mapping[str, str]) -> tuple[bytes, bytes]:
    """(metadata header, metadata) in key order, values US-ASCII when they can be, else UTF-8."""
    items = []
    for key, value in metadata.items():
        if not isinstance(key, str) or not key:
            raise InputError(f"metadata key {key!r}: expected a non-empty str")
        if not isinstance(value, str):
            raise InputError(
                f"metadata value of {key!r}: expected a str, got {type(value).__name__}"
            )
        k = key.encode("utf-8")
        if value.isascii():
            v, enc = value.encode("ascii"), ENCODING_US_ASCII
        else:
            v, enc = value.encode("utf-8"), ENCODING_UTF8
        if len(k) > 0xFFFF or len(v) > 0xFFFFFFFF:
            raise InputError(f"metadata {key[:40]!r}: key or value too long for its size field")
        items.append((k, enc, v))
    if len(items) > 0xFFFF:
        raise InputError(f"metadata: {len(items)} entries, at most 65535 fit the count field")
    items.sort(key=lambda item: item[0])
    entries = b"".join(_META_ENTRY.pack(len(k), e, len(v)) for k, e, v in items)
    head = _U16.pack(len(items)) + entries
    return head, b"".join(k + v for k, _, v in items)


def encode_message(
    type_: str,
    device: str,
    content: bytes,
    timestamp: float,
    version: int = 1,
    metadata: Mapping[str, str] | None = None,
    message_id: int = 0,
) -> bytes:
    """Wire bytes of a message of any type around an already packed ``content``.

    Parameters
    ----------
    type_ : str
        Message type, 1 to 12 printable ASCII characters without spaces.
    device : str
        Device name, printable ASCII; at most 20 characters in version 1. In version 2 a longer
        name is cut to 20 in the header and sent whole as metadata ``IGTL_DEVICE_NAME``.
    content : bytes
        The packed content.
    timestamp : float
        Seconds (e.g. ``time.time()``), sent as 32.32 fixed point.
    version : int
        Header version: 1, or 2 (extended header and metadata).
    metadata : Mapping[str, str], optional
        Version 2 only. Keys are sent as UTF-8, values as US-ASCII when possible, else UTF-8.
    message_id : int
        Version 2 only: the extended header's message id (uint32).

    Returns
    -------
    bytes
        Header and body.

    Raises
    ------
    InputError
        For a value the wire cannot carry, naming it.
    """
    if version not in (1, 2) or isinstance(version, bool):
        raise InputError(f"version: expected 1 or 2, got {version!r}")
    type_raw = _ascii_field(type_, "message type", _TYPE_SIZE, allow_empty=False)
    if b" " in type_raw:
        raise InputError(f"message type {type_!r}: expected no spaces")
    if not isinstance(device, str):
        raise InputError(f"device name: expected a str, got {type(device).__name__}")
    meta = dict(metadata or {})
    if len(device) > _NAME_SIZE and version == 2:
        name_raw = _ascii_field(device[:_NAME_SIZE], "device name", _NAME_SIZE)
        _ascii_field(device, "device name", len(device))
        if meta.setdefault(DEVICE_NAME_KEY, device) != device:
            raise InputError(
                f"metadata {DEVICE_NAME_KEY} {meta[DEVICE_NAME_KEY]!r}: differs from the device "
                f"name {device!r}"
            )
    else:
        name_raw = _ascii_field(
            device, "device name (v1: a name over 20 needs version 2)", _NAME_SIZE
        )
    if not _is_int(message_id) or not 0 <= message_id < _TWO32:
        raise InputError(f"message_id: expected an int in [0, 2^32), got {message_id!r}")
    if version == 1:
        if meta:
            raise InputError("metadata: version 1 messages carry none, use version=2")
        if message_id:
            raise InputError("message_id: version 1 messages carry none, use version=2")
        body = bytes(content)
    else:
        meta_head, meta_data = _pack_metadata(meta)
        body = b"".join(
            (
                _EXT_HEADER.pack(EXT_HEADER_SIZE, len(meta_head), len(meta_data), message_id),
                bytes(content),
                meta_head,
                meta_data,
            )
        )
    header = _HEADER.pack(
        version, type_raw, name_raw, timestamp_to_fixed(timestamp), len(body), body_crc(body)
    )
    return header + body


def encode_transform(
    device: str,
    T: object,
    timestamp: float,
    version: int = 1,
    metadata: Mapping[str, str] | None = None,
    message_id: int = 0,
    allow_nonfinite: bool = False,
) -> bytes:
    """Wire bytes of a TRANSFORM: the pose ``T`` (4x4, mm) as 12 float32.

    Parameters
    ----------
    device : str
        Device (tool) name, e.g. ``"StylusToTracker"``.
    T : array_like (4, 4)
        The pose; its last row must be ``0 0 0 1`` (the wire cannot carry another). Rounded to
        float32; rigidity is not checked.
    timestamp : float
        Seconds.
    version, metadata, message_id
        As in :func:`encode_message`.
    allow_nonfinite : bool
        Let NaN / inf through (to test receivers); refused by default.

    Returns
    -------
    bytes

    Raises
    ------
    InputError
        If ``T`` is not a 4x4 array of numbers with last row ``0 0 0 1``, has NaN or inf (unless
        allowed), or has values beyond float32's range.
    """
    A = np.asarray(T)
    if A.dtype.kind not in "iuf" or A.shape != (4, 4):
        raise InputError(
            f"TRANSFORM {device!r}: expected a 4x4 array of numbers, got dtype {A.dtype} and "
            f"shape {A.shape}"
        )
    rows = A.astype(np.float64).tolist()
    if rows[3] != [0.0, 0.0, 0.0, 1.0]:
        raise InputError(
            f"TRANSFORM {device!r}: last row {rows[3]}, expected 0 0 0 1 (the wire carries "
            f"only the top 3 rows)"
        )
    values = [rows[r][c] for c in range(4) for r in range(3)]  # columns of R, then translation
    if not allow_nonfinite and not all(map(math.isfinite, values)):
        raise InputError(f"TRANSFORM {device!r}: expected finite values, found NaN or inf")
    try:
        content = _TRANSFORM.pack(*values)  # rounds to nearest float32, as a C cast does
    except OverflowError:
        raise InputError(f"TRANSFORM {device!r}: values beyond float32's range (3.4e38)") from None
    return encode_message("TRANSFORM", device, content, timestamp, version, metadata, message_id)


def encode_status(
    device: str,
    code: int,
    timestamp: float,
    subcode: int = 0,
    error_name: str = "",
    message: str = "",
    version: int = 1,
    metadata: Mapping[str, str] | None = None,
    message_id: int = 0,
) -> bytes:
    """Wire bytes of a STATUS (as the reference library packs it: message UTF-8, NUL-terminated).

    Parameters
    ----------
    device : str
        Device name (PLUS's keep-alive has an empty one).
    code : int
        Status code, 0..19 (:data:`STATUS_CODES`; 1 is OK).
    timestamp : float
        Seconds.
    subcode : int
        Device-specific subcode (int64).
    error_name : str
        At most 20 printable ASCII characters.
    message : str
        Status message, without NUL.
    version, metadata, message_id
        As in :func:`encode_message`.

    Returns
    -------
    bytes

    Raises
    ------
    InputError
        For a code, subcode, name or message the wire cannot carry.
    """
    if not _is_int(code) or code not in STATUS_CODES:
        raise InputError(f"status code: expected an int in 0..19, got {code!r}")
    if not _is_int(subcode) or not -(1 << 63) <= subcode < 1 << 63:
        raise InputError(f"status subcode: expected an int64, got {subcode!r}")
    name_raw = _ascii_field(error_name, "status error name", _NAME_SIZE)
    if not isinstance(message, str) or "\0" in message:
        raise InputError("status message: expected a str without NUL characters")
    content = _STATUS_HEAD.pack(code, subcode, name_raw) + message.encode("utf-8") + b"\0"
    return encode_message("STATUS", device, content, timestamp, version, metadata, message_id)


def encode_string(
    device: str,
    text: str,
    timestamp: float,
    encoding: int | None = None,
    version: int = 1,
    metadata: Mapping[str, str] | None = None,
    message_id: int = 0,
) -> bytes:
    """Wire bytes of a STRING.

    Parameters
    ----------
    device : str
        Device name.
    text : str
        The string, at most 65535 bytes once encoded.
    timestamp : float
        Seconds.
    encoding : int, optional
        :data:`ENCODING_US_ASCII` (3) or :data:`ENCODING_UTF8` (106); by default US-ASCII when
        ``text`` is ASCII, else UTF-8.
    version, metadata, message_id
        As in :func:`encode_message`.

    Returns
    -------
    bytes

    Raises
    ------
    InputError
        If ``text`` is not a str, does not fit its encoding or is too long.
    """
    if not isinstance(text, str):
        raise InputError(f"STRING text: expected a str, got {type(text).__name__}")
    if encoding is None:
        encoding = ENCODING_US_ASCII if text.isascii() else ENCODING_UTF8
    if encoding == ENCODING_US_ASCII:
        if not text.isascii():
            raise InputError("STRING text: not ASCII, expected encoding=106 (UTF-8)")
        raw = text.encode("ascii")
    elif encoding == ENCODING_UTF8:
        raw = text.encode("utf-8")
    else:
        raise InputError(f"STRING encoding: expected 3 (US-ASCII) or 106 (UTF-8), got {encoding!r}")
    if len(raw) > 0xFFFF:
        raise InputError(f"STRING text: {len(raw)} bytes, at most 65535 fit the length field")
    content = _STRING_HEAD.pack(encoding, len(raw)) + raw
    return encode_message("STRING", device, content, timestamp, version, metadata, message_id)


def encode_request(
    type_: str,
    device: str,
    timestamp: float,
    version: int = 1,
    metadata: Mapping[str, str] | None = None,
    message_id: int = 0,
) -> bytes:
    """Wire bytes of a query without content: ``GET_STATUS``, ``GET_TRANS``, ``STP_TDATA``, ...

    A client of PLUS Server gets version 2 messages (and their ``TransformStatus`` metadata) only
    after it has sent one itself, e.g. ``encode_request("GET_STATUS", "", t, version=2)``.

    Raises
    ------
    InputError
        If ``type_`` does not start with ``GET_`` or ``STP_``, or as :func:`encode_message`.
    """
    if not isinstance(type_, str) or not type_.startswith(_QUERY_PREFIXES):
        raise InputError(f"query type {type_!r}: expected GET_* or STP_*")
    return encode_message(type_, device, b"", timestamp, version, metadata, message_id)
