"""``trackloop replay LOG``: print a session log and draw its residuals."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from trackloop.cli import _args


def register(sub: Any) -> None:
    p = sub.add_parser(
        "replay",
        help="print a session log of `trackloop target` and plot its residuals",
        description="Reads a session log (JSON Lines, docs/session-log.md), prints every "
        "iteration and event and the outcome, and draws the residual per iteration (mm and "
        "deg, log scale) to a PNG. A truncated last line (a run killed mid-write) is reported.",
    )
    p.add_argument("log", type=Path, help="session log (.jsonl)")
    p.add_argument(
        "--png",
        type=Path,
        default=None,
        help="figure to write (default: the log's name with .png)",
    )
    p.add_argument("--no-plot", action="store_true", help="print only")
    p.set_defaults(run=run)


def _fmt_row(it: dict[str, Any]) -> tuple[str, str, str, str, str]:
    return (
        str(it.get("moves", "?")),
        _args.num(it.get("residual_mm"), ".3f"),
        _args.num(it.get("residual_deg"), ".4f"),
        str(it.get("decision", "?")),
        str(it.get("message") or ""),
    )


def _moves_done(end: dict[str, Any], iterations: list[dict[str, Any]]) -> str:
    """``"3 moves"`` from the end line, or counted from the iterations when the run ended
    before the loop did (an interrupted run: its end line has no count)."""
    n = end.get("iterations")
    if isinstance(n, int) and not isinstance(n, bool):
        return f"{n} move{'s' if n != 1 else ''}"
    sent = sum(1 for it in iterations if it.get("decision") == "move")
    return f"{sent} move{'s' if sent != 1 else ''} commanded (counted from the log)"


def plot_residuals(iterations: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from trackloop.atomic import atomic_path

    rows = [it for it in iterations if it.get("residual_mm") is not None]
    moves = [int(it["moves"]) for it in rows]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.semilogy(moves, [max(float(it["residual_mm"]), 1e-6) for it in rows], "o-", label="mm")
    ax.semilogy(
        moves,
        [max(float(it["residual_deg"] or 0.0), 1e-6) for it in rows],
        "s--",
        label="deg",
    )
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


def run(args: argparse.Namespace) -> int:
    from trackloop.atomic import refuse_overwriting_inputs
    from trackloop.sessionlog import read_session

    t0 = time.perf_counter()
    s = read_session(args.log)
    png = args.png if args.png is not None else args.log.with_suffix(".png")
    if not args.no_plot:
        refuse_overwriting_inputs({"--png": png}, {"log": args.log})
    console = _args.console(markup=False)
    h = s.header
    console.print(
        f"session {s.path}: started {h.get('started')}, trackloop {h.get('trackloop_version')}"
    )
    from rich.table import Table

    table = Table()
    for col in ("moves", "residual mm", "residual deg", "decision", "message"):
        table.add_column(col, justify="right" if "residual" in col or col == "moves" else "left")
    for line in s.lines():
        if line["kind"] == "iteration":
            table.add_row(*_fmt_row(line))
        else:
            table.add_row(
                "",
                "",
                "",
                f"[{line.get('source')}] {line.get('what')}",
                str(line.get("message") or ""),
            )
    console.print(table)
    if s.truncated_line is not None:
        console.print(
            f"note: line {s.truncated_line} is truncated (the run was stopped while writing "
            "it); every line before it was read"
        )
    if s.end is None:
        console.print("the session has no end line: the run was interrupted")
    else:
        e = s.end
        console.print(
            f"outcome: {e.get('outcome')} (exit code {e.get('exit_code')}) after "
            f"{_moves_done(e, s.iterations)}, final {_args.num(e.get('final_mm'), '.3f')} mm / "
            f"{_args.num(e.get('final_deg'), '.4f')} deg"
            + (f": {e['message']}" if e.get("message") else "")
        )
    if not args.no_plot:
        plot_residuals(s.iterations, png, f"{s.path.name}: residual per iteration")
        console.print(f"wrote {png}")
    console.print(f"elapsed {time.perf_counter() - t0:.2f} s")
    return 0
