"""Stop rules of the loop: thresholds, iteration cap, divergence, and the decision codes."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trackloop.errors import InputError


class Decision(IntEnum):
    """What the loop decides after a measurement. Values are stable (stored in trial files)."""

    MOVE = 0
    CONVERGED = 1
    DIVERGED = 2
    MAX_ITERATIONS = 3
    NO_MEASUREMENT = 4
    UNREACHABLE = 5

    @property
    def label(self) -> str:
        return self.name.lower()


@dataclass(frozen=True, slots=True)
class StopRule:
    """When the loop stops.

    Parameters
    ----------
    tol_mm, tol_deg
        Thresholds on the residual ``R_j``: the loop has converged when its translation is below
        ``tol_mm`` **and** its rotation angle below ``tol_deg`` (paper: 0.8 mm, 0.05 deg).
    max_iterations
        Most moves commanded (paper: 100). The residual after the last move is still checked.
    divergence_factor
        Stop as diverged when the residual translation exceeds this many times the larger of
        the initial residual and ``tol_mm``, or becomes non-finite. With ``N`` a rotation of at
        most 60 deg the translation residual can never grow (|t_{j+1}| = 2 sin(N/2) |t_j,perp|),
        so inside the paper's grid this rule never fires; on a robot it stops a runaway loop.
    """

    tol_mm: float = 0.8
    tol_deg: float = 0.05
    max_iterations: int = 100
    divergence_factor: float = 10.0

    def __post_init__(self) -> None:
        for name in ("tol_mm", "tol_deg", "divergence_factor"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise InputError(f"{name}: expected a positive finite number, got {v!r}")
        if self.tol_deg >= 180.0:
            raise InputError(f"tol_deg: expected less than 180 degrees, got {self.tol_deg!r}")
        if self.divergence_factor <= 1.0:
            raise InputError(
                f"divergence_factor: expected a number above 1, got {self.divergence_factor!r}"
            )
        if (
            isinstance(self.max_iterations, bool)
            or not isinstance(self.max_iterations, int)
            or self.max_iterations < 0
        ):
            raise InputError(
                f"max_iterations: expected a whole number >= 0, got {self.max_iterations!r}"
            )

    @property
    def tol_rad(self) -> float:
        return math.radians(self.tol_deg)

    def decide(
        self, err_mm: ArrayLike, err_rad: ArrayLike, initial_mm: ArrayLike, moves: ArrayLike
    ) -> NDArray[np.int8]:
        """Decision codes (:class:`Decision`) for residuals measured after ``moves`` moves.

        Vectorised: the single-trial loop and the batched engine both call it. Order: converged,
        then diverged, then the iteration cap, else move.
        """
        e_mm = np.asarray(err_mm, dtype=np.float64)
        e_rad = np.asarray(err_rad, dtype=np.float64)
        finite = np.isfinite(e_mm) & np.isfinite(e_rad)
        conv = finite & (e_mm < self.tol_mm) & (e_rad < self.tol_rad)
        bound = self.divergence_factor * np.maximum(np.asarray(initial_mm), self.tol_mm)
        div = ~conv & (~finite | (e_mm > bound))
        cap = ~conv & ~div & (np.asarray(moves) >= self.max_iterations)
        out = np.full(np.broadcast_shapes(e_mm.shape, e_rad.shape), Decision.MOVE, dtype=np.int8)
        out[conv] = Decision.CONVERGED
        out[div] = Decision.DIVERGED
        out[cap] = Decision.MAX_ITERATIONS
        return out
