"""3D edges from the static cloud P_s (paper section III-B, Figs. 4, 6 and 8).

Pipeline of :func:`extract_edges`:

1. **Virtual LiDAR image** (:class:`VirtualImageModel`): a pinhole image for
   solid-state LiDARs (Livox; optical axis = the mean viewing direction, "up" = LiDAR
   +z), a spherical azimuth/elevation image for spinning ones or any field of view
   wider than ``max_pinhole_half_angle_deg``.  The resolution defaults to a value
   derived from the point density (about ``points_per_pixel`` points per pixel; for a
   spinning LiDAR one ring per row and one firing azimuth per column, each ring and
   column on a pixel centre, the seam between two columns).
2. **Depth and reflectivity images**: per pixel, the *foreground cluster* - from the
   nearest point, the run of ranges without a gap larger than
   ``max(depth_tol_m, depth_tol_rel * r)`` (grown ``cluster_steps`` times, so a surface
   seen at a grazing angle stays one cluster) - gives the depth (mean range), the
   reflectivity (mean) and the 3D centre.  Holes are filled with a median filter on
   8-bit images (``cv2.medianBlur`` needs uint8 for k >= 7); only holes are replaced.
3. **Canny** on the 8-bit log-depth image and on the 8-bit reflectivity image.  Depth
   edge pixels are kept only where the log depth *jumps* (a step larger than the slope
   on both sides by ``log(1 + depth_edge_ratio)``), so surfaces seen at grazing angles
   do not make edges; each is moved to the NEAR (foreground) end of its jump.  An
   optional crease detector (``crease_deg``, off by default: on the simulator it cost
   more precision than it gained coverage) marks where the surface normal turns.
4. **Depth priority**: a reflectivity edge pixel is dropped when a depth edge lies in
   its 5x5 neighbourhood (the first-echo artefacts of Fig. 6); ``depth_priority=False``
   turns the rule off.  On a ring image the window spans +-``ring_priority_rows`` rings
   (default 1: 3 x 5 pixels; 5 rings are 6 deg and took true reflectivity edges near depth
   edges; on the simulator's spinning32 the 3 x 5 window still removes all the spurious
   first-echo reflectivity points: 17 per scene without the rule).  Edge pixels within
   ``border_px`` of unobserved image regions are
   dropped (the border of the data is not an edge).
5. **Lifting**: a reflectivity edge pixel becomes the centre of its foreground cluster;
   a depth edge pixel takes the bearing of its foreground points in the half-pixel band
   next to the jump (the near side only: the far side is not where the image edge is)
   and, with ``depth_edge_range="cluster"`` (default), the mean range of the pixel's whole
   foreground cluster (``"band"``: the band's own centre, fewer points, noisier).  Points
   are moved along their ray onto the plane fitted to the (2 ``plane_half`` + 1)^2
   window when it is planar (averages the range noise; ``plane_depth_edges=False`` keeps
   depth edges off it); with ``plane_same_side`` (default) a reflectivity edge's plane
   is fitted to the pixels on its own side of the edge only (reflectivity nearer its
   side's than the partner's), so an edge on a crease between two surfaces still has
   one plane.  ``plane_max_rms_m`` also accepts windows whose plane RMS is below it
   (off by default: it moved many depth edges onto wrong planes).  Where the LiDAR
   samples the edge sparsely (the partner pixel across the edge is more than
   ``gap_factor`` fine pixels away in angle, e.g. between the rings of a spinning
   LiDAR) the edge lies on one of the rays between the two bearings: a plane is fitted
   to each side (the pixels behind the edge pixel and behind its partner, a window about
   square in angle, depth within ``gap_rel_tol``); where the planes differ by > 30 deg
   and meet inside the gap (a crease sampled sparsely: the wall-ceiling corner between
   two rings) the point is their intersection, otherwise (an occluding contour, a
   texture edge: it can be anywhere in the gap) the middle of the gap on the plane of
   the edge pixel's side.  With ``crease_check`` (default) every edge point with a partner
   is tested so, the planes having to differ by > 30 deg and meet between the two pixels:
   an edge on a crease (found by its reflectivity change or a depth step at a grazing
   surface) is then the intersection of its two surfaces, not the pixel beside it (the
   spinning LiDAR's view of the analytic room's vertical corners: within 2 cm 11 % ->
   84 %; simulator, Avia 1 s, precision 0.856 -> 0.885 office, 0.883 -> 0.905 lab).
   **Ring crossings** (``ring_crossings``, ring images only): an edge that crosses a ring
   steps between two columns of that ring (0.35 deg apart on a 32-ring, 1024-column LiDAR)
   rather than between two rings (1.3-1.45 deg); the pixel's Sobel direction, in pixel units
   on such a grid, points across the rings for any edge flatter than ~75 deg.  So a depth
   edge pixel whose log depth also jumps along its ring (beyond the slope, as above) takes
   that neighbour as its partner, and a reflectivity edge pixel takes its neighbour along the
   ring when the reflectivity steps there by at least ``ring_refl_step`` and
   ``ring_refl_share`` of the step to its other partner; the point is placed half a column
   towards the partner (on the pixel itself when its reflectivity lies between its two
   neighbours' - the beam straddled the edge, ``ring_mixed_share``), or on the side planes'
   crease; a depth crossing goes ``ring_depth_cross_s`` (0.3) of a column towards its partner,
   not half: the near pixel's beam returns the foreground once part of its footprint hits it, so
   the contour lies nearer the near pixel (simulator: median 0.3 of the column, the previous
   measurement; spinning32 1 s, sampling rule, precision +0.002 lab, with
   ``bridge_pair_cos`` 0.5 office 0.922 / 0.698 -> 0.920 / 0.703, lab 0.901 / 0.632 -> 0.903 /
   0.636).  The edge's other pixels (partner in the next ring) stay in the gap, half a ring
   gap from their partner (dropping those next to crossings raised the simulator precision
   only with a line projection across columns, and made a lab calibration worse).
   **Column creases** (``ring_column_creases``, ring images only): all rings fire at a column's
   azimuth, so a plane's pixels in one column lie on one line; where the lines of rows v - 1, v
   and v + 1, v + 2 turn by more than ``ring_crease_deg`` (and by ``ring_crease_sigmas`` times
   their noise, from each pixel's range spread) and meet between the two rings' rays, a crease
   point is added there (floor-wall, wall-ceiling and box-top corners, which make no step for
   Canny; simulator spinning32 1 s, sampling rule, coverage office 0.596 -> 0.676, lab 0.519
   -> 0.601 at unchanged precision).  No chord and no crease crosses a log-depth jump between
   two rows; the near end of a jump is on its surface (a box top seen in two rings, +0.02 lab).
   With ``ring_crease_cols`` the same lines along the rings (``ring_crease_cols`` columns each
   side, the middle pixel on the chord) give crease candidates between two columns, kept where
   the side planes meet between them and placed there, like ring crossings (a vertical box
   corner whose faces look alike to the LiDAR).  The first and last ring pairs are not taken for
   a jump by the slope test alone (the slope beyond them is unknown; a ceiling seen at a grazing
   angle by the top two rings recedes fast: ``ring_end_pairs_open``).  **Single-ring creases**
   (``ring_single_creases``): where one surface of a crease is seen by one ring only (a ceiling in
   the top ring, a floor in the bottom one, a box top) and the other by three collinear rows of
   the column, the corner is taken as square and placed at the foot of the lone pixel on the
   other surface's line, kept where that lies between the two rings' rays (spinning32 1 s,
   sampling rule, coverage office 0.706 -> 0.722, lab 0.662 -> 0.683).  A depth crossing whose
   near surface recedes along the ring (``ring_depth_extrapolate``: a box side seen at a grazing
   angle) takes its range from the line of the near pixel and the one behind it, extended to the
   crossing's bearing (the contour is where that surface ends), when the two ranges are within
   ``ring_extrapolate_rel``.  A reflectivity edge in a sampling gap (``ring_refl_chord``) is
   placed on the chord of its pixel and its partner (one surface's two samples in one column or
   ring: exact for a plane) where their ranges agree within ``ring_chord_rel`` (1 %), not on the
   plane of a window behind the pixel, which can straddle the next crease (a skirting above the
   floor; spinning32 1 s, sampling rule, office 0.926 / 0.722 -> 0.931 / 0.727, lab 0.903 /
   0.683 -> 0.909 / 0.690; at 2 % and more precision falls).  **Corner pairs**
   (``ring_corner_pairs``): a vertical corner whose second face is only two or three columns wide
   (a box side seen at a grazing angle: too narrow for the side planes or the 3-column lines) is
   the intersection of the lines of two columns each side along the ring, where they turn by more
   than ``ring_corner_deg`` (60) and ``ring_corner_sigmas`` times their noise, with no log-depth
   jump between the four columns (spinning32 1 s, sampling rule, office 0.931 / 0.727 -> 0.928 /
   0.729, lab 0.909 / 0.690 -> 0.906 / 0.705; linked by the ordinary bridges only: as crossings,
   with the long bridges, lab precision fell to 0.900).  A depth edge placed in the gap between two rings is dropped
   when its near surface recedes across the rings by more than ``ring_gap_depth_max_step``
   (relative range step per ring; a box top seen at grazing incidence: where it ends in the gap
   is unknown, and half a gap on its plane was 10-25 cm off) or its slope is unknown (first and
   last ring: the ceiling seen by the top ring made depth edges with the wall); simulator
   precision, sampling rule, office 0.913 -> 0.934, lab 0.853 -> 0.905, coverage -0.008 lab.
   ``localisation_m`` says how well each point
   is placed (half the gap, half a column, or half a pixel).  Pixels without points (filled
   holes) are not lifted.
6. **Direction, line projection and thinning**: each 3D edge point gets the principal
   direction (PCA) of the same-type edge points of a 7x7 image window within a 3D radius
   (range relative, ``neighbour_rel``); points with fewer than ``min_neighbours`` such
   neighbours are dropped as isolated.  Then (``line_iterations`` times) each point whose
   neighbourhood is a line (linearity >= ``line_min_linearity``) is moved onto that local
   line (centroid + principal direction) when the move is at most ``line_max_move_rel``
   times its range: this averages the range noise of the neighbours along the edge (on
   the simulator's Avia scenes precision 0.81 -> 0.86-0.88 with the other lifting changes).  ``line_drop_outliers``
   drops line-like points farther than the cap from their line instead (more precise,
   less coverage; off by default).  On a ring image the PCA window spans about
   ``ring_window_aspect`` times as many degrees along the rings as across them, and the line
   projection uses the neighbours of the same column only (``ring_line_cols``: the other
   rings' crossings of a steep edge; near a corner a wider window tilts the line).  When the
   image rows are rings (a spherical image
   whose rows are more than ``gap_factor`` columns apart, ``bridge_rows``), an edge that
   crosses the rings is sampled once per ring: each point is linked to the same-type
   point of the next row that continues its edge line (within ``bridge_max_gaps`` ring
   gaps, both directions agreeing to 25 deg; two ring crossings within ``bridge_cross_gaps``
   ring gaps, agreeing to acos ``bridge_cross_cos``: a slanted edge) and the segment between
   them is filled at the thinning spacing; two crossings of consecutive rings whose steps lie on
   the same side (and, for reflectivity, have the same sign) are linked within
   ``bridge_pair_gaps`` ring gaps when the directions agree to acos ``bridge_pair_cos`` (the PCA
   directions of crossings are tilted by the edge's in-gap pixels; spinning32 1 s, sampling
   rule, coverage +0.009-0.010, precision -0.004-0.005 at 0.7; 0.5 adds +0.004 coverage).  (Simulator, spinning32 1 s, seed 0, precision /
   coverage under the issue's tolerance: office 0.649 / 0.315 -> 0.724 / 0.390, lab 0.594 /
   0.269 -> 0.678 / 0.343 with ring crossings.)  The cloud is thinned on a voxel grid of
   ``spacing_m`` (one kept point per voxel, the one nearest the voxel's centroid) to an
   even density.

Frames and units: every 3D quantity is in the LiDAR frame of the static stage
(metres); ranges in metres; reflectivity 0-255; angles in radians inside the code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .errors import EdgeError
from .recording import LidarInfo

if TYPE_CHECKING:
    from .static_stage import StaticCloud, StaticInterval

__all__ = [
    "DEPTH_EDGE",
    "REFLECTIVITY_EDGE",
    "EDGE_TYPE_NAMES",
    "VirtualImageModel",
    "choose_image_model",
    "EdgeCloud",
    "EdgeResult",
    "extract_edges",
    "render_edge_images",
    "write_edge_ply",
    "read_edge_ply",
    "StaticEdges",
    "static_edges",
    "save_edge_outputs",
]

DEPTH_EDGE = 0
REFLECTIVITY_EDGE = 1
EDGE_TYPE_NAMES = {DEPTH_EDGE: "depth", REFLECTIVITY_EDGE: "reflectivity"}

# BGR colours of Fig. 8c: purple depth (geometric) edges, blue reflectivity edges
_PURPLE = (230, 40, 170)
_BLUE = (255, 120, 0)


# ---------------------------------------------------------------- virtual image -----

@dataclass(frozen=True)
class VirtualImageModel:
    """Projection of LiDAR-frame points onto the virtual LiDAR image.

    ``kind`` ``"pinhole"``: ``R`` (3,3) maps the LiDAR frame into an OpenCV-style
    virtual camera (x right, y down, z = optical axis); ``u = f x/z + cx``,
    ``v = f y/z + cy`` (``f`` in pixels per unit of normalised coordinate).

    ``kind`` ``"spherical"``: ``R`` maps the LiDAR frame into a frame whose x axis
    points to the image centre column and z up; azimuth ``a = atan2(y, x)``,
    elevation ``e = atan2(z, hypot(x, y))``; ``u = (az0 - a) / res_az``,
    ``v = (el0 - e) / res_el`` (so u grows to the right and v downwards).

    Pixel centres are at integer ``(u, v)``; pixel ``(i, j)`` covers
    ``[i - 0.5, i + 0.5) x [j - 0.5, j + 0.5)``.
    """

    kind: str
    width: int
    height: int
    R: np.ndarray
    f: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    az0: float = 0.0
    el0: float = 0.0
    res_az: float = 0.0
    res_el: float = 0.0

    @property
    def resolution_rad(self) -> tuple[float, float]:
        """Angular size of a pixel (horizontal, vertical) at the image centre, radians."""
        if self.kind == "pinhole":
            return 1.0 / self.f, 1.0 / self.f
        return self.res_az, self.res_el

    def project(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(u, v, ok)`` float32 pixel coordinates of (N,3) LiDAR points; ``ok`` marks
        points that land inside the image (and in front of a pinhole image)."""
        q = np.asarray(xyz, np.float32) @ self.R.T.astype(np.float32)
        if self.kind == "pinhole":
            z = q[:, 2]
            front = z > 1e-3
            zs = np.where(front, z, 1.0)
            u = self.f * q[:, 0] / zs + self.cx
            v = self.f * q[:, 1] / zs + self.cy
        else:
            front = np.ones(q.shape[0], bool)
            a = np.arctan2(q[:, 1], q[:, 0])
            e = np.arctan2(q[:, 2], np.hypot(q[:, 0], q[:, 1]))
            u = (self.az0 - a) / self.res_az
            v = (self.el0 - e) / self.res_el
        ok = front & (u > -0.5) & (u < self.width - 0.5) & (v > -0.5) & (v < self.height - 0.5)
        return u.astype(np.float32), v.astype(np.float32), ok

    def pixel_bearings(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unit rays (N,3) in the LiDAR frame through pixel coordinates ``(u, v)``."""
        u = np.asarray(u, float)
        v = np.asarray(v, float)
        if self.kind == "pinhole":
            q = np.stack([(u - self.cx) / self.f, (v - self.cy) / self.f, np.ones_like(u)], -1)
        else:
            a = self.az0 - u * self.res_az
            e = self.el0 - v * self.res_el
            q = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1)
        q /= np.linalg.norm(q, axis=-1, keepdims=True)
        return q @ self.R

    def to_dict(self) -> dict:
        d = {"kind": self.kind, "width": self.width, "height": self.height, "R": self.R.tolist()}
        if self.kind == "pinhole":
            d.update(f=float(self.f), cx=float(self.cx), cy=float(self.cy))
        else:
            d.update(az0=float(self.az0), el0=float(self.el0), res_az=float(self.res_az), res_el=float(self.res_el))
        d["resolution_deg"] = [float(np.rad2deg(r)) for r in self.resolution_rad]
        return d


def _sample(xyz: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    if xyz.shape[0] <= n:
        return np.asarray(xyz, np.float64)
    idx = np.random.default_rng(seed).choice(xyz.shape[0], n, replace=False)
    return np.asarray(xyz[idx], np.float64)


def _pinhole_rotation(axis: np.ndarray) -> np.ndarray:
    z = axis / np.linalg.norm(axis)
    up = np.array([0.0, 0.0, 1.0])
    if abs(z @ up) > 0.95:
        up = np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)            # right
    x /= np.linalg.norm(x)
    y = np.cross(z, x)             # down
    return np.stack([x, y, z])


def _occupied_area(a: np.ndarray, b: np.ndarray, grid: int = 64) -> float:
    """Area of the (a, b) plane covered by the sample, from a coarse occupancy grid."""
    a0, a1 = np.percentile(a, [0.1, 99.9])
    b0, b1 = np.percentile(b, [0.1, 99.9])
    if a1 <= a0 or b1 <= b0:
        return 0.0
    ia = np.clip(((a - a0) / (a1 - a0) * grid).astype(int), 0, grid - 1)
    ib = np.clip(((b - b0) / (b1 - b0) * grid).astype(int), 0, grid - 1)
    occ = np.zeros((grid, grid), bool)
    occ[ia, ib] = True
    return float(occ.mean() * (a1 - a0) * (b1 - b0))


def _ring_spacing(el: np.ndarray) -> float | None:
    """Median spacing of LiDAR rings in elevation (radians), or None if no rings."""
    lo, hi = np.percentile(el, [0.05, 99.95])
    b = np.deg2rad(0.02)
    n = int((hi - lo) / b) + 1
    if n < 10:
        return None
    hist = np.bincount(np.clip(((el - lo) / b).astype(int), 0, n - 1), minlength=n)
    occ = hist > max(2, 0.02 * hist.max())
    if occ.mean() > 0.4:
        return None
    # merge runs separated by at most two empty bins into rings
    idx = np.flatnonzero(occ)
    if idx.size < 4:
        return None
    breaks = np.flatnonzero(np.diff(idx) > 3)
    starts = np.concatenate([[0], breaks + 1])
    stops = np.concatenate([breaks + 1, [idx.size]])
    centres = np.array([np.average(idx[s:e], weights=hist[idx[s:e]]) for s, e in zip(starts, stops)])
    if centres.size < 4:
        return None
    dc = np.diff(centres)
    med = float(np.median(dc))
    if np.all(np.abs(dc - med) < 0.1 * med):
        # evenly spaced rings: the mean spacing (the bins quantise the median to 0.02 deg)
        return float((centres[-1] - centres[0]) / (centres.size - 1) * b)
    return med * b


def choose_image_model(xyz: np.ndarray, lidar: LidarInfo | None = None, *,
                       resolution_deg: float | tuple[float, float] | None = None,
                       points_per_pixel: float = 3.0, max_pixels: int = 4_000_000,
                       max_pinhole_half_angle_deg: float = 60.0) -> VirtualImageModel:
    """Pick the virtual image for a static cloud ``xyz`` (N,3, LiDAR frame, metres).

    Pinhole when ``lidar.kind == "solid_state"`` (or ``"unknown"`` with a field of view
    - from ``lidar.fov_deg`` or the data - within ``max_pinhole_half_angle_deg`` of the
    mean viewing direction); spherical otherwise.  ``resolution_deg`` (one value, or
    (horizontal, vertical)) overrides the density-derived default.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.shape[0] < 100:
        raise EdgeError(f"static cloud must be (N>=100, 3) points, got shape {xyz.shape}")
    if points_per_pixel <= 0:
        raise EdgeError(f"points_per_pixel must be positive, got {points_per_pixel}")
    res_user = None
    if resolution_deg is not None:
        rr = np.atleast_1d(np.asarray(resolution_deg, float))
        if rr.size not in (1, 2) or not np.all(np.isfinite(rr)) or np.any(rr <= 0):
            raise EdgeError(f"resolution_deg must be one or two positive angles, got {resolution_deg!r}")
        res_user = np.deg2rad(np.resize(rr, 2))
    lidar = lidar or LidarInfo()
    s = _sample(xyz, 200_000)
    r = np.linalg.norm(s, axis=1)
    s = s[r > 1e-6]
    bear = s / np.linalg.norm(s, axis=1, keepdims=True)
    n_total = xyz.shape[0]
    axis = bear.mean(0)
    kind = "spherical"
    if lidar.kind != "spinning" and np.linalg.norm(axis) > 0.3:
        axis = axis / np.linalg.norm(axis)
        half = np.rad2deg(np.arccos(np.clip(np.percentile(bear @ axis, 0.5), -1, 1)))
        if lidar.fov_deg:
            half = max(half, 0.5 * max(lidar.fov_deg)) if lidar.kind != "solid_state" else half
        if lidar.kind == "solid_state" or half <= max_pinhole_half_angle_deg:
            kind = "pinhole" if half <= max(max_pinhole_half_angle_deg, 75.0) else "spherical"
    if kind == "pinhole":
        R = _pinhole_rotation(axis)
        q = s @ R.T
        q = q[q[:, 2] > 1e-3]
        a, b = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        if res_user is not None:
            res = np.tan(res_user)   # angle at the centre -> normalised units
            res_a = res_b = float(res[0])
        else:
            area = _occupied_area(a, b)
            res_a = res_b = float(np.sqrt(area / n_total * points_per_pixel))
        a0, a1 = np.percentile(a, [0.05, 99.95])
        b0, b1 = np.percentile(b, [0.05, 99.95])
        W, H = int(np.ceil((a1 - a0) / res_a)) + 1, int(np.ceil((b1 - b0) / res_b)) + 1
        if W * H > max_pixels:
            k = np.sqrt(W * H / max_pixels)
            res_a *= k
            W, H = int(np.ceil((a1 - a0) / res_a)) + 1, int(np.ceil((b1 - b0) / res_a)) + 1
        f = 1.0 / res_a
        return VirtualImageModel("pinhole", W, H, R, f=f, cx=-a0 * f, cy=-b0 * f)
    # spherical: x towards the middle of the azimuth coverage, seam in the largest gap
    az = np.arctan2(s[:, 1], s[:, 0])
    el = np.arctan2(s[:, 2], np.hypot(s[:, 0], s[:, 1]))
    nb = 720
    occ = np.bincount(((az + np.pi) / (2 * np.pi) * nb).astype(int) % nb, minlength=nb) > 0
    if occ.all():
        centre = 0.0
    else:
        # longest circular run of empty bins -> seam at its middle, centre opposite
        e = np.concatenate([~occ, ~occ])
        d = np.diff(np.concatenate([[0], e.astype(np.int8), [0]]))
        st, en = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        ln = np.minimum(en - st, nb)
        i = int(np.argmax(ln))
        seam = ((st[i] + en[i]) / 2.0) / nb * 2 * np.pi - np.pi
        centre = seam + np.pi
    c, sn = np.cos(centre), np.sin(centre)
    R = np.array([[c, sn, 0.0], [-sn, c, 0.0], [0.0, 0.0, 1.0]])      # rotate about z by -centre
    q = s @ R.T
    az = np.arctan2(q[:, 1], q[:, 0])
    if res_user is not None:
        res_az, res_el = float(res_user[0]), float(res_user[1])
    else:
        ring = _ring_spacing(el)
        if ring is not None:
            res_el = ring
            n_rings = max(1, int(round(np.ptp(np.percentile(el, [0.05, 99.95])) / ring)) + 1)
            span = float(np.ptp(az))
            eff = span / max(n_total / n_rings, 1.0)
            # spacing between distinct azimuths of one ring (repetitive patterns repeat them)
            near = np.abs(el - np.median(el)) < ring / 2
            ua = np.unique(np.round(az[near], 5))
            gap = float(np.median(np.diff(ua))) if ua.size > 10 else eff
            if ua.size > 10:
                # refine: the mean of the steps over their whole numbers of columns (the
                # median alone is quantised by the rounding above)
                dd = np.diff(ua)
                kk = np.rint(dd / gap)
                gap = float(np.sum(dd[kk >= 1]) / np.sum(kk[kk >= 1]))
                if occ.all():
                    gap = 2 * np.pi / round(2 * np.pi / gap)     # a whole number of columns per turn
            res_az = max(gap, eff * points_per_pixel)
            if occ.all() and ua.size > 10 and res_az == gap:
                # all around: put the seam half-way between two columns of azimuths
                phase = float(np.angle(np.mean(np.exp(2j * np.pi * ua / gap)))) * gap / (2 * np.pi)
                turn = (phase - np.pi) % gap - 0.5 * gap        # the smallest such turn
                c, sn = np.cos(turn), np.sin(turn)
                R = np.array([[c, sn, 0.0], [-sn, c, 0.0], [0.0, 0.0, 1.0]]) @ R
                q = s @ R.T
                az = np.arctan2(q[:, 1], q[:, 0])
        else:
            area = _occupied_area(az, el)
            res_az = res_el = float(np.sqrt(area / n_total * points_per_pixel))
    az_hi, az_lo = np.percentile(az, [99.99, 0.01])
    el_hi, el_lo = np.percentile(el, [99.99, 0.01])
    W = int(np.ceil((az_hi - az_lo) / res_az - 1e-3)) + 1
    H = int(np.ceil((el_hi - el_lo) / res_el - 1e-3)) + 1
    if W * H > max_pixels:
        k = np.sqrt(W * H / max_pixels)
        res_az, res_el = res_az * k, res_el * k
        W = int(np.ceil((az_hi - az_lo) / res_az - 1e-3)) + 1
        H = int(np.ceil((el_hi - el_lo) / res_el - 1e-3)) + 1
    # pixel centres on the outermost samples: the rings and columns of a spinning LiDAR then
    # fall on pixel centres, not on the boundaries between rows (where rounding splits them)
    return VirtualImageModel("spherical", W, H, R, az0=float(az_hi), el0=float(el_hi),
                             res_az=float(res_az), res_el=float(res_el))


# ---------------------------------------------------------------- edge cloud --------

@dataclass
class EdgeCloud:
    """The edge cloud P_e, in the LiDAR (static) frame.

    ``positions`` (N,3) float64 metres; ``edge_type`` (N,) int8 (:data:`DEPTH_EDGE` or
    :data:`REFLECTIVITY_EDGE`); ``direction`` (N,3) unit 3D edge direction (sign
    arbitrary); ``strength`` (N,) float32 - for depth edges the relative depth step
    (far / near - 1, beyond the surface slope), for reflectivity edges the reflectivity
    contrast across the edge / 255; ``linearity`` (N,) float32 in [0, 1],
    ``(l1 - l2) / l1`` of the local PCA (1 = a clean line); ``localisation_m`` (N,)
    float32, half the width of the interval across the edge in which the true edge
    lies (half a pixel, or half the sampling gap when the LiDAR samples the edge
    sparsely, e.g. between the rings of a spinning LiDAR), metres.
    """

    positions: np.ndarray
    edge_type: np.ndarray
    direction: np.ndarray
    strength: np.ndarray
    linearity: np.ndarray
    localisation_m: np.ndarray

    def __post_init__(self):
        n = self.positions.shape[0]
        for name in ("edge_type", "direction", "strength", "linearity", "localisation_m"):
            if getattr(self, name).shape[0] != n:
                raise EdgeError(f"edge cloud field {name!r} has {getattr(self, name).shape[0]} rows, expected {n}")

    @classmethod
    def empty(cls) -> "EdgeCloud":
        return cls(np.empty((0, 3)), np.empty(0, np.int8), np.empty((0, 3)), np.empty(0, np.float32),
                   np.empty(0, np.float32), np.empty(0, np.float32))

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def __getitem__(self, idx) -> "EdgeCloud":
        return EdgeCloud(self.positions[idx], self.edge_type[idx], self.direction[idx], self.strength[idx],
                         self.linearity[idx], self.localisation_m[idx])

    def of_type(self, edge_type: int) -> "EdgeCloud":
        return self[self.edge_type == edge_type]

    def counts(self) -> dict[str, int]:
        return {name: int(np.sum(self.edge_type == k)) for k, name in EDGE_TYPE_NAMES.items()}


@dataclass
class EdgeResult:
    """Everything :func:`extract_edges` produced.

    ``edges`` the :class:`EdgeCloud`; ``model`` the virtual image; images (H,W):
    ``depth`` float32 metres (0 = no data; holes filled), ``reflectivity`` float32 (0 =
    no data; holes filled), ``observed`` bool (pixel holds points), ``depth_edges`` /
    ``reflectivity_edges`` bool final edge pixels, ``reflectivity_edges_raw`` before the
    depth-priority rule; ``params`` the parameters used; ``timings_s`` per step.
    """

    edges: EdgeCloud
    model: VirtualImageModel
    depth: np.ndarray
    reflectivity: np.ndarray
    observed: np.ndarray
    depth_edges: np.ndarray
    reflectivity_edges: np.ndarray
    reflectivity_edges_raw: np.ndarray
    params: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"image": self.model.to_dict(), "edge_points": len(self.edges), "by_type": self.edges.counts(),
                "edge_pixels": {"depth": int(self.depth_edges.sum()),
                                "reflectivity": int(self.reflectivity_edges.sum()),
                                "reflectivity_before_depth_priority": int(self.reflectivity_edges_raw.sum())},
                "params": self.params, "timings_s": self.timings_s}


# ---------------------------------------------------------------- extraction --------

def _fill_holes(img: np.ndarray, kernel: int, iterations: int) -> np.ndarray:
    """Replace zero pixels of a uint8 image by the median of their neighbourhood."""
    out = img.copy()
    for _ in range(iterations):
        holes = out == 0
        if not holes.any():
            break
        med = cv2.medianBlur(out, kernel)
        out[holes] = med[holes]
    return out


def _shift(a: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    """``b[v, u] = a[v + dy, u + dx]`` with ``fill`` outside."""
    H, W = a.shape
    b = np.full_like(a, fill)
    ys, yd = (slice(dy, H), slice(0, H - dy)) if dy >= 0 else (slice(0, H + dy), slice(-dy, H))
    xs, xd = (slice(dx, W), slice(0, W - dx)) if dx >= 0 else (slice(0, W + dx), slice(-dx, W))
    b[yd, xd] = a[ys, xs]
    return b


_DIRS = ((0, 1), (1, 0), (1, 1), (1, -1))


def _depth_jumps(logd: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel, the strongest log-depth jump to a neighbour beyond the local slope.

    Returns ``(jump, dy, dx)``: ``jump`` = max over the 8 neighbours n of
    ``|L(n) - L(p)| - max(|L(p) - L(p - e)|, |L(n + e) - L(n)|)`` (0 where undefined),
    and the offset ``(dy, dx)`` of that neighbour.
    """
    big = np.float32(1e6)
    L = np.where(valid, logd, np.nan).astype(np.float32)
    best = np.zeros(L.shape, np.float32)
    bdy = np.zeros(L.shape, np.int8)
    bdx = np.zeros(L.shape, np.int8)
    for ey, ex in _DIRS:
        for s in (1, -1):
            dy, dx = ey * s, ex * s
            n1 = _shift(L, dy, dx, np.nan)
            n2 = _shift(L, 2 * dy, 2 * dx, np.nan)
            p0 = _shift(L, -dy, -dx, np.nan)
            jump = np.abs(n1 - L)
            s1 = np.abs(L - p0)
            s2 = np.abs(n2 - n1)
            slope = np.fmax(np.nan_to_num(s1, nan=0.0), np.nan_to_num(s2, nan=0.0))
            # with no neighbour on either side the slope is unknown: use the one known
            d = np.nan_to_num(jump - slope, nan=-big)
            better = d > best
            best = np.where(better, d, best)
            bdy = np.where(better, dy, bdy).astype(np.int8)
            bdx = np.where(better, dx, bdx).astype(np.int8)
    return best, bdy, bdx


def _crease_strength(X: np.ndarray, ok: np.ndarray, smooth: int = 2, offset: int = 3
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Angle (radians) between the surface normals on the two sides of every pixel.

    ``X`` (H,W,3) float32 3D positions, ``ok`` (H,W) usable pixels.  Positions are
    averaged over a (2 smooth + 1)^2 window, normals come from central differences of
    the smoothed positions, and the angle at p compares the normals at ``p - offset e``
    and ``p + offset e`` for the four image directions e; returns the largest angle and
    the index of its direction (into ``_DIRS``).
    """
    w = ok.astype(np.float32)
    ks = (2 * smooth + 1, 2 * smooth + 1)
    num = cv2.boxFilter(np.ascontiguousarray(X * w[..., None]), -1, ks, normalize=False,
                        borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(w, -1, ks, normalize=False, borderType=cv2.BORDER_CONSTANT)
    good = den >= 0.5 * ks[0] * ks[1]
    Xs = num / np.maximum(den, 1e-6)[..., None]
    tu = _shift3(Xs, 0, 1) - _shift3(Xs, 0, -1)
    tv = _shift3(Xs, 1, 0) - _shift3(Xs, -1, 0)
    n = np.cross(tu, tv)
    nn = np.linalg.norm(n, axis=2)
    good &= nn > 0
    good &= _shift(good, 0, 1, False) & _shift(good, 0, -1, False) & _shift(good, 1, 0, False) & _shift(good, -1, 0, False)
    n = n / np.maximum(nn, 1e-12)[..., None]
    best = np.zeros(ok.shape, np.float32)
    arg = np.zeros(ok.shape, np.int8)
    for i, (ey, ex) in enumerate(_DIRS):
        a = _shift3(n, -offset * ey, -offset * ex)
        b = _shift3(n, offset * ey, offset * ex)
        ga = _shift(good, -offset * ey, -offset * ex, False)
        gb = _shift(good, offset * ey, offset * ex, False)
        ang = np.arccos(np.clip(np.einsum("ijk,ijk->ij", a, b), -1.0, 1.0)).astype(np.float32)
        ang = np.where(ga & gb, ang, 0.0)
        better = ang > best
        best = np.where(better, ang, best)
        arg = np.where(better, i, arg).astype(np.int8)
    return best, arg


def _refine_on_planes(pos: np.ndarray, uv: np.ndarray, cen: np.ndarray, weight: np.ndarray,
                      depth: np.ndarray, half: int, rel_tol: float, min_tol: float,
                      max_flatness: float = 0.05, min_cos: float = 0.1, max_rms: float | None = None,
                      side: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Move each edge point along its LiDAR ray onto the plane of its surface.

    The plane is fitted (weighted PCA) to the foreground centres of the (2 half + 1)^2
    pixel window whose depth is within ``max(min_tol, rel_tol * r)`` of the edge pixel's;
    it is used when the window is planar (smallest eigenvalue < ``max_flatness`` of the
    sum) and the ray is not grazing (|cos| >= ``min_cos``).  This averages the range
    noise of ~(2 half + 1)^2 pixels instead of the few points of one pixel.  With
    ``max_rms`` (m) the window is also planar when the RMS distance of its centres from
    the plane is below it (the relative test alone rejects windows whose range noise is
    large against their size).  ``side`` ``(image, own, other)``: only window pixels whose
    ``image`` value is nearer ``own`` (per point) than ``other`` are used - the surface on
    the point's side of a reflectivity edge (one plane also where the edge is a crease).
    Returns the new positions and a mask of the points moved.
    """
    H, W = depth.shape
    n = pos.shape[0]
    d0 = depth[uv[:, 1], uv[:, 0]]
    tol = np.maximum(min_tol, rel_tol * d0)
    sw = np.zeros(n)
    s1 = np.zeros((n, 3))
    s2 = np.zeros((n, 3, 3))
    ref = pos.copy()
    for dy in range(-half, half + 1):
        for dx in range(-half, half + 1):
            yy, xx = uv[:, 1] + dy, uv[:, 0] + dx
            inb = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
            yy, xx = np.clip(yy, 0, H - 1), np.clip(xx, 0, W - 1)
            f = yy * W + xx
            use = inb & (np.abs(depth[yy, xx] - d0) <= tol)
            if side is not None:
                val = side[0][yy, xx]
                use &= np.abs(val - side[1]) < np.abs(val - side[2])
            w = np.where(use, weight[f], 0.0)
            q = cen[f] - ref
            sw += w
            s1 += q * w[:, None]
            s2 += np.einsum("ni,nj->nij", q, q) * w[:, None, None]
    ok = sw > 0
    m = s1 / np.maximum(sw, 1e-12)[:, None]
    C = s2 / np.maximum(sw, 1e-12)[:, None, None] - np.einsum("ni,nj->nij", m, m)
    evals, evecs = np.linalg.eigh(C)
    normal = evecs[:, :, 0]
    flat = evals[:, 0] <= max_flatness * np.maximum(evals.sum(1), 1e-18)
    if max_rms is not None:
        flat |= evals[:, 0] <= max_rms ** 2
    ok &= flat & (evals[:, 1] > 0)
    r = np.linalg.norm(pos, axis=1)
    b = pos / np.maximum(r, 1e-12)[:, None]
    cosang = np.einsum("ij,ij->i", normal, b)
    ok &= np.abs(cosang) >= min_cos
    plane_pt = ref + m
    t = np.einsum("ij,ij->i", normal, plane_pt) / np.where(ok, cosang, 1.0)
    ok &= (t > 0) & (np.abs(t - r) <= np.maximum(min_tol, rel_tol * r))
    out = pos.copy()
    out[ok] = b[ok] * t[ok, None]
    return out, ok


def _side_planes(ref: np.ndarray, uv: np.ndarray, toward: np.ndarray, cen: np.ndarray, weight: np.ndarray,
                 depth: np.ndarray, half: tuple[int, int], rel_tol: float, min_tol: float,
                 pixel_rad: tuple[float, float] = (1.0, 1.0), max_rms: float = 0.02, passes: int = 2
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plane of the surface on one side of an edge, fitted to the pixels behind it.

    For every pixel ``uv`` (N,2) (reference depth ``depth`` there, 3D reference point
    ``ref`` (N,3)), the window of half size ``half`` = (rows, columns) is restricted to
    the half-plane *away* from the image direction ``toward`` (N,2, (dx, dy)): offsets
    o with ``o . toward <= 0``, both measured in angle (``pixel_rad`` = the pixel's
    horizontal and vertical size: one column and one ring of a spinning LiDAR differ).  Pixels whose depth is within ``max(min_tol, rel_tol * d)``
    of the reference are fitted (weighted PCA of the foreground centres); a second pass
    keeps only the pixels within the tolerance / 2 of the first plane.  Returns
    ``(normal (N,3), point on the plane (N,3), ok (N,))`` - ``ok`` where the fit is a
    plane: the window spans two directions (middle eigenvalue > 2 % of the largest) and
    the smallest eigenvalue is below 1 % of the sum or ``max_rms`` (m) squared.
    """
    H, W = depth.shape
    n = uv.shape[0]
    hy, hx = half
    d0 = depth[uv[:, 1], uv[:, 0]]
    tx, ty = toward[:, 0] * pixel_rad[0] ** 2, toward[:, 1] * pixel_rad[1] ** 2
    tol = np.maximum(min_tol, rel_tol * d0)
    normal = np.zeros((n, 3))
    point_rel = np.zeros((n, 3))          # plane point relative to ref (after a pass)
    point = ref.copy()
    ok = np.ones(n, bool)
    iu = np.triu_indices(3)
    for it in range(passes):
        sw = np.zeros(n)
        s1 = np.zeros((n, 3))
        s2 = np.zeros((n, 6))             # upper triangle of the second moments
        for dy in range(-hy, hy + 1):
            for dx in range(-hx, hx + 1):
                yy, xx = uv[:, 1] + dy, uv[:, 0] + dx
                use = (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W) & (dx * tx + dy * ty <= 0)
                yy, xx = np.clip(yy, 0, H - 1), np.clip(xx, 0, W - 1)
                f = yy * W + xx
                use &= np.abs(depth[yy, xx] - d0) <= tol
                q = cen[f] - ref
                if it > 0:
                    use &= np.abs(np.einsum("ij,ij->i", q - point_rel, normal)) <= 0.5 * tol
                w = np.where(use, weight[f], 0.0)
                sw += w
                qw = q * w[:, None]
                s1 += qw
                s2 += qw[:, iu[0]] * q[:, iu[1]]
        m = s1 / np.maximum(sw, 1e-12)[:, None]
        C = np.empty((n, 3, 3))
        C[:, iu[0], iu[1]] = s2 / np.maximum(sw, 1e-12)[:, None]
        C[:, iu[1], iu[0]] = C[:, iu[0], iu[1]]
        C -= np.einsum("ni,nj->nij", m, m)
        evals, evecs = np.linalg.eigh(C)
        normal = evecs[:, :, 0]
        point_rel = m
        point = ref + m
        ok = (sw > 0) & (evals[:, 1] > 0.02 * np.maximum(evals[:, 2], 1e-18)) & \
             (evals[:, 0] <= np.maximum(0.01 * evals.sum(1), max_rms ** 2))
    return normal, point, ok


def _place_in_gaps(pos: np.ndarray, b_e: np.ndarray, b_p: np.ndarray, uv_e: np.ndarray, uv_p: np.ndarray,
                   cen: np.ndarray, weight: np.ndarray, depth: np.ndarray, half: tuple[int, int],
                   rel_tol: float, min_tol: float, pixel_rad: tuple[float, float] = (1.0, 1.0),
                   min_angle_deg: float = 30.0, s_mid: np.ndarray | float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Place edge points whose partner across the edge is a sampling gap away (e.g. the next
    ring of a spinning LiDAR): the edge lies on one of the rays ``b(s) = b_e + s (b_p - b_e)``,
    0 <= s <= 1, between the edge pixel's bearing ``b_e`` and its partner's ``b_p``.

    The surface on each side is a plane fitted to the pixels behind it (:func:`_side_planes`).
    Where the two planes differ by more than ``min_angle_deg`` and meet inside the gap (a
    crease: the surfaces are continuous, only the sampling is sparse) the point is their
    intersection along ``b(s)``; otherwise (an occluding contour, a texture edge) the edge
    can lie anywhere in the gap and the point is the middle of the gap (``s = 1/2``) on
    the plane of the edge pixel's side (for a depth edge the near side), or at the edge
    pixel's range without a plane.  Returns the new positions and a mask of the points
    placed on a crease (the caller keeps the others where they were unless they lie in a
    sampling gap).
    """
    rng = np.linalg.norm(pos, axis=1)
    toward = (uv_p - uv_e).astype(float)
    nA, xA, okA = _side_planes(pos, uv_e, toward, cen, weight, depth, half, rel_tol, min_tol, pixel_rad)
    ref_p = b_p * depth[uv_p[:, 1], uv_p[:, 0], None]
    nB, xB, okB = _side_planes(ref_p, uv_p, -toward, cen, weight, depth, half, rel_tol, min_tol, pixel_rad)
    cA = np.einsum("ij,ij->i", nA, xA)
    cB = np.einsum("ij,ij->i", nB, xB)
    db = b_p - b_e
    # crease: (nA / cA - nB / cB) . b(s) = 0 with both planes in front of the sensor
    with np.errstate(divide="ignore", invalid="ignore"):
        wv = nA / cA[:, None] - nB / cB[:, None]
        s = -np.einsum("ij,ij->i", wv, b_e) / np.einsum("ij,ij->i", wv, db)
    cos_ab = np.abs(np.einsum("ij,ij->i", nA, nB))
    crease = okA & okB & (cos_ab < np.cos(np.deg2rad(min_angle_deg))) & np.isfinite(s) & (s >= 0) & (s <= 1)
    s = np.where(crease, s, s_mid)
    bs = b_e + s[:, None] * db
    bs /= np.linalg.norm(bs, axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cA / np.einsum("ij,ij->i", nA, bs)
    good = okA & np.isfinite(t) & (t > 0) & (np.abs(t - rng) <= np.maximum(min_tol, 2 * rel_tol * rng))
    crease &= good
    t = np.where(good, t, rng)
    return bs * t[:, None], crease


def _shift3(a: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """``_shift`` for (H,W,3) arrays, zero outside."""
    return np.stack([_shift(a[..., k], dy, dx, 0.0) for k in range(a.shape[2])], -1)


def _edge_directions(uv: np.ndarray, pos: np.ndarray, etype: np.ndarray, shape: tuple[int, int],
                     radius: np.ndarray, half: int = 3, return_centre: bool = False, half_cols: int | None = None):
    """Local PCA of same-type edge points in a (2 half + 1) x (2 half_cols + 1) image window
    (rows x columns; ``half_cols`` defaults to ``half``) within ``radius``.

    Returns (direction (N,3), linearity (N,), neighbour count (N,)) and, with
    ``return_centre``, the neighbourhood centroid (N,3) as a fourth item.
    """
    H, W = shape
    n = pos.shape[0]
    hc = half if half_cols is None else int(half_cols)
    idx_img = np.full((H + 2 * half, W + 2 * hc), -1, np.int64)
    idx_img[uv[:, 1] + half, uv[:, 0] + hc] = np.arange(n)
    cnt = np.zeros(n)
    s1 = np.zeros((n, 3))
    s2 = np.zeros((n, 6))
    r2 = radius ** 2
    for dy in range(-half, half + 1):
        for dx in range(-hc, hc + 1):
            j = idx_img[uv[:, 1] + half + dy, uv[:, 0] + hc + dx]
            ok = j >= 0
            jj = np.where(ok, j, 0)
            q = pos[jj] - pos                      # centred on the point itself (numerically safe)
            ok &= (etype[jj] == etype) & (np.einsum("ij,ij->i", q, q) <= r2)
            w = ok.astype(float)
            cnt += w
            s1 += q * w[:, None]
            s2 += np.stack([q[:, 0] * q[:, 0], q[:, 0] * q[:, 1], q[:, 0] * q[:, 2],
                            q[:, 1] * q[:, 1], q[:, 1] * q[:, 2], q[:, 2] * q[:, 2]], 1) * w[:, None]
    c = np.maximum(cnt, 1.0)
    m = s1 / c[:, None]
    C = np.empty((n, 3, 3))
    C[:, 0, 0] = s2[:, 0] / c - m[:, 0] * m[:, 0]
    C[:, 0, 1] = C[:, 1, 0] = s2[:, 1] / c - m[:, 0] * m[:, 1]
    C[:, 0, 2] = C[:, 2, 0] = s2[:, 2] / c - m[:, 0] * m[:, 2]
    C[:, 1, 1] = s2[:, 3] / c - m[:, 1] * m[:, 1]
    C[:, 1, 2] = C[:, 2, 1] = s2[:, 4] / c - m[:, 1] * m[:, 2]
    C[:, 2, 2] = s2[:, 5] / c - m[:, 2] * m[:, 2]
    evals, evecs = np.linalg.eigh(C)
    direction = evecs[:, :, 2]
    l1 = np.maximum(evals[:, 2], 1e-18)
    linearity = np.clip((evals[:, 2] - evals[:, 1]) / l1, 0.0, 1.0)
    if return_centre:
        return direction, linearity, cnt, pos + m
    return direction, linearity, cnt


def _bridge_rows(uv: np.ndarray, pos: np.ndarray, etype: np.ndarray, direction: np.ndarray, shape: tuple[int, int],
                 max_len: np.ndarray, spacing: float, half_cols: int, min_cos: float = 0.9,
                 long_ok: np.ndarray | None = None, long_len: np.ndarray | None = None,
                 long_min_cos: float = 0.97, pair_side: np.ndarray | None = None,
                 pair_len: np.ndarray | None = None, pair_min_cos: float = 0.7
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Links between edge points of consecutive image rows that lie on one 3D edge line.

    For a LiDAR whose rows are its rings, an edge that crosses the rings is sampled once
    per ring; the points in between are interpolated along the straight 3D segment
    joining the crossings of consecutive rings.  A point in row v is linked to the
    same-type point in row v + 1 (within ``half_cols`` columns) nearest to it in 3D,
    provided the segment is shorter than ``max_len`` (per point, m) - or, when both points
    are marked in ``long_ok``, than ``long_len`` - and agrees with both points' edge
    directions (``|cos| >= min_cos``).  With ``pair_side`` two ``long_ok`` points whose codes
    are equal and non-zero (two ring crossings of one edge: the step on the same side, of the
    same sign) are also linked within ``pair_len`` when the directions agree to ``pair_min_cos``
    (their directions come from neighbours that include the edge's in-gap pixels).  Returns ``(i, j, fraction,
    positions)`` of the inserted points: every ``spacing`` m strictly between ``pos[i]``
    and ``pos[j]``.
    """
    H, W = shape
    n = pos.shape[0]
    idx_img = np.full((H + 1, W + 2 * half_cols), -1, np.int64)
    idx_img[uv[:, 1], uv[:, 0] + half_cols] = np.arange(n)
    best = np.full(n, -1, np.int64)
    best_d = np.full(n, np.inf)
    for dx in range(-half_cols, half_cols + 1):
        j = idx_img[uv[:, 1] + 1, uv[:, 0] + half_cols + dx]
        ok = j >= 0
        jj = np.where(ok, j, 0)
        q = pos[jj] - pos
        d = np.linalg.norm(q, axis=1)
        qn = q / np.maximum(d, 1e-12)[:, None]
        short = d <= max_len
        c1 = np.abs(np.einsum("ij,ij->i", qn, direction))
        c2 = np.abs(np.einsum("ij,ij->i", qn, direction[jj]))
        agree = (c1 >= min_cos) & (c2 >= min_cos)
        if long_ok is not None:
            far = ~short & long_ok & long_ok[jj] & (d <= long_len)
            agree &= short | ((c1 >= long_min_cos) & (c2 >= long_min_cos))
            short |= far
        if pair_side is not None:
            pair = long_ok & long_ok[jj] & (pair_side != 0) & (pair_side[jj] == pair_side) & (d <= pair_len) & \
                (c1 >= pair_min_cos) & (c2 >= pair_min_cos)
            agree = (agree & short) | pair
            short = short | pair
        ok &= (etype[jj] == etype) & short & (d < best_d) & agree
        best = np.where(ok, jj, best)
        best_d = np.where(ok, d, best_d)
    i = np.flatnonzero(best >= 0)
    j = best[i]
    k = np.floor(best_d[i] / spacing).astype(np.int64)          # insert k - 1 points (k >= 2)
    k = np.where(k >= 2, k, 0)
    ii = np.repeat(i, np.maximum(k - 1, 0))
    jj = np.repeat(j, np.maximum(k - 1, 0))
    kk = np.repeat(k, np.maximum(k - 1, 0)).astype(float)
    start = np.repeat(np.cumsum(np.maximum(k - 1, 0)) - np.maximum(k - 1, 0), np.maximum(k - 1, 0))
    step = (np.arange(ii.size) - start + 1).astype(float)
    frac = step / np.maximum(kk, 1.0)
    new = pos[ii] + frac[:, None] * (pos[jj] - pos[ii])
    return ii, jj, frac, new


def _column_creases(X: np.ndarray, ok: np.ndarray, se: np.ndarray, min_angle_deg: float = 30.0,
                    max_reach: float = 2.5, max_skew_rel: float = 0.01, min_sigmas: float = 3.0, k: int = 1,
                    step: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Creases between two consecutive rings of a ring image, from the lines of each column.

    ``X`` (H,W,3) the pixels' 3D centres (LiDAR frame, metres), ``ok`` (H,W) usable pixels.
    All rings fire at the column's azimuth, so the pixels of one column on one plane lie on one
    line (the plane cut by the column's vertical half-plane).  For every pair of rows (v, v + 1)
    the line through rows v - 1, v and the one through rows v + 2, v + 1 are intersected: where
    they turn by more than ``min_angle_deg``, meet beyond both end pixels (within ``max_reach``
    of their chords) and within ``max_skew_rel`` of the range of each other, the crease lies
    there (a floor-wall, wall-ceiling or box-top corner sampled 1.3-1.5 deg apart: placed by
    the lines to well under a ring gap, where Canny sees no step).  The turning angle must be
    a maximum along the column, and exceed ``min_sigmas`` times its noise: ``se`` (H,W) the
    standard error of each pixel's range (m) over the length of each chord.  ``k``: the chords
    span k rows (rows v - k, v and v + 1, v + 1 + k; the transposed image with k > 1 finds the
    creases along a ring, whose plane pixels lie on a conic, nearly a line over a few columns).
    ``step`` (H - 1, W) bool: a depth jump between rows v and v + 1 (no chord, and no crease,
    across one).
    Returns ``(v, u, point (K,3), angle (K,) radians)`` with v the
    upper row of the pair.
    """
    H, W = ok.shape
    if H < 2 * k + 2:
        return (np.empty(0, np.int64), np.empty(0, np.int64), np.empty((0, 3)), np.empty(0))
    sl = (slice(0, H - 1 - 2 * k), slice(k, H - 1 - k), slice(k + 1, H - k), slice(2 * k + 1, H))
    A, B, C, D = (X[q] for q in sl)
    good = ok[sl[0]] & ok[sl[1]] & ok[sl[2]] & ok[sl[3]]
    s2 = se * se
    if step is not None:
        n = H - 1 - 2 * k
        for j in range(2 * k + 1):
            good &= ~step[j:j + n]
    if k > 1:
        # every pixel of each chord usable, and the chord's middle pixel on its line (one surface)
        n = H - 1 - 2 * k
        for j in range(1, k):
            good &= ok[j:j + n] & ok[k + 1 + j:k + 1 + j + n]
        h = k // 2
        for (P0, P1, o) in ((A, B, h), (C, D, k + 1 + h)):
            M = X[o:o + n]
            t = P1 - P0
            t = t / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
            q = M - P0
            off = np.linalg.norm(q - np.einsum("...k,...k", q, t)[..., None] * t, axis=-1)
            good &= off <= min_sigmas * np.sqrt(3.0 * s2[o:o + n] + 1e-8) + 0.002 * np.linalg.norm(M, axis=-1)
    d1 = B - A                      # along the upper surface, towards the gap
    d2 = C - D                      # along the lower surface, towards the gap
    w0 = B - C
    a_ = np.einsum("...k,...k", d1, d1)
    b_ = np.einsum("...k,...k", d1, d2)
    c_ = np.einsum("...k,...k", d2, d2)
    d_ = np.einsum("...k,...k", d1, w0)
    e_ = np.einsum("...k,...k", d2, w0)
    den = a_ * c_ - b_ * b_
    with np.errstate(divide="ignore", invalid="ignore"):
        sa = (b_ * e_ - c_ * d_) / den
        sb = (a_ * e_ - b_ * d_) / den
        turn = np.arccos(np.clip(-b_ / np.sqrt(a_ * c_), -1.0, 1.0))
    P = B + sa[..., None] * d1
    Q = C + sb[..., None] * d2
    pt = 0.5 * (P + Q)
    rng = np.linalg.norm(pt, axis=-1)
    good &= np.isfinite(turn) & (den > 1e-12 * a_ * c_) & (turn > np.deg2rad(min_angle_deg))
    noise = np.sqrt((s2[sl[0]] + s2[sl[1]]) / np.maximum(a_, 1e-18)) + \
        np.sqrt((s2[sl[2]] + s2[sl[3]]) / np.maximum(c_, 1e-18))
    good &= turn > min_sigmas * noise
    good &= (sa >= 0) & (sb >= 0) & (sa <= max_reach) & (sb <= max_reach)
    good &= np.linalg.norm(P - Q, axis=-1) <= max_skew_rel * rng
    # between the two rings' rays: on the far side of ray C from B and of ray B from C
    bB = B / np.maximum(np.linalg.norm(B, axis=-1, keepdims=True), 1e-12)
    bC = C / np.maximum(np.linalg.norm(C, axis=-1, keepdims=True), 1e-12)
    nrm = np.cross(bB, bC)
    good &= (np.einsum("...k,...k", np.cross(bB, pt), nrm) >= 0) & (np.einsum("...k,...k", np.cross(pt, bC), nrm) >= 0)
    score = np.where(good, turn, 0.0)
    up = np.concatenate([np.zeros((1, W)), score[:-1]], 0)
    dn = np.concatenate([score[1:], np.zeros((1, W))], 0)
    good &= (score >= up) & (score > dn)
    vv, uu = np.nonzero(good)
    return vv + k, uu, pt[vv, uu], turn[vv, uu]


def _single_ring_creases(X: np.ndarray, ok: np.ndarray, se: np.ndarray, step: np.ndarray,
                         min_angle_deg: float = 45.0, min_sigmas: float = 3.0
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Creases between two rings where one of the two surfaces is seen by ONE ring only.

    ``X`` (H,W,3) the pixels' 3D centres (LiDAR frame, metres), ``ok`` (H,W) usable pixels, ``se``
    (H,W) the standard error of each pixel's range (m), ``step`` (H - 1, W) a log-depth jump
    between rows v and v + 1.  :func:`_column_creases` needs two rows on each side; here the line
    of rows v + 1, v + 2, v + 3 of a column (collinear within ``min_sigmas`` times their noise, no
    step between them nor to row v) meets a row v with no usable row above it (the first ring, a
    step or no data: a ceiling seen by the top ring only, a box top seen by one ring), or,
    mirrored, the line of rows v, v - 1, v - 2 meets a lone row v + 1.  Where the lone pixel lies
    off that line by more than ``min_angle_deg`` (and ``min_sigmas`` times the line's noise), the
    crease is on the line: the corner is taken as square (the lone pixel's surface perpendicular
    to the line, as walls, ceilings, floors and box faces are), i.e. at the foot of the lone
    pixel on the line, kept only where that lies between the two rings' rays.
    Returns ``(v, u, point (K,3), angle (K,) radians)`` with v the upper row of the pair.
    """
    H, W = ok.shape
    empty = (np.empty(0, np.int64), np.empty(0, np.int64), np.empty((0, 3)), np.empty(0))
    if H < 4:
        return empty
    s2 = se * se
    n = H - 3
    out = []
    for lone_up in (True, False):
        # rows of the lone pixel L, the line's end next to the gap A, its middle M and far end B
        if lone_up:
            iL, iA, iM, iB = 0, 1, 2, 3                    # lone row v = 0 .. H - 4
            beyond = np.concatenate([np.ones((1, W), bool), ~ok[:n - 1] | step[:n - 1]], 0)
            v_up = np.arange(n)
            st = step[0:n] | step[1:n + 1] | step[2:n + 2]
        else:
            iL, iA, iM, iB = 3, 2, 1, 0                    # lone row v + 1 = 3 .. H - 1
            beyond = np.concatenate([~ok[4:] | step[3:], np.ones((1, W), bool)], 0)
            v_up = np.arange(2, H - 1)
            st = step[0:n] | step[1:n + 1] | step[2:n + 2]
        L, A, M, B = (X[k:k + n] for k in (iL, iA, iM, iB))
        good = ok[iL:iL + n] & ok[iA:iA + n] & ok[iM:iM + n] & ok[iB:iB + n] & ~st & beyond
        sL, sA, sM, sB = (s2[k:k + n] for k in (iL, iA, iM, iB))
        d = A - B
        dn = np.linalg.norm(d, axis=-1)
        dh = d / np.maximum(dn, 1e-12)[..., None]
        q = M - B
        off = np.linalg.norm(q - np.einsum("...k,...k", q, dh)[..., None] * dh, axis=-1)
        good &= off <= min_sigmas * np.sqrt(sM + 0.5 * (sA + sB) + 1e-8) + 0.002 * np.linalg.norm(M, axis=-1)
        e = L - A
        en = np.linalg.norm(e, axis=-1)
        lam = np.einsum("...k,...k", e, dh)
        with np.errstate(invalid="ignore"):
            turn = np.arccos(np.clip(lam / np.maximum(en, 1e-12), -1.0, 1.0))
        noise = np.sqrt((sA + sB) / np.maximum(dn * dn, 1e-18)) + np.sqrt((sA + sL) / np.maximum(en * en, 1e-18))
        good &= (dn > 0) & (en > 0) & (turn > np.deg2rad(min_angle_deg)) & (turn > min_sigmas * noise) & (lam > 0)
        pt = A + np.maximum(lam, 0.0)[..., None] * dh
        # between the two rings' rays (A's and L's)
        bA = A / np.maximum(np.linalg.norm(A, axis=-1, keepdims=True), 1e-12)
        bL = L / np.maximum(np.linalg.norm(L, axis=-1, keepdims=True), 1e-12)
        nrm = np.cross(bA, bL)
        good &= (np.einsum("...k,...k", np.cross(bA, pt), nrm) >= 0) & (np.einsum("...k,...k", np.cross(pt, bL), nrm) >= 0)
        vv, uu = np.nonzero(good)
        out.append((v_up[vv], uu, pt[vv, uu], turn[vv, uu]))
    return tuple(np.concatenate([o[i] for o in out]) for i in range(4))

def _thin(pos: np.ndarray, spacing: float) -> np.ndarray:
    """Indices of one point per voxel of ``spacing`` m: the one nearest the voxel centroid."""
    if pos.shape[0] == 0:
        return np.empty(0, np.int64)
    key = np.floor(pos / spacing).astype(np.int64)
    key -= key.min(0)
    dims = key.max(0) + 1
    lin = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    uniq, inv, cnt = np.unique(lin, return_inverse=True, return_counts=True)
    cen = np.stack([np.bincount(inv, weights=pos[:, k]) for k in range(3)], 1) / cnt[:, None]
    d = np.linalg.norm(pos - cen[inv], axis=1)
    order = np.lexsort((d, inv))
    first = np.concatenate([[True], inv[order][1:] != inv[order][:-1]])
    return np.sort(order[first])


def extract_edges(xyz: np.ndarray, reflectivity: np.ndarray, lidar: LidarInfo | None = None, *,
                  model: VirtualImageModel | None = None,
                  resolution_deg: float | tuple[float, float] | None = None,
                  points_per_pixel: float = 3.0, max_pixels: int = 4_000_000,
                  depth_tol_m: float = 0.08, depth_tol_rel: float = 0.02,
                  fill_kernel: int = 5, fill_iterations: int = 4,
                  depth_edge_ratio: float = 0.05, depth_canny: tuple[float, float] | None = None,
                  reflectivity_canny: tuple[float, float] = (20.0, 40.0),
                  depth_priority: bool = True, priority_window: int = 5,
                  border_px: int = 2, min_neighbours: int = 3, gap_factor: float = 2.0, gap_rel_tol: float = 0.1,
                  crease_deg: float | None = None, crease_smooth: int = 2, crease_offset: int = 3,
                  neighbour_rel: float = 0.15, cluster_steps: int = 3, plane_half: int = 3,
                  plane_flatness: float = 0.01, boundary_band_px: float = 0.5,
                  line_iterations: int = 1, line_min_linearity: float = 0.5, line_max_move_rel: float = 0.01,
                  line_drop_outliers: bool = False, depth_edge_range: str = "cluster",
                  plane_max_rms_m: float | None = None, plane_same_side: bool = True,
                  plane_depth_edges: bool = True,
                  bridge_rows: bool = True, bridge_max_gaps: float = 1.5,
                  crease_check: bool = True, ring_crossings: bool = True, ring_refl_step: float = 5.0,
                  ring_refl_share: float = 0.5, ring_mixed_share: float = 0.25,
                  ring_window_aspect: float = 0.4, ring_line_cols: int | None = 0,
                  ring_priority_rows: int | None = 1, ring_column_creases: bool = True,
                  ring_crease_deg: float = 45.0, ring_crease_sigmas: float = 3.0,
                  ring_gap_depth_max_step: float | None = 0.03, bridge_pair_gaps: float | None = 2.0,
                  ring_crease_cols: int | None = 3, ring_depth_cross_s: float = 0.3,
                  bridge_pair_cos: float = 0.5, ring_depth_extrapolate: bool = True,
                  ring_extrapolate_rel: float = 0.15, ring_end_pairs_open: bool = True,
                  ring_single_creases: bool = True, ring_refl_chord: bool = True, ring_chord_rel: float = 0.01,
                  ring_corner_pairs: bool = True, ring_corner_deg: float = 60.0,
                  ring_corner_sigmas: float = 3.0,
                  bridge_cross_gaps: float = 5.0, bridge_cross_cos: float = 0.97,
                  spacing_m: float | None = None) -> EdgeResult:
    """Extract the edge cloud P_e from a static cloud (see the module doc).

    ``xyz`` (N,3) LiDAR-frame metres and ``reflectivity`` (N,) 0-255 - e.g. a
    :class:`~evlcal.service.static_stage.StaticCloud`'s fields; ``lidar`` picks the image
    model (or pass ``model``).  ``depth_canny`` (low, high) in 8-bit log-depth Sobel units
    defaults to the values a relative step of ``depth_edge_ratio`` produces;
    ``reflectivity_canny`` in 8-bit reflectivity Sobel units.  ``spacing_m`` the
    thinning voxel (default: the finer pixel side at the median edge range).
    ``gap_rel_tol`` the relative depth window of the side planes; ``crease_check`` tries
    the side planes' intersection on every edge point (``False``: in sampling gaps only);
    ``bridge_rows`` / ``bridge_max_gaps`` fill edges that cross the rows of a ring image;
    ``ring_crossings`` and the other ``ring_*`` / ``bridge_cross_*`` parameters place the
    edges that cross the rings of a ring image from the step along the ring (see the module
    doc; no effect on a pinhole image).
    """
    import time

    tm: dict[str, float] = {}
    t_start = time.perf_counter()
    xyz = np.asarray(xyz)
    refl = np.asarray(reflectivity)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise EdgeError(f"static cloud xyz must have shape (N, 3), got {xyz.shape}")
    if refl.shape != (xyz.shape[0],):
        raise EdgeError(f"reflectivity must have shape ({xyz.shape[0]},), got {refl.shape}")
    if fill_kernel < 3 or fill_kernel % 2 == 0:
        raise EdgeError(f"fill_kernel must be an odd integer >= 3, got {fill_kernel}")
    if priority_window < 1 or priority_window % 2 == 0:
        raise EdgeError(f"priority_window must be an odd integer >= 1, got {priority_window}")
    if depth_edge_ratio <= 0:
        raise EdgeError(f"depth_edge_ratio must be positive, got {depth_edge_ratio}")
    if depth_edge_range not in ("band", "cluster"):
        raise EdgeError(f"depth_edge_range must be 'band' or 'cluster', got {depth_edge_range!r}")
    if bridge_max_gaps <= 0 or gap_rel_tol <= 0:
        raise EdgeError(f"bridge_max_gaps and gap_rel_tol must be positive, got {bridge_max_gaps} and {gap_rel_tol}")
    if line_iterations < 0 or line_max_move_rel < 0:
        raise EdgeError(f"line_iterations and line_max_move_rel must be >= 0, got {line_iterations} "
                        f"and {line_max_move_rel}")
    ok = np.isfinite(xyz).all(axis=1) & np.isfinite(refl)
    if not ok.all():
        xyz, refl = xyz[ok], refl[ok]
    if xyz.shape[0] < 100:
        raise EdgeError(f"static cloud holds {xyz.shape[0]} valid points; at least 100 are needed")
    xyz = xyz.astype(np.float32, copy=False)
    refl = refl.astype(np.float32, copy=False)
    if model is None:
        model = choose_image_model(xyz, lidar, resolution_deg=resolution_deg, points_per_pixel=points_per_pixel,
                                   max_pixels=max_pixels)
    W, H = model.width, model.height
    tm["model"] = time.perf_counter() - t_start

    # -- per-pixel foreground clusters: from the nearest point of each pixel, grow the
    # range interval while points continue it without a gap larger than the tolerance
    # (a continuous surface, also one seen at a grazing angle); no sorting needed
    t = time.perf_counter()
    u, v, inside = model.project(xyz)
    r = np.sqrt(np.einsum("ij,ij->i", xyz, xyz))
    inside &= r > 1e-3
    sel = np.flatnonzero(inside)
    pix = (np.rint(v[sel]).astype(np.int32) * np.int32(W) + np.rint(u[sel]).astype(np.int32))
    rs = r[sel]
    npx = W * H
    tol_m, tol_rel = np.float32(depth_tol_m), np.float32(depth_tol_rel)
    reach = np.full(npx, np.inf, np.float32)
    np.minimum.at(reach, pix, rs)
    fg = None
    for _ in range(cluster_steps):
        lim = reach + np.maximum(tol_m, tol_rel * reach)
        fg = rs <= lim[pix]
        reach = np.full(npx, -np.inf, np.float32)
        np.maximum.at(reach, pix[fg], rs[fg])
    pf = pix[fg]
    sf = sel[fg]
    cnt = np.bincount(pf, minlength=npx).astype(np.float64)
    observed_flat = cnt > 0
    c = np.maximum(cnt, 1.0)
    rsf = rs[fg]
    r_mean = np.bincount(pf, weights=rsf, minlength=npx) / c
    depth_flat = r_mean.astype(np.float32)
    refl_flat = (np.bincount(pf, weights=refl[sf], minlength=npx) / c).astype(np.float32)
    cen = np.stack([np.bincount(pf, weights=xyz[sf, k], minlength=npx) for k in range(3)], 1) / c[:, None]
    uf, vf = u[sf], v[sf]
    range_se = None
    if model.kind == "spherical" and ring_column_creases:
        # standard error of each pixel's mean range (m): the noise of the column creases' lines
        rf64 = rsf.astype(np.float64)
        r_var = np.maximum(np.bincount(pf, weights=rf64 * rf64, minlength=npx) / c - r_mean * r_mean, 0.0)
        range_se = np.sqrt(r_var / c).reshape(H, W)
    del u, v, r, pix, rs, rsf, sel, fg, reach
    observed = observed_flat.reshape(H, W)
    tm["aggregate"] = time.perf_counter() - t

    # -- 8-bit images, hole filling
    t = time.perf_counter()
    logd_obs = np.log(np.maximum(depth_flat[observed_flat], 1e-3))
    lo, hi = np.percentile(logd_obs, [0.5, 99.5]) if logd_obs.size else (0.0, 1.0)
    hi = max(hi, lo + 1e-3)
    scale = 254.0 / (hi - lo)        # 8-bit levels per unit of log depth
    d8 = np.zeros(npx, np.uint8)
    d8[observed_flat] = np.clip(np.rint(1 + (logd_obs - lo) * scale), 1, 255).astype(np.uint8)
    d8 = _fill_holes(d8.reshape(H, W), fill_kernel, fill_iterations)
    r8 = np.zeros(npx, np.uint8)
    r8[observed_flat] = np.clip(np.rint(refl_flat[observed_flat]), 1, 255).astype(np.uint8)
    r8 = _fill_holes(r8.reshape(H, W), fill_kernel, fill_iterations)
    valid = d8 > 0
    # float log depth: measured where observed, the filled 8-bit value elsewhere
    logd = np.where(observed, np.log(np.maximum(depth_flat.reshape(H, W), 1e-3)),
                    lo + (d8.astype(np.float32) - 1) / scale).astype(np.float32)
    depth_img = np.where(valid, np.exp(logd), 0).astype(np.float32)
    refl_img = np.where(r8 > 0, np.where(observed, refl_flat.reshape(H, W), r8), 0).astype(np.float32)
    tm["images"] = time.perf_counter() - t

    # -- Canny, depth verification, near side
    t = time.perf_counter()
    step = float(np.log1p(depth_edge_ratio))
    if depth_canny is None:
        lv = step * scale
        depth_canny = (2.0 * lv, 4.0 * lv)
    d_canny = cv2.Canny(d8, float(depth_canny[0]), float(depth_canny[1]), L2gradient=True) > 0
    r_canny = cv2.Canny(r8, float(reflectivity_canny[0]), float(reflectivity_canny[1]), L2gradient=True) > 0
    jump, jdy, jdx = _depth_jumps(logd, valid)
    ra, re = model.resolution_rad
    ring_img = model.kind == "spherical" and re > gap_factor * ra
    if ring_img and ring_crossings:
        # rows are rings: where the log depth also jumps along the ring, take that neighbour as
        # the jump's far end (a ring crossing, placed to a column, not to a ring gap)
        jhs = []
        for sx in (1, -1):
            jh = np.abs(_shift(logd, 0, sx, np.nan) - logd) - np.fmax(
                np.nan_to_num(np.abs(logd - _shift(logd, 0, -sx, np.nan)), nan=0.0),
                np.nan_to_num(np.abs(_shift(logd, 0, 2 * sx, np.nan) - _shift(logd, 0, sx, np.nan)), nan=0.0))
            jhs.append(np.nan_to_num(np.where(valid & _shift(valid, 0, sx, False), jh, np.nan), nan=-1.0))
        right = jhs[0] >= jhs[1]
        jh = np.where(right, jhs[0], jhs[1])
        take = jh > step
        jdy = np.where(take, 0, jdy).astype(np.int8)
        jdx = np.where(take, np.where(right, 1, -1), jdx).astype(np.int8)
    # a Canny depth pixel is real when it, or a neighbour, sits on a jump
    is_jump = jump > step
    near_jump = cv2.dilate(is_jump.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    d_raw = d_canny & near_jump
    # the near (foreground) end of every jump: a jump pixel nearer than its partner
    py_all = np.clip(np.arange(H)[:, None] + jdy, 0, H - 1)
    px_all = np.clip(np.arange(W)[None, :] + jdx, 0, W - 1)
    near_end = is_jump & (logd < logd[py_all, px_all])
    # move each Canny depth pixel onto the nearest near-end pixel of its 3x3 window
    # (itself first, then 4-neighbours, then diagonals; ties -> the larger jump)
    ys, xs = np.nonzero(d_raw)
    oy = np.array([0, -1, 1, 0, 0, -1, -1, 1, 1])
    ox = np.array([0, 0, 0, -1, 1, -1, 1, -1, 1])
    rank = np.array([0, 1, 1, 1, 1, 2, 2, 2, 2], np.float32)
    nb_y = np.clip(ys[:, None] + oy[None], 0, H - 1)
    nb_x = np.clip(xs[:, None] + ox[None], 0, W - 1)
    score = np.where(near_end[nb_y, nb_x], rank[None] - np.minimum(jump[nb_y, nb_x], 0.99), np.inf)
    k = np.argmin(score, axis=1) if ys.size else np.empty(0, np.int64)
    ar = np.arange(ys.size)
    has = np.isfinite(score[ar, k]) if ys.size else np.empty(0, bool)
    ny, nx = nb_y[ar, k][has], nb_x[ar, k][has]
    d_edges = np.zeros((H, W), bool)
    d_edges[ny, nx] = True
    d_strength = np.zeros((H, W), np.float32)
    d_strength[ny, nx] = np.expm1(jump[ny, nx])
    tm["canny"] = time.perf_counter() - t

    # -- creases (geometric edges without a depth jump): the surface normal turns
    t = time.perf_counter()
    c_edges = np.zeros((H, W), bool)
    c_strength = np.zeros((H, W), np.float32)
    c_map_y = np.zeros((H, W), np.int64)
    c_map_x = np.zeros((H, W), np.int64)
    if crease_deg is not None:
        Xpos = np.where(observed[..., None], cen.reshape(H, W, 3),
                        model.pixel_bearings(*np.meshgrid(np.arange(W), np.arange(H))).reshape(H, W, 3)
                        * depth_img[..., None]).astype(np.float32)
        cstr, carg = _crease_strength(Xpos, valid, crease_smooth, crease_offset)
        thr = np.float32(np.deg2rad(crease_deg))
        dirs = np.array(_DIRS)
        cy, cx = np.nonzero(cstr > thr)
        ey, ex = dirs[carg[cy, cx], 0], dirs[carg[cy, cx], 1]
        # non-maximum suppression across the crease
        f1 = cstr[np.clip(cy + ey, 0, H - 1), np.clip(cx + ex, 0, W - 1)]
        b1 = cstr[np.clip(cy - ey, 0, H - 1), np.clip(cx - ex, 0, W - 1)]
        peak = (cstr[cy, cx] >= f1) & (cstr[cy, cx] > b1)
        cy, cx, ey, ex = cy[peak], cx[peak], ey[peak], ex[peak]
        # the normals must come from one surface each: away from depth jumps
        rk = 2 * (crease_smooth + crease_offset) + 1
        near_jump_c = cv2.dilate(is_jump.astype(np.uint8), np.ones((rk, rk), np.uint8)) > 0
        keep_c = ~near_jump_c[cy, cx]
        cy, cx, ey, ex = cy[keep_c], cx[keep_c], ey[keep_c], ex[keep_c]
        c_edges[cy, cx] = True
        c_strength[cy, cx] = cstr[cy, cx]
        c_map_y[cy, cx] = cy + ey
        c_map_x[cy, cx] = cx + ex
    tm["creases"] = time.perf_counter() - t

    # -- depth priority and the data border
    t = time.perf_counter()
    unobserved = (~valid).astype(np.uint8)
    bk = 2 * border_px + 1
    near_border = cv2.dilate(unobserved, np.ones((bk, bk), np.uint8)) > 0 if border_px > 0 else ~valid
    d_edges &= ~near_border
    c_edges &= ~near_border & ~d_edges
    r_raw = r_canny & ~near_border
    if depth_priority:
        dmask = (d_edges | d_raw | c_edges).astype(np.uint8)
        pw_rows = priority_window
        if ring_img and ring_priority_rows is not None:
            pw_rows = min(priority_window, 2 * ring_priority_rows + 1)
        near_depth = cv2.dilate(dmask, np.ones((pw_rows, priority_window), np.uint8)) > 0
        r_edges = r_raw & ~near_depth
    else:
        r_edges = r_raw.copy()
    # reflectivity contrast across the edge (max - min of the 3x3 window) / 255
    k3 = np.ones((3, 3), np.uint8)
    r_contrast = (cv2.dilate(r8, k3).astype(np.float32) - cv2.erode(r8, k3).astype(np.float32)) / 255.0
    tm["priority"] = time.perf_counter() - t

    # -- lift to 3D (observed pixels only: the foreground cluster centre)
    t = time.perf_counter()
    lift_d = d_edges & observed
    lift_c = c_edges & observed & ~lift_d
    lift_r = r_edges & observed & ~lift_d & ~lift_c
    ys_d, xs_d = np.nonzero(lift_d)
    ys_c, xs_c = np.nonzero(lift_c)
    ys_r, xs_r = np.nonzero(lift_r)
    # partner pixel across the edge: depth - the far end of the jump; reflectivity - the
    # neighbour along the gradient with the larger reflectivity difference
    gx = cv2.Sobel(r8, cv2.CV_32F, 1, 0, ksize=3)[ys_r, xs_r]
    gy = cv2.Sobel(r8, cv2.CV_32F, 0, 1, ksize=3)[ys_r, xs_r]
    gn = np.maximum(np.hypot(gx, gy), 1e-6)
    qx, qy = np.rint(gx / gn).astype(np.int64), np.rint(gy / gn).astype(np.int64)
    r_here = r8[ys_r, xs_r].astype(np.int32)
    fwd = np.abs(r8[np.clip(ys_r + qy, 0, H - 1), np.clip(xs_r + qx, 0, W - 1)].astype(np.int32) - r_here)
    bwd = np.abs(r8[np.clip(ys_r - qy, 0, H - 1), np.clip(xs_r - qx, 0, W - 1)].astype(np.int32) - r_here)
    sgn = np.where(fwd >= bwd, 1, -1)
    if ring_img and ring_crossings and ys_r.size:
        # a ring image: the neighbour along the ring when the reflectivity steps there too (the
        # Sobel direction in pixel units makes a 45 deg edge look nearly horizontal on its
        # 0.35 x 1.3 deg pixels); sgn * (qx, qy) is the partner offset
        diff_p = np.maximum(fwd, bwd)
        rl = np.abs(r8[ys_r, np.clip(xs_r - 1, 0, W - 1)].astype(np.int32) - r_here)
        rr = np.abs(r8[ys_r, np.clip(xs_r + 1, 0, W - 1)].astype(np.int32) - r_here)
        hmax = np.maximum(rl, rr)
        along = (hmax >= np.maximum(ring_refl_step, ring_refl_share * diff_p))
        qx = np.where(along, np.where(rr >= rl, 1, -1), qx)
        qy = np.where(along, 0, qy)
        sgn = np.where(along, 1, sgn)
        # the pixel's own reflectivity between its two neighbours': the beam straddled the edge,
        # which lies inside this pixel's footprint (mixed) - placed on the pixel, not between two
        r_mixed = along & (np.minimum(rl, rr) >= ring_mixed_share * (rl + rr)) & \
            ((r8[ys_r, np.clip(xs_r - 1, 0, W - 1)].astype(np.int32) - r_here) *
             (r8[ys_r, np.clip(xs_r + 1, 0, W - 1)].astype(np.int32) - r_here) < 0)
    else:
        r_mixed = np.zeros(ys_r.size, bool)
    cpy = c_map_y[ys_c, xs_c] if ys_c.size else np.empty(0, np.int64)
    cpx = c_map_x[ys_c, xs_c] if ys_c.size else np.empty(0, np.int64)
    py = np.concatenate([ys_d + jdy[ys_d, xs_d], cpy, ys_r + sgn * qy])
    px = np.concatenate([xs_d + jdx[ys_d, xs_d], cpx, xs_r + sgn * qx])
    ys_e, xs_e = np.concatenate([ys_d, ys_c, ys_r]), np.concatenate([xs_d, xs_c, xs_r])
    uv = np.stack([xs_e, ys_e], 1).astype(np.int64)
    flat = ys_e * W + xs_e
    pos = cen[flat].copy()
    if ys_d.size:
        # depth edges: the foreground points of the near pixel's half towards the jump
        # (the surface right at the occluding boundary, also when seen at a grazing angle)
        ddx = (px[:ys_d.size] - xs_d).astype(np.float32)
        ddy = (py[:ys_d.size] - ys_d).astype(np.float32)
        nrm = np.maximum(np.hypot(ddx, ddy), 1e-6)
        ddx, ddy = ddx / nrm, ddy / nrm
        fd = flat[:ys_d.size]
        slot = np.full(npx, -1, np.int64)
        slot[fd] = np.arange(fd.size)
        ids = np.flatnonzero(slot[pf] >= 0)          # foreground points of the edge pixels
        owner = slot[pf[ids]]
        sproj = (uf[ids] - xs_d[owner]) * ddx[owner] + (vf[ids] - ys_d[owner]) * ddy[owner]
        smax = np.full(fd.size, -np.inf, np.float32)
        np.maximum.at(smax, owner, sproj.astype(np.float32))
        outer = sproj >= smax[owner] - np.float32(boundary_band_px)
        no = np.maximum(np.bincount(owner[outer], minlength=fd.size), 1)
        pts = xyz[sf[ids[outer]]]
        pos[:ys_d.size] = np.stack([np.bincount(owner[outer], weights=pts[:, k], minlength=fd.size)
                                    for k in range(3)], 1) / no[:, None]
        if depth_edge_range == "cluster":
            # the band's bearing, the range of the whole foreground cluster (more points, less noise)
            bd = pos[:ys_d.size] / np.maximum(np.linalg.norm(pos[:ys_d.size], axis=1), 1e-9)[:, None]
            pos[:ys_d.size] = bd * depth_flat[fd, None]
    if plane_half > 0 and pos.shape[0]:
        side = None
        if plane_same_side:
            # reflectivity edges: the plane of the pixel's own side (the partner's is the other)
            nr = ys_r.size
            own = np.zeros(pos.shape[0], np.float32)
            other = np.full(pos.shape[0], np.inf, np.float32)
            oy, ox = np.clip(ys_r - sgn * qy, 0, H - 1), np.clip(xs_r - sgn * qx, 0, W - 1)
            own[pos.shape[0] - nr:] = r8[oy, ox]
            other[pos.shape[0] - nr:] = r8[np.clip(ys_r + sgn * qy, 0, H - 1), np.clip(xs_r + sgn * qx, 0, W - 1)]
            side = (r8.astype(np.float32), own, other)
        pos_before = pos
        pos, _ = _refine_on_planes(pos, uv, cen, cnt, depth_flat.reshape(H, W), plane_half,
                                        depth_tol_rel * 2.5, depth_tol_m, max_flatness=plane_flatness,
                                        max_rms=plane_max_rms_m, side=side)
        if not plane_depth_edges:
            pos[:ys_d.size + ys_c.size] = pos_before[:ys_d.size + ys_c.size]
    rng_e = np.linalg.norm(pos, axis=1)
    pflat = np.clip(py, 0, H - 1) * W + np.clip(px, 0, W - 1)
    p_ok = (py >= 0) & (py < H) & (px >= 0) & (px < W) & observed_flat[pflat]
    b_e = pos / np.maximum(rng_e, 1e-9)[:, None]
    b_p = cen[pflat] / np.maximum(np.linalg.norm(cen[pflat], axis=1), 1e-9)[:, None]
    gap = np.where(p_ok, np.arccos(np.clip(np.einsum("ij,ij->i", b_e, b_p), -1.0, 1.0)), 0.0)
    # sampled sparsely across the edge (e.g. between the rings of a spinning LiDAR): the edge
    # lies somewhere in the gap - on the crease of the two side planes, else in its middle on
    # the edge pixel's plane; with crease_check every point is tested for a crease
    fine = float(min(model.resolution_rad))
    mid = p_ok & (gap > gap_factor * fine)
    s_mid = np.full(pos.shape[0], 0.5)
    if ring_img and ring_crossings:
        # a ring crossing: the edge lies between the two columns - half a column towards the partner
        cross = p_ok & (py == ys_e) & (px != xs_e)
        # which side the step is on (depth: towards the far side; reflectivity: x2, and which side is brighter)
        side_code = np.sign(px - xs_e).astype(np.int8)
        nr0 = ys_r.size
        if nr0:
            r_par = r8[np.clip(py[-nr0:], 0, H - 1), np.clip(px[-nr0:], 0, W - 1)].astype(np.int32)
            side_code[-nr0:] *= (2 * np.sign(r_par - r8[ys_r, xs_r].astype(np.int32))).astype(np.int8)
        side_code = np.where(cross, side_code, 0).astype(np.int8)
        mid |= cross
        s_mid[ys_d.size + ys_c.size:][r_mixed] = 0.0
        if ring_depth_cross_s != 0.5:
            s_mid[:ys_d.size] = np.where(cross[:ys_d.size], ring_depth_cross_s, 0.5)
    on_crease = np.zeros(pos.shape[0], bool)
    ra, re = model.resolution_rad
    test = (p_ok if crease_check else mid).copy()
    if test.any():
        gh = (plane_half, int(np.ceil(plane_half * max(1.0, re / ra))))      # about square in angle
        uv_p = np.stack([np.clip(px, 0, W - 1), np.clip(py, 0, H - 1)], 1).astype(np.int64)
        new_pos, crease_t = _place_in_gaps(pos[test], b_e[test], b_p[test], uv[test], uv_p[test], cen, cnt,
                                           depth_flat.reshape(H, W), gh, gap_rel_tol, depth_tol_m,
                                           (ra, re), s_mid=s_mid[test])
        use = mid[test] | crease_t
        ti = np.flatnonzero(test)
        pos[ti[use]] = new_pos[use]
        on_crease[ti] = crease_t
        rng_e = np.linalg.norm(pos, axis=1)
    if ring_img and ring_refl_chord and ys_r.size:
        # a reflectivity edge in a sampling gap lies on its surface between the edge pixel and its
        # partner: on a ring image both are one surface's samples in one column (or one ring), so the
        # edge is on their chord (exact for a plane) - not on a plane fitted to a window behind the
        # pixel, which straddles the next crease (a skirting's top seen above the floor)
        r0 = ys_d.size + ys_c.size
        ri = r0 + np.flatnonzero(mid[r0:] & ~on_crease[r0:])
        if ri.size:
            Xe = cen[flat[ri]]
            Xq = cen[pflat[ri]]
            de, dq = depth_flat[flat[ri]], depth_flat[pflat[ri]]
            okc = np.abs(np.log(np.maximum(dq, 1e-6) / np.maximum(de, 1e-6))) <= ring_chord_rel
            bs = pos[ri] / np.maximum(np.linalg.norm(pos[ri], axis=1), 1e-9)[:, None]
            dv = Xq - Xe
            # the ray t bs meets the chord Xe + lam dv (least squares in the plane of the two)
            a12 = -np.einsum("ij,ij->i", bs, dv)
            a22 = np.einsum("ij,ij->i", dv, dv)
            r1 = np.einsum("ij,ij->i", bs, Xe)
            r2 = -np.einsum("ij,ij->i", dv, Xe)
            det = a22 - a12 * a12
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = (r1 * a22 - a12 * r2) / det
                lam = (r2 - a12 * r1) / det
            okc &= np.isfinite(tt) & (det > 1e-9 * np.maximum(a22, 1e-18)) & (lam >= -0.25) & (lam <= 1.25) & (tt > 0)
            pos[ri[okc]] = bs[okc] * tt[okc, None]
            rng_e = np.linalg.norm(pos, axis=1)
    if ring_img and ring_crossings and ring_depth_extrapolate and ys_d.size:
        # a depth crossing whose near surface recedes along the ring (a side face seen at a grazing
        # angle): the contour is where that surface ends, so its range follows the surface's line
        # along the ring (the near pixel and the one behind it), not the near pixel's range
        nd = ys_d.size
        ex = np.flatnonzero(cross[:nd] & ~on_crease[:nd])
        if ex.size:
            yb = ys_d[ex]
            xb = xs_d[ex] - (px[ex] - xs_d[ex])          # the pixel behind, away from the partner
            inb = (xb >= 0) & (xb < W)
            xbc = np.clip(xb, 0, W - 1)
            fb = yb * W + xbc
            Xp, Xq = cen[flat[ex]], cen[fb]
            rp = depth_flat[flat[ex]]
            rq = depth_flat[fb]
            okx = inb & observed_flat[fb] & (np.abs(rq - rp) <= ring_extrapolate_rel * rp)
            dvec = Xp - Xq
            b_s = pos[ex] / np.maximum(np.linalg.norm(pos[ex], axis=1), 1e-9)[:, None]
            # closest approach of the ray t b_s and the line Xp + lam dvec
            a11 = np.ones(ex.size)
            a12 = -np.einsum("ij,ij->i", b_s, dvec)
            a22 = np.einsum("ij,ij->i", dvec, dvec)
            r1 = np.einsum("ij,ij->i", b_s, Xp)
            r2 = -np.einsum("ij,ij->i", dvec, Xp)
            det = a11 * a22 - a12 * a12
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = (r1 * a22 - a12 * r2) / det
                lam = (a11 * r2 - a12 * r1) / det
            okx &= np.isfinite(tt) & (det > 1e-12 * np.maximum(a22, 1e-18)) & (lam >= 0) & (lam <= 1.5) & (tt > 0)
            okx &= np.abs(tt - rp) <= ring_extrapolate_rel * rp
            sel_x = ex[okx]
            pos[sel_x] = b_s[okx] * tt[okx, None]
            rng_e = np.linalg.norm(pos, axis=1)
    localisation = 0.5 * np.where(mid & ~on_crease, gap, fine) * rng_e
    drop_gap = np.zeros(pos.shape[0], bool)
    if ring_img and ring_gap_depth_max_step is not None and ys_d.size:
        # a depth edge between two rings whose near surface recedes steeply across the rings (a
        # box top seen at grazing incidence): where that surface ends inside the gap is unknown
        nd = ys_d.size
        in_gap = mid[:nd] & ~on_crease[:nd] & (py[:nd] != ys_d)
        by = ys_d - (py[:nd] - ys_d)
        inb = (by >= 0) & (by < H)
        byc = np.clip(by, 0, H - 1)
        st = np.abs(logd[byc, xs_d] - logd[ys_d, xs_d])
        # (in the first or last ring, or next to no data, the near surface's slope is unknown)
        drop_gap[:nd] = in_gap & (~inb | ~observed[byc, xs_d] | (st > np.log1p(ring_gap_depth_max_step)))
    etype = np.concatenate([np.full(ys_d.size + ys_c.size, DEPTH_EDGE, np.int8),
                            np.full(ys_r.size, REFLECTIVITY_EDGE, np.int8)])
    strength = np.concatenate([d_strength[ys_d, xs_d], c_strength[ys_c, xs_c] if ys_c.size else [],
                               r_contrast[ys_r, xs_r]]).astype(np.float32)
    n_col_creases = n_ring_creases = n_single_creases = n_corner_pairs = 0
    if ring_img and ring_column_creases:
        # creases between two rings (no step for Canny): the intersection of each column's lines;
        # with ring_crease_cols, also creases between two columns of a ring (its lines over
        # ring_crease_cols columns each side), placed like ring crossings
        X_img = cen.reshape(H, W, 3)
        # a log-depth jump between two rows of a column (beyond the slope on both sides, as above)
        Lc = np.where(valid, logd, np.nan)
        dL = np.abs(np.diff(Lc, axis=0))
        sl_up = np.concatenate([np.zeros((1, W)), dL[:-1]], 0)
        sl_dn = np.concatenate([dL[1:], np.zeros((1, W))], 0)
        if ring_end_pairs_open:
            # the first and last ring pairs: the slope beyond them is unknown (a ceiling seen at a
            # grazing angle by the top two rings recedes fast) - not a step by that test alone
            sl_up[0] = np.where(np.isfinite(dL[0]), dL[0], sl_up[0])
            sl_dn[-1] = np.where(np.isfinite(dL[-1]), dL[-1], sl_dn[-1])
        vstep = ~((dL - np.fmax(np.nan_to_num(sl_up), np.nan_to_num(sl_dn))) <= step)   # NaN: a step
        usable = observed
        taken = np.zeros(npx, bool)
        taken[flat] = True
        border_f = near_border.ravel()
        groups = [("col", _column_creases(X_img, usable, range_se, ring_crease_deg, min_sigmas=ring_crease_sigmas,
                                          step=vstep))]
        if ring_single_creases:
            groups.append(("col1", _single_ring_creases(X_img, usable, range_se, vstep, ring_crease_deg,
                                                        ring_crease_sigmas)))
        if ring_crease_cols:
            rr_, rc_, rpt, rang = _column_creases(X_img.transpose(1, 0, 2), usable.T, range_se.T, ring_crease_deg,
                                                  min_sigmas=ring_crease_sigmas, k=int(ring_crease_cols))
            groups.append(("ring", (rc_, rr_, rpt, rang)))
        if ring_corner_pairs:
            # a corner between two columns whose faces turn sharply (a box side seen at a grazing
            # angle, two or three columns wide): the lines of two columns each side, their own
            # intersection (no log-depth jump between any two of the four columns)
            dH = np.abs(np.diff(Lc, axis=1))
            sl_l = np.concatenate([np.zeros((H, 1)), dH[:, :-1]], 1)
            sl_r = np.concatenate([dH[:, 1:], np.zeros((H, 1))], 1)
            hstep = ~((dH - np.fmax(np.nan_to_num(sl_l), np.nan_to_num(sl_r))) <= step)
            cr_, cc_, cpt, cang = _column_creases(X_img.transpose(1, 0, 2), usable.T, range_se.T,
                                                  ring_corner_deg, min_sigmas=ring_corner_sigmas, k=1, step=hstep.T)
            groups.append(("ring1", (cc_, cr_, cpt, cang)))
        for kind, (gv, gu, gpt, gang) in groups:
            # one point per free pixel: the first pixel of the pair (upper / left), else the second
            f_a = gv * W + gu
            f_b = f_a + (1 if kind in ("ring", "ring1") else W)
            use_a = ~taken[f_a]
            keep_g = (use_a | ~taken[f_b]) & ~border_f[f_a] & ~border_f[f_b]
            fsel = np.where(use_a, f_a, f_b)[keep_g]
            gpt = gpt[keep_g]
            gang = gang[keep_g]
            if kind == "ring" and fsel.size:
                # placed by the side planes' intersection (7 rings by ~12 columns each: the lines of
                # a few columns are too noisy), kept only where the planes meet between the columns
                fo = np.where(use_a, f_b, f_a)[keep_g]
                ce, co = cen[fsel], cen[fo]
                be = ce / np.maximum(np.linalg.norm(ce, axis=1), 1e-9)[:, None]
                bo = co / np.maximum(np.linalg.norm(co, axis=1), 1e-9)[:, None]
                uv_e = np.stack([fsel % W, fsel // W], 1).astype(np.int64)
                uv_o = np.stack([fo % W, fo // W], 1).astype(np.int64)
                gh_r = (plane_half, int(np.ceil(plane_half * max(1.0, re / ra))))
                gpt, on_r = _place_in_gaps(ce, be, bo, uv_e, uv_o, cen, cnt, depth_flat.reshape(H, W), gh_r,
                                           gap_rel_tol, depth_tol_m, (ra, re))
                fsel, gpt, gang = fsel[on_r], gpt[on_r], gang[on_r]
            ng = int(gpt.shape[0])
            if not ng:
                continue
            taken[fsel] = True
            if kind == "ring1":
                n_corner_pairs = ng
            elif kind == "col1":
                n_single_creases = ng
            elif kind == "col":
                n_col_creases = ng
            else:
                n_ring_creases = ng
            uv = np.concatenate([uv, np.stack([fsel % W, fsel // W], 1).astype(np.int64)])
            pos = np.concatenate([pos, gpt])
            r_c = np.linalg.norm(gpt, axis=1)
            rng_e = np.concatenate([rng_e, r_c])
            localisation = np.concatenate([localisation, 0.5 * fine * r_c])
            etype = np.concatenate([etype, np.full(ng, DEPTH_EDGE, np.int8)])
            strength = np.concatenate([strength, gang.astype(np.float32)])
            on_crease = np.concatenate([on_crease, np.ones(ng, bool)])
            if ring_crossings:
                cross = np.concatenate([cross, np.full(ng, kind == "ring")])
                side_code = np.concatenate([side_code, np.full(ng, 3 if kind == "ring" else 0, np.int8)])
    pix_rad = float(max(model.resolution_rad))
    cross_k = None
    tm["lift"] = time.perf_counter() - t

    # -- direction (local PCA), isolation filter, thinning
    t = time.perf_counter()
    half = 3
    half_cols = half
    if ring_img and ring_crossings:
        # rows are rings (~4 columns apart): a window ring_window_aspect of square in angle
        half_cols = int(np.ceil(half * ring_window_aspect * re / ra))
        cross_k = cross                # per point: a ring crossing?
        side_k = side_code
    # same-surface neighbours: near in the image and within a range-relative radius (edges that
    # recede from the sensor have 3D neighbours much farther apart than one pixel footprint)
    radius = np.maximum((half + 0.5) * pix_rad * rng_e * 1.5, neighbour_rel * rng_e)
    line_cols = ring_line_cols if (ring_img and ring_crossings and ring_line_cols is not None) else half_cols
    if pos.shape[0]:
        direction, linearity, nn = _edge_directions(uv, pos, etype, (H, W), radius, half, half_cols=half_cols)
        keep = nn >= min_neighbours + 1            # the point itself counts
        if drop_gap.any():
            keep[:drop_gap.size] &= ~drop_gap
        for _ in range(line_iterations):
            # onto the local edge line: averages the range noise of the neighbours along the edge
            direction, linearity, nn, centre = _edge_directions(uv, pos, etype, (H, W), radius, half,
                                                                return_centre=True, half_cols=line_cols)
            on_line = keep & (nn >= min_neighbours + 1) & (linearity >= line_min_linearity)
            q = pos - centre
            proj = centre + np.einsum("ij,ij->i", q, direction)[:, None] * direction
            far = np.linalg.norm(proj - pos, axis=1) > line_max_move_rel * rng_e
            if line_drop_outliers:
                keep &= ~(on_line & far)     # off its own edge line by more than the cap: an outlier
            on_line &= ~far
            pos = np.where(on_line[:, None], proj, pos)
            rng_e = np.linalg.norm(pos, axis=1)
        if line_iterations and line_cols != half_cols:
            direction, linearity, _ = _edge_directions(uv, pos, etype, (H, W), radius, half, half_cols=half_cols)
        pos, etype, direction, strength, linearity, rng_e, localisation = (
            pos[keep], etype[keep], direction[keep], strength[keep], linearity[keep], rng_e[keep], localisation[keep])
        if cross_k is not None:
            cross_k = cross_k[keep]
            side_k = side_k[keep]
    else:
        direction, linearity = np.empty((0, 3)), np.empty(0)
    if spacing_m is None:
        spacing_m = float(min(model.resolution_rad) * np.median(rng_e)) if rng_e.size else 0.02
    if spacing_m <= 0:
        raise EdgeError(f"spacing_m must be positive, got {spacing_m}")
    ra, re = model.resolution_rad
    n_bridged = 0
    if bridge_rows and re > gap_factor * ra and pos.shape[0]:
        # rows are rings (a sampling gap apart): fill the edges that cross them
        uv_k = uv[keep]
        max_len = bridge_max_gaps * re * rng_e
        long_ok = long_len = side_arg = pair_len = None
        reach = bridge_max_gaps
        if ring_crossings and cross_k is not None:
            # two ring crossings (each placed to a column) may be linked farther: a slanted edge
            long_ok, long_len = cross_k, bridge_cross_gaps * re * rng_e
            if bridge_pair_gaps is not None:
                side_arg, pair_len = side_k, bridge_pair_gaps * re * rng_e
            reach = max(reach, bridge_cross_gaps)
        hc = int(np.ceil(reach * re / ra))
        ii, jj, frac, new = _bridge_rows(uv_k, pos, etype, direction, (H, W), max_len, spacing_m, hc,
                                         long_ok=long_ok, long_len=long_len, long_min_cos=bridge_cross_cos,
                                         pair_side=side_arg, pair_len=pair_len, pair_min_cos=bridge_pair_cos)
        if ii.size:
            seg = pos[jj] - pos[ii]
            dnew = seg / np.maximum(np.linalg.norm(seg, axis=1), 1e-12)[:, None]
            pos = np.concatenate([pos, new])
            etype = np.concatenate([etype, etype[ii]])
            direction = np.concatenate([direction, dnew])
            strength = np.concatenate([strength, np.minimum(strength[ii], strength[jj])])
            linearity = np.concatenate([linearity, np.minimum(linearity[ii], linearity[jj])])
            localisation = np.concatenate([localisation, np.maximum(localisation[ii], localisation[jj])])
            rng_e = np.linalg.norm(pos, axis=1)
            n_bridged = int(ii.size)
    sel = _thin(pos, spacing_m)
    edges = EdgeCloud(pos[sel].astype(np.float64), etype[sel], direction[sel].astype(np.float64),
                      strength[sel].astype(np.float32), linearity[sel].astype(np.float32),
                      localisation[sel].astype(np.float32))
    tm["pca_thin"] = time.perf_counter() - t
    tm["total"] = time.perf_counter() - t_start
    params = dict(resolution_deg=[float(np.rad2deg(x)) for x in model.resolution_rad], image_kind=model.kind,
                  points_per_pixel=points_per_pixel, depth_tol_m=depth_tol_m, depth_tol_rel=depth_tol_rel,
                  fill_kernel=fill_kernel, fill_iterations=fill_iterations, depth_edge_ratio=depth_edge_ratio,
                  depth_canny=[float(x) for x in depth_canny], reflectivity_canny=list(reflectivity_canny),
                  depth_priority=depth_priority, priority_window=priority_window, border_px=border_px,
                  min_neighbours=min_neighbours, gap_factor=gap_factor, crease_deg=crease_deg,
                  crease_smooth=crease_smooth, crease_offset=crease_offset, line_iterations=line_iterations,
                  line_min_linearity=line_min_linearity, line_max_move_rel=line_max_move_rel,
                  spacing_m=float(spacing_m), bridge_rows=bridge_rows, bridge_max_gaps=bridge_max_gaps,
                  gap_rel_tol=gap_rel_tol, crease_check=crease_check, ring_crossings=ring_crossings,
                  ring_refl_step=ring_refl_step, ring_refl_share=ring_refl_share, ring_mixed_share=ring_mixed_share,
                  ring_window_aspect=ring_window_aspect, ring_line_cols=ring_line_cols,
                  ring_priority_rows=ring_priority_rows,
                  bridge_cross_gaps=bridge_cross_gaps, bridge_cross_cos=bridge_cross_cos,
                  ring_image=bool(ring_img),
                  ring_crossing_points=int(cross.sum()) if ring_img and ring_crossings else 0,

                  ring_column_creases=ring_column_creases, ring_crease_deg=ring_crease_deg,
                  ring_gap_depth_max_step=ring_gap_depth_max_step, gap_depth_dropped=int(drop_gap.sum()),
                  bridge_pair_gaps=bridge_pair_gaps, bridge_pair_cos=bridge_pair_cos,
                  ring_crease_sigmas=ring_crease_sigmas,
                  column_crease_points=n_col_creases, ring_crease_cols=ring_crease_cols,
                  ring_crease_points=n_ring_creases, ring_end_pairs_open=ring_end_pairs_open,
                  ring_single_creases=ring_single_creases, single_crease_points=n_single_creases,
                  ring_corner_pairs=ring_corner_pairs, ring_corner_deg=ring_corner_deg,
                  ring_corner_sigmas=ring_corner_sigmas, corner_pair_points=n_corner_pairs,
                  ring_depth_extrapolate=ring_depth_extrapolate, ring_extrapolate_rel=ring_extrapolate_rel,
                  ring_refl_chord=ring_refl_chord, ring_chord_rel=ring_chord_rel,
                  bridged_points=n_bridged, creases_placed=int(on_crease.sum()), n_points=int(xyz.shape[0]))
    return EdgeResult(edges=edges, model=model, depth=depth_img, reflectivity=refl_img, observed=observed,
                      depth_edges=d_edges | c_edges, reflectivity_edges=r_edges, reflectivity_edges_raw=r_raw,
                      params=params, timings_s=tm)


# ---------------------------------------------------------------- outputs -----------

def render_edge_images(result: EdgeResult, min_size: int = 800) -> dict[str, np.ndarray]:
    """BGR uint8 images: ``"depth"`` (turbo colour map of log depth, black = no data),
    ``"reflectivity"`` (grey, stretched between its 1st and 99th percentiles), ``"edges"`` (purple depth edges, blue reflectivity edges
    over the dimmed reflectivity image, as in the paper's Fig. 8c).  Images smaller than
    ``min_size`` pixels are enlarged by an integer factor (nearest neighbour)."""
    d = result.depth
    valid = d > 0
    if valid.any():
        ld = np.log(np.where(valid, d, 1.0))
        lo, hi = np.percentile(ld[valid], [1, 99])
        g = np.clip((ld - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    else:
        g = np.zeros(d.shape, np.uint8)
    depth = cv2.applyColorMap(255 - g, cv2.COLORMAP_TURBO)
    depth[~valid] = 0
    r8 = np.clip(result.reflectivity, 0, 255).astype(np.uint8)
    rv = result.reflectivity[valid]
    r_lo, r_hi = np.percentile(rv, [1, 99]) if rv.size else (0.0, 255.0)
    shown = np.clip((result.reflectivity - r_lo) / max(r_hi - r_lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    shown[~valid] = 0
    refl = cv2.cvtColor(shown, cv2.COLOR_GRAY2BGR)      # contrast-stretched for display
    edges = cv2.cvtColor((r8 * 0.35).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    edges[result.reflectivity_edges] = _BLUE
    edges[result.depth_edges] = _PURPLE
    H, W = d.shape
    ra, re = result.model.resolution_rad
    aspect = max(1, int(round(re / ra)))          # square angular pixels on screen
    f = max(1, int(np.ceil(min_size / max(H * aspect, W))))
    out = {"depth": depth, "reflectivity": refl, "edges": edges}
    if f > 1 or aspect > 1:
        out = {k: cv2.resize(v, (W * f, H * f * aspect), interpolation=cv2.INTER_NEAREST) for k, v in out.items()}
    return out


_PLY_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                       ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("edge_type", "u1"),
                       ("strength", "<f4"), ("linearity", "<f4"), ("localisation", "<f4")])


def write_edge_ply(path: str | Path, edges: EdgeCloud) -> Path:
    """Write the edge cloud as a binary little-endian PLY (LiDAR frame, metres).

    Vertex properties: ``x y z``; the edge direction as ``nx ny nz``; ``red green blue``
    (purple depth, blue reflectivity edges); ``edge_type`` (0 depth, 1 reflectivity);
    ``strength``; ``linearity``; ``localisation`` (m).  Readable by open3d (which keeps xyz, normals, colours).
    """
    path = Path(path)
    a = np.empty(len(edges), _PLY_DTYPE)
    a["x"], a["y"], a["z"] = edges.positions.T.astype(np.float32)
    a["nx"], a["ny"], a["nz"] = edges.direction.T.astype(np.float32)
    rgb = np.where(edges.edge_type[:, None] == DEPTH_EDGE, np.array(_PURPLE[::-1]), np.array(_BLUE[::-1]))
    a["red"], a["green"], a["blue"] = rgb.T.astype(np.uint8)
    a["edge_type"] = edges.edge_type.astype(np.uint8)
    a["strength"] = edges.strength
    a["linearity"] = edges.linearity
    a["localisation"] = edges.localisation_m
    header = ["ply", "format binary_little_endian 1.0",
              "comment evlcal edge cloud P_e, LiDAR frame, metres; nx ny nz = edge direction",
              f"element vertex {len(edges)}"]
    types = {"<f4": "float", "u1": "uchar"}
    header += [f"property {types[_PLY_DTYPE[n].str.replace('|', '')]} {n}" for n in _PLY_DTYPE.names]
    header.append("end_header")
    try:
        with open(path, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(a.tobytes())
    except OSError as exc:
        raise EdgeError(f"cannot write edge cloud to {str(path)!r}: {exc}") from None
    return path


def read_edge_ply(path: str | Path) -> EdgeCloud:
    """Read a PLY written by :func:`write_edge_ply` back into an :class:`EdgeCloud`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise EdgeError(f"cannot read edge cloud {str(path)!r}: {exc}") from None
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise EdgeError(f"{str(path)!r} is not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    n = next((int(h.split()[2]) for h in header if h.startswith("element vertex")), None)
    names = [h.split()[2] for h in header if h.startswith("property")]
    if n is None or names != list(_PLY_DTYPE.names):
        raise EdgeError(f"{str(path)!r} is not an evlcal edge cloud (properties {names})")
    a = np.frombuffer(data, _PLY_DTYPE, count=n, offset=end + len(b"end_header\n"))
    return EdgeCloud(np.stack([a["x"], a["y"], a["z"]], 1).astype(np.float64), a["edge_type"].astype(np.int8),
                     np.stack([a["nx"], a["ny"], a["nz"]], 1).astype(np.float64), a["strength"].copy(),
                     a["linearity"].copy(), a["localisation"].copy())


# ---------------------------------------------------------------- recording -> P_e --

@dataclass
class StaticEdges:
    """The static stage end to end: the interval used, the static cloud P_s and the edges."""

    interval: StaticInterval
    cloud: StaticCloud
    result: EdgeResult

    def summary(self) -> dict:
        return {"static_interval": self.interval.to_dict(), "static_points": len(self.cloud),
                "static_scans": self.cloud.n_scans, **self.result.summary()}


def static_edges(rec, interval: tuple[int, int] | None = None, *, max_points: int = 10_000_000,
                 detect: dict | None = None, found=None, **edge_kwargs) -> StaticEdges:
    """Find (or take) the static interval of ``rec``, accumulate P_s, extract P_e.

    ``interval`` (t0_ns, t1_ns) overrides the detection; ``detect`` holds keyword
    arguments of :func:`~evlcal.service.static_stage.detect_static_intervals`;
    ``found``: the :class:`~evlcal.service.static_stage.StaticInterval` already found by
    :func:`~evlcal.service.static_stage.find_static_interval` (then ``interval`` and
    ``detect`` are not used); ``edge_kwargs`` go to :func:`extract_edges`.
    """
    from .static_stage import accumulate_static_cloud, find_static_interval

    iv = found if found is not None else find_static_interval(rec, interval, **(detect or {}))
    cloud = accumulate_static_cloud(rec, iv, max_points=max_points)
    res = extract_edges(cloud.xyz, cloud.reflectivity, cloud.lidar, **edge_kwargs)
    return StaticEdges(iv, cloud, res)


def save_edge_outputs(result: EdgeResult, out_dir: str | Path, prefix: str = "") -> dict[str, Path]:
    """Write ``edges.ply`` and ``depth.png``, ``reflectivity.png``, ``edges.png`` into ``out_dir``."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise EdgeError(f"cannot create output directory {str(out)!r}: {exc}") from None
    paths = {"ply": write_edge_ply(out / f"{prefix}edges.ply", result.edges)}
    for name, img in render_edge_images(result).items():
        p = out / f"{prefix}{name}.png"
        if not cv2.imwrite(str(p), img):
            raise EdgeError(f"cannot write image {str(p)!r}")
        paths[name] = p
    return paths
