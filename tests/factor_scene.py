"""A synthetic scene with known X, L_k and R_k for the factor-graph tests and benchmarks.

3D line segments in the lidar0 frame in front of a camera that looks along LiDAR +x;
windows with a known camera rotation trajectory (piecewise-constant angular velocity, so
the omega between-measurements are exact before noise) and LiDAR poses ``L_k = X C_k X^-1``
(rotation part; translations random).  Associations are exact (centroid on the true
projected line, normal perpendicular to it), then Gaussian noise along the normal, gross
outliers, and noise on the GICP poses and the angular velocities from their informations.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from evlcal.factors import Window

__all__ = ["INTR", "Scene", "make_scene", "perturb", "pose_error"]

INTR = (500.0, 500.0, 320.0, 240.0)
W_PX, H_PX = 640, 480
R_NOMINAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera z = LiDAR x
GICP_SIGMA = np.array([3e-4] * 3 + [2e-3] * 3)  # rad, m
OMEGA_SIGMA = 0.02  # rad/s


@dataclass
class Scene:
    X: gtsam.Pose3
    L: list
    R: list
    windows: list


def perturb(X: gtsam.Pose3, rng, rot_deg: float, trans_m: float) -> gtsam.Pose3:
    a = rng.normal(size=3)
    b = rng.normal(size=3)
    d = np.r_[np.radians(rot_deg) * a / np.linalg.norm(a), np.zeros(3)]
    Xr = X.retract(d)
    return gtsam.Pose3(Xr.rotation(), X.translation() + trans_m * b / np.linalg.norm(b))


def make_scene(seed: int, n_windows: int = 10, n_lines: int = 30, pts_per_line: int = 12,
               noise_px: float = 0.5, outlier_frac: float = 0.05, parallel: bool = False,
               yaw_only: bool = False, omega_sigma: float = OMEGA_SIGMA,
               window_bias_px: float = 0.0) -> Scene:
    rng = np.random.default_rng(seed)
    X = gtsam.Pose3(gtsam.Rot3(R_NOMINAL).compose(gtsam.Rot3.Expmap(np.radians(3.0) * rng.normal(size=3))),
                    np.array([0.05, -0.10, 0.08]) + 0.03 * rng.normal(size=3))
    RX = X.rotation().matrix()
    # line segments in lidar0
    centre = np.c_[rng.uniform(3, 8, n_lines), rng.uniform(-3.5, 3.5, n_lines), rng.uniform(-1.5, 1.5, n_lines)]
    if parallel:
        dirs = np.tile([0.0, 0.0, 1.0], (n_lines, 1))
    else:
        dirs = rng.normal(size=(n_lines, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    s = rng.uniform(-0.8, 0.8, (n_lines, pts_per_line))
    P = (centre[:, None, :] + s[..., None] * dirs[:, None, :]).reshape(-1, 3)
    D = np.repeat(dirs, pts_per_line, axis=0)
    # camera rotation trajectory: R_{k+1} = R_k Exp((w_k + w_{k+1}) / 2 dt)
    dt = 0.1
    if yaw_only:
        omegas = [RX.T @ np.array([0.0, 0.0, rng.uniform(-0.8, 0.8)]) for _ in range(n_windows)]
    else:
        omegas = [rng.normal(size=3) * 0.5 for _ in range(n_windows)]
    R = [gtsam.Rot3.Expmap(0.1 * rng.normal(size=3)) if not yaw_only else gtsam.Rot3()]
    for k in range(1, n_windows):
        R.append(R[-1].compose(gtsam.Rot3.Expmap(0.5 * (omegas[k - 1] + omegas[k]) * dt)))
    L = [gtsam.Pose3(gtsam.Rot3(RX @ r.matrix() @ RX.T), 0.15 * rng.normal(size=3)) for r in R]
    lidar_info = np.diag(GICP_SIGMA**-2)
    windows = []
    for k in range(n_windows):
        T = L[k].compose(X).matrix()
        pc = (P - T[:3, 3]) @ T[:3, :3]
        pc2 = (P + 0.05 * D - T[:3, 3]) @ T[:3, :3]
        ok = (pc[:, 2] > 0.5) & (pc2[:, 2] > 0.5)
        u = np.c_[INTR[0] * pc[:, 0] / pc[:, 2] + INTR[2], INTR[1] * pc[:, 1] / pc[:, 2] + INTR[3]]
        u2 = np.c_[INTR[0] * pc2[:, 0] / pc2[:, 2] + INTR[2], INTR[1] * pc2[:, 1] / pc2[:, 2] + INTR[3]]
        ok &= (u[:, 0] > 5) & (u[:, 0] < W_PX - 5) & (u[:, 1] > 5) & (u[:, 1] < H_PX - 5)
        u, u2 = u[ok], u2[ok]
        tau = u2 - u
        tau /= np.linalg.norm(tau, axis=1, keepdims=True)
        nrm = np.c_[-tau[:, 1], tau[:, 0]]
        m = len(u)
        eps = noise_px * rng.normal(size=m) + window_bias_px * rng.normal()  # bias: shared by the window
        out = rng.random(m) < outlier_frac
        eps[out] += rng.choice([-1.0, 1.0], out.sum()) * rng.uniform(10, 30, out.sum())
        c = u + rng.uniform(-3, 3, m)[:, None] * tau - eps[:, None] * nrm
        L_meas = L[k].retract(GICP_SIGMA * rng.normal(size=6))
        w_meas = omegas[k] + omega_sigma * rng.normal(size=3)
        windows.append(Window(index=k, t_ns=int(1e9 + k * dt * 1e9), points=P[ok], centroids=c, normals=nrm,
                              lidar_pose=L_meas.matrix(), lidar_information=lidar_info, omega=w_meas,
                              omega_information=np.eye(3) * omega_sigma**-2))
    return Scene(X, L, R, windows)


def pose_error(X_true: gtsam.Pose3, X_est) -> tuple[float, float, np.ndarray]:
    """(rotation error deg, translation error m, tangent xi with X_est = X_true Exp(xi))."""
    if not isinstance(X_est, gtsam.Pose3):
        X_est = gtsam.Pose3(X_est)
    xi = gtsam.Pose3.Logmap(X_true.inverse().compose(X_est))
    return float(np.degrees(np.linalg.norm(xi[:3]))), float(np.linalg.norm(X_est.translation() - X_true.translation())), xi


