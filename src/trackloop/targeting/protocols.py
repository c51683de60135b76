"""What the loop needs from a robot and a tracker: a few methods each.

The paper's abstract robot, a digital twin or a real arm behind OpenIGTLink all implement the
same two protocols, so :class:`~trackloop.targeting.loop.TargetingLoop` never knows which it drives.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, slots=True)
class Measurement:
    """One tool measurement with what the tracker says of its quality.

    ``T_tracker_tool`` (4, 4), mm; ``timestamp`` the tracker's own time of the (last) frame, s
    (``None`` when the source has none); ``frames`` how many frames were averaged, with their
    RMS spread about the mean (``spread_mm`` of the origin, ``spread_deg`` of the rotation;
    ``None`` for one frame); ``markers`` the markers seen, where the source reports it;
    ``source`` a device name for logs.
    """

    T_tracker_tool: NDArray[np.float64]
    timestamp: float | None = None
    frames: int = 1
    spread_mm: float | None = None
    spread_deg: float | None = None
    markers: int | None = None
    source: str = ""


@runtime_checkable
class Robot(Protocol):
    """A robot commanded in Cartesian space through its own (unmodified) controller."""

    def pose(self) -> NDArray[np.float64]:
        """The controller's current Cartesian pose ``T_base_tcp`` (4, 4), mm."""
        ...

    def move(self, T_base_tcp: NDArray[np.float64]) -> None:
        """Move to the commanded pose; return when the move has ended.

        Raises :class:`~trackloop.errors.Unreachable` before moving if the pose is outside the
        robot's limits (checked before sending, never after).
        """
        ...


@runtime_checkable
class Tracker(Protocol):
    """An optical tracker that measures the tool's DRF."""

    def measure_tool(self) -> NDArray[np.float64] | None:
        """``T_tracker_tool`` (4, 4) in mm, or ``None`` when there is no valid measurement
        (markers out of view or out of the measurement volume).

        A tracker may also raise :class:`~trackloop.errors.NoMeasurement` with the reason (a
        stale stream, a dropped link), and may offer ``measure() -> Measurement | None``, which
        the loop then prefers, so that the supervisor sees the frame spread and marker count.
        """
        ...
