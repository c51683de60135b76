"""Stop rules of the loop: thresholds, iteration cap, divergence, and the decision codes."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trackloop.validate import number, whole

#: Documented cap on :attr:`StopRule.max_iterations` (the paper uses 100). Ten thousand moves
#: are hours of robot time, far beyond any clinical use; a larger value is a typo, and the
#: per-trial records and the study engines' work grow with it.
MAX_ITERATIONS = 10_000


class Decision(IntEnum):
    """What the loop decides after a measurement. Values are stable (stored in trial files)."""

    MOVE = 0
    CONVERGED = 1
    DIVERGED = 2
    MAX_ITERATIONS = 3
    NO_MEASUREMENT = 4
    UNREACHABLE = 5
    BAD_MEASUREMENT = 6  # the tracker returned something that is not a rigid 4x4 pose
    BAD_ROBOT_POSE = 7  # the robot reported something that is not a rigid 4x4 pose
    BAD_COMMAND = 8  # the command computed is not a rigid 4x4 pose (a bug): never sent
    SAFETY_STOP = 9  # the safety supervisor refused a command or stopped the session
    ROBOT_ERROR = 10  # the robot link failed (timeout, error status, dropped connection)
    # the motion checks (trackloop.targeting.motion): what the tracker saw of a move
    TRACKING_FROZEN = 11  # the tool pose did not change by a bit although the robot moved
    ROBOT_DID_NOT_FOLLOW = 12  # the robot reports a move the tool did not make, or stopped short
    TOOL_MOVED = 13  # the measured tool motion contradicts the commanded TCP motion
    UNCOMMANDED_MOTION = 14  # the robot moved while no command of ours was in flight
    MODEL_MISMATCH = 15  # most motions disagree with the commanded ones (scale, robot model)
    DRY_RUN = 16  # the first command was computed and checked, and not sent

    @property
    def label(self) -> str:
        return self.name.lower()


@dataclass(frozen=True, slots=True)
class StopRule:
    """When the loop stops.

    Every field accepts Python and numpy numbers (``np.float32(0.8)``, ``np.int64(5)``) and
    stores a plain ``float`` / ``int``; anything else (a string, ``None``, a ``bool``, a list)
    raises :class:`~trackloop.errors.InputError` naming the field.

    Parameters
    ----------
    tol_mm, tol_deg
        Thresholds on the residual ``R_j``: the loop has converged when its translation is below
        ``tol_mm`` **and** its rotation angle below ``tol_deg`` (paper: 0.8 mm, 0.05 deg).
    max_iterations
        Most moves commanded (paper: 100), at most :data:`MAX_ITERATIONS` (10,000). The
        residual after the last move is still checked.
    divergence_factor, divergence_lever_mm
        Stop as diverged when the residual's *size* exceeds ``divergence_factor`` times the
        larger of its initial size and the size of the thresholds, or becomes non-finite. The
        size counts the rotation at a lever: ``mm + divergence_lever_mm · rad`` (default
        100 mm, the length of a typical tool; 0: the translation alone), so the bound is
        ``divergence_factor · max(initial size, tol_mm + divergence_lever_mm · tol_rad)``.
        A move that trades a rotation for the translation its lever swings (the first move
        through a calibration that is far off) is therefore no divergence. With ``N`` a
        rotation of at most 60 deg neither the translation (|t_{j+1}| = 2 sin(N/2) |t_j,perp|)
        nor the rotation of the residual can grow, so inside the paper's grid this rule never
        fires; on a robot it stops a runaway loop.
    """

    tol_mm: float = 0.8
    tol_deg: float = 0.05
    max_iterations: int = 100
    divergence_factor: float = 10.0
    divergence_lever_mm: float = 100.0

    def __post_init__(self) -> None:
        # numpy scalars are valid numbers; stored as plain Python float / int
        fields = {
            "tol_mm": number(self.tol_mm, "tol_mm", positive=True),
            "tol_deg": number(self.tol_deg, "tol_deg", positive=True, below=180.0),
            "max_iterations": whole(
                self.max_iterations, "max_iterations", minimum=0, maximum=MAX_ITERATIONS
            ),
            "divergence_factor": number(self.divergence_factor, "divergence_factor", above=1.0),
            "divergence_lever_mm": number(
                self.divergence_lever_mm, "divergence_lever_mm", non_negative=True
            ),
        }
        for name, value in fields.items():
            object.__setattr__(self, name, value)  # frozen dataclass: set once, here

    @property
    def tol_rad(self) -> float:
        return math.radians(self.tol_deg)

    @property
    def tol_size(self) -> float:
        """The size of the thresholds, ``tol_mm + divergence_lever_mm · tol_rad`` (mm)."""
        return self.tol_mm + self.divergence_lever_mm * self.tol_rad

    def size(self, err_mm: ArrayLike, err_rad: ArrayLike) -> NDArray[np.float64]:
        """The size of residuals for the divergence test: ``mm + divergence_lever_mm · rad``."""
        return np.asarray(
            np.asarray(err_mm, dtype=np.float64)
            + self.divergence_lever_mm * np.asarray(err_rad, dtype=np.float64),
            dtype=np.float64,
        )

    def decide(
        self,
        err_mm: ArrayLike,
        err_rad: ArrayLike,
        initial_mm: ArrayLike,
        moves: ArrayLike,
        initial_rad: ArrayLike | None = None,
    ) -> NDArray[np.int8]:
        """Decision codes (:class:`Decision`) for residuals measured after ``moves`` moves.

        Vectorised: the single-trial loop and the batched engines both call it. Order: converged,
        then diverged, then the iteration cap, else move.

        Parameters
        ----------
        err_mm, err_rad : array_like
            The residual's translation (mm) and rotation angle (rad).
        initial_mm, initial_rad : array_like
            The first residual's translation (mm) and rotation angle (rad), for the divergence
            bound. Without ``initial_rad`` the rotation is left out of both sides of the
            divergence test (the translation-only rule of earlier versions): every caller in
            this package passes it.
        moves : array_like
            Moves commanded before this measurement.
        """
        e_mm = np.asarray(err_mm, dtype=np.float64)
        e_rad = np.asarray(err_rad, dtype=np.float64)
        finite = np.isfinite(e_mm) & np.isfinite(e_rad)
        conv = finite & (e_mm < self.tol_mm) & (e_rad < self.tol_rad)
        if initial_rad is None:
            size = e_mm
            bound = self.divergence_factor * np.maximum(np.asarray(initial_mm), self.tol_mm)
        else:
            size = self.size(e_mm, e_rad)
            start = self.size(initial_mm, initial_rad)
            bound = self.divergence_factor * np.maximum(start, self.tol_size)
        div = ~conv & (~finite | (size > bound))
        cap = ~conv & ~div & (np.asarray(moves) >= self.max_iterations)
        out = np.full(np.broadcast_shapes(e_mm.shape, e_rad.shape), Decision.MOVE, dtype=np.int8)
        out[conv] = Decision.CONVERGED
        out[div] = Decision.DIVERGED
        out[cap] = Decision.MAX_ITERATIONS
        return out
