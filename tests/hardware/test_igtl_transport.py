"""Message streams and the server: deadlines, end of stream, failed streams, send timeouts,
several clients, broadcast, callbacks, loopback-only listening, threads that stop on close.

Every socket here is a socketpair or listens on 127.0.0.1, port 0; every wait is bounded."""

from __future__ import annotations

import logging
import queue
import signal
import socket
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

from trackloop.errors import InputError
from trackloop.hardware.igtl import (
    ConnectionClosed,
    IgtlError,
    Message,
    Status,
    Transform,
    encode_request,
    encode_status,
    encode_string,
    encode_transform,
)
from trackloop.hardware.transport import IgtlServer, IgtlStream, connect

POSE = np.array(
    [[0.0, -1.0, 0.0, 10.0], [1.0, 0.0, 0.0, 20.0], [0.0, 0.0, 1.0, 30.0], [0.0, 0.0, 0.0, 1.0]]
)


def pair(message_timeout_s: float = 1.0) -> tuple[IgtlStream, socket.socket]:
    a, b = socket.socketpair()
    return IgtlStream(a, message_timeout_s=message_timeout_s, name="test"), b


def wait_until(condition: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return bool(condition())


# ---------------------------------------------------------------------------------------------
# IgtlStream
# ---------------------------------------------------------------------------------------------


def test_reads_messages_however_the_bytes_are_cut():
    wires = [
        encode_transform("Stylus", POSE, 1.0),
        encode_status("", 1, 2.0),
        encode_string("CMD", "x" * 1000, 3.0, version=2),
    ]
    stream, peer = pair()
    with stream, peer:
        peer.sendall(b"".join(wires))  # several messages in one send
        got = [stream.read_message(1.0) for _ in wires]
        assert [m.type for m in got if m] == ["TRANSFORM", "STATUS", "STRING"]
        for i in range(0, len(wires[0]), 7):  # 7 bytes at a time, within the deadline
            peer.sendall(wires[0][i : i + 7])
        msg = stream.read_message(1.0)
        assert msg is not None and isinstance(msg.content, Transform)
        assert np.array_equal(msg.content.matrix, POSE)
        assert stream.remote_version == 1


def test_timeout_returns_none_on_time():
    stream, peer = pair()
    with stream, peer:
        start = time.monotonic()
        assert stream.read_message(0.1) is None
        assert 0.09 <= time.monotonic() - start < 0.3
        start = time.monotonic()
        assert stream.read_message(0.0) is None
        assert time.monotonic() - start < 0.05
        peer.sendall(encode_status("", 1, 0.0))
        time.sleep(0.05)
        assert stream.read_message(0.0) is not None  # timeout 0 still reads what has arrived


def test_a_second_reader_waits_no_longer_than_its_own_timeout():
    stream, peer = pair()
    with stream, peer:
        other = threading.Thread(target=stream.read_message, args=(0.25,), daemon=True)
        other.start()
        time.sleep(0.05)
        start = time.monotonic()
        assert stream.read_message(0.05) is None
        assert time.monotonic() - start < 0.2
        other.join(1.0)


def test_end_of_stream_between_and_within_messages():
    stream, peer = pair()
    with stream:
        peer.close()
        with pytest.raises(ConnectionClosed) as info:
            stream.read_message(1.0)
        assert not info.value.mid_message and "between messages" in str(info.value)
        with pytest.raises(IgtlError) as again:
            stream.read_message(1.0)
        assert again.value.reason == "failed"  # and stays so, naming the first error
        assert "peer closed" in str(again.value)
    stream, peer = pair()
    with stream:
        peer.sendall(encode_transform("Stylus", POSE, 1.0)[:70])
        peer.close()
        with pytest.raises(ConnectionClosed) as info:
            stream.read_message(1.0)
        assert info.value.mid_message
        assert "70 of 106 bytes of a TRANSFORM 'Stylus'" in str(info.value)


def test_a_bad_message_fails_the_stream_and_nothing_after_it_is_read():
    bad = bytearray(encode_transform("Stylus", POSE, 1.0))
    bad[-1] ^= 1
    stream, peer = pair()
    with stream, peer:
        peer.sendall(bytes(bad) + encode_transform("Stylus", POSE, 2.0))
        with pytest.raises(IgtlError) as info:
            stream.read_message(1.0)
        assert info.value.reason == "crc" and str(info.value).startswith("test: ")
        assert stream.failed is info.value
        with pytest.raises(IgtlError, match="earlier error"):
            stream.read_message(1.0)


def test_send_times_out_when_the_peer_does_not_read():
    a, b = socket.socketpair()
    for s in (a, b):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stream = IgtlStream(a, name="slow reader")
    with stream, b:
        start = time.monotonic()
        with pytest.raises(IgtlError) as info:
            stream.send(b"\0" * (4 << 20), timeout_s=0.2)
        assert info.value.reason == "send_timeout"
        assert 0.2 <= time.monotonic() - start < 0.6
        with pytest.raises(IgtlError, match="earlier error"):  # part was written: framing lost
            stream.send(b"x", timeout_s=0.1)


def test_send_to_a_closed_peer_and_after_close():
    stream, peer = pair()
    peer.close()
    with pytest.raises(ConnectionClosed):
        for _ in range(100):  # the first sends may still land in the buffer
            stream.send(b"\0" * 65536, timeout_s=0.2)
    stream.close()
    stream.close()  # idempotent
    with pytest.raises(ConnectionClosed):
        stream.read_message(0.1)


def test_bad_arguments():
    stream, peer = pair()
    with stream, peer:
        for bad in (-1, float("nan"), float("inf"), "1", None, True):
            with pytest.raises(InputError, match="timeout_s"):
                stream.read_message(bad)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="message_timeout_s"):
        pair(message_timeout_s=-1.0)


def test_connect_refused_is_an_igtl_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nobody listens there now
    start = time.monotonic()
    with pytest.raises(IgtlError) as info:
        connect("127.0.0.1", port, timeout_s=1.0)
    assert info.value.reason == "connect" and f"127.0.0.1:{port}" in str(info.value)
    assert time.monotonic() - start < 1.5


# ---------------------------------------------------------------------------------------------
# IgtlServer
# ---------------------------------------------------------------------------------------------


def test_server_listens_on_loopback_only_unless_told():
    for host in ("0.0.0.0", "", "192.168.1.10", "example.org", "::"):
        with pytest.raises(InputError, match="allow_remote"):
            IgtlServer(host=host)
    with IgtlServer(host="localhost") as server:
        assert server.host == "127.0.0.1" and server.port > 0


def test_two_clients_broadcast_and_callbacks():
    got: queue.Queue[tuple[str, Message]] = queue.Queue()

    def on_message(client: IgtlStream, msg: Message) -> None:
        got.put((client.name, msg))
        if msg.type == "GET_STATUS":  # answer the asking client only
            client.send(encode_status("", 1, 0.0))

    before = threading.active_count()
    with IgtlServer(on_message=on_message) as server:
        slicer = connect("127.0.0.1", server.port)
        loop = connect("127.0.0.1", server.port)
        assert server.wait_for_clients(2, 2.0)
        assert server.broadcast(encode_transform("Stylus", POSE, 5.0)) == 2
        for client in (slicer, loop):
            msg = client.read_message(2.0)
            assert msg is not None and msg.device == "Stylus" and msg.timestamp == 5.0
        loop.send(encode_request("GET_STATUS", "", 0.0, version=2))
        name, msg = got.get(timeout=2.0)
        assert msg.type == "GET_STATUS" and msg.version == 2
        reply = loop.read_message(2.0)
        assert reply is not None and reply.content == Status(1)
        assert slicer.read_message(0.1) is None  # the reply went to the asker only
        [server_side] = [c for c in server.clients if c.name == name]
        assert server_side.remote_version == 2
        slicer.close()
        assert wait_until(lambda: len(server.clients) == 1)
        loop.close()
    assert wait_until(lambda: threading.active_count() <= before, 1.0)


def test_a_callback_that_raises_is_logged_and_the_client_kept(caplog: pytest.LogCaptureFixture):
    calls: list[str] = []

    def on_message(client: IgtlStream, msg: Message) -> None:
        calls.append(msg.type)
        raise RuntimeError("boom")

    with IgtlServer(on_message=on_message) as server, connect("127.0.0.1", server.port) as c:
        with caplog.at_level(logging.ERROR, logger="trackloop.hardware.transport"):
            c.send(encode_status("", 1, 0.0) * 2)
            assert wait_until(lambda: len(calls) == 2)
        assert "on_message raised" in caplog.text and len(server.clients) == 1


def test_a_client_sending_garbage_is_dropped_the_others_kept(caplog: pytest.LogCaptureFixture):
    with IgtlServer() as server:
        good = connect("127.0.0.1", server.port)
        bad = connect("127.0.0.1", server.port)
        assert server.wait_for_clients(2, 2.0)
        with caplog.at_level(logging.WARNING, logger="trackloop.hardware.transport"):
            bad.send(b"GET / HTTP/1.1\r\n\r\n")
            assert wait_until(lambda: len(server.clients) == 1)
        assert "dropping OpenIGTLink client" in caplog.text and "version" in caplog.text
        with pytest.raises(ConnectionClosed):
            bad.read_message(1.0)
        assert server.broadcast(encode_status("", 1, 0.0)) == 1
        assert good.read_message(1.0) is not None
        good.close()
        bad.close()


def test_max_clients():
    with IgtlServer(max_clients=1) as server:
        first = connect("127.0.0.1", server.port)
        assert server.wait_for_clients(1, 2.0)
        second = connect("127.0.0.1", server.port)  # accepted, told why, then closed
        told = second.read_message(2.0)
        assert told is not None and isinstance(told.content, Status)
        assert (told.content.code, told.content.error_name) == (11, "SERVER_FULL")
        assert second.read_message(2.0) is not None  # the same as a STRING
        with pytest.raises(ConnectionClosed):
            second.read_message(2.0)
        assert len(server.clients) == 1
        first.close()
        second.close()


def test_close_stops_every_thread_within_a_second_and_clients_see_the_end():
    server = IgtlServer()

    def threads() -> list[threading.Thread]:
        mine = (f"igtl-accept-{server.port}", f"igtl-client-{server.port}-")
        return [t for t in threading.enumerate() if t.name.startswith(mine)]

    clients = [connect("127.0.0.1", server.port) for _ in range(3)]
    assert server.wait_for_clients(3, 2.0)
    assert len(threads()) == 4 and all(t.daemon for t in threads())  # accept + 3 readers
    start = time.monotonic()
    server.close()
    assert time.monotonic() - start < 1.0
    assert threads() == []
    for client in clients:
        with pytest.raises(ConnectionClosed):
            client.read_message(1.0)
        client.close()
    server.close()  # idempotent
    assert not server.wait_for_clients(1, 0.1)


def test_loopback_round_trip(capsys: pytest.CaptureFixture[str]):
    """An echo server: each TRANSFORM comes back; the library prints nothing and installs no
    signal handler."""
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def echo(client: IgtlStream, msg: Message) -> None:
        assert isinstance(msg.content, Transform)
        client.send(encode_transform(msg.device, msg.content.matrix, msg.timestamp))

    with IgtlServer(on_message=echo) as server, connect("127.0.0.1", server.port) as c:
        start = time.monotonic()
        for i in range(200):
            c.send(encode_transform("Stylus", POSE, float(i)))
            back = c.read_message(1.0)
            assert back is not None and back.timestamp == float(i)
        assert time.monotonic() - start < 5.0
    out, err = capsys.readouterr()
    assert out == "" and err == ""
    assert {sig: signal.getsignal(sig) for sig in handlers} == handlers
