"""evlcal.factors: the GTSAM side of the calibration (imports gtsam and numpy only).

* :mod:`.point_to_edge` — the vectorised point-to-edge factor (paper Eqs. 6-8) and its
  numpy residuals / reprojection statistics.
* :mod:`.rotation` — angular-velocity between factors, the hand-eye factor and the
  closed-form hand-eye rotation.
* :mod:`.graph` — keys, window inputs, batch (Levenberg-Marquardt) and incremental (iSAM2)
  solving, marginal covariance and the observability report.

Conventions: ``X = T_lidar_camera``, ``L_k = T_lidar0_lidark``, ``R_k = R_cam0_camk``; pose
tangents in GTSAM order [rotation, translation] with right perturbation; pixels of the
ideal undistorted pinhole image.
"""

from .errors import FactorInputError
from .graph import (
    AXIS_NAMES,
    EDGE_OFFSET_KEY,
    X_KEY,
    CalibrationGraph,
    GraphOptions,
    GraphSolution,
    IncrementalCalibrationGraph,
    ObservabilityReport,
    WeakDirection,
    Window,
    clustered_covariance,
    describe_direction,
    evaluate_windows,
    freeze_factor,
    lidar_key,
    observability_report,
    pose_prior_factor,
    rotation_key,
    x_information,
)
from .point_to_edge import (
    DEFAULT_MIN_DEPTH_M,
    PointToEdgeFactor,
    ReprojectionStats,
    camera_points,
    point_to_edge_jacobian,
    point_to_edge_residuals,
    reprojection_stats,
    robust_noise,
)
from .rotation import (
    HandEyeFactor,
    hand_eye_residual,
    hand_eye_rotation,
    omega_between_measurement,
    rotation_between_factor,
)

__all__ = [
    "AXIS_NAMES",
    "DEFAULT_MIN_DEPTH_M",
    "EDGE_OFFSET_KEY",
    "X_KEY",
    "CalibrationGraph",
    "FactorInputError",
    "GraphOptions",
    "GraphSolution",
    "HandEyeFactor",
    "IncrementalCalibrationGraph",
    "ObservabilityReport",
    "PointToEdgeFactor",
    "ReprojectionStats",
    "WeakDirection",
    "Window",
    "camera_points",
    "clustered_covariance",
    "describe_direction",
    "evaluate_windows",
    "freeze_factor",
    "hand_eye_residual",
    "hand_eye_rotation",
    "lidar_key",
    "observability_report",
    "omega_between_measurement",
    "point_to_edge_jacobian",
    "point_to_edge_residuals",
    "pose_prior_factor",
    "reprojection_stats",
    "robust_noise",
    "rotation_between_factor",
    "rotation_key",
    "x_information",
]
