"""Calibration of the robot against the tracker: eq. 1, ``M_j = G_j · Y · B_j · X`` (AX = YB).

:mod:`.handeye` holds the solvers, data checks and result types; :mod:`.io` the pose-pair
and calibration file formats (see docs/calibration.md).
"""

from trackloop.calibration.handeye import (
    MAX_SAMPLES,
    Calibration,
    CalibrationOptions,
    DegenerateCalibration,
    ImplausibleCalibrationData,
    Loss,
    Method,
    MotionDiversity,
    PoseSamples,
    RefinementReport,
    ResidualStats,
    assess_motion_diversity,
    calibrate,
    calibration_residuals,
    find_stations,
    opencv_method,
    parse_method,
    pose_error,
    refine_calibration,
    solve_closed_form,
    to_opencv_hand_eye,
    to_opencv_robot_world,
)
from trackloop.calibration.io import (
    CalibrationFile,
    read_calibration,
    read_pose_pairs,
    write_calibration,
    write_pose_pairs,
)

__all__ = [
    "MAX_SAMPLES",
    "Calibration",
    "CalibrationFile",
    "CalibrationOptions",
    "DegenerateCalibration",
    "ImplausibleCalibrationData",
    "Loss",
    "Method",
    "MotionDiversity",
    "PoseSamples",
    "RefinementReport",
    "ResidualStats",
    "assess_motion_diversity",
    "calibrate",
    "calibration_residuals",
    "find_stations",
    "opencv_method",
    "parse_method",
    "pose_error",
    "read_calibration",
    "read_pose_pairs",
    "refine_calibration",
    "solve_closed_form",
    "to_opencv_hand_eye",
    "to_opencv_robot_world",
    "write_calibration",
    "write_pose_pairs",
]
