"""Per-window estimation state and the steps the batch calibrator and the online estimator share.

A :class:`WindowState` is one motion window (event window k at ``t_k``): its contrast
maximisation result, edge event pixels, integrated camera rotation ``R_cam0_camk`` and the
LiDAR localisation ``L = T_lidar0_lidark``.  :func:`associate_windows` runs the point-to-edge
association over a list of them under one extrinsic ``X = T_lidar_camera``;
:func:`omega_information` weighs a CMax angular velocity; :func:`pivot_from_motion` finds
the rotation pivot from the GICP poses (a translation start); :func:`json_safe` and
:func:`rotation_angle_deg` are the document helpers both use.
Units: int64 ns, rad (deg only where the name says), m, pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .association import AssociationConfig, EventIndex, Occluders, associate

__all__ = ["WindowState", "associate_windows", "omega_information", "pivot_from_motion", "json_safe",
           "rotation_angle_deg"]


def json_safe(o):
    """Recursively: numpy to Python, non-finite floats to None (JSON has no NaN)."""
    if isinstance(o, dict):
        return {str(k): json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v) for v in o]
    if isinstance(o, np.ndarray):
        return json_safe(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not np.isfinite(o):
        return None
    return o


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a 3x3 rotation matrix, degrees."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def omega_information(motion, abs_sigma: float, rel_sigma: float) -> np.ndarray:
    """3x3 information of a CMax angular velocity: the shape of the contrast curvature,
    scaled so its mean standard deviation is ``max(abs, rel |omega|)`` (calibrated on the
    simulator; the raw curvature has arbitrary units)."""
    Hn = -np.asarray(motion.curvature, np.float64)
    Hn = 0.5 * (Hn + Hn.T)
    ev, V = np.linalg.eigh(Hn)
    sigma = max(abs_sigma, rel_sigma * float(np.linalg.norm(motion.omega)))
    if not np.all(np.isfinite(ev)) or ev[-1] <= 0:
        return np.eye(3) / sigma**2
    ev = np.maximum(ev, 1e-3 * ev[-1])
    cov_shape = V @ np.diag(1.0 / ev) @ V.T
    scale = sigma**2 / (np.trace(cov_shape) / 3.0)
    return np.linalg.inv(cov_shape * scale)


@dataclass
class WindowState:
    """One motion window k: CMax result ``motion`` (omega rad/s, camera frame), edge event
    pixels ``edge_px`` (N,2 raw px), ``R_cam`` = R_cam0_camk, LiDAR localisation ``pose`` and
    its current ``L`` = T_lidar0_lidark; ``holdout`` windows are scored, never fitted.
    ``event_index``: the kNN index of ``edge_px``, built on first use by :func:`associate_windows`."""

    k: int
    t_k: int
    motion: object
    edge_px: np.ndarray
    R_cam: np.ndarray  # R_cam0_camk (integrated CMax rotation)
    pose: object = None  # registration.LidarPose
    L: np.ndarray | None = None  # current estimate of T_lidar0_lidark
    holdout: bool = False
    edge_positions: np.ndarray | None = field(default=None, repr=False)  # the edge cloud (shared)
    event_index: object = field(default=None, repr=False, compare=False)  # association.EventIndex of edge_px


def associate_windows(states, edges, occluders, K, cam, X, gate, m, use_holdout, lag_px=0.0, dark_px=0.0):
    """Point-to-edge association of every localised window (fitted ones, or the held-out
    ones with ``use_holdout``) at extrinsic ``X``; ``gate`` px, ``m`` nearest event pixels;
    ``occluders`` the z-buffer's cloud (M,3, lidar0; transposed once here for all the windows) or an
    :class:`~.association.Occluders`.  Returns {window index: association.Association}."""
    out = {}
    cfg = AssociationConfig(m=m, gate_px=gate)
    if occluders is not None and not isinstance(occluders, Occluders):
        occluders = Occluders(occluders)  # transposed once for all the windows
    for s in states:
        if s.holdout != use_holdout or s.L is None or (s.pose is not None and not s.pose.ok):
            continue
        if s.event_index is None or s.event_index.px.shape != np.shape(s.edge_px):
            s.event_index = EventIndex(s.edge_px)
        a = associate(edges.positions, edges.direction, s.event_index, K, cam.width, cam.height, s.L, X, cfg,
                      occluders_lidar0=occluders, omega=s.motion.omega, lag_px=lag_px, dark_px=dark_px)
        out[s.k] = a
    return out


def pivot_from_motion(states) -> np.ndarray | None:
    """LiDAR-frame position of the rotation pivot from the GICP poses alone.

    When the rig rotates about a point ``c`` (LiDAR frame), ``L_k`` maps it to itself:
    ``R_Lk c + t_Lk = c``, i.e. ``(I - R_Lk) c = t_Lk``, linear least squares over the
    windows.  For hand-held rotation centred on the event camera (the paper's protocol)
    ``c`` is the camera centre ``t_X`` within the pivot offset - a start for the
    translation that no edge association needs.  None when the rotations do not
    determine it (fewer than two axes, or < 5 deg in all)."""
    rows, rhs = [], []
    for s in states:
        if s.pose is None or not s.pose.ok:
            continue
        R, t = s.L[:3, :3], s.L[:3, 3]
        rows.append(np.eye(3) - R)
        rhs.append(t)
    if len(rows) < 3:
        return None
    A, b = np.concatenate(rows), np.concatenate(rhs)
    sv = np.linalg.svd(A, compute_uv=False)
    if sv[-1] < np.radians(5.0):
        return None
    return np.linalg.lstsq(A, b, rcond=None)[0]
