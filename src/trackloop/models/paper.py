"""The paper's abstract set-up (eq. 8): a robot that executes every pose exactly and a tracker
that sees the tool at ``M = G Y B X`` without noise (``X = G = Y = I`` in the paper)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from trackloop.geometry import transforms as tf

Array = NDArray[np.float64]


class IdealRobot:
    """A robot whose true kinematics equal its nominal model: it ends exactly where commanded."""

    def __init__(self, T_base_tcp: ArrayLike) -> None:
        self._T_base_tcp = tf.check_rigid(T_base_tcp, "initial robot pose B0").copy()
        self.moves = 0

    def pose(self) -> Array:
        return self._T_base_tcp.copy()

    def move(self, T_base_tcp: Array) -> None:
        self._T_base_tcp = tf.check_rigid(T_base_tcp, "commanded pose").copy()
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
        self.X = tf.check_rigid(np.eye(4) if T_tcp_tool is None else T_tcp_tool, "true X")
        self.GY = tf.check_rigid(
            np.eye(4) if T_tracker_base is None else T_tracker_base, "tracker-to-base G Y"
        )

    def measure_tool(self) -> Array:
        return tf.compose(self.GY, self.robot.pose(), self.X)
