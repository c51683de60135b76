"""Hardware links: the OpenIGTLink wire codec (:mod:`trackloop.hardware.igtl`) and blocking TCP
message streams with deadlines (:mod:`trackloop.hardware.transport`) to talk to an optical
tracker through PLUS Server or 3D Slicer.

Nothing here checks that a pose is rigid: a decoded TRANSFORM is a float64 4x4 with last row
``0 0 0 1`` and a ``finite`` flag, and the layers above run
:func:`trackloop.targeting.checks.check_pose` on it like on every pose they read.
"""

from trackloop.hardware.igtl import (
    DEFAULT_MAX_BODY_SIZE,
    ConnectionClosed,
    Header,
    IgtlError,
    Message,
    Raw,
    Request,
    Skipped,
    Status,
    Text,
    Transform,
    decode,
    decode_body,
    decode_header,
    decode_transform,
    encode_message,
    encode_request,
    encode_status,
    encode_string,
    encode_transform,
)
from trackloop.hardware.transport import IgtlServer, IgtlStream, connect

__all__ = [
    "DEFAULT_MAX_BODY_SIZE",
    "ConnectionClosed",
    "Header",
    "IgtlError",
    "IgtlServer",
    "IgtlStream",
    "Message",
    "Raw",
    "Request",
    "Skipped",
    "Status",
    "Text",
    "Transform",
    "connect",
    "decode",
    "decode_body",
    "decode_header",
    "decode_transform",
    "encode_message",
    "encode_request",
    "encode_status",
    "encode_string",
    "encode_transform",
]
