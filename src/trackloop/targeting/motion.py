"""Was the commanded motion seen? The checks of a move against what the tracker measured.

Every executed move gives a pair: the TCP motion the controller reports,
``C = B_prev⁻¹ B_now`` (``T_base_tcp`` before and after), and the tool motion the tracker
measured, ``A = M_prev⁻¹ M_now`` (``T_tracker_tool``). For the true hand-eye calibration ``X``,
``C X = X A`` (the hand-eye equation), so ``A`` is a conjugate of ``C`` whatever ``X`` is, and
three quantities of the pair do not depend on the calibration at all:

- the **rotation angle**: ``θ_A = θ_C``;
- the **translation along the screw axis**: ``t_A · ω̂_A = t_C · ω̂_C`` (``ω̂`` the unit axis);
- the **length of the translation**, up to the lever of the rotation:
  ``|t_A| = |t_C + (R_C - I) t_X|``, so ``| |t_A| - |t_C| | ≤ 2 sin(θ_C/2) |t_X|`` — for a pure
  translation, the same length. ``|t_X|``, the tool DRF's distance from the TCP, is bounded by
  the calibration's ``|t_X*|`` plus ``margin_mm`` (a rotation error of the calibration about the
  TCP leaves that distance as it is; a calibration of another tool is farther off), or by
  ``lever_mm`` without a calibration.

So a move can be checked even when the calibration is 120° off, for every strategy.
Each check allows ``sigma`` standard deviations of the pair's noise: both measurements' (their
frame spread over ``√(3(frames - 1))``, at least the configured floor ``noise_mm`` /
``noise_deg``) and the executed motion's relative error (``motion_rel`` of the move). A pair
that fails is classified:

- ``tracking_frozen``: the measured pose did not change by a single bit although the robot moved
  (a hung tracking pipeline resending its last pose with fresh timestamps; a live optical
  tracker's noise never repeats a pose exactly);
- ``robot_did_not_follow``: the tool stayed where it was (within noise) while the controller
  reports a move (a robot that says "settled" without moving);
- ``tool_moved``: the tool moved, but not as commanded (a tool slipping in its holder, a marker
  swap, a robot that moved elsewhere, a tracker scale or robot model error).

:func:`check_pair` makes the decision; the :class:`~trackloop.targeting.supervisor.Supervisor`
applies it after every move (to the last move, and to the whole motion since the run's first
measurement, which catches a slow drift that no single move shows), and the loop re-measures
once before it stops, so that one bad frame does not end a run.

>>> import numpy as np
>>> from trackloop.geometry import transforms as tf
>>> X = tf.pose_from_rotvec([0.3, -0.2, 0.1], [10.0, 0.0, 90.0])  # any calibration
>>> B0, B1 = np.eye(4), tf.pose_from_rotvec([0.0, 0.05, 0.0], [3.0, 0.0, 1.0])
>>> M0, M1 = B0 @ X, B1 @ X                     # what a faithful tracker sees
>>> check_pair(B0, B1, M0, M1, MotionTolerance()) is None
True
>>> check_pair(B0, B1, M0, M0, MotionTolerance()).decision.label   # the same pose again
'tracking_frozen'
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from trackloop.geometry import transforms as tf
from trackloop.targeting.protocols import Measurement
from trackloop.targeting.stopping import Decision
from trackloop.validate import number

Array = NDArray[np.float64]

#: A commanded motion at least this large (mm, or degrees of rotation) is one that any tracker
#: resolves: a measured pose that is bit for bit the previous one after it means a frozen
#: stream (float32 on the wire resolves ~6e-5 mm at 1 m).
FROZEN_MIN_MM = 0.01
FROZEN_MIN_DEG = 0.01


@dataclass(frozen=True, slots=True)
class MotionTolerance:
    """How much a measured motion may differ from the commanded one. mm and degrees.

    Parameters
    ----------
    noise_mm, noise_deg
        Floor on the standard deviation (per axis) of one measurement's translation and
        rotation, after its frames are averaged; a measurement's own frame spread raises it.
    motion_rel
        Relative error of an executed motion (the arm's relative accuracy; 2 %: a 5 mm move lands
        within ~0.1 mm of where the controller says).
    lever_mm
        Bound on the tool DRF's distance from the TCP (the translation of ``X``), used when no
        calibration is given.
    margin_mm
        How much farther from the TCP the tool DRF may be than the calibration says.
    sigma
        Standard deviations allowed before a pair is declared inconsistent.
    """

    noise_mm: float = 0.05
    noise_deg: float = 0.1
    motion_rel: float = 0.02
    lever_mm: float = 300.0
    margin_mm: float = 50.0
    sigma: float = 6.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "noise_mm", number(self.noise_mm, "noise_mm", positive=True))
        set_(self, "noise_deg", number(self.noise_deg, "noise_deg", positive=True))
        set_(self, "motion_rel", number(self.motion_rel, "motion_rel", above=0.0, below=1.0))
        set_(self, "lever_mm", number(self.lever_mm, "lever_mm", non_negative=True))
        set_(self, "margin_mm", number(self.margin_mm, "margin_mm", non_negative=True))
        set_(self, "sigma", number(self.sigma, "sigma", positive=True))


@dataclass(frozen=True, slots=True)
class PairVerdict:
    """A pair that failed: its class (``decision``) and what was measured, in words."""

    decision: Decision
    message: str


def _sd(m: Measurement | None, floor_mm: float, floor_rad: float) -> tuple[float, float]:
    """Per-axis standard deviation (mm, rad) of a measurement's mean: its frames' RMS spread
    over ``√(3 (frames - 1))``, never below the floors."""
    sd_mm, sd_rad = floor_mm, floor_rad
    if m is not None and m.frames > 1:
        k = 3.0 * (m.frames - 1)
        if m.spread_mm is not None and math.isfinite(m.spread_mm):
            sd_mm = max(sd_mm, m.spread_mm / math.sqrt(k))
        if m.spread_deg is not None and math.isfinite(m.spread_deg):
            sd_rad = max(sd_rad, math.radians(m.spread_deg) / math.sqrt(k))
    return sd_mm, sd_rad


def _screw(T: Array) -> tuple[float, float, float]:
    """(rotation angle rad, translation along the screw axis mm, translation length mm)."""
    w = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    theta = float(np.linalg.norm(w))
    t = T[:3, 3]
    along = float(t @ w / theta) if theta > 1e-12 else 0.0
    return theta, along, float(np.linalg.norm(t))


def check_pair(
    B_prev: Array,
    B_now: Array,
    M_prev: Array,
    M_now: Array,
    tol: MotionTolerance,
    meas_prev: Measurement | None = None,
    meas_now: Measurement | None = None,
    T_tcp_tool_est: Array | None = None,
) -> PairVerdict | None:
    """Check one executed motion against what the tracker measured; ``None`` when consistent.

    Parameters
    ----------
    B_prev, B_now : ndarray (4, 4)
        ``T_base_tcp`` the controller reported at the two measurements, mm.
    M_prev, M_now : ndarray (4, 4)
        The tool measured there (``T_tracker_tool``, or relative to a reference DRF), mm.
    tol : MotionTolerance
    meas_prev, meas_now : Measurement, optional
        Their frame counts and spreads (raise the noise above the floors).
    T_tcp_tool_est : ndarray (4, 4), optional
        The calibration ``X*``: the length of its translation (plus ``margin_mm``) bounds the
        tool's lever; nothing else of it is used.

    Returns
    -------
    PairVerdict or None
    """
    C = tf.compose(tf.inverse(B_prev), B_now)
    A = tf.compose(tf.inverse(M_prev), M_now)
    th_c, d_c, n_c = _screw(C)
    th_a, d_a, n_a = _screw(A)
    floor_rad = math.radians(tol.noise_deg)
    s1 = _sd(meas_prev, tol.noise_mm, floor_rad)
    s2 = _sd(meas_now, tol.noise_mm, floor_rad)
    s_t = math.sqrt(s1[0] ** 2 + s2[0] ** 2 + (tol.motion_rel * n_c) ** 2)
    s_r = math.sqrt(s1[1] ** 2 + s2[1] ** 2 + (tol.motion_rel * th_c) ** 2)
    k = tol.sigma
    lever = tol.lever_mm
    if T_tcp_tool_est is not None:
        lever = float(np.linalg.norm(np.asarray(T_tcp_tool_est)[:3, 3])) + tol.margin_mm
    slack = 2.0 * math.sin(min(th_c, math.pi) / 2.0) * lever
    commanded = (
        f"commanded {n_c:.3g} mm / {math.degrees(th_c):.3g}°, measured {n_a:.3g} mm / "
        f"{math.degrees(th_a):.3g}°"
    )
    big = n_c >= FROZEN_MIN_MM or math.degrees(th_c) >= FROZEN_MIN_DEG
    if big and np.array_equal(M_prev, M_now):
        return PairVerdict(
            Decision.TRACKING_FROZEN,
            f"tracking frozen: the tool pose did not change by a single bit although the robot "
            f"moved {n_c:.3g} mm / {math.degrees(th_c):.3g}° (a tracker or PLUS pipeline "
            "resending its last pose?)",
        )
    bad: list[str] = []
    if abs(th_c - th_a) > k * s_r:
        bad.append(f"rotation {math.degrees(th_a):.3g}° measured for {math.degrees(th_c):.3g}°")
    if th_c > 10.0 * s_r:
        tol_d = k * math.sqrt(s_t**2 + (n_c * s_r / th_c) ** 2)
        if abs(d_c - d_a) > tol_d:
            bad.append(f"{d_a:.3g} mm along the screw axis for {d_c:.3g} mm")
    if abs(n_c - n_a) > k * s_t + slack:
        bad.append(
            f"the tool translated {n_a:.3g} mm for {n_c:.3g} mm (the rotation's lever allows "
            f"{slack:.3g} mm)"
        )
    if not bad:
        return None
    if th_a <= k * s_r and n_a <= k * s_t:
        return PairVerdict(
            Decision.ROBOT_DID_NOT_FOLLOW,
            f"robot did not follow: the tool stayed where it was ({n_a:.3g} mm / "
            f"{math.degrees(th_a):.3g}°) while the robot reports a move of {n_c:.3g} mm / "
            f"{math.degrees(th_c):.3g}°",
        )
    return PairVerdict(
        Decision.TOOL_MOVED,
        f"the measured tool motion does not match the commanded TCP motion ({commanded}: "
        f"{'; '.join(bad)}): the tool moved in its holder, a marker was swapped, the robot moved "
        "elsewhere, the calibration is another tool's, or the tracker's scale or the robot's "
        "model is wrong",
    )


__all__ = ["FROZEN_MIN_DEG", "FROZEN_MIN_MM", "MotionTolerance", "PairVerdict", "check_pair"]
