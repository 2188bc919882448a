"""Point-to-edge association (paper III-E, Fig. 5): LiDAR edge points to sharp event edges.

For one event window k: each edge point ``P_i`` (static frame ``lidar0``) is carried into
the camera at ``t_k`` by ``T_camk_lidar0 = (L_k X)^-1`` (``L_k = T_lidar0_lidark``,
``X = T_lidar_camera``), projected with the ideal pinhole ``K`` into *undistorted pixels*
(the coordinates of the sharp event image I_k), and matched to the ``m`` nearest edge
event pixels of I_k: their centroid ``c_i`` and the unit normal ``n_i`` of their
principal line give the residual ``d_i = <n_i, u_i - c_i>`` (pixels).

A match is rejected when
* the point is behind the camera or outside the image;
* it is hidden from the camera by a nearer surface of the static cloud (z-buffer seen
  from the camera at ``t_k`` under the current extrinsic);
* its ``m`` neighbours are not within ``gate_px`` (the gate shrinks over the outer
  rounds of the calibrator, coarse to fine);
* the neighbourhood is not line-like (ratio of PCA eigenvalues);
* the LiDAR edge direction, projected into the image, disagrees with the event edge
  direction by more than ``max_angle_deg``.

All vectorised; nearest neighbours through small_gicp's kd-tree (built once per window: :class:`EventIndex`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import CalibrationError

__all__ = ["AssociationConfig", "Association", "EventIndex", "camera_points", "project_pinhole", "zbuffer_visible",
           "image_flow", "associate"]


@dataclass
class AssociationConfig:
    m: int = 10  # nearest edge event pixels per point
    gate_px: float = 8.0  # every one of the m neighbours within this distance
    max_line_ratio: float = 0.15  # lambda_min / lambda_max of the neighbourhood scatter
    max_angle_deg: float = 30.0  # LiDAR vs event edge direction
    min_depth_m: float = 0.3
    margin_px: float = 2.0
    zbuffer_cell_px: int = 2  # z-buffer resolution (undistorted pixels per cell)
    zbuffer_tolerance: float = 0.05  # hidden when depth > zbuf * (1 + tol) + 0.05 m
    direction_step_m: float = 0.05  # finite step along the 3D edge direction


@dataclass
class Association:
    """Correspondences of one window.  ``index`` into the edge cloud; ``c``/``n`` (N,2)
    undistorted pixels / unit normals; ``u`` the projections used; ``residual`` d_i (px);
    ``polarity`` (N,) the mean event polarity of the m matched edge pixels when the
    :class:`EventIndex` holds one (None otherwise; :mod:`.event_polarity`)."""

    index: np.ndarray
    c: np.ndarray
    n: np.ndarray
    u: np.ndarray
    residual: np.ndarray
    counts: dict = field(default_factory=dict)
    polarity: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.index.shape[0])


def camera_points(P_lidar0: np.ndarray, T_lidar0_lidark: np.ndarray, T_lidar_camera: np.ndarray) -> np.ndarray:
    """Static-frame points (N,3) -> camera frame at t_k: ``(L_k X)^-1 P``."""
    T = np.asarray(T_lidar0_lidark, np.float64) @ np.asarray(T_lidar_camera, np.float64)  # T_lidar0_camk
    R, t = T[:3, :3], T[:3, 3]
    return (np.asarray(P_lidar0, np.float64) - t) @ R  # R^T (P - t)


def project_pinhole(p_c: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera points (N,3) -> ideal pinhole pixels (N,2) (caller masks z <= 0)."""
    z = np.where(np.abs(p_c[:, 2]) < 1e-9, 1e-9, p_c[:, 2])
    return np.stack([K[0, 0] * p_c[:, 0] / z + K[0, 2], K[1, 1] * p_c[:, 1] / z + K[1, 2]], axis=1)


def zbuffer_visible(p_c: np.ndarray, occluders_c: np.ndarray, K: np.ndarray, width: int, height: int,
                    cfg: AssociationConfig) -> np.ndarray:
    """Mask of camera points not hidden by nearer occluder points (both camera frame).

    The occluders (the static cloud, downsampled) are splatted into a coarse depth
    buffer of ``zbuffer_cell_px`` cells, holes closed by a 3x3 minimum over cells that
    already hold a depth; a point is hidden when it lies clearly behind that depth."""
    import cv2

    cell = max(1, int(cfg.zbuffer_cell_px))
    W, H = (width + cell - 1) // cell, (height + cell - 1) // cell
    zb = np.full(W * H, np.inf, np.float32)
    front = occluders_c[:, 2] > cfg.min_depth_m
    q = occluders_c[front]
    uq = project_pinhole(q, K)
    cx = np.floor(uq[:, 0] / cell).astype(np.int64)
    cy = np.floor(uq[:, 1] / cell).astype(np.int64)
    ok = (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H)
    np.minimum.at(zb, cy[ok] * W + cx[ok], q[ok, 2].astype(np.float32))
    zb = zb.reshape(H, W)
    finite = np.where(np.isfinite(zb), zb, np.float32(1e9))
    zmin = cv2.erode(finite, np.ones((3, 3), np.uint8))  # 3x3 minimum
    up = project_pinhole(p_c, K)
    px = np.clip(np.floor(up[:, 0] / cell).astype(np.int64), 0, W - 1)
    py = np.clip(np.floor(up[:, 1] / cell).astype(np.int64), 0, H - 1)
    zref = zmin[py, px]
    return p_c[:, 2] <= zref * (1.0 + cfg.zbuffer_tolerance) + 0.05


def _pad3(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.concatenate([a, np.zeros((a.shape[0], 1))], axis=1))


class EventIndex:
    """kNN index over one window's edge event pixels ``px`` (M,2, undistorted pixels), built
    once and queried every outer round (the pixels do not change; only the projections do).
    :func:`associate` takes it in place of the pixel array.  ``polarity`` (M,) optional mean
    event polarity per pixel (:func:`evlcal.service.event_polarity.edge_polarity`), for the
    dark-side offset."""

    def __init__(self, px: np.ndarray, polarity: np.ndarray | None = None):
        import small_gicp

        self.px = np.asarray(px, np.float64).reshape(-1, 2)
        self.polarity = None
        if polarity is not None:
            self.polarity = np.asarray(polarity, np.float64).ravel()
            if self.polarity.shape[0] != self.px.shape[0]:
                raise CalibrationError(f"{self.polarity.shape[0]} polarities for {self.px.shape[0]} edge event pixels")
        self._pts = _pad3(self.px)  # the tree's points (z = 0), kept alive with it
        self._tree = small_gicp.KdTree(self._pts) if self.px.shape[0] else None

    def __len__(self) -> int:
        return int(self.px.shape[0])

    def knn(self, queries2d: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices (Q,k) into ``px`` and distances (Q,k) px of the k nearest, nearest first."""
        if self._tree is None or k > self.px.shape[0]:
            raise CalibrationError(f"kNN query for k={k} on a window with {self.px.shape[0]} edge event pixels")
        q = np.asarray(queries2d, np.float64).reshape(-1, 2)
        if not q.shape[0]:
            return np.empty((0, k), np.int64), np.empty((0, k))
        idx, sq = self._tree.batch_knn_search(_pad3(q), int(k))
        return np.asarray(idx).astype(np.int64).reshape(-1, k), np.sqrt(np.asarray(sq, np.float64).reshape(-1, k))


def image_flow(p_c: np.ndarray, omega: np.ndarray, K: np.ndarray, dt: float = 1e-3) -> np.ndarray:
    """Image velocity (N,2) px/s of static camera points ``p_c`` while the camera rotates at
    ``omega`` (rad/s, body frame): ``X_c(t + dt) = Exp(-omega dt) X_c(t)``."""
    from .registration import so3_exp

    R = so3_exp(-np.asarray(omega, np.float64).reshape(1, 3) * dt)[0]
    return (project_pinhole(p_c @ R.T, K) - project_pinhole(p_c, K)) / dt


def associate(edge_xyz: np.ndarray, edge_dir: np.ndarray | None, event_px, K: np.ndarray,
              width: int, height: int, T_lidar0_lidark: np.ndarray, T_lidar_camera: np.ndarray,
              cfg: AssociationConfig | None = None, occluders_lidar0: np.ndarray | None = None, *,
              omega: np.ndarray | None = None, lag_px: float = 0.0, dark_px: float = 0.0) -> Association:
    """Associate edge points (``edge_xyz`` (N,3) in lidar0, unit ``edge_dir`` (N,3) or None)
    with edge event pixels ``event_px`` (M,2, undistorted pixels of I_k), or an
    :class:`EventIndex` of them (built once per window, reused over rounds).

    Event lag: an event fires only once the log intensity has changed by the contrast
    threshold, so the edge of the sharp event image trails the intensity edge along the
    image motion.  With the window's ``omega`` and ``lag_px`` > 0 each centroid is moved
    forward along its normal, in the direction of the flow across the edge, by ``lag_px``.
    (Measured on the simulator at the true extrinsic: +0.36 px median, per window 0.2-0.7.)

    Dark side (:mod:`.event_polarity`): when the :class:`EventIndex` holds the pixels'
    polarity, each match carries the mean polarity ``p`` of its m pixels, and with ``omega``
    and ``dark_px`` != 0 its centroid is moved by ``dark_px * sign(p) * s`` along n as well
    (``s`` the sign of the flow across the edge; ``sign(p) s n`` points to the dark side, so
    ``dark_px`` < 0 moves centroids that sit on the dark side back onto the edge)."""
    cfg = cfg or AssociationConfig()
    edge_xyz = np.asarray(edge_xyz, np.float64)
    if edge_xyz.ndim != 2 or edge_xyz.shape[1] != 3:
        raise CalibrationError(f"edge points must have shape (N, 3), got {edge_xyz.shape}")
    K = np.asarray(K, np.float64)
    index = event_px if isinstance(event_px, EventIndex) else None
    event_px = index.px if index is not None else np.asarray(event_px, np.float64).reshape(-1, 2)
    counts = {"edge_points": int(edge_xyz.shape[0])}
    empty = Association(np.empty(0, np.int64), np.empty((0, 2)), np.empty((0, 2)), np.empty((0, 2)),
                        np.empty(0), counts)
    if event_px.shape[0] < cfg.m:
        counts["too_few_event_pixels"] = int(event_px.shape[0])
        return empty
    p_c = camera_points(edge_xyz, T_lidar0_lidark, T_lidar_camera)
    u = project_pinhole(p_c, K)
    keep = (p_c[:, 2] > cfg.min_depth_m) & (u[:, 0] >= cfg.margin_px) & (u[:, 0] <= width - 1 - cfg.margin_px) \
        & (u[:, 1] >= cfg.margin_px) & (u[:, 1] <= height - 1 - cfg.margin_px)
    counts["in_view"] = int(keep.sum())
    if occluders_lidar0 is not None and keep.any():
        occ_c = camera_points(occluders_lidar0, T_lidar0_lidark, T_lidar_camera)
        vis = np.zeros_like(keep)
        vis[keep] = zbuffer_visible(p_c[keep], occ_c, K, width, height, cfg)
        counts["hidden"] = int(keep.sum() - vis.sum())
        keep = vis
    idx = np.flatnonzero(keep)
    if not idx.size:
        return empty
    nb, dist = (index if index is not None else EventIndex(event_px)).knn(u[idx], cfg.m)
    gate = dist[:, -1] <= cfg.gate_px
    counts["outside_gate"] = int((~gate).sum())
    idx, nb, uq = idx[gate], nb[gate], u[idx[gate]]
    if not idx.size:
        return empty
    nbp = event_px[nb]  # (N, m, 2)
    c = nbp.mean(axis=1)
    d = nbp - c[:, None, :]
    sxx, syy, sxy = (d[..., 0] ** 2).mean(1), (d[..., 1] ** 2).mean(1), (d[..., 0] * d[..., 1]).mean(1)
    tr, det = sxx + syy, sxx * syy - sxy ** 2
    disc = np.sqrt(np.maximum(tr * tr / 4 - det, 0.0))
    lmax, lmin = tr / 2 + disc, tr / 2 - disc
    # direction of the principal (line) axis: eigenvector of lmax
    ang = 0.5 * np.arctan2(2 * sxy, sxx - syy)
    line_dir = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    normal = np.stack([-line_dir[:, 1], line_dir[:, 0]], axis=1)
    linelike = lmin <= cfg.max_line_ratio * np.maximum(lmax, 1e-12)
    counts["not_line_like"] = int((~linelike).sum())
    ok = linelike
    if edge_dir is not None:
        p2 = camera_points(edge_xyz[idx] + cfg.direction_step_m * edge_dir[idx], T_lidar0_lidark, T_lidar_camera)
        v = project_pinhole(p2, K) - uq
        vn = np.linalg.norm(v, axis=1)
        cosang = np.abs(np.einsum("ij,ij->i", v, line_dir)) / np.maximum(vn, 1e-12)
        agree = (vn < 1e-6) | (cosang >= np.cos(np.radians(cfg.max_angle_deg)))
        counts["direction_disagrees"] = int((ok & ~agree).sum())
        ok &= agree
    pol = None
    if index is not None and index.polarity is not None:
        pol = index.polarity[nb[ok]].mean(axis=1)
    idx, c, normal, uq = idx[ok], c[ok], normal[ok], uq[ok]
    shift = lag_px + (dark_px * np.sign(pol) if pol is not None and dark_px != 0.0 else 0.0)
    if omega is not None and np.any(shift != 0.0) and idx.size:
        flow_n = np.einsum("ij,ij->i", normal, image_flow(p_c[idx], omega, K))
        c = c + (shift * np.sign(flow_n))[:, None] * normal
    res = np.einsum("ij,ij->i", normal, uq - c)
    counts["matched"] = int(idx.size)
    return Association(idx, c, normal, uq, res, counts, pol)

