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

__all__ = ["AssociationConfig", "Association", "EventIndex", "Occluders", "camera_points", "project_pinhole", "zbuffer_visible",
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
    :class:`EventIndex` holds one (None otherwise; :mod:`.event_polarity`); ``flow_sign`` (N,)
    ``sign(n . flow)`` of the projected edge point under the window's angular velocity (-1, 0,
    +1; None without one): the event lag's regressor (:mod:`.event_lag`)."""

    index: np.ndarray
    c: np.ndarray
    n: np.ndarray
    u: np.ndarray
    residual: np.ndarray
    counts: dict = field(default_factory=dict)
    polarity: np.ndarray | None = None
    flow_sign: np.ndarray | None = None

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
    q = np.asarray(occluders_c, np.float64)
    zmin = _depth_buffer(np.ascontiguousarray(q.T), np.eye(3), np.zeros(3), K, width, height, cfg)
    return _visible(p_c, zmin, K, cfg)


def _depth_buffer(occ_t: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int,
                  cfg: AssociationConfig) -> np.ndarray:
    """The eroded coarse depth buffer (H/cell, W/cell) float32 (1e9 where no occluder) of the
    occluders ``occ_t`` (3,M) seen by a camera at ``p_c = R^T (P - t)`` (m; ``K`` of the
    undistorted pixels).  Vectorised on the (3,M) rows without masked copies of the cloud: the
    splat is one 3x3 product (``K R^T P - K R^T t``: pixel coordinates times depth, and depth)
    and 1-D arithmetic on M values (0.5-0.7 ms for 47 k occluders, was 2.7 ms with the (M,3)
    camera points, their masked copy and per-column projection)."""
    import cv2

    cell = max(1, int(cfg.zbuffer_cell_px))
    W, H = (width + cell - 1) // cell, (height + cell - 1) // cell
    A = np.diag([1.0 / cell, 1.0 / cell, 1.0]) @ np.asarray(K, np.float64) @ R.T
    uvw = A @ occ_t  # rows: cell x * depth, cell y * depth, depth
    uvw -= (A @ t)[:, None]
    z = uvw[2]
    front = z > cfg.min_depth_m
    zi = np.where(front, z, 1.0)
    np.divide(1.0, zi, out=zi)
    cxf, cyf = uvw[0], uvw[1]
    cxf *= zi  # cell coordinates, in place
    cyf *= zi
    ok = front & (cxf >= 0) & (cxf < W) & (cyf >= 0) & (cyf < H)
    cell_of = cyf.astype(np.int64)  # >= 0 where ok: truncation is the floor
    cell_of *= W
    cell_of += cxf.astype(np.int64)
    cell_of[~ok] = W * H  # a spare cell for the occluders out of view
    zb = np.full(W * H + 1, np.float32(1e9), np.float32)
    np.minimum.at(zb, cell_of, z.astype(np.float32))
    return cv2.erode(zb[:-1].reshape(H, W), np.ones((3, 3), np.uint8))  # 3x3 minimum


def _visible(p_c: np.ndarray, zmin: np.ndarray, K: np.ndarray, cfg: AssociationConfig) -> np.ndarray:
    """Camera points (N,3) that are not clearly behind the depth buffer ``zmin`` (from :func:`_depth_buffer`)."""
    cell = max(1, int(cfg.zbuffer_cell_px))
    H, W = zmin.shape
    up = project_pinhole(p_c, K)
    px = np.clip(np.floor(up[:, 0] / cell).astype(np.int64), 0, W - 1)
    py = np.clip(np.floor(up[:, 1] / cell).astype(np.int64), 0, H - 1)
    zref = zmin[py, px]
    return p_c[:, 2] <= zref * (1.0 + cfg.zbuffer_tolerance) + 0.05


class Occluders:
    """The z-buffer's occluder cloud (M,3, ``lidar0``), kept transposed (3,M) for the splat;
    :func:`associate` takes it in place of the array (build it once for many windows)."""

    def __init__(self, points_lidar0: np.ndarray):
        self.points_t = np.ascontiguousarray(np.asarray(points_lidar0, np.float64).reshape(-1, 3).T)

    def __len__(self) -> int:
        return int(self.points_t.shape[1])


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
        self._box = None  # (x0, y0, summed-area table of the pixels per 1 px cell), built on first use

    def count_in_box(self, queries2d: np.ndarray, radius: float) -> np.ndarray:
        """Per query (Q,2): how many pixels fall in the 1 px cells ``floor(q -+ radius)`` (Q,) int -
        an upper bound on the number within ``radius`` (every pixel ``p`` with ``|p - q| <= radius``
        has ``floor(q - r) <= floor(p) <= floor(q + r)`` per axis), so a query with fewer than
        ``m`` there cannot have ``m`` neighbours within ``radius``.  A summed-area table over
        the pixels' cells (once per window) and four lookups per query."""
        q = np.asarray(queries2d, np.float64).reshape(-1, 2)
        if not self.px.shape[0]:
            return np.zeros(q.shape[0], np.int64)
        if self._box is None:
            c = np.floor(self.px).astype(np.int64)
            lo = c.min(axis=0)
            c -= lo
            hi = c.max(axis=0)
            grid = np.zeros((int(hi[1]) + 2, int(hi[0]) + 2), np.int64)  # [y + 1, x + 1]: a zero first row/column
            np.add.at(grid, (c[:, 1] + 1, c[:, 0] + 1), 1)
            self._box = (lo, hi, grid.cumsum(axis=0).cumsum(axis=1))
        lo, hi, S = self._box
        # cell bounds, clipped into the table (clipping both the pixels' cells, which are inside
        # already, and the bounds to the same range keeps every pixel of the box counted)
        a = np.clip(np.floor(q - radius).astype(np.int64) - lo, 0, hi)
        b = np.clip(np.floor(q + radius).astype(np.int64) - lo, -1, hi) + 1
        x0, y0, x1, y1 = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
        n = S[y1, x1] - S[y0, x1] - S[y1, x0] + S[y0, x0]
        return np.where((b[:, 0] > a[:, 0]) & (b[:, 1] > a[:, 1]), n, 0)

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
    ``occluders_lidar0``: the z-buffer's occluders (M,3, lidar0) or an :class:`Occluders` of them.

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
        occ = occluders_lidar0 if isinstance(occluders_lidar0, Occluders) else Occluders(occluders_lidar0)
        T = np.asarray(T_lidar0_lidark, np.float64) @ np.asarray(T_lidar_camera, np.float64)  # T_lidar0_camk
        zmin = _depth_buffer(occ.points_t, T[:3, :3], T[:3, 3], K, width, height, cfg)
        vis = np.zeros_like(keep)
        vis[keep] = _visible(p_c[keep], zmin, K, cfg)
        counts["hidden"] = int(keep.sum() - vis.sum())
        keep = vis
    idx = np.flatnonzero(keep)
    if not idx.size:
        return empty
    index = index if index is not None else EventIndex(event_px)
    # points with fewer than m pixels in the gate's box cannot pass the gate: no kNN query for
    # them (62 % of the queries at the 3 px gate, office 3 s + 4 s; the associations are the same)
    few = index.count_in_box(u[idx], cfg.gate_px) < cfg.m
    idx_q = idx[~few]
    nb, dist = index.knn(u[idx_q], cfg.m)
    gate = dist[:, -1] <= cfg.gate_px
    counts["outside_gate"] = int((~gate).sum()) + int(few.sum())
    idx, nb, uq = idx_q[gate], nb[gate], u[idx_q[gate]]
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
    flow_sign = None
    if omega is not None:
        flow_sign = np.sign(np.einsum("ij,ij->i", normal, image_flow(p_c[idx], omega, K))) if idx.size else np.zeros(0)
        if np.any(shift != 0.0) and idx.size:
            c = c + (shift * flow_sign)[:, None] * normal
    res = np.einsum("ij,ij->i", normal, uq - c)
    counts["matched"] = int(idx.size)
    return Association(idx, c, normal, uq, res, counts, pol, flow_sign)

