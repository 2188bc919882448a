"""Report PNGs of a calibration (OpenCV drawing only): what a user looks at to trust a result.

* :func:`write_calibration_report` - for a few event windows, the LiDAR edge points P_e
  projected onto the sharp (motion-compensated) event image I_k with the start extrinsic
  (left) and the calibrated one (right), coloured by depth (the paper's Fig. 1d/e, Fig. 10)
  and coloured by the distance to the nearest event edge pixel; and a histogram of the
  point-to-edge reprojection errors before / after (the paper's Fig. 9).  Writes
  ``report.json`` with the numbers behind the pictures.
* :func:`robustness_figure` - initial values (grey) and converged values (coloured) of the
  robustness trials, six panels: rotation deviations about LiDAR x / y / z (roll, pitch,
  yaw) in degrees and translation deviations along x / y / z in metres (the paper's Fig. 7).

Geometry: an edge point ``P`` (static LiDAR frame ``lidar0``, metres) is seen in window k
through ``p_c = (L_k X)^-1 P`` (``L_k = T_lidar0_lidark``, ``X = T_lidar_camera``) and the
ideal pinhole ``K``: undistorted pixels, the coordinates of the sharp event image, whose
canvas column ``j`` is ``u = u0 + j`` (:class:`evlcal.service.cmax.Canvas`).  Points hidden
behind nearer static-cloud surfaces (z-buffer) are not drawn.  For "before", the windows'
final LiDAR poses are combined with the start extrinsic (the document's ``init``, i.e. ``--init``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from evlcal.service.errors import CalibrationError

__all__ = ["WindowView", "collect_views", "project_visible", "edge_distance", "overlay_panel",
           "window_figure", "histogram_figure", "write_calibration_report", "robustness_figure",
           "write_png"]

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_BG = (255, 255, 255)
_INK = (30, 30, 30)


# --------------------------------------------------------------------------- data

@dataclass
class WindowView:
    """What one window's pictures need (numpy only).  ``image`` the smoothed sharp event
    image (canvas-sized float32); ``u0, v0`` its canvas origin (undistorted pixels);
    ``L`` 4x4 ``T_lidar0_lidark``; ``edge_px`` (M,2) edge event pixels (undistorted)."""

    k: int
    t_k: int
    holdout: bool
    image: np.ndarray
    u0: int
    v0: int
    L: np.ndarray
    edge_px: np.ndarray
    info: dict = field(default_factory=dict)


def collect_views(recording, result, n_windows: int = 3) -> list[WindowView]:
    """Pick ``n_windows`` localised windows spread over the motion stage (one held-out
    window among them when there is one) and rebuild their sharp event images."""
    from evlcal.service.cmax import ContrastMaximizer

    states = [s for s in result.report_data.get("states", [])
              if s.L is not None and (s.pose is None or s.pose.ok) and len(s.edge_px)]
    if not states:
        raise CalibrationError("the calibration result holds no localised window to draw")
    # windows whose sharp image holds many edge pixels (a still camera gives noise only)
    n_px = np.array([len(s.edge_px) for s in states])
    rich = n_px >= np.percentile(n_px, 40)
    fit = [s for s, r in zip(states, rich) if r and not s.holdout]
    hold = [s for s, r in zip(states, rich) if r and s.holdout]
    n_fit = max(1, n_windows - (1 if hold and n_windows > 1 else 0))
    pick = [fit[i] for i in np.unique(np.linspace(0, len(fit) - 1, min(n_fit, len(fit))).round().astype(int))] \
        if fit else []
    if hold and len(pick) < n_windows:
        pick.append(hold[len(hold) // 2])
    pick.sort(key=lambda s: s.t_k)
    cm = ContrastMaximizer(recording.camera)
    views = []
    for s in pick:
        m = s.motion
        img = getattr(m, "sharp_image", None)
        if img is None:
            _, img = cm.images(recording.events(m.t0, m.t1), m.t_k, m.omega)
        views.append(WindowView(int(s.k), int(s.t_k), bool(s.holdout), np.asarray(img, np.float32),
                                int(cm.canvas.u0), int(cm.canvas.v0), np.asarray(s.L, np.float64),
                                np.asarray(s.edge_px, np.float64).reshape(-1, 2)))
    return views


def project_visible(points: np.ndarray, L: np.ndarray, X: np.ndarray, K: np.ndarray, width: int, height: int,
                    occluders: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(u (N,2) undistorted px, depth (N,) m, index (N,))`` of the edge points in front of
    the camera, inside the image and not hidden by ``occluders`` (static frame)."""
    from evlcal.service.association import AssociationConfig, camera_points, project_pinhole, zbuffer_visible

    p_c = camera_points(points, L, X)
    u = project_pinhole(p_c, K)
    keep = (p_c[:, 2] > 0.3) & (u[:, 0] >= 0) & (u[:, 0] <= width - 1) & (u[:, 1] >= 0) & (u[:, 1] <= height - 1)
    if occluders is not None and keep.any():
        vis = np.zeros_like(keep)
        vis[keep] = zbuffer_visible(p_c[keep], camera_points(occluders, L, X), K, width, height,
                                    AssociationConfig())
        keep = vis
    idx = np.flatnonzero(keep)
    return u[idx], p_c[idx, 2], idx


def edge_distance(view: WindowView, u: np.ndarray) -> np.ndarray:
    """Distance (px) from each undistorted pixel ``u`` (N,2) to the nearest edge event pixel of
    the window (a Euclidean distance transform of the edge pixel mask)."""
    h, w = view.image.shape
    mask = np.full((h, w), 255, np.uint8)
    cols = np.clip(np.rint(view.edge_px[:, 0] - view.u0).astype(int), 0, w - 1)
    rows = np.clip(np.rint(view.edge_px[:, 1] - view.v0).astype(int), 0, h - 1)
    mask[rows, cols] = 0
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    c = np.clip(np.rint(u[:, 0] - view.u0).astype(int), 0, w - 1)
    r = np.clip(np.rint(u[:, 1] - view.v0).astype(int), 0, h - 1)
    return dist[r, c].astype(np.float64)


# --------------------------------------------------------------------------- drawing

def _text(img, s, org, scale=0.5, color=_INK, thick=1):
    cv2.putText(img, s, (int(org[0]), int(org[1])), _FONT, scale, color, thick, cv2.LINE_AA)


def _colours(values: np.ndarray, vmin: float, vmax: float, cmap: int) -> np.ndarray:
    """(N,3) BGR uint8 of ``values`` through an OpenCV colormap on [vmin, vmax]."""
    a = np.clip((np.asarray(values, np.float64) - vmin) / max(vmax - vmin, 1e-12), 0.0, 1.0)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cmap).reshape(256, 3)
    return lut[np.rint(a * 255).astype(int)]


def _event_grey(image: np.ndarray) -> np.ndarray:
    """The sharp event image as light grey paper with dark events (99.5th percentile = black)."""
    img = np.asarray(image, np.float32)
    nz = img[img > 1e-6]
    top = float(np.percentile(nz, 99.5)) if nz.size else 1.0
    v = np.clip(img / max(top, 1e-12), 0.0, 1.0)
    return (235.0 - 205.0 * np.sqrt(v)).astype(np.uint8)


def overlay_panel(view: WindowView, u: np.ndarray, values: np.ndarray, vmin: float, vmax: float, *,
                  cmap: int = cv2.COLORMAP_TURBO, scale: int = 2, title: str = "") -> np.ndarray:
    """BGR image: the event image in grey (``scale`` x upsampled) with points ``u`` (undistorted
    px) as dots coloured by ``values`` on [vmin, vmax]; ``title`` on a strip above."""
    grey = _event_grey(view.image)
    h, w = grey.shape
    big = cv2.resize(grey, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    img = cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)
    if len(u):
        col = _colours(values, vmin, vmax, cmap)
        xy = np.rint((np.asarray(u) - [view.u0, view.v0] + 0.5) * scale - 0.5).astype(int)
        order = np.argsort(-np.asarray(values))  # far / large first, near / small on top
        r = max(1, scale)
        for (x, y), c in zip(xy[order], col[order]):
            cv2.circle(img, (int(x), int(y)), r, (int(c[0]), int(c[1]), int(c[2])), -1, cv2.LINE_AA)
    strip = np.full((28, img.shape[1], 3), _BG, np.uint8)
    _text(strip, title, (6, 19), 0.5)
    return np.concatenate([strip, img], axis=0)


def _colour_bar(height: int, vmin: float, vmax: float, cmap: int, label: str, fmt: str = "{:.1f}") -> np.ndarray:
    """A vertical colour bar (max at the top) with tick labels, ``height`` pixels tall."""
    w = 96
    bar = np.full((height, w, 3), _BG, np.uint8)
    top, bot = 40, height - 20
    vals = np.linspace(vmax, vmin, max(2, bot - top))
    bar[top:bot, 8:26] = _colours(vals, vmin, vmax, cmap)[:, None, :]
    cv2.rectangle(bar, (8, top), (25, bot - 1), _INK, 1)
    for f in np.linspace(0.0, 1.0, 5):
        y = int(round(top + f * (bot - 1 - top)))
        cv2.line(bar, (26, y), (31, y), _INK, 1)
        _text(bar, fmt.format(vmax - f * (vmax - vmin)), (34, y + 5), 0.42)
    _text(bar, label, (4, 22), 0.45)
    return bar


def window_figure(view: WindowView, panels: list[tuple[np.ndarray, np.ndarray, str]], vmin: float, vmax: float,
                  bar_label: str, *, cmap: int = cv2.COLORMAP_TURBO, scale: int = 2, header: str = "",
                  fmt: str = "{:.1f}") -> np.ndarray:
    """Panels side by side (each ``(u, values, title)``) with one colour bar and a header line."""
    imgs = [overlay_panel(view, u, v, vmin, vmax, cmap=cmap, scale=scale, title=t) for u, v, t in panels]
    gap = np.full((imgs[0].shape[0], 8, 3), _BG, np.uint8)
    row = [imgs[0]]
    for im in imgs[1:]:
        row += [gap, im]
    row.append(_colour_bar(imgs[0].shape[0], vmin, vmax, cmap, bar_label, fmt))
    out = np.concatenate(row, axis=1)
    if header:
        strip = np.full((30, out.shape[1], 3), _BG, np.uint8)
        _text(strip, header, (6, 21), 0.55, thick=1)
        out = np.concatenate([strip, out], axis=0)
    return out


def _nice_step(span: float, n: int = 6) -> float:
    raw = span / max(n, 1)
    mag = 10 ** np.floor(np.log10(max(raw, 1e-12)))
    for m in (1, 2, 2.5, 5, 10):
        if raw <= m * mag:
            return float(m * mag)
    return float(10 * mag)


def histogram_figure(series: list[tuple[np.ndarray, str, tuple]], *, max_px: float, bin_px: float = 0.25,
                     title: str = "", xlabel: str = "reprojection error |d| (px)",
                     size: tuple[int, int] = (900, 520)) -> np.ndarray:
    """Overlaid histograms (outlined bars, fraction of each series' points per bin) of
    ``series`` = ``[(values, label, bgr), ...]`` on [0, max_px]; mean and count in the legend."""
    W, H = size
    img = np.full((H, W, 3), _BG, np.uint8)
    x0, x1, y0, y1 = 70, W - 20, H - 60, 64  # plot box (y0 bottom)
    edges = np.arange(0.0, max_px + 1e-9, bin_px)
    hists = []
    for vals, _, _ in series:
        v = np.asarray(vals, np.float64)
        h, _ = np.histogram(np.clip(v, 0, max_px - 1e-9), bins=edges)
        hists.append(h / max(len(v), 1))
    top = max([float(h.max()) for h in hists if h.size] + [1e-3]) * 1.1
    sx = (x1 - x0) / max_px
    sy = (y0 - y1) / top
    for h, (_, _, col) in zip(hists, series):
        overlay = img.copy()
        for i, f in enumerate(h):
            if f > 0:
                a, b = int(x0 + edges[i] * sx), int(x0 + edges[i + 1] * sx)
                cv2.rectangle(overlay, (a, int(round(y0 - f * sy))), (b, y0), col, -1)
        img = cv2.addWeighted(overlay, 0.3, img, 0.7, 0)
        # outline as a step curve
        pts = [(x0, y0)]
        for i, f in enumerate(h):
            yy = int(round(y0 - f * sy))
            pts += [(int(x0 + edges[i] * sx), yy), (int(x0 + edges[i + 1] * sx), yy)]
        pts.append((x1, y0))
        cv2.polylines(img, [np.array(pts, np.int32)], False, col, 2, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y1), (x1, y0), _INK, 1)
    step = _nice_step(max_px, 8)
    for xv in np.arange(0.0, max_px + 1e-9, step):
        x = int(x0 + xv * sx)
        cv2.line(img, (x, y0), (x, y0 + 5), _INK, 1)
        _text(img, f"{xv:g}", (x - 8, y0 + 20), 0.42)
    ystep = _nice_step(top, 5)
    for yv in np.arange(0.0, top + 1e-12, ystep):
        y = int(round(y0 - yv * sy))
        cv2.line(img, (x0 - 5, y), (x0, y), _INK, 1)
        _text(img, f"{100 * yv:.0f}%", (x0 - 50, y + 5), 0.42)
    _text(img, xlabel, ((x0 + x1) // 2 - 110, H - 18), 0.5)
    _text(img, "share of points", (6, y1 - 8), 0.45)
    _text(img, title, (10, 24), 0.55)
    ly = y1 + 22
    for vals, label, col in series:
        v = np.asarray(vals, np.float64)
        cv2.rectangle(img, (x1 - 330, ly - 11), (x1 - 312, ly + 2), col, -1)
        mean = f"{v.mean():.2f}" if v.size else "-"
        med = f"{np.median(v):.2f}" if v.size else "-"
        _text(img, f"{label}: {v.size} pts, mean {mean}, median {med} px", (x1 - 305, ly), 0.42)
        ly += 22
    return img


def write_png(path: Path, img: np.ndarray) -> Path:
    path = Path(path)
    if not cv2.imwrite(str(path), img):
        raise CalibrationError(f"report image {path}: OpenCV could not write it")
    return path


# --------------------------------------------------------------------------- calibration report

_BEFORE = (150, 150, 150)  # grey
_AFTER = (200, 110, 20)    # blue (BGR)


def _ppre(states, edges, occluders, K, cam, X, gate: float, m: int, holdout: bool | None):
    from evlcal.service.association import AssociationConfig, associate

    cfg = AssociationConfig(m=m, gate_px=gate)
    res, in_view = [], 0
    for s in states:
        if s.L is None or (s.pose is not None and not s.pose.ok) or (holdout is not None and s.holdout != holdout):
            continue
        a = associate(edges.positions, edges.direction, s.edge_px, K, cam.width, cam.height, s.L, X, cfg,
                      occluders_lidar0=occluders)
        res.append(np.abs(a.residual))
        in_view += a.counts.get("in_view", 0) - a.counts.get("hidden", 0)
    return (np.concatenate(res) if res else np.empty(0)), in_view


def write_calibration_report(recording, result, directory, *, n_windows: int = 3, scale: int = 2,
                             hist_gate_px: float | None = None, max_occluders: int = 200_000) -> dict:
    """Write the report PNGs of ``result`` (a :class:`evlcal.service.calibrator.CalibrationResult`
    of ``recording``) into ``directory``; returns (and writes as ``report.json``) the paths and
    per-window numbers: median distance of the drawn points to the nearest event edge pixel
    before / after, reprojection errors before / after."""
    rd = result.report_data or {}
    for key in ("states", "edges", "X_start"):
        if key not in rd:
            raise CalibrationError(f"calibration result has no report data {key!r}; cannot draw a report")
    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CalibrationError(f"report directory {d}: {exc.strerror}") from None
    cam = recording.camera
    K = cam.K
    edges = rd["edges"]
    # "before" is the user's start (--init); without it, the start of the outer loop
    X0 = np.asarray(result.document.get("init") or rd["X_start"], np.float64).reshape(4, 4)
    X1 = np.asarray(result.T_lidar_camera, np.float64)
    occ = None
    if rd.get("static") is not None:
        xyz = rd["static"].cloud.xyz
        rng = np.random.default_rng(0)
        occ = np.asarray(xyz[rng.permutation(len(xyz))[:max_occluders]], np.float64)
    status = result.status
    views = collect_views(recording, result, n_windows)
    t_first = int(recording.time_range()[0])
    out = {"directory": str(d), "status": status, "windows": [], "files": []}
    for v in views:
        u0, z0, i0 = project_visible(edges.positions, v.L, X0, K, cam.width, cam.height, occ)
        u1, z1, i1 = project_visible(edges.positions, v.L, X1, K, cam.width, cam.height, occ)
        e0, e1 = edge_distance(v, u0), edge_distance(v, u1)
        zz = np.concatenate([z0, z1])
        zmin, zmax = (float(np.percentile(zz, 2)), float(np.percentile(zz, 98))) if zz.size else (0.0, 1.0)
        zmax = max(zmax, zmin + 0.5)
        kind = "held-out window" if v.holdout else "window"
        header = (f"{kind} {v.k} at t = {(v.t_k - t_first) / 1e9:.3f} s: LiDAR edge points on the sharp event "
                  f"image (result: {status})")
        def label(name, e):
            if not e.size:
                return f"{name}: no point in view"
            return (f"{name}: {e.size} pts, {100 * np.mean(e <= 2.0):.0f}% within 2 px of an event edge, "
                    f"median {np.median(e):.1f} px")
        t0, t1 = label("start extrinsic", e0), label("calibrated", e1)
        fig = window_figure(v, [(u0, z0, t0), (u1, z1, t1)], zmin, zmax, "depth (m)", scale=scale, header=header)
        p_depth = write_png(d / f"window_{v.k:03d}_depth.png", fig)
        gmax = 6.0
        fig = window_figure(v, [(u0, e0, t0), (u1, e1, t1)], 0.0, gmax, "to edge (px)",
                            cmap=cv2.COLORMAP_TURBO, scale=scale, fmt="{:.1f}",
                            header=header.replace("LiDAR edge points", "distance of LiDAR edge points to the "
                                                                          "nearest event edge"))
        p_res = write_png(d / f"window_{v.k:03d}_edge_distance.png", fig)
        out["files"] += [p_depth.name, p_res.name]
        out["windows"].append({
            "k": v.k, "t_k": v.t_k, "holdout": v.holdout, "files": [p_depth.name, p_res.name],
            "points_before": int(len(u0)), "points_after": int(len(u1)),
            "median_edge_distance_before_px": float(np.median(e0)) if e0.size else None,
            "median_edge_distance_after_px": float(np.median(e1)) if e1.size else None,
            "within_2px_before": float(np.mean(e0 <= 2.0)) if e0.size else None,
            "within_2px_after": float(np.mean(e1 <= 2.0)) if e1.size else None,
            "u_before": u0.tolist(), "u_after": u1.tolist(), "edge_px": v.edge_px.tolist(),
        })
    # reprojection error histogram over the fitted windows (and the held-out ones)
    params = (result.document.get("diagnostics", {}) or {}).get("params", {}) or {}
    gates = params.get("gates_px") or [12.0]
    gate = float(hist_gate_px if hist_gate_px is not None else max(gates))
    m = int(params.get("association_m", 10))
    states = rd["states"]
    r0, n0 = _ppre(states, edges, occ, K, cam, X0, gate, m, None)
    r1, n1 = _ppre(states, edges, occ, K, cam, X1, gate, m, None)
    h0, _ = _ppre(states, edges, occ, K, cam, X0, gate, m, True)
    h1, _ = _ppre(states, edges, occ, K, cam, X1, gate, m, True)
    series = [(r0, "start extrinsic", _BEFORE), (r1, "calibrated", _AFTER)]
    title = f"point-to-edge reprojection error, all windows, gate {gate:g} px (matched of in view: " \
            f"{len(r0)}/{n0} before, {len(r1)}/{n1} after)"
    fig = histogram_figure(series, max_px=gate, bin_px=max(gate / 48, 0.1), title=title, size=(1000, 540))
    p_hist = write_png(d / "reprojection_histogram.png", fig)
    out["files"].append(p_hist.name)
    out["histogram"] = {
        "gate_px": gate, "file": p_hist.name,
        "before": {"matched": int(len(r0)), "in_view": int(n0), "mean_px": float(r0.mean()) if r0.size else None},
        "after": {"matched": int(len(r1)), "in_view": int(n1), "mean_px": float(r1.mean()) if r1.size else None},
        "holdout_before_mean_px": float(h0.mean()) if h0.size else None,
        "holdout_after_mean_px": float(h1.mean()) if h1.size else None,
    }
    (d / "report.json").write_text(json.dumps(out, indent=1))
    return out


# --------------------------------------------------------------------------- robustness figure

def robustness_figure(start_dev: np.ndarray, result_dev: np.ndarray, *, truth_dev: np.ndarray | None = None,
                      converged: np.ndarray | None = None, title: str = "",
                      size: tuple[int, int] = (1200, 700)) -> np.ndarray:
    """Six panels (rows: rotation deg / translation m; columns: x, y, z) of per-trial deviations
    from the centre extrinsic: ``start_dev`` (T,6) grey, ``result_dev`` (T,6) coloured
    (orange; red where ``converged`` is False); ``truth_dev`` (6,) a dashed line.  Deviations
    are ``[roll, pitch, yaw]`` in degrees and ``[x, y, z]`` in metres."""
    start_dev = np.asarray(start_dev, np.float64).reshape(-1, 6)
    result_dev = np.asarray(result_dev, np.float64).reshape(-1, 6)
    T = start_dev.shape[0]
    conv = np.ones(T, bool) if converged is None else np.asarray(converged, bool)
    W, H = size
    img = np.full((H, W, 3), _BG, np.uint8)
    names = ["roll (about LiDAR x) deg", "pitch (about LiDAR y) deg", "yaw (about LiDAR z) deg",
             "x (m)", "y (m)", "z (m)"]
    top_pad, pw, ph = 50, (W - 40) // 3, (H - 70) // 2
    for j in range(6):
        r, c = divmod(j, 3)
        bx0, by0 = 20 + c * pw, top_pad + r * ph
        x0, x1, y1, y0 = bx0 + 62, bx0 + pw - 30, by0 + 26, by0 + ph - 30  # y0 bottom
        vals = np.concatenate([start_dev[:, j], result_dev[:, j]] + ([[truth_dev[j]]] if truth_dev is not None else []))
        vals = vals[np.isfinite(vals)]
        lim = float(np.abs(vals).max()) * 1.1 if vals.size else 1.0
        lim = max(lim, 1e-3 if j >= 3 else 1e-2)
        def Y(v, lim=lim, y0=y0, y1=y1):  # noqa: E306
            return int(round(y0 - (v + lim) / (2 * lim) * (y0 - y1)))
        def Xp(i, x0=x0, x1=x1):  # noqa: E306
            return int(round(x0 + (i + 0.5) / max(T, 1) * (x1 - x0)))
        cv2.rectangle(img, (x0, y1), (x1, y0), _INK, 1)
        cv2.line(img, (x0, Y(0.0)), (x1, Y(0.0)), (205, 205, 205), 1)
        step = _nice_step(2 * lim, 4)
        for yv in np.arange(-np.floor(lim / step) * step, lim + 1e-12, step):
            y = Y(yv)
            cv2.line(img, (x0 - 4, y), (x0, y), _INK, 1)
            lab = f"{yv:.3g}" if abs(yv) > 1e-12 * lim else "0"
            (tw, _), _ = cv2.getTextSize(lab, _FONT, 0.38, 1)
            _text(img, lab, (x0 - 7 - tw, y + 4), 0.38)
        if truth_dev is not None and np.isfinite(truth_dev[j]):
            yt = Y(float(truth_dev[j]))
            for xs in range(x0, x1, 10):
                cv2.line(img, (xs, yt), (min(xs + 5, x1), yt), (60, 160, 60), 1)
        for i in range(T):
            cv2.circle(img, (Xp(i), Y(start_dev[i, j])), 4, (160, 160, 160), -1, cv2.LINE_AA)
        for i in range(T):
            if np.isfinite(result_dev[i, j]):
                col = (0, 140, 255) if conv[i] else (40, 40, 220)
                cv2.circle(img, (Xp(i), Y(result_dev[i, j])), 4, col, -1, cv2.LINE_AA)
        _text(img, names[j], (x0, y1 - 8), 0.45)
        _text(img, "trial", ((x0 + x1) // 2 - 14, y0 + 18), 0.4)
    _text(img, title, (20, 22), 0.55)
    lx = W - 520
    cv2.circle(img, (lx, 36), 5, (160, 160, 160), -1, cv2.LINE_AA)
    _text(img, "start", (lx + 10, 41), 0.45)
    cv2.circle(img, (lx + 70, 36), 5, (0, 140, 255), -1, cv2.LINE_AA)
    _text(img, "converged", (lx + 80, 41), 0.45)
    cv2.circle(img, (lx + 180, 36), 5, (40, 40, 220), -1, cv2.LINE_AA)
    _text(img, "outside tolerance / failed", (lx + 190, 41), 0.45)
    if truth_dev is not None:
        cv2.line(img, (lx + 400, 36), (lx + 420, 36), (60, 160, 60), 2)
        _text(img, "truth", (lx + 425, 41), 0.45)
    return img
