"""Camera renderer: ray casting of the textured quads through the real (distorted) lens.

Each raw sensor pixel centre has a fixed camera-frame ray ``(x_n, y_n, 1)``
(undistorted normalized coordinates from :class:`CameraModel`, so the lens
distortion is exact).  A render at pose ``T_world_camera``:

1. rotates the rays into the world frame;
2. for every front-facing quad, clips it to the near plane, bounds its
   projection in normalized coordinates, and intersects only the rays of the
   pixel rectangle that can see it (a z-buffer keeps the nearest hit);
3. samples the quad's baked radiance texture with trilinear mip-mapping at the
   pixel footprint (distance / focal / sqrt(cos incidence)), so textures do not alias;
4. applies the optics: vignetting and a Gaussian point-spread (``blur_px``).

Pixels where the visible surface changes (silhouettes, creases) are
supersampled with 4 sub-pixel rays, so depth edges are anti-aliased too.

Keyframes are ray cast on the sensor grid extended by a margin; the frames in
between (the ESIM render rate) are warped from the last keyframe with the exact
rotation and a depth-based parallax correction (:meth:`from_key`), which is
exact to a few hundredths of a pixel over a keyframe interval.

Output: linear irradiance image (H, W) float32 (arbitrary units) and the z-depth
(metres, camera frame).
"""

from __future__ import annotations

import functools
import json

import cv2
import numpy as np

from evlcal.service.camera import CameraModel

from .scene import Scene
from .textures import QuadTexture, sample_level

__all__ = ["CameraRenderer"]

_Z_NEAR = 0.02


def _clip_near(P: np.ndarray, z0: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (V,3) to z >= z0."""
    out = []
    V = len(P)
    for i in range(V):
        a, b = P[i], P[(i + 1) % V]
        ina, inb = a[2] >= z0, b[2] >= z0
        if ina:
            out.append(a)
        if ina != inb:
            t = (z0 - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out)


@functools.lru_cache(maxsize=4)
def _ray_tables(camera_json: str, M: int, sub: bool):
    """Undistorted normalized coordinates of the extended grid's pixel centres (and of 4 sub-pixel
    samples per pixel), cached per camera since the Newton undistortion is the slow part."""
    camera = CameraModel.from_dict(json.loads(camera_json))
    H, W = camera.height, camera.width
    ys, xs = np.mgrid[-M:H + M, -M:W + M]
    xn = camera.pixels_to_normalized(np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64))
    subs = None
    if sub:
        rays = []
        for ox, oy in ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)):
            q = camera.pixels_to_normalized(np.stack([xs.ravel() + ox, ys.ravel() + oy], 1).astype(np.float64))
            rays.append(np.concatenate([q, np.ones((q.shape[0], 1))], 1).astype(np.float32))
        subs = np.stack(rays)
        subs.setflags(write=False)
    xn.setflags(write=False)
    return xn, subs


class CameraRenderer:
    """Renders the scene (world frame) seen by ``camera`` at any pose."""

    def __init__(self, camera: CameraModel, scene: Scene, textures: list[QuadTexture], *,
                 blur_px: float = 0.6, vignetting: float = 0.25, margin_px: int = 12, supersample: bool = True):
        self.camera = camera
        self.scene = scene
        self.textures = textures
        self.blur_px = float(blur_px)
        self.M = M = int(margin_px)
        H, W = camera.height, camera.width
        # keyframes are rendered on the sensor grid extended by M pixels on every side
        luts = _ray_tables(json.dumps(camera.to_dict(), sort_keys=True), M, bool(supersample))
        xn = luts[0].reshape(H + 2 * M, W + 2 * M, 2)
        self.B = np.concatenate([xn, np.ones(xn.shape[:2] + (1,))], axis=2).astype(np.float32)
        self.bnorm = np.linalg.norm(self.B, axis=2).astype(np.float32)
        self.supersample = bool(supersample)
        if self.supersample:
            self.B_sub = luts[1]  # (4, He*We, 3) rays of the sub-pixel samples
        self.col_lo, self.col_hi = xn[:, :, 0].min(axis=0), xn[:, :, 0].max(axis=0)
        self.row_lo, self.row_hi = xn[:, :, 1].min(axis=1), xn[:, :, 1].max(axis=1)
        self.b_sensor = np.ascontiguousarray(self.B[M:M + H, M:M + W].reshape(-1, 3))
        r2 = np.sum(self.b_sensor[:, :2].astype(np.float64) ** 2, axis=1).reshape(H, W)
        self.vignette = (1.0 - vignetting * r2 / r2.max()).astype(np.float32)
        self._bx = np.ascontiguousarray(self.b_sensor[:, 0].reshape(H, W))
        self._by = np.ascontiguousarray(self.b_sensor[:, 1].reshape(H, W))
        self._lam_buf = np.empty((H, W), np.float32)
        self.f = 0.5 * (camera.fx + camera.fy)
        self.nlev = [len(t.radiance) for t in textures]

    def _rect(self, bx0, bx1, by0, by1):
        cols = np.flatnonzero((self.col_hi >= bx0) & (self.col_lo <= bx1))
        rows = np.flatnonzero((self.row_hi >= by0) & (self.row_lo <= by1))
        if not cols.size or not rows.size:
            return None
        return rows[0], rows[-1] + 1, cols[0], cols[-1] + 1

    def raster(self, T_world_camera: np.ndarray):
        """Nearest hit per pixel: (z, quad id (-1 none), s, r, cos incidence)."""
        H, W = self.B.shape[:2]
        R = T_world_camera[:3, :3].astype(np.float64)
        c = T_world_camera[:3, 3].astype(np.float64)
        Dw = self.B @ R.T.astype(np.float32)  # (H, W, 3) world ray directions (z-depth parametrised)
        z = np.full((H, W), np.inf, np.float32)
        qid = np.full((H, W), -1, np.int32)
        S = np.zeros((H, W), np.float32)
        Rr = np.zeros((H, W), np.float32)
        cosi = np.ones((H, W), np.float32)
        sc = self.scene
        for k, q in enumerate(sc.quads):
            n = sc.N[k]
            co = c - sc.O[k]
            if float(n @ co) <= 1e-9:
                continue  # back-facing
            Pc = (q.corners() - c) @ R
            if Pc[:, 2].max() < _Z_NEAR:
                continue
            if Pc[:, 2].min() < _Z_NEAR:
                Pc = _clip_near(Pc, _Z_NEAR)
                if len(Pc) < 3:
                    continue
            xy = Pc[:, :2] / Pc[:, 2:3]
            rect = self._rect(xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max())
            if rect is None:
                continue
            i0, i1, j0, j1 = rect
            sub = Dw[i0:i1, j0:j1]
            M = np.stack([n, sc.U[k], sc.V[k]], axis=1).astype(np.float32)
            pr = sub @ M
            dn = pr[..., 0]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.float32(-(n @ co)) / dn
            s = np.float32(co @ sc.U[k]) + t * pr[..., 1]
            r = np.float32(co @ sc.V[k]) + t * pr[..., 2]
            zs = z[i0:i1, j0:j1]
            ok = (dn < 0) & (s >= 0) & (s <= q.a) & (r >= 0) & (r <= q.b) & (t < zs)
            if not ok.any():
                continue
            zs[ok] = t[ok]
            qid[i0:i1, j0:j1][ok] = k
            S[i0:i1, j0:j1][ok] = s[ok]
            Rr[i0:i1, j0:j1][ok] = r[ok]
            cosi[i0:i1, j0:j1][ok] = -dn[ok] / self.bnorm[i0:i1, j0:j1][ok]
        return z, qid, S, Rr, cosi

    def shade(self, qid: np.ndarray, S: np.ndarray, Rr: np.ndarray, fp: np.ndarray) -> np.ndarray:
        """Radiance of hits (flat arrays: quad id (-1 = none), s, r, footprint in metres),
        trilinear mip-mapped at the footprint."""
        out = np.zeros(qid.size, np.float32)
        order = np.argsort(qid, kind="stable")
        counts = np.bincount(qid + 1, minlength=len(self.textures) + 1)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        for k in np.flatnonzero(counts[1:]):
            idx = order[bounds[k + 1]:bounds[k + 2]]
            tex = self.textures[k]
            nl = self.nlev[k]
            lev = np.minimum(np.log2(np.maximum(fp[idx] / tex.texel, 1.0)), nl - 1)
            l0 = np.floor(lev).astype(np.int32)
            frac = (lev - l0).astype(np.float32)
            vals = np.empty(idx.size, np.float32)
            for L in np.unique(l0):
                sel = np.flatnonzero(l0 == L)
                s, r = S[idx[sel]], Rr[idx[sel]]
                v0 = sample_level(tex.radiance[L], tex.texel, int(L), s, r)
                if L + 1 < nl:
                    v1 = sample_level(tex.radiance[L + 1], tex.texel, int(L) + 1, s, r)
                    v0 = v0 + frac[sel] * (v1 - v0)
                vals[sel] = v0
            out[idx] = vals
        return out

    def render_key(self, T_world_camera: np.ndarray):
        """Keyframe on the extended grid: linear image (He, We) float32 after the point-spread, z-depth.

        Pixels on a depth or surface boundary (the hit quad changes to a neighbour) are
        supersampled with 4 sub-pixel rays, so silhouettes are anti-aliased like textures.
        """
        z, qid, S, Rr, cosi = self.raster(T_world_camera)
        H, W = z.shape
        fp = (z * self.bnorm).ravel() / (self.f * np.sqrt(np.maximum(cosi.ravel(), 0.05)))
        img = self.shade(qid.ravel(), S.ravel(), Rr.ravel(), fp)
        if self.supersample:
            edge = np.zeros((H, W), bool)
            dx = qid[:, 1:] != qid[:, :-1]
            dy = qid[1:, :] != qid[:-1, :]
            edge[:, 1:] |= dx
            edge[:, :-1] |= dx
            edge[1:, :] |= dy
            edge[:-1, :] |= dy
            idx = np.flatnonzero(edge)
            if idx.size:
                img[idx] = self._supersample(T_world_camera, idx, qid)
        img = img.reshape(H, W)
        if self.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_px, borderType=cv2.BORDER_REPLICATE)
        return img, z

    def _supersample(self, T_world_camera: np.ndarray, idx: np.ndarray, qid: np.ndarray) -> np.ndarray:
        """Mean radiance of 4 sub-pixel rays (offsets +-0.25 px) for extended-grid pixels ``idx``.

        A sub-ray can only hit a quad seen by the pixel or one of its 4 neighbours, so each
        is intersected with those 5 candidates only (a sub-ray that misses all keeps radiance 0,
        which cannot happen in a closed room).
        """
        sc = self.scene
        H, W = qid.shape
        R = T_world_camera[:3, :3]
        c = T_world_camera[:3, 3]
        y, x = np.divmod(idx, W)
        cand = np.stack([qid[y, x], qid[np.maximum(y - 1, 0), x], qid[np.minimum(y + 1, H - 1), x],
                         qid[y, np.maximum(x - 1, 0)], qid[y, np.minimum(x + 1, W - 1)]], axis=1)  # (n,5)
        valid = cand >= 0
        cq = np.where(valid, cand, 0)
        Nq, Uq, Vq, Oq = sc.N[cq], sc.U[cq], sc.V[cq], sc.O[cq]  # (n,5,3)
        co = c - Oq
        num = -np.einsum("nkj,nkj->nk", co, Nq)
        cu = np.einsum("nkj,nkj->nk", co, Uq)
        cv = np.einsum("nkj,nkj->nk", co, Vq)
        A, Bq = sc.A[cq], sc.B[cq]
        d = self.B_sub[:, idx].astype(np.float64) @ R.T  # (4,n,3)
        d /= np.linalg.norm(d, axis=2, keepdims=True)
        dn = np.einsum("snj,nkj->snk", d, Nq)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / dn
        s = cu + t * np.einsum("snj,nkj->snk", d, Uq)
        r = cv + t * np.einsum("snj,nkj->snk", d, Vq)
        ok = valid & (dn < -1e-12) & (t > 1e-6) & (s >= 0) & (s <= A) & (r >= 0) & (r <= Bq)
        t = np.where(ok, t, np.inf)
        best = np.argmin(t, axis=2)  # (4,n)
        tb = np.take_along_axis(t, best[..., None], 2)[..., 0]
        hit = np.isfinite(tb)
        kb = np.where(hit, np.take_along_axis(np.broadcast_to(cand, t.shape), best[..., None], 2)[..., 0], -1)
        sb = np.take_along_axis(s, best[..., None], 2)[..., 0]
        rb = np.take_along_axis(r, best[..., None], 2)[..., 0]
        dnb = np.take_along_axis(dn, best[..., None], 2)[..., 0]
        fp = np.where(hit, tb, 0.0) / (self.f * np.sqrt(np.maximum(np.abs(dnb), 0.05)))
        vals = self.shade(kb.ravel().astype(np.int64), sb.ravel(), rb.ravel(), fp.ravel())
        return vals.reshape(4, -1).mean(axis=0)

    def from_key(self, key_img: np.ndarray, key_z: np.ndarray, T_key: np.ndarray, T_t: np.ndarray) -> np.ndarray:
        """Sensor image (H, W) at pose ``T_t`` warped from a keyframe rendered at ``T_key``.

        Exact for the rotation; the small translation between the two poses is applied
        with the keyframe depth at the same pixel (parallax of a few hundredths of a pixel).
        Vignetting (fixed to the sensor) is applied here.
        """
        cam, M = self.camera, self.M
        H, W = cam.height, cam.width
        Rk, Rt = T_key[:3, :3], T_t[:3, :3]
        Q = (Rk.T @ Rt).astype(np.float32)
        dc = (Rk.T @ (T_t[:3, 3] - T_key[:3, 3])).astype(np.float32)
        lam = self._lam_buf
        np.copyto(lam, key_z[M:M + H, M:M + W])
        lam[~np.isfinite(lam)] = np.float32(1e3)
        inv = np.float32(1.0) / lam
        bx, by = self._bx, self._by
        px = Q[0, 0] * bx + Q[0, 1] * by + Q[0, 2] + dc[0] * inv
        py = Q[1, 0] * bx + Q[1, 1] * by + Q[1, 2] + dc[1] * inv
        pz = Q[2, 0] * bx + Q[2, 1] * by + Q[2, 2] + dc[2] * inv
        iz = np.float32(1.0) / pz
        x = px * iz
        y = py * iz
        mx, my = self._distort_to_pixels(x, y)
        img = cv2.remap(key_img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return img * self.vignette

    def _distort_to_pixels(self, x: np.ndarray, y: np.ndarray):
        """Undistorted normalized (float32 arrays) -> raw pixel coordinates of the extended keyframe."""
        cam, M = self.camera, self.M
        if cam.distortion == "plumb_bob":
            k1, k2, p1, p2, k3 = (np.float32(c) for c in cam.coeffs)
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xy = x * y
            xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy
        else:
            uv = cam.normalized_to_pixels(np.stack([x.ravel(), y.ravel()], 1))
            return ((uv[:, 0] + M).astype(np.float32).reshape(x.shape),
                    (uv[:, 1] + M).astype(np.float32).reshape(x.shape))
        return (np.float32(cam.fx) * xd + np.float32(cam.cx + M), np.float32(cam.fy) * yd + np.float32(cam.cy + M))

    def render(self, T_world_camera: np.ndarray):
        """Sensor image (H, W) float32 (linear, vignetted) and z-depth (H, W) at this camera pose."""
        img, z = self.render_key(T_world_camera)
        M, H, W = self.M, self.camera.height, self.camera.width
        return img[M:M + H, M:M + W] * self.vignette, z[M:M + H, M:M + W]
