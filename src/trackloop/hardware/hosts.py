"""Host names and addresses a user gives: the tracker and robot links' ``host``, the virtual
lab's, ``tracker-check --host``, ``study --scheduler``.

A host is an IP address (``127.0.0.1``, ``::1``, ``fe80::1%eth0``) or a name of dot-separated
labels of letters, digits, ``-`` and ``_`` (``localhost``, ``plus-server.lab``, ``tracker_1``),
at most 253 characters: printable ASCII without spaces. Anything else (a newline, a space, a
URL, an empty string) is refused before any connection is tried, in one line that shows what
was given.

>>> check_host("plus-server.lab")
'plus-server.lab'
>>> [is_host(h) for h in ("::1", "10.0.0.5", "a\\nb", "my host", "http://x", "")]
[True, True, False, False, False, False]
"""

from __future__ import annotations

import ipaddress
import re

from trackloop.errors import InputError

#: Longest host name (DNS: 253 characters).
MAX_HOST_CHARS = 253
_LABEL = re.compile(r"^[A-Za-z0-9_](?:[A-Za-z0-9_-]{0,61}[A-Za-z0-9_])?$")


def is_host(value: object) -> bool:
    """True for an IP address or a host name as the module docstring says."""
    if not isinstance(value, str) or not value or len(value) > MAX_HOST_CHARS:
        return False
    if not (value.isascii() and value.isprintable()) or " " in value:
        return False
    try:
        ipaddress.ip_address(value)
        return True
    except ValueError:
        pass
    name = value[:-1] if value.endswith(".") else value
    return bool(name) and all(_LABEL.match(label) for label in name.split("."))


def check_host(value: object, field: str = "host") -> str:
    """``value`` if it is a host (:func:`is_host`), else :class:`InputError` naming ``field``."""
    if not is_host(value):
        raise InputError(
            f"{field}: expected a host name (letters, digits, '-', '_', '.') or an IP address, "
            f"got {value!r}"
        )
    assert isinstance(value, str)
    return value


def split_address(text: str, field: str, schemes: tuple[str, ...] = ("tcp",)) -> tuple[str, int]:
    """``(host, port)`` of ``host:port`` or ``SCHEME://host:port`` (an IPv6 host in brackets:
    ``tcp://[::1]:8786``), or :class:`InputError` naming ``field`` and the forms expected."""
    forms = " or ".join([f"{s}://host:port" for s in schemes] + ["host:port"])
    expected = f"{field}: expected {forms} (e.g. tcp://10.0.0.5:8786), got {text!r}"
    rest = text
    if "://" in text:
        scheme, rest = text.split("://", 1)
        if scheme.lower() not in schemes:
            raise InputError(expected)
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isascii() or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise InputError(expected)
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
        if ":" not in host:
            raise InputError(expected)
    elif ":" in host:  # an IPv6 address without brackets: its port cannot be told apart
        raise InputError(expected)
    if not is_host(host):
        raise InputError(expected)
    return host, int(port)
