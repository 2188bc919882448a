"""Scene geometry: one-sided textured rectangles (quads), rooms and boxes built from them.

Frames and units: metres.  A scene is first built in a *room* frame (z up,
floor at z = 0) by a preset, then moved into the simulator's *world* frame
(the LiDAR frame during the static stage) with :meth:`Scene.transformed`.

A :class:`Quad` is ``{o + s u + r v : 0 <= s <= a, 0 <= r <= b}`` with unit,
orthogonal ``u, v``; its normal ``n = u x v`` points to the side it is seen
from (inwards for room walls, outwards for box faces).  Each quad carries
texture *patches*: polygons in its ``(s, r)`` coordinates with their own
visible albedo and near-infrared (NIR) reflectivity.  Geometric edges
(box edges, room corners) are kept as :class:`GeoEdge` records with the two
quads that meet there, so the simulator can tell occluding from crease edges.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from evlcal.service.errors import SimulationError

__all__ = ["Patch", "Quad", "GeoEdge", "Scene", "room_quads", "box_quads", "cast_rays"]


@dataclass
class Patch:
    """A texture polygon on a quad: vertices (P,2) in the quad's (s, r) metres.

    ``kind`` is ``"both"`` (albedo and NIR differ from the quad's base),
    ``"albedo"`` (visible only to the camera, NIR equals the base) or ``"nir"``
    (visible only to the LiDAR, albedo equals the base).
    """

    poly: np.ndarray
    albedo: float
    nir: float
    kind: str


@dataclass
class Quad:
    """One-sided textured rectangle (see module doc).  ``name`` is for humans."""

    o: np.ndarray
    u: np.ndarray
    v: np.ndarray
    a: float
    b: float
    albedo: float
    nir: float
    name: str = ""
    patches: list[Patch] = field(default_factory=list)
    grain: float = 0.02  # relative amplitude of fine albedo texture (below the event threshold)

    @property
    def n(self) -> np.ndarray:
        return np.cross(self.u, self.v)

    def corners(self) -> np.ndarray:
        o, u, v = self.o, self.u, self.v
        return np.array([o, o + self.a * u, o + self.a * u + self.b * v, o + self.b * v])

    def to_world(self, s: np.ndarray, r: np.ndarray) -> np.ndarray:
        return self.o + np.asarray(s)[..., None] * self.u + np.asarray(r)[..., None] * self.v

    def transformed(self, T: np.ndarray) -> "Quad":
        R, t = T[:3, :3], T[:3, 3]
        return Quad(R @ self.o + t, R @ self.u, R @ self.v, self.a, self.b, self.albedo, self.nir,
                    self.name, self.patches, self.grain)

    def describe(self) -> dict:
        return {"name": self.name, "o": self.o.tolist(), "u": self.u.tolist(), "v": self.v.tolist(),
                "a": float(self.a), "b": float(self.b), "albedo": float(self.albedo), "nir": float(self.nir)}


@dataclass
class GeoEdge:
    """A geometric edge p0-p1 where quads ``qa`` and ``qb`` meet (indices into Scene.quads).

    ``contact`` marks an edge where a box stands on another surface (always a crease).
    """

    p0: np.ndarray
    p1: np.ndarray
    qa: int
    qb: int
    contact: bool = False


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def room_quads(size, albedo: dict, nir: dict) -> tuple[list[Quad], list[tuple[int, int, np.ndarray, np.ndarray]]]:
    """Inward-facing floor, ceiling and four walls of ``[0,Lx]x[0,Ly]x[0,Lz]``.

    Returns the quads (floor, ceiling, wall_x0, wall_x1, wall_y0, wall_y1) and the
    12 corner edges as (ia, ib, p0, p1) with indices into that list.
    """
    Lx, Ly, Lz = (float(v) for v in size)
    ex, ey, ez = np.eye(3)
    q = [
        Quad(np.zeros(3), ex, ey, Lx, Ly, albedo["floor"], nir["floor"], "floor"),
        Quad(np.array([0, 0, Lz]), ey, ex, Ly, Lx, albedo["ceiling"], nir["ceiling"], "ceiling"),
        Quad(np.zeros(3), ey, ez, Ly, Lz, albedo["wall"], nir["wall"], "wall_x0"),
        Quad(np.array([Lx, Ly, 0]), -ey, ez, Ly, Lz, albedo["wall"], nir["wall"], "wall_x1"),
        Quad(np.array([Lx, 0, 0]), -ex, ez, Lx, Lz, albedo["wall"], nir["wall"], "wall_y0"),
        Quad(np.array([0, Ly, 0]), ex, ez, Lx, Lz, albedo["wall"], nir["wall"], "wall_y1"),
    ]
    P = lambda x, y, z: np.array([x, y, z], float)  # noqa: E731
    edges = [
        (0, 2, P(0, 0, 0), P(0, Ly, 0)), (0, 3, P(Lx, 0, 0), P(Lx, Ly, 0)),
        (0, 4, P(0, 0, 0), P(Lx, 0, 0)), (0, 5, P(0, Ly, 0), P(Lx, Ly, 0)),
        (1, 2, P(0, 0, Lz), P(0, Ly, Lz)), (1, 3, P(Lx, 0, Lz), P(Lx, Ly, Lz)),
        (1, 4, P(0, 0, Lz), P(Lx, 0, Lz)), (1, 5, P(0, Ly, Lz), P(Lx, Ly, Lz)),
        (2, 4, P(0, 0, 0), P(0, 0, Lz)), (2, 5, P(0, Ly, 0), P(0, Ly, Lz)),
        (3, 4, P(Lx, 0, 0), P(Lx, 0, Lz)), (3, 5, P(Lx, Ly, 0), P(Lx, Ly, Lz)),
    ]
    return q, edges


def box_quads(center, size, yaw: float, albedo: float, nir: float, name: str,
              face_albedo: dict | None = None) -> tuple[list[Quad], list[tuple[int, int, np.ndarray, np.ndarray]]]:
    """Outward-facing faces of a box (room frame, z up) and its 12 edges.

    ``center`` is the box centre, ``size`` (dx, dy, dz), ``yaw`` the rotation about z (rad).
    Faces are ordered +x, -x, +y, -y, +z (top), -z (bottom); edges as (ia, ib, p0, p1)
    with face indices local to this list.  ``face_albedo`` may override per face name.
    """
    c = np.asarray(center, float)
    hx, hy, hz = (0.5 * float(v) for v in size)
    cy, sy = np.cos(yaw), np.sin(yaw)
    ex = np.array([cy, sy, 0.0])
    ey = np.array([-sy, cy, 0.0])
    ez = np.array([0.0, 0.0, 1.0])
    fa = face_albedo or {}
    # (name, origin, u, v, a, b) with u x v = outward normal
    spec = [
        ("+x", c + hx * ex - hy * ey - hz * ez, ey, ez, 2 * hy, 2 * hz),
        ("-x", c - hx * ex + hy * ey - hz * ez, -ey, ez, 2 * hy, 2 * hz),
        ("+y", c + hy * ey + hx * ex - hz * ez, -ex, ez, 2 * hx, 2 * hz),
        ("-y", c - hy * ey - hx * ex - hz * ez, ex, ez, 2 * hx, 2 * hz),
        ("+z", c + hz * ez - hx * ex - hy * ey, ex, ey, 2 * hx, 2 * hy),
        ("-z", c - hz * ez - hx * ex - hy * ey, ey, ex, 2 * hy, 2 * hx),
    ]
    quads = [Quad(o, u, v, a, b, fa.get(nm, albedo), nir, f"{name}{nm}") for nm, o, u, v, a, b in spec]
    corner = lambda i, j, k: c + i * hx * ex + j * hy * ey + k * hz * ez  # noqa: E731
    edges = []
    # edges parallel to z: between an x face and a y face
    for fi, i in ((0, 1), (1, -1)):
        for fj, j in ((2, 1), (3, -1)):
            edges.append((fi, fj, corner(i, j, -1), corner(i, j, 1)))
    # edges parallel to x (between a y face and top/bottom) and to y (between an x face and top/bottom)
    for fk, k in ((4, 1), (5, -1)):
        for fj, j in ((2, 1), (3, -1)):
            edges.append((fj, fk, corner(-1, j, k), corner(1, j, k)))
        for fi, i in ((0, 1), (1, -1)):
            edges.append((fi, fk, corner(i, -1, k), corner(i, 1, k)))
    return quads, edges


class Scene:
    """Quads, geometric edges and point lights (room or world frame, metres).

    ``lights`` is a list of ``(position (3,), power)``; ``ambient`` the
    irradiance every surface gets regardless of lights (inter-reflections).
    """

    def __init__(self, name: str, quads: list[Quad], edges: list[GeoEdge], lights: list[tuple[np.ndarray, float]],
                 ambient: float, frame: str = "room"):
        if not quads:
            raise SimulationError(f"scene {name!r} has no surfaces")
        self.name = name
        self.quads = quads
        self.edges = edges
        self.lights = lights
        self.ambient = float(ambient)
        self.frame = frame
        self._pack()

    def _pack(self) -> None:
        self.O = np.array([q.o for q in self.quads])
        self.U = np.array([q.u for q in self.quads])
        self.V = np.array([q.v for q in self.quads])
        self.N = np.cross(self.U, self.V)
        self.A = np.array([q.a for q in self.quads])
        self.B = np.array([q.b for q in self.quads])

    def transformed(self, T: np.ndarray, frame: str) -> "Scene":
        """The same scene with every coordinate mapped by ``T`` (4x4)."""
        R, t = T[:3, :3], T[:3, 3]
        quads = [q.transformed(T) for q in self.quads]
        edges = [GeoEdge(R @ e.p0 + t, R @ e.p1 + t, e.qa, e.qb, e.contact) for e in self.edges]
        lights = [(R @ p + t, w) for p, w in self.lights]
        return Scene(self.name, quads, edges, lights, self.ambient, frame)

    def add(self, quads: list[Quad], edges: list[tuple[int, int, np.ndarray, np.ndarray]],
            contact_faces: tuple[int, ...] = ()) -> None:
        """Append quads and their local edges (edges touching a face in ``contact_faces`` are contacts)."""
        base = len(self.quads)
        self.quads.extend(quads)
        for ia, ib, p0, p1 in edges:
            self.edges.append(GeoEdge(p0, p1, base + ia, base + ib, ia in contact_faces or ib in contact_faces))
        self._pack()

    def cast(self, origins: np.ndarray, dirs: np.ndarray, chunk: int = 16384, quads=None, margin_per_m: float = 0.0):
        """Cast rays; returns (t, quad index, s, r[, ambiguous]); t = inf / index -1 where nothing is hit.

        ``origins`` (3,) or (M,3), ``dirs`` (M,3) unit (t is then the range in metres).
        ``quads`` restricts the test to these quad indices (see :meth:`cull`).  With
        ``margin_per_m > 0`` a fifth array flags rays passing within ``t * margin_per_m``
        of the border of the hit quad or of a nearer quad (a beam footprint may straddle).
        """
        return cast_rays(self, origins, dirs, chunk, quads, margin_per_m)

    def cull(self, origins: np.ndarray, dirs: np.ndarray, slack_rad: float = 0.02) -> np.ndarray:
        """Indices of quads that rays from ``origins`` (3,)/(M,3) along unit ``dirs`` can hit:
        front-facing for some origin and inside the rays' bounding cone (conservative)."""
        o = np.asarray(origins, np.float64).reshape(-1, 3)
        lo, hi = o.min(axis=0), o.max(axis=0)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        front = np.max(np.einsum("ckj,kj->ck", corners[:, None, :] - self.O[None], self.N), axis=0) > -1e-9
        d = np.asarray(dirs, np.float64)
        m = d.mean(axis=0)
        nm = np.linalg.norm(m)
        keep = front
        if nm > 0.3:
            m /= nm
            half = float(np.arccos(np.clip(np.min(d @ m), -1.0, 1.0))) + slack_rad
            centre = 0.5 * (lo + hi)
            orad = 0.5 * float(np.linalg.norm(hi - lo))
            qc = self.O + 0.5 * (self.A[:, None] * self.U + self.B[:, None] * self.V)
            qr = 0.5 * np.hypot(self.A, self.B) + orad
            v = qc - centre
            dist = np.linalg.norm(v, axis=1)
            ang = np.arccos(np.clip((v @ m) / np.maximum(dist, 1e-9), -1.0, 1.0))
            spread = np.where(dist > qr, np.arcsin(np.clip(qr / np.maximum(dist, 1e-9), 0.0, 1.0)), np.pi)
            keep = keep & (ang - spread <= half)
        return np.flatnonzero(keep)


def cast_rays(scene: Scene, origins, dirs, chunk: int = 16384, quads=None, margin_per_m: float = 0.0):
    """See :meth:`Scene.cast`.  Computes in float32 (10 um at 10 m), returns float64."""
    f4 = np.float32
    dirs = np.asarray(dirs, f4)
    M = dirs.shape[0]
    origins = np.asarray(origins, f4)
    single = origins.ndim == 1
    t_out = np.full(M, np.inf)
    k_out = np.full(M, -1, np.int32)
    s_out = np.zeros(M)
    r_out = np.zeros(M)
    amb_out = np.zeros(M, bool)
    sel = np.arange(len(scene.quads)) if quads is None else np.asarray(quads, np.int64)
    if sel.size == 0 or M == 0:
        return (t_out, k_out, s_out, r_out, amb_out) if margin_per_m > 0 else (t_out, k_out, s_out, r_out)
    Nq, Uq, Vq, Oq = scene.N[sel], scene.U[sel], scene.V[sel], scene.O[sel]
    Aq, Bq = scene.A[sel].astype(f4), scene.B[sel].astype(f4)
    NUV = np.ascontiguousarray(np.concatenate([Nq, Uq, Vq], axis=0).T.astype(f4))  # (3, 3K)
    K = sel.size
    nO = np.einsum("kj,kj->k", Nq, Oq).astype(f4)
    uO = np.einsum("kj,kj->k", Uq, Oq).astype(f4)
    vO = np.einsum("kj,kj->k", Vq, Oq).astype(f4)
    for i0 in range(0, M, chunk):
        d = dirs[i0:i0 + chunk]
        c = origins if single else origins[i0:i0 + chunk]
        proj = d @ NUV
        dn, du, dv = proj[:, :K], proj[:, K:2 * K], proj[:, 2 * K:]
        cp = c @ NUV
        if single:
            cn, cu, cv = cp[None, :K], cp[None, K:2 * K], cp[None, 2 * K:]
        else:
            cn, cu, cv = cp[:, :K], cp[:, K:2 * K], cp[:, 2 * K:]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (nO - cn) / dn
        s = (cu - uO) + t * du
        r = (cv - vO) + t * dv
        front = (dn < f4(-1e-9)) & (t > f4(1e-6))
        ok = front & (s >= 0) & (s <= Aq) & (r >= 0) & (r <= Bq)
        tt = np.where(ok, t, np.inf)
        k = np.argmin(tt, axis=1)
        rows = np.arange(len(k))
        tk = tt[rows, k]
        hit = np.isfinite(tk)
        t_out[i0:i0 + chunk] = tk
        k_out[i0:i0 + chunk] = np.where(hit, sel[k], -1)
        s_out[i0:i0 + chunk] = s[rows, k]
        r_out[i0:i0 + chunk] = r[rows, k]
        if margin_per_m > 0:
            m = np.abs(t) * f4(margin_per_m)
            near = front & (s >= -m) & (s <= Aq + m) & (r >= -m) & (r <= Bq + m)
            mk = m[rows, k]
            sk, rk = s[rows, k], r[rows, k]
            deep = hit & (sk >= mk) & (sk <= Aq[k] - mk) & (rk >= mk) & (rk <= Bq[k] - mk)
            tk_cmp = np.where(hit, tk, np.inf)
            in_front = near & (t < tk_cmp[:, None] - f4(1e-5))
            amb_out[i0:i0 + chunk] = ~deep | in_front.any(axis=1)
    if margin_per_m > 0:
        return t_out, k_out, s_out, r_out, amb_out
    return t_out, k_out, s_out, r_out
