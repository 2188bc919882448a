"""Preview PNGs of a simulation, to look at (``evlcal simulate --preview DIR``).

* ``events_raw.png`` - 20 ms of events on the raw (distorted) sensor, ON blue / OFF red;
* ``events_uncompensated.png`` / ``events_compensated.png`` - the same events in
  undistorted pixels, without and with the rotation warp by the TRUE angular velocity;
* ``lidar_reflectivity.png`` / ``lidar_depth.png`` - the static-stage cloud on the LiDAR's
  virtual image (pinhole for solid-state, spherical for spinning);
* ``edges_over_events.png`` - the true visible 3D edges projected with the true extrinsic
  over the compensated events (magenta depth, cyan reflectivity + albedo, orange
  reflectivity only (no camera contrast), green albedo only);
* ``events_static.png`` - 20 ms of the static stage (noise and hot pixels only).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .evimage import accumulate, project_world, warp_events

__all__ = ["write_previews", "event_window", "polarity_image"]

_SCALE = 2


def event_window(sim, length_ns: int = 20_000_000, where: float = 0.6):
    """(events, t_ref) of a window inside the motion stage (``where`` in [0, 1] of the stage)."""
    m0, m1 = sim.truth.motion_interval_ns
    t_ref = int(m0 + where * (m1 - m0))
    t_ref = min(max(t_ref, m0 + length_ns // 2), m1 - length_ns // 2)
    return sim.recording.events(t_ref - length_ns // 2, t_ref + length_ns // 2), t_ref


def polarity_image(pos: np.ndarray, neg: np.ndarray) -> np.ndarray:
    """White background, ON events blue, OFF events red (BGR uint8)."""
    s = 1.0 / max(np.percentile(np.concatenate([pos[pos > 0], neg[neg > 0], [1.0]]), 99), 1e-6)
    p = np.clip(pos * s, 0, 1)
    n = np.clip(neg * s, 0, 1)
    img = np.ones(pos.shape + (3,))
    img[..., 0] -= n * 0.9            # OFF -> red (remove blue and green)
    img[..., 1] -= np.maximum(p, n) * 0.9
    img[..., 2] -= p * 0.9            # ON -> blue (remove red)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _up(img):
    return cv2.resize(img, None, fx=_SCALE, fy=_SCALE, interpolation=cv2.INTER_NEAREST)


def _splat_pol(uv, p, shape):
    return accumulate(uv[p > 0], 1.0, shape), accumulate(uv[p < 0], 1.0, shape)


def lidar_image(points, kind: str, fov_deg, res_deg: float = 0.25, beams: int = 32):
    """Virtual LiDAR image of points: (reflectivity image, depth image, valid mask)."""
    xyz = points.xyz.astype(np.float64)
    rng = np.linalg.norm(xyz, axis=1)
    if kind == "spinning":
        az = np.arctan2(xyz[:, 1], xyz[:, 0])
        el = np.arcsin(np.clip(xyz[:, 2] / np.maximum(rng, 1e-9), -1, 1))
        W = int(360 / res_deg)
        H = beams
        step = np.deg2rad(fov_deg[1]) / max(beams - 1, 1)
        u = ((np.pi - az) / np.deg2rad(res_deg)).astype(np.int64) % W
        v = np.round((np.deg2rad(fov_deg[1] / 2) - el) / step).astype(np.int64)
    else:
        f = 1.0 / np.deg2rad(res_deg)
        W = int(2 * f * np.tan(np.deg2rad(fov_deg[0] / 2)))
        H = int(2 * f * np.tan(np.deg2rad(fov_deg[1] / 2)))
        x = np.maximum(xyz[:, 0], 1e-3)
        u = np.round(-f * xyz[:, 1] / x + W / 2).astype(np.int64)
        v = np.round(-f * xyz[:, 2] / x + H / 2).astype(np.int64)
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (xyz[:, 0] > 0 if kind != "spinning" else True)
    refl = np.zeros((H, W), np.float32)
    depth = np.zeros((H, W), np.float32)
    cnt = np.zeros((H, W), np.float32)
    np.add.at(refl, (v[ok], u[ok]), points.reflectivity[ok])
    np.add.at(depth, (v[ok], u[ok]), rng[ok])
    np.add.at(cnt, (v[ok], u[ok]), 1.0)
    m = cnt > 0
    refl[m] /= cnt[m]
    depth[m] /= cnt[m]
    return refl, depth, m


def write_previews(sim, out_dir: Path) -> list[Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cam = sim.recording.camera
    truth = sim.truth
    shape = (cam.height, cam.width)
    written = []

    def save(name, img):
        p = out_dir / name
        cv2.imwrite(str(p), img)
        written.append(p)

    ev, t_ref = event_window(sim)
    if len(ev):
        raw = np.stack([ev.x, ev.y], 1).astype(np.float64)
        save("events_raw.png", _up(polarity_image(*_splat_pol(raw, ev.p, shape))))
        xn = cam.event_normalized(ev.x, ev.y)
        und = cam.undistorted_pixels(xn)
        save("events_uncompensated.png", _up(polarity_image(*_splat_pol(und, ev.p, shape))))
        warped = warp_events(cam, ev.x, ev.y, ev.t, truth.omega_at(t_ref), t_ref)
        comp = polarity_image(*_splat_pol(warped, ev.p, shape))
        save("events_compensated.png", _up(comp))
        # true edges over the compensated events
        img = _up(comp).copy()
        T_wc = truth.T_world_camera_at(t_ref)
        types = np.asarray(truth.edge_types)
        refl = types == "reflectivity"
        groups = {(255, 0, 255): types == "depth", (255, 255, 0): refl & truth.edge_also_albedo,
                  (0, 140, 255): refl & ~truth.edge_also_albedo, (0, 180, 0): types == "albedo"}
        vis = truth.edge_visible
        for col, of_type in groups.items():
            sel = vis & of_type
            if not sel.any():
                continue
            segs = truth.edges[sel]
            a, fa = project_world(cam, T_wc, segs[:, 0])
            b, fb = project_world(cam, T_wc, segs[:, 1])
            ok = fa & fb
            for p0, p1 in zip(a[ok] * _SCALE, b[ok] * _SCALE):
                if np.all(np.abs(p0) < 1e4) and np.all(np.abs(p1) < 1e4):
                    cv2.line(img, tuple(int(v) for v in p0), tuple(int(v) for v in p1), col, 1, cv2.LINE_AA)
        save("edges_over_events.png", img)
    s0, s1 = truth.static_interval_ns
    if s1 - s0 > 20_000_000:
        evs = sim.recording.events(s0, s0 + 20_000_000)
        raw = np.stack([evs.x, evs.y], 1).astype(np.float64)
        save("events_static.png", _up(polarity_image(*_splat_pol(raw, evs.p, shape))))
    pts = sim.recording.points(s0, s1)
    if len(pts):
        kind = sim.recording.lidar.kind
        refl, depth, m = lidar_image(pts, kind, sim.recording.lidar.fov_deg, res_deg=360.0 / int(truth.noise["lidar"].get("columns", 1024)) if kind == "spinning" else 0.25,
                                     beams=int(truth.noise["lidar"].get("beams", 32)))
        r8 = np.clip(refl / max(np.percentile(refl[m], 99), 1) * 255, 0, 255).astype(np.uint8)
        r8 = cv2.applyColorMap(r8, cv2.COLORMAP_JET) * m[..., None]
        d8 = np.clip(depth / max(np.percentile(depth[m], 99), 1e-3) * 255, 0, 255).astype(np.uint8)
        d8 = cv2.applyColorMap(d8, cv2.COLORMAP_TURBO) * m[..., None]
        if kind == "spinning":  # one row per beam: stretch for viewing
            r8 = cv2.resize(r8, None, fx=1, fy=6, interpolation=cv2.INTER_NEAREST)
            d8 = cv2.resize(d8, None, fx=1, fy=6, interpolation=cv2.INTER_NEAREST)
        save("lidar_reflectivity.png", r8)
        save("lidar_depth.png", d8)
    return written
