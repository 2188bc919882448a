"""The true 3D edges of a scene (world frame) for scoring edge extraction.

Geometric edges come from the scene's :class:`GeoEdge` records, classified from
the static viewpoint (the LiDAR origin): both adjacent faces front-facing ->
``crease``; exactly one -> ``occlusion`` (a depth discontinuity); none ->
invisible, dropped.  Contact edges (a box standing on a surface) are creases.
Texture edges are the patch polygon sides (minus those on a quad's border,
which coincide with geometric edges).  Everything is cut into pieces of at most
``piece_m`` and each piece gets a visibility flag: its midpoint is not hidden
from the LiDAR origin nor from the camera centre (static stage).
"""

from __future__ import annotations

import numpy as np

from .scene import Scene

__all__ = ["true_edges"]


def _pieces(p0: np.ndarray, p1: np.ndarray, piece_m: float) -> np.ndarray:
    L = float(np.linalg.norm(p1 - p0))
    n = max(int(np.ceil(L / piece_m)), 1)
    a = np.linspace(0.0, 1.0, n + 1)[:, None]
    pts = p0 + a * (p1 - p0)
    return np.stack([pts[:-1], pts[1:]], axis=1)


def _visible(scene: Scene, mids: np.ndarray, eye: np.ndarray, tol: float = 0.03) -> np.ndarray:
    d = mids - eye
    dist = np.linalg.norm(d, axis=1)
    t, _, _, _ = scene.cast(eye, d / dist[:, None])
    return t >= dist - tol


def true_edges(scene: Scene, eyes: list[np.ndarray], piece_m: float = 0.1):
    """(segments (M,2,3), types, geometry, also_albedo (M,), visible (M,)) in the scene's frame."""
    segs, types, geom, also = [], [], [], []
    view = np.asarray(eyes[0], float)
    for e in scene.edges:
        mid = 0.5 * (e.p0 + e.p1)
        fa = float(scene.N[e.qa] @ (view - mid)) > 1e-6
        fb = float(scene.N[e.qb] @ (view - mid)) > 1e-6
        if not (fa or fb):
            continue
        g = "crease" if (fa and fb) or e.contact else "occlusion"
        pcs = _pieces(e.p0, e.p1, piece_m)
        segs.append(pcs)
        types += ["depth"] * len(pcs)
        geom += [g] * len(pcs)
        also += [True] * len(pcs)
    for k, q in enumerate(scene.quads):
        if float(scene.N[k] @ (view - q.o)) <= 0:
            continue
        for p in q.patches:
            poly = np.asarray(p.poly, float)
            for i in range(len(poly)):
                a, b = poly[i], poly[(i + 1) % len(poly)]
                on_border = any(abs(a[j] - lim) < 1e-3 and abs(b[j] - lim) < 1e-3
                                for j, lim in ((0, 0.0), (0, q.a), (1, 0.0), (1, q.b)))
                if on_border:
                    continue
                pcs = _pieces(q.to_world(a[0], a[1]), q.to_world(b[0], b[1]), piece_m)
                segs.append(pcs)
                if p.kind == "albedo":
                    types += ["albedo"] * len(pcs)
                    also += [True] * len(pcs)
                else:
                    types += ["reflectivity"] * len(pcs)
                    also += [p.kind == "both"] * len(pcs)
                geom += ["texture"] * len(pcs)
    if not segs:
        return np.zeros((0, 2, 3)), [], [], np.zeros(0, bool), np.zeros(0, bool)
    S = np.concatenate(segs, axis=0)
    mids = S.mean(axis=1)
    vis = np.ones(len(S), bool)
    for eye in eyes:
        vis &= _visible(scene, mids, np.asarray(eye, float))
    return S, types, geom, np.asarray(also, bool), vis
