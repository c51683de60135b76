"""The paper's abstract set-up (eq. 8): a robot that executes every pose exactly and a tracker
that sees the tool at ``M = G Y B X`` without noise (``X = G = Y = I`` in the paper).

Every pose given to them is checked like the loop checks its own
(:func:`~trackloop.targeting.checks.check_pose`: finite, rigid within
:data:`~trackloop.targeting.checks.POSE_ATOL`, so float32 data is accepted).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trackloop.geometry import transforms as tf
from trackloop.targeting.checks import check_pose

Array = NDArray[np.float64]


class IdealRobot:
    """A robot whose true kinematics equal its nominal model: it ends exactly where commanded.

    Parameters
    ----------
    T_base_tcp : array_like (4, 4)
        Initial pose ``B0``, mm.

    Raises
    ------
    NotRigidError
        From the constructor or :meth:`move`, for a pose that is not a finite rigid 4x4
        transform (a real controller would refuse it too).
    """

    def __init__(self, T_base_tcp: ArrayLike) -> None:
        self._T_base_tcp = check_pose(T_base_tcp, "initial robot pose B0")
        self.moves = 0

    def pose(self) -> Array:
        """The pose last commanded (a copy), ``T_base_tcp`` (4, 4), mm."""
        return self._T_base_tcp.copy()

    def move(self, T_base_tcp: Array) -> None:
        """Go exactly to ``T_base_tcp`` (4, 4), mm."""
        self._T_base_tcp = check_pose(T_base_tcp, "commanded pose T_base_tcp")
        self.moves += 1


class RigidTracker:
    """Noise-free tracker: ``T_tracker_tool = G Y B X`` (eq. 1).

    ``T_tcp_tool`` is the *true* hand-eye transform ``X``; ``T_tracker_base`` is ``G Y``.
    """

    def __init__(
        self,
        robot: IdealRobot,
        T_tcp_tool: ArrayLike | None = None,
        T_tracker_base: ArrayLike | None = None,
    ) -> None:
        self.robot = robot
        self.X = check_pose(np.eye(4) if T_tcp_tool is None else T_tcp_tool, "true X T_tcp_tool")
        self.GY = check_pose(
            np.eye(4) if T_tracker_base is None else T_tracker_base,
            "tracker-to-base G Y T_tracker_base",
        )

    def measure_tool(self) -> Array:
        """``T_tracker_tool = G Y B X`` (4, 4), mm, of the robot's current pose."""
        return tf.compose(self.GY, self.robot.pose(), self.X)
