"""The safety supervisor: every command passes it before it reaches the robot.

It can only refuse or stop, never alter a command: each check returns nothing or raises
:class:`~trackloop.errors.SafetyStop` with one clear message, and records a
:class:`SafetyEvent`. The loop (:class:`~trackloop.targeting.loop.TargetingLoop`) calls it at
every iteration, for every strategy:

1. :meth:`Supervisor.check_followed` on the pose the robot reports after a move: the pose it
   settled at must be the one commanded (``settle_tol_mm`` / ``settle_tol_deg``), else the
   robot did not follow;
2. :meth:`Supervisor.check_still` on the poses read before and after a measurement: the arm
   must not move while no command of ours is in flight;
3. :meth:`Supervisor.check_measurement` on every measurement: the tracking-quality gate (RMS
   spread of the averaged frames, markers seen where the source reports them);
4. :meth:`Supervisor.observe_motion` on every measurement: the motion the tracker saw since the
   last measurement, and since the run's first, must be the commanded one
   (:mod:`trackloop.targeting.motion`: tracking frozen, robot did not follow, tool moved), raised
   as :class:`MotionStop` with its own stop reason;
5. :meth:`Supervisor.check_start` on the first residual: a target farther than the travel ball
   (``max_travel_mm`` / ``max_travel_deg``) is an approach, not a correction, and is refused
   before the first move;
6. :meth:`Supervisor.observe_residual` on every residual: divergence (the residual growing over
   ``divergence_moves`` consecutive moves);
7. :meth:`Supervisor.check_command` before every move: a finite rigid pose, the per-move
   translation and rotation limits, the travel ball around the run's first pose, the workspace
   box, and, when a kinematic model is given, reachability within the joint limits (inverse
   kinematics from the current joints).

Every setting has a cap (:class:`SafetyLimits`, ``docs/target.md``), so that no value typed by
accident switches a check off. Lost line of sight stops the loop (``no_measurement``) as the
paper does; every wait on a device is bounded by the timeouts of its link (the tracker's frame
timeout, the robot's settle timeout), so a silent device ends the session instead of hanging it.

>>> import numpy as np
>>> from trackloop.geometry import transforms as tf
>>> sup = Supervisor(SafetyLimits(max_step_mm=5.0))
>>> sup.check_command(np.eye(4), tf.make_pose(np.eye(3), [0.0, 0.0, 3.0]), moves=0)
>>> sup.check_command(np.eye(4), tf.make_pose(np.eye(3), [0.0, 0.0, 8.0]), moves=0)
Traceback (most recent call last):
...
trackloop.errors.SafetyStop: step limit: the move translates the TCP by 8 mm, more than ...
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from trackloop.errors import InputError, NotRigidError, SafetyStop, Unreachable
from trackloop.geometry import transforms as tf
from trackloop.targeting import checks
from trackloop.targeting.motion import MotionTolerance, PairVerdict, check_pair
from trackloop.targeting.protocols import Measurement
from trackloop.targeting.stopping import Decision, StopRule
from trackloop.validate import number, whole

Array = NDArray[np.float64]


#: Caps on the settings (docs/target.md): no value beyond them is accepted, so that a typo
#: (1e9 for 10, a unit mix-up) cannot switch a check off. Lengths mm, angles degrees.
CAPS: dict[str, float] = {
    "max_step_mm": 50.0,
    "max_step_deg": 30.0,
    "max_travel_mm": 200.0,
    "max_travel_deg": 90.0,
    "workspace_mm": 3000.0,  # every coordinate of the box, without a kinematic model
    "divergence_moves": 10,
    "divergence_min_growth_mm": 5.0,
    "max_spread_mm": 5.0,
    "max_spread_deg": 5.0,
    "settle_tol_mm": 2.0,
    "settle_tol_deg": 1.0,
    "tracker_noise_mm": 1.0,
    "tracker_noise_deg": 1.0,
    "motion_sigma": 10.0,
    "motion_rel": 0.1,
    "calibration_margin_mm": 200.0,
    # the loop's stop rule in a clinical run (check_rule)
    "tol_mm": 5.0,
    "tol_deg": 5.0,
    "divergence_factor": 100.0,
    "divergence_lever_mm": 1000.0,
    "max_iterations": 1000,
}
#: Lower caps: a check needs at least this much to mean anything.
FLOORS: dict[str, float] = {"motion_sigma": 3.0, "min_markers": 3, "max_iterations": 1}


def _vec3(value: object, name: str) -> tuple[float, float, float]:
    a = np.asarray(value, dtype=object)
    if a.shape != (3,):
        raise InputError(f"{name}: expected three numbers x,y,z (mm), got {value!r}")
    x, y, z = (number(v, f"{name}") for v in a)
    return (x, y, z)


def _capped(value: object, name: str, **kw: Any) -> float:
    return number(value, name, at_most=CAPS.get(name), at_least=FLOORS.get(name), **kw)


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """The limits the supervisor enforces. Lengths mm, angles degrees (this is a config).

    Every value is checked against its cap (:data:`CAPS`, :data:`FLOORS`): one beyond it is
    refused in one line naming the cap.

    Parameters
    ----------
    max_step_mm, max_step_deg
        Largest translation of the TCP origin and rotation of one move (``B_j⁻¹ B_{j+1}``).
        Defaults 5 mm and 5° (caps 50 mm, 30°): the loop's corrections are residuals of
        ~1-4 mm robots, so a bigger step means a wrong calibration file or target.
    max_travel_mm, max_travel_deg
        The travel ball: no command may put the TCP farther than this from where it was at the
        run's first measurement (translation of the origin; rotation angle from the first
        orientation). Defaults 20 mm and 20° (caps 200 mm, 90°). A run whose first residual is
        larger is refused before its first move: that is an approach, not a correction.
    workspace_min_mm, workspace_max_mm
        A box in the robot base frame the commanded TCP must stay in (both or neither; every
        coordinate within ±3000 mm, and inside the arm's reach when a kinematic model is given).
    divergence_moves, divergence_min_growth_mm
        Stop when the residual translation grew by more than ``divergence_min_growth_mm`` on
        each of ``divergence_moves`` consecutive moves (default 3 moves, 0.05 mm: above the
        noise of 100 averaged frames; caps 10 moves, 5 mm).
    max_spread_mm, max_spread_deg
        Tracking-quality gate: stop when the RMS spread of the frames averaged into one
        measurement exceeds these (a tool that moved while measured, a marker half hidden);
        ``None`` switches a gate off. The spread is that of single frames, so the defaults
        (1 mm, 1°; caps 5 mm, 5°) sit well above an optical tracker's frame noise (0.1-0.2 mm;
        about 0.16° of rotation for a 4-marker DRF of ~100 mm) and well below what a moving
        tool gives.
    min_markers
        Stop when the source reports fewer markers seen (``None``: not checked; at least 3).
    settle_tol_mm, settle_tol_deg
        How far the pose the robot reports after a move may be from the command, and how much
        it may change while the tracker measures (defaults 0.2 mm, 0.1°; the robot protocol's
        own settle tolerance is 0.1 mm, 0.05°; caps 2 mm, 1°).
    tracker_noise_mm, tracker_noise_deg
        The noise (standard deviation per axis) of one tool measurement, frames averaged and
        the arm's repeatability included: the floor of the motion checks' tolerance (defaults
        0.05 mm, 0.1°; caps 1 mm, 1°). A measurement's own frame spread raises it.
    motion_sigma, motion_rel, calibration_margin_mm
        The motion checks (:mod:`trackloop.targeting.motion`): standard deviations allowed
        (default 6, between 3 and 10), the relative error of an executed motion (2 %, cap
        10 %), and how much farther from the TCP the tool DRF may be than the calibration
        file says (50 mm, cap 200 mm: farther is the calibration of another tool).
    """

    max_step_mm: float = 5.0
    max_step_deg: float = 5.0
    max_travel_mm: float = 20.0
    max_travel_deg: float = 20.0
    workspace_min_mm: tuple[float, float, float] | None = None
    workspace_max_mm: tuple[float, float, float] | None = None
    divergence_moves: int = 3
    divergence_min_growth_mm: float = 0.05
    max_spread_mm: float | None = 1.0
    max_spread_deg: float | None = 1.0
    min_markers: int | None = None
    settle_tol_mm: float = 0.2
    settle_tol_deg: float = 0.1
    tracker_noise_mm: float = 0.05
    tracker_noise_deg: float = 0.1
    motion_sigma: float = 6.0
    motion_rel: float = 0.02
    calibration_margin_mm: float = 50.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("max_step_mm", "max_travel_mm", "settle_tol_mm", "settle_tol_deg"):
            set_(self, name, _capped(getattr(self, name), name, positive=True))
        for name in ("max_step_deg", "max_travel_deg"):
            set_(self, name, _capped(getattr(self, name), name, above=0.0, below=180.0))
        for name in ("tracker_noise_mm", "tracker_noise_deg", "motion_sigma"):
            set_(self, name, _capped(getattr(self, name), name, positive=True))
        set_(self, "motion_rel", _capped(self.motion_rel, "motion_rel", positive=True))
        set_(
            self,
            "calibration_margin_mm",
            _capped(self.calibration_margin_mm, "calibration_margin_mm", non_negative=True),
        )
        lo, hi = self.workspace_min_mm, self.workspace_max_mm
        if (lo is None) != (hi is None):
            raise InputError(
                "workspace_min_mm, workspace_max_mm: expected both corners of the box or neither"
            )
        if lo is not None and hi is not None:
            lo_, hi_ = _vec3(lo, "workspace_min_mm"), _vec3(hi, "workspace_max_mm")
            if not all(a < b for a, b in zip(lo_, hi_, strict=True)):
                raise InputError(
                    f"workspace_min_mm, workspace_max_mm: expected min < max on every axis, got "
                    f"{list(lo_)} and {list(hi_)}"
                )
            cap = CAPS["workspace_mm"]
            if max(abs(c) for c in (*lo_, *hi_)) > cap:
                raise InputError(
                    f"workspace_min_mm, workspace_max_mm: every coordinate at most ±{cap:g} mm "
                    f"(a documented cap: no arm reaches farther), got {list(lo_)} and "
                    f"{list(hi_)}"
                )
            set_(self, "workspace_min_mm", lo_)
            set_(self, "workspace_max_mm", hi_)
        set_(
            self,
            "divergence_moves",
            whole(
                self.divergence_moves,
                "divergence_moves",
                minimum=1,
                maximum=int(CAPS["divergence_moves"]),
            ),
        )
        set_(
            self,
            "divergence_min_growth_mm",
            _capped(self.divergence_min_growth_mm, "divergence_min_growth_mm", non_negative=True),
        )
        for name in ("max_spread_mm", "max_spread_deg"):
            v = getattr(self, name)
            if v is not None:
                set_(self, name, _capped(v, name, positive=True))
        if self.min_markers is not None:
            set_(
                self,
                "min_markers",
                whole(self.min_markers, "min_markers", minimum=int(FLOORS["min_markers"])),
            )

    @property
    def motion(self) -> MotionTolerance:
        """The tolerance of the motion checks."""
        return MotionTolerance(
            noise_mm=self.tracker_noise_mm,
            noise_deg=self.tracker_noise_deg,
            motion_rel=self.motion_rel,
            margin_mm=self.calibration_margin_mm,
            sigma=self.motion_sigma,
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def check_rule(rule: StopRule) -> StopRule:
    """The stop rule of a clinical run within its caps (:data:`CAPS`): thresholds of at most
    5 mm and 5°, at least one and at most 1,000 moves, a divergence factor of at most 100 and a
    divergence lever of at most 1000 mm.

    Raises
    ------
    InputError
        One line naming the setting and its cap.

    >>> check_rule(StopRule(tol_mm=10.0))
    Traceback (most recent call last):
    ...
    trackloop.errors.InputError: tol_mm: at most 5 (a documented cap), got 10
    """
    for name in ("tol_mm", "tol_deg", "divergence_factor", "divergence_lever_mm"):
        _capped(getattr(rule, name), name)
    whole(
        rule.max_iterations,
        "max_iterations",
        minimum=int(FLOORS["max_iterations"]),
        maximum=int(CAPS["max_iterations"]),
    )
    return rule


def check_workspace_reach(limits: SafetyLimits, reach_mm: float) -> None:
    """Refuse a workspace box with a corner beyond the arm's reach ``reach_mm`` from its base.

    Raises
    ------
    InputError
        Naming the farthest corner and the reach.
    """
    lo, hi = limits.workspace_min_mm, limits.workspace_max_mm
    if lo is None or hi is None:
        return
    far = [max(abs(a), abs(b)) for a, b in zip(lo, hi, strict=True)]
    d = float(np.linalg.norm(far))
    if d > reach_mm:
        raise InputError(
            f"workspace_min_mm, workspace_max_mm: the box reaches {d:.0f} mm from the robot "
            f"base, beyond the arm's reach of {reach_mm:.0f} mm (with the tool); expected a box "
            "inside the arm's reach"
        )


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """One refusal or stop: which check (``kind``), the message, and the moves sent before."""

    kind: str
    message: str
    moves: int


class MotionStop(SafetyStop):
    """A motion check failed (:mod:`trackloop.targeting.motion`): ``decision`` is its stop
    reason (``tracking_frozen``, ``robot_did_not_follow``, ``tool_moved``,
    ``uncommanded_motion``)."""

    def __init__(self, decision: Decision, message: str) -> None:
        super().__init__(message)
        self.decision = decision


@dataclass
class Supervisor:
    """Checks measurements, motions, residuals and commands against :class:`SafetyLimits`.

    One supervisor watches one run: the first pose it sees (:meth:`observe_motion`) is the
    centre of the travel ball and the anchor of the motion checks.

    Parameters
    ----------
    limits : SafetyLimits
    kinematics : DHRobot, optional
        The robot's nominal model (:mod:`trackloop.models.kinematics`, with the tool). When
        given, each command must be reachable within the joint limits from the current joints
        (the robot's ``joints()`` where it has one).
    """

    limits: SafetyLimits = field(default_factory=SafetyLimits)
    kinematics: Any = None
    events: list[SafetyEvent] = field(default_factory=list)
    _residuals: list[float] = field(default_factory=list)
    #: the measurements accepted in this run, first to last: (T_base_tcp, T_tracker_tool, m)
    _seen: list[tuple[Array, Array, Measurement | None]] = field(default_factory=list)
    _calibration: Array | None = None

    def _refuse(self, kind: str, message: str, moves: int) -> SafetyStop:
        self.events.append(SafetyEvent(kind, message, moves))
        return SafetyStop(f"{kind}: {message}")

    def _motion_stop(self, decision: Decision, message: str, moves: int) -> MotionStop:
        self.events.append(SafetyEvent(decision.label, message, moves))
        return MotionStop(decision, message)

    def note(self, kind: str, message: str, moves: int) -> None:
        """Record an event that stops nothing (a re-measurement that resolved a failed check)."""
        self.events.append(SafetyEvent(kind, message, moves))

    def use_calibration(self, T_tcp_tool_est: ArrayLike) -> None:
        """The calibration ``X*`` of the run: the length of its translation bounds the tool's
        lever in the motion checks (:func:`~trackloop.targeting.motion.check_pair`). The loop
        sets it."""
        self._calibration = checks.check_pose(T_tcp_tool_est, checks.CALIBRATION)

    @property
    def start_pose(self) -> Array | None:
        """``T_base_tcp`` at the run's first measurement: the centre of the travel ball."""
        return None if not self._seen else self._seen[0][0].copy()

    # ---- the motion checks ----------------------------------------------------------------

    def check_followed(
        self, T_base_tcp_cmd: ArrayLike, T_base_tcp_now: ArrayLike, moves: int
    ) -> None:
        """After a move the robot reported settled: its pose must be the one commanded, within
        ``settle_tol_mm`` / ``settle_tol_deg``; raises :class:`MotionStop`
        (``robot_did_not_follow``)."""
        mm, deg = _pose_distance(T_base_tcp_cmd, T_base_tcp_now)
        lim = self.limits
        if not (mm <= lim.settle_tol_mm and deg <= lim.settle_tol_deg):
            raise self._motion_stop(
                Decision.ROBOT_DID_NOT_FOLLOW,
                f"robot did not follow: it reports the move settled, but its pose is "
                f"{mm:.3g} mm / {deg:.3g}° from the command (settle_tol_mm "
                f"{lim.settle_tol_mm:g}, settle_tol_deg {lim.settle_tol_deg:g})",
                moves,
            )

    def check_still(
        self, T_base_tcp_before: ArrayLike, T_base_tcp_after: ArrayLike, moves: int
    ) -> None:
        """While the tracker measured, no command of ours was in flight: the robot's pose must
        not have changed beyond the settle tolerance; raises :class:`MotionStop`
        (``uncommanded_motion``)."""
        mm, deg = _pose_distance(T_base_tcp_before, T_base_tcp_after)
        lim = self.limits
        if not (mm <= lim.settle_tol_mm and deg <= lim.settle_tol_deg):
            raise self._motion_stop(
                Decision.UNCOMMANDED_MOTION,
                f"the robot moved without our command: {mm:.3g} mm / {deg:.3g}° while the "
                "tracker measured and no command was in flight (another client on the robot, "
                "a hand guiding it, a controller program of its own?)",
                moves,
            )

    def _verdict(
        self,
        ref: tuple[Array, Array, Measurement | None],
        B: Array,
        M: Array,
        m: Measurement | None,
    ) -> PairVerdict | None:
        B0, M0, m0 = ref
        return check_pair(B0, B, M0, M, self.limits.motion, m0, m, self._calibration)

    def observe_motion(
        self,
        T_base_tcp: ArrayLike,
        T_tracker_tool: ArrayLike,
        m: Measurement | None,
        moves: int,
        first: tuple[ArrayLike, Measurement | None] | None = None,
    ) -> None:
        """Check the motion the tracker saw since the last measurement accepted, and since the
        run's first (:func:`~trackloop.targeting.motion.check_pair`), then accept this one.

        Parameters
        ----------
        T_base_tcp, T_tracker_tool : array_like (4, 4)
            The robot's pose and the tool measured there.
        m : Measurement, optional
            Its frames and spread.
        moves : int
        first : (T_tracker_tool, Measurement), optional
            A measurement taken at the same pose just before, that failed: this one is its
            re-measurement. When this one passes, the first was an outlier; when it fails too
            (``tool_moved``: a frozen stream or a robot that did not follow is never explained
            away) but repeats the first (same pose, within noise) and agrees with every
            measurement accepted before the last, the *last* accepted one was the outlier: it is
            dropped and this one accepted. Both are recorded as events.

        Raises
        ------
        MotionStop
            With the stop reason of the failed check; the measurement is not accepted.
        """
        B = checks.check_pose(T_base_tcp, checks.ROBOT_POSE)
        M = checks.check_pose(T_tracker_tool, checks.MEASUREMENT)
        if not self._seen:
            self._seen.append((B, M, m))
            return
        refs = [("since the last measurement", self._seen[-1])]
        if len(self._seen) > 1:
            refs.append(("since the run's start", self._seen[0]))
        failed = None
        for when, ref in refs:
            v = self._verdict(ref, B, M, m)
            if v is not None:
                failed = (v, when)
                break
        if failed is None:
            if first is not None:
                self.note(
                    "remeasured",
                    "measured again after a motion check failed: consistent now, the first "
                    "measurement is discarded as an outlier",
                    moves,
                )
            self._seen.append((B, M, m))
            return
        v, when = failed
        if first is not None and len(self._seen) >= 2 and v.decision is Decision.TOOL_MOVED:
            M1 = checks.check_pose(first[0], checks.MEASUREMENT)
            repeats = check_pair(B, B, M1, M, self.limits.motion, first[1], m) is None
            older = self._seen[:-1]
            if repeats and all(self._verdict(ref, B, M, m) is None for ref in older):
                self.note(
                    "outlier",
                    f"the measurement accepted after move {moves - 1} contradicts this one and "
                    f"the {len(older)} before it, which agree with each other: it is dropped as "
                    "an outlier",
                    moves,
                )
                self._seen[-1] = (B, M, m)
                return
        again = "; measured twice" if first is not None else ""
        raise self._motion_stop(v.decision, f"{v.message} ({when}){again}", moves)

    def confirm_at_rest(
        self,
        T_base_tcp: ArrayLike,
        T_tracker_tool: ArrayLike,
        m: Measurement | None,
        T_tracker_tool_again: ArrayLike,
        m_again: Measurement | None,
        moves: int,
    ) -> None:
        """Before a run is declared reached: a second measurement at the same pose must repeat
        the first within noise (one bad frame cannot fake an arrival); raises
        :class:`MotionStop` (``tool_moved``)."""
        B = checks.check_pose(T_base_tcp, checks.ROBOT_POSE)
        M1 = checks.check_pose(T_tracker_tool, checks.MEASUREMENT)
        M2 = checks.check_pose(T_tracker_tool_again, checks.MEASUREMENT)
        v = check_pair(B, B, M1, M2, self.limits.motion, m, m_again)
        if v is not None:
            mm, deg = _pose_distance(M1, M2)
            raise self._motion_stop(
                Decision.TOOL_MOVED,
                f"not confirmed: two measurements at the pose reached differ by {mm:.3g} mm / "
                f"{deg:.3g}°, more than their noise (a marker flickering, the tool moving?)",
                moves,
            )

    def check_start(self, residual_mm: float, residual_deg: float, moves: int = 0) -> None:
        """The first residual: a target farther than the travel ball is refused before the
        first move (every strategy); raises :class:`SafetyStop`."""
        lim = self.limits
        if not residual_mm <= lim.max_travel_mm:
            raise self._refuse(
                "travel",
                f"the target is {residual_mm:.3g} mm away: that is an approach, not a "
                f"correction; bring the tool within {lim.max_travel_mm:g} mm first, or raise "
                "max_travel_mm on purpose",
                moves,
            )
        if not residual_deg <= lim.max_travel_deg:
            raise self._refuse(
                "travel",
                f"the target is turned {residual_deg:.3g}° from the tool: that is an approach, "
                f"not a correction; bring the tool within {lim.max_travel_deg:g}° first, or "
                "raise max_travel_deg on purpose",
                moves,
            )

    # ---- measurements and residuals -------------------------------------------------------

    def check_measurement(self, m: Measurement, moves: int) -> None:
        """The tracking-quality gate; raises :class:`SafetyStop`."""
        lim = self.limits
        mm, deg = m.spread_mm, m.spread_deg
        if lim.max_spread_mm is not None and mm is not None and not mm <= lim.max_spread_mm:
            raise self._refuse(
                "tracking quality",
                f"the {m.frames} frames averaged spread by {mm:.3g} mm RMS, more than "
                f"{lim.max_spread_mm:g} mm (did the tool move, or a marker flicker?)",
                moves,
            )
        if lim.max_spread_deg is not None and deg is not None and not deg <= lim.max_spread_deg:
            raise self._refuse(
                "tracking quality",
                f"the {m.frames} frames averaged spread by {deg:.3g}° RMS, more than "
                f"{lim.max_spread_deg:g}°",
                moves,
            )
        if lim.min_markers is not None and m.markers is not None and m.markers < lim.min_markers:
            raise self._refuse(
                "tracking quality",
                f"{m.markers} markers seen, fewer than the {lim.min_markers} required",
                moves,
            )

    def observe_residual(self, residual_mm: float, moves: int) -> None:
        """Divergence: the residual's translation grew on each of the last ``divergence_moves``
        moves (its rotation is not counted: near the target it is noise, and a step that trades
        translation for rotation is progress)."""
        h = self._residuals
        h.append(float(residual_mm))
        k = self.limits.divergence_moves
        if len(h) <= k:
            return
        tail = h[-(k + 1) :]
        growth = self.limits.divergence_min_growth_mm
        if all(b > a + growth for a, b in itertools.pairwise(tail)):
            shown = " -> ".join(f"{x:.3g}" for x in tail)
            raise self._refuse(
                "divergence",
                f"the residual grew on each of the last {k} moves ({shown} mm): the "
                "calibration or the target is wrong",
                moves,
            )

    # ---- commands -------------------------------------------------------------------------

    def check_command(
        self,
        T_base_tcp_now: ArrayLike,
        T_base_tcp_cmd: ArrayLike,
        moves: int,
        q_now: ArrayLike | None = None,
    ) -> None:
        """Refuse a command outside a limit; raises :class:`SafetyStop`, never changes it."""
        try:
            B = checks.check_pose(T_base_tcp_now, checks.ROBOT_POSE)
            C = checks.check_pose(T_base_tcp_cmd, checks.COMMAND)
        except NotRigidError as exc:
            raise self._refuse("pose check", str(exc), moves) from None
        lim = self.limits
        step_mm = float(np.linalg.norm(C[:3, 3] - B[:3, 3]))
        step_deg = float(tf.rotation_angle_deg(tf.compose(tf.inverse(B), C)))
        if not step_mm <= lim.max_step_mm:
            raise self._refuse(
                "step limit",
                f"the move translates the TCP by {step_mm:.3g} mm, more than "
                f"max_step_mm = {lim.max_step_mm:g}",
                moves,
            )
        if not step_deg <= lim.max_step_deg:
            raise self._refuse(
                "step limit",
                f"the move rotates the TCP by {step_deg:.3g}°, more than "
                f"max_step_deg = {lim.max_step_deg:g}",
                moves,
            )
        centre = self._seen[0][0] if self._seen else B
        far_mm, far_deg = _pose_distance(centre, C)
        if not far_mm <= lim.max_travel_mm:
            raise self._refuse(
                "travel",
                f"the command puts the TCP {far_mm:.3g} mm from where the run started, more "
                f"than max_travel_mm = {lim.max_travel_mm:g}",
                moves,
            )
        if not far_deg <= lim.max_travel_deg:
            raise self._refuse(
                "travel",
                f"the command turns the TCP {far_deg:.3g}° from where the run started, more "
                f"than max_travel_deg = {lim.max_travel_deg:g}",
                moves,
            )
        if lim.workspace_min_mm is not None and lim.workspace_max_mm is not None:
            p = C[:3, 3]
            lo = np.asarray(lim.workspace_min_mm)
            hi = np.asarray(lim.workspace_max_mm)
            if not (np.all(p >= lo) and np.all(p <= hi)):
                raise self._refuse(
                    "workspace",
                    f"the command puts the TCP at {_fmt3(p)} mm, outside the box "
                    f"{_fmt3(lo)} .. {_fmt3(hi)} mm",
                    moves,
                )
        if self.kinematics is not None:
            self._check_reachable(C, moves, q_now)

    def _check_reachable(self, C: Array, moves: int, q_now: ArrayLike | None) -> None:
        from trackloop.models import kinematics as kin

        model = self.kinematics
        if q_now is None:
            raise self._refuse(
                "reachability",
                "a kinematic model is configured but the robot reports no joints to check "
                "the command from (stream CURRENT_JOINTS, or remove safety.kinematics)",
                moves,
            )
        q = np.asarray(q_now, dtype=np.float64)
        try:
            kin.ik(model, C, q)
        except (Unreachable, InputError) as exc:
            raise self._refuse("reachability", str(exc), moves) from None

    def shorten_into_travel(self, T_base_tcp: ArrayLike, C: ArrayLike) -> Array:
        """The move ``C`` (TCP frame, from ``T_base_tcp``) shortened, along its own rotation
        vector and translation, so that it ends inside 0.999 of the travel ball (the move
        itself when it does). For strategies that shorten their moves rather than have them
        refused; the command is still checked by :meth:`check_command`."""
        B = np.asarray(T_base_tcp, dtype=np.float64)
        Cm = np.asarray(C, dtype=np.float64)
        centre = self._seen[0][0] if self._seen else B
        lim = self.limits
        r_mm, r_rad = 0.999 * lim.max_travel_mm, math.radians(0.999 * lim.max_travel_deg)
        rv = Rotation.from_matrix(Cm[:3, :3]).as_rotvec()
        t = Cm[:3, 3]

        def inside(s: float) -> bool:
            T = B @ tf.pose_from_rotvec(rv * s, t * s)
            mm, deg = _pose_distance(centre, T)
            return mm <= r_mm and math.radians(deg) <= r_rad

        if inside(1.0):
            return Cm.copy()
        lo, hi = 0.0, 1.0
        if not inside(0.0):  # already outside (cannot happen after check_start): no move
            return np.eye(4)
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if inside(mid) else (lo, mid)
        return np.asarray(tf.pose_from_rotvec(rv * lo, t * lo), dtype=np.float64)


def _pose_distance(T_a: ArrayLike, T_b: ArrayLike) -> tuple[float, float]:
    """(mm between the origins, degrees between the orientations) of two poses."""
    a = np.asarray(T_a, dtype=np.float64)
    b = np.asarray(T_b, dtype=np.float64)
    mm = float(np.linalg.norm(b[:3, 3] - a[:3, 3]))
    deg = float(tf.rotation_angle_deg(tf.compose(tf.inverse(a), b)))
    return mm, deg


def _fmt3(v: ArrayLike) -> str:
    a = np.asarray(v, dtype=np.float64)
    return "(" + ", ".join(f"{x:.1f}" if math.isfinite(x) else str(x) for x in a) + ")"
