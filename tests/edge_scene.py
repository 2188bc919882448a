"""A small analytic scene for the static-stage and edge tests (no simulator needed).

A room (x in [-5, 5], y in [-4, 4], z in [-1.5, 2.5] m) in the world frame (x forward,
y left, z up; the world frame is the LiDAR frame while the rig stands still).  The
front wall (x = 5) is bright (albedo 150) with a dark horizontal stripe
(z in [0.8, 1.2]) and a dark vertical stripe (y in [1.5, 2.0]): reflectivity edges.
A box (x in [3, 3.6], y in [-0.8, 0.4], z in [-0.9, 0.3], albedo 110) stands in
front; from the origin only its front face is visible, whose outline is a depth edge.

LiDAR returns are ray-cast exactly, with the first-echo effect of the paper's Fig. 6:
a beam whose footprint (half-width ``footprint_rad``) straddles the box outline
returns at the box depth with the reflectivity scaled by the fraction of the
footprint on the box (when at least 25 % is on it).

Two scan patterns: ``"avia"`` (non-repetitive rosette over 70.4 x 77.2 deg, 240 k
points/s, scans of 100 ms) and ``"spinning32"`` (32 rings over -25..+15 deg, 1024
columns, 10 Hz).  After ``static_s`` the rig yaws at ``yaw_rate`` rad/s; the events
are Poisson noise while still and a dense random stream while moving.

Truth segments are returned as (M, 2, 3) world points with a kind per segment:
``"depth"`` (box outline), ``"reflectivity"`` (stripe borders), ``"crease"`` (room corners).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evlcal.service.camera import CameraModel
from evlcal.service.recording import EventArray, LidarInfo, LidarPoints, MemoryRecording

ROOM_LO = np.array([-5.0, -4.0, -1.5])
ROOM_HI = np.array([5.0, 4.0, 2.5])
BOX_LO = np.array([3.0, -0.8, -0.9])
BOX_HI = np.array([3.6, 0.4, 0.3])
H_STRIPE = (0.8, 1.2)
V_STRIPE = (1.5, 2.0)


@dataclass
class Scene:
    recording: MemoryRecording
    static_interval_ns: tuple[int, int]
    segments: np.ndarray          # (M, 2, 3)
    kinds: np.ndarray             # (M,) str
    footprint_rad: float


def _albedo_and_incidence(p: np.ndarray, face: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Reflectivity of hit points ``p`` on room faces ``face`` (0..5) for unit rays ``d``."""
    alb = np.full(p.shape[0], 100.0)
    front = face == 0
    alb[front] = 150.0
    dark = front & (((p[:, 2] >= H_STRIPE[0]) & (p[:, 2] <= H_STRIPE[1])) |
                    ((p[:, 1] >= V_STRIPE[0]) & (p[:, 1] <= V_STRIPE[1])))
    alb[dark] = 30.0
    alb[face == 4] = 80.0    # floor
    alb[face == 5] = 120.0   # ceiling
    normal_axis = np.array([0, 0, 1, 1, 2, 2])[face]
    cos_inc = np.abs(d[np.arange(d.shape[0]), normal_axis])
    return alb * (0.6 + 0.4 * cos_inc)


def cast(origin: np.ndarray, d: np.ndarray, footprint_rad: float, rng: np.random.Generator,
         range_sigma: float = 0.01, refl_sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast unit directions ``d`` (N,3, world) from ``origin``: hit points and reflectivity."""
    o = np.asarray(origin, float)
    # room interior: nearest positive exit along each axis
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(d[:, 0] > 0, (ROOM_HI[0] - o[0]) / d[:, 0], (ROOM_LO[0] - o[0]) / d[:, 0])
        ty = np.where(d[:, 1] > 0, (ROOM_HI[1] - o[1]) / d[:, 1], (ROOM_LO[1] - o[1]) / d[:, 1])
        tz = np.where(d[:, 2] > 0, (ROOM_HI[2] - o[2]) / d[:, 2], (ROOM_LO[2] - o[2]) / d[:, 2])
    tt = np.stack([tx, ty, tz], 1)
    tt[~np.isfinite(tt)] = np.inf
    axis = np.argmin(tt, 1)
    t_room = tt[np.arange(d.shape[0]), axis]
    sign_pos = d[np.arange(d.shape[0]), axis] > 0
    face = np.where(axis == 0, np.where(sign_pos, 0, 1), np.where(axis == 1, np.where(sign_pos, 2, 3),
                                                                  np.where(sign_pos, 5, 4)))
    p = o + t_room[:, None] * d
    refl = _albedo_and_incidence(p, face, d)
    t_hit = t_room.copy()
    # the box front face (x = BOX_LO[0]) seen from the front, with the footprint effect
    dx = d[:, 0]
    fwd = dx > 1e-6
    t_face = np.where(fwd, (BOX_LO[0] - o[0]) / np.where(fwd, dx, 1.0), 1e9)
    q = o + t_face[:, None] * d
    # signed distance (metres on the face) of the ray centre to the face rectangle, + inside
    sd = np.minimum.reduce([q[:, 1] - BOX_LO[1], BOX_HI[1] - q[:, 1], q[:, 2] - BOX_LO[2], BOX_HI[2] - q[:, 2]])
    outside = np.sqrt(np.maximum(BOX_LO[1] - q[:, 1], 0) ** 2 + np.maximum(q[:, 1] - BOX_HI[1], 0) ** 2 +
                      np.maximum(BOX_LO[2] - q[:, 2], 0) ** 2 + np.maximum(q[:, 2] - BOX_HI[2], 0) ** 2)
    sd = np.where(sd > 0, sd, -outside)
    w = footprint_rad * np.maximum(t_face, 1e-9)            # footprint half-width on the face (m)
    frac = np.clip(0.5 + sd / (2 * w), 0.0, 1.0)
    hit_box = fwd & (t_face < t_room) & (frac >= 0.25) & (t_face > 0)
    t_hit[hit_box] = t_face[hit_box]
    refl[hit_box] = 110.0 * frac[hit_box]
    t_noisy = t_hit + rng.normal(0, range_sigma, t_hit.shape)
    pts = o + t_noisy[:, None] * d
    refl = np.clip(refl + rng.normal(0, refl_sigma, refl.shape), 0, 255)
    return pts, refl


def first_hit_range(origin: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Exact range to the first surface along rays from ``origin`` towards ``targets`` (no noise)."""
    d = targets - origin
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    rng = np.random.default_rng(0)
    pts, _ = cast(origin, d, 1e-9, rng, range_sigma=0.0, refl_sigma=0.0)
    return np.linalg.norm(pts - origin, axis=1)


def avia_directions(n: int, t0_s: float = 0.0) -> np.ndarray:
    """A non-repetitive rosette over 70.4 x 77.2 deg (sensor frame, x forward); unit (n,3)."""
    t = t0_s + np.arange(n) / 240_000.0
    lane = np.arange(n) % 6
    rho = np.abs(np.sin(2 * np.pi * 37.3 * t + lane * 0.71))
    phi = 2 * np.pi * 1.618 * 53.1 * t + lane * np.pi / 3
    u = rho * np.cos(phi) * np.tan(np.deg2rad(35.2))
    v = rho * np.sin(phi) * np.tan(np.deg2rad(38.6))
    d = np.stack([np.ones(n), u, v], 1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def spinning_directions(n_rev: int) -> np.ndarray:
    """32 rings over -25..+15 deg, 1024 columns per revolution; unit (n_rev*32768, 3)."""
    el = np.deg2rad(np.linspace(-25.0, 15.0, 32))
    az = -np.arange(1024) * 2 * np.pi / 1024
    A, E = np.meshgrid(az, el, indexing="ij")            # column-major firing order
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    return np.tile(d, (n_rev, 1))


def _rotz(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0] = c
    R[..., 0, 1] = -s
    R[..., 1, 0] = s
    R[..., 1, 1] = c
    R[..., 2, 2] = 1
    return R


def truth_segments(lidar: str) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = BOX_LO, BOX_HI
    x = lo[0]
    segs = [[[x, lo[1], lo[2]], [x, hi[1], lo[2]]], [[x, hi[1], lo[2]], [x, hi[1], hi[2]]],
            [[x, hi[1], hi[2]], [x, lo[1], hi[2]]], [[x, lo[1], hi[2]], [x, lo[1], lo[2]]]]
    kinds = ["depth"] * 4
    X, (y0, y1), (z0, z1) = ROOM_HI[0], (ROOM_LO[1], ROOM_HI[1]), (ROOM_LO[2], ROOM_HI[2])
    for z in H_STRIPE:
        segs += [[[X, y0, z], [X, V_STRIPE[0], z]], [[X, V_STRIPE[1], z], [X, y1, z]]]
        kinds += ["reflectivity"] * 2
    for y in V_STRIPE:
        segs += [[[X, y, z0], [X, y, H_STRIPE[0]]], [[X, y, H_STRIPE[1]], [X, y, z1]]]
        kinds += ["reflectivity"] * 2
    L, H = ROOM_LO, ROOM_HI
    corners = np.array([[a, b, c] for a in (L[0], H[0]) for b in (L[1], H[1]) for c in (L[2], H[2])])
    for i in range(8):
        for j in range(i + 1, 8):
            if np.sum(corners[i] != corners[j]) == 1:
                segs.append([corners[i], corners[j]])
                kinds.append("crease")
    return np.asarray(segs, float), np.asarray(kinds)


def make_scene(lidar: str = "avia", static_s: float = 1.0, motion_s: float = 0.5, yaw_rate: float = 0.6,
               seed: int = 0, noise_hz_per_px: float = 0.2, moving_rate_hz: float = 2e6,
               footprint_rad: float | None = None, t_start_ns: int = 1_000_000_000_000) -> Scene:
    rng = np.random.default_rng(seed)
    total_s = static_s + motion_s
    if lidar == "avia":
        n = int(total_s * 240_000)
        d_s = avia_directions(n)
        t = (np.arange(n) / 240_000.0)
        fp = np.deg2rad(0.14) if footprint_rad is None else footprint_rad
        info = LidarInfo("livox_avia_like", "solid_state", True, (70.4, 77.2))
    elif lidar == "spinning32":
        n_rev = int(round(total_s * 10))
        d_s = spinning_directions(n_rev)
        t = np.arange(d_s.shape[0]) / (10 * 32768.0)
        fp = np.deg2rad(0.1) if footprint_rad is None else footprint_rad
        info = LidarInfo("spinning32_like", "spinning", True, (360.0, 40.0))
    else:
        raise ValueError(lidar)
    yaw = np.where(t > static_s, (t - static_s) * yaw_rate, 0.0)
    R = _rotz(yaw)
    d_w = np.einsum("nij,nj->ni", R, d_s)
    pts_w, refl = cast(np.zeros(3), d_w, fp, rng)
    pts_s = np.einsum("nji,nj->ni", R, pts_w)          # R^T p: world -> sensor
    t_ns = t_start_ns + np.round(t * 1e9).astype(np.int64)
    scan = (t * 10).astype(np.int32)
    points = LidarPoints(pts_s.astype(np.float32), refl.astype(np.float32), t_ns, scan)
    # events: Poisson noise while still, a dense stream while moving
    cam = CameraModel(346, 260, 250.0, 250.0, 173.0, 130.0)
    n_noise = rng.poisson(noise_hz_per_px * 346 * 260 * total_s)
    n_move = rng.poisson(moving_rate_hz * motion_s)
    te = np.concatenate([rng.uniform(0, total_s, n_noise), static_s + rng.uniform(0, motion_s, n_move)])
    ne = te.size
    ev = EventArray(rng.integers(0, 346, ne), rng.integers(0, 260, ne),
                    t_start_ns + np.round(np.sort(te) * 1e9).astype(np.int64), rng.choice([-1, 1], ne))
    rec = MemoryRecording(ev, points, camera=cam, lidar=info, source=f"analytic-{lidar}")
    segs, kinds = truth_segments(lidar)
    return Scene(rec, (t_start_ns, t_start_ns + int(static_s * 1e9)), segs, kinds, fp)


def static_points(lidar: str = "avia", seconds: float = 1.0, seed: int = 0, footprint_rad: float | None = None):
    """Only the still part: (xyz float32, reflectivity float32, LidarInfo, Scene)."""
    sc = make_scene(lidar, static_s=seconds, motion_s=0.0, seed=seed, footprint_rad=footprint_rad,
                    moving_rate_hz=0.0)
    p = sc.recording.all_points
    return p.xyz, p.reflectivity, sc.recording.lidar, sc


def point_segment_distance(p: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """(N, M) distances of points ``p`` (N,3) to segments ``segs`` (M,2,3)."""
    a, b = segs[:, 0], segs[:, 1]
    ab = b - a
    L2 = np.maximum(np.einsum("mk,mk->m", ab, ab), 1e-12)
    ap = p[:, None, :] - a[None]
    s = np.clip(np.einsum("nmk,mk->nm", ap, ab) / L2, 0, 1)
    closest = a[None] + s[..., None] * ab[None]
    return np.linalg.norm(p[:, None, :] - closest, axis=2)


def min_segment_distance(p: np.ndarray, segs: np.ndarray, chunk: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """Distance of each point (N,3) to the nearest segment (M,2,3), and that segment's index."""
    if len(segs) == 0 or len(p) == 0:
        return np.full(len(p), np.inf), np.zeros(len(p), np.int64)
    per = max(1, int(4e6 // max(len(segs), 1)))
    dist, arg = [], []
    for i in range(0, len(p), min(chunk, per)):
        D = point_segment_distance(p[i:i + min(chunk, per)], segs)
        dist.append(D.min(1))
        arg.append(D.argmin(1))
    return np.concatenate(dist), np.concatenate(arg)


def sample_segments(segs: np.ndarray, step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step`` m along each segment, and the segment index of each."""
    L = np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1)
    n = np.maximum(2, np.ceil(L / step).astype(int) + 1)
    idx = np.repeat(np.arange(len(segs)), n)
    s = np.concatenate([np.linspace(0, 1, k) for k in n])[:, None]
    return segs[idx, 0] + s * (segs[idx, 1] - segs[idx, 0]), idx


def nearest_point_distance(q: np.ndarray, p: np.ndarray, chunk: int = 4000) -> np.ndarray:
    """Distance of each query (K,3) to the nearest of the points (N,3)."""
    if len(p) == 0:
        return np.full(len(q), np.inf)
    out = []
    step = max(1, int(2e7 // max(len(p), 1)))
    for i in range(0, len(q), min(chunk, step)):
        d = q[i:i + min(chunk, step), None, :] - p[None]
        out.append(np.sqrt(np.einsum("ijk,ijk->ij", d, d).min(1)))
    return np.concatenate(out)


def visible_samples(segs: np.ndarray, lidar_info: LidarInfo, step: float = 0.01, fov_test=None):
    """Sample every segment each ``step`` m; keep samples in view (FOV, not occluded).

    Returns (samples (K,3), segment index (K,)).  A sample is occluded when the first
    surface along its ray is more than 3 cm nearer than the sample.
    """
    pts, idx = [], []
    for i, (a, b) in enumerate(segs):
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        s = np.linspace(0, 1, n)[:, None]
        pts.append(a + s * (b - a))
        idx.append(np.full(n, i))
    pts = np.concatenate(pts)
    idx = np.concatenate(idx)
    r = np.linalg.norm(pts, axis=1)
    hit = first_hit_range(np.zeros(3), pts)
    ok = hit > r - 0.03
    if fov_test is not None:
        ok &= fov_test(pts)
    return pts[ok], idx[ok]
