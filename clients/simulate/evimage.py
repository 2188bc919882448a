"""Event images for previews and physics checks (ground-truth warps, not an estimator).

Coordinates: *undistorted pixels* ``K @ [x_n, y_n, 1]`` of the camera model.
The rotation warp moves event i to the reference time ``t_ref``:
``x' = pi(Exp(omega (t_i - t_ref)) pi^-1(x_i))`` with ``omega`` the camera-frame
angular velocity (rad/s) - with ``R_wc(t+dt) = R_wc(t) Exp(omega dt)`` a static
point's bearing b_i at t_i is ``Exp(omega (t_i - t_ref)) b_i`` at t_ref.
"""

from __future__ import annotations

import numpy as np

from evlcal.service.camera import CameraModel

from .geometry import so3_exp

__all__ = ["warp_events", "accumulate", "project_world"]


def warp_events(camera: CameraModel, x, y, t_ns, omega, t_ref_ns: int) -> np.ndarray:
    """Undistorted pixel coordinates (N,2) of events warped to ``t_ref_ns`` (omega (3,) or (N,3))."""
    b = camera.event_bearings(x, y)
    dt = (np.asarray(t_ns, np.int64) - np.int64(t_ref_ns)).astype(np.float64) * 1e-9
    w = np.broadcast_to(np.asarray(omega, np.float64), b.shape)
    R = so3_exp(w * dt[:, None])
    bw = np.einsum("nij,nj->ni", R, b)
    z = np.where(bw[:, 2] > 1e-6, bw[:, 2], np.nan)
    return camera.undistorted_pixels(bw[:, :2] / z[:, None])


def accumulate(uv: np.ndarray, weights, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear splat of points (N,2) with ``weights`` (scalar or (N,)) into an (H, W) image."""
    H, W = shape
    uv = np.asarray(uv, np.float64)
    w = np.broadcast_to(np.asarray(weights, np.float64), (uv.shape[0],))
    ok = np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < H - 1)
    u, v, w = uv[ok, 0], uv[ok, 1], w[ok]
    x0 = np.floor(u).astype(np.int64)
    y0 = np.floor(v).astype(np.int64)
    fx, fy = u - x0, v - y0
    img = np.zeros(H * W)
    for dx, dy, ww in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        img += np.bincount((y0 + dy) * W + x0 + dx, weights=w * ww, minlength=H * W)
    return img.reshape(H, W)


def project_world(camera: CameraModel, T_world_camera: np.ndarray, P_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N,3) -> (undistorted pixels (N,2), in-front mask)."""
    T = np.asarray(T_world_camera, np.float64)
    Pc = (np.asarray(P_world, np.float64) - T[:3, 3]) @ T[:3, :3]
    front = Pc[:, 2] > 1e-3
    z = np.where(front, Pc[:, 2], 1.0)
    return camera.undistorted_pixels(Pc[:, :2] / z[:, None]), front
