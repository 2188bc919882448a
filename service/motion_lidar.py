"""LiDAR poses for the windows of the motion stage (``evlcal motion``): static cloud ->
rotation track from the CMax angular velocities -> chained deskew + GICP.

Frames and units: ``T_lidar_camera`` (4x4) maps camera points into the LiDAR frame;
each pose is ``T_lidar0_lidark`` (4x4, metres), the LiDAR at the window centre ``t_k``
in the frame of the static stage, with its 6x6 information in GTSAM's tangent order
[rotation, translation], right perturbation.  Times are int64 ns.
"""

from __future__ import annotations

import numpy as np

from .errors import RegistrationError
from .recording import Recording

__all__ = ["lidar_poses"]

HALF_WINDOW_NS = 50_000_000


def lidar_poses(recording: Recording, motions, T_lidar_camera: np.ndarray, *, config=None,
                half_window_ns: int = HALF_WINDOW_NS) -> tuple[list[dict | None], dict]:
    """Localise the LiDAR at every window of ``motions`` (CMax results with ``t_k``,
    ``omega``, ``converged``), in order.

    The static interval is detected, its cloud becomes the map, the converged angular
    velocities a :class:`RotationTrack`.  Returns one dict per window
    (:meth:`LidarPose.to_dict`; for a window whose CMax did not converge
    ``{"t_ns", "ok": False, "reason"}`` without a pose) and a summary dict.
    """
    from .registration import RegistrationConfig, RotationTrack, StaticMap, localise_windows
    from .static_stage import accumulate_static_cloud, find_static_interval

    X = np.asarray(T_lidar_camera, np.float64)
    if recording.point_count == 0:
        raise RegistrationError(f"recording {recording.source!r} holds no LiDAR points: no LiDAR poses")
    if not recording.lidar.deskewable:
        raise RegistrationError(f"recording {recording.source!r} has no per-point LiDAR time; its scans cannot "
                                "be deskewed")
    interval = find_static_interval(recording)
    cloud = accumulate_static_cloud(recording, interval)
    cfg = config or RegistrationConfig()
    smap = StaticMap(cloud.xyz, cfg)
    good = [m for m in motions if m.converged and np.all(np.isfinite(m.omega))]
    if not good:
        raise RegistrationError("no contrast-maximisation window converged: no rotation track to deskew with")
    times = np.array([m.t_k for m in good], np.int64)
    track = RotationTrack(times, np.array([m.omega for m in good]))
    poses = localise_windows(recording, smap, times, half_window_ns, track, X, t_static_end=interval.t1_ns)
    by_t = {int(p.t_k): p for p in poses}
    out: list[dict | None] = []
    for m in motions:
        p = by_t.get(int(m.t_k)) if m.converged else None
        if p is None:
            out.append({"t_ns": int(m.t_k), "ok": False, "reason": "contrast maximisation did not converge"})
        else:
            out.append(p.to_dict())
    summary = {"T_lidar_camera": X.tolist(), "static_interval_ns": [int(interval.t0_ns), int(interval.t1_ns)],
               "static_points": int(len(cloud)), "map_points": int(smap.size), "backend": smap.backend,
               "half_window_ns": int(half_window_ns), "windows_ok": int(sum(p.ok for p in poses)),
               "windows": len(motions),
               "convention": "T_lidar0_lidark: LiDAR at t_k in the static-stage LiDAR frame; information 6x6 "
                             "[rotation, translation], right perturbation (GTSAM Pose3)"}
    return out, summary
