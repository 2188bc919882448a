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

Output: linear irradiance image (H, W) float32 (arbitrary units) and the z-depth
(metres, camera frame).  Depth discontinuities are point-sampled (one ray per
pixel) and then softened by the point-spread.
"""

from __future__ import annotations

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


class CameraRenderer:
    """Renders the scene (world frame) seen by ``camera`` at any pose."""

    def __init__(self, camera: CameraModel, scene: Scene, textures: list[QuadTexture], *,
                 blur_px: float = 0.6, vignetting: float = 0.25):
        self.camera = camera
        self.scene = scene
        self.textures = textures
        self.blur_px = float(blur_px)
        H, W = camera.height, camera.width
        xn = camera.normalized_lut().reshape(H, W, 2)
        self.B = np.concatenate([xn, np.ones((H, W, 1))], axis=2).astype(np.float32)
        self.bnorm = np.linalg.norm(self.B, axis=2).astype(np.float32)
        self.col_lo, self.col_hi = xn[:, :, 0].min(axis=0), xn[:, :, 0].max(axis=0)
        self.row_lo, self.row_hi = xn[:, :, 1].min(axis=1), xn[:, :, 1].max(axis=1)
        r2 = (xn[:, :, 0] ** 2 + xn[:, :, 1] ** 2)
        self.vignette = (1.0 - vignetting * r2 / r2.max()).astype(np.float32)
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
        H, W = self.camera.height, self.camera.width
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

    def render(self, T_world_camera: np.ndarray):
        """Linear image (H, W) float32 and z-depth (H, W) at this camera pose."""
        z, qid, S, Rr, cosi = self.raster(T_world_camera)
        H, W = z.shape
        img = np.zeros(H * W, np.float32)
        flat = qid.ravel()
        order = np.argsort(flat, kind="stable")
        counts = np.bincount(flat + 1, minlength=len(self.textures) + 1)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        fp = (z * self.bnorm).ravel() / (self.f * np.sqrt(np.maximum(cosi.ravel(), 0.05)))
        Sf, Rf = S.ravel(), Rr.ravel()
        for k in np.flatnonzero(counts[1:]):
            idx = order[bounds[k + 1]:bounds[k + 2]]
            tex = self.textures[k]
            lev = np.log2(np.maximum(fp[idx] / tex.texel, 1.0))
            nl = self.nlev[k]
            lev = np.minimum(lev, nl - 1)
            l0 = np.floor(lev).astype(np.int32)
            frac = (lev - l0).astype(np.float32)
            vals = np.empty(idx.size, np.float32)
            for L in np.unique(l0):
                sel = np.flatnonzero(l0 == L)
                s, r = Sf[idx[sel]], Rf[idx[sel]]
                v0 = sample_level(tex.radiance[L], tex.texel, int(L), s, r)
                if L + 1 < nl:
                    v1 = sample_level(tex.radiance[L + 1], tex.texel, int(L) + 1, s, r)
                    v0 = v0 + frac[sel] * (v1 - v0)
                vals[sel] = v0
            img[idx] = vals
        img = img.reshape(H, W) * self.vignette
        if self.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_px, borderType=cv2.BORDER_REPLICATE)
        return img, z
