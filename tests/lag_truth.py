"""The event lag of a simulated recording, measured from its ground truth alone.

Independent of the calibrator: every event of a window is carried to the window centre by
the TRUE camera rotation (per 0.2 ms), voted into an image of undistorted pixels, and the
ridge of that image is located along the normal of each projected TRUE 3D edge.  The lag
is how far the ridge sits behind the edge along the image motion across it (px)."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["measured_event_lag", "ridge_profiles"]

_OFFS = np.arange(-2.0, 2.001, 0.1)


def _edge_samples(segs, T_wc, K, width, height):
    """Projected true-edge samples every ~1 px: (u (N,2) undistorted px, unit normal (N,2), depth (N,), world (N,3))."""
    T_cw = np.linalg.inv(T_wc)
    a = segs[:, 0] @ T_cw[:3, :3].T + T_cw[:3, 3]
    b = segs[:, 1] @ T_cw[:3, :3].T + T_cw[:3, 3]
    ok = (a[:, 2] > 0.3) & (b[:, 2] > 0.3)
    a, b, wa, wb = a[ok], b[ok], segs[ok, 0], segs[ok, 1]
    proj = lambda P: (K[:2, :2] @ (P[:, :2] / P[:, 2:]).T).T + K[:2, 2]  # noqa: E731
    ua, ub = proj(a), proj(b)
    n_px = np.maximum(np.linalg.norm(ub - ua, axis=1).astype(int), 0)
    keep = n_px >= 3
    rep = np.repeat(np.flatnonzero(keep), n_px[keep])
    frac = (np.arange(rep.size) - np.repeat(np.cumsum(n_px[keep]) - n_px[keep], n_px[keep]) + 0.5) / np.repeat(n_px[keep], n_px[keep])
    P = a[rep] + frac[:, None] * (b[rep] - a[rep])
    W = wa[rep] + frac[:, None] * (wb[rep] - wa[rep])
    u = proj(P)
    d = ub[rep] - ua[rep]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1)
    inside = (u[:, 0] > 5) & (u[:, 0] < width - 5) & (u[:, 1] > 5) & (u[:, 1] < height - 5)
    return u[inside], normal[inside], P[inside, 2], W[inside]


def ridge_profiles(sim, n_windows: int = 10, half_window_ns: int = 10_000_000):
    """Per window of ``n_windows`` spread over the motion stage: ``(t_k, u, n, peak, strong, flow_n)``
    for the projected TRUE edge samples ``u`` (N,2 undistorted px) with unit normals ``n``: where
    the ridge of the true-rotation event image lies along ``n`` (``peak`` px, -2..2), whether the
    ridge is a clear one (``strong``), and the true image motion across the edge (``flow_n`` px/s)."""
    rec, tr = sim.recording, sim.truth
    cam = rec.camera
    K = cam.K
    segs = np.asarray(tr.edges)[np.asarray(tr.edge_visible, bool)]
    m0, m1 = tr.motion_interval_ns
    margin = 20
    Wc, Hc = cam.width + 2 * margin, cam.height + 2 * margin
    for t_k in np.linspace(m0 + 0.1 * (m1 - m0), m1 - 0.1 * (m1 - m0), n_windows).astype(np.int64):
        ev = rec.events(int(t_k - half_window_ns), int(t_k + half_window_ns))
        b = np.concatenate([cam.event_normalized(ev.x, ev.y), np.ones((len(ev), 1))], axis=1)
        T_wc = tr.T_world_camera_at(int(t_k))
        bins, inv = np.unique(ev.t // 200_000, return_inverse=True)
        R = np.stack([tr.T_world_camera_at(int(q) * 200_000 + 100_000)[:3, :3] for q in bins])
        Xk = np.einsum("nij,nj->ni", np.einsum("ji,njk->nik", T_wc[:3, :3], R)[inv], b)
        uk = (K[:2, :2] @ (Xk[:, :2] / Xk[:, 2:]).T).T + K[:2, 2] + margin
        x0, y0 = np.floor(uk[:, 0]).astype(int), np.floor(uk[:, 1]).astype(int)
        ax, ay = uk[:, 0] - x0, uk[:, 1] - y0
        ok = (x0 >= 0) & (x0 < Wc - 1) & (y0 >= 0) & (y0 < Hc - 1)
        img = np.zeros(Hc * Wc)
        for dx, dy, w in ((0, 0, (1 - ax) * (1 - ay)), (1, 0, ax * (1 - ay)), (0, 1, (1 - ax) * ay), (1, 1, ax * ay)):
            img += np.bincount(((y0 + dy) * Wc + x0 + dx)[ok], weights=w[ok], minlength=Hc * Wc)
        img = cv2.GaussianBlur(img.reshape(Hc, Wc).astype(np.float32), (7, 7), 1.0)
        # the truth's edge visibility (from the static stage) is already applied to the samples
        u, n, _z, Pw = _edge_samples(segs, T_wc, K, cam.width, cam.height)
        q = u[:, None, :] + _OFFS[None, :, None] * n[:, None, :] + margin
        prof = cv2.remap(img, q[..., 0].astype(np.float32), q[..., 1].astype(np.float32), cv2.INTER_CUBIC)
        j = np.clip(np.argmax(prof, axis=1), 1, _OFFS.size - 2)
        r = np.arange(len(prof))
        y_0, y_1, y_2 = prof[r, j - 1], prof[r, j], prof[r, j + 1]
        den = y_0 - 2 * y_1 + y_2
        peak = _OFFS[j] + 0.1 * np.clip(np.where(den < 0, 0.5 * (y_0 - y_2) / np.where(den < 0, den, -1), 0), -1, 1)
        strong = (den < 0) & (y_1 > 2.0 * np.median(img[img > 0]))

        def project(t):
            T = np.linalg.inv(tr.T_world_camera_at(int(t)))
            P = Pw @ T[:3, :3].T + T[:3, 3]
            return (K[:2, :2] @ (P[:, :2] / P[:, 2:]).T).T + K[:2, 2]

        # image motion across the edge from the true poses (+-1 ms)
        flow_n = np.einsum("ij,ij->i", project(t_k + 1_000_000) - project(t_k - 1_000_000), n) / 2e-3
        yield int(t_k), u, n, peak, strong, flow_n


def measured_event_lag(sim, n_windows: int = 10, half_window_ns: int = 10_000_000) -> float:
    """Median lag (px) over ``n_windows`` windows spread over the motion stage of ``sim``."""
    lags = []
    for _t, _u, _n, peak, strong, flow_n in ridge_profiles(sim, n_windows, half_window_ns):
        use = strong & (np.abs(flow_n) > 50.0) & (np.abs(peak) < 1.8)
        if use.sum() > 100:
            lags.append(-np.median(peak[use] * np.sign(flow_n[use])))
    return float(np.median(lags))
