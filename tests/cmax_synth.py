"""Synthetic events with a known camera rotation, for the contrast-maximisation tests and
benchmark (independent of the simulator, and of the warp code under test).

World: line segments on a sphere around the camera (directions only matter for a pure
rotation).  Camera: ``R_wc(t) = Exp(axis * angle(t))`` with ``angle(t) = w0 s + a s^2 / 2``,
``s = t - t_ref`` seconds, so the body angular velocity is exactly
``omega(t) = axis * (w0 + a s)`` (a fixed axis makes ``Exp`` of the integral exact).  An
event is a point on a visible segment at a uniform random time, put through
``X_c = R_wc(t)^T X_w`` and the distorted camera model, rounded to the integer raw pixel;
``noise`` of the events are uniform random pixels.
"""

from __future__ import annotations

import numpy as np

from evlcal.service.camera import CameraModel
from evlcal.service.recording import EventArray, MemoryRecording

__all__ = ["davis_camera", "SyntheticRotation", "rodrigues"]


def davis_camera(distortion: bool = True) -> CameraModel:
    """A DAVIS346-like camera (346 x 260) with noticeable barrel distortion."""
    if distortion:
        return CameraModel(346, 260, 300.0, 301.0, 172.5, 129.0, "plumb_bob", (-0.28, 0.09, 0.0005, -0.0007, 0.0))
    return CameraModel(346, 260, 300.0, 301.0, 172.5, 129.0)


def rodrigues(axis: np.ndarray, angle: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (N,3) about the unit ``axis`` (3,) by ``angle`` (N,) radians."""
    c = np.cos(angle)[:, None]
    s = np.sin(angle)[:, None]
    return v * c + np.cross(axis[None, :], v) * s + axis[None, :] * (v @ axis)[:, None] * (1 - c)


class SyntheticRotation:
    """A camera rotating about a fixed axis in a scene of segments on a sphere."""

    def __init__(self, camera: CameraModel, omega, accel: float = 0.0, t_ref: int = 1_000_000_000,
                 n_segments: int = 500, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.camera = camera
        w = np.asarray(omega, np.float64)
        self.w0 = float(np.linalg.norm(w))
        self.axis = w / self.w0 if self.w0 > 0 else np.array([0.0, 0.0, 1.0])
        self.accel = float(accel)
        self.t_ref = int(t_ref)
        # segments: centre direction on the sphere, tangent direction, angular length 4-15 deg
        c = rng.normal(size=(n_segments, 3))
        c /= np.linalg.norm(c, axis=1, keepdims=True)
        # bias half of them towards the initial field of view (+z) so every window sees edges
        c[: n_segments // 2] = np.abs(c[: n_segments // 2]) * [1, 1, 0] + [0, 0, 1.5]
        c[: n_segments // 2, :2] *= rng.choice([-1, 1], (n_segments // 2, 2))
        c /= np.linalg.norm(c, axis=1, keepdims=True)
        d = np.cross(c, rng.normal(size=(n_segments, 3)))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        half = np.radians(rng.uniform(2, 7.5, n_segments))[:, None]
        self.A = c * np.cos(half) - d * np.sin(half)
        self.B = c * np.cos(half) + d * np.sin(half)
        self.rng = rng

    # -- truth ----------------------------------------------------------------------------
    def angle(self, t_ns) -> np.ndarray:
        s = (np.asarray(t_ns, np.int64) - self.t_ref).astype(np.float64) * 1e-9
        return self.w0 * s + 0.5 * self.accel * s * s

    def omega_at(self, t_ns) -> np.ndarray:
        """Body angular velocity (3,) rad/s at ``t_ns``."""
        s = (int(t_ns) - self.t_ref) * 1e-9
        return self.axis * (self.w0 + self.accel * s)

    # -- events ---------------------------------------------------------------------------
    def events(self, t0: int, t1: int, n: int, noise: float = 0.1) -> EventArray:
        """About ``n`` events with times uniform in ``[t0, t1)``."""
        rng, cam = self.rng, self.camera
        m = int(3 * n)                                    # oversample: many points are not visible
        t = rng.integers(t0, t1, m)
        seg = rng.integers(0, len(self.A), m)
        u = rng.uniform(0, 1, m)[:, None]
        Xw = self.A[seg] * (1 - u) + self.B[seg] * u
        Xc = rodrigues(self.axis, -self.angle(t), Xw)      # X_c = R_wc(t)^T X_w
        uv, front = cam.project(Xc)
        xi, yi = np.rint(uv[:, 0]), np.rint(uv[:, 1])
        ok = front & (xi >= 0) & (xi < cam.width) & (yi >= 0) & (yi < cam.height)
        keep = np.flatnonzero(ok)[: int(n * (1 - noise))]
        nn = n - keep.size
        x = np.concatenate([xi[keep], rng.integers(0, cam.width, nn)])
        y = np.concatenate([yi[keep], rng.integers(0, cam.height, nn)])
        tt = np.concatenate([t[keep], rng.integers(t0, t1, nn)])
        p = rng.choice(np.array([-1, 1], np.int8), x.size)
        order = np.argsort(tt, kind="stable")
        return EventArray(x[order], y[order], tt[order], p[order])

    def edge_pixels_at(self, t_ns: int, step_deg: float = 0.05) -> np.ndarray:
        """Undistorted pixel coordinates (M,2) densely sampled along the visible segments at ``t_ns``."""
        cam = self.camera
        k = 400
        u = np.linspace(0, 1, k)[None, :, None]
        Xw = (self.A[:, None] * (1 - u) + self.B[:, None] * u).reshape(-1, 3)
        Xc = rodrigues(self.axis, -np.full(len(Xw), self.angle(t_ns)), Xw)
        front = Xc[:, 2] > 1e-6
        xn = Xc[front, :2] / Xc[front, 2:3]
        raw = cam.normalized_to_pixels(xn)
        vis = cam.in_image(raw)
        return cam.undistorted_pixels(xn[vis])

    def recording(self, t0: int, t1: int, rate: float, noise: float = 0.1, static_until: int | None = None,
                  static_rate: float = 20_000.0) -> MemoryRecording:
        """Events over ``[t0, t1)`` at ``rate`` events/s; before ``static_until`` only noise at ``static_rate``."""
        parts = []
        start = t0
        if static_until is not None:
            ns = int(static_rate * (static_until - t0) * 1e-9)
            rng = self.rng
            parts.append(EventArray(rng.integers(0, self.camera.width, ns), rng.integers(0, self.camera.height, ns),
                                    np.sort(rng.integers(t0, static_until, ns)), rng.choice([-1, 1], ns)))
            start = static_until
        chunk = 100_000_000
        for a in range(start, t1, chunk):
            b = min(t1, a + chunk)
            parts.append(self.events(a, b, int(rate * (b - a) * 1e-9), noise))
        return MemoryRecording(EventArray.concatenate(parts), camera=self.camera, source="synthetic-rotation")
