"""Robustness metrics of a sweep (paper, Methods, "metric of robustness").

``N_MAX`` is not defined precisely in the paper ("the maximum angular component of N which
allows convergence"). We define, per variation value ``v``::

    nmax(v) = the largest grid N_theta such that every N_theta <= it converges

and ``N_MAX`` of a variation as the minimum of ``nmax(v)`` over its values: the largest
calibration error under which the loop converges for every tested pose. The report also gives the
looser reading (largest converging ``N_theta`` regardless of gaps) where the two differ.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import optimize, stats

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ExpFit:
    """``iterations ~ a exp(b N_theta_deg) + c`` and its coefficient of determination."""

    a: float | None
    b: float | None
    c: float | None
    r2: float | None
    reason: str = ""


@dataclass(frozen=True, slots=True)
class VariationMetrics:
    """Metrics of one variation (B0_theta, B0_d, T_theta or T_d) swept against N_theta."""

    values: Array
    n_theta_deg: Array
    converged: NDArray[np.bool_]  # (values, n_theta)
    iterations: NDArray[np.int32]  # (values, n_theta)
    nmax_by_value: dict[float, float | None]
    nmax_deg: float | None
    nmax_loose_deg: float | None
    iterations_at_nmax: Array  # per value, at N_theta = nmax_deg
    pearson_r: float | None
    pearson_p: float | None
    max_iterations_curve: Array  # max over values, per N_theta (nan where not all converge)
    exp_fit: ExpFit
    reasons: dict[str, str] = field(default_factory=dict)


def nmax_per_value(n_theta_deg: Array, converged: NDArray[np.bool_]) -> list[float | None]:
    """For each row of ``converged`` (values x N_theta, N_theta ascending): the largest N_theta
    such that every N_theta up to it converges; ``None`` if the first one already fails."""
    out: list[float | None] = []
    for row in converged:
        fails = np.flatnonzero(~row)
        k = row.size if fails.size == 0 else int(fails[0])
        out.append(None if k == 0 else float(n_theta_deg[k - 1]))
    return out


def fit_exponential(x: Array, y: Array) -> ExpFit:
    """Least-squares fit of ``y = a exp(b x) + c`` (scipy.optimize.curve_fit), with R^2.

    Starts from a log-linear fit of ``y - min(y) + 1``; returns ``None`` fields and a reason when
    there are too few points or the fit fails.
    """
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = np.asarray(x)[ok], np.asarray(y, dtype=np.float64)[ok]
    if x.size < 4:
        return ExpFit(None, None, None, None, f"too few converged points to fit ({x.size} < 4)")
    if np.ptp(y) == 0:
        return ExpFit(None, None, None, None, "iterations are constant: no exponential to fit")
    lin = np.polyfit(x, np.log(y - y.min() + 1.0), 1)
    p0 = (math.exp(lin[1]), lin[0], y.min() - 1.0)

    def model(xx: Array, a: float, b: float, c: float) -> Array:
        return np.asarray(a * np.exp(b * xx) + c)

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optimize.OptimizeWarning)
            popt, _ = optimize.curve_fit(model, x, y, p0=p0, maxfev=20000)
    except (RuntimeError, ValueError) as exc:
        return ExpFit(None, None, None, None, f"fit did not converge: {exc}")
    resid = y - model(x, *popt)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / ss_tot
    return ExpFit(float(popt[0]), float(popt[1]), float(popt[2]), r2)


def variation_metrics(
    values: Array, n_theta_deg: Array, converged: NDArray[np.bool_], iterations: NDArray[np.int32]
) -> VariationMetrics:
    """All metrics of one variation from its ``(values, N_theta)`` result tables."""
    reasons: dict[str, str] = {}
    per_value = nmax_per_value(n_theta_deg, converged)
    by_value = {float(v): m for v, m in zip(values, per_value, strict=True)}
    if any(m is None for m in per_value):
        nmax: float | None = None
        reasons["nmax_deg"] = "some variation value does not converge even at the smallest N_theta"
    else:
        nmax = float(min(m for m in per_value if m is not None))
    any_conv = converged.any(axis=0)
    nmax_loose = float(n_theta_deg[np.flatnonzero(any_conv)[-1]]) if any_conv.any() else None

    all_conv = converged.all(axis=0)
    curve = np.where(all_conv, iterations.max(axis=0), np.nan).astype(np.float64)

    r: float | None = None
    p: float | None = None
    if nmax is None:
        at_nmax = np.zeros(0)
        reasons["pearson"] = "N_MAX undefined"
        fit = ExpFit(None, None, None, None, "N_MAX undefined")
    else:
        j = int(np.flatnonzero(n_theta_deg == nmax)[0])
        at_nmax = iterations[:, j].astype(np.float64)
        if values.size < 3:
            reasons["pearson"] = f"only {values.size} variation values"
        elif np.ptp(at_nmax) == 0:
            reasons["pearson"] = (
                f"iterations at N_MAX are the same ({int(at_nmax[0])}) for every value: "
                "the correlation is undefined (zero variance)"
            )
        else:
            res = stats.pearsonr(values, at_nmax)
            r, p = float(res.statistic), float(res.pvalue)
        upto = n_theta_deg <= nmax
        fit = fit_exponential(n_theta_deg[upto], curve[upto])
    if fit.reason:
        reasons["exp_fit"] = fit.reason
    return VariationMetrics(
        values=values,
        n_theta_deg=n_theta_deg,
        converged=converged,
        iterations=iterations,
        nmax_by_value=by_value,
        nmax_deg=nmax,
        nmax_loose_deg=nmax_loose,
        iterations_at_nmax=at_nmax,
        pearson_r=r,
        pearson_p=p,
        max_iterations_curve=curve,
        exp_fit=fit,
        reasons=reasons,
    )
