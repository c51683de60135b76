"""The result store of a study: one Parquet file per chunk and a manifest, resumable.

Layout of an output folder::

    manifest.json               config hash, root seed, chunk size, the config, the runs,
                                every chunk of the latest request with its seed and state
    chunks/chunk-0000000.parquet  the rows of chunk 0 (every input drawn and the outcome);
                                its schema metadata ("trackloop") holds the config hash,
                                the chunk's seed, the run that computed it, when, and its
                                counts
    bootstrap.npz               the bootstrap's draws of N (when the study uses one)
    summary.json                written at the end of a run

Every file is written to a temporary name beside it, flushed, fsync-ed and moved into place
with :func:`os.replace` (then the folder is fsync-ed): a ``kill -9`` at any moment leaves
each file whole or absent. A chunk is *done* exactly when its Parquet file exists, so a rerun
with the same ``--out`` computes only the chunks without one, and loses none: the manifest is
rewritten at most every :attr:`StudyStore.manifest_interval_s` seconds (and at the end), and
on opening, chunk files the manifest does not list yet are read back from their own metadata.
A folder holding a study of another config hash is refused, as is a folder another run is
writing (an advisory ``flock`` on ``.lock``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import tempfile
import time
import uuid
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from trackloop import __version__
from trackloop.atomic import acquire_lock, fsync_dir
from trackloop.errors import InputError
from trackloop.montecarlo.config import MonteCarloConfig
from trackloop.montecarlo.distributions import show
from trackloop.montecarlo.trials import ChunkOutput, chunk_seed

FORMAT = "trackloop-montecarlo-store"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
CHUNKS = "chunks"
BOOTSTRAP = "bootstrap.npz"
SUMMARY = "summary.json"
LOCK = ".lock"
METADATA_KEY = b"trackloop"
_CHUNK_FILE = re.compile(r"^chunk-(\d{7})\.parquet$")
_TEMP_FILE = re.compile(
    r"^\.(manifest\.json|summary\.json|bootstrap\.npz|chunk-\d{7}\.parquet)\.[A-Za-z0-9_]+\.tmp$"
)
#: What may sit in a study folder besides the store's own files (the summary's companions).
_OWN = {MANIFEST, CHUNKS, BOOTSTRAP, SUMMARY, LOCK}


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def atomic_write(path: Path, write: Callable[[IO[bytes]], None]) -> None:
    """``write(fh)`` into a temporary file beside ``path``, fsync it, move it onto ``path``,
    fsync the folder; on any failure the temporary file is removed and ``path`` untouched."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


def write_json(path: Path, doc: Any) -> None:
    data = (json.dumps(doc, indent=1, allow_nan=False, ensure_ascii=False) + "\n").encode()

    def write(fh: IO[bytes]) -> None:
        fh.write(data)

    atomic_write(path, write)


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: d}


_NONE = object()  # a key one side lacks


def same_value(a: Any, b: Any) -> bool:
    """Whether two settings are the same value, whatever their text or type: a tuple and a list
    of the same items, an int and a float (or a numpy number) of the same value, two NaN.

    >>> same_value((0.0, 0.0, 100), [0, 0, 100.0]), same_value(1, True), same_value(0.1, 0.2)
    (True, False, False)
    """
    if isinstance(a, np.ndarray):
        a = a.tolist()
    if isinstance(b, np.ndarray):
        b = b.tolist()
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_value(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool | np.bool_) or isinstance(b, bool | np.bool_):
        return type(a) is type(b) and bool(a) == bool(b)
    if isinstance(a, int | float | np.number) and isinstance(b, int | float | np.number):
        if isinstance(a, int | np.integer) and isinstance(b, int | np.integer):
            return int(a) == int(b)  # exact, whatever their size
        try:
            x, y = float(a), float(b)
        except OverflowError:  # a whole number beyond any float: not the float beside it
            return False
        return x == y or (math.isnan(x) and math.isnan(y))
    try:
        return bool(a == b)
    except (TypeError, ValueError):  # pragma: no cover - values a config does not hold
        return False


def config_difference(mine: dict[str, Any], theirs: dict[str, Any], limit: int = 3) -> str:
    """``study.seed: 12 here, 11 there`` for the first ``limit`` settings that differ in value
    (:func:`same_value`: the text or type of a value is no difference); settings both sides
    give come first, then those only one side gives (``(none)`` on the other)."""
    a, b = _flatten(mine), _flatten(theirs)
    keys = sorted(set(a) | set(b))
    changed = [k for k in keys if not same_value(a.get(k, _NONE), b.get(k, _NONE))]
    changed.sort(key=lambda k: k not in a or k not in b)  # stable: by key within each group

    def side(d: dict[str, Any], k: str) -> str:
        return show(d[k], 30) if k in d else "(none)"

    diffs = [f"{k}: {side(a, k)} here, {side(b, k)} there" for k in changed]
    if not diffs:
        return "the settings are the same value for value; the folder was made by another version"
    more = f" and {len(diffs) - limit} more" if len(diffs) > limit else ""
    return "; ".join(diffs[:limit]) + more


class StudyStore:
    """An open output folder of one study (see the module docstring). Use as a context
    manager, or call :meth:`close`: it holds the folder's lock."""

    manifest_interval_s = 2.0

    def __init__(self, out: Path, cfg: MonteCarloConfig, executor: str = "") -> None:
        self.out = Path(out)
        self.cfg = cfg
        self.chunks_dir = self.out / CHUNKS
        self.run_id = uuid.uuid4().hex[:12]
        self._lock_fd: int | None = None
        self._last_flush = 0.0
        self._dirty = False
        self.requested_chunks = 0
        self.entries: dict[int, dict[str, Any]] = {}
        self.recovered: list[int] = []  # chunk files the manifest did not list
        self._config = cfg.simulation_dict()
        self._open(executor)

    # --- opening ---------------------------------------------------------------------------

    def _open(self, executor: str) -> None:
        out = self.out
        if out.exists() and not out.is_dir():
            raise InputError(f"--out: expected a folder, but {out} is a file")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"--out: cannot create {out}: {exc.strerror or exc}") from None
        manifest_path = out / MANIFEST
        old: dict[str, Any] | None = None
        if manifest_path.exists():
            old = self._read_manifest(manifest_path)
        else:
            other = sorted(n for n in os.listdir(out) if n not in _OWN and not _TEMP_FILE.match(n))
            if other or (self.chunks_dir.exists() and any(self.chunks_dir.iterdir())):
                shown = ", ".join(other[:3]) or CHUNKS
                raise InputError(
                    f"--out: {out} is not a trackloop study folder (it holds {shown} and no "
                    f"{MANIFEST}): choose a new or empty folder"
                )
        self._lock()
        self.chunks_dir.mkdir(exist_ok=True)
        for folder in (out, self.chunks_dir):
            for name in os.listdir(folder):
                if _TEMP_FILE.match(name):
                    with contextlib.suppress(OSError):
                        os.unlink(folder / name)
        self.manifest: dict[str, Any] = old or {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "created": now(),
            "config_hash": self.cfg.config_hash,
            "seed": self.cfg.seed,
            "chunk_size": self.cfg.chunk_size,
            "config": self.cfg.simulation_dict(),
            "runs": [],
            "chunks": [],
        }
        for e in self.manifest.get("chunks", []):
            if e.get("state") == "done":
                self.entries[int(e["id"])] = e
        self._reconcile()
        self.manifest["runs"].append(
            {
                "id": self.run_id,
                "started": now(),
                "trackloop_version": __version__,
                "host": os.uname().nodename if hasattr(os, "uname") else "",
                "pid": os.getpid(),
                "executor": executor,
                "computed": 0,
                "recovered": len(self.recovered),
            }
        )
        self.flush(force=True)

    def _read_manifest(self, path: Path) -> dict[str, Any]:
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise InputError(f"--out: {path} is not a readable study manifest ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise InputError(f"--out: {path} is not a trackloop study manifest")
        if doc.get("version") != FORMAT_VERSION:
            raise InputError(
                f"--out: {path} is a store of version {doc.get('version')!r}; this trackloop "
                f"reads version {FORMAT_VERSION}: choose another folder"
            )
        mine = self.cfg.config_hash
        if doc.get("config_hash") != mine:
            diff = config_difference(self.cfg.simulation_dict(), doc.get("config") or {})
            raise InputError(
                f"--out: {self.out} holds a study of another configuration (config hash "
                f"{str(doc.get('config_hash'))[:12]}, this one {mine[:12]}; {diff}): use another "
                "--out, or the config that folder was made with"
            )
        return doc

    def _lock(self) -> None:
        """The folder's lock, for the whole run (:func:`trackloop.atomic.acquire_lock`: the
        same flock every output of trackloop takes; a second run is refused naming this one)."""
        self._lock_fd = acquire_lock(self.out / LOCK, self.out)

    def _reconcile(self) -> None:
        """Chunk files on disk are the truth: list those the manifest missed, drop entries
        whose file is gone."""
        on_disk: dict[int, Path] = {}
        for name in os.listdir(self.chunks_dir):
            m = _CHUNK_FILE.match(name)
            if m:
                on_disk[int(m.group(1))] = self.chunks_dir / name
        for c in [c for c in self.entries if c not in on_disk]:
            del self.entries[c]
        for c in sorted(set(on_disk) - set(self.entries)):
            meta = read_chunk_metadata(on_disk[c])
            if meta.get("config_hash") != self.cfg.config_hash or meta.get("chunk") != c:
                raise InputError(
                    f"--out: {on_disk[c]} belongs to another study (config hash "
                    f"{str(meta.get('config_hash'))[:12]}): remove it or choose another folder"
                )
            self.entries[c] = self._entry(c, meta)
            self.recovered.append(c)

    # --- chunks ----------------------------------------------------------------------------

    def chunk_path(self, c: int) -> Path:
        return self.chunks_dir / f"chunk-{c:07d}.parquet"

    def _entry(self, c: int, meta: dict[str, Any]) -> dict[str, Any]:
        return {
            "id": c,
            "seed": meta["seed"],
            "state": "done",
            "rows": meta["stats"]["rows"],
            "file": f"{CHUNKS}/{self.chunk_path(c).name}",
            "run": meta["run"],
            "finished": meta["finished"],
            "compute_s": meta["compute_s"],
            "worker": meta["worker"],
            "stats": meta["stats"],
        }

    def done(self) -> dict[int, dict[str, Any]]:
        return self.entries

    def write_chunk(self, result: ChunkOutput) -> dict[str, Any]:
        """Write the rows of a finished chunk (atomically) and record it."""
        c = result.chunk
        meta = {
            "format": FORMAT,
            "config_hash": self.cfg.config_hash,
            "config": self._config,
            "chunk": c,
            "seed": chunk_seed(self.cfg.seed, c),
            "run": self.run_id,
            "finished": now(),
            "compute_s": round(result.compute_s, 6),
            "worker": result.worker,
            "trackloop_version": __version__,
            "stats": result.stats,
        }
        schema_meta = dict(result.table.schema.metadata or {})
        schema_meta[METADATA_KEY] = json.dumps(meta).encode("utf-8")
        table = result.table.replace_schema_metadata(schema_meta)
        atomic_write(self.chunk_path(c), lambda fh: pq.write_table(table, fh))
        entry = self._entry(c, meta)
        self.entries[c] = entry
        self.manifest["runs"][-1]["computed"] += 1
        self._dirty = True
        self.flush()
        return entry

    def read_chunk(self, c: int, columns: Iterable[str] | None = None) -> pa.Table:
        return pq.read_table(self.chunk_path(c), columns=None if columns is None else list(columns))

    # --- manifest, bootstrap ---------------------------------------------------------------

    def set_request(self, chunks: int, **details: Any) -> None:
        self.requested_chunks = chunks
        self.manifest["request"] = {
            "chunks": chunks,
            "trials": chunks * self.cfg.chunk_size,
            **details,
        }
        self._dirty = True

    def flush(self, force: bool = False) -> None:
        """Rewrite the manifest if something changed and (unless ``force``) the last write is
        older than :attr:`manifest_interval_s`."""
        t = time.monotonic()
        if not force and (not self._dirty or t - self._last_flush < self.manifest_interval_s):
            return
        ids = sorted(set(self.entries) | set(range(self.requested_chunks)))
        self.manifest["chunks"] = [
            self.entries.get(c)
            or {"id": c, "seed": chunk_seed(self.cfg.seed, c), "state": "pending"}
            for c in ids
        ]
        self.manifest["updated"] = now()
        self.manifest["trackloop_version"] = __version__
        write_json(self.out / MANIFEST, self.manifest)
        self._last_flush = t
        self._dirty = False

    def save_bootstrap(self, N: np.ndarray, info: dict[str, Any]) -> None:
        """``N`` (``(B, 4, 4)``) and its ``info``, with the config, seed and version."""
        record = {
            "config_hash": self.cfg.config_hash,
            "config": self._config,
            "seed": self.cfg.seed,
            "trackloop_version": __version__,
        }

        def write(fh: IO[bytes]) -> None:
            np.savez(fh, N=N, info=np.array(json.dumps(info)), record=np.array(json.dumps(record)))

        atomic_write(self.out / BOOTSTRAP, write)

    def load_bootstrap(self) -> tuple[np.ndarray, dict[str, Any]] | None:
        p = self.out / BOOTSTRAP
        if not p.exists():
            return None
        with np.load(p, allow_pickle=False) as z:
            return np.array(z["N"]), json.loads(str(z["info"]))

    def close(self) -> None:
        try:
            self.flush(force=True)
        finally:
            if self._lock_fd is not None:
                os.close(self._lock_fd)
                self._lock_fd = None

    def __enter__(self) -> StudyStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_chunk_metadata(path: Path) -> dict[str, Any]:
    """The ``trackloop`` metadata of a chunk file (what :meth:`StudyStore.write_chunk` put
    there)."""
    meta = pq.read_schema(path).metadata or {}
    raw = meta.get(METADATA_KEY)
    if raw is None:
        raise InputError(f"--out: {path} is not a trackloop chunk file (no metadata)")
    doc = json.loads(raw.decode("utf-8"))
    return doc if isinstance(doc, dict) else {}


def read_trials(out: str | Path, columns: Iterable[str] | None = None) -> Any:
    """Every row of the chunks a study's ``summary.json`` covers, in trial order, as a
    :class:`pandas.DataFrame` (chunks a parallel run finished past an early stop are left
    out, as the summary leaves them out)."""
    import pandas as pd

    o = Path(out)
    summary = json.loads((o / SUMMARY).read_text(encoding="utf-8"))
    n = int(summary["trials"]["chunks"])
    cols = None if columns is None else list(columns)
    parts = [pq.read_table(o / CHUNKS / f"chunk-{c:07d}.parquet", columns=cols) for c in range(n)]
    if not parts:
        return pd.DataFrame()
    return pa.concat_tables(parts).to_pandas()
