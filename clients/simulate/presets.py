"""Scene presets: rooms and corridors of textured planes and boxes, randomised by seed.

Every builder takes a ``numpy.random.Generator`` and returns ``(scene, T_room_lidar)``:
the scene in the room frame (z up, floor z = 0, metres) and the pose of the LiDAR
during the static stage (LiDAR x forward, y left, z up).  Surfaces lie 1-8 m from
the rig; boxes create depth discontinuities; patches give texture edges, some only
in the visible albedo (``kind="albedo"``, e.g. inks transparent in NIR), some only
in the NIR reflectivity (``kind="nir"``), most in both, with correlated values.

Presets (:data:`SCENES`): ``office``, ``corridor``, ``lab`` (cluttered boxes) and
``textureless`` (plain walls and one box: nearly no texture, for ill-conditioning).
"""

from __future__ import annotations

import numpy as np

from evlcal.service.errors import SimulationError

from .geometry import make_pose
from .scene import GeoEdge, Patch, Quad, Scene, box_quads, room_quads

__all__ = ["SCENES", "build_scene", "scene_names"]


# ---- texture patches -------------------------------------------------------------------
def _patch_values(rng, q: Quad, kind: str) -> tuple[float, float]:
    a0, n0 = q.albedo, q.nir
    if kind == "nir":
        sign = rng.choice([-1.0, 1.0]) if 0.25 < n0 < 0.75 else (-1.0 if n0 >= 0.75 else 1.0)
        return a0, float(np.clip(n0 + sign * rng.uniform(0.2, 0.4), 0.03, 0.98))
    # visible albedo change by a log factor 0.5-1.3 (3-6 event thresholds), away from the base
    for _ in range(20):
        f = rng.uniform(0.5, 1.3) * rng.choice([-1.0, 1.0])
        a = a0 * np.exp(f)
        if 0.04 <= a <= 0.95:
            break
    a = float(np.clip(a, 0.04, 0.95))
    if kind == "albedo":
        return a, n0
    n = n0 + 0.8 * (a - a0) + rng.normal(0.0, 0.05)
    if abs(n - n0) < 0.15:
        n = n0 + np.sign(a - a0 + 1e-9) * 0.15
    return a, float(np.clip(n, 0.03, 0.98))


def _rect_poly(s0, r0, w, h, angle=0.0) -> np.ndarray:
    c = np.array([s0 + w / 2, r0 + h / 2])
    pts = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    ca, sa = np.cos(angle), np.sin(angle)
    return pts @ np.array([[ca, sa], [-sa, ca]]) + c


def _disc_poly(cs, cr, rad, n=32) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([cs + rad * np.cos(a), cr + rad * np.sin(a)], 1)


def _bbox(poly):
    return poly[:, 0].min(), poly[:, 1].min(), poly[:, 0].max(), poly[:, 1].max()


def _free(q: Quad, poly, margin=0.06) -> bool:
    x0, y0, x1, y1 = _bbox(poly)
    if x0 < margin or y0 < margin or x1 > q.a - margin or y1 > q.b - margin:
        return False
    for p in q.patches:
        a0, b0, a1, b1 = _bbox(p.poly)
        if x0 < a1 + margin and a0 < x1 + margin and y0 < b1 + margin and b0 < y1 + margin:
            return False
    return True


def add_patch(q: Quad, rng, poly, kind: str, values: tuple[float, float] | None = None) -> bool:
    """Add a patch if it fits on the quad without touching others; True when added."""
    poly = np.asarray(poly, float)
    if not _free(q, poly):
        return False
    a, n = values if values is not None else _patch_values(rng, q, kind)
    q.patches.append(Patch(poly, a, n, kind))
    return True


def scatter_patches(q: Quad, rng, count: int, size=(0.2, 0.9), r_range=None, kinds=(0.6, 0.2, 0.2),
                    rotated=0.3, discs=0.1) -> None:
    """Random non-overlapping rectangles (some rotated) and discs on a quad.

    ``kinds`` are the probabilities of ("both", "albedo", "nir").
    """
    r_lo, r_hi = r_range or (0.0, q.b)
    for _ in range(count):
        kind = rng.choice(["both", "albedo", "nir"], p=np.asarray(kinds) / np.sum(kinds))
        for _try in range(30):
            w, h = rng.uniform(*size), rng.uniform(*size)
            if w > q.a * 0.8 or h > (r_hi - r_lo) * 0.8:
                continue
            s0 = rng.uniform(0, q.a - w)
            r0 = rng.uniform(r_lo, max(r_lo, r_hi - h))
            u = rng.uniform()
            if u < discs:
                poly = _disc_poly(s0 + w / 2, r0 + h / 2, min(w, h) / 2)
            elif u < discs + rotated:
                poly = _rect_poly(s0, r0, w * 0.7, h * 0.7, rng.uniform(-0.8, 0.8))
            else:
                poly = _rect_poly(s0, r0, w, h)
            if add_patch(q, rng, poly, kind):
                break


def add_skirting(q: Quad, rng, height=0.1) -> None:
    a, n = _patch_values(rng, q, "both")
    q.patches.append(Patch(_rect_poly(0.0, 0.0, q.a, height), a, n, "both"))


def add_door(q: Quad, rng, s0: float, width=0.9, height=2.05) -> None:
    if s0 < 0.1 or s0 + width > q.a - 0.1:
        return
    poly = _rect_poly(s0, 0.0, width, min(height, q.b - 0.2))
    a, n = _patch_values(rng, q, "both")
    q.patches = [p for p in q.patches if _bbox(p.poly)[3] > 0.11 or not (_bbox(p.poly)[0] < s0 + width + 0.05
                                                                           and _bbox(p.poly)[2] > s0 - 0.05)]
    q.patches.append(Patch(poly, a, n, "both"))


# ---- helpers --------------------------------------------------------------------------
_BASE_ALBEDO = {"floor": 0.35, "ceiling": 0.8, "wall": 0.65}
_BASE_NIR = {"floor": 0.4, "ceiling": 0.7, "wall": 0.6}


def _room(size, rng, albedo=None, nir=None) -> tuple[Scene, list[Quad]]:
    alb = dict(_BASE_ALBEDO, **(albedo or {}))
    nr = dict(_BASE_NIR, **(nir or {}))
    alb = {k: float(v * rng.uniform(0.9, 1.1)) for k, v in alb.items()}
    quads, edges = room_quads(size, alb, nr)
    scene = Scene("room", quads, [GeoEdge(p0, p1, a, b) for a, b, p0, p1 in edges], [], 0.5)
    return scene, quads


def _ceiling_lights(scene: Scene, size, rng, n=(2, 2), power=4.0) -> None:
    Lx, Ly, Lz = size
    for i in range(n[0]):
        for j in range(n[1]):
            p = np.array([(i + 0.5) * Lx / n[0], (j + 0.5) * Ly / n[1], Lz - 0.5]) + rng.normal(0, 0.2, 3) * [1, 1, 0]
            scene.lights.append((p, power * rng.uniform(0.8, 1.2)))


def _place_boxes(scene: Scene, rng, size, rig_xy, specs, keepout=1.3, wall_gap=0.25) -> list[tuple]:
    """Place boxes (dx, dy, dz, albedo, nir, name) on the floor without overlaps; returns footprints."""
    Lx, Ly, _ = size
    placed = []
    for dx, dy, dz, alb, nir, name in specs:
        for _try in range(200):
            yaw = rng.uniform(-0.6, 0.6)
            R = max(dx, dy) * 0.75
            cx = rng.uniform(R + wall_gap, Lx - R - wall_gap)
            cy = rng.uniform(R + wall_gap, Ly - R - wall_gap)
            if np.hypot(cx - rig_xy[0], cy - rig_xy[1]) < keepout + R:
                continue
            if cx < rig_xy[0] + 0.5:  # keep boxes in front of the rig
                continue
            if any(np.hypot(cx - px, cy - py) < R + pr + 0.15 for px, py, pr, *_ in placed):
                continue
            quads, edges = box_quads([cx, cy, dz / 2], (dx, dy, dz), yaw, alb, nir, name)
            for q in quads[:4]:
                q.grain = 0.03
                if rng.uniform() < 0.7 and min(q.a, q.b) > 0.25:
                    scatter_patches(q, rng, int(rng.integers(1, 3)), size=(0.1, min(q.a, q.b) * 0.6))
            scene.add(quads, edges, contact_faces=(5,))
            placed.append((cx, cy, R, dx, dy, dz, yaw, quads))
            break
    return placed


def _stack_box(scene: Scene, rng, base, alb, nir, name) -> None:
    cx, cy, R, dx, dy, dz, yaw, _ = base
    sx, sy, sz = dx * rng.uniform(0.45, 0.7), dy * rng.uniform(0.45, 0.7), rng.uniform(0.2, 0.45)
    rng.uniform(-0.3, 0.3)  # an unused draw, kept so that the seeds keep their scenes
    quads, edges = box_quads([cx, cy, dz + sz / 2], (sx, sy, sz), yaw, alb, nir, name)
    for q in quads[:4]:
        if rng.uniform() < 0.5 and min(q.a, q.b) > 0.2:
            scatter_patches(q, rng, 1, size=(0.08, min(q.a, q.b) * 0.6))
    scene.add(quads, edges, contact_faces=(5,))


def _rig(rng, x, y, z=1.2, yaw=0.0, pitch=0.0) -> np.ndarray:
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return make_pose(Rz @ Ry, [x, y, z])


def _wall_dressing(walls: list[Quad], rng, posters: int) -> None:
    for q in walls:
        add_skirting(q, rng)
        scatter_patches(q, rng, posters, size=(0.3, 1.1), r_range=(0.7, q.b - 0.2))


# ---- presets -----------------------------------------------------------------------------
def office(rng: np.random.Generator):
    size = (rng.uniform(7.0, 8.0), rng.uniform(5.0, 6.0), 2.8)
    scene, q = _room(size, rng)
    floor, ceiling, wx0, wx1, wy0, wy1 = q
    _wall_dressing([wx1, wy0, wy1], rng, posters=4)
    add_door(wx1, rng, rng.uniform(0.3, wx1.a - 1.3))
    scatter_patches(wy0, rng, 1, size=(1.2, 1.6), r_range=(0.8, 2.6), kinds=(1, 0, 0), rotated=0, discs=0)
    scatter_patches(floor, rng, 3, size=(0.6, 1.8), kinds=(0.5, 0.3, 0.2), rotated=0.5, discs=0.15)
    _ceiling_lights(scene, size, rng)
    rig_xy = (0.8, size[1] / 2 + rng.uniform(-0.4, 0.4))
    specs = [(1.4, 0.7, 0.75, 0.55, 0.6, "desk"), (0.5, 0.8, 1.8, 0.3, 0.35, "cabinet"),
             (0.6, 0.45, 0.45, 0.5, 0.55, "box1"), (0.5, 0.5, 1.1, 0.75, 0.7, "shelf"),
             (0.4, 0.4, 0.6, 0.2, 0.6, "bin")]
    placed = _place_boxes(scene, rng, size, rig_xy, specs)
    if placed:
        _stack_box(scene, rng, placed[0], 0.12, 0.15, "monitor")
    if len(placed) > 2:
        _stack_box(scene, rng, placed[2], 0.45, 0.5, "box2")
    T = _rig(rng, rig_xy[0], rig_xy[1], rng.uniform(1.1, 1.35), rng.uniform(-0.2, 0.2), rng.uniform(-0.05, 0.1))
    return scene, T


def corridor(rng: np.random.Generator):
    size = (rng.uniform(8.5, 9.5), rng.uniform(2.1, 2.6), 2.6)
    scene, q = _room(size, rng, albedo={"wall": 0.7, "floor": 0.3}, nir={"floor": 0.35})
    floor, ceiling, wx0, wx1, wy0, wy1 = q
    for w in (wy0, wy1):
        add_skirting(w, rng)
        s = rng.uniform(1.8, 2.8)
        while s < w.a - 1.2:
            add_door(w, rng, s)
            s += rng.uniform(2.0, 3.2)
        scatter_patches(w, rng, 4, size=(0.25, 0.8), r_range=(1.0, 2.2))
    add_skirting(wx1, rng)
    add_door(wx1, rng, wx1.a / 2 - 0.45 + rng.uniform(-0.3, 0.3))
    # ceiling light panels (bright, high NIR) and floor tape
    for x in np.arange(1.5, size[0] - 0.5, 2.0):
        add_patch(ceiling, rng, _rect_poly(size[1] / 2 - 0.3, x - 0.6, 0.6, 1.2), "both", (0.95, 0.9))
    add_patch(floor, rng, _rect_poly(size[0] * 0.55, size[1] / 2 - 0.04, 1.2, 0.08, rng.uniform(-0.6, 0.6)), "both")
    for x in np.arange(1.2, size[0] - 0.5, 2.0):
        scene.lights.append((np.array([x, size[1] / 2, size[2] - 0.45]), 2.5 * rng.uniform(0.8, 1.2)))
    rig_xy = (0.7, size[1] / 2 + rng.uniform(-0.2, 0.2))
    specs = [(0.5, 0.4, 0.9, 0.35, 0.3, "locker"), (0.45, 0.35, 0.4, 0.55, 0.5, "box1")]
    _place_boxes(scene, rng, size, rig_xy, specs, keepout=1.5, wall_gap=0.1)
    T = _rig(rng, rig_xy[0], rig_xy[1], rng.uniform(1.1, 1.3), rng.uniform(-0.1, 0.1), rng.uniform(-0.03, 0.06))
    return scene, T


def lab(rng: np.random.Generator):
    size = (rng.uniform(6.0, 7.0), rng.uniform(5.5, 6.5), 3.0)
    scene, q = _room(size, rng)
    floor, ceiling, wx0, wx1, wy0, wy1 = q
    _wall_dressing([wx1, wy0, wy1], rng, posters=3)
    scatter_patches(floor, rng, 2, size=(0.5, 1.2), rotated=0.5)
    _ceiling_lights(scene, size, rng, n=(2, 3), power=3.5)
    rig_xy = (0.8, size[1] / 2 + rng.uniform(-0.5, 0.5))
    specs = []
    for i in range(10):
        dz = rng.uniform(0.3, 1.5)
        specs.append((rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.9), dz, rng.uniform(0.15, 0.8), rng.uniform(0.2, 0.8), f"box{i}"))
    placed = _place_boxes(scene, rng, size, rig_xy, specs, keepout=1.2)
    for i, base in enumerate(placed[:3]):
        if base[5] < 1.0:
            _stack_box(scene, rng, base, rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), f"top{i}")
    T = _rig(rng, rig_xy[0], rig_xy[1], rng.uniform(1.1, 1.4), rng.uniform(-0.2, 0.2), rng.uniform(0.0, 0.12))
    return scene, T


def textureless(rng: np.random.Generator):
    size = (rng.uniform(6.0, 7.0), rng.uniform(5.0, 6.0), 2.8)
    scene, q = _room(size, rng, albedo={"wall": 0.7, "floor": 0.6, "ceiling": 0.75},
                     nir={"wall": 0.6, "floor": 0.55, "ceiling": 0.6})
    for qq in q:
        qq.grain = 0.005
    _ceiling_lights(scene, size, rng, n=(1, 2), power=3.0)
    rig_xy = (0.8, size[1] / 2 + rng.uniform(-0.3, 0.3))
    placed = _place_boxes(scene, rng, size, rig_xy, [(1.0, 1.0, 1.2, 0.65, 0.6, "block")], keepout=2.0)
    for item in placed:
        for qq in item[7]:
            qq.grain = 0.005
            qq.patches = []
    T = _rig(rng, rig_xy[0], rig_xy[1], 1.2, rng.uniform(-0.1, 0.1), 0.0)
    return scene, T


SCENES = {"office": office, "corridor": corridor, "lab": lab, "textureless": textureless}


def scene_names() -> list[str]:
    return sorted(SCENES)


def build_scene(name: str, rng: np.random.Generator):
    if name not in SCENES:
        raise SimulationError(f"unknown scene {name!r}; presets are {', '.join(scene_names())}")
    scene, T = SCENES[name](rng)
    scene.name = name
    return scene, T
