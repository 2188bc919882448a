"""Event lag: how far the edges of a sharp event image trail the intensity edges, estimated from the data.

An event fires once the log intensity at a pixel has changed by the contrast threshold
since the pixel's last event, so along a moving edge the events of one pass sit on the
side the edge has already swept: the ridge of the image of warped events lies a fraction
of a pixel *behind* the intensity edge, along the image motion across it.  The offset
flips sign with the direction of motion, which is what separates it from the extrinsic:
a hand-held rotation sweeps each edge both ways.  Measured on the simulator (ESIM-style
events, 1 px blur, contrast thresholds 0.25): 0.27 px + 0.33 px m / depth, about 0.4 px at
2-4 m; real DVS pixels add their own latency, so the value is estimated per recording.

Model (the centroid of the matched event pixels ``c``, unit normal ``n``, projected edge
point ``u``, all undistorted pixels of the window's sharp image; ``s = sign(n . flow)``
with the image flow of the edge point under the window's angular velocity)::

    n . (u - c) = lag * s + (what the extrinsic explains) + noise

:func:`flow_signs` computes ``s`` for an association; :func:`update_lag` is one step of
the alternating estimate used by the calibrator's outer loop: with the extrinsic fitted
at the current lag, the robust mean of ``s * residual`` is the lag still unexplained.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .association import Association, camera_points, image_flow

__all__ = ["LagEstimate", "flow_signs", "update_lag"]


@dataclass
class LagEstimate:
    """``lag_px`` the updated lag (px); ``step_px`` the change this update made; ``rows``
    correspondences used; ``balance`` mean flow sign (-1..1: 0 = edges swept equally both
    ways); ``applied`` False when the motion was too one-sided to separate the lag from
    the extrinsic (``lag_px`` is then the previous value)."""

    lag_px: float
    step_px: float
    rows: int
    balance: float
    applied: bool

    def to_dict(self) -> dict:
        return {"lag_px": self.lag_px, "step_px": self.step_px, "rows": self.rows, "balance": self.balance,
                "applied": self.applied}


def flow_signs(assoc: Association, edge_xyz: np.ndarray, T_lidar0_lidark: np.ndarray, T_lidar_camera: np.ndarray,
               omega: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``sign(n . flow)`` (M,) float for the M matched rows of ``assoc`` (0 where the flow runs
    along the edge).  ``edge_xyz`` (N,3) lidar0 edge points the association indexes,
    ``omega`` (3,) rad/s camera body frame, ``K`` 3x3 of the undistorted pixels."""
    if len(assoc) == 0:
        return np.empty(0)
    p_c = camera_points(np.asarray(edge_xyz, np.float64)[assoc.index], T_lidar0_lidark, T_lidar_camera)
    flow_n = np.einsum("ij,ij->i", assoc.n, image_flow(p_c, np.asarray(omega, np.float64), K))
    return np.sign(flow_n)


def update_lag(lag_px: float, residuals: np.ndarray, signs: np.ndarray, *, scale_px: float = 1.0,
               max_balance: float = 0.6, bounds_px: tuple[float, float] = (-0.5, 1.5),
               min_rows: int = 200) -> LagEstimate:
    """One alternating step: the lag explaining the sign-correlated part of the residuals.

    ``residuals`` (M,) px, ``n . (u - c)`` with the centroids already moved by ``lag_px``;
    ``signs`` (M,) from :func:`flow_signs`.  Cauchy weights of scale ``scale_px`` keep
    wrong matches out.  The step is skipped (``applied`` False) with fewer than
    ``min_rows`` moving rows or when ``|mean sign| > max_balance`` (the lag would trade
    against a rotation); the result is clipped to ``bounds_px``."""
    r = np.asarray(residuals, np.float64).ravel()
    s = np.asarray(signs, np.float64).ravel()
    if r.shape != s.shape:
        raise ValueError(f"residuals {r.shape} and signs {s.shape} differ in shape")
    moving = (s != 0) & np.isfinite(r)
    r, s = r[moving], s[moving]
    n = int(r.size)
    if n == 0:
        return LagEstimate(float(lag_px), 0.0, 0, 0.0, False)
    A = np.stack([s, np.ones_like(s)], axis=1)
    coef = np.zeros(2)
    for _ in range(5):  # IRLS: Cauchy weights of the residuals the (step, offset) fit leaves
        w = 1.0 / (1.0 + ((r - A @ coef) / scale_px) ** 2)
        Aw = A * w[:, None]
        coef = np.linalg.solve(A.T @ Aw, Aw.T @ r)
    balance = float(np.sum(w * s) / np.sum(w))
    if n < min_rows or abs(balance) > max_balance:
        return LagEstimate(float(lag_px), 0.0, n, balance, False)
    # residual = (true lag - lag) * s + rest: the fitted slope on s is the step, the offset the rest's mean
    step = float(coef[0])
    new = float(np.clip(lag_px + step, *bounds_px))
    return LagEstimate(new, new - float(lag_px), n, balance, True)
