"""The calibration factor graph: variables, keys, building, solving, marginals, observability.

Variables and keys
------------------
* ``X_KEY = symbol('x', 0)``: ``X = T_lidar_camera`` (Pose3), camera points into the LiDAR frame.
* ``lidar_key(k) = symbol('l', k)``: ``L_k = T_lidar0_lidark`` (Pose3), the LiDAR at window
  time ``t_k`` in the frame of the static stage (``lidar0``).
* ``rotation_key(k) = symbol('r', k)``: ``R_k = R_cam0_camk`` (Rot3), the camera at ``t_k``
  relative to the camera during the static stage.
* ``EDGE_OFFSET_KEY = symbol('o', 0)`` (optional): the edge offsets ``o`` (vector, px), shifts
  of the event edges along their normals shared by all windows, ``a_i . o`` for a row with
  regressors ``a_i`` (``Window.offset_design``); the calibrator's event lag and dark-side
  offset.  Present when a window has an ``offset_design``; ``CalibrationGraph(edge_offset=
  (start, sigmas))`` gives its start value and a Gaussian prior there (px).  Batch graphs only.

Factors per window k (a :class:`Window`)
----------------------------------------
* one :class:`~evlcal.factors.point_to_edge.PointToEdgeFactor` on ``(X, L_k)`` holding all
  the window's associations (robust per row);
* ``PriorFactorPose3`` on ``L_k`` from GICP with its 6x6 information ([rot, trans], right
  perturbation).  ``lidar_information=None`` holds ``L_k`` constant instead (no variable);
* with an angular velocity: ``R_k``, a :class:`~evlcal.factors.rotation.HandEyeFactor` on
  ``(X, L_k, R_k)``, and a ``BetweenFactorRot3`` to the previous window in time that also
  has one, when the gap is at most ``max_between_dt_s``.

Freezing (the basin-of-convergence advice: rotation first, then translation, then all):
``freeze="translation"`` adds a stiff 3-row factor ``R_0^T (t - t_0) = 0`` (sigma
``freeze_sigma`` m) holding the translation of X at its start value, ``freeze="rotation"``
a stiff ``Log(R_0^T R) = 0``; the reported covariance is then conditional on the frozen half.
:meth:`CalibrationGraph.solve_staged` runs rotation -> translation -> all.

Observability
-------------
The information of X is GTSAM's marginal information at the solution (robust weights
included), ``I_X = inv(Cov_X)``; when the system is singular (no prior on X and a direction
the data does not see) it is the Schur complement on X of the dense Hessian
(:func:`x_information`).  It is expressed in the CAMERA frame: the right perturbation
``X Exp([w, v])`` rotates about the camera axes and moves the camera centre along them.
Two rules name WEAK directions; any weak direction makes the scene ``ill_conditioned``:

* geometry (scale-free): to compare rotations with translations the information is scaled,
  ``S I_X S`` with ``S = diag(1, 1, 1, l, l, l)`` and ``l`` the median camera depth of the
  edge points (a translation ``v`` shifts pixels by about ``f v / l``, a rotation ``w`` by
  ``f w``); an eigen-direction is weak when ``lambda_max / lambda > max_condition``
  (default 1e4: its std is 100x that of the best-constrained direction), whatever the
  amount of data;
* uncertainty (absolute): in tolerance units ``D^-1 Cov_X D^-1`` with ``D = diag(1 deg x3,
  0.1 m x3)`` (``max_std_rotation_deg``, ``max_std_translation_m``), an eigen-direction whose
  std exceeds 1 is weak: the data do not pin X down to 1 deg / 10 cm along it.

Weak directions are named in words in the camera frame ("translation along camera y", or a
weighted mix of the axes) with their 1-sigma size in degrees and metres.  When the
information is singular GTSAM's Marginals fails; the covariance is then the inverse of the
information with its eigenvalues floored at ``1e-12 * lambda_max`` (huge, honest variances).

Weak prior on X: by default both modes add a prior at the start value of X with sigmas
``x_prior_sigmas = (0.5 rad, 1.0 m)`` (information 4 rad^-2 and 1 m^-2, some 1e6 below what
a window of edges gives, so it does not bias a constrained solution).  It keeps directions
the scene does not constrain at their start value instead of letting Levenberg-Marquardt
wander along them (measured: 400 m along camera y on the parallel-edge scene of the tests),
keeps GTSAM's Marginals defined, and shows in the covariance as a std of about the prior
sigma on the weak directions.

Covariance honesty (measured on the synthetic line scene of tests/factor_scene.py): with the
plain Gaussian loss and no outliers the mean NEES of X over 16 seeds is 5.0 (chi2(6): 6);
with the default Cauchy loss and 5 % gross outliers it is 3.6 over 8 seeds: the Cauchy
weights of the inliers (< 1) make Marginals conservative.  Neither accounts for errors the
model does not know (association bias, correlated residuals).  :func:`clustered_covariance`
gives the window-clustered sandwich instead (measured: with a 2 px bias shared within each
of 12 windows, Marginals' mean NEES is 70, the clustered one 10).  Every window matches the
same static edge points, so an error of an edge point is shared ACROSS windows: with
``edge_clusters`` it is two-way clustered, by windows and by edge clusters (measured: each edge
point 1 cm off in 12 windows, mean NEES 206 window-clustered, 7.3 two-way;
tests/test_covariance_twoway.py).  A bias common to all edge clusters needs a factor that only
the calibrator can set (:mod:`evlcal.service.covariance`).

The paper's pipeline as a baseline: windows with ``lidar_information=None`` (L_k held at
the GICP pose) and ``omega=None`` (no rotation factors) leave edge factors on X alone.
``hand_eye_sigma_rad`` (default 2e-3 rad) stands for what the hand-eye identity does not
model (time offset, rolling deskew error); the GICP and CMax informations carry the rest.

Incremental mode: :class:`IncrementalCalibrationGraph` (gtsam.ISAM2) adds windows as they
come (the same weak prior makes the first window alone solvable).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from ._checks import as_array, as_information, as_intrinsics, as_pose3, as_rot3, right_jacobian_inverse
from .errors import FactorInputError
from .point_to_edge import (
    DEFAULT_MIN_DEPTH_M,
    PointToEdgeFactor,
    ReprojectionStats,
    point_to_edge_residuals,
    reprojection_stats,
)
from .rotation import HandEyeFactor, _omega_between

__all__ = [
    "X_KEY",
    "EDGE_OFFSET_KEY",
    "lidar_key",
    "rotation_key",
    "AXIS_NAMES",
    "Window",
    "GraphOptions",
    "GraphSolution",
    "ObservabilityReport",
    "WeakDirection",
    "CalibrationGraph",
    "IncrementalCalibrationGraph",
    "ScoreInfluences",
    "clustered_covariance",
    "describe_direction",
    "edge_cluster_labels",
    "evaluate_windows",
    "freeze_factor",
    "multiway_covariance",
    "observability_report",
    "pose_prior_factor",
    "score_influences",
    "x_information",
]

X_KEY = gtsam.symbol("x", 0)
"""Key of ``X = T_lidar_camera``."""

EDGE_OFFSET_KEY = gtsam.symbol("o", 0)
"""Key of the edge offsets ``o`` (a vector, px) of windows with an ``offset_design``."""


def lidar_key(k: int) -> int:
    """Key of ``L_k = T_lidar0_lidark``: ``symbol('l', k)``."""
    return gtsam.symbol("l", int(k))


def rotation_key(k: int) -> int:
    """Key of ``R_k = R_cam0_camk``: ``symbol('r', k)``."""
    return gtsam.symbol("r", int(k))


AXIS_NAMES = (
    "rotation about camera x",
    "rotation about camera y",
    "rotation about camera z",
    "translation along camera x",
    "translation along camera y",
    "translation along camera z",
)


@dataclass
class Window:
    """One event window's inputs to the graph.

    index: k (>= 0), used in the keys.  t_ns: window time, int64 ns.
    points (N,3) m in lidar0; centroids (N,2), normals (N,2) in undistorted pixels
    (N = 0 is allowed: the window then only carries its pose prior and rotation factors).
    lidar_pose: 4x4 or Pose3 ``T_lidar0_lidark`` (GICP; also the initial value).
    lidar_information: 6x6 [rot, trans] information of lidar_pose, or None = hold L_k fixed.
    omega: (3,) rad/s camera body angular velocity, or None; omega_information: its 3x3.
    camera_rotation: optional 3x3 initial ``R_cam0_camk`` (default ``R_X^T R_L R_X``);
    camera_rotation_information: optional 3x3 (rad^-2) making ``camera_rotation`` a prior on
    R_k as well (e.g. ``R = I`` for the first window when the motion starts from rest).
    offset_design: optional (N,D) regressors of the rows on the edge offsets (the residual of
    row i is ``<n_i, u_i - c_i> - offset_design[i] . o``; see ``EDGE_OFFSET_KEY``).
    """

    index: int
    t_ns: int
    points: np.ndarray
    centroids: np.ndarray
    normals: np.ndarray
    lidar_pose: object
    lidar_information: np.ndarray | None = None
    omega: np.ndarray | None = None
    omega_information: np.ndarray | None = None
    camera_rotation: np.ndarray | None = None
    camera_rotation_information: np.ndarray | None = None
    offset_design: np.ndarray | None = None

    def __post_init__(self):
        if int(self.index) < 0:
            raise FactorInputError(f"Window.index: must be >= 0, got {self.index}")
        self.index = int(self.index)
        self.t_ns = int(self.t_ns)
        self.points = as_array(f"window {self.index} points", self.points, (-1, 3))
        n = self.points.shape[0]
        self.centroids = as_array(f"window {self.index} centroids", self.centroids, (n, 2))
        self.normals = as_array(f"window {self.index} normals", self.normals, (n, 2))
        self.lidar_pose = as_pose3(f"window {self.index} lidar_pose", self.lidar_pose)
        if self.lidar_information is not None:
            self.lidar_information = as_information(f"window {self.index} lidar_information", self.lidar_information, 6)
        if (self.omega is None) != (self.omega_information is None):
            raise FactorInputError(f"window {self.index}: give both omega and omega_information, or neither")
        if self.omega is not None:
            self.omega = as_array(f"window {self.index} omega", self.omega, (3,))
            self.omega_information = as_information(f"window {self.index} omega_information", self.omega_information, 3)
        if self.camera_rotation is not None:
            self.camera_rotation = as_rot3(f"window {self.index} camera_rotation", self.camera_rotation)
        if self.camera_rotation_information is not None:
            if self.camera_rotation is None or self.omega is None:
                raise FactorInputError(f"window {self.index}: camera_rotation_information needs camera_rotation "
                                       "and omega (R_k exists only for windows with an angular velocity)")
            self.camera_rotation_information = as_information(
                f"window {self.index} camera_rotation_information", self.camera_rotation_information, 3)
        if self.offset_design is not None:
            self.offset_design = as_array(f"window {self.index} offset_design", self.offset_design, (n, -1))
            if self.offset_design.shape[1] < 1:
                raise FactorInputError(f"window {self.index} offset_design: needs at least one column, got "
                                       f"shape {self.offset_design.shape}")


@dataclass
class GraphOptions:
    """Noise, robust loss, solver and observability settings (units in the names)."""

    sigma_px: float = 1.0
    loss: str = "cauchy"
    robust_k: float = 1.5
    min_depth_m: float = DEFAULT_MIN_DEPTH_M
    hand_eye_sigma_rad: float = 2e-3
    max_between_dt_s: float = 0.5
    freeze_sigma: float = 1e-6
    max_iterations: int = 100
    relative_error_tol: float = 1e-10
    # the rotation-only and translation-only stages of solve_staged stop at this relative cost change
    # (None: relative_error_tol): they only bring the start into the basin of the last stage ("all"),
    # which converges to the same X (see benchmarks/RESULTS.md, issue 7 sixth pass)
    stage_relative_error_tol: float | None = None
    absolute_error_tol: float = 1e-12
    max_condition: float = 1e4
    max_std_rotation_deg: float = 1.0
    max_std_translation_m: float = 0.1
    length_scale_m: float | None = None
    x_prior_sigmas: tuple | None = (0.5, 1.0)


@dataclass
class WeakDirection:
    """A poorly constrained direction of X (camera frame).

    ``reason``: "geometry" (condition rule) or "uncertainty" (tolerance rule).  ``vector``:
    unit eigenvector in that rule's scaled coordinates, ``std`` the standard deviation in
    them; ``rotation_deg`` / ``translation_m``: how far 1 sigma along it moves X."""

    name: str
    reason: str
    std: float
    vector: np.ndarray
    rotation_deg: float
    translation_m: float


@dataclass
class ObservabilityReport:
    """Eigen-analysis of the information of X (see the module docstring for the rule)."""

    information: np.ndarray
    length_scale_m: float
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    condition_number: float
    weak_directions: list
    ill_conditioned: bool
    std_rotation_deg: np.ndarray
    std_translation_m: np.ndarray
    max_condition: float
    max_std_rotation_deg: float
    max_std_translation_m: float

    def summary(self) -> str:
        """One line: status and the weak directions in words."""
        if not self.ill_conditioned:
            return f"well conditioned (condition {self.condition_number:.3g})"
        names = "; ".join(f"{w.name} (1 sigma: {w.rotation_deg:.3g} deg, {w.translation_m:.3g} m)"
                          for w in self.weak_directions)
        return f"ill_conditioned (condition {self.condition_number:.3g}): weak {names}"

    def to_dict(self) -> dict:
        """JSON-ready dictionary."""
        return {
            "ill_conditioned": bool(self.ill_conditioned),
            "condition_number": float(self.condition_number) if np.isfinite(self.condition_number) else None,
            "length_scale_m": float(self.length_scale_m),
            "eigenvalues": [float(v) for v in self.eigenvalues],
            "eigenvectors": self.eigenvectors.tolist(),
            "weak_directions": [
                {"name": w.name, "reason": w.reason, "std": float(w.std), "vector": w.vector.tolist(),
                 "rotation_deg": float(w.rotation_deg), "translation_m": float(w.translation_m)}
                for w in self.weak_directions
            ],
            "std_rotation_deg": [float(v) for v in self.std_rotation_deg],
            "std_translation_m": [float(v) for v in self.std_translation_m],
            "max_condition": float(self.max_condition),
            "max_std_rotation_deg": float(self.max_std_rotation_deg),
            "max_std_translation_m": float(self.max_std_translation_m),
        }


@dataclass
class GraphSolution:
    """Result of a solve.  ``T_lidar_camera`` 4x4; ``covariance`` 6x6 of X in [rot (rad),
    trans (m)], right perturbation (camera frame); ``lidar_poses`` {k: 4x4 T_lidar0_lidark};
    ``camera_rotations`` {k: 3x3 R_cam0_camk}; ``residuals`` {k: (d px, valid)} at the
    solution; ``behind_camera`` {k: rows behind the camera}; ``values`` all variables.
    ``graph`` the factor graph solved; two lists parallel to its factors (index i is
    ``graph.at(i)``): ``factor_windows[i]`` the window index of factor i (None for priors on
    X and freezes, and for factors iSAM2 has removed), ``factor_points[i]`` the edge points
    of its rows when it is a point-to-edge factor ((n_rows,3) float64, metres, in the lidar0
    frame: the static cloud's points, row j of the factor is point j), else None.
    ``edge_offset`` (D,) px the estimated edge offsets (None without them); ``residuals``
    include them."""

    X: gtsam.Pose3
    T_lidar_camera: np.ndarray
    covariance: np.ndarray
    covariance_from_marginals: bool
    observability: ObservabilityReport
    lidar_poses: dict
    camera_rotations: dict
    residuals: dict
    behind_camera: dict
    reprojection: ReprojectionStats
    error_initial: float
    error_final: float
    iterations: int
    freeze: str | None = None
    stages: list = field(default_factory=list)
    values: gtsam.Values | None = None
    graph: gtsam.NonlinearFactorGraph | None = None
    factor_windows: list | None = None
    factor_points: list | None = None
    edge_offset: np.ndarray | None = None

    def to_dict(self) -> dict:
        """JSON-ready summary of X: pose, covariance, per-axis stds, status ("ok" or
        "ill_conditioned"), reprojection statistics (``ppre_px``) and the observability report."""
        q = self.X.rotation().toQuaternion()
        sd = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        r = self.reprojection

        def num(v):
            return float(v) if np.isfinite(v) else None

        return {
            "T_lidar_camera": self.T_lidar_camera.tolist(),
            "quaternion_wxyz": [q.w(), q.x(), q.y(), q.z()],
            "translation_m": [float(v) for v in self.X.translation()],
            "covariance": self.covariance.tolist(),
            "covariance_from_marginals": bool(self.covariance_from_marginals),
            "std_rotation_deg": [float(v) for v in np.degrees(sd[:3])],
            "std_translation_m": [float(v) for v in sd[3:]],
            "status": "ill_conditioned" if self.observability.ill_conditioned else "ok",
            "ppre_px": num(r.ppre_px),
            "reprojection": {"n_points": r.n_points, "n_behind": r.n_behind, "ppre_px": num(r.ppre_px),
                             "median_px": num(r.median_px), "rmse_px": num(r.rmse_px), "p90_px": num(r.p90_px)},
            "observability": self.observability.to_dict(),
            "windows_used": len(self.lidar_poses),
            "windows_with_edges": len(self.residuals),
            "error_initial": num(self.error_initial),
            "error_final": num(self.error_final),
            "iterations": int(self.iterations),
            "freeze": self.freeze,
            "stages": [s[0] for s in self.stages],
        }


def pose_prior_factor(key: int, pose, information) -> gtsam.PriorFactorPose3:
    """``PriorFactorPose3`` with a Gaussian from a 6x6 [rot, trans] information matrix."""
    noise = gtsam.noiseModel.Gaussian.Information(as_information("information", information, 6))
    return gtsam.PriorFactorPose3(int(key), as_pose3("pose", pose), noise)


def freeze_factor(key: int, pose, part: str, sigma: float = 1e-6) -> gtsam.CustomFactor:
    """A stiff 3-row factor holding the ``part`` ("translation" or "rotation") of a Pose3 at
    ``pose``: residual ``R_0^T (t - t_0)`` (m) or ``Log(R_0^T R)`` (rad), sigma ``sigma``."""
    P0 = as_pose3("pose", pose)
    R0, t0 = P0.rotation().matrix(), P0.translation()
    key = int(key)
    z = np.zeros((3, 3))
    if part == "translation":
        def f(this, values, H):
            T = values.atPose3(key)
            R = T.rotation().matrix()
            if H is not None:
                H[0] = np.hstack([z, R0.T @ R])
            return R0.T @ (T.translation() - t0)
    elif part == "rotation":
        def f(this, values, H):
            R = values.atPose3(key).rotation().matrix()
            e = np.asarray(gtsam.Rot3.Logmap(gtsam.Rot3(R0.T @ R))).reshape(3)
            if H is not None:
                H[0] = np.hstack([right_jacobian_inverse(e), z])
            return e
    else:
        raise FactorInputError(f"freeze: expected 'translation' or 'rotation', got {part!r}")
    if not np.isfinite(sigma) or sigma <= 0:
        raise FactorInputError(f"freeze_sigma: must be a positive number, got {sigma}")
    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, float(sigma)), [key], f)


def _weak_prior_information(sigmas) -> np.ndarray:
    try:
        sr, st = (float(s) for s in sigmas)
    except (TypeError, ValueError):
        raise FactorInputError(f"x_prior_sigmas: expected (rotation rad, translation m), got {sigmas!r}") from None
    if not (np.isfinite(sr) and np.isfinite(st) and sr > 0 and st > 0):
        raise FactorInputError(f"x_prior_sigmas: must be positive, got {sigmas!r}")
    return np.diag([sr**-2] * 3 + [st**-2] * 3)


def x_information(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> np.ndarray:
    """6x6 information of X: Schur complement of the dense Hessian of ``graph`` at ``values``."""
    keys = [k for k in values.keys() if k != X_KEY]
    ordering = gtsam.Ordering()
    ordering.push_back(X_KEY)
    for k in keys:
        ordering.push_back(k)
    Hm, _ = graph.linearize(values).hessian(ordering)
    Hm = 0.5 * (Hm + Hm.T)
    hxx, hxo, hoo = Hm[:6, :6], Hm[:6, 6:], Hm[6:, 6:]
    if hoo.size == 0:
        return hxx
    try:
        sol = np.linalg.solve(hoo, hxo.T)
    except np.linalg.LinAlgError:
        sol = np.linalg.lstsq(hoo, hxo.T, rcond=None)[0]
    info = hxx - hxo @ sol
    return 0.5 * (info + info.T)


def describe_direction(vector, min_share: float = 0.1) -> str:
    """Name a 6-vector direction of X in words, e.g. ``"translation along camera y"`` or
    ``"0.80 rotation about camera x - 0.60 translation along camera y"`` (components whose
    squared share of the direction is at least ``min_share``, largest first)."""
    v = np.asarray(vector, dtype=np.float64).reshape(6)
    v = v / np.linalg.norm(v)
    order = np.argsort(-np.abs(v))
    if v[order[0]] < 0:
        v = -v
    parts = [j for j in order if v[j] ** 2 >= min_share]
    if len(parts) == 1:
        return AXIS_NAMES[parts[0]]
    out = ""
    for i, j in enumerate(parts):
        sign = "-" if v[j] < 0 else "+"
        lead = ("- " if sign == "-" else "") if i == 0 else f" {sign} "
        out += f"{lead}{abs(v[j]):.2f} {AXIS_NAMES[j]}"
    return out


def observability_report(information, covariance, length_scale_m: float, max_condition: float = 1e4,
                         max_std_rotation_deg: float = 1.0, max_std_translation_m: float = 0.1) -> ObservabilityReport:
    """Eigen-analysis of the 6x6 information and covariance of X (rules in the module docstring)."""
    info = as_array("information", information, (6, 6))
    cov = as_array("covariance", covariance, (6, 6))
    ell = float(length_scale_m)
    if not np.isfinite(ell) or ell <= 0:
        raise FactorInputError(f"length_scale_m: must be a positive number, got {length_scale_m}")
    for name, val in (("max_condition", max_condition), ("max_std_rotation_deg", max_std_rotation_deg),
                      ("max_std_translation_m", max_std_translation_m)):
        if not np.isfinite(val) or val <= 0:
            raise FactorInputError(f"{name}: must be a positive number, got {val}")

    def moved(scale: np.ndarray, u: np.ndarray, std: float):
        xi = scale * u * std
        return float(np.degrees(np.linalg.norm(xi[:3]))), float(np.linalg.norm(xi[3:]))

    weak = []
    S = np.array([1.0, 1.0, 1.0, ell, ell, ell])
    scaled = S[:, None] * info * S[None, :]
    lam, vec = np.linalg.eigh(0.5 * (scaled + scaled.T))
    lmax, lmin = float(lam[-1]), float(lam[0])
    cond = lmax / lmin if lmin > 0 else float("inf")
    for j in range(6):
        lj = float(lam[j])
        if lj <= 0 or lmax > max_condition * lj:
            std = 1.0 / np.sqrt(max(lj, 1e-300))
            weak.append(WeakDirection(describe_direction(vec[:, j]), "geometry", float(std), vec[:, j].copy(),
                                      *moved(S, vec[:, j], std)))
    D = np.array([np.radians(max_std_rotation_deg)] * 3 + [float(max_std_translation_m)] * 3)
    cs = cov / D[:, None] / D[None, :]
    mu, w = np.linalg.eigh(0.5 * (cs + cs.T))
    names = {x.name for x in weak}
    for j in range(5, -1, -1):
        if mu[j] > 1.0:
            name = describe_direction(w[:, j])
            if name not in names:
                std = float(np.sqrt(mu[j]))
                weak.append(WeakDirection(name, "uncertainty", std, w[:, j].copy(), *moved(D, w[:, j], std)))
                names.add(name)
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return ObservabilityReport(
        information=info, length_scale_m=ell, eigenvalues=lam, eigenvectors=vec, condition_number=cond,
        weak_directions=weak, ill_conditioned=bool(weak), std_rotation_deg=np.degrees(sd[:3]),
        std_translation_m=sd[3:], max_condition=float(max_condition),
        max_std_rotation_deg=float(max_std_rotation_deg), max_std_translation_m=float(max_std_translation_m))


def evaluate_windows(windows, T_lidar_camera, intrinsics, lidar_poses=None,
                     min_depth_m: float = DEFAULT_MIN_DEPTH_M, edge_offset=None) -> dict:
    """Point-to-edge residuals ``{k: (d px, valid)}`` of windows at a given extrinsic.

    ``lidar_poses`` {k: 4x4 or Pose3} overrides each window's own ``lidar_pose`` (e.g. the
    refined poses of a solution); windows without associations are skipped.  Windows with an
    ``offset_design`` need ``edge_offset`` (D,) px (e.g. a solution's).  Feed the
    result to :func:`~evlcal.factors.point_to_edge.reprojection_stats` for ``ppre_px``, e.g.
    on held-out windows.
    """
    X = as_pose3("T_lidar_camera", T_lidar_camera)
    K = as_intrinsics(intrinsics)
    out = {}
    for w in windows:
        if not isinstance(w, Window):
            raise FactorInputError(f"windows: expected Window items, got {type(w).__name__}")
        if len(w.points) == 0:
            continue
        L = w.lidar_pose if lidar_poses is None or w.index not in lidar_poses else \
            as_pose3(f"lidar_poses[{w.index}]", lidar_poses[w.index])
        d, valid = point_to_edge_residuals(L.compose(X), w.points, w.centroids, w.normals, K, min_depth_m)
        if w.offset_design is not None:
            if edge_offset is None:
                raise FactorInputError(f"edge_offset: window {w.index} has an offset_design; pass the offsets")
            o = as_array("edge_offset", edge_offset, (w.offset_design.shape[1],))
            d = np.where(valid, d - w.offset_design @ o, 0.0)
        out[w.index] = (d, valid)
    return out


@dataclass
class ScoreInfluences:
    """Each observation's share of the estimate of X at a solution (:func:`score_influences`).

    With ``H`` the whitened Gauss-Newton Hessian of all variables and ``B = [H^-1]_{X,:}``,
    an observation with whitened Jacobian row(s) ``A`` and right-hand side ``b`` moves X by
    ``B A^T b`` to first order: that 6-vector ([rot, trans]) is its influence.
    ``edge`` (R,6): one per point-to-edge row, ``edge_window`` (R,) its window index and
    ``edge_points`` (R,3) its edge point (lidar0, m: the same point in every window that
    matched it); ``other`` (F,6) / ``other_window`` (F,): the windows' other factors (pose
    prior, hand-eye, between), one per factor.  Priors on X (and freezes) are in H only."""

    edge: np.ndarray
    edge_window: np.ndarray
    edge_points: np.ndarray
    other: np.ndarray
    other_window: np.ndarray


def score_influences(solution: GraphSolution) -> ScoreInfluences:
    """The :class:`ScoreInfluences` of a solution's graph at its values (robust weights
    included).  Dense in the number of variables (O(n^3); n = 6 + 9 per window)."""
    if (solution.graph is None or solution.values is None or solution.factor_windows is None
            or solution.factor_points is None):
        raise FactorInputError("score_influences: the solution carries no graph/values/factor_windows/"
                               "factor_points")
    graph, values = solution.graph, solution.values
    keys = [X_KEY] + [k for k in values.keys() if k != X_KEY]
    offset, n = {}, 0
    for k in keys:
        offset[k] = n
        n += _key_dim(k, values)
    H = np.zeros((n, n))
    lin = []
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        A, b = f.linearize(values).jacobian()
        cols = np.concatenate([np.arange(offset[k], offset[k] + _key_dim(k, values)) for k in f.keys()])
        H[np.ix_(cols, cols)] += A.T @ A
        w = solution.factor_windows[i] if i < len(solution.factor_windows) else None
        if w is not None:
            pts = solution.factor_points[i] if i < len(solution.factor_points) else None
            lin.append((w, cols, A, b, None if pts is None or pts.shape[0] != A.shape[0] else pts))
    E = np.zeros((n, 6))
    E[:6, :6] = np.eye(6)
    try:
        BX = np.linalg.solve(H, E)
    except np.linalg.LinAlgError:
        BX = np.linalg.lstsq(H, E, rcond=None)[0]
    e_inf, e_win, e_pts, o_inf, o_win = [], [], [], [], []
    for w, cols, A, b, pts in lin:
        if pts is None:
            o_inf.append(BX[cols].T @ (A.T @ b))
            o_win.append(w)
        else:
            e_inf.append((A @ BX[cols]) * b[:, None])
            e_win.append(np.full(A.shape[0], w, np.int64))
            e_pts.append(pts)
    cat = (lambda a, shape: np.concatenate(a) if a else np.zeros(shape))
    return ScoreInfluences(cat(e_inf, (0, 6)), cat(e_win, (0,)).astype(np.int64), cat(e_pts, (0, 3)),
                           np.array(o_inf).reshape(-1, 6), np.array(o_win, np.int64))


def edge_cluster_labels(points: np.ndarray, cell_m: float | None = None) -> np.ndarray:
    """Edge cluster of each edge point (M,3, lidar0): with ``cell_m`` None the point itself
    (rows with the same coordinates: one point of the edge cloud), else its cubic cell of
    ``cell_m`` metres (``floor(P / cell_m)``).  Labels (M,) int64, 0..n_clusters-1."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    if cell_m is not None:
        if not np.isfinite(cell_m) or cell_m <= 0:
            raise FactorInputError(f"cell_m: must be a positive number, got {cell_m}")
        P = np.floor(P / float(cell_m))
    if not P.shape[0]:
        return np.zeros(0, np.int64)
    return np.unique(P, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int64)


def _cluster_sum(inf: np.ndarray, labels: np.ndarray, small_sample: bool) -> np.ndarray:
    """``c sum_g (sum_{r in g} inf_r)(...)^T`` over the groups of ``labels``, ``c = G / (G - 1)``."""
    if not labels.size:
        return np.zeros((6, 6))
    _, inv = np.unique(labels, return_inverse=True)
    inv = inv.reshape(-1)
    G = int(inv.max()) + 1
    S = np.zeros((G, 6))
    np.add.at(S, inv, inf)
    c = G / (G - 1.0) if small_sample and G > 1 else 1.0
    return c * (S.T @ S)


def multiway_covariance(inf: ScoreInfluences, edge_labels: np.ndarray | None = None,
                        small_sample: bool = True) -> np.ndarray:
    """Cluster-robust covariance of X from the influences: window-clustered, and with
    ``edge_labels`` ((R,) the edge cluster of each edge row) two-way clustered by windows and
    edge clusters (Cameron, Gelbach & Miller 2011):

        V = V_window + V_edge - V_window&edge,

    each term ``c_G sum_g s_g s_g^T`` over its clusters g (``s_g`` the summed influences,
    ``c_G = G / (G - 1)`` when ``small_sample``); the windows' other factors are in their
    window's cluster and alone in the edge dimension (where they cancel).  Negative
    eigenvalues of V (a finite-sample artefact of the difference) are set to 0."""
    if inf.other.shape[0]:
        win = np.concatenate([inf.edge_window, inf.other_window])
        allinf = np.concatenate([inf.edge, inf.other])
    else:
        win, allinf = inf.edge_window, inf.edge
    if np.unique(win).size < 2:
        raise FactorInputError(f"clustered_covariance: needs at least 2 windows, got {np.unique(win).size}")
    V = _cluster_sum(allinf, win, small_sample)
    if edge_labels is not None:
        e = np.asarray(edge_labels).reshape(-1).astype(np.int64)
        if e.shape[0] != inf.edge.shape[0]:
            raise FactorInputError(f"edge_labels: {e.shape[0]} labels for {inf.edge.shape[0]} edge rows")
        if e.size:
            _, e = np.unique(e, return_inverse=True)
            e = e.reshape(-1)
            pair = inf.edge_window.astype(np.int64) * (int(e.max()) + 1) + e
            V = V + _cluster_sum(inf.edge, e, small_sample) - _cluster_sum(inf.edge, pair, small_sample)
            lam, vec = np.linalg.eigh(0.5 * (V + V.T))
            V = (vec * np.maximum(lam, 0.0)) @ vec.T
    return 0.5 * (V + V.T)


def clustered_covariance(solution: GraphSolution, small_sample: bool = True, edge_clusters=None) -> np.ndarray:
    """Cluster-robust (sandwich) covariance of X: by windows, and with ``edge_clusters`` also
    by edge clusters (two-way, :func:`multiway_covariance`).

    With ``H = sum_f A_f^T A_f`` the whitened Gauss-Newton Hessian of all variables at the
    solution (robust weights included) and ``s_k = sum_{f in window k} A_f^T b_f`` the
    score of window k's factors (edge rows, pose prior, hand-eye, between to it):
    ``Cov = [H^-1 (sum_k s_k s_k^T) H^-1]_XX``, times ``G / (G - 1)`` for G windows when
    ``small_sample``.  Priors on X (and freezes) enter H but no cluster.  It replaces the
    independence assumption of Marginals by independence BETWEEN windows; it needs many
    windows (G >> 6) to be stable and, alone, it cannot see a bias common to all windows.

    ``edge_clusters``: None (windows only), a callable mapping the edge rows' points (R,3,
    lidar0) to labels (R,) (e.g. ``lambda P: edge_cluster_labels(P, 0.1)``), or the labels
    themselves.  The same static edge point P_e is matched in many windows, so an error of its
    placement (or of the event edge it matches, the same physical edge in every window) is
    shared by those windows' rows: the edge dimension sees it, the window dimension cannot.
    Dense in the number of variables (O(n^3); n = 6 + 9 per window).
    """
    inf = score_influences(solution)
    labels = None
    if edge_clusters is not None:
        labels = edge_clusters(inf.edge_points) if callable(edge_clusters) else edge_clusters
    return multiway_covariance(inf, labels, small_sample)


def _key_dim(key: int, values: gtsam.Values) -> int:
    c = gtsam.Symbol(key).chr()
    if c == ord("o"):
        return int(np.asarray(values.atVector(key)).size)
    return 3 if c == ord("r") else 6


def _floored_inverse(info: np.ndarray) -> np.ndarray:
    lam, vec = np.linalg.eigh(info)
    floor = 1e-12 * max(float(lam[-1]), 1e-300)
    return (vec / np.maximum(lam, floor)) @ vec.T


class _WindowBuilder:
    """Turns windows into factors and initial values (shared by batch and incremental)."""

    def __init__(self, intrinsics, options: GraphOptions | None):
        self.intrinsics = as_intrinsics(intrinsics)
        self.options = options or GraphOptions()

    def edge_factor(self, w: Window) -> PointToEdgeFactor:
        o = self.options
        key_l = None if w.lidar_information is None else lidar_key(w.index)
        key_o = None if w.offset_design is None else EDGE_OFFSET_KEY
        return PointToEdgeFactor(X_KEY, key_l, w.points, w.centroids, w.normals, self.intrinsics,
                                 sigma_px=o.sigma_px, loss=o.loss, robust_k=o.robust_k,
                                 min_depth_m=o.min_depth_m, lidar_pose=w.lidar_pose, key_o=key_o,
                                 offset_design=w.offset_design)

    def window_factors(self, w: Window, prev: Window | None, X0: gtsam.Pose3):
        """(factor list, edge factor or None, {key: initial value}) for window ``w``; the edge
        factor comes first in the list, and is absent for a window without associations."""
        o = self.options
        edge = self.edge_factor(w) if len(w.points) else None
        factors = [] if edge is None else [edge.factor]
        init = {}
        # the Window's arrays were validated (and the informations symmetrised) by Window itself: the
        # factors are built from them directly (the same matrices; validating again cost ~0.1 s of the
        # calibrator's ~9 outer rounds)
        if w.lidar_information is not None:
            factors.append(gtsam.PriorFactorPose3(lidar_key(w.index), w.lidar_pose,
                                                  gtsam.noiseModel.Gaussian.Information(w.lidar_information)))
            init[lidar_key(w.index)] = w.lidar_pose
        if w.omega is not None:
            if w.camera_rotation is not None:
                r0 = w.camera_rotation
            else:
                RX = X0.rotation()
                r0 = RX.inverse().compose(w.lidar_pose.rotation()).compose(RX)
            init[rotation_key(w.index)] = r0
            key_l = None if w.lidar_information is None else lidar_key(w.index)
            factors.append(HandEyeFactor(X_KEY, key_l, rotation_key(w.index), sigma_rad=o.hand_eye_sigma_rad,
                                         lidar_pose=w.lidar_pose).factor)
            if w.camera_rotation_information is not None:
                factors.append(gtsam.PriorFactorRot3(rotation_key(w.index), w.camera_rotation,
                                                     gtsam.noiseModel.Gaussian.Information(w.camera_rotation_information)))
            if prev is not None and prev.omega is not None:
                dt = (w.t_ns - prev.t_ns) * 1e-9
                if 0 < dt <= o.max_between_dt_s:
                    # omega_between_measurement on the validated informations, their inverses kept per window
                    meas, info = _omega_between(prev.omega, w.omega, dt, _omega_covariance(prev), _omega_covariance(w))
                    factors.append(gtsam.BetweenFactorRot3(rotation_key(prev.index), rotation_key(w.index), meas,
                                                           gtsam.noiseModel.Gaussian.Information(info)))
        return factors, edge, init


def _omega_covariance(w: Window) -> np.ndarray:
    """``inv(w.omega_information)``, computed once per Window (each is the later and the earlier
    window of a between factor)."""
    cov = w.__dict__.get("_omega_cov")
    if cov is None:
        cov = w.__dict__["_omega_cov"] = np.linalg.inv(w.omega_information)
    return cov


def _values_from(init: dict) -> gtsam.Values:
    v = gtsam.Values()
    for k, val in init.items():
        v.insert(k, val)
    return v


class CalibrationGraph:
    """Batch calibration graph: add windows, then :meth:`solve` (Levenberg-Marquardt).

    ``intrinsics`` = (fx, fy, cx, cy) of the ideal (undistorted) image in pixels.
    ``edge_offset``: ``(start, sigmas)`` (D,) px each, the edge offsets' start value and the
    sigmas of a Gaussian prior there; required when a window has an ``offset_design`` (D columns).
    """

    def __init__(self, intrinsics, options: GraphOptions | None = None, edge_offset=None):
        self._builder = _WindowBuilder(intrinsics, options)
        self.options = self._builder.options
        self.intrinsics = self._builder.intrinsics
        self.windows: dict[int, Window] = {}
        self.edge_offset = None
        if edge_offset is not None:
            try:
                start, sigmas = edge_offset
            except (TypeError, ValueError):
                raise FactorInputError(f"edge_offset: expected (start, sigmas), got {edge_offset!r}") from None
            start = as_array("edge_offset start", start, (-1,))
            sigmas = as_array("edge_offset sigmas", sigmas, (start.size,))
            if start.size < 1 or np.any(sigmas <= 0):
                raise FactorInputError(f"edge_offset: needs >= 1 offset and positive sigmas, got start "
                                       f"{start.tolist()} sigmas {sigmas.tolist()}")
            self.edge_offset = (start, sigmas)

    def add_window(self, window: Window) -> None:
        """Add (or replace, by index) one window."""
        if not isinstance(window, Window):
            raise FactorInputError(f"add_window: expected a Window, got {type(window).__name__}")
        if window.offset_design is not None:
            if self.edge_offset is None:
                raise FactorInputError(f"window {window.index} offset_design: the graph has no edge_offset "
                                       "(start, sigmas)")
            if window.offset_design.shape[1] != self.edge_offset[0].size:
                raise FactorInputError(f"window {window.index} offset_design: {window.offset_design.shape[1]} "
                                       f"columns for {self.edge_offset[0].size} edge offsets")
        self.windows[window.index] = window

    def _ordered(self) -> list:
        return sorted(self.windows.values(), key=lambda w: (w.t_ns, w.index))

    def build(self, initial_X, freeze: str | None = None, x_prior=None):
        """``(graph, initial values, {k: PointToEdgeFactor})`` from X's start value;
        ``self.factor_windows[i]`` is then the window index of factor i (None for priors on X),
        ``self.factor_points[i]`` the (n_rows,3) lidar0 edge points of its rows when it is a
        point-to-edge factor, else None.

        ``freeze``: None, "translation" or "rotation" (stiff factor at ``initial_X``).
        ``x_prior``: optional ``(pose, 6x6 information)`` prior on X; without it the weak
        prior of ``options.x_prior_sigmas`` at ``initial_X`` is used (None = no prior).
        """
        if not self.windows:
            raise FactorInputError("windows: the graph has no windows to solve")
        X0 = as_pose3("initial_X", initial_X)
        graph = gtsam.NonlinearFactorGraph()
        init = {X_KEY: X0}
        edges = {}
        prev = None
        self.factor_windows = []
        self.factor_points = []
        for w in self._ordered():
            factors, edge, wi = self._builder.window_factors(w, prev, X0)
            for pos, f in enumerate(factors):
                graph.add(f)
                self.factor_windows.append(w.index)
                self.factor_points.append(edge.points if edge is not None and pos == 0 else None)
            init.update(wi)
            if edge is not None:
                edges[w.index] = edge
            if w.omega is not None:
                prev = w
        if any(e.key_o is not None for e in edges.values()):
            start, sigmas = self.edge_offset
            init[EDGE_OFFSET_KEY] = start
            graph.add(gtsam.PriorFactorVector(EDGE_OFFSET_KEY, start, gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
        if freeze is not None:
            graph.add(freeze_factor(X_KEY, X0, freeze, self.options.freeze_sigma))
        if x_prior is not None:
            graph.add(pose_prior_factor(X_KEY, x_prior[0], x_prior[1]))
        elif self.options.x_prior_sigmas is not None:
            graph.add(pose_prior_factor(X_KEY, X0, _weak_prior_information(self.options.x_prior_sigmas)))
        self.factor_windows += [None] * (graph.size() - len(self.factor_windows))
        self.factor_points += [None] * (graph.size() - len(self.factor_points))
        return graph, _values_from(init), edges

    def solve(self, initial_X, freeze: str | None = None, x_prior=None, relative_error_tol: float | None = None
              ) -> GraphSolution:
        """Build and solve with Levenberg-Marquardt from ``initial_X`` (Pose3 or 4x4);
        ``relative_error_tol`` overrides ``options.relative_error_tol``.  The solution's
        ``covariance``, ``covariance_from_marginals`` and ``observability`` are computed when first
        read (GTSAM's Marginals at the solution, as before; a caller that never reads them skips it)."""
        graph, values, edges, result, (e0, e1), iterations = self._optimize(initial_X, freeze, x_prior,
                                                                             relative_error_tol)
        sol = _solution(graph, result, edges, self.windows, self.options, e0, iterations, error_final=e1,
                        lazy_marginals=True)
        sol.factor_windows = list(self.factor_windows)
        sol.factor_points = list(self.factor_points)
        sol.freeze = freeze
        return sol

    def _optimize(self, initial_X, freeze, x_prior, relative_error_tol):
        """Build and run Levenberg-Marquardt: (graph, initial values, edge factors, result, (initial error,
        final error), iterations).  Both errors are the optimizer's own (``graph.error`` of its start and
        of its result, computed once by LM): each further ``graph.error`` would run every Python factor
        callback again (~5 ms for 48 windows)."""
        graph, values, edges = self.build(initial_X, freeze, x_prior)
        o = self.options
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(int(o.max_iterations))
        params.setRelativeErrorTol(float(o.relative_error_tol if relative_error_tol is None else relative_error_tol))
        params.setAbsoluteErrorTol(float(o.absolute_error_tol))
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        e0 = float(opt.error())
        result = opt.optimize()
        return graph, values, edges, result, (e0, float(opt.error())), int(opt.iterations())

    def solve_staged(self, initial_X, stages=("rotation", "translation", "all"), x_prior=None) -> GraphSolution:
        """Solve in stages: "rotation" (translation frozen), "translation" (rotation frozen),
        "all"; each starts from the previous X (the frozen stages stop at
        ``options.stage_relative_error_tol`` when set).  The last stage's solution is returned, with
        ``stages`` listing (stage, T_lidar_camera, error_final) of every stage."""
        X = as_pose3("initial_X", initial_X)
        freeze_of = {"rotation": "translation", "translation": "rotation", "all": None}
        history = []
        sol = None
        for i, s in enumerate(stages):
            if s not in freeze_of:
                raise FactorInputError(f"stages: expected 'rotation', 'translation' or 'all', got {s!r}")
            tol = self.options.stage_relative_error_tol if freeze_of[s] is not None else None
            if i < len(stages) - 1:  # only its X goes on: no residuals, marginals, observability
                graph, _v, _e, result, (_e0, e1), _it = self._optimize(X, freeze_of[s], x_prior, tol)
                X = result.atPose3(X_KEY)
                history.append((s, X.matrix().copy(), e1))
                continue
            sol = self.solve(X, freeze=freeze_of[s], x_prior=x_prior, relative_error_tol=tol)
            X = sol.X
            history.append((s, sol.T_lidar_camera.copy(), sol.error_final))
        if sol is None:
            raise FactorInputError("stages: empty")
        sol.stages = history
        return sol


def _x_marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values):
    """(covariance, information, from_marginals) of X: GTSAM's Marginals when the system is
    positive definite, else the dense Schur complement and its eigen-floored inverse."""
    try:
        m = gtsam.Marginals(graph, values)
        cov = np.asarray(m.marginalCovariance(X_KEY))
        info = np.asarray(m.marginalInformation(X_KEY))
        return 0.5 * (cov + cov.T), 0.5 * (info + info.T), True
    except RuntimeError:
        info = x_information(graph, values)
        return _floored_inverse(info), info, False


_LAZY_FIELDS = ("covariance", "covariance_from_marginals", "observability")


class _LazyMarginalsSolution(GraphSolution):
    """A batch :class:`GraphSolution` whose marginal covariance of X and observability report are
    computed on first access (the same computation on the same graph and values as an eager
    solve): the calibrator's outer rounds read them from the deciding and the final solution
    only (Marginals re-linearises every factor: ~12 ms a round for 48 windows)."""

    def __getattr__(self, name):
        pending = self.__dict__.get("_pending_marginals")
        if name in _LAZY_FIELDS and pending is not None:
            graph, result, ell, o = pending
            cov, info, from_marg = _x_marginals(graph, result)
            obs = observability_report(info, cov, ell, o.max_condition, o.max_std_rotation_deg,
                                       o.max_std_translation_m)
            self.__dict__.update(covariance=cov, covariance_from_marginals=from_marg, observability=obs)
            del self.__dict__["_pending_marginals"]
            return self.__dict__[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")


def _solution(graph, result, edges, windows, o: GraphOptions, e0, iterations, error_final=None,
              lazy_marginals: bool = False) -> GraphSolution:
    X = result.atPose3(X_KEY)
    offset = np.asarray(result.atVector(EDGE_OFFSET_KEY)).copy() if result.exists(EDGE_OFFSET_KEY) else None
    residuals, behind, depths = {}, {}, []
    for k, edge in edges.items():
        L = result.atPose3(lidar_key(k)) if edge.key_l is not None else edge.lidar_pose
        d, valid = edge.residuals(X, L, offset if edge.key_o is not None else None)
        residuals[k] = (d, valid)
        behind[k] = int(valid.size - np.count_nonzero(valid))
        T = L.compose(X).matrix()
        z = ((edge.points - T[:3, 3]) @ T[:3, :3])[:, 2]
        depths.append(z[valid])
    dz = np.concatenate(depths) if depths else np.zeros(0)
    ell = o.length_scale_m if o.length_scale_m is not None else (float(np.median(dz)) if dz.size else 1.0)
    if lazy_marginals:
        cov = from_marg = obs = None
    else:
        cov, info, from_marg = _x_marginals(graph, result)
        obs = observability_report(info, cov, ell, o.max_condition, o.max_std_rotation_deg, o.max_std_translation_m)
    lidar_poses = {w.index: (result.atPose3(lidar_key(w.index)).matrix() if result.exists(lidar_key(w.index))
                             else w.lidar_pose.matrix()) for w in windows.values()}
    cam = {w.index: result.atRot3(rotation_key(w.index)).matrix()
           for w in windows.values() if result.exists(rotation_key(w.index))}
    cls = _LazyMarginalsSolution if lazy_marginals else GraphSolution
    sol = cls(
        X=X, T_lidar_camera=X.matrix(), covariance=cov, covariance_from_marginals=from_marg, observability=obs,
        lidar_poses=lidar_poses, camera_rotations=cam, residuals=residuals, behind_camera=behind,
        reprojection=reprojection_stats(residuals.values()), error_initial=e0,
        error_final=float(graph.error(result)) if error_final is None else float(error_final), iterations=iterations,
        values=result, graph=graph, edge_offset=offset)
    if lazy_marginals:
        if not (np.isfinite(ell) and ell > 0):  # the eager path's observability_report raises here
            raise FactorInputError(f"length_scale_m: must be a positive number, got {ell}")
        for name in _LAZY_FIELDS:
            del sol.__dict__[name]
        sol.__dict__["_pending_marginals"] = (graph, result, ell, o)
    return sol


class IncrementalCalibrationGraph:
    """Online refinement with gtsam.ISAM2: :meth:`add_window` as windows arrive,
    :meth:`estimate` / :meth:`covariance` / :meth:`solution` at any time.

    The weak prior on X at ``initial_X`` of ``options.x_prior_sigmas`` makes one window alone a
    solvable system (set it to None only when every window constrains all of X).
    ``relinearize_threshold`` is ISAM2's, ``extra_updates`` the number of additional
    ``update()`` calls after each new window (relinearisation steps towards convergence).
    """

    def __init__(self, intrinsics, initial_X, options: GraphOptions | None = None, *,
                 relinearize_threshold: float = 1e-5, extra_updates: int = 3):
        self._builder = _WindowBuilder(intrinsics, options)
        self.options = self._builder.options
        self.X0 = as_pose3("initial_X", initial_X)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(float(relinearize_threshold))
        params.relinearizeSkip = 1
        self.isam = gtsam.ISAM2(params)
        self.extra_updates = int(extra_updates)
        self.windows: dict[int, Window] = {}
        self._edges: dict[int, PointToEdgeFactor] = {}
        self._edge_index: dict[int, int] = {}
        self._factor_window: dict[int, int | None] = {}
        self._last_t: int | None = None
        self._last_omega: Window | None = None
        self._started = False
        self.x_prior = None
        if self.options.x_prior_sigmas is not None:
            self.x_prior = (self.X0, _weak_prior_information(self.options.x_prior_sigmas))

    def add_window(self, window: Window) -> None:
        """Add one window (a new index, later in time than those already added) and update."""
        if not isinstance(window, Window):
            raise FactorInputError(f"add_window: expected a Window, got {type(window).__name__}")
        if window.index in self.windows:
            raise FactorInputError(f"window index {window.index}: already added; use replace_association")
        if window.offset_design is not None:
            raise FactorInputError(f"window {window.index} offset_design: edge offsets are for batch graphs only "
                                   "(CalibrationGraph)")
        if self._last_t is not None and window.t_ns < self._last_t:
            raise FactorInputError(f"window {window.index}: t_ns {window.t_ns} is earlier than the last "
                                   f"window's {self._last_t}")
        graph = gtsam.NonlinearFactorGraph()
        init = {}
        Xcur = self.X0 if not self._started else self.isam.calculateEstimatePose3(X_KEY)
        if not self._started:
            init[X_KEY] = self.X0
            if self.x_prior is not None:
                graph.add(pose_prior_factor(X_KEY, *self.x_prior))
        prev = self._last_omega
        factors, edge, wi = self._builder.window_factors(window, prev, Xcur)
        first_edge_pos = graph.size()
        for f in factors:
            graph.add(f)
        init.update(wi)
        res = self._isam_update(f"adding window {window.index}", graph, _values_from(init))
        new_idx = list(res.getNewFactorsIndices())
        for pos, fi in enumerate(new_idx):
            self._factor_window[int(fi)] = window.index if pos >= first_edge_pos else None
        self._started = True
        if edge is not None:
            self._edge_index[window.index] = int(res.getNewFactorsIndices()[first_edge_pos])
            self._edges[window.index] = edge
        self.windows[window.index] = window
        self._last_t = window.t_ns
        if window.omega is not None:
            self._last_omega = window
        self.update(self.extra_updates)

    def replace_association(self, index: int, points, centroids, normals) -> None:
        """Swap window ``index``'s point-to-edge rows for a new association (outer loop)."""
        if index not in self.windows:
            raise FactorInputError(f"replace_association: no window with index {index}")
        w = self.windows[index]
        nw = Window(w.index, w.t_ns, points, centroids, normals, w.lidar_pose, w.lidar_information,
                    w.omega, w.omega_information, w.camera_rotation, w.camera_rotation_information)
        graph = gtsam.NonlinearFactorGraph()
        edge = self._builder.edge_factor(nw) if len(nw.points) else None
        if edge is not None:
            graph.add(edge.factor)
        remove = [self._edge_index.pop(index)] if index in self._edge_index else []
        res = self._isam_update(f"replacing window {index}'s association", graph, gtsam.Values(), remove)
        self._edges.pop(index, None)
        for fi in remove:
            self._factor_window.pop(fi, None)
        if edge is not None:
            self._edge_index[index] = int(res.getNewFactorsIndices()[0])
            self._factor_window[self._edge_index[index]] = index
            self._edges[index] = edge
        self.windows[index] = nw
        self.update(self.extra_updates)

    def update(self, n: int = 1) -> None:
        """Run ``n`` more ISAM2 updates (relinearisation steps) without new data."""
        for _ in range(int(n)):
            self._isam_update("relinearising")

    def _isam_update(self, what: str, *args):
        try:
            return self.isam.update(*args)
        except RuntimeError as exc:
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            raise FactorInputError(
                f"iSAM2 failed while {what}: {' '.join(lines[:2]) or repr(exc)} "
                "(an unconstrained variable? keep options.x_prior_sigmas set)") from None

    def estimate(self) -> np.ndarray:
        """Current ``T_lidar_camera`` (4x4)."""
        self._need_data()
        return self.isam.calculateEstimatePose3(X_KEY).matrix()

    def covariance(self) -> np.ndarray:
        """Current 6x6 marginal covariance of X ([rot, trans], right perturbation)."""
        self._need_data()
        return np.asarray(self.isam.marginalCovariance(X_KEY))

    def solution(self) -> GraphSolution:
        """Current estimate with covariance, observability and residuals (as the batch solve)."""
        self._need_data()
        graph = self.isam.getFactorsUnsafe()
        result = self.isam.calculateEstimate()
        sol = _solution(graph, result, self._edges, self.windows, self.options, float("nan"), 0)
        sol.factor_windows = [self._factor_window.get(i) for i in range(graph.size())]
        points = {fi: self._edges[k].points for k, fi in self._edge_index.items()}
        sol.factor_points = [points.get(i) for i in range(graph.size())]
        return sol

    def _need_data(self):
        if not self._started:
            raise FactorInputError("incremental graph: no window added yet")
