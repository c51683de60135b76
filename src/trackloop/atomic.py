"""Writing files so that a reader sees the old file or the complete new one, never a part.

Every output file of trackloop goes through :func:`atomic_path`: the writer fills a temporary
file in the same folder, which is flushed to disk and moved over the target only when writing
succeeded. An interrupted run leaves the earlier file as it was.

A target that is not a regular file is never renamed over (that would replace a device node
such as ``/dev/null`` with a regular file): a character device (``/dev/null`` to discard,
``/dev/stdout`` on a terminal) and a FIFO (a named pipe, or ``/dev/stdout`` into a pipe) that a
process reads are written into, with the whole content once the writer has succeeded; a FIFO
that no process reads is refused (its open would wait forever; it is opened without waiting),
and so are a block device (a disk: trackloop writes no disk images), a socket (it cannot be
opened) and a folder (:func:`check_output_file`, :func:`output_lock`).

A report folder is a set of files that belong together, so it is replaced as a set
(:func:`replace_dir`): the new set is written into a temporary sibling folder, which is then
exchanged with the old folder in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``). After a
Ctrl-C or a ``kill -9`` at any moment the folder holds the whole old report or the whole new
one.

Temporary names carry the writer's process id: ``.NAME.PID-XXXXXXXX.SUFFIX`` (a file of
:func:`atomic_path`) and ``.NAME.new-PID-XXXXXXXX`` (a folder of :func:`replace_dir`). The next
write of ``NAME`` removes the leftovers of an interrupted run (:func:`remove_leftovers`), but
only those whose writer is gone: a leftover of a live process is its work in progress.

Two runs writing the same output take turns through :func:`output_lock` (an advisory ``flock``
on a hidden sibling ``.NAME.lock``, removed when the run ends; :func:`acquire_lock` is the same
lock on a file of the caller's choice): the second one is refused at once, naming the first.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import re
import shutil
import stat
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from trackloop.errors import InputError

# --- what a path is --------------------------------------------------------------------------


def describe(path: Path) -> str | None:
    """What ``path`` is, for a message ("a folder", "a character device", ...), following
    links; None where nothing is there (or it cannot be looked at)."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return None
    if stat.S_ISREG(mode):
        return "a file"
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"  # pragma: no cover - no other kind on Linux


def _special_mode(path: Path) -> int | None:
    """The mode of ``path`` where it exists and is neither a regular file nor a folder."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return None
    return None if stat.S_ISREG(mode) or stat.S_ISDIR(mode) else mode


def _refuse_special(path: Path, mode: int, option: str | None) -> None:
    """Refuse the non-regular targets that are never written: a block device, a socket."""
    head = f"{option}: " if option else ""
    if stat.S_ISBLK(mode):
        raise InputError(
            f"{head}{path} is a block device (a disk), which writing would damage: expected a "
            "regular file name"
        )
    if stat.S_ISSOCK(mode):
        raise InputError(
            f"{head}{path} is a socket, which cannot be opened as a file: expected a regular "
            "file name"
        )


def _open_special(path: Path, mode: int, option: str | None) -> int:
    """Open the device or FIFO ``path`` for writing without waiting, or refuse it."""
    _refuse_special(path, mode, option)
    try:
        # O_NONBLOCK: the open of a FIFO no one reads fails (ENXIO) instead of waiting forever
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as exc:
        if exc.errno == errno.ENXIO and stat.S_ISFIFO(mode):
            head = f"{option}: " if option else ""
            raise InputError(
                f"{head}{path} is a FIFO (named pipe) that no process is reading, so writing "
                "it would wait forever: start its reader first, or give a regular file name"
            ) from None
        raise
    os.set_blocking(fd, True)
    return fd


#: Devices and FIFOs opened by :func:`output_lock` for the run, by (st_dev, st_ino): written
#: by :func:`atomic_path` through that descriptor (a FIFO's reader sees one writer, and one
#: end of file, for the whole run).
_claimed: dict[tuple[int, int], int] = {}


def check_output_file(path: Path, option: str | None = "--out") -> None:
    """Refuse, before any work, an output file name that is never written: a folder, a block
    device, a socket. ``option`` names the option in the message. (A FIFO is not opened here,
    since opening and closing it would end its reader's input: :func:`output_lock` opens it,
    and refuses one that no process reads.)

    Raises
    ------
    InputError
        Saying what ``path`` is and what was expected.
    """
    path = Path(path)
    if os.path.isdir(path):
        head = f"{option}: " if option else ""
        raise InputError(f"{head}{path} is a folder: expected a file name")
    mode = _special_mode(path)
    if mode is not None:
        _refuse_special(path, mode, option)


# --- atomic files ----------------------------------------------------------------------------


def _folder_of(path: Path) -> Path:
    return path.parent if str(path.parent) else Path(".")


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success fsync it, give it the permissions of
    the file it replaces (0644 for a new file) and move it onto ``path``; on failure remove it.

    Where ``path`` is a character device or a FIFO with a reader, the temporary file is made
    in the system's temporary folder and its content written into ``path`` on success (never
    renamed over it), through the descriptor :func:`output_lock` holds where it does; a FIFO
    that no process reads, a block device and a socket are refused.

    Raises whatever the writer or the file system raises (``OSError`` included), and
    :class:`InputError` for a refused target.
    """
    path = Path(path)
    mode = _special_mode(path)
    if mode is not None:
        with _special_path(path, mode) as tmp:
            yield tmp
        return
    folder = _folder_of(path)
    remove_leftovers(path)
    perm = 0o644
    with contextlib.suppress(OSError):
        perm = stat.S_IMODE(path.stat().st_mode)
    fd, tmp_name = tempfile.mkstemp(
        dir=folder, prefix=f".{path.name}.{os.getpid()}-", suffix=path.suffix
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        with tmp.open("rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, perm)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


@contextmanager
def _special_path(path: Path, mode: int) -> Iterator[Path]:
    """:func:`atomic_path` for a device or a FIFO: opened first (or the descriptor
    :func:`output_lock` holds), the content written into it once whole."""
    st = os.stat(path)
    held = _claimed.get((st.st_dev, st.st_ino))
    out = held if held is not None else _open_special(path, mode, None)
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f"trackloop-{path.name}.{os.getpid()}-")
        os.close(fd)
        tmp = Path(tmp_name)
        try:
            yield tmp
            with tmp.open("rb") as src:
                while chunk := src.read(1 << 20):
                    view = memoryview(chunk)
                    while view:
                        view = view[os.write(out, view) :]
        finally:
            with contextlib.suppress(OSError):
                tmp.unlink()
    finally:
        if held is None:
            os.close(out)


# --- leftovers of interrupted runs -----------------------------------------------------------


def _leftover_pattern(name: str, kind: str) -> re.Pattern[str]:
    # tempfile's random part is 8 characters of [a-z0-9_]; the writer's pid before it (absent
    # in the names of trackloop 0.1 and earlier, whose leftovers count as stale)
    if kind == "file":
        stem_suffix = re.escape(Path(name).suffix)
        return re.compile(rf"^\.{re.escape(name)}\.(?:(\d+)-)?[a-z0-9_]{{8}}{stem_suffix}$")
    return re.compile(rf"^\.{re.escape(name)}\.new-(?:(\d+)-)?[a-z0-9_]{{8}}$")


def _process_started(pid: int) -> tuple[float, str] | None:
    """When process ``pid`` started (seconds since the epoch) and its state letter, from
    Linux's /proc; None where that cannot be read."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as fh:
            text = fh.read()
        fields = text[text.rindex(")") + 2 :].split()
        with open("/proc/stat", encoding="ascii") as fh:
            btime = next(int(line.split()[1]) for line in fh if line.startswith("btime "))
        return btime + int(fields[19]) / os.sysconf("SC_CLK_TCK"), fields[0]
    except (OSError, ValueError, IndexError, StopIteration):
        return None


def owner_alive(pid: int, changed: float) -> bool:
    """Whether the process ``pid`` may still be writing a leftover last changed at time
    ``changed`` (its mtime, seconds since the epoch): it exists, is not a zombie, and did not
    start after the leftover was last changed (then the pid is another process's now)."""
    if pid == os.getpid():
        return True
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # a process of another user
    except (OSError, OverflowError):
        return False
    started = _process_started(pid)
    if started is None:
        return True
    when, state = started
    return state not in ("Z", "X") and when <= changed + 2.0  # /proc's clock is coarse


def remove_leftovers(path: Path) -> list[Path]:
    """Remove what an interrupted write of ``path`` left beside it; return what was removed.

    Only names this module creates are touched: ``.NAME.PID-XXXXXXXX.SUFFIX`` (a temporary
    file of :func:`atomic_path`) and ``.NAME.new-PID-XXXXXXXX`` (a temporary folder of
    :func:`replace_dir`), and of those only the ones whose writer ``PID`` is gone
    (:func:`owner_alive`): another run's work in progress is left alone.
    """
    path = Path(path)
    folder = _folder_of(path)
    patterns = (_leftover_pattern(path.name, "file"), _leftover_pattern(path.name, "dir"))
    removed: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = next((m for p in patterns if (m := p.match(entry.name))), None)
        if m is None:
            continue
        target = folder / entry.name
        with contextlib.suppress(OSError):
            if m.group(1) is not None and owner_alive(
                int(m.group(1)), entry.stat(follow_symlinks=False).st_mtime
            ):
                continue
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(target)
            else:
                target.unlink()
            removed.append(target)
    return removed


# --- folders replaced as a set ---------------------------------------------------------------

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap the names ``a`` and ``b`` in one atomic step; False where the system cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p]
    renameat2.restype = ctypes.c_int
    rc = renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False  # kernel or file system without RENAME_EXCHANGE
    raise OSError(err, os.strerror(err), str(b))


def fsync_dir(folder: Path) -> None:
    """Flush a folder's entries (a rename or a new file in it) to disk; best effort."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def new_dir_beside(path: Path) -> Path:
    """A new empty hidden folder ``.NAME.new-PID-XXXXXXXX`` beside ``path`` (the temporary
    folder of :func:`replace_dir`)."""
    path = Path(path)
    return Path(tempfile.mkdtemp(dir=_folder_of(path), prefix=f".{path.name}.new-{os.getpid()}-"))


@contextmanager
def replace_dir(path: Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside ``path``; on success it becomes ``path``.

    The old folder (if any) and the new one are exchanged atomically, then the old one is
    removed; on failure (an exception, Ctrl-C) the temporary folder is removed and ``path`` is
    untouched. The caller checks beforehand that ``path`` may be replaced
    (:func:`trackloop.studies.report.check_output_dir`), and holds :func:`output_lock` where
    another run could write the same folder. Where the system has no atomic exchange (not
    Linux, or a file system without it) the old folder is moved aside and the new one moved
    in, two renames with a short window between them.
    """
    path = Path(path)
    folder = _folder_of(path)
    remove_leftovers(path)
    tmp = new_dir_beside(path)
    try:
        yield tmp
        os.chmod(tmp, 0o755)
        fsync_dir(tmp)
        if path.exists():
            if not _exchange(tmp, path):
                aside = new_dir_beside(path)
                os.replace(path, aside / path.name)
                os.replace(tmp, path)
                tmp = aside
        else:
            os.replace(tmp, path)
        fsync_dir(folder)
    finally:
        if tmp.exists() and tmp.resolve() != path.resolve():
            shutil.rmtree(tmp, ignore_errors=True)


def write_text(path: Path, text: str) -> Path:
    """``text`` (UTF-8, newlines as given) to ``path`` through :func:`atomic_path`."""
    with atomic_path(path) as tmp, tmp.open("w", encoding="utf-8", newline="") as fh:
        fh.write(text)
    return Path(path)


# --- one writer at a time --------------------------------------------------------------------


def _holder(fd: int) -> int | None:
    """The pid written in a lock file by its holder, where that process is alive."""
    with contextlib.suppress(OSError, ValueError):
        pid = int(os.pread(fd, 32, 0).split()[0])
        if owner_alive(pid, time.time()):
            return pid
    return None


def acquire_lock(lock: Path, target: Path, option: str = "--out") -> int | None:
    """Take the advisory lock ``lock`` (a file, created where missing) for writing ``target``,
    without waiting, and write this process's pid into it; return its descriptor (closing it
    releases the lock), or None where the system has no ``flock`` (not POSIX: no lock).

    A holder may remove the lock file before it closes it (:func:`output_lock` does): a lock
    taken on a file no longer at ``lock`` is dropped and taken again on the new one.

    Raises
    ------
    InputError
        Another process holds the lock: ``"--out X is being written by another trackloop run
        (pid N): ..."``; the lock file cannot be created; or a file of that name holds
        something else than a pid (it is left as it is).
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: no lock
        return None
    lock = Path(lock)
    for _ in range(100):  # each retry means another run released meanwhile
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise InputError(
                f"{option}: cannot write in folder {_folder_of(lock)}: {exc.strerror or exc}"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
                os.close(fd)  # a file system without locks: go on without one
                return None
            pid = _holder(fd)
            os.close(fd)
            who = f"pid {pid}" if pid is not None else f"its lock {lock} is held"
            raise InputError(
                f"{option} {target} is being written by another trackloop run ({who}): wait "
                f"for it to end, or choose another {option}"
            ) from None
        try:
            now = os.stat(lock)
        except OSError:
            now = None
        held = os.fstat(fd)
        if now is not None and (now.st_dev, now.st_ino) == (held.st_dev, held.st_ino):
            if not re.fullmatch(rb"\s*(\d+\s*)?", os.pread(fd, 64, 0)):
                os.close(fd)  # someone's own file of that name: neither truncated nor removed
                raise InputError(
                    f"{option} {target}: {lock} is in the way (it is not a trackloop lock "
                    "file): move it away, or choose another " + option
                )
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            return fd
        os.close(fd)  # the holder removed it between our open and our lock: take the new one
    raise InputError(f"{option} {target}: could not take its lock {lock}")  # pragma: no cover


def lock_path(path: Path) -> Path:
    """The lock file of :func:`output_lock` for ``path``: ``.NAME.lock`` beside it."""
    path = Path(path)
    return _folder_of(path) / f".{path.name}.lock"


@contextmanager
def output_lock(path: Path, option: str = "--out") -> Iterator[None]:
    """Claim the output ``path`` (a file or a report folder) for the whole run.

    A file or folder is locked (:func:`acquire_lock` on ``.NAME.lock`` beside it): a second
    run writing ``path`` meanwhile is refused at once, naming this one's pid. The lock file is
    removed at the end (one left by a killed run is taken over and removed by the next). The
    folder above ``path`` must exist.

    A character device or a FIFO is not replaced but written into, and takes no lock: it is
    opened here, without waiting (a FIFO that no process reads is refused), and held open
    until the end; :func:`atomic_path` writes through that descriptor. A block device or a
    socket is refused (:func:`check_output_file`).

    Raises
    ------
    InputError
        Another run holds the lock; the target is refused; the lock file cannot be made.
    """
    path = Path(path)
    mode = _special_mode(path)
    if mode is not None:
        fd = _open_special(path, mode, option)
        st = os.fstat(fd)
        key = (st.st_dev, st.st_ino)
        _claimed[key] = fd
        try:
            yield
        finally:
            _claimed.pop(key, None)
            os.close(fd)
        return
    lock = lock_path(path)
    lfd = acquire_lock(lock, path, option)
    try:
        yield
    finally:
        if lfd is not None:
            with contextlib.suppress(OSError):
                lock.unlink()  # while still holding it: see acquire_lock
            os.close(lfd)


# --- inputs and outputs ----------------------------------------------------------------------


def _resolved(path: Path) -> Path:
    return Path(os.path.realpath(path))


def refuse_overwriting_inputs(
    outputs: dict[str, Path | None], inputs: dict[str, Path | None]
) -> None:
    """Refuse, before any work, an output that is one of the inputs or holds one.

    ``outputs`` and ``inputs`` map an option name (``"--out"``, ``"poses"``) to a path (``None``
    for an option not given). Paths are compared after resolving links and ``..``, so a link
    to the input, or the same file reached by another path, is caught too. An output folder
    that contains an input is refused as well: replacing the folder would delete the input.

    Raises
    ------
    InputError
        Naming both options and the path.
    """
    for out_name, out in outputs.items():
        if out is None:
            continue
        r_out = _resolved(Path(out))
        for in_name, src in inputs.items():
            if src is None:
                continue
            r_in = _resolved(Path(src))
            same = r_in == r_out
            with contextlib.suppress(OSError):
                same = same or os.path.samefile(r_in, r_out)
            if same:
                raise InputError(
                    f"{out_name}: {out} is the input {in_name} ({src}); writing it would destroy "
                    "the input: choose another output name"
                )
            if r_out in r_in.parents:
                raise InputError(
                    f"{out_name}: the output folder {out} holds the input {in_name} ({src}), "
                    "which replacing the folder would delete: choose another output folder or "
                    "move the input out of it"
                )
