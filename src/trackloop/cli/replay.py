"""``trackloop replay LOG``: print a session log and draw its residuals.

The log is read line by line (a log of any size is never held whole; each line is printed as it
is read) and its integrity chain checked: the lines before the first that fails it are shown,
that line is named, and the exit code is 2.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import time
from pathlib import Path
from typing import Any

from trackloop.cli import _args
from trackloop.cli._out import out_path
from trackloop.errors import InputError

#: Longest message shown per line, characters (the whole is in the log).
MESSAGE_CHARS = 400


def register(sub: Any) -> None:
    p = sub.add_parser(
        "replay",
        help="print a session log of `trackloop target` and plot its residuals",
        description="Reads a session log (JSON Lines, docs/session-log.md) line by line, checks "
        "its integrity chain, prints every iteration and event and the outcome, and draws the "
        "residual per iteration (mm and deg, log scale) to a PNG. A truncated last line (a run "
        "killed mid-write) is reported; a line changed after it was written is named, the lines "
        "before it shown (exit 2).",
    )
    p.add_argument("log", type=Path, help="session log (.jsonl)")
    p.add_argument(
        "--png",
        type=out_path,
        default=None,
        help="figure to write (default: the log's name with .png)",
    )
    p.add_argument("--no-plot", action="store_true", help="print only")
    p.set_defaults(run=run)


def _number(v: Any) -> float | None:
    """A finite number of the log, or None (absent, null, not a number)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    x = float(v)
    return x if math.isfinite(x) else None


def _text(v: Any, limit: int = MESSAGE_CHARS) -> str:
    s = v if isinstance(v, str) else "" if v is None else repr(v)
    s = " ".join(s.split())  # one line, whatever the log holds
    return s if len(s) <= limit else s[: limit - 1] + "…"


def _fixed(x: float | None, digits: int) -> str:
    """``0.123`` with ``digits`` decimals, or ``3.98e+15`` for a runaway value."""
    if x is not None and abs(x) >= 1e5:
        return f"{x:.3g}"
    return _args.num(x, f".{digits}f")


def _fmt_row(it: dict[str, Any]) -> str:
    moves = it.get("moves")
    m = str(moves) if isinstance(moves, int) and not isinstance(moves, bool) else "?"
    mm = _fixed(_number(it.get("residual_mm")), 3)
    deg = _fixed(_number(it.get("residual_deg")), 4)
    msg = _text(it.get("message"))
    return f"{m:>5}  {mm:>10}  {deg:>9}  {_text(it.get('decision'), 24):<22}" + (
        f"  {msg}" if msg else ""
    )


def _fmt_event(ev: dict[str, Any]) -> str:
    what = f"[{_text(ev.get('source'), 12)}] {_text(ev.get('what'), 40)}"
    return f"{'':>5}  {'':>10}  {'':>9}  {what:<22}  {_text(ev.get('message'))}"


def plot_residuals(rows: list[tuple[int, float, float | None]], path: Path, title: str) -> None:
    """The residual per iteration, mm and deg, log scale; ``rows`` are (moves, mm, deg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from trackloop.atomic import atomic_path

    moves = [r[0] for r in rows]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.semilogy(moves, [max(r[1], 1e-6) for r in rows], "o-", label="mm")
    ax.semilogy(moves, [max(r[2] or 0.0, 1e-6) for r in rows], "s--", label="deg")
    ax.set_xlabel("moves")
    ax.set_ylabel("residual (log scale)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    if rows:
        ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def _moves_done(end: dict[str, Any], commanded: int) -> str:
    """``"3 moves"`` from the end line, or counted from the iterations when the run ended
    before the loop did (an interrupted run: its end line has no count)."""
    n = end.get("iterations")
    if isinstance(n, int) and not isinstance(n, bool):
        return f"{n} move{'s' if n != 1 else ''}"
    return f"{commanded} move{'s' if commanded != 1 else ''} commanded (counted from the log)"


def run(args: argparse.Namespace) -> int:
    from trackloop.atomic import check_output_file, output_lock, refuse_overwriting_inputs
    from trackloop.sessionlog import SessionScan

    t0 = time.perf_counter()
    png = args.png if args.png is not None else args.log.with_suffix(".png")
    if not args.no_plot:
        check_output_file(png, "--png")  # a folder, a socket, a block device: refused
        refuse_overwriting_inputs({"--png": png}, {"log": args.log})
        folder = png.parent if str(png.parent) else Path(".")
        if not folder.is_dir():
            raise InputError(f"--png {png}: the folder {folder} does not exist")
    scan = SessionScan(args.log)  # the header: a bad file is refused before anything is shown
    with contextlib.ExitStack() as hold:
        if not args.no_plot:
            hold.enter_context(output_lock(png, "--png"))  # a FIFO opened now, or refused
        return _replay(args, scan, png, t0)


def _replay(args: argparse.Namespace, scan: Any, png: Path, t0: float) -> int:
    console = _args.console(markup=False)
    h = scan.header
    console.print(
        f"session {scan.path}: started {_text(h.get('started'), 40)}, trackloop "
        f"{_text(h.get('trackloop_version'), 20)}"
        + ("" if scan.verified else " (version 1 log: no integrity chain to check)")
    )
    console.print(f"{'moves':>5}  {'residual mm':>10}  {'res. deg':>9}  {'decision':<22}  message")
    rows: list[tuple[int, float, float | None]] = []
    commanded = 0
    for line in scan:
        if line["kind"] == "iteration":
            console.print(_fmt_row(line))
            mm, moves = _number(line.get("residual_mm")), line.get("moves")
            if mm is not None and isinstance(moves, int) and not isinstance(moves, bool):
                rows.append((moves, mm, _number(line.get("residual_deg"))))
            commanded += line.get("decision") == "move"
        elif line["kind"] == "event":
            console.print(_fmt_event(line))
    if scan.bad_line is not None:
        raise InputError(
            f"{scan.path}, line {scan.bad_line}: {scan.problem}; the {scan.lines_read} lines "
            "before it are shown above, nothing after it"
        )
    if scan.truncated_line is not None:
        console.print(
            f"note: line {scan.truncated_line} is truncated (the run was stopped while writing "
            "it); every line before it was read"
        )
    if scan.end is None:
        console.print("the session has no end line: the run was interrupted")
    else:
        e = scan.end
        message = _text(e.get("message"))
        console.print(
            f"outcome: {_text(e.get('outcome'), 40)} (exit code {_text(e.get('exit_code'), 8)}) "
            f"after {_moves_done(e, commanded)}, final {_fixed(_number(e.get('final_mm')), 3)}"
            f" mm / {_fixed(_number(e.get('final_deg')), 4)} deg"
            + (f": {message}" if message else "")
        )
    if not args.no_plot:
        plot_residuals(rows, png, f"{scan.path.name}: residual per iteration")
        console.print(f"wrote {png}")
    console.print(f"elapsed {time.perf_counter() - t0:.2f} s")
    return 0
