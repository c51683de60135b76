"""Pose-pair files (CSV, JSON) and calibration files; the formats are in docs/calibration.md.

Pose pairs: per sample ``j`` the robot TCP pose ``T_base_tcp`` (``B_j``), the tool DRF
``T_tracker_tool`` (``M_j``) and the base DRF ``T_tracker_basedrf`` (``G_j``), mm.

- CSV, one row per sample. Column prefixes ``tcp_`` (``T_base_tcp``), ``tool_``
  (``T_tracker_tool``), ``basedrf_`` (``T_tracker_basedrf``); each pose either as
  ``<p>_x_mm, <p>_y_mm, <p>_z_mm, <p>_qw, <p>_qx, <p>_qy, <p>_qz`` (unit quaternion,
  scalar first) or as the 16 row-major matrix entries ``<p>_m00 ... <p>_m33``. An optional
  ``sample`` column labels the rows; other columns are ignored; lines starting with ``#``
  are comments.
- JSON: ``{"format": "trackloop-pose-pairs", "version": 1, "units": "mm", "samples":
  [{"label": ..., "T_base_tcp": 4x4, "T_tracker_tool": 4x4, "T_tracker_basedrf": 4x4}]}``.

Readers record the file's :func:`numbers_fingerprint` in :attr:`PoseSamples.fingerprint`;
:func:`~trackloop.calibration.calibrate` keeps it and :func:`write_calibration` writes it
(``pose_pairs_fingerprint``), so pairs given later can be checked to be the calibration's own.

A bad file raises :class:`~trackloop.errors.InputError` naming the file, the line or sample,
the field and what was expected. Readers check every pose of a file at once (numpy) and word
the message from the first bad row read again field by field, so 10^5 samples read in about
2 s; ``read_pose_pairs(..., max_samples=)`` refuses a larger file before reading its
numbers. Writers never leave a half-written file: they write a temporary file in the same
folder and ``os.replace`` it onto the target.

>>> import tempfile, pathlib
>>> import numpy as np
>>> from trackloop.calibration.handeye import PoseSamples
>>> from trackloop.geometry import transforms as tf
>>> B = tf.pose_from_rotvec([[0, 0, 0], [0.3, 0, 0], [0, 0.3, 0]], [[0, 0, 0]] * 3)
>>> samples = PoseSamples(B, B, np.eye(4))
>>> with tempfile.TemporaryDirectory() as d:
...     path = write_pose_pairs(pathlib.Path(d) / "pairs.csv", samples)
...     back = read_pose_pairs(path)
>>> back.n, bool(np.allclose(back.T_base_tcp, B, atol=1e-12))
(3, True)
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import operator
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal, TypeAlias, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

import trackloop
from trackloop import atomic
from trackloop.calibration.handeye import (
    Calibration,
    Loss,
    MotionDiversity,
    PoseSamples,
    ResidualStats,
    parse_method,
)
from trackloop.errors import WRITE_ERRNOS, InputError, OutputError
from trackloop.geometry import transforms as tf
from trackloop.validate import whole

Array: TypeAlias = NDArray[np.float64]

__all__ = [
    "CALIBRATION_FORMAT",
    "FORMAT_VERSION",
    "POSE_PAIRS_FORMAT",
    "CalibrationFile",
    "CsvLayout",
    "PoseFileFormat",
    "calibration_to_json",
    "numbers_fingerprint",
    "read_calibration",
    "read_pose_pairs",
    "write_calibration",
    "write_pose_pairs",
]

POSE_PAIRS_FORMAT = "trackloop-pose-pairs"
CALIBRATION_FORMAT = "trackloop-calibration"
#: Version of both file formats this module reads and writes.
FORMAT_VERSION = 1

PoseFileFormat: TypeAlias = Literal["csv", "json"]
CsvLayout: TypeAlias = Literal["quaternion", "matrix"]

#: CSV column prefix -> pose field.
POSE_PREFIXES: dict[str, str] = {
    "tcp": "T_base_tcp",
    "tool": "T_tracker_tool",
    "basedrf": "T_tracker_basedrf",
}
QUATERNION_SUFFIXES = ("x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz")
MATRIX_SUFFIXES = tuple(f"m{r}{c}" for r in range(4) for c in range(4))

#: A file's rotations are accepted this far from rigid and re-orthonormalised (6-decimal
#: matrices are ~1e-6 off); a quaternion this far from unit norm is normalised.
FILE_RIGID_ATOL = 1e-4
QUATERNION_NORM_ATOL = 1e-3

#: With ``max_samples``, a pose-pair file larger than this many bytes per sample is refused
#: before it is read: a sample takes ~420 bytes in our CSV, ~1.2 KB in our JSON.
MAX_BYTES_PER_SAMPLE = 4096


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------


def _check_count(path: Path, n: int, max_samples: int | None) -> None:
    if max_samples is not None and n > max_samples:
        raise InputError(
            f"{path}: {n:,} samples, more than the documented cap of {max_samples:,} "
            "(trackloop.calibration.MAX_SAMPLES): calibrate a subset of the rows"
        )


def _read_text(path: Path) -> str:
    try:
        with path.open(encoding="utf-8-sig", newline="") as fh:
            return fh.read()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: expected a file, got a directory") from None
    except UnicodeDecodeError as exc:
        raise InputError(
            f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start})"
        ) from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None


def _atomic_write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`trackloop.atomic.write_text`); a file
    system error becomes an :class:`InputError` naming the file (an :class:`OutputError` for a
    full disk and its kin: the user's input was fine)."""
    try:
        return atomic.write_text(path, text)
    except OSError as exc:
        kind = OutputError if exc.errno in WRITE_ERRNOS else InputError
        raise kind(f"{path}: cannot write ({exc.strerror})") from None


def _is_number_list(obj: list[Any]) -> bool:
    return all(type(x) is float or (type(x) is int) for x in obj)


def _pretty(obj: Any, pad: str = "") -> str:
    """``json.dumps(obj, indent=2)``'s layout, but each innermost list of numbers on one line
    (a matrix row, a list of residuals). Scalars and those lists go through the C encoder, so
    10^5 samples write in about a second (the indenting encoder is pure Python)."""
    inner = pad + "  "
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [
            f"{inner}{json.dumps(str(k), ensure_ascii=False)}: {_pretty(v, inner)}"
            for k, v in obj.items()
        ]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(obj, list | tuple):
        if not obj:
            return "[]"
        if _is_number_list(list(obj)):
            return json.dumps(list(obj), allow_nan=False)
        return "[\n" + ",\n".join(inner + _pretty(v, inner) for v in obj) + "\n" + pad + "]"
    return json.dumps(obj, allow_nan=False, ensure_ascii=False)


def _dumps(obj: Any) -> str:
    """JSON with 2-space indents but each innermost list of numbers on one line."""
    return _pretty(obj) + "\n"


def _format_of(path: Path, fmt: str | None) -> PoseFileFormat:
    if fmt is not None:
        if fmt not in get_args(PoseFileFormat):
            raise InputError(f"format: expected 'csv' or 'json', got {fmt!r}")
        return fmt  # type: ignore[return-value]
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix == ".json":
        return "json"
    raise InputError(
        f"{path}: unknown pose-pair file format {suffix or '(no extension)'!r}; expected a .csv "
        "or .json file (or pass format='csv' / 'json')"
    )


def _clean(T: Array) -> Array:
    """``T`` re-orthonormalised, unless already rigid to round-off (so round trips are exact)."""
    return T if float(tf.rigidity_error(T)) <= 1e-14 else tf.orthonormalize(T)


def _quat_to_matrix(q_wxyz: Array) -> Array:
    return np.asarray(
        Rotation.from_quat([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]]).as_matrix(),
        dtype=np.float64,
    )


def _matrices_to_quats(R: Array) -> Array:
    """Unit quaternions (w, x, y, z), shape (n, 4), of rotations (n, 3, 3), ``w >= 0``: the same
    rotation as ``-q``, but a stable sign makes diffs readable."""
    xyzw = np.asarray(Rotation.from_matrix(R).as_quat(), dtype=np.float64).reshape(-1, 4)
    q = xyzw[:, [3, 0, 1, 2]]
    return np.where(q[:, :1] >= 0, q, -q)


#: First line hashed by :func:`numbers_fingerprint` (the version of its definition).
_FINGERPRINT_HEADER = b"trackloop pose-pair numbers, fingerprint version 1\n"


def numbers_fingerprint(blocks: Sequence[tuple[str, str, ArrayLike]]) -> str:
    """``"sha256:<64 hex digits>"``: the SHA-256 of the numbers of a pose-pair file.

    ``blocks`` holds, for ``T_base_tcp``, ``T_tracker_tool`` and ``T_tracker_basedrf`` in
    that order, ``(name, layout, values)``: ``values`` the ``(n, 7)`` (quaternion layout:
    ``x_mm, y_mm, z_mm, qw, qx, qy, qz``) or ``(n, 16)`` (matrix layout, row-major; a JSON
    file's matrices) numbers exactly as the file's text reads (decimal to binary64, correctly
    rounded), before any conversion or re-orthonormalisation. Hashed: a header line, then per
    pose a line ``<name> <layout> <n> <k>`` and the numbers as little-endian float64 (``-0``
    as ``0``), sample by sample.

    So it is the same for every file holding the same numbers: a CSV re-saved with other
    spacing, quoting, line endings, comments, column order or extra columns, ``1.50`` for
    ``1.5``; and it does not depend on the machine (the conversions of quaternions and the
    orthonormalisation go through scipy and LAPACK, whose last bits may differ). The labels
    are not hashed: they are compared on their own. Other numbers (fewer digits, another
    layout or format) give another fingerprint.
    """
    h = hashlib.sha256(_FINGERPRINT_HEADER)
    for name, layout, values in blocks:
        v = np.ascontiguousarray(np.asarray(values, dtype="<f8")) + 0.0  # -0.0 -> 0.0
        n, k = v.shape
        h.update(f"{name} {layout} {n} {k}\n".encode())
        h.update(v.tobytes())
    return "sha256:" + h.hexdigest()


# ---------------------------------------------------------------------------------------------
# Pose pairs: CSV
# ---------------------------------------------------------------------------------------------


def _pose_columns(header: list[str], prefix: str) -> tuple[CsvLayout, list[int]]:
    index = {name: k for k, name in enumerate(header)}
    quat = [f"{prefix}_{s}" for s in QUATERNION_SUFFIXES]
    mat = [f"{prefix}_{s}" for s in MATRIX_SUFFIXES]
    if all(c in index for c in quat):
        return "quaternion", [index[c] for c in quat]
    if all(c in index for c in mat):
        return "matrix", [index[c] for c in mat]
    have_q = [c for c in quat if c in index]
    have_m = [c for c in mat if c in index]
    if len(have_m) > len(have_q):
        missing = [c for c in mat if c not in index]
        raise InputError(
            f"missing column(s) {', '.join(missing)} of {POSE_PREFIXES[prefix]} "
            f"(matrix layout {prefix}_m00 ... {prefix}_m33)"
        )
    missing = [c for c in quat if c not in index]
    raise InputError(
        f"missing column(s) {', '.join(missing)} of {POSE_PREFIXES[prefix]}: expected "
        f"{', '.join(quat)} (or the 16 matrix entries {prefix}_m00 ... {prefix}_m33)"
    )


def _read_csv(path: Path, text: str, max_samples: int | None = None) -> PoseSamples:
    reader = csv.reader(io.StringIO(text), skipinitialspace=True)
    header: list[str] | None = None
    header_line = 0
    rows: list[tuple[int, list[str]]] = []
    try:
        for fields in reader:
            head = fields[0].strip() if fields else ""
            if head.startswith("#") or (not head and all(not f.strip() for f in fields)):
                continue
            if header is None:
                header, header_line = [f.strip() for f in fields], reader.line_num
            else:
                rows.append((reader.line_num, fields))
    except csv.Error as exc:
        raise InputError(f"{path}, line {reader.line_num}: not valid CSV ({exc})") from None
    if header is None:
        raise InputError(f"{path}: empty file; expected a header line and one row per sample")
    dupes = sorted({c for c in header if header.count(c) > 1})
    if dupes:
        raise InputError(f"{path}, line {header_line}: duplicate column(s) {', '.join(dupes)}")
    layouts: dict[str, tuple[CsvLayout, list[int]]] = {}
    for prefix in POSE_PREFIXES:
        try:
            layouts[prefix] = _pose_columns(header, prefix)
        except InputError as exc:
            raise InputError(f"{path}, line {header_line} (header): {exc}") from None
    if not rows:
        raise InputError(f"{path}: no samples (a header but no data rows)")
    _check_count(path, len(rows), max_samples)
    for line, fields in rows:
        if len(fields) != len(header):
            raise InputError(
                f"{path}, line {line}: expected {len(header)} fields (as in the header), got "
                f"{len(fields)}"
            )
    label_col = header.index("sample") if "sample" in header else None
    labels = [
        fields[label_col].strip() if label_col is not None else str(j)
        for j, (_, fields) in enumerate(rows)
    ]
    # Every pose of every row at once; the first row with a problem (a field that is not a
    # finite number, a quaternion that is not unit, a matrix that is not rigid) is then read
    # again one field at a time, which words the message.
    n = len(rows)
    poses: dict[str, Array] = {}
    blocks: list[tuple[str, str, ArrayLike]] = []
    first_bad = n
    for prefix, (layout, cols) in layouts.items():
        values, bad = _parse_block(rows, cols)
        T, bad_pose = _poses_from_block(values, layout, bad)
        bad |= bad_pose
        if bad.any():
            first_bad = min(first_bad, int(np.argmax(bad)))
        poses[POSE_PREFIXES[prefix]] = T
        blocks.append((POSE_PREFIXES[prefix], layout, values))
    if first_bad < n:
        _raise_for_row(path, header, rows[first_bad], labels[first_bad], layouts)
    return PoseSamples(
        poses["T_base_tcp"],
        poses["T_tracker_tool"],
        poses["T_tracker_basedrf"],
        tuple(labels),
        numbers_fingerprint(blocks),
    )


def _parse_block(
    rows: list[tuple[int, list[str]]], cols: list[int]
) -> tuple[Array, NDArray[np.bool_]]:
    """The numbers in columns ``cols`` of every row, (n, k), and which rows hold a field that
    is not a finite number."""
    pick = operator.itemgetter(*cols)
    try:
        values = np.array([list(map(float, pick(fields))) for _, fields in rows])
    except ValueError:  # some field is not a number: find which rows, one at a time
        texts = [pick(fields) for _, fields in rows]
        values = np.zeros((len(texts), len(cols)))
        bad = np.zeros(len(texts), dtype=bool)
        for r, t in enumerate(texts):
            try:
                values[r] = [float(x) for x in t]
            except ValueError:
                bad[r] = True
        return values, bad | ~np.isfinite(values).all(axis=1)
    bad = ~np.isfinite(values).all(axis=1)
    return values, bad


def _poses_from_block(
    values: Array, layout: CsvLayout, bad: NDArray[np.bool_]
) -> tuple[Array, NDArray[np.bool_]]:
    """Poses (n, 4, 4) from rows of numbers, and which rows are not valid poses."""
    n = values.shape[0]
    ok = ~bad
    if layout == "quaternion":
        q = values[:, 3:]
        norm = np.linalg.norm(q, axis=1)
        bad_pose = ok & (np.abs(norm - 1.0) > QUATERNION_NORM_ATOL)
        good = ok & ~bad_pose
        R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        if good.any():
            qn = q[good] / norm[good, None]
            R[good] = Rotation.from_quat(qn[:, [1, 2, 3, 0]]).as_matrix()
        return tf.make_pose(R, np.where(good[:, None], values[:, :3], 0.0)), bad_pose
    T = np.where(ok[:, None], values, np.eye(4).ravel()).reshape(n, 4, 4)
    err = tf.rigidity_error(T)
    bad_pose = ok & (err > FILE_RIGID_ATOL)
    fix = ~bad_pose & (err > 1e-14)  # rigid to round-off stays as read: round trips are exact
    if fix.any():
        T[fix] = tf.orthonormalize(T[fix])
    return T, bad_pose


def _raise_for_row(
    path: Path,
    header: list[str],
    row: tuple[int, list[str]],
    label: str,
    layouts: dict[str, tuple[CsvLayout, list[int]]],
) -> None:
    """Read one row field by field and raise the :class:`InputError` that names its problem."""
    line, fields = row
    where = f"{path}, line {line} (sample {label!r})"
    for prefix, (layout, cols) in layouts.items():
        values = []
        for k in cols:
            raw = fields[k].strip()
            try:
                v = float(raw)
            except ValueError:
                got = repr(raw) if raw else "an empty field"
                raise InputError(
                    f"{where}, column {header[k]}: expected a number, got {got}"
                ) from None
            if not math.isfinite(v):
                raise InputError(
                    f"{where}, column {header[k]}: expected a finite number, got {raw!r}"
                )
            values.append(v)
        name = POSE_PREFIXES[prefix]
        _pose_from_values(values, layout, f"{where}: {name}", prefix)
    raise InputError(f"{where}: not a valid sample")  # pragma: no cover - the screen agrees


def _pose_from_values(values: list[float], layout: CsvLayout, where: str, prefix: str) -> Array:
    a = np.asarray(values, dtype=np.float64)
    if layout == "quaternion":
        q = a[3:]
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUATERNION_NORM_ATOL:
            raise InputError(
                f"{where}: expected a unit quaternion in {prefix}_qw, {prefix}_qx, {prefix}_qy, "
                f"{prefix}_qz (scalar first), its norm is {norm:.6g}"
            )
        return tf.make_pose(_quat_to_matrix(q / norm), a[:3])
    T = a.reshape(4, 4)
    tf.check_rigid(T, name=f"{where} ({prefix}_m00 ... {prefix}_m33)", atol=FILE_RIGID_ATOL)
    return _clean(T)


def _write_csv(
    samples: PoseSamples, layout: CsvLayout, metadata: dict[str, Any] | None = None
) -> str:
    header = ["sample"]
    for prefix in POSE_PREFIXES:
        sfx = QUATERNION_SUFFIXES if layout == "quaternion" else MATRIX_SUFFIXES
        header += [f"{prefix}_{s}" for s in sfx]
    out = io.StringIO()
    out.write(
        f"# {POSE_PAIRS_FORMAT} version {FORMAT_VERSION}; units mm; "
        + (
            "quaternions scalar first (w, x, y, z); "
            if layout == "quaternion"
            else "row-major 4x4 matrices; "
        )
        + "tcp_ = T_base_tcp, tool_ = T_tracker_tool, basedrf_ = T_tracker_basedrf\n"
    )
    if metadata:
        out.write(f"# metadata: {json.dumps(metadata, sort_keys=True)}\n")
    w = csv.writer(out, lineterminator="\n")
    w.writerow(header)
    blocks = []
    for name in POSE_PREFIXES.values():
        T = np.asarray(getattr(samples, name), dtype=np.float64)
        if layout == "quaternion":
            blocks.append(np.hstack([T[:, :3, 3], _matrices_to_quats(T[:, :3, :3])]))
        else:
            blocks.append(T.reshape(-1, 16))
    table = np.hstack(blocks).tolist()
    for label, vals in zip(samples.labels, table, strict=True):
        w.writerow([label, *map(repr, vals)])  # shortest text that reads back to the float
    return out.getvalue()


# ---------------------------------------------------------------------------------------------
# Pose pairs: JSON
# ---------------------------------------------------------------------------------------------


def _load_json(path: Path, text: str) -> Any:
    from trackloop import jsontext

    try:  # a whole number beyond a float's range: one line with its key and line
        return jsontext.loads(text, str(path))
    except json.JSONDecodeError as exc:
        raise InputError(
            f"{path}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})"
        ) from None
    except RecursionError:
        raise InputError(f"{path}: not valid JSON (nested too deeply)") from None


def _check_header(path: Path, doc: Any, expected_format: str) -> None:
    if not isinstance(doc, dict):
        raise InputError(
            f'{path}: expected a JSON object with "format": "{expected_format}", got a '
            f"{type(doc).__name__}"
        )
    fmt = doc.get("format")
    if fmt != expected_format:
        hint = ""
        if fmt in (POSE_PAIRS_FORMAT, CALIBRATION_FORMAT):
            hint = f" (this is a {fmt} file)"
        got = "nothing" if "format" not in doc else repr(fmt)
        raise InputError(f'{path}: expected "format": "{expected_format}", got {got}{hint}')
    version = doc.get("version")
    if isinstance(version, bool) or version != FORMAT_VERSION:
        raise InputError(
            f"{path}: unsupported version {version!r} of {expected_format} (this trackloop "
            f"reads version {FORMAT_VERSION})"
        )
    units = doc.get("units")
    if units != "mm":
        raise InputError(
            f'{path}: units: expected "mm", got {units!r} (lengths must be millimetres)'
        )


def _matrix_list(value: Any, where: str) -> Any:
    """``value`` if it is 4 rows of 4 finite numbers, else :class:`InputError` naming the
    first entry that is not (rigidity is checked by the caller)."""
    if not (
        isinstance(value, list)
        and len(value) == 4
        and all(isinstance(r, list) and len(r) == 4 for r in value)
    ):
        raise InputError(
            f"{where}: expected a 4x4 array (4 rows of 4 numbers), got {_shape(value)}"
        )
    for r, row in enumerate(value):
        for c, x in enumerate(row):
            if type(x) is float or type(x) is int:  # the common case, fast
                if x - x != 0 or abs(x) > 1e300:  # inf, nan, or an int beyond float
                    raise InputError(f"{where}: expected finite numbers, got {x!r} at [{r}][{c}]")
                continue
            if isinstance(x, bool) or not isinstance(x, int | float):
                raise InputError(f"{where}: expected numbers, got {x!r} at [{r}][{c}]")
            if not math.isfinite(x):
                raise InputError(f"{where}: expected finite numbers, got {x!r} at [{r}][{c}]")
    return value


def _matrix_from_json(value: Any, where: str) -> Array:
    T = np.asarray(_matrix_list(value, where), dtype=np.float64)
    tf.check_rigid(T, name=where, atol=FILE_RIGID_ATOL)
    return _clean(T)


def _rigid_stack(matrices: list[Any] | Array, wheres: list[str]) -> Array:
    """Checked 4x4 lists stacked (k, 4, 4) (or already an array, cleaned in place), checked
    rigid in one go and cleaned as :func:`_clean` does; the first non-rigid one raises through
    :func:`tf.check_rigid`."""
    if len(matrices) == 0:
        return np.zeros((0, 4, 4))
    T = np.asarray(matrices, dtype=np.float64).reshape(-1, 4, 4)
    err = tf.rigidity_error(T)
    bad = err > FILE_RIGID_ATOL
    if bad.any():
        k = int(np.argmax(bad))
        tf.check_rigid(T[k], name=wheres[k], atol=FILE_RIGID_ATOL)
    fix = err > 1e-14
    if fix.any():
        T[fix] = tf.orthonormalize(T[fix])
    return T


def _dims(value: Any) -> tuple[int, ...] | None:
    """Shape of a regular nested list (numbers at the leaves count as ``()``), else None."""
    if not isinstance(value, list):
        return ()
    inner = {_dims(v) for v in value}
    if not inner:
        return (0,)
    first = inner.pop()
    if inner or first is None:
        return None
    return (len(value), *first)


def _shape(value: Any) -> str:
    if value is None:
        return "null"
    if not isinstance(value, list):
        return f"a {type(value).__name__}"
    dims = _dims(value)
    if dims is None:
        return f"a ragged list of {len(value)} items"
    return f"shape ({', '.join(map(str, dims))})" if len(dims) > 1 else f"a list of {dims[0]}"


_SAMPLE_KEYS = ("T_base_tcp", "T_tracker_tool", "T_tracker_basedrf")


def _read_json_pairs(path: Path, text: str, max_samples: int | None = None) -> PoseSamples:
    doc = _load_json(path, text)
    _check_header(path, doc, POSE_PAIRS_FORMAT)
    samples = doc.get("samples")
    if not isinstance(samples, list):
        raise InputError(f"{path}: samples: expected a list of samples, got {_shape(samples)}")
    if not samples:
        raise InputError(f'{path}: no samples ("samples" is empty)')
    _check_count(path, len(samples), max_samples)
    matrices: list[Any] = []  # sample-major: 3 per sample, in _SAMPLE_KEYS order
    wheres: list[str] = []
    labels: list[str] = []
    for j, s in enumerate(samples):
        where = f"{path}, samples[{j}]"
        try:
            if not isinstance(s, dict):
                raise InputError(f"{where}: expected an object with {', '.join(_SAMPLE_KEYS)}")
            unknown = sorted(set(s) - {*_SAMPLE_KEYS, "label"})
            if unknown:
                raise InputError(
                    f"{where}: unknown key(s) {', '.join(unknown)}; expected "
                    f"{', '.join(_SAMPLE_KEYS)} and optionally label"
                )
            label = s.get("label", str(j))
            if isinstance(label, bool) or not isinstance(label, str | int):
                raise InputError(f"{where}: label: expected a string, got {label!r}")
            labels.append(str(label))
            for key in _SAMPLE_KEYS:
                if key not in s:
                    raise InputError(f"{where} (label {str(label)!r}): missing {key}")
                matrices.append(_matrix_list(s[key], f"{where}: {key}"))
                wheres.append(f"{where}: {key}")
        except InputError:
            _rigid_stack(matrices, wheres)  # a pose read before this one is reported first
            raise
    raw = np.asarray(matrices, dtype=np.float64).reshape(len(samples), 3, 16)
    fingerprint = numbers_fingerprint(
        [(key, "matrix", raw[:, k]) for k, key in enumerate(_SAMPLE_KEYS)]
    )
    T = _rigid_stack(raw.reshape(-1, 4, 4), wheres).reshape(len(samples), 3, 4, 4)
    return PoseSamples(T[:, 0], T[:, 1], T[:, 2], tuple(labels), fingerprint)


def _matrix_json(T: Array) -> list[list[float]]:
    return [[float(x) for x in row] for row in np.asarray(T, dtype=np.float64)]


def _write_json_pairs(samples: PoseSamples, metadata: dict[str, Any] | None = None) -> str:
    doc: dict[str, Any] = {
        "format": POSE_PAIRS_FORMAT,
        "version": FORMAT_VERSION,
        "units": "mm",
        **({"metadata": metadata} if metadata else {}),
        "samples": [
            {
                "label": samples.labels[j],
                **{k: _matrix_json(getattr(samples, k)[j]) for k in _SAMPLE_KEYS},
            }
            for j in range(samples.n)
        ],
    }
    return _dumps(doc)


# ---------------------------------------------------------------------------------------------
# Pose pairs: public
# ---------------------------------------------------------------------------------------------


def read_pose_pairs(
    path: str | os.PathLike[str], *, format: str | None = None, max_samples: int | None = None
) -> PoseSamples:
    """Read pose samples from a CSV or JSON pose-pair file.

    Parameters
    ----------
    path
        The file; its extension (``.csv``, ``.json``) picks the format unless ``format``.
    format : {"csv", "json"}, optional
    max_samples : int, optional
        Refuse a file with more samples than this before reading its numbers (and one larger
        than ``max_samples`` x 4 KB before reading it at all); ``trackloop calibrate`` passes
        :data:`~trackloop.calibration.MAX_SAMPLES`. No cap by default.

    Returns
    -------
    PoseSamples
        ``n`` samples with their labels; rotations re-orthonormalised. The sample count and
        motion diversity are checked by :func:`~trackloop.calibration.calibrate`, not here.

    Raises
    ------
    InputError
        The file is missing or unreadable, of an unknown format, lacks a column or key, holds
        a non-number, NaN, a matrix of the wrong shape or a non-rigid pose, or has no samples;
        the message names the file, the line or sample, the field and what was expected.
    """
    p = Path(path)
    fmt = _format_of(p, format)
    if max_samples is not None:
        max_samples = whole(max_samples, "max_samples", minimum=1)
        with contextlib.suppress(OSError):  # a missing file is worded by _read_text
            size = p.stat().st_size
            if p.is_file() and size > max_samples * MAX_BYTES_PER_SAMPLE:
                raise InputError(
                    f"{p}: {size:,} bytes is more than {max_samples:,} samples can take "
                    f"(at most {MAX_BYTES_PER_SAMPLE:,} bytes per sample; a documented cap of "
                    f"{max_samples:,} samples)"
                )
    text = _read_text(p)
    if fmt == "csv":
        return _read_csv(p, text, max_samples)
    return _read_json_pairs(p, text, max_samples)


def write_pose_pairs(
    path: str | os.PathLike[str],
    samples: PoseSamples,
    *,
    format: str | None = None,
    csv_layout: CsvLayout = "quaternion",
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Write pose samples as CSV (``csv_layout`` quaternion or matrix) or JSON; atomic.

    Floats are written in their shortest round-trip form, so JSON and the CSV matrix layout
    read back bit for bit; the quaternion layout to about 1e-16. ``metadata`` (where the data
    came from: tool version, seed, settings) goes into a ``# metadata: {...}`` comment line of
    a CSV or the top-level ``"metadata"`` key of a JSON file; readers ignore it.
    """
    p = Path(path)
    fmt = _format_of(p, format)
    if csv_layout not in get_args(CsvLayout):
        raise InputError(f"csv_layout: expected 'quaternion' or 'matrix', got {csv_layout!r}")
    text = (
        _write_csv(samples, csv_layout, metadata)
        if fmt == "csv"
        else _write_json_pairs(samples, metadata)
    )
    return _atomic_write_text(p, text)


# ---------------------------------------------------------------------------------------------
# Calibration files
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CalibrationFile:
    """A calibration read back from its file, with its provenance."""

    calibration: Calibration
    trackloop_version: str
    created: str
    source: str | None


def _stats_json(s: ResidualStats) -> dict[str, Any]:
    return {"rms": s.rms, "median": s.median, "max": s.max, "per_sample": list(s.per_sample)}


def calibration_to_json(
    calibration: Calibration, *, source: str | None = None, created: str | None = None
) -> dict[str, Any]:
    """The JSON document :func:`write_calibration` writes (a dict of JSON types)."""
    c = calibration
    d = c.diversity
    return {
        "format": CALIBRATION_FORMAT,
        "version": FORMAT_VERSION,
        "units": "mm",
        "T_tcp_tool": _matrix_json(c.T_tcp_tool),
        "T_basedrf_base": _matrix_json(c.T_basedrf_base),
        "method": c.method.value,
        "refined": c.refined,
        "n_samples": c.n_samples,
        "residuals": {
            "sample_labels": list(c.sample_labels),
            "translation_mm": _stats_json(c.residual_mm),
            "rotation_deg": _stats_json(c.residual_deg),
            "closed_form_rms_mm": c.closed_form_rms_mm,
            "closed_form_rms_deg": c.closed_form_rms_deg,
        },
        "refinement": {
            "rotation_weight_mm_per_rad": c.rotation_weight_mm_per_rad,
            "loss": c.loss,
            "loss_scale_mm": c.loss_scale_mm,
        },
        "diversity": {
            "n_pairs": d.n_pairs,
            "max_rotation_deg": d.max_rotation_deg,
            "n_informative_pairs": d.n_informative_pairs,
            "axis_separation_deg": d.axis_separation_deg,
            "max_angle_mismatch_deg": d.max_angle_mismatch_deg,
            "mismatch_samples": list(d.mismatch_samples),
            "min_rotation_deg": d.min_rotation_deg,
            "n_stations": d.n_stations,
        },
        "warnings": list(c.warnings),
        "trackloop_version": trackloop.__version__,
        "created": created or datetime.now(UTC).isoformat(timespec="seconds"),
        "source": None if source is None else str(source),
        "pose_pairs_fingerprint": c.pose_pairs_fingerprint,
    }


def write_calibration(
    path: str | os.PathLike[str],
    calibration: Calibration,
    *,
    source: str | os.PathLike[str] | None = None,
    created: str | None = None,
) -> Path:
    """Write ``calibration`` as a ``trackloop-calibration`` JSON file, atomically.

    ``source`` (the pose-pair file it came from) and ``created`` (ISO 8601; default now, UTC)
    are recorded with the version of trackloop, and ``pose_pairs_fingerprint`` (the
    :func:`numbers_fingerprint` of the file its samples were read from, ``null`` for samples
    not read from a file).
    """
    doc = calibration_to_json(
        calibration, source=None if source is None else str(source), created=created
    )
    return _atomic_write_text(Path(path), _dumps(doc))


_FINGERPRINT_TEXT = re.compile(r"sha256:[0-9a-f]{64}")


class _Fields:
    """Typed, required look-ups in a JSON object; errors name the file and the key path."""

    def __init__(self, path: Path, obj: Any, where: str) -> None:
        self.path, self.where = path, where
        if not isinstance(obj, dict):
            raise InputError(
                f"{path}: {where or 'document'}: expected an object, got {_shape(obj)}"
            )
        self.obj: dict[str, Any] = obj

    def _key(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def get(self, key: str) -> Any:
        if key not in self.obj:
            raise InputError(f"{self.path}: missing {self._key(key)}")
        return self.obj[key]

    def number(self, key: str) -> float:
        v = self.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise InputError(f"{self.path}: {self._key(key)}: expected a finite number, got {v!r}")
        return float(v)

    def integer(self, key: str) -> int:
        v = self.get(key)
        if isinstance(v, bool) or not isinstance(v, int):
            raise InputError(f"{self.path}: {self._key(key)}: expected a whole number, got {v!r}")
        return v

    def optional_integer(self, key: str) -> int | None:
        """A whole number, or ``None`` when the key is absent or null (added after version 1
        files were first written: older files still read)."""
        if self.obj.get(key) is None:
            return None
        return self.integer(key)

    def optional_fingerprint(self, key: str) -> str | None:
        """``"sha256:"`` and 64 hex digits, or ``None`` when absent or null (added after
        version 1 files were first written)."""
        v = self.obj.get(key)
        if v is None:
            return None
        if not (isinstance(v, str) and _FINGERPRINT_TEXT.fullmatch(v)):
            raise InputError(
                f'{self.path}: {self._key(key)}: expected "sha256:" and 64 lower-case hex '
                f"digits, or null, got {v!r}"
            )
        return v

    def string(self, key: str, *, nullable: bool = False) -> str | None:
        v = self.get(key)
        if v is None and nullable:
            return None
        if not isinstance(v, str):
            raise InputError(f"{self.path}: {self._key(key)}: expected a string, got {v!r}")
        return v

    def boolean(self, key: str) -> bool:
        v = self.get(key)
        if not isinstance(v, bool):
            raise InputError(f"{self.path}: {self._key(key)}: expected true or false, got {v!r}")
        return v

    def numbers(self, key: str, n: int) -> tuple[float, ...]:
        v = self.get(key)
        ok = isinstance(v, list) and all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v
        )
        if not ok or len(v) != n:
            raise InputError(
                f"{self.path}: {self._key(key)}: expected a list of {n} finite numbers (one per "
                f"sample), got {_shape(v)}"
            )
        return tuple(float(x) for x in v)

    def strings(self, key: str) -> tuple[str, ...]:
        v = self.get(key)
        if not (isinstance(v, list) and all(isinstance(x, str) for x in v)):
            raise InputError(f"{self.path}: {self._key(key)}: expected a list of strings")
        return tuple(v)

    def sub(self, key: str) -> _Fields:
        return _Fields(self.path, self.get(key), self._key(key))


def _stats_from(f: _Fields, n: int) -> ResidualStats:
    return ResidualStats(
        per_sample=f.numbers("per_sample", n),
        rms=f.number("rms"),
        median=f.number("median"),
        max=f.number("max"),
    )


def read_calibration(path: str | os.PathLike[str]) -> CalibrationFile:
    """Read a ``trackloop-calibration`` JSON file written by :func:`write_calibration`.

    Every key :func:`write_calibration` writes is required (no silent defaults), except
    ``diversity.n_stations`` and ``pose_pairs_fingerprint``, which files written before they
    were recorded lack (read as ``None``).

    Raises
    ------
    InputError
        Missing or unreadable file, not JSON, another format or version, a missing key or a
        value of the wrong type, a non-rigid ``T_tcp_tool`` / ``T_basedrf_base``.
    """
    p = Path(path)
    doc = _load_json(p, _read_text(p))
    _check_header(p, doc, CALIBRATION_FORMAT)
    top = _Fields(p, doc, "")
    X = _matrix_from_json(top.get("T_tcp_tool"), f"{p}: T_tcp_tool")
    Y = _matrix_from_json(top.get("T_basedrf_base"), f"{p}: T_basedrf_base")
    try:
        method = parse_method(top.string("method") or "")
    except InputError as exc:
        raise InputError(f"{p}: {exc}") from None
    n = top.integer("n_samples")
    res = top.sub("residuals")
    labels = res.strings("sample_labels")
    if len(labels) != n:
        raise InputError(
            f"{p}: residuals.sample_labels: expected {n} labels (n_samples), got {len(labels)}"
        )
    ref = top.sub("refinement")
    loss = ref.string("loss")
    if loss not in get_args(Loss):
        raise InputError(
            f"{p}: refinement.loss: expected one of {', '.join(get_args(Loss))}, got {loss!r}"
        )
    div = top.sub("diversity")
    mismatch = div.get("mismatch_samples")
    if not (
        isinstance(mismatch, list)
        and len(mismatch) == 2
        and all(isinstance(k, int) and not isinstance(k, bool) for k in mismatch)
    ):
        raise InputError(f"{p}: diversity.mismatch_samples: expected two sample indices")
    diversity = MotionDiversity(
        n_pairs=div.integer("n_pairs"),
        max_rotation_deg=div.number("max_rotation_deg"),
        n_informative_pairs=div.integer("n_informative_pairs"),
        axis_separation_deg=div.number("axis_separation_deg"),
        max_angle_mismatch_deg=div.number("max_angle_mismatch_deg"),
        mismatch_samples=(mismatch[0], mismatch[1]),
        min_rotation_deg=div.number("min_rotation_deg"),
        n_stations=div.optional_integer("n_stations"),
    )
    calibration = Calibration(
        T_tcp_tool=X,
        T_basedrf_base=Y,
        method=method,
        refined=top.boolean("refined"),
        n_samples=n,
        sample_labels=labels,
        residual_mm=_stats_from(res.sub("translation_mm"), n),
        residual_deg=_stats_from(res.sub("rotation_deg"), n),
        closed_form_rms_mm=res.number("closed_form_rms_mm"),
        closed_form_rms_deg=res.number("closed_form_rms_deg"),
        warnings=top.strings("warnings"),
        diversity=diversity,
        rotation_weight_mm_per_rad=ref.number("rotation_weight_mm_per_rad"),
        loss=loss,  # type: ignore[arg-type]
        loss_scale_mm=ref.number("loss_scale_mm"),
        pose_pairs_fingerprint=top.optional_fingerprint("pose_pairs_fingerprint"),
    )
    return CalibrationFile(
        calibration=calibration,
        trackloop_version=top.string("trackloop_version") or "",
        created=top.string("created") or "",
        source=top.string("source", nullable=True),
    )
