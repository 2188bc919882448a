"""Motion stage, LiDAR side: deskew scans with the camera's rotation and register them
to the static cloud by Generalized-ICP (paper III-D, Eq. 5).

Frames and units
----------------
* ``lidar0``: the LiDAR frame during the static stage (the static cloud P_s lives there).
* ``lidark``: the LiDAR frame at an event-window centre ``t_k``.
* ``X = T_lidar_camera`` (4x4): maps camera points into the LiDAR frame.
* ``omega`` (rad/s): the camera's angular velocity in the camera (body) frame, the
  convention of :mod:`evlcal.service.cmax`: a static point's camera coordinates obey
  ``X_c(t_k) = Exp(omega (t_j - t_k)) X_c(t_j)``.
* The registered pose is ``T_lidar0_lidark`` (4x4): the LiDAR at ``t_k`` in the static
  frame; its 6x6 information matrix is in GTSAM's tangent order [rotation, translation]
  with right perturbation (``T * Exp(d)``), ready for a ``PriorFactorPose3``.

Deskew (Eq. 5): over a window the camera rotates by ``Exp(omega dt)``; carried into the
LiDAR by the extrinsic, ``T_lidark_lidarj = X Exp(omega (t_j - t_k)) X^-1``, so a point
measured at its own time ``t_j`` is moved to ``t_k`` by that transform.  With the
extrinsic's lever arm this is a rotation about the camera centre, not about the LiDAR.

Window rule: the points whose own time lies in ``[t_k - h, t_k + h)`` with ``h`` the
event window's half width; when those are fewer than ``min_points`` the half width
grows (doubling) up to ``max_half_window_ns``, still centred on ``t_k`` and deskewed
with the same ``omega`` (constant angular velocity over the widened window).

Backends: small_gicp (default when installed; 4-10x faster, see benchmarks/RESULTS.md)
and open3d's ``registration_generalized_icp``.  Both see the same preprocessed data.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import RegistrationError
from .recording import LidarPoints, Recording

__all__ = [
    "RegistrationConfig",
    "StaticMap",
    "LidarPose",
    "so3_exp",
    "RotationTrack",
    "deskew",
    "window_points",
    "register_scan",
    "localise_window",
    "map_points",
]


@dataclass
class RegistrationConfig:
    """Parameters of deskew + GICP.  Distances in metres, times in ns."""

    backend: str = "auto"  # "auto" | "small_gicp" | "open3d"
    map_voxel_m: float = 0.05
    scan_voxel_m: float = 0.05
    num_neighbors: int = 20
    max_correspondence_m: float = 0.3
    max_iterations: int = 40
    # convergence: small_gicp's defaults (0.1 deg, 1 mm) stop far above the noise floor
    rotation_epsilon_rad: float = 2e-5
    translation_epsilon_m: float = 1e-4
    min_points: int = 2000
    max_half_window_ns: int = 100_000_000
    # failure detection
    min_fitness: float = 0.6  # fraction of scan points with a map correspondence
    max_rmse_m: float = 0.1  # RMS point-to-map distance of the inliers
    min_information_ratio: float = 1e-3  # smallest / largest eigenvalue, rotation scaled to metres at the scan's RMS range
    max_jump_deg: float = 10.0  # from the initial guess
    max_jump_m: float = 0.5
    # honest covariance: multiplies the a-posteriori covariance (measured on the simulator, see tests)
    covariance_inflation: float = 1.0
    num_threads: int = 1


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, vectorised: rotation vectors (N,3) -> rotation matrices (N,3,3)."""
    w = np.asarray(w, np.float64).reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)
    small = th < 1e-9
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _so3_log(R: np.ndarray) -> np.ndarray:
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-9:
        return 0.5 * v
    return th / (2.0 * np.sin(th)) * v


class RotationTrack:
    """The camera's rotation over time from angular-velocity samples (camera body frame).

    ``times_ns`` (S,) sorted sample times, ``omegas`` (S,3) rad/s; between samples the
    angular velocity is interpolated linearly (held constant outside), and integrated on
    a grid of ``step_ns``.  :meth:`relative` gives ``R_camk_camt`` for any times, the
    rotation with ``X_c(t_k) = R_camk_camt X_c(t)`` for a static point - for a constant
    omega exactly ``Exp(omega (t - t_k))``, the paper's Eq. 2/5.
    """

    def __init__(self, times_ns, omegas, step_ns: int = 1_000_000):
        self.times_ns = np.asarray(times_ns, np.int64).reshape(-1)
        self.omegas = np.asarray(omegas, np.float64).reshape(-1, 3)
        if self.times_ns.size == 0 or self.times_ns.size != self.omegas.shape[0]:
            raise RegistrationError(f"rotation track needs matching times and omegas, got {self.times_ns.size} "
                                    f"times and {self.omegas.shape[0]} omegas")
        if np.any(np.diff(self.times_ns) <= 0):
            raise RegistrationError("rotation track times must be strictly increasing")
        self.step_ns = int(step_ns)
        self._grid_t0: int | None = None
        self._grid_R: np.ndarray | None = None

    @classmethod
    def constant(cls, t_ns: int, omega) -> "RotationTrack":
        return cls([int(t_ns)], [np.asarray(omega, np.float64)])

    def omega_at(self, t_ns) -> np.ndarray:
        t = np.asarray(t_ns, np.float64).reshape(-1)
        ts = self.times_ns.astype(np.float64)
        return np.stack([np.interp(t, ts, self.omegas[:, i]) for i in range(3)], axis=1)

    def _ensure_grid(self, t_lo: int, t_hi: int) -> None:
        if self._grid_t0 is not None and t_lo >= self._grid_t0 and \
                t_hi <= self._grid_t0 + (self._grid_R.shape[0] - 1) * self.step_ns:
            return
        lo = min(t_lo, int(self.times_ns[0])) - self.step_ns
        hi = max(t_hi, int(self.times_ns[-1])) + self.step_ns
        n = int((hi - lo) // self.step_ns) + 2
        tg = lo + self.step_ns * np.arange(n, dtype=np.int64)
        mid = self.omega_at(tg[:-1] + self.step_ns // 2) * (self.step_ns * 1e-9)  # midpoint rule
        steps = so3_exp(mid)
        R = np.empty((n, 3, 3))
        R[0] = np.eye(3)
        for i in range(n - 1):  # a loop over grid steps (ms), never over points
            R[i + 1] = R[i] @ steps[i]
        self._grid_t0, self._grid_R = lo, R

    def absolute(self, t_ns) -> np.ndarray:
        """``R_grid0_camt`` (N,3,3): rotation from the grid origin, interpolated by one Exp."""
        t = np.asarray(t_ns, np.int64).reshape(-1)
        if self.times_ns.size == 1:  # constant omega: exact closed form
            return so3_exp(((t - self.times_ns[0]).astype(np.float64) * 1e-9)[:, None] * self.omegas[0][None])
        self._ensure_grid(int(t.min()), int(t.max()))
        i = np.clip((t - self._grid_t0) // self.step_ns, 0, self._grid_R.shape[0] - 2)
        ti = self._grid_t0 + i * self.step_ns
        frac = so3_exp(self.omega_at(ti + (t - ti) // 2) * ((t - ti).astype(np.float64) * 1e-9)[:, None])
        return self._grid_R[i] @ frac

    def relative(self, t_k: int, t_ns) -> np.ndarray:
        """``R_camk_camt`` (N,3,3) for each time in ``t_ns``."""
        Rk = self.absolute(np.array([t_k]))[0]
        return Rk.T[None] @ self.absolute(t_ns)


def deskew(points: LidarPoints, t_k: int, omega, T_lidar_camera: np.ndarray) -> np.ndarray:
    """Move every point to the window time ``t_k`` (Eq. 5); returns (N,3) float64 in ``lidark``.

    ``omega`` is the window's constant angular velocity (3,) (the paper's model) or a
    :class:`RotationTrack` (angular velocity varying over the window).  With
    ``R_camk_camj`` the camera rotation from the point's time to ``t_k``:
    ``p_k = X R_camk_camj X^-1 p_j = R_X R_camk_camj R_X^T (p_j - t_X) + t_X``.
    """
    X = np.asarray(T_lidar_camera, np.float64)
    R_x, t_x = X[:3, :3], X[:3, 3]
    track = omega if isinstance(omega, RotationTrack) else RotationTrack.constant(t_k, omega)
    R_c = track.relative(int(t_k), points.t)
    R = R_x[None] @ R_c @ R_x.T[None]
    q = points.xyz.astype(np.float64) - t_x
    return np.einsum("nij,nj->ni", R, q) + t_x


def window_points(recording: Recording, t_k: int, half_window_ns: int, config: RegistrationConfig
                  ) -> tuple[LidarPoints, int]:
    """Finite points of ``[t_k - h, t_k + h)``, widening ``h`` (doubling) up to
    ``config.max_half_window_ns`` until ``config.min_points`` are found.  Returns (points, h used)."""
    h = int(max(1, half_window_ns))
    while True:
        pts = recording.points(t_k - h, t_k + h)
        pts = pts[pts.finite()]
        if len(pts) >= config.min_points or h >= config.max_half_window_ns:
            return pts, h
        h = min(2 * h, int(config.max_half_window_ns))


def _backend(config: RegistrationConfig) -> str:
    if config.backend in ("small_gicp", "open3d"):
        return config.backend
    if config.backend != "auto":
        raise RegistrationError(f"registration backend {config.backend!r} is not one of auto, small_gicp, open3d")
    try:
        import small_gicp  # noqa: F401
        return "small_gicp"
    except ImportError:
        return "open3d"


def _adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint of a pose in [rot, trans] order: Exp(Ad d) T = T Exp(d)."""
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = tx @ R
    return A


class StaticMap:
    """The static cloud P_s, preprocessed ONCE for registration (voxel downsampling,
    per-point covariances, kd-tree).  ``xyz`` (N,3) metres in ``lidar0``."""

    def __init__(self, xyz: np.ndarray, config: RegistrationConfig | None = None):
        self.config = config or RegistrationConfig()
        xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
        xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
        if xyz.shape[0] < 100:
            raise RegistrationError(f"static cloud has only {xyz.shape[0]} finite points; registration needs a dense map")
        self.backend = _backend(self.config)
        if self.backend == "small_gicp":
            import small_gicp

            self._cloud, self._tree = small_gicp.preprocess_points(
                xyz, downsampling_resolution=self.config.map_voxel_m, num_neighbors=self.config.num_neighbors,
                num_threads=self.config.num_threads)
            self.size = self._cloud.size()
        else:
            import open3d as o3d

            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
            pc = pc.voxel_down_sample(self.config.map_voxel_m)
            pc.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(self.config.num_neighbors))
            self._cloud = pc
            self.size = len(pc.points)


@dataclass
class LidarPose:
    """Result of localising one window: ``T_lidar0_lidark`` with its information.

    ``information`` is 6x6 in [rot, trans], right perturbation; ``ok`` is False when the
    registration was judged failed (``reason`` says why) - then do not use the pose.
    """

    t_k: int
    T_lidar0_lidark: np.ndarray
    information: np.ndarray
    ok: bool
    reason: str = ""
    fitness: float = 0.0
    rmse_m: float = float("nan")
    num_points: int = 0
    half_window_ns: int = 0
    diagnostics: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"t_ns": int(self.t_k), "T_lidar0_lidark": self.T_lidar0_lidark.tolist(),
                "information": self.information.tolist(), "ok": bool(self.ok), "reason": self.reason,
                "fitness": float(self.fitness), "rmse_m": float(self.rmse_m), "num_points": int(self.num_points),
                "half_window_ns": int(self.half_window_ns)}


def _map_arrays(map_: StaticMap) -> tuple[np.ndarray, np.ndarray]:
    """Downsampled map points (M,3) and unit normals (M,3), whatever the backend."""
    if map_.backend == "small_gicp":
        return np.asarray(map_._cloud.points())[:, :3], np.asarray(map_._cloud.normals())[:, :3]
    pc = map_._cloud
    if not pc.has_normals():
        import open3d as o3d

        pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(map_.config.num_neighbors))
    return np.asarray(pc.points), np.asarray(pc.normals)


def map_points(map_: StaticMap) -> np.ndarray:
    """The map's voxel-downsampled points (M,3) float64, ``lidar0`` frame."""
    return np.ascontiguousarray(_map_arrays(map_)[0], np.float64)


def _nearest(map_: StaticMap, xyz_in_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of and distance to the nearest downsampled map point for each point."""
    if map_.backend == "small_gicp":
        idx, sq = map_._tree.batch_nearest_neighbor_search(np.ascontiguousarray(xyz_in_map),
                                                            num_threads=map_.config.num_threads)
        return np.asarray(idx, np.int64).reshape(-1), np.sqrt(np.asarray(sq, np.float64).reshape(-1))
    import open3d as o3d

    if getattr(map_, "_nns", None) is None:
        map_._nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.asarray(map_._cloud.points)))
        map_._nns.knn_index()
    idx, sq = map_._nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(xyz_in_map)), 1)
    return idx.numpy().reshape(-1).astype(np.int64), np.sqrt(sq.numpy().reshape(-1).astype(np.float64))


def point_to_plane_information(src_xyz: np.ndarray, T: np.ndarray, map_xyz: np.ndarray, map_normals: np.ndarray,
                               idx: np.ndarray, inlier: np.ndarray) -> tuple[np.ndarray, float, int]:
    """Fisher information (6x6, [rot, trans], right perturbation) of the pose ``T`` from the
    point-to-plane residuals ``r_i = n_i . (T p_i - q_i)`` of the inlier correspondences,
    with the residual variance estimated from the same residuals.  Returns (info, sigma^2, n)."""
    p = src_xyz[inlier]
    q = map_xyz[idx[inlier]]
    n = map_normals[idx[inlier]]
    R, t = T[:3, :3], T[:3, 3]
    r = np.einsum("ij,ij->i", n, p @ R.T + t - q)
    # T Exp([w, v]) p = R (p + w x p + v) + t  ->  dr/dw = (R^T n) x p ... = -(n^T R [p]x), dr/dv = n^T R
    nr = n @ R  # rows: (R^T n_i)^T
    J = np.concatenate([np.cross(p, nr), nr], axis=1)
    m = r.shape[0]
    sigma2 = float(np.sum(r * r) / max(1, m - 6))
    info = (J.T @ J) / max(sigma2, 1e-12)
    return 0.5 * (info + info.T), sigma2, m


def register_scan(map_: StaticMap, scan_xyz: np.ndarray, init_T_lidar0_lidark: np.ndarray, t_k: int = 0
                  ) -> LidarPose:
    """GICP of a deskewed scan (``lidark`` frame, (N,3)) against the static map.

    The information matrix is the point-to-plane Fisher information at the solution, with
    the residual variance estimated from the residuals themselves (the same computation for
    both backends), divided by ``covariance_inflation`` for what it does not model.
    """
    cfg = map_.config
    scan_xyz = np.asarray(scan_xyz, np.float64)
    init = np.asarray(init_T_lidar0_lidark, np.float64)
    if scan_xyz.shape[0] < 50:
        return LidarPose(t_k, init.copy(), np.zeros((6, 6)), False, f"only {scan_xyz.shape[0]} points in the window",
                         num_points=int(scan_xyz.shape[0]))
    if map_.backend == "small_gicp":
        import small_gicp

        src, _ = small_gicp.preprocess_points(scan_xyz, downsampling_resolution=cfg.scan_voxel_m,
                                              num_neighbors=cfg.num_neighbors, num_threads=cfg.num_threads)
        res = small_gicp.align(map_._cloud, src, map_._tree, init_T_target_source=init, registration_type="GICP",
                               max_correspondence_distance=cfg.max_correspondence_m, num_threads=cfg.num_threads,
                               max_iterations=cfg.max_iterations, rotation_epsilon=cfg.rotation_epsilon_rad,
                               translation_epsilon=cfg.translation_epsilon_m)
        T = np.asarray(res.T_target_source, np.float64)
        converged = bool(res.converged)
        src_pts = np.asarray(src.points())[:, :3]
    else:
        import open3d as o3d

        reg = o3d.pipelines.registration
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan_xyz)).voxel_down_sample(cfg.scan_voxel_m)
        src.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(cfg.num_neighbors))
        res = reg.registration_generalized_icp(
            src, map_._cloud, cfg.max_correspondence_m, init,
            reg.TransformationEstimationForGeneralizedICP(),
            reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=cfg.max_iterations))
        T = np.asarray(res.transformation, np.float64)
        converged = True
        src_pts = np.asarray(src.points)
    # fitness, RMSE and information measured the same way for both backends
    map_xyz, map_n = _map_arrays(map_)
    in_map = src_pts @ T[:3, :3].T + T[:3, 3]
    idx, d = _nearest(map_, in_map)
    inl = d < cfg.max_correspondence_m
    fitness = float(inl.mean()) if d.size else 0.0
    rmse = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
    if inl.sum() > 6:
        info, sigma2, n_inl = point_to_plane_information(src_pts, T, map_xyz, map_n, idx, inl)
        info = info / cfg.covariance_inflation
    else:
        info, sigma2 = np.zeros((6, 6)), float("nan")
    # failure detection
    dT = np.linalg.inv(init) @ T
    jump_deg = float(np.degrees(np.linalg.norm(_so3_log(dT[:3, :3]))))
    jump_m = float(np.linalg.norm(dT[:3, 3]))
    # conditioning in comparable units: rotation scaled by the scan's RMS range (rad -> m)
    scale = np.concatenate([np.full(3, 1.0 / max(1e-3, float(np.sqrt(np.mean(np.sum(src_pts ** 2, 1)))))), np.ones(3)])
    info_m = info * scale[:, None] * scale[None, :]
    eig = np.linalg.eigvalsh(info_m) if np.all(np.isfinite(info_m)) else np.array([0.0, 1.0])
    ratio = float(eig[0] / eig[-1]) if eig[-1] > 0 else 0.0
    reasons = []
    if not converged:
        reasons.append("GICP did not converge")
    if fitness < cfg.min_fitness:
        reasons.append(f"low fitness {fitness:.2f} < {cfg.min_fitness}")
    if rmse > cfg.max_rmse_m:
        reasons.append(f"large residual rmse {rmse:.3f} m > {cfg.max_rmse_m}")
    if ratio < cfg.min_information_ratio:
        reasons.append(f"degenerate geometry (information eigenvalue ratio {ratio:.1e})")
    if jump_deg > cfg.max_jump_deg or jump_m > cfg.max_jump_m:
        reasons.append(f"moved {jump_deg:.1f} deg / {jump_m:.2f} m from the initial guess")
    return LidarPose(t_k, T, info, not reasons, "; ".join(reasons), fitness, rmse, int(scan_xyz.shape[0]),
                     diagnostics={"inliers": int(inl.sum()), "plane_sigma_m": float(np.sqrt(sigma2)), "jump_deg": jump_deg, "jump_m": jump_m,
                                  "information_ratio": ratio, "backend": map_.backend})


def localise_window(recording: Recording, map_: StaticMap, t_k: int, half_window_ns: int, omega: np.ndarray,
                    T_lidar_camera: np.ndarray, init_T_lidar0_lidark: np.ndarray, *, deskew_points: bool = True
                    ) -> LidarPose:
    """Points of the window around ``t_k``, deskewed with ``omega`` and the extrinsic, registered to the map."""
    pts, h = window_points(recording, t_k, half_window_ns, map_.config)
    xyz = deskew(pts, t_k, omega, T_lidar_camera) if deskew_points else pts.xyz.astype(np.float64)
    pose = register_scan(map_, xyz, init_T_lidar0_lidark, t_k)
    pose.half_window_ns = h
    return pose
