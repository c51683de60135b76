"""A PLUS-like OpenIGTLink server in a process of its own: an ultrasound IMAGE beside the tool's
TRANSFORM on one connection, to measure whether the tracker link keeps up (``trackloop bench``,
``tests/hardware/test_tracker_throughput.py``).

PLUS Server that also streams an ultrasound probe sends, on the same connection as the tool's
pose at the tracker's rate (200 Hz here), a 640x480 8-bit IMAGE of about 307 kB at the probe's
frame rate (30 fps): about 9 MB/s. :func:`start` runs such a server in a child Python process,
so that the reader competes with it only for the CPU, as it would with a real PLUS Server on the
same machine; :func:`serve` is what that process runs.

The stream (:class:`StreamPlan`)
--------------------------------
* Tool frame ``k`` (``0 <= k < tool_frames``) is scheduled at ``t0 + k / tool_hz`` and image
  ``j`` at ``t0 + (j + 1/2) / image_fps``, ``t0`` a little after the client connected; each is
  sent as soon as its time has come, in the order of their times, none dropped (a sender that
  runs late sends the frames it owes back to back, as fast as the socket takes them). Both are
  version 2 messages, as PLUS sends a client that has sent one (trackloop's handshake).
* The tool frame's header timestamp is its scheduled time on the machine's monotonic clock
  (``time.monotonic()``, shared by all processes on Linux), so that a reader can tell how late
  it hands a frame out. Its pose is a pure translation: x is ``k + 1`` mm, y the server's own
  run-queue wait so far (ms, from ``/proc/thread-self/schedstat``; 0 where that is missing): the
  time the server was ready to run but the machine gave its core to someone else, which delays
  its frames through no fault of the reader. Metadata ``TransformStatus`` is ``OK``.
* The image is :data:`IMAGE_BYTES` of noise with the frame number in its first four bytes, a
  new CRC each frame (:func:`encode_image`, the IMAGE layout of ``image.md``).
* Sends are blocking with a deadline (``send_timeout_s``): a reader that stops reading stops the
  server instead of hanging it. Sending ends by ``seconds + grace_s`` after the start; the
  server then shuts its side down (the client reads to the end of the stream) and waits up to
  ``grace_s`` more for the client to close. A client that does not come within
  ``accept_timeout_s`` ends it too. It listens on 127.0.0.1 only.

The child prints two JSON lines on its standard output, ``{"listening": port}`` then the
summary (:meth:`PeerProcess.result`).
"""

from __future__ import annotations

import contextlib
import json
import math
import selectors
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import Any, Final

import numpy as np

from trackloop.errors import InputError
from trackloop.hardware.igtl import body_crc, encode_message, encode_transform

__all__ = [
    "IMAGE_BYTES",
    "PeerProcess",
    "StreamPlan",
    "encode_image",
    "run_queue_wait_s",
    "serve",
    "start",
]

#: Pixels of the default image: 640 x 480, 8-bit (one component).
IMAGE_BYTES: Final[int] = 640 * 480
_IMAGE_HEAD = struct.Struct(">HBBBB3H12f6H")  # 72 bytes: image.md, header version 1
_SCALAR_UINT8 = 3
_LITTLE_ENDIAN = 2  # as the reference library on x86 writes it (irrelevant for 8-bit)
_LPS = 2


def run_queue_wait_s() -> float:
    """Seconds the calling thread has spent ready to run but waiting for a core (the second
    field of ``/proc/thread-self/schedstat``); 0.0 where the kernel does not provide it."""
    try:
        with open("/proc/thread-self/schedstat", encoding="ascii") as f:
            return int(f.read().split()[1]) / 1e9
    except (OSError, ValueError, IndexError):
        return 0.0


def encode_image(
    device: str,
    pixels: np.ndarray,
    timestamp: float,
    spacing_mm: tuple[float, float] = (0.2, 0.2),
    version: int = 2,
    metadata: Mapping[str, str] | None = None,
) -> bytes:
    """Wire bytes of an 8-bit, one-component 2D IMAGE (``image.md``, image header version 1).

    Parameters
    ----------
    device : str
        Device name (PLUS: ``Image_Reference``, ...).
    pixels : ndarray (rows, columns) of uint8
        The image, row by row.
    timestamp : float
        Seconds.
    spacing_mm : (float, float)
        Pixel size along columns and rows, mm; the image's centre is put at
        ``spacing * (size - 1) / 2`` (the protocol gives the centre, not the corner), LPS.
    version, metadata
        As in :func:`~trackloop.hardware.igtl.encode_message`.

    Returns
    -------
    bytes

    Raises
    ------
    InputError
        ``pixels`` not a 2D uint8 array of at most 65535 per side.
    """
    a = np.ascontiguousarray(pixels)
    if a.dtype != np.uint8 or a.ndim != 2 or not 0 < max(a.shape) <= 0xFFFF or 0 in a.shape:
        raise InputError(
            f"IMAGE {device!r}: expected a 2D uint8 array of 1..65535 per side, got dtype "
            f"{a.dtype} and shape {a.shape}"
        )
    rows, cols = a.shape
    sx, sy = (float(v) for v in spacing_mm)
    head = _IMAGE_HEAD.pack(
        1,
        1,
        _SCALAR_UINT8,
        _LITTLE_ENDIAN,
        _LPS,
        cols,
        rows,
        1,
        sx, 0.0, 0.0,  # transverse (i) axis, scaled by the spacing
        0.0, sy, 0.0,  # j axis
        0.0, 0.0, 1.0,  # normal (k)
        sx * (cols - 1) / 2.0, sy * (rows - 1) / 2.0, 0.0,  # centre
        0, 0, 0,
        cols, rows, 1,
    )  # fmt: skip
    return encode_message(
        "IMAGE", device, head + a.tobytes(), timestamp, version=version, metadata=metadata
    )


@dataclass(frozen=True, slots=True)
class StreamPlan:
    """What the PLUS-like server streams (see the module docstring).

    Attributes
    ----------
    seconds : float
        Length of the stream, s (0.2 .. 600).
    tool_hz : float
        Tool frames per second (1 .. 2000; 200 as a PLUS tracker stream).
    image_fps : float
        Images per second (0 .. 200; 0: none).
    image_rows, image_cols : int
        Image size, pixels (640 x 480 by default: 307,200 bytes).
    tool : str
        The tool's device name.
    image_device : str
        The image's device name.
    send_timeout_s : float
        Longest wait for the reader to take one message, s.
    grace_s : float
        Time after ``seconds`` the server may take to send what it owes, s.
    accept_timeout_s : float
        Longest wait for the client, s.
    """

    seconds: float = 3.0
    tool_hz: float = 200.0
    image_fps: float = 30.0
    image_rows: int = 480
    image_cols: int = 640
    tool: str = "ToolToTracker"
    image_device: str = "Image_Reference"
    send_timeout_s: float = 2.0
    grace_s: float = 2.0
    accept_timeout_s: float = 20.0

    def __post_init__(self) -> None:
        for name, lo, hi in (
            ("seconds", 0.2, 600.0),
            ("tool_hz", 1.0, 2000.0),
            ("image_fps", 0.0, 200.0),
            ("send_timeout_s", 0.01, 60.0),
            ("grace_s", 0.0, 60.0),
            ("accept_timeout_s", 0.01, 600.0),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not lo <= v <= hi:
                raise InputError(f"{name}: expected a number in {lo:g}..{hi:g}, got {v!r}")
        for name in ("image_rows", "image_cols"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 4096:
                raise InputError(f"{name}: expected a whole number in 1..4096, got {v!r}")

    @property
    def tool_frames(self) -> int:
        """Tool frames the stream holds."""
        return max(1, round(self.seconds * self.tool_hz))

    @property
    def images(self) -> int:
        """Images the stream holds."""
        return round(self.seconds * self.image_fps)

    @property
    def image_bytes(self) -> int:
        """Pixel bytes of one image."""
        return self.image_rows * self.image_cols


def serve(plan: StreamPlan, on_listening: Callable[[int], None]) -> dict[str, Any]:
    """Listen on 127.0.0.1 (a free port, given to ``on_listening``), take one client, stream
    ``plan`` to it, close; what was sent.

    Returns
    -------
    dict
        ``tool_frames`` (planned), ``tool_sent``, ``images`` (planned), ``images_sent``,
        ``bytes_sent``, ``elapsed_s`` (first to last send), ``late_max_ms`` (largest delay of a
        send after its scheduled time), ``run_queue_wait_ms`` (the server's, over the stream),
        ``stopped`` (``None``, or why it stopped early).
    """
    body_crc(b"")  # the compiled CRC loaded before the client comes
    rng = np.random.default_rng(2024)
    pixels = rng.integers(0, 256, (plan.image_rows, plan.image_cols), dtype=np.uint8)
    flat = pixels.reshape(-1)
    meta_tool = {"TransformStatus": "OK"}
    meta_image = {"ImageStatus": "OK"}
    out: dict[str, Any] = {
        "tool_frames": plan.tool_frames,
        "tool_sent": 0,
        "images": plan.images,
        "images_sent": 0,
        "bytes_sent": 0,
        "elapsed_s": 0.0,
        "late_max_ms": 0.0,
        "run_queue_wait_ms": 0.0,
        "stopped": None,
    }
    with socket.create_server(("127.0.0.1", 0), backlog=1) as lsock:
        lsock.settimeout(plan.accept_timeout_s)
        on_listening(lsock.getsockname()[1])
        try:
            conn, _ = lsock.accept()
        except TimeoutError:
            out["stopped"] = f"no client within {plan.accept_timeout_s:g} s"
            return out
    with conn:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(plan.send_timeout_s)
        dt_tool = 1.0 / plan.tool_hz
        dt_image = 1.0 / plan.image_fps if plan.image_fps > 0 else math.inf
        t0 = time.monotonic() + 0.05
        end = t0 + plan.seconds + plan.grace_s
        wait0 = run_queue_wait_s()
        k = j = 0  # next tool frame, next image
        first = last = None
        try:
            while k < plan.tool_frames or j < plan.images:
                tk = t0 + k * dt_tool if k < plan.tool_frames else math.inf
                tj = t0 + (j + 0.5) * dt_image if j < plan.images else math.inf
                due = min(tk, tj)
                now = time.monotonic()
                if due > now:
                    time.sleep(due - now)
                    now = time.monotonic()
                if now >= end:
                    out["stopped"] = f"not all sent within {plan.seconds + plan.grace_s:g} s"
                    break
                tool = tk <= tj
                if tool:
                    waited_ms = (run_queue_wait_s() - wait0) * 1e3
                    T = np.eye(4)
                    T[0, 3], T[1, 3] = k + 1.0, waited_ms
                    data = encode_transform(plan.tool, T, tk, version=2, metadata=meta_tool)
                else:
                    flat[:4] = np.frombuffer(struct.pack(">I", j), dtype=np.uint8)
                    data = encode_image(
                        plan.image_device, pixels, time.time(), metadata=meta_image
                    )
                conn.sendall(data)
                if tool:
                    k += 1
                else:
                    j += 1
                sent = time.monotonic()
                first = sent if first is None else first
                last = sent
                out["late_max_ms"] = max(out["late_max_ms"], (sent - due) * 1e3)
                out["bytes_sent"] += len(data)
        except TimeoutError:
            out["stopped"] = f"the reader took nothing for {plan.send_timeout_s:g} s"
        except OSError as exc:
            out["stopped"] = f"connection lost: {exc}"
        out["tool_sent"] = k
        out["images_sent"] = j
        out["elapsed_s"] = 0.0 if first is None or last is None else last - first
        out["run_queue_wait_ms"] = (run_queue_wait_s() - wait0) * 1e3
        _finish(conn, max(0.1, end + plan.grace_s - time.monotonic()))
    return out


def _finish(conn: socket.socket, timeout_s: float) -> None:
    """End the stream so that the client gets all of it: a FIN after the last byte, then what
    the client sent (its handshake) read until it closes, within ``timeout_s``. Closing with
    unread bytes would reset the connection, and the client lose what it had not read yet."""
    with contextlib.suppress(OSError):
        conn.shutdown(socket.SHUT_WR)
        until = time.monotonic() + timeout_s
        while (left := until - time.monotonic()) > 0:
            conn.settimeout(left)
            if not conn.recv(65536):
                return


_CHILD = """
import json, sys
from trackloop.hardware.plus_peer import StreamPlan, serve
plan = StreamPlan(**json.loads(sys.argv[1]))
def listening(port):
    sys.stdout.write(json.dumps({"listening": port}) + "\\n")
    sys.stdout.flush()
sys.stdout.write(json.dumps(serve(plan, listening)) + "\\n")
"""


class PeerProcess:
    """The PLUS-like server running in a child process (:func:`start`); a context manager that
    ends it on exit.

    Attributes
    ----------
    port : int
        Where it listens, on 127.0.0.1.
    plan : StreamPlan
        What it streams.
    """

    def __init__(self, plan: StreamPlan, start_timeout_s: float = 30.0) -> None:
        self.plan = plan
        # the child's stderr, read on failure; a file, so that the child never blocks on it
        self._err = tempfile.TemporaryFile(mode="w+", encoding="utf-8")  # noqa: SIM115 (close())
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _CHILD, json.dumps(asdict(plan))],
            stdout=subprocess.PIPE,
            stderr=self._err,
            text=True,
        )
        self._deadline = time.monotonic() + start_timeout_s + plan.accept_timeout_s
        self._deadline += plan.seconds + 2 * plan.grace_s + 5.0
        line = self._line(start_timeout_s)
        try:
            self.port = int(json.loads(line)["listening"])
        except (ValueError, KeyError, TypeError):
            self.close()
            raise RuntimeError(
                f"the PLUS-like server did not start: {line!r} {self._stderr()}"
            ) from None

    def _line(self, timeout_s: float) -> str:
        """The child's first line of output (nothing read before it), within ``timeout_s``."""
        assert self._proc.stdout is not None
        with selectors.DefaultSelector() as sel:
            sel.register(self._proc.stdout, selectors.EVENT_READ)
            if not sel.select(timeout_s):
                return ""
        return self._proc.stdout.readline()

    def _stderr(self) -> str:
        with contextlib.suppress(OSError, ValueError):
            self._err.seek(0)
            return self._err.read()[-2000:]
        return ""

    def result(self) -> dict[str, Any]:
        """The server's summary once the stream is over (see :func:`serve`), waiting for it
        at most until the stream's end plus a few seconds.

        Raises
        ------
        RuntimeError
            The server failed or did not finish in time (it is then killed).
        """
        try:
            text, _ = self._proc.communicate(timeout=max(0.1, self._deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            self.close()
            raise RuntimeError("the PLUS-like server did not finish in time (killed)") from None
        lines = text.strip().splitlines()
        try:
            out: dict[str, Any] = json.loads(lines[-1])
        except (ValueError, IndexError):
            why = self._stderr()
            self.close()
            raise RuntimeError(f"the PLUS-like server gave no summary: {why}") from None
        self.close()
        return out

    def close(self) -> None:
        """End the process (killed if it still runs after half a second) and close its
        output; idempotent."""
        if self._proc.poll() is None:
            try:
                self._proc.wait(0.5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(5.0)
        if self._proc.stdout is not None:
            self._proc.stdout.close()
        self._err.close()

    def __enter__(self) -> PeerProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start(plan: StreamPlan | None = None, start_timeout_s: float = 30.0) -> PeerProcess:
    """Start the PLUS-like server of ``plan`` (default :class:`StreamPlan`) in a child process
    and wait until it listens (at most ``start_timeout_s``: the child loads numpy and the
    compiled CRC).

    Raises
    ------
    RuntimeError
        It did not start.
    """
    return PeerProcess(plan or StreamPlan(), start_timeout_s)
