"""A host is a name or an IP address: a newline, a space, a URL in a ``host`` setting (tracker
link, robot link, virtual lab) is refused in one line before any connection."""

from __future__ import annotations

import pytest

from trackloop.errors import InputError
from trackloop.hardware.hosts import check_host, is_host, split_address
from trackloop.hardware.robot_link import RobotLinkConfig
from trackloop.hardware.tracker_link import TrackerLinkConfig
from trackloop.hardware.virtual_lab import VirtualLabConfig

BAD = ["a\nb", "host\n", " host", "a b", "http://x", "", "x" * 254, "tracker\x00", "héte", "a..b"]
GOOD = ["127.0.0.1", "::1", "fe80::1%eth0", "localhost", "plus-server.lab", "tracker_1", "0.0.0.0"]


@pytest.mark.parametrize("host", GOOD)
def test_names_and_addresses_are_hosts(host: str) -> None:
    assert is_host(host) and check_host(host) == host
    assert TrackerLinkConfig(host=host).host == host
    assert RobotLinkConfig(host=host).host == host


@pytest.mark.parametrize("host", [*BAD, None, 5])
def test_anything_else_is_refused_in_one_line(host: object) -> None:
    assert not is_host(host)
    for make, where in (
        (lambda: TrackerLinkConfig.from_mapping({"host": host}, "s.toml [tracker]"), "tracker"),
        (lambda: RobotLinkConfig.from_mapping({"host": host}, "robot"), "robot"),
        (lambda: VirtualLabConfig.from_mapping({"host": host}), "lab"),
    ):
        with pytest.raises(InputError) as err:
            make()
        msg = str(err.value)
        assert "host: expected a host name" in msg and repr(host) in msg, (where, msg)
        assert "\n" not in msg


def test_addresses_split_into_host_and_port() -> None:
    assert split_address("tcp://10.0.0.5:8786", "--scheduler") == ("10.0.0.5", 8786)
    assert split_address("[::1]:8786", "--scheduler") == ("::1", 8786)
    for bad in ("tcp://h:0", "tcp://h:99999", "tcp://h:x", "udp://h:1", "h", "tcp://:1"):
        with pytest.raises(InputError, match="--scheduler: expected tcp://host:port"):
            split_address(bad, "--scheduler")


def test_a_device_name_longer_than_the_cap_is_refused_by_the_link_config() -> None:
    from trackloop.hardware.tracker_link import MAX_NAME_CHARS, TrackerLinkConfig

    TrackerLinkConfig(tool="T" * MAX_NAME_CHARS)  # 21..64: matched through v2 metadata
    with pytest.raises(InputError, match=f"at most {MAX_NAME_CHARS} characters"):
        TrackerLinkConfig(tool="T" * (MAX_NAME_CHARS + 1))
