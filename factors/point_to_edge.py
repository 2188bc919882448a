"""Point-to-edge factor (paper III-E, Eqs. 6-8): LiDAR edge points against event edges.

Frames and units
----------------
* ``P_i`` (N,3), metres: edge points of the static cloud, in the ``lidar0`` frame (the
  LiDAR during the static stage).
* ``X = T_lidar_camera`` (Pose3): maps camera points into the LiDAR frame.
* ``L_k = T_lidar0_lidark`` (Pose3): the LiDAR at window time ``t_k`` in ``lidar0``.
* The camera at ``t_k`` therefore sits at ``T_lidar0_camk = L_k * X`` and a point reaches
  the camera as ``p_c = (L_k X)^-1 P_i = R^T (P_i - t)`` with ``(R, t)`` of ``L_k X``
  (OpenCV camera frame: x right, y down, z forward).
* ``u_i = K pi(p_c)`` in pixels of the IDEAL (undistorted) pinhole image,
  ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
* ``c_i`` (N,2) and ``n_i`` (N,2): centroid and unit normal of the m nearest edge event
  pixels of the sharp image, in the same undistorted pixels (computed by the association
  stage).  Residual (Eq. 7): ``d_i = <n_i, u_i - c_i>`` in pixels.

Jacobians: GTSAM tangent order [rotation(3), translation(3)], right perturbation
(``T.retract(xi) = T * Exp(xi)``).  For ``T = L X``:
``d p_c / d xi_T = [ [p_c]x , -I ]``; perturbing X on the right perturbs T on the right
by the same vector, so ``J_X = J_T``; perturbing L gives ``L Exp(xi) X = T Exp(Ad(X^-1) xi)``,
so ``J_L = J_T Ad(X^-1)``.  With ``g_i = n_i^T d u / d p_c`` (a 3-vector) a row of ``J_T``
is ``[g_i x p_c , -g_i]``.

Points behind the camera (``z <= min_depth_m``) get a zero residual and zero Jacobian
rows: the row count never changes (GTSAM segfaults on a wrong row count), and the number
of such rows of the last evaluation is in :attr:`PointToEdgeFactor.behind_count`.

Robust loss: ONE ``gtsam.CustomFactor`` holds all N rows with an isotropic noise of
``sigma_px`` (default 1 px) wrapped in a per-row M-estimator
(``ReweightScheme.Scalar``; the default Block scheme would give one weight to the whole
window).  ``loss="cauchy"`` (default) with ``robust_k = 1.5`` (in units of ``sigma_px``:
a row 1.5 sigma off gets weight 1/2, a 15-sigma outlier about 1/100); ``"huber"`` and
``"none"`` are the alternatives.

Edge offsets (optional): ``key_o`` on a vector variable ``o`` (D,) in pixels and an
``offset_design`` (N,D) of per-row regressors make the residual ``d_i = <n_i, u_i - c_i> -
a_i . o``, i.e. the centroid moved by ``(a_i . o) n_i``: shifts of the event edges that the
extrinsic does not explain (the calibrator's event lag and dark-side offset, a_i = [s_i,
sign(p_i) s_i]).  The Jacobian wrt ``o`` is ``-a_i`` (zero rows behind the camera).

Holding parts fixed: pass ``key_l=None`` and a constant ``lidar_pose`` for a factor on X
alone (the LiDAR poses given as constants).  Rotation-only or translation-only stages are
obtained in :mod:`evlcal.factors.graph` with a stiff 3-row prior on the frozen half of X.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from ._checks import as_array, as_intrinsics, as_pose3
from .errors import FactorInputError

__all__ = [
    "DEFAULT_MIN_DEPTH_M",
    "PointToEdgeFactor",
    "ReprojectionStats",
    "camera_points",
    "point_to_edge_jacobian",
    "point_to_edge_residuals",
    "reprojection_stats",
    "robust_noise",
]

DEFAULT_MIN_DEPTH_M = 0.05
"""Points with camera depth ``z <= 0.05 m`` count as behind the camera."""


def _matrix(name: str, T) -> np.ndarray:
    return as_pose3(name, T).matrix()


def camera_points(T_lidar0_camk, points: np.ndarray) -> np.ndarray:
    """``p_c = T_lidar0_camk^-1 P`` for points (N,3) in lidar0: camera-frame points (N,3), m."""
    m = _matrix("T_lidar0_camk", T_lidar0_camk)
    R, t = m[:3, :3], m[:3, 3]
    return (np.asarray(points, dtype=np.float64) - t) @ R


def _check_inputs(points, centroids, normals):
    P = as_array("points", points, (-1, 3))
    n = P.shape[0]
    if n == 0:
        raise FactorInputError("points: a point-to-edge factor needs at least one point, got 0")
    C = as_array("centroids", centroids, (n, 2))
    Nm = as_array("normals", normals, (n, 2))
    norm = np.linalg.norm(Nm, axis=1)
    if np.any(norm < 1e-9):
        i = int(np.argmin(norm))
        raise FactorInputError(f"normals: row {i} has zero length ({Nm[i].tolist()})")
    return P, C, Nm / norm[:, None]


class _Columns:
    """A factor's constant inputs as contiguous columns (and the normals scaled by fx, fy),
    prepared once: the callback then runs on 1-D arrays (the same arithmetic, in the same
    order, as on the (N,2) arrays: results identical to the last bit)."""

    __slots__ = ("P", "c0", "c1", "n0", "n1", "n0fx", "n1fy", "n")

    def __init__(self, P, C, Nm, K):
        fx, fy = K[0], K[1]
        self.P = np.ascontiguousarray(P, np.float64)
        self.c0, self.c1 = np.ascontiguousarray(C[:, 0]), np.ascontiguousarray(C[:, 1])
        self.n0, self.n1 = np.ascontiguousarray(Nm[:, 0]), np.ascontiguousarray(Nm[:, 1])
        self.n0fx, self.n1fy = self.n0 * fx, self.n1 * fy
        self.n = int(self.P.shape[0])


def _rows(T: np.ndarray, P, C, Nm, K, min_depth, with_jacobian: bool):
    """Residuals (N,), J wrt right perturbation of T (N,6) or None, valid mask (N,)."""
    return _rows_cols(T, _Columns(P, C, Nm, K), K, min_depth, with_jacobian)


def _rows_cols(T: np.ndarray, cols: _Columns, K, min_depth, with_jacobian: bool):
    """:func:`_rows` on prepared columns (the factor's callback: ~2x fewer numpy calls)."""
    fx, fy, cx, cy = K
    R, t = T[:3, :3], T[:3, 3]
    pc = (cols.P - t) @ R
    z = pc[:, 2]
    valid = z > min_depth
    all_valid = bool(valid.all())
    zs = z if all_valid else np.where(valid, z, 1.0)
    p0, p1 = pc[:, 0], pc[:, 1]
    xn, yn = p0 / zs, p1 / zs
    u = fx * xn + cx
    v = fy * yn + cy
    d = cols.n0 * (u - cols.c0) + cols.n1 * (v - cols.c1)
    if not all_valid:
        d = np.where(valid, d, 0.0)
    if not with_jacobian:
        return d, None, valid
    # g = n^T du/dp_c, du/dp_c = [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]]; J = [g x p_c, -g]
    a, b = cols.n0fx / zs, cols.n1fy / zs
    g2 = -(a * xn + b * yn)
    J = np.empty((cols.n, 6))
    np.multiply(b, z, out=J[:, 0])  # the cross product as numpy.cross computes it
    J[:, 0] -= g2 * p1
    np.multiply(g2, p0, out=J[:, 1])
    J[:, 1] -= a * z
    np.multiply(a, p1, out=J[:, 2])
    J[:, 2] -= b * p0
    np.negative(a, out=J[:, 3])
    np.negative(b, out=J[:, 4])
    np.negative(g2, out=J[:, 5])
    if not all_valid:
        J[~valid] = 0.0
    return d, J, valid


def point_to_edge_residuals(T_lidar0_camk, points, centroids, normals, intrinsics,
                            min_depth_m: float = DEFAULT_MIN_DEPTH_M):
    """Residuals ``d_i = <n_i, K pi(T^-1 P_i) - c_i>`` in pixels.

    ``T_lidar0_camk`` (Pose3 or 4x4) is ``L_k * X``.  Returns ``(d, valid)``: d (N,) float64
    with 0 where the point is behind the camera, and the boolean mask of points in front.
    """
    P, C, Nm = _check_inputs(points, centroids, normals)
    d, _, valid = _rows(_matrix("T_lidar0_camk", T_lidar0_camk), P, C, Nm,
                        as_intrinsics(intrinsics), float(min_depth_m), False)
    return d, valid


def point_to_edge_jacobian(T_lidar0_camk, points, centroids, normals, intrinsics,
                           min_depth_m: float = DEFAULT_MIN_DEPTH_M):
    """``(d, J, valid)``: residuals (N,), Jacobian (N,6) wrt the right perturbation of
    ``T_lidar0_camk`` in [rot, trans] order (zero rows behind the camera), mask (N,)."""
    P, C, Nm = _check_inputs(points, centroids, normals)
    return _rows(_matrix("T_lidar0_camk", T_lidar0_camk), P, C, Nm,
                 as_intrinsics(intrinsics), float(min_depth_m), True)


def robust_noise(n_rows: int, sigma_px: float = 1.0, loss: str = "cauchy", robust_k: float = 1.5):
    """Isotropic ``sigma_px`` noise over ``n_rows`` rows with a per-row (Scalar) M-estimator.

    ``robust_k`` is in units of ``sigma_px``; ``loss`` is ``"cauchy"``, ``"huber"`` or ``"none"``.
    """
    if not np.isfinite(sigma_px) or sigma_px <= 0:
        raise FactorInputError(f"sigma_px: must be a positive number, got {sigma_px}")
    base = gtsam.noiseModel.Isotropic.Sigma(int(n_rows), float(sigma_px))
    if loss == "none":
        return base
    if not np.isfinite(robust_k) or robust_k <= 0:
        raise FactorInputError(f"robust_k: must be a positive number, got {robust_k}")
    scalar = gtsam.noiseModel.mEstimator.Base.ReweightScheme.Scalar
    if loss == "cauchy":
        m = gtsam.noiseModel.mEstimator.Cauchy.Create(float(robust_k), scalar)
    elif loss == "huber":
        m = gtsam.noiseModel.mEstimator.Huber.Create(float(robust_k), scalar)
    else:
        raise FactorInputError(f"loss: expected 'cauchy', 'huber' or 'none', got {loss!r}")
    return gtsam.noiseModel.Robust.Create(m, base)


class PointToEdgeFactor:
    """One window's point-to-edge rows as a single ``gtsam.CustomFactor``.

    Keys ``(key_x, key_l)`` on ``X`` and ``L_k``; with ``key_l=None`` the factor is on X
    alone and ``lidar_pose`` (Pose3 or 4x4 ``T_lidar0_lidark``) is a constant.  With
    ``key_o`` and ``offset_design`` (N,D) the factor is also on the edge offsets ``o`` (a
    vector variable, px; keys ``(key_x[, key_l], key_o)``).  The GTSAM factor is
    :attr:`factor`; :attr:`behind_count` is the number of rows behind the camera at the last
    evaluation.  All arrays are copied.
    """

    def __init__(self, key_x: int, key_l: int | None, points, centroids, normals, intrinsics,
                 *, sigma_px: float = 1.0, loss: str = "cauchy", robust_k: float = 1.5,
                 min_depth_m: float = DEFAULT_MIN_DEPTH_M, lidar_pose=None, key_o: int | None = None,
                 offset_design=None):
        self.points, self.centroids, self.normals = (np.array(a) for a in _check_inputs(points, centroids, normals))
        if (key_o is None) != (offset_design is None):
            raise FactorInputError("offset_design: give both key_o and offset_design, or neither")
        self.key_o = None if key_o is None else int(key_o)
        self.offset_design = None if offset_design is None else \
            np.ascontiguousarray(as_array("offset_design", offset_design, (self.points.shape[0], -1)))
        self.intrinsics = as_intrinsics(intrinsics)
        self.min_depth_m = float(min_depth_m)
        self.key_x, self.key_l = int(key_x), (None if key_l is None else int(key_l))
        if self.key_l is None:
            if lidar_pose is None:
                raise FactorInputError("lidar_pose: required when key_l is None (factor on X alone)")
            self.lidar_pose = as_pose3("lidar_pose", lidar_pose)
        else:
            self.lidar_pose = None
        self.n_rows = int(self.points.shape[0])
        self._cols = _Columns(self.points, self.centroids, self.normals, self.intrinsics)
        self.noise = robust_noise(self.n_rows, sigma_px, loss, robust_k)
        self.behind_count = 0
        keys = [self.key_x] if self.key_l is None else [self.key_x, self.key_l]
        if self.key_o is not None:
            keys.append(self.key_o)
        self.factor = gtsam.CustomFactor(self.noise, keys, self._evaluate)

    def _poses(self, values: gtsam.Values):
        X = values.atPose3(self.key_x)
        L = self.lidar_pose if self.key_l is None else values.atPose3(self.key_l)
        return X, L

    def residuals(self, X, L=None, offset=None):
        """``(d, valid)`` at ``X`` (and ``L``, default the constant lidar_pose; ``offset`` (D,) px
        the edge offsets, required when the factor has them), numpy only."""
        X = as_pose3("X", X)
        L = self.lidar_pose if L is None else as_pose3("L", L)
        if L is None:
            raise FactorInputError("L: this factor has no constant lidar_pose; pass L")
        d, _, valid = _rows_cols(L.compose(X).matrix(), self._cols, self.intrinsics, self.min_depth_m, False)
        if self.key_o is not None:
            if offset is None:
                raise FactorInputError("offset: this factor has edge offsets; pass their values")
            d = self._offset_rows(d, valid, as_array("offset", offset, (self.offset_design.shape[1],)))
        return d, valid

    def _offset_rows(self, d, valid, o):
        """``d - A o`` on the rows in front of the camera (the others stay 0)."""
        shift = self.offset_design @ o
        return d - (shift if valid.all() else np.where(valid, shift, 0.0))

    def _evaluate(self, this: gtsam.CustomFactor, values: gtsam.Values, H):
        X, L = self._poses(values)
        T = L.compose(X).matrix()
        want_h = H is not None
        d, J, valid = _rows_cols(T, self._cols, self.intrinsics, self.min_depth_m, want_h)
        self.behind_count = int(self.n_rows - np.count_nonzero(valid))
        if self.key_o is not None:
            d = self._offset_rows(d, valid, np.asarray(values.atVector(self.key_o)))
        if want_h:
            H[0] = J
            if self.key_l is not None:
                H[1] = J @ X.inverse().AdjointMap()
            if self.key_o is not None:
                Jo = -self.offset_design
                H[1 if self.key_l is None else 2] = Jo if valid.all() else np.where(valid[:, None], Jo, 0.0)
        return d


@dataclass(frozen=True)
class ReprojectionStats:
    """Point-to-edge distance statistics in pixels over the points in front of the camera
    (``ppre_px`` is the paper's per-point reprojection error: the mean |d|)."""

    n_points: int
    n_behind: int
    ppre_px: float
    median_px: float
    rmse_px: float
    p90_px: float


def reprojection_stats(residual_arrays) -> ReprojectionStats:
    """Statistics of ``|d|`` from an iterable of ``(d, valid)`` pairs (e.g. per window)."""
    ds, nb = [], 0
    for d, valid in residual_arrays:
        d = np.asarray(d, dtype=np.float64)
        valid = np.asarray(valid, dtype=bool)
        ds.append(np.abs(d[valid]))
        nb += int(valid.size - np.count_nonzero(valid))
    a = np.concatenate(ds) if ds else np.zeros(0)
    if a.size == 0:
        nan = float("nan")
        return ReprojectionStats(0, nb, nan, nan, nan, nan)
    return ReprojectionStats(int(a.size), nb, float(a.mean()), float(np.median(a)),
                             float(np.sqrt(np.mean(a**2))), float(np.percentile(a, 90)))
