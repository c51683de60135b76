"""The safety supervisor: every command passes it before it reaches the robot.

It can only refuse or stop, never alter a command: each check returns nothing or raises
:class:`~trackloop.errors.SafetyStop` with one clear message, and records a
:class:`SafetyEvent`. The loop (:class:`~trackloop.targeting.loop.TargetingLoop`) calls it at
three points of each iteration:

1. :meth:`Supervisor.check_measurement` on every measurement: the tracking-quality gate (RMS
   spread of the averaged frames, markers seen where the source reports them);
2. :meth:`Supervisor.observe_residual` on every residual: divergence (the residual growing
   over ``divergence_moves`` consecutive moves);
3. :meth:`Supervisor.check_command` before every move: a finite rigid pose, the per-move
   translation and rotation limits, the workspace box, and, when a kinematic model is given,
   reachability within the joint limits (inverse kinematics from the current joints).

Lost line of sight stops the loop (``no_measurement``) as the paper does; every wait on a
device is bounded by the timeouts of its link (the tracker's frame timeout, the robot's settle
timeout), so a silent device ends the session instead of hanging it.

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

from trackloop.errors import InputError, NotRigidError, SafetyStop, Unreachable
from trackloop.geometry import transforms as tf
from trackloop.targeting import checks
from trackloop.targeting.protocols import Measurement
from trackloop.validate import number, whole

Array = NDArray[np.float64]


def _vec3(value: object, name: str) -> tuple[float, float, float]:
    a = np.asarray(value, dtype=object)
    if a.shape != (3,):
        raise InputError(f"{name}: expected three numbers x,y,z (mm), got {value!r}")
    x, y, z = (number(v, f"{name}") for v in a)
    return (x, y, z)


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """The limits the supervisor enforces. Lengths mm, angles degrees (this is a config).

    Parameters
    ----------
    max_step_mm, max_step_deg
        Largest translation of the TCP origin and rotation of one move (``B_j⁻¹ B_{j+1}``).
        Defaults 5 mm and 5°: the loop's corrections are residuals of ~1-4 mm robots, so a
        bigger step means a wrong calibration file or target; the first move from a far start
        needs larger values, stated on purpose.
    workspace_min_mm, workspace_max_mm
        A box in the robot base frame the commanded TCP must stay in (both or neither).
    divergence_moves, divergence_min_growth_mm
        Stop when the residual translation grew by more than ``divergence_min_growth_mm`` on
        each of ``divergence_moves`` consecutive moves (default 3 moves, 0.05 mm: above the
        noise of 100 averaged frames).
    max_spread_mm, max_spread_deg
        Tracking-quality gate: stop when the RMS spread of the frames averaged into one
        measurement exceeds these (a tool that moved while measured, a marker half hidden);
        ``None`` switches a gate off. The spread is that of single frames, so the defaults
        (1 mm, 1°) sit well above an optical tracker's frame noise (0.1-0.2 mm; about 0.16° of
        rotation for a 4-marker DRF of ~100 mm) and well below what a moving tool gives.
    min_markers
        Stop when the source reports fewer markers seen (``None``: not checked).
    """

    max_step_mm: float = 5.0
    max_step_deg: float = 5.0
    workspace_min_mm: tuple[float, float, float] | None = None
    workspace_max_mm: tuple[float, float, float] | None = None
    divergence_moves: int = 3
    divergence_min_growth_mm: float = 0.05
    max_spread_mm: float | None = 1.0
    max_spread_deg: float | None = 1.0
    min_markers: int | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "max_step_mm", number(self.max_step_mm, "max_step_mm", positive=True))
        set_(
            self,
            "max_step_deg",
            number(self.max_step_deg, "max_step_deg", above=0.0, below=180.0),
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
            set_(self, "workspace_min_mm", lo_)
            set_(self, "workspace_max_mm", hi_)
        set_(self, "divergence_moves", whole(self.divergence_moves, "divergence_moves", minimum=1))
        set_(
            self,
            "divergence_min_growth_mm",
            number(self.divergence_min_growth_mm, "divergence_min_growth_mm", non_negative=True),
        )
        for name in ("max_spread_mm", "max_spread_deg"):
            v = getattr(self, name)
            if v is not None:
                set_(self, name, number(v, name, positive=True))
        if self.min_markers is not None:
            set_(self, "min_markers", whole(self.min_markers, "min_markers", minimum=1))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """One refusal or stop: which check (``kind``), the message, and the moves sent before."""

    kind: str
    message: str
    moves: int


@dataclass
class Supervisor:
    """Checks measurements, residuals and commands against :class:`SafetyLimits`.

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
    _residuals_mm: list[float] = field(default_factory=list)

    def _refuse(self, kind: str, message: str, moves: int) -> SafetyStop:
        self.events.append(SafetyEvent(kind, message, moves))
        return SafetyStop(f"{kind}: {message}")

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
        """Divergence: the residual grew on each of the last ``divergence_moves`` moves."""
        h = self._residuals_mm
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
                "the command from",
                moves,
            )
        q = np.asarray(q_now, dtype=np.float64)
        try:
            kin.ik(model, C, q)
        except (Unreachable, InputError) as exc:
            raise self._refuse("reachability", str(exc), moves) from None


def _fmt3(v: ArrayLike) -> str:
    a = np.asarray(v, dtype=np.float64)
    return "(" + ", ".join(f"{x:.1f}" if math.isfinite(x) else str(x) for x in a) + ")"
