"""The paper's lab as a digital twin: robot, tool, DRFs and tracker placed in one scene.

Frames (docs/conventions.md): ``T_tracker_base`` places the robot base in the tracker;
``X = T_tcp_tool`` is the tool DRF on the tool; ``Y = T_basedrf_base`` the base DRF on the base,
so the tracker sees ``G = T_tracker_basedrf = T_tracker_base Y^-1`` and ``M_j = G Y B_j X``
(eq. 1) for the arm's *true* TCP pose ``B_j``.

Default layout (our choice; the paper gives none): KUKA LWR 4+ carrying a 100 mm straight tool,
home joints (0, -30, 0, 80, 0, -70, 0) deg put the TCP at about (567, 0, 346) mm with the tool
pointing down; the camera looks at the robot from 2 m in front of the TCP (along base -x), so
the DRFs, mounted with their marker normals toward the camera at home, are seen face on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from trackloop.errors import InputError
from trackloop.geometry import transforms as tf
from trackloop.models import kinematics as kin
from trackloop.models import tracker as trk

Array = NDArray[np.float64]

#: Tracker axes in base coordinates: the camera looks along base -x, image "down" is base -z.
_R_BASE_TRACKER = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
#: A DRF facing the camera: its normal (z) along base +x, its x along base y.
_R_BASE_FACING = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True, slots=True)
class LabLayout:
    """Where everything is. Lengths in mm, angles in degrees (this is a config)."""

    robot: str = "lwr4plus"
    tool_length_mm: float = 100.0
    q_home_deg: tuple[float, ...] = (0.0, -30.0, 0.0, 80.0, 0.0, -70.0, 0.0)
    tracker: str = "optotrak_certus"
    tool_drf: str = "optotrak_4led"
    base_drf: str = "optotrak_4led"
    camera_distance_mm: float = 2000.0
    camera_height_mm: float = 400.0
    tool_drf_offset_mm: tuple[float, float, float] = (40.0, 0.0, 80.0)
    base_drf_position_mm: tuple[float, float, float] = (150.0, 200.0, 100.0)
    target_offset_mm: tuple[float, float, float] = (0.0, 0.0, 100.0)

    def __post_init__(self) -> None:
        if self.robot not in kin.ROBOTS:
            raise InputError(f"robot: expected one of {', '.join(kin.ROBOTS)}, got {self.robot!r}")
        if self.tracker not in trk.TRACKERS:
            raise InputError(
                f"tracker: expected one of {', '.join(trk.TRACKERS)}, got {self.tracker!r}"
            )
        if not (np.isfinite(self.tool_length_mm) and self.tool_length_mm >= 0):
            raise InputError(f"tool_length_mm: expected a length >= 0, got {self.tool_length_mm}")


@dataclass(frozen=True)
class LabScene:
    """The built scene: nominal robot, true frames, DRFs, tracker model and nominal poses."""

    layout: LabLayout
    robot: kin.DHRobot  # nominal model, with the tool
    tracker: trk.TrackerModel
    tool_drf: trk.DRF
    base_drf: trk.DRF
    q_home: Array
    T_tracker_base: Array
    T_tcp_tool: Array  # X, true
    T_basedrf_base: Array  # Y, true
    T_base_tcp_home: Array  # B0_nom (nominal FK of q_home)
    T_base_tcp_target: Array  # the nominal target of the TCP, in the base frame
    extras: dict[str, Array] = field(default_factory=dict)

    @property
    def T_tracker_basedrf(self) -> Array:
        """``G``: the base DRF as the tracker sees it (noise-free)."""
        return tf.compose(self.T_tracker_base, tf.inverse(self.T_basedrf_base))

    @property
    def T_tracker_target(self) -> Array:
        """The nominal target of the tool DRF in the tracker frame: where the tool would be if
        the arm were exact and reached :attr:`T_base_tcp_target`."""
        return tf.compose(self.T_tracker_base, self.T_base_tcp_target, self.T_tcp_tool)

    def true_T_tracker_tool(self, T_base_tcp_true: Array) -> Array:
        """``M`` without noise: ``T_tracker_base B X`` for true TCP poses (..., 4, 4)."""
        return tf.compose(self.T_tracker_base, T_base_tcp_true, self.T_tcp_tool)


def build_scene(layout: LabLayout | None = None) -> LabScene:
    """Place robot, tool, DRFs and camera as :class:`LabLayout` says."""
    lay = layout if layout is not None else LabLayout()
    robot = kin.ROBOTS[lay.robot].with_tool(kin.straight_tool(lay.tool_length_mm))
    q_home = np.radians(np.asarray(lay.q_home_deg, dtype=np.float64))
    if q_home.shape != (robot.n_joints,) or not bool(robot.within_limits(q_home)):
        raise InputError(
            f"q_home_deg: expected {robot.n_joints} joint angles within the limits, "
            f"got {lay.q_home_deg}"
        )
    B_home = kin.fk(robot, q_home)
    p_tcp = B_home[:3, 3]
    T_base_tracker = tf.make_pose(
        _R_BASE_TRACKER,
        [p_tcp[0] + lay.camera_distance_mm, 0.0, lay.camera_height_mm],
    )
    T_base_tooldrf = tf.make_pose(_R_BASE_FACING, p_tcp + np.asarray(lay.tool_drf_offset_mm))
    T_base_basedrf = tf.make_pose(_R_BASE_FACING, lay.base_drf_position_mm)
    target = tf.compose(B_home, tf.make_pose(np.eye(3), lay.target_offset_mm))
    return LabScene(
        layout=lay,
        robot=robot,
        tracker=trk.TRACKERS[lay.tracker],
        tool_drf=trk.drf_shape(lay.tool_drf),
        base_drf=trk.drf_shape(lay.base_drf),
        q_home=q_home,
        T_tracker_base=tf.inverse(T_base_tracker),
        T_tcp_tool=tf.compose(tf.inverse(B_home), T_base_tooldrf),
        T_basedrf_base=tf.inverse(T_base_basedrf),
        T_base_tcp_home=B_home,
        T_base_tcp_target=target,
    )
