"""Texture maps of the quads: visible radiance (albedo x baked irradiance) and NIR reflectivity.

Each quad gets two float32 images over its ``(s, r)`` rectangle with square texels
of ``texel`` metres (row = r, column = s; texel centres at ``(i + 0.5) * texel``):

* ``radiance`` - Lambertian albedo times the irradiance of the lamps
  (``ambient + sum V P max(0, n.l) / (d^2 + 1.5 m^2)``, V a soft shadow term from shadow
  rays), baked once since lights are static; shadows are camera-only edges that are in
  no truth edge list, as in real rooms;
  what the event camera sees (arbitrary linear units);
* ``nir`` - near-infrared reflectivity in [0, 1] (> 1 for retro-reflectors),
  what the LiDAR's return energy scales with.

Patch polygons are rasterised anti-aliased (4x4 supersampled coverage), so a
texture edge is a one-texel ramp at its exact position.  A mip pyramid
(``cv2.pyrDown``) lets the camera sample at its pixel footprint, which keeps
far or grazing textures from aliasing into spurious events.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .scene import Quad, Scene

__all__ = ["QuadTexture", "build_textures", "sample_level"]

_SS = 4  # supersampling of patch coverage


@dataclass
class QuadTexture:
    texel: float
    radiance: list[np.ndarray]  # mip pyramid, level 0 first
    nir: np.ndarray


def _coverage(poly_tex: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Anti-aliased coverage of a polygon given in texel units, cropped to its bbox."""
    h, w = shape
    x0 = max(int(np.floor(poly_tex[:, 0].min())) - 1, 0)
    x1 = min(int(np.ceil(poly_tex[:, 0].max())) + 1, w)
    y0 = max(int(np.floor(poly_tex[:, 1].min())) - 1, 0)
    y1 = min(int(np.ceil(poly_tex[:, 1].max())) + 1, h)
    if x1 <= x0 or y1 <= y0:
        return np.zeros((0, 0), np.float32), (0, 0, 0, 0)
    canvas = np.zeros(((y1 - y0) * _SS, (x1 - x0) * _SS), np.uint8)
    shift = 4
    pts = np.round((poly_tex - [x0, y0]) * _SS * (1 << shift) - 0.5 * (1 << shift)).astype(np.int32)
    cv2.fillPoly(canvas, [pts.reshape(-1, 1, 2)], 255, lineType=cv2.LINE_8, shift=shift)
    cov = cv2.resize(canvas.astype(np.float32) / 255.0, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    return cov, (y0, y1, x0, x1)


def _grain(rng: np.random.Generator, shape, amp: float) -> np.ndarray:
    """Smooth multiplicative fine texture ~ 1 +- amp (blobs of a few texels), drawn at half
    resolution and upsampled."""
    if amp <= 0:
        return np.ones(shape, np.float32)
    h, w = shape
    g = rng.standard_normal((h // 2 + 2, w // 2 + 2)).astype(np.float32)
    g = cv2.GaussianBlur(g, (0, 0), 1.0)
    g = cv2.resize(g, (w, h), interpolation=cv2.INTER_LINEAR)
    g /= max(float(g.std()), 1e-6)
    return (1.0 + amp * g).astype(np.float32)


def _irradiance(scene: Scene, q: Quad, S: np.ndarray, Rr: np.ndarray, shadows: bool = True) -> np.ndarray:
    """Irradiance on a grid of quad points: ambient + soft-shadowed diffuse lamps.

    Shadows: a shadow ray per grid point and lamp; the 0/1 visibility is blurred over
    ~7 cm (``1.5`` grid cells) for the penumbra of a lamp that is a diffuser, not a point.
    """
    P = q.o + S[..., None] * q.u + Rr[..., None] * q.v
    n = q.n
    E = np.full(S.shape, scene.ambient, np.float64)
    for pos, power in scene.lights:
        d = np.asarray(pos) - P
        dist2 = np.einsum("...j,...j->...", d, d)
        dist = np.sqrt(dist2)
        cos = np.einsum("...j,j->...", d, n) / dist
        lit = power * np.maximum(cos, 0.0) / (dist2 + 1.5)  # + 1.5 m^2: lamps are diffusers, not points
        if shadows and np.any(cos > 0):
            sel = (cos > 0).ravel()
            dirs = (d / dist[..., None]).reshape(-1, 3)[sel]
            org = (P + 1e-3 * n).reshape(-1, 3)[sel]
            t, _, _, _ = scene.cast(org, dirs)
            vis = np.ones(S.size, np.float32)
            vis[np.flatnonzero(sel)] = (t >= dist.ravel()[sel] - 1e-3).astype(np.float32)
            vis = cv2.GaussianBlur(vis.reshape(S.shape), (0, 0), 1.5, borderType=cv2.BORDER_REPLICATE)
            lit = lit * vis
        E += lit
    return E


def build_textures(scene: Scene, rng: np.random.Generator, max_texels: int = 1600) -> list[QuadTexture]:
    """Rasterise every quad's patches and bake lighting.  Texel ~ 5 mm, fewer for big quads."""
    out = []
    for q in scene.quads:
        texel = max(0.005, max(q.a, q.b) / max_texels)
        w = max(int(np.ceil(q.a / texel)), 2)
        h = max(int(np.ceil(q.b / texel)), 2)
        alb = np.full((h, w), q.albedo, np.float32)
        nir = np.full((h, w), q.nir, np.float32)
        for p in q.patches:
            cov, (y0, y1, x0, x1) = _coverage(np.asarray(p.poly) / texel, (h, w))
            if cov.size == 0:
                continue
            a_sub = alb[y0:y1, x0:x1]
            n_sub = nir[y0:y1, x0:x1]
            a_sub += cov * (np.float32(p.albedo) - a_sub)
            n_sub += cov * (np.float32(p.nir) - n_sub)
        alb *= _grain(rng, (h, w), q.grain)
        nir *= _grain(rng, (h, w), 0.5 * q.grain)
        # irradiance at a coarse grid, upsampled (it is smooth)
        step = max(1, int(round(0.05 / texel)))
        hs, ws = max(h // step, 2), max(w // step, 2)
        S, Rr = np.meshgrid((np.arange(ws) + 0.5) * q.a / ws, (np.arange(hs) + 0.5) * q.b / hs)
        E = _irradiance(scene, q, S, Rr).astype(np.float32)
        E = cv2.resize(E, (w, h), interpolation=cv2.INTER_LINEAR)
        rad = alb * E
        levels = [cv2.GaussianBlur(rad, (0, 0), 0.5)]
        while min(levels[-1].shape) > 4 and len(levels) < 10:
            levels.append(cv2.pyrDown(levels[-1]))
        out.append(QuadTexture(texel, levels, nir))
    return out


def sample_level(img: np.ndarray, texel: float, level: int, s: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Bilinear sample of mip ``level`` at quad coordinates (s, r) metres.

    ``cv2.pyrDown`` centres texel i of level L on texel ``2**L * i`` of level 0.
    """
    n = int(np.size(s))
    if n == 0:
        return np.zeros(0, np.float32)
    scale = 1.0 / (1 << level)
    cols = 256
    m = -(-n // cols) * cols
    mx = np.zeros(m, np.float32)
    my = np.zeros(m, np.float32)
    mx[:n] = (np.ravel(s) / texel - 0.5) * scale
    my[:n] = (np.ravel(r) / texel - 0.5) * scale
    out = cv2.remap(img, mx.reshape(-1, cols), my.reshape(-1, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1)[:n]
