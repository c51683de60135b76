"""Writing files so that a reader sees the old file or the complete new one, never a part.

Every output of trackloop goes through :func:`atomic_path`: the writer fills a temporary file in
the same folder, which is flushed to disk and moved over the target only when writing succeeded.
An interrupted run leaves the earlier file as it was.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success fsync it, give it the permissions of
    the file it replaces (0644 for a new file) and move it onto ``path``; on failure remove it.

    Raises whatever the writer or the file system raises (``OSError`` included).
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    mode = 0o644
    with contextlib.suppress(OSError):
        mode = stat.S_IMODE(path.stat().st_mode)
    fd, tmp_name = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        with tmp.open("rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def write_text(path: Path, text: str) -> Path:
    """``text`` (UTF-8, newlines as given) to ``path`` through :func:`atomic_path`."""
    with atomic_path(path) as tmp, tmp.open("w", encoding="utf-8", newline="") as fh:
        fh.write(text)
    return Path(path)
