"""Report of the ``lab`` preset: the same files as the simulation preset, with medians and
quartiles over repetitions, beside the paper's experimental values."""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from trackloop import __version__
from trackloop.atomic import atomic_path, replace_dir
from trackloop.studies.config import UNITS, VARIATIONS, Variation
from trackloop.studies.lab import CalibrationMode, LabConfig, LabResult, run_lab
from trackloop.studies.report import LABELS, legend, write_trials_parquet
from trackloop.targeting.stopping import Decision

#: The paper's experimental values (Results; Methods for the technical accuracy).
PAPER_LAB = {
    "nmax_deg": 50.0,
    "iterations": "≈ 40, independent of B0 and T",
    "accuracy_mm": (0.91, 1.18, 1.44),  # quartile 1, median, quartile 3 over 15 trials
    "accuracy_deg": (0.93, 0.95, 0.98),
}


def _q(a: Any) -> tuple[float, float, float] | None:
    x = np.asarray([v for v in a if v is not None and np.isfinite(v)], dtype=np.float64)
    if x.size == 0:
        return None
    q1, med, q3 = np.percentile(x, [25, 50, 75])
    return float(q1), float(med), float(q3)


def _fq(t: tuple[float, float, float] | None, spec: str = ".3g", unit: str = "") -> str:
    if t is None:
        return "—"
    return f"{t[1]:{spec}}{unit} ({t[0]:{spec}}–{t[2]:{spec}})"


def lab_metadata(cfg: LabConfig) -> dict[str, Any]:
    return {
        "trackloop_version": __version__,
        "preset": "lab",
        "seed": cfg.seed,
        "config": cfg.to_dict(),
    }


def _per_variation(res: LabResult, var: Variation) -> dict[str, Any]:
    reps = [m[var] for m in res.per_rep]
    nmax = [m.nmax_deg for m in reps]
    at_med = [float(np.median(m.iterations_at_nmax)) for m in reps if m.iterations_at_nmax.size]
    at_max = [int(m.iterations_at_nmax.max()) for m in reps if m.iterations_at_nmax.size]
    r = [m.pearson_r for m in reps if m.pearson_r is not None]
    p = [m.pearson_p for m in reps if m.pearson_p is not None]
    values = reps[0].values
    by_value = {f"{v:g}": _q([m.nmax_by_value[float(v)] for m in reps]) for v in values}
    fits = [m.exp_fit for m in reps if m.exp_fit.a is not None]
    nq = _q([x for x in nmax if x is not None])
    reasons: dict[str, str] = {}
    if not r:
        reasons["pearson"] = next(
            (m.reasons.get("pearson", "") for m in reps if "pearson" in m.reasons), "undefined"
        )
    if not fits:
        reasons["exp_fit"] = next((m.exp_fit.reason for m in reps), "undefined")

    def med(xs: list[float]) -> float | None:
        return float(np.median(xs)) if xs else None

    return {
        "nmax_deg": None if nq is None else nq[1],
        "nmax_deg_by_value": {k: (None if v is None else v[1]) for k, v in by_value.items()},
        "iterations_at_nmax": {
            "median": med(at_med),
            "max": int(np.median(at_max)) if at_max else None,
        },
        "pearson": {"r": med(r), "p": med(p)},
        "exp_fit": {
            "a": med([f.a for f in fits if f.a is not None]),
            "b": med([f.b for f in fits if f.b is not None]),
            "c": med([f.c for f in fits if f.c is not None]),
            "r2": med([f.r2 for f in fits if f.r2 is not None]),
        },
        "unit": UNITS[var],
        "over_repetitions": {
            "nmax_deg_quartiles": nq,
            "nmax_deg_by_value_quartiles": by_value,
            "iterations_at_nmax_median_quartiles": _q(at_med),
            "pearson_r_quartiles": _q(r),
            "repetitions_with_nmax": int(sum(x is not None for x in nmax)),
        },
        "reasons": reasons,
    }


def lab_summary(
    res: LabResult, elapsed_s: float, frames_effect: dict[str, Any], other_mode: dict[str, Any]
) -> dict[str, Any]:
    cfg = res.config
    r = res.result
    conv = r.converged
    acc_mm = [a.median_mm for a in res.accuracy]
    acc_deg = [a.median_deg for a in res.accuracy]
    return {
        "preset": "lab",
        "trials": int(r.stop.size),
        "elapsed_s": float(elapsed_s),
        "engine_s": float(res.engine_s),
        "version": __version__,
        "seed": cfg.seed,
        "repetitions": cfg.repetitions,
        "frames": cfg.frames,
        "calibration": cfg.calibration,
        "variations": {v: _per_variation(res, v) for v in VARIATIONS},
        "technical_accuracy": {
            "median_mm_quartiles": _q(acc_mm),
            "median_deg_quartiles": _q(acc_deg),
            "paper_mm": PAPER_LAB["accuracy_mm"],
            "paper_deg": PAPER_LAB["accuracy_deg"],
        },
        "final_accuracy_converged": {
            "true_mm_quartiles": _q(r.true_mm[conv]),
            "true_deg_quartiles": _q(r.true_deg[conv]),
            "measured_mm_quartiles": _q(r.final_mm[conv]),
            "measured_deg_quartiles": _q(r.final_deg[conv]),
        },
        "stop_reasons": {
            lab: int(np.count_nonzero(r.stop == code))
            for code, lab in ((d.value, d.label) for d in Decision if d is not Decision.MOVE)
        },
        "calibration_error": {
            "mm_quartiles": _q([e[0] for e in res.calibration_errors]),
            "deg_quartiles": _q([e[1] for e in res.calibration_errors]),
        },
        "frames_effect": frames_effect,
        "no_measurement_by_variation": _lost_by_variation(res),
        "t_theta_nmax_in_view_deg": _nmax_in_view(res, "T_theta"),
        "other_calibration_mode": other_mode,
        "config": cfg.to_dict(),
    }


def _lost_by_variation(res: LabResult) -> dict[str, int]:
    g, r, R = res.grid, res.result, res.config.repetitions
    var = np.tile(g.variation, R)
    lost = r.stop == Decision.NO_MEASUREMENT
    return {v: int(np.count_nonzero(lost & (var == k))) for k, v in enumerate(VARIATIONS)}


def _nmax_in_view(res: LabResult, variation: Variation) -> float | None:
    """Median over repetitions of N_MAX over the values of ``variation`` none of whose trials
    lost the markers (in any repetition)."""
    g, r, R = res.grid, res.result, res.config.repetitions
    k = VARIATIONS.index(variation)
    rows = np.flatnonzero(g.variation == k)
    lost = (r.stop.reshape(R, g.n)[:, rows] == Decision.NO_MEASUREMENT).any(axis=0)
    n_vals = res.per_rep[0][variation].n_theta_deg.size
    lost_value = lost.reshape(-1, n_vals).any(axis=1)
    ok_values = [
        float(v)
        for v, bad in zip(res.per_rep[0][variation].values, lost_value, strict=True)
        if not bad
    ]
    out = []
    for m in res.per_rep:
        vals = [m[variation].nmax_by_value[v] for v in ok_values]
        if vals and all(x is not None for x in vals):
            out.append(min(x for x in vals if x is not None))
    return float(np.median(out)) if out else None


def _loop_stats(res: LabResult, n_theta_max: float = 50.0) -> dict[str, Any]:
    g, r, R = res.grid, res.result, res.config.repetitions
    sel = np.tile(g.n_theta_deg <= n_theta_max, R)
    conv = r.converged & sel
    return {
        "converged_fraction": float(conv.sum() / max(1, sel.sum())),
        "iterations_quartiles": _q(r.iterations[conv]),
        "true_mm_quartiles": _q(r.true_mm[conv]),
        "true_deg_quartiles": _q(r.true_deg[conv]),
        "nmax_deg_quartiles": _q(
            [m["B0_d"].nmax_deg for m in res.per_rep if m["B0_d"].nmax_deg is not None]
        ),
    }


def plot_lab_figures(res: LabResult, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meta = {
        "Software": f"trackloop {__version__}",
        "Description": json.dumps(lab_metadata(res.config)),
    }
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True)
    for ax, var in zip(axes.flat, VARIATIONS, strict=True):
        reps = [m[var] for m in res.per_rep]
        nmax = min((m.nmax_deg for m in reps if m.nmax_deg is not None), default=None)
        if nmax is not None:
            j = int(np.flatnonzero(reps[0].n_theta_deg == nmax)[0])
            it = np.stack([m.iterations[:, j] for m in reps]).astype(float)
            q1, med, q3 = np.percentile(it, [25, 50, 75], axis=0)
            ax.fill_between(reps[0].values, q1, q3, alpha=0.3, label="quartiles over repetitions")
            ax.plot(reps[0].values, med, "o-", ms=3, label=f"median, Nθ = {nmax:g}°")
        ax.axhline(40, color="k", ls="--", lw=1, label="paper (experiment): ≈ 40")
        ax.set_xlabel(LABELS[var])
        ax.set_ylabel("iterations to converge")
        ax.set_ylim(0, 105)
        ax.grid(alpha=0.3)
        legend(ax, fontsize=9, loc="upper left")
    fig.suptitle(
        f"Lab twin: iterations at N_MAX ({res.config.repetitions} repetitions, "
        f"{res.config.frames} frames per measurement)"
    )
    with atomic_path(out / "fig3.png") as tmp:
        fig.savefig(tmp, dpi=100, format="png", metadata=meta)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 6), constrained_layout=True)
    for var in VARIATIONS:
        reps = [m[var] for m in res.per_rep]
        curves = np.stack([m.max_iterations_curve for m in reps])
        with warnings.catch_warnings():  # all-NaN columns: N_theta where no value converges
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(np.where(np.isnan(curves), np.nan, curves), axis=0)
            q1 = np.nanpercentile(curves, 25, axis=0)
            q3 = np.nanpercentile(curves, 75, axis=0)
        x = reps[0].n_theta_deg
        ax.errorbar(
            x,
            med,
            yerr=[med - q1, q3 - med],
            fmt="o-",
            capsize=3,
            ms=4,
            label=f"{LABELS[var].split()[0]}: median (quartiles) of max iterations",
        )
    ax.set_xlabel("calibration error Nθ (deg)")
    ax.set_ylabel("maximum number of iterations")
    ax.set_title("Lab twin: maximum iterations against Nθ (all B0 and T values)")
    ax.grid(alpha=0.3)
    legend(ax, fontsize=8, loc="upper left")
    with atomic_path(out / "fig4.png") as tmp:
        fig.savefig(tmp, dpi=100, format="png", metadata=meta)
    plt.close(fig)


def write_lab_report(res: LabResult, summary: dict[str, Any], out: Path) -> None:
    cfg = res.config
    L: list[str] = []
    add = L.append
    add("# trackloop lab preset: the paper's experiment through the digital twin\n")
    add(
        f"trackloop {__version__}; seed {cfg.seed}; {cfg.repetitions} repetitions × "
        f"{res.grid.n} grid trials = {summary['trials']:,} trials; {cfg.frames} tracker frames "
        f"averaged per measurement; calibration `{cfg.calibration}`; engine "
        f"{res.engine_s:.1f} s, whole run {summary['elapsed_s']:.1f} s. The configuration is in "
        "`summary.json` (`config`) and in the metadata of every file.\n"
    )
    add("## The set-up\n")
    lay = cfg.layout
    add(
        f"- Robot: KUKA {lay.robot} with a {lay.tool_length_mm:g} mm straight tool; the "
        f"controller uses the nominal model, the arm moves with a true model drawn per "
        f"repetition from the `{cfg.errors}` error preset (joint offsets, link errors, "
        "repeatability noise at each arrival)."
    )
    add(
        f"- Tracker: `{lay.tracker}`, per-marker noise, measurement volume and marker view "
        f"angle; DRFs `{lay.tool_drf}` on the tool and `{lay.base_drf}` on the base; poses "
        "from the noisy markers by rigid registration."
    )
    add(
        "- The loop is the same `TargetingLoop` law (eqs. 2-6); the grid is Table 2 at the "
        "experiment steps, perturbations on the right as in the simulation preset, around the "
        "home pose and a target 100 mm ahead of it along the tool axis.\n"
    )
    add("## The paper beside the twin (medians, quartiles over repetitions in brackets)\n")
    add("| quantity | paper (experiment) | twin |")
    add("|---|---|---|")
    for var in VARIATIONS:
        v = summary["variations"][var]
        o = v["over_repetitions"]
        add(f"| N_MAX, {var} | 50° | {_fq(o['nmax_deg_quartiles'], 'g', '°')} |")
        add(
            f"| iterations at N_MAX, {var} | {PAPER_LAB['iterations']} | "
            f"{_fq(o['iterations_at_nmax_median_quartiles'], 'g')} |"
        )
        r = v["pearson"]["r"]
        add(
            f"| Pearson r, iterations vs {var} at N_MAX | none | "
            + (f"{r:.2f}" if r is not None else f"undefined: {v['reasons'].get('pearson', '')}")
            + " |"
        )
    ta = summary["technical_accuracy"]
    add(
        f"| open-loop technical accuracy (mm) | 1.18 (0.91–1.44) | "
        f"{_fq(ta['median_mm_quartiles'])} |"
    )
    add(
        f"| open-loop technical accuracy (deg) | 0.95 (0.93–0.98) | "
        f"{_fq(ta['median_deg_quartiles'])} |"
    )
    fa = summary["final_accuracy_converged"]
    add(
        f"| true final error after convergence (mm) | below 0.8 (threshold) | "
        f"{_fq(fa['true_mm_quartiles'])} |"
    )
    add(
        f"| true final error after convergence (deg) | below 0.05 (threshold) | "
        f"{_fq(fa['true_deg_quartiles'])} |"
    )
    add("")
    add(
        "The technical accuracy is the median of the 15-trial open-loop procedure "
        "(`trackloop.models.robot_twin.measure_open_loop_accuracy`), one per repetition; the "
        "quartiles are over repetitions. Stop reasons over all trials: "
        + ", ".join(f"{k} {v}" for k, v in summary["stop_reasons"].items())
        + ".\n"
    )
    add("## Why it differs from the paper\n")
    add(
        "- N_MAX on the experiment grid can only be a multiple of 10°; at 60° the loop cannot "
        "converge (contraction factor 2 sin 30° = 1, see the simulation report), so 50° is the "
        "largest value possible and the paper's 50° is what the twin reproduces."
    )
    add(
        "- Iterations at 50°: the twin needs fewer than the paper's ≈ 40 when the initial "
        "residual is small; the count grows with the initial residual as `ln(|t_⊥|/tol) / "
        "−ln(2 sin(Nθ/2))`, and the paper does not give its start-to-target distance. Robot "
        "errors change the executed move but not the contraction of the loop, which measures "
        "and corrects with the tracker only."
    )
    lost = summary.get("no_measurement_by_variation", {})
    add(
        "- Line of sight. `no_measurement` trials (by variation: "
        + ", ".join(f"{k} {v}" for k, v in lost.items())
        + ") are poses where a marker faces away from the camera by more than the tracker's "
        "view angle. With a large calibration error the first corrections swing the tool's "
        "orientation by up to about `Nθ` on top of the target's own rotation, so targets "
        "rotated by 36° or more leave the view during the transient once `Nθ` ≥ 30–40°: "
        "`N_MAX` for `Tθ` is then set by the line of sight, not by convergence (the paper saw "
        "the markers leave the view only for `Tθ` > 60°; its DRF mounting and camera placement "
        "are not given). Counting only the `Tθ` values whose trials all stayed in view, "
        f"`N_MAX` is {summary.get('t_theta_nmax_in_view_deg', '—')}°.\n"
    )
    add("## Noise and the 0.05° threshold\n")
    add(
        "One frame does not resolve 0.05°: the rotation noise of a single measurement is about "
        "three times the threshold. We average frames (the Certus runs at up to 4600 Hz); "
        "the table compares frame counts on the same grid "
        f"({summary['frames_effect'].get('repetitions', '?')} repetitions, Nθ ≤ 50°):\n"
    )
    add("| frames | converged | iterations | true final mm | true final deg |")
    add("|---|---|---|---|---|")
    for k, s in summary["frames_effect"].get("by_frames", {}).items():
        add(
            f"| {k} | {s['converged_fraction']:.1%} | {_fq(s['iterations_quartiles'], 'g')} | "
            f"{_fq(s['true_mm_quartiles'])} | {_fq(s['true_deg_quartiles'])} |"
        )
    add(
        "\nWith one frame the loop keeps moving until the noise happens to fall under the "
        "threshold (many more moves, many trials capped at 100); averaging brings the noise "
        "under the threshold and the iteration count down to what the noise-free model "
        "predicts. The stop rule itself stays the paper's. The true final error is set by "
        "where the loop stops: a loop that noise makes iterate longer ends closer to the "
        "target in translation (it keeps correcting below 0.8 mm while waiting for the "
        "rotation to pass), one that resolves the threshold stops as soon as both are under "
        "it, at up to 0.8 mm. The default (100 frames, 0.02 s at 4600 Hz) is the one whose "
        "stop decision is reliable: its true rotation error is below 0.05° in most trials.\n"
    )
    add("## Calibration: injected N against a simulated calibration\n")
    ce = summary["calibration_error"]
    om = summary["other_calibration_mode"]
    add(
        f"Main run: `{cfg.calibration}`. Error of `X*` against the true `X` in the main run: "
        f"{_fq(ce['mm_quartiles'])} mm, {_fq(ce['deg_quartiles'])}°."
    )
    if om:
        add(
            f"The `{om['mode']}` mode over the same grid ({om['repetitions']} repetitions): "
            f"error of `X*` {_fq(om['calibration_mm_quartiles'])} mm, "
            f"{_fq(om['calibration_deg_quartiles'])}°; at Nθ = 0 "
            f"{om['converged_fraction_n0']:.1%} converged in "
            f"{_fq(om['iterations_n0_quartiles'], 'g')} moves; N_MAX (B0d) "
            f"{_fq(om['nmax_b0d_quartiles'], 'g', '°')}."
        )
    add("")
    add("## Files\n")
    add(
        "- `summary.json`: the metrics (medians; quartiles under `over_repetitions`), technical "
        "and final accuracy, stop reasons, frames effect, configuration, seed, version."
    )
    add(
        "- `trials.parquet`: one row per trial and repetition, with measured and true final errors."
    )
    add("- `fig3.png`, `fig4.png`: the paper's figures redrawn with quartile bands.")
    with atomic_path(out / "report.md") as tmp:
        tmp.write_text("\n".join(L) + "\n", encoding="utf-8")


def write_lab_parquet(res: LabResult, path: Path) -> None:
    write_trials_parquet(res.trials_frame(), lab_metadata(res.config), path)


def run_and_write_lab(
    cfg: LabConfig,
    out: Path,
    started: float,
    clock: Callable[[], float],
    progress: Callable[[int, int], None] | None = None,
    extras: bool = True,
) -> dict[str, Any]:
    """Run the lab preset, the frames comparison and the other calibration mode; write all."""
    res = run_lab(cfg, progress)
    frames_effect: dict[str, Any] = {}
    other: dict[str, Any] = {}
    if extras:
        n_rep = min(cfg.repetitions, 5)
        small = replace(cfg, repetitions=n_rep)
        by_frames = {}
        for k in sorted({1, 10, cfg.frames}):
            by_frames[str(k)] = _loop_stats(run_lab(replace(small, frames=k)))
        frames_effect = {"repetitions": n_rep, "by_frames": by_frames}
        mode: CalibrationMode = "simulated" if cfg.calibration == "injected" else "injected"
        alt = run_lab(replace(small, calibration=mode))
        g, r = alt.grid, alt.result
        n0 = np.tile(g.n_theta_deg == 0.0, n_rep)
        conv0 = r.converged & n0
        other = {
            "mode": mode,
            "repetitions": n_rep,
            "calibration_mm_quartiles": _q([e[0] for e in alt.calibration_errors]),
            "calibration_deg_quartiles": _q([e[1] for e in alt.calibration_errors]),
            "converged_fraction_n0": float(conv0.sum() / max(1, n0.sum())),
            "iterations_n0_quartiles": _q(r.iterations[conv0]),
            "nmax_b0d_quartiles": _q(
                [m["B0_d"].nmax_deg for m in alt.per_rep if m["B0_d"].nmax_deg is not None]
            ),
        }
    with replace_dir(out) as folder:  # the folder is replaced as a set
        write_lab_parquet(res, folder / "trials.parquet")
        plot_lab_figures(res, folder)
        summary = lab_summary(res, clock() - started, frames_effect, other)
        write_lab_report(res, summary, folder)
        summary["elapsed_s"] = float(clock() - started)
        with atomic_path(folder / "summary.json") as tmp:
            tmp.write_text(
                json.dumps(summary, indent=2, allow_nan=False, default=_json_default),
                encoding="utf-8",
            )
    return summary


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
