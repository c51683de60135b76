"""The report of a reproduction: summary.json, trials.parquet, fig3.png, fig4.png, report.md,
report.html.

The report also checks the closed-form predictor (:mod:`trackloop.targeting.predict`) against
the engine on every trial of the grid and of the alternative runs that keep poses rigid
(``summary.json`` key ``prediction``, a table in report.md, dashed lines in Fig. 4).

Every file records the configuration, the seed and the package version. Files are written to a
temporary name in the output folder and moved into place, so an interrupted run never leaves a
half-written file nor destroys an earlier one.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from trackloop import __version__
from trackloop.atomic import (
    atomic_path,
    describe,
    new_dir_beside,
    refuse_overwriting_inputs,
    replace_dir,
)
from trackloop.errors import InputError
from trackloop.studies.config import UNITS, VARIATIONS, PoseSpec, StudyConfig, Variation
from trackloop.studies.engine import Arithmetic, run_batch
from trackloop.studies.grid import build_grid, nominal_pose
from trackloop.studies.metrics import VariationMetrics
from trackloop.studies.study import StudyResult, run_study
from trackloop.targeting import predict

#: What the paper reports (docs/model-notes.md, "The paper's model"), for the side-by-side tables.
PAPER_SIMULATION: dict[Variation, dict[str, Any]] = {
    "B0_theta": {"nmax": "≈ 55°", "iters": "≈ 65", "dependence": "none"},
    "B0_d": {"nmax": "54.25°", "iters": "≈ 65", "dependence": "none"},
    "T_theta": {"nmax": "≈ 57.5°", "iters": "≈ 95", "dependence": "none"},
    "T_d": {
        "nmax": "≈ 57.5°",
        "iters": "no convergence in 100 for Td > 40 mm",
        "dependence": "none",
    },
}
PAPER_EXPERIMENT_NMAX = "50°"
PAPER_EXPERIMENT_ITERS = "≈ 40, independent of B0 and T"
#: Hand-eye errors quoted by the paper from its refs 17-18 (0.06 mm, 0.03 rad).
LITERATURE_ERROR_DEG = math.degrees(0.03)

LABELS: dict[Variation, str] = {
    "B0_theta": "B0θ (deg)",
    "B0_d": "B0d (mm)",
    "T_theta": "Tθ (deg)",
    "T_d": "Td (mm)",
}


def metadata(cfg: StudyConfig, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """What every output file records: version, preset, seed and the full configuration."""
    out: dict[str, Any] = {
        "trackloop_version": __version__,
        "preset": cfg.preset,
        "seed": cfg.seed,
        "config": cfg.to_dict(),
    }
    if extra:
        out.update(extra)
    return out


#: The files a report folder holds (reproduce and the lab preset write the same set).
REPORT_FILES = (
    "summary.json",
    "trials.parquet",
    "fig3.png",
    "fig4.png",
    "report.md",
    "report.html",
)


def _is_report_summary(path: Path) -> bool:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(doc, dict) and "preset" in doc and ("version" in doc or "config" in doc)


def check_output_dir(
    out: Path,
    inputs: dict[str, Path | None] | None = None,
    report_files: tuple[str, ...] = REPORT_FILES,
) -> Path:
    """Check, before any work starts, that the report folder ``out`` may be written.

    The report replaces ``out`` as a whole (:func:`trackloop.atomic.replace_dir`), so ``out``
    must not exist, be empty, or hold a trackloop report and nothing else: a folder with any
    other file is refused rather than deleted. ``inputs`` (option name -> path) must not be
    ``out`` nor lie inside it (:func:`trackloop.atomic.refuse_overwriting_inputs`), and ``out``
    must not be the current folder or one above it (a folder cannot be exchanged with a
    sibling while it is a process's current folder). Nothing is created here but the missing
    folders above ``out``. The caller holds :func:`trackloop.atomic.output_lock` on ``out``
    from here until the report is written.

    Raises
    ------
    InputError
        ``out`` is a file (or a device, ...), a folder with other content, holds an input, is
        the current folder, or the folder above it cannot be created or written.
    """
    out = Path(out)
    refuse_overwriting_inputs({"--out": out}, inputs or {})
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: expected a folder, but {out} is {describe(out)}")
    try:
        here: Path | None = Path.cwd().resolve()
    except OSError:  # the current folder was removed
        here = None
    if here is not None and (out.resolve() == here or out.resolve() in here.parents):
        raise InputError(
            f"--out: {out} is the current folder"
            + ("" if out.resolve() == here else " or holds it")
            + "; the report replaces its folder as a whole: name a new folder (e.g. "
            "--out ./report)"
        )
    if out.is_dir():
        try:
            names = sorted(os.listdir(out))
        except OSError as exc:
            raise InputError(f"--out: cannot read folder {out}: {exc.strerror or exc}") from None
        other = [n for n in names if n not in report_files]
        if other or (names and not _is_report_summary(out / "summary.json")):
            shown = ", ".join(other[:3]) + (f" and {len(other) - 3} more" if len(other) > 3 else "")
            raise InputError(
                f"--out: folder {out} is not a trackloop report"
                + (f" (it holds {shown})" if other else " (no trackloop summary.json)")
                + "; the report replaces its folder as a whole, so choose a new or empty folder"
            )
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        os.rmdir(new_dir_beside(out))  # a probe: can a folder be made beside it?
    except OSError as exc:
        raise InputError(f"--out: cannot write in folder {parent}: {exc.strerror or exc}") from None
    return out


def _num(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def summary_dict(
    study: StudyResult,
    elapsed_s: float,
    agreements: list[tuple[str, predict.GridAgreement]] | None = None,
) -> dict[str, Any]:
    """The content of ``summary.json`` (schema in the issue and in report.md); with
    ``agreements`` (:func:`prediction_agreements`) also the key ``prediction``: per run, the
    closed form's agreement with the engine (:meth:`GridAgreement.as_dict`)."""
    variations: dict[str, Any] = {}
    for var, m in study.metrics.items():
        at = m.iterations_at_nmax
        variations[var] = {
            "nmax_deg": _num(m.nmax_deg),
            "nmax_deg_by_value": {f"{v:g}": _num(n) for v, n in m.nmax_by_value.items()},
            "iterations_at_nmax": {
                "median": float(np.median(at)) if at.size else None,
                "max": int(at.max()) if at.size else None,
            },
            "pearson": {"r": _num(m.pearson_r), "p": _num(m.pearson_p)},
            "exp_fit": {
                "a": _num(m.exp_fit.a),
                "b": _num(m.exp_fit.b),
                "c": _num(m.exp_fit.c),
                "r2": _num(m.exp_fit.r2),
            },
            "unit": UNITS[var],
            "nmax_loose_deg": _num(m.nmax_loose_deg),
            "reasons": dict(m.reasons),
        }
    out: dict[str, Any] = {
        "preset": study.config.preset,
        "trials": study.grid.n,
        "elapsed_s": float(elapsed_s),
        "engine_s": float(study.engine_s),
        "version": __version__,
        "seed": study.config.seed,
        "arithmetic": study.arithmetic,
        "variations": variations,
        "config": study.config.to_dict(),
    }
    if agreements is not None:
        out["prediction"] = {
            "linear_max_mixing_rad": predict.LINEAR_MAX_MIXING_RAD,
            "runs": {label: ga.as_dict() for label, ga in agreements},
        }
    return out


def write_trials_parquet(frame: pd.DataFrame, meta: dict[str, Any], path: Path) -> None:
    """One row per trial, with ``meta`` (config, seed, version) under the schema key
    ``trackloop``; written atomically."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(frame, preserve_index=False)
    schema_meta = dict(table.schema.metadata or {})
    schema_meta[b"trackloop"] = json.dumps(meta).encode()
    with atomic_path(path) as tmp:
        pq.write_table(table.replace_schema_metadata(schema_meta), tmp)


def write_parquet(study: StudyResult, path: Path) -> None:
    write_trials_parquet(study.trials_frame(), metadata(study.config), path)


def _png_meta(cfg: StudyConfig) -> dict[str, str]:
    return {
        "Software": f"trackloop {__version__}",
        "Description": json.dumps(metadata(cfg)),
    }


def legend(ax: Any, **kwargs: Any) -> None:
    """A legend where the axes have labelled artists (none when nothing converged)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kwargs)


def plot_fig3(study: StudyResult, path: Path) -> None:
    """Fig. 3 redrawn: iterations at N_MAX against each variation of B0 and T."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True)
    paper_iters = {"B0_theta": 65, "B0_d": 65, "T_theta": 95}
    for ax, var in zip(axes.flat, VARIATIONS, strict=True):
        m = study.metrics.get(var)
        if m is None:
            ax.set_visible(False)
            continue
        if m.nmax_deg is not None:
            ax.plot(
                m.values,
                m.iterations_at_nmax,
                "o-",
                ms=3,
                lw=1.2,
                label=f"trackloop, Nθ = N_MAX = {m.nmax_deg:g}°",
            )
        if var in paper_iters:
            ax.axhline(
                paper_iters[var],
                color="k",
                ls="--",
                lw=1,
                label=f"paper (simulation): ≈ {paper_iters[var]}",
            )
        ax.set_xlabel(LABELS[var])
        ax.set_ylabel("iterations to converge")
        ax.set_ylim(0, study.config.rule.max_iterations + 5)
        ax.grid(alpha=0.3)
        legend(ax, fontsize=9, loc="lower right")
    fig.suptitle(f"Iterations at N_MAX against B0 and T variations ({study.config.preset} preset)")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png", metadata=_png_meta(study.config))
    plt.close(fig)


def plot_fig4(
    study: StudyResult, path: Path, agreement: predict.GridAgreement | None = None
) -> None:
    """Fig. 4 redrawn: the maximum number of iterations over all B0 and T values against Nθ;
    with ``agreement``, the closed-form prediction of the same statistic as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 6), constrained_layout=True)
    styles = (("C0", "o", 6), ("C1", "s", 5), ("C2", "^", 4), ("C3", "x", 4))
    labelled = False
    for var, (color, marker, size) in zip(VARIATIONS, styles, strict=True):
        m = study.metrics.get(var)
        if m is None or m.nmax_deg is None:
            continue
        upto = m.n_theta_deg <= m.nmax_deg
        x, y = m.n_theta_deg[upto], m.max_iterations_curve[upto]
        if agreement is not None:
            k = VARIATIONS.index(var)
            yp = predict.predicted_curve(agreement, k, m.values.size)[upto]
            ax.plot(
                x,
                yp,
                "--",
                color=color,
                lw=1.4,
                alpha=0.8,
                label=None if labelled else "closed-form prediction (trackloop predict)",
            )
            labelled = True
        ax.plot(
            x,
            y,
            marker,
            color=color,
            ms=size,
            mfc="none",
            ls="none",
            label=f"{LABELS[var].split()[0]} variations: max over values",
        )
        f = m.exp_fit
        if f.a is not None and f.b is not None and f.c is not None:
            xs = np.linspace(x.min(), x.max(), 300)
            ax.plot(
                xs,
                f.a * np.exp(f.b * xs) + f.c,
                "-",
                color=color,
                lw=1,
                label=f"fit {f.a:.3g}·exp({f.b:.3g}·Nθ) + {f.c:.3g}, R² = {f.r2:.3f}",
            )
    ax.set_xlabel("calibration error Nθ (deg)")
    ax.set_ylabel("maximum number of iterations")
    ax.set_title(f"Maximum iterations against Nθ, up to N_MAX ({study.config.preset} preset)")
    ax.grid(alpha=0.3)
    legend(ax, fontsize=8, loc="upper left")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png", metadata=_png_meta(study.config))
    plt.close(fig)


def predicted_nmax_deg(residual_perp_mm: float, tol_mm: float, max_iterations: int) -> float:
    """N_MAX predicted by the contraction law for a pure-translation residual.

    After the first move the residual is a pure translation that shrinks by exactly
    ``2 sin(N/2)`` per move (tests/studies/test_recursion.py), so convergence within ``k`` moves
    needs ``(2 sin(N/2))^k |t_perp| < tol``.
    """
    if residual_perp_mm < tol_mm:
        return 180.0
    if max_iterations < 1:
        return 0.0  # no move allowed: a trial off target never converges
    f = (tol_mm / residual_perp_mm) ** (1.0 / max_iterations)
    return math.degrees(2.0 * math.asin(min(1.0, f / 2.0)))


@dataclass(frozen=True)
class Alternative:
    label: str
    why: str
    study: StudyResult


def alternatives(cfg: StudyConfig) -> list[Alternative]:
    """The choices that matter, each run over the whole grid (for the report)."""
    runs: list[tuple[str, str, StudyConfig, Arithmetic]] = [
        (
            "left-multiplied perturbations",
            "B0 = P·B0_nom, T = P·T_nom (base axes)",
            cfg.with_(side="left"),
            "rigid",
        ),
        (
            "target = start (B0_nom = T_nom = I)",
            "no nominal offset between start and target",
            cfg.with_(t_nominal=PoseSpec()),
            "rigid",
        ),
        (
            "nominal with a rotation offset",
            "T_nom = R_x(20°), 100 mm along z",
            cfg.with_(t_nominal=PoseSpec((20.0, 0.0, 0.0), cfg.t_nominal.translation_mm)),
            "rigid",
        ),
        (
            "rotation offset, left-multiplied",
            "as above with B0 = P·B0_nom, T = P·T_nom",
            cfg.with_(
                side="left",
                t_nominal=PoseSpec((20.0, 0.0, 0.0), cfg.t_nominal.translation_mm),
            ),
            "rigid",
        ),
        (
            "naive arithmetic: general inverse",
            "no re-orthonormalisation, inv() (the numerical trap)",
            cfg,
            "naive-inverse",
        ),
        (
            "naive arithmetic: transposed inverse",
            "no re-orthonormalisation, [Rᵀ, −Rᵀt]",
            cfg,
            "naive-transpose",
        ),
    ]
    return [Alternative(lbl, why, run_study(c, arithmetic=a)) for lbl, why, c, a in runs]


def iterations_at(cfg: StudyConfig, n_theta_deg: float) -> tuple[int, int]:
    """Median and max iterations over every B0/T value of ``cfg`` at one calibration error."""
    one = cfg.with_(n_theta_deg=type(cfg.n_theta_deg)(n_theta_deg, n_theta_deg, 1.0))
    g = build_grid(one)
    r = run_batch(g.T_base_tcp0, g.T_tracker_target, g.T_tcp_tool_est, cfg.rule, cfg.gain)
    return int(np.median(r.iterations)), int(r.iterations.max())


PAPER_TD_CHECK_DEG = 57.5


def largest_converging_value(
    study: StudyResult, var: Variation, n_theta_deg: float
) -> float | None:
    """Largest value of ``var`` such that every value up to it converges at ``n_theta_deg``
    (``None`` if that ``N_theta`` is not on the grid or the first value already fails)."""
    m = study.metrics.get(var)
    if m is None or not np.any(np.isclose(m.n_theta_deg, n_theta_deg)):
        return None
    j = int(np.flatnonzero(np.isclose(m.n_theta_deg, n_theta_deg))[0])
    ok = m.converged[:, j]
    k = ok.size if ok.all() else int(np.argmin(ok))
    return None if k == 0 else float(m.values[k - 1])


def _fmt(x: float | None, spec: str = "g", unit: str = "") -> str:
    return "—" if x is None else f"{x:{spec}}{unit}"


def _median(a: np.ndarray) -> float | None:
    return float(np.median(a)) if a.size else None


def _alt_row(label: str, why: str, metrics: dict[Variation, VariationMetrics]) -> str:
    cells = []
    for var in VARIATIONS:
        m = metrics[var]
        cells.append(f"{_fmt(m.nmax_deg, 'g', '°')} / {_fmt(_median(m.iterations_at_nmax), 'g')}")
    return f"| {label} ({why}) | " + " | ".join(cells) + " |"


def prediction_agreements(
    study: StudyResult, alts: list[Alternative]
) -> list[tuple[str, predict.GridAgreement]]:
    """The closed form against the engine (:func:`trackloop.targeting.predict.validate_grid`)
    on the main run and on every alternative that keeps poses rigid (the predictor models the
    rigid law; the naive-arithmetic runs measure round-off, not the law)."""
    out = [("trackloop default", predict.validate_grid(study.config, study))]
    for a in alts:
        if a.study.arithmetic == "rigid":
            out.append((a.label, predict.validate_grid(a.study.config, a.study)))
    return out


def _pct(x: float | None) -> str:
    if x is None:
        return "—"
    return "100 %" if x == 1.0 else f"{100 * x:.2f} %"


def _prediction_section(agreements: list[tuple[str, predict.GridAgreement]]) -> list[str]:
    lines = ["## Predicting the loop before it runs (`trackloop predict`)\n"]
    add = lines.append
    add(
        "`trackloop predict` tells, before any move, whether the loop converges, in how many "
        "moves and how accurately. Where the law is exact or linear it uses a closed form "
        '(derivation: docs/model-notes.md, "Prediction"): from the first move on, the residual '
        "contracts by `ρ = |1 − k·e^{iNθ}|` per move in the plane perpendicular to `N`'s axis "
        "and by `|1 − k|` along it (`ρ = 2 sin(Nθ/2)` at the paper's gain 1). Each trial is "
        "**exact** when the residual is a pure translation after the first move (every trial "
        "of the paper's grid: its rotations are about `N`'s axis), **linear** when the summed "
        "turn of the translation left by the residual rotation, `μ = k·θ_1/(1 − ρ)`, is at most "
        f"{predict.LINEAR_MAX_MIXING_RAD:g} rad, else **nonlinear** (the predictor then runs "
        "the engine). Here the closed form is evaluated on *every* trial, the nonlinear ones "
        "included, and compared with the engine's count:\n"
    )
    add("| run | regime | trials | within ±1 move | equal | same stop decision | largest |Δ| |")
    add("|---|---|---|---|---|---|---|")
    for label, ga in agreements:
        rows: list[tuple[str, predict.Agreement]] = [(r, ga.by_regime[r]) for r in predict.REGIMES]
        if ga.by_regime["exact"].trials and ga.by_regime["linear"].trials:
            rows.insert(2, ("exact + linear", ga.closed_form_regime))
        for name, a in rows:
            if a.trials == 0:
                continue
            add(
                f"| {label} | {name} | {a.trials:,} | {_pct(a.within_one)} | {_pct(a.equal)} | "
                f"{_pct(a.same_decision)} | {a.max_abs_diff} |"
            )
    add("")
    inside = [ga.closed_form_regime for _, ga in agreements if ga.closed_form_regime.trials]
    n_in = sum(a.trials for a in inside)
    ok_in = sum(round((a.within_one or 0.0) * a.trials) for a in inside)
    if n_in:
        add(
            f"**Measured agreement:** within ±1 move of the engine on {ok_in:,} of {n_in:,} "
            f"trials ({_pct(ok_in / n_in)}) of the exact and linear regimes over these runs; "
            f"the paper's grid itself is exact on all its {agreements[0][1].trials:,} trials "
            f"(equal counts: {_pct(agreements[0][1].closed_form_regime.equal)}).\n"
        )
    add("Where the ±1 agreement stops holding, and why:\n")
    for label, ga in agreements:
        for line in ga.where:
            add(f"- {label}, {line}")
    add("")
    add(
        "Outside the linear regime the rotation left in the residual turns the translation "
        "between the fast and the slow modes at every move; near `ρ → 1` (Nθ close to N_MAX) "
        "a small change of the contraction is many moves, so that is where the counts part "
        "(by how much and in which direction: the list above). Fig. 4 draws the prediction of "
        "the paper's grid as dashed lines over the simulated points.\n"
    )
    return lines


def write_report_md(
    study: StudyResult,
    alts: list[Alternative],
    elapsed_s: float,
    path: Path,
    agreements: list[tuple[str, predict.GridAgreement]] | None = None,
) -> None:
    cfg = study.config
    M = study.metrics
    lines: list[str] = []
    add = lines.append
    add(f"# trackloop reproduction of Comparetti et al. 2014 — preset `{cfg.preset}`\n")
    add(
        f"trackloop {__version__}; seed {cfg.seed} (the model is deterministic: no noise); "
        f"{study.grid.n:,} trials; engine {study.engine_s:.2f} s; whole run {elapsed_s:.1f} s."
    )
    add(
        "The full configuration is in `summary.json` (key `config`) and in the metadata of "
        "`trials.parquet` and of both figures.\n"
    )

    add("## What is computed\n")
    add(
        "Eq. 8 of the paper: `X = I`, `G = Y = I`, so `X* = N⁻¹` and "
        "`B_{j+1} = B_j·N⁻¹·R_j·N` with `R_j = B_j⁻¹·T`. `N` is a rotation of `Nθ` about the "
        "trisectrix `u = (1,1,1)/√3`; `B0θ`, `Tθ` are rotations about `u`; `B0d`, `Td` are "
        "translations along `v = R_x(30°)R_y(30°)x̂ = "
        f"({', '.join(f'{c:.3f}' for c in cfg.b0_dir)})`. "
        f"Stop when `|t(R_j)| < {cfg.rule.tol_mm:g} mm` and `θ(R_j) < {cfg.rule.tol_deg:g}°` "
        f"(`θ = 2·atan2(‖q_v‖, |q_w|)`), at most {cfg.rule.max_iterations} moves; "
        "an iteration is one commanded move (a trial that starts on target has 0). "
        "Every pose stays rigid: the engine carries unit quaternions, renormalised after each "
        'command (docs/model-notes.md, "The numerical trap").\n'
    )
    add(
        "**N_MAX** (the paper gives no exact definition). Per variation value `v`, "
        "`nmax(v)` is the largest grid `Nθ` such that every `Nθ` up to it converges within "
        "the cap; the variation's `N_MAX` is the minimum of `nmax(v)` over its values "
        "(`nmax_deg_by_value` in `summary.json`). *Iterations at N_MAX* are taken over all "
        "values at that `Nθ`; Pearson r and p (scipy.stats.pearsonr) relate them to the "
        "variation value. The exponential fit `a·exp(b·Nθ) + c` (scipy.optimize.curve_fit) is "
        "made to the maximum over all values of the iterations, for `Nθ` up to N_MAX "
        "(Fig. 4).\n"
    )

    add("## The paper beside trackloop\n")
    add("| quantity | variation | paper (simulation) | trackloop |")
    add("|---|---|---|---|")
    for var in VARIATIONS:
        m = M[var]
        p = (
            PAPER_SIMULATION[var]
            if cfg.preset == "simulation"
            else {
                "nmax": PAPER_EXPERIMENT_NMAX + " (experiment)",
                "iters": PAPER_EXPERIMENT_ITERS,
                "dependence": "none",
            }
        )
        at = m.iterations_at_nmax
        add(f"| N_MAX | {var} | {p['nmax']} | {_fmt(m.nmax_deg, 'g', '°')} |")
        add(
            f"| iterations at N_MAX (median / max) | {var} | {p['iters']} | "
            f"{_fmt(_median(at), 'g')} / {int(at.max()) if at.size else '—'} |"
        )
        dep = (
            f"r = {m.pearson_r:.3f}, p = {m.pearson_p:.2g}"
            if m.pearson_r is not None
            else f"undefined: {m.reasons.get('pearson', '')}"
        )
        add(f"| iterations vs variation at N_MAX | {var} | {p['dependence']} | {dep} |")
        f = m.exp_fit
        fit = (
            f"{f.a:.3g}·exp({f.b:.3g}·Nθ) + {f.c:.3g}, R² = {f.r2:.3f}"
            if f.a is not None
            else f"undefined: {f.reason}"
        )
        add(f"| exponential fit of max iterations | {var} | grows exponentially | {fit} |")
    lit_med, lit_max = iterations_at(cfg, LITERATURE_ERROR_DEG)
    add(
        f"| iterations at the literature error 0.03 rad = {LITERATURE_ERROR_DEG:.2f}° | all | "
        f"≈ 10 (experiment) | median {lit_med}, max {lit_max} |"
    )
    add("")
    add(
        "At the literature's calibration error the noise-free model needs "
        f"{lit_max} moves at most (the contraction factor is 2 sin(0.86°) = 0.03 per move); the "
        "paper's ≈ 10 comes from its experiments, where tracker noise near the 0.05° threshold "
        "and the robot's own errors add moves (the lab preset of the digital twin models "
        "them)."
    )
    add("")
    nmax_by = {v: M[v].nmax_by_value for v in VARIATIONS}
    dep_nmax = ", ".join(
        f"{v}: {min((x for x in d.values() if x is not None), default=float('nan')):g}–"
        f"{max((x for x in d.values() if x is not None), default=float('nan')):g}°"
        for v, d in nmax_by.items()
    )
    add(f"Range of `nmax(v)` over the values of each variation: {dep_nmax}.\n")

    R0_nom = np.linalg.solve(nominal_pose(cfg.b0_nominal), nominal_pose(cfg.t_nominal))
    t_perp = _perp_norm(R0_nom[:3, 3], np.asarray(cfg.n_axis))
    pred = predicted_nmax_deg(t_perp, cfg.rule.tol_mm, cfg.rule.max_iterations)
    add("## Why the numbers are what they are\n")
    add(
        "The recursion has a closed form that explains every figure (tests in "
        "`tests/studies/test_recursion.py`):\n"
    )
    add(
        "- The residual obeys `R_{j+1} = N⁻¹·R_j⁻¹·N·R_j`, a group commutator: it depends on "
        "`B0` and `T` only through `R_0 = B0⁻¹T`."
    )
    add(
        "- Anything that commutes with `N` (a rotation about `N`'s axis, a translation along "
        "it, any screw about that axis through the tool origin) is corrected in one move; "
        "eq. 7 (pure translations) is the special case `N` = translation."
    )
    add(
        "- The translation part shrinks per move by at most `2·sin(Nθ/2)` "
        "(`|t_{j+1}| = |(R_N − I)·t_j|`), and a pure-translation residual shrinks by exactly "
        "that factor for the part perpendicular to the axis. So the loop converges for every "
        "start if `Nθ < 60°` given enough moves (the discussion's 'up to 60°'), and never for "
        "`Nθ ≥ 60°`."
    )
    add(
        "- With a 100-move cap, N_MAX is where `(2 sin(N/2))^100·|t_⊥| = 0.8 mm`: it depends on "
        "the size of the initial residual, not on whether it came from `B0` or `T`. For our "
        f"nominal offset (|t_⊥| = {t_perp:.1f} mm) this predicts N_MAX = {pred:.2f}°; the grid "
        f"gives {_fmt(M['B0_theta'].nmax_deg, 'g', '°')} for `B0θ` and `Tθ`. Iterations grow like "
        "`ln(|t_⊥|/tol) / −ln(2 sin(Nθ/2))`, which diverges at 60°: an exponential in `Nθ` "
        "fits it well over 0–N_MAX but is not the law.\n"
    )
    add(
        "Rotations about the trisectrix (`B0θ`, `Tθ`) commute with `N`, so with right-multiplied "
        "perturbations they change the residual's rotation but not its difficulty: iterations at "
        "N_MAX are identical for every `B0θ` and `Tθ` value (the Pearson correlation is "
        "undefined, zero variance) — the paper's 'independent of B0 and T', exactly. "
        "`B0d` and `Td` change `|t_⊥|` and so do change iterations (strong correlation for "
        "`B0d`, whose offset adds to the nominal one).\n"
    )
    add(
        "**The numerical trap is the most likely reason the paper's values are lower.** Run "
        "without keeping poses rigid (a general `inv()` and no re-orthonormalisation, as a "
        "straightforward MATLAB script does), the same grid gives the values of the "
        "'naive arithmetic: general inverse' row below — within about a degree of the "
        "paper's 55° / 54.25° and its ≈ 65 iterations. Near N_MAX the orthogonality error of "
        "the rotation grows by a constant factor per move; once it reaches the threshold scale "
        "the loop stops converging (or the matrix stops being a rotation at all, which "
        "counts as diverged).\n"
    )

    add("## Choices the paper leaves open, and what the alternatives give\n")
    add(
        f"- Nominal poses: `B0_nom` = rotvec {cfg.b0_nominal.rotvec_deg}°, translation "
        f"{cfg.b0_nominal.translation_mm} mm; `T_nom` = rotvec {cfg.t_nominal.rotvec_deg}°, "
        f"translation {cfg.t_nominal.translation_mm} mm"
        + (
            ": the target 100 mm ahead of the start along the tool axis, a keyhole approach"
            if cfg.t_nominal == PoseSpec(translation_mm=(0.0, 0.0, 100.0))
            and cfg.b0_nominal == PoseSpec()
            else " (set by the configuration file)"
        )
        + ". With `T_nom = B0_nom` every `θ` variation is a "
        "rotation about `N`'s own axis and converges in one move, which the paper's Fig. 3 "
        "rules out; so the paper's nominal start and target differed."
    )
    add(
        f"- Perturbations multiply on the **{cfg.side}** (`B0 = B0_nom·P`: rotate about the "
        "pose's own origin, translate along its own axes)."
    )
    add(
        f"- Gain {cfg.gain:g}; thresholds strict (`<`); divergence factor "
        f"{cfg.rule.divergence_factor:g} (never fires in this grid: the translation residual "
        "cannot grow for `Nθ ≤ 60°`).\n"
    )
    add("Each cell is N_MAX / median iterations at N_MAX, over the whole grid:\n")
    add("| run | " + " | ".join(VARIATIONS) + " |")
    add("|---|" + "---|" * len(VARIATIONS))
    add(_alt_row("**trackloop default**", "as above", M))
    for a in alts:
        add(_alt_row(a.label, a.why, a.study.metrics))
    add("")
    add(
        "Left and right multiplication give the same numbers while `B0_nom = I` and `T_nom` has "
        "no rotation: a rotation about `u` preserves the perpendicular part of any translation, "
        "and for `d` variations both sides give `t_nom + d·v`. The side matters once the nominal "
        "poses are rotated (the 'rotation offset' rows).\n"
    )
    td = [("trackloop default", study)] + [(a.label, a.study) for a in alts]
    cells = []
    for label, st in td:
        x = largest_converging_value(st, "T_d", PAPER_TD_CHECK_DEG)
        cells.append(f"{label}: " + ("fails already at Td = 0" if x is None else f"{x:g} mm"))
    f_td = 2 * math.sin(math.radians(PAPER_TD_CHECK_DEG) / 2)
    td_pred = 0.8 / f_td**100 / _perp_norm(np.asarray(cfg.t_dir), np.asarray(cfg.n_axis))
    add(
        f"The paper's 'for Td > 40 mm no convergence within 100' at Nθ = {PAPER_TD_CHECK_DEG:g}°: "
        "the largest `Td` up to which every value converges at that `Nθ` is: "
        + "; ".join(cells)
        + ". With no nominal offset the contraction law predicts "
        f"{td_pred:.1f} mm, "
        "which suggests that the paper's `Td` sweep started from a target equal to the start "
        "pose.\n"
    )
    if cfg.preset != "simulation":
        add(
            f"The paper's experimental N_MAX was {PAPER_EXPERIMENT_NMAX} with "
            f"{PAPER_EXPERIMENT_ITERS} iterations on a real robot and tracker; this preset runs "
            "the noise-free model at the experiment's steps (10° in Nθ): the largest "
            "grid value below 60° is 50°, so N_MAX = 50° here is set by the grid's step.\n"
        )
    if agreements:
        lines.extend(_prediction_section(agreements))
    add("## Files\n")
    add(
        "- `summary.json`: the metrics above (null where undefined, with the reason under "
        "`reasons`), the configuration, seed and version."
    )
    add(
        "- `trials.parquet`: one row per trial: variation, value, unit, n_theta_deg, converged, "
        "iterations, final_mm, final_deg, stop_reason."
    )
    add(
        "- `fig3.png`, `fig4.png`: the paper's two figures redrawn from these trials (Fig. 4 "
        "with the closed-form prediction, dashed)."
    )
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _perp_norm(t: np.ndarray, axis: np.ndarray) -> float:
    u = axis / np.linalg.norm(axis)
    return float(np.linalg.norm(t - u * float(t @ u)))


def write_all(
    study: StudyResult,
    out: Path,
    started: float,
    clock: Callable[[], float],
    with_alternatives: bool = True,
) -> dict[str, Any]:
    """Write every report file; the folder ``out`` is replaced as a set
    (:func:`trackloop.atomic.replace_dir`). Return the summary written."""
    alts = alternatives(study.config) if with_alternatives else []
    agreements = prediction_agreements(study, alts)
    with replace_dir(out) as tmp:
        write_parquet(study, tmp / "trials.parquet")
        plot_fig3(study, tmp / "fig3.png")
        plot_fig4(study, tmp / "fig4.png", agreements[0][1])
        write_report_md(study, alts, clock() - started, tmp / "report.md", agreements)
        summary = summary_dict(study, clock() - started, agreements)
        with atomic_path(tmp / "summary.json") as path:
            path.write_text(json.dumps(summary, indent=2, allow_nan=False), encoding="utf-8")
        from trackloop.studies.html import reproduce_html

        reproduce_html(tmp)  # last: the page is built from the files above
    return summary
