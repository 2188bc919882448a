"""Ground-truth ablation of the calibration's inputs (issue 7: where does the error of X come from?).

    python benchmarks/bench_ablation.py --static 1 --motion 1.5 --runs office:0 lab:0 \
        --ablations base edges poses pixels omega lag start_lag all --json out.json

Per recording the stages that do not depend on the start (static stage, edge cloud, contrast
maximisation) run once (:func:`evlcal.service.calibrator.prepare`); then each ablation replaces ONE
input of the calibration by the simulator's truth and calibrates from the nominal (unless it says
otherwise), with the default parameters:

* ``base``: nothing replaced;
* ``edges``: the edge cloud P_e -> the true 3D edges the LiDAR sees (types depth and reflectivity,
  visible from the static-stage LiDAR and camera centres, within 3 cm of a static-cloud point: the
  LiDAR's field of view), sampled along each edge at the extracted cloud's thinning spacing, with the
  true directions;
* ``edges_cam``: the same, but only the edges the camera also sees (reflectivity edges without albedo
  dropped);
* ``poses``: the LiDAR poses L_k -> the true ones, wherever the calibrator localises (the GICP result is
  replaced; its information times 1e4, so the joint graph holds L_k at the truth);
* ``pixels``: each window's edge event pixels -> the true 3D edges the camera sees (depth, albedo and
  reflectivity-with-albedo, visible) projected at the window centre t_k with the true camera pose,
  ideal pinhole, undistorted pixels (the coordinates of the sharp image), sampled every 0.5 px, inside
  the sensor; the event lag is then fixed at 0 (these edges have none);
* ``pixels_band``: the same true edges, but as the sharp image gives them: every integer pixel cell within
  1 px of a projected true edge (a band ~3 cells wide on the cell grid, like the thresholded ridge);
* ``pixels_lag``: the true edge pixels moved back along the image flow across them by the event lag
  measured from the truth (what a constant lag does), the lag estimated as usual;
* ``omega``: each window's angular velocity -> the true one at t_k (angular acceleration from the
  truth too), the sharp image and its edge pixels recomputed from the events with it (the motion stage's
  own contrast-maximisation configuration);
* ``lag``: the event lag fixed at its value measured from the truth (tests/lag_truth.py), not estimated;
* ``start_lag``: start at the true X (no motion rotation, one start, no restarts) with the lag fixed at
  its true value: the objective's own bias;
* ``start``: start at the true X, lag estimated as usual;
* ``all``: edges (camera-seen), poses, pixels and the start all from the truth (the machinery's own bias);
* ``anchored``: not a truth replacement - every round's GICP prior on L_k centred at the window's GICP pose
  (in the calibrator it is centred at the previous round's solution, ``s.L``); ``anchored_pixels_lag``:
  that with the ``pixels_lag`` pixels;
* ``dark_side``: not a truth replacement - every correspondence's centroid moved along its normal by
  ``DARK_SIDE_PX`` x sign(mean polarity of the events at the centroid) x sign(n . flow), removing the
  shift of event edges towards the dark side of the intensity edge (fitted at the truth: -0.09 to
  -0.19 px); the polarity image of a window from its events warped with the TRUE rotation (a stand-in
  for one the contrast maximisation would vote); workers 1 (the association runs in this process);
* ``dark_side_truth``: the same with the recording's own dark-side offset, fitted at the truth
  (:func:`truth_dark_side`): the ceiling of a per-recording dark-side estimate;
* (``dark_side_est``, the dark-side offset estimated from the data, is what the calibrator itself
  does since ``estimate_dark_side``: the ``none`` ablation.)

Printed per calibration: rotation / translation error, the error over the window-clustered 1-sigma per
axis (``diagnostics.covariance.clustered_std``, tangent [rot, trans] of X, right perturbation), the
held-out PPRE, the event lag; per ablation the medians and the RMS of error / clustered std per axis.
Frames: the truth's world frame is the static-stage LiDAR frame (lidar0), so the true
``L_k = T_world_lidar(t_k)``.  Units: rad / m inside, deg / cm printed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ABLATIONS = ("base", "edges", "edges_cam", "poses", "pixels", "pixels_band", "pixels_lag", "omega", "lag", "start_lag",
             "start", "all", "anchored", "anchored_pixels_lag", "dark_side", "dark_side_truth")


def _error(X: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Error of X in its tangent space [rot (rad), trans (m)], right perturbation (the covariance's)."""
    import gtsam

    E = np.linalg.inv(truth) @ np.asarray(X)
    return np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(E[:3, :3])), E[:3, 3]])


# --------------------------------------------------------------------------- truth inputs

def _sample_segments(segs: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points every ~``step`` (m or px) along segments (M,2,D): (points (N,D), unit directions (N,D), segment (N,))."""
    a, b = segs[:, 0], segs[:, 1]
    length = np.linalg.norm(b - a, axis=1)
    n = np.maximum(np.round(length / step).astype(np.int64), 1)
    seg = np.repeat(np.arange(len(segs)), n)
    start = np.repeat(np.cumsum(n) - n, n)
    frac = (np.arange(seg.size) - start + 0.5) / n[seg]
    P = a[seg] + frac[:, None] * (b[seg] - a[seg])
    d = (b - a) / np.maximum(length, 1e-12)[:, None]
    return P, d[seg], seg


def truth_edge_cloud(truth, static_xyz: np.ndarray, spacing_m: float, camera_seen_only: bool = False):
    """The true LiDAR-visible 3D edges as an :class:`~evlcal.service.edges.EdgeCloud` (lidar0 frame, m).

    Types depth and reflectivity (``camera_seen_only``: reflectivity only where the camera sees it too),
    ``edge_visible``, sampled every ``spacing_m``, kept within 3 cm of a static-cloud point (the LiDAR's
    field of view and range); direction = the segment's, linearity 1, localisation 1 cm."""
    import small_gicp

    from evlcal.service.edges import DEPTH_EDGE, REFLECTIVITY_EDGE, EdgeCloud

    types = np.asarray(truth.edge_types)
    vis = np.asarray(truth.edge_visible, bool)
    also = np.asarray(truth.edge_also_albedo, bool)
    sel = vis & ((types == "depth") | ((types == "reflectivity") & (also | (not camera_seen_only))))
    segs = np.asarray(truth.edges)[sel]
    P, d, seg = _sample_segments(segs, spacing_m)
    etype = np.where(types[sel][seg] == "depth", DEPTH_EDGE, REFLECTIVITY_EDGE).astype(np.int8)
    xyz = np.asarray(static_xyz, np.float64)
    if xyz.shape[0] > 2_000_000:
        xyz = xyz[:: int(math.ceil(xyz.shape[0] / 2_000_000))]
    tree = small_gicp.KdTree(np.ascontiguousarray(np.c_[xyz, np.zeros(len(xyz))]))
    _, sq = tree.batch_knn_search(np.ascontiguousarray(np.c_[P, np.zeros(len(P))]), 1)
    near = np.sqrt(np.asarray(sq, np.float64).reshape(-1)) < 0.03
    n = int(near.sum())
    return EdgeCloud(P[near], etype[near], d[near], np.ones(n, np.float32), np.ones(n, np.float32),
                     np.full(n, 0.01, np.float32))


def truth_event_pixels(truth, cam, t_k: int, step_px: float = 0.5) -> np.ndarray:
    """True edges the camera sees (depth, albedo, reflectivity with albedo; visible) projected at ``t_k``
    with the true camera pose: undistorted pixels (M,2) of the ideal pinhole ``cam.K``, every
    ``step_px``, only where the raw (distorted) pixel lies on the sensor."""
    types = np.asarray(truth.edge_types)
    sel = np.asarray(truth.edge_visible, bool) & ((types != "reflectivity") | np.asarray(truth.edge_also_albedo, bool))
    segs = np.asarray(truth.edges)[sel]
    T_cw = np.linalg.inv(truth.T_world_camera_at(int(t_k)))
    a = segs[:, 0] @ T_cw[:3, :3].T + T_cw[:3, 3]
    b = segs[:, 1] @ T_cw[:3, :3].T + T_cw[:3, 3]
    front = (a[:, 2] > 0.3) & (b[:, 2] > 0.3)
    a, b = a[front], b[front]
    K = cam.K
    proj = lambda P: (K[:2, :2] @ (P[:, :2] / P[:, 2:]).T).T + K[:2, 2]  # noqa: E731
    # sample along the projected segment (a straight line in the undistorted image)
    uv, _, _ = _sample_segments(np.stack([proj(a), proj(b)], axis=1), step_px)
    xn = (uv - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    raw = cam.normalized_to_pixels(xn)
    on = (raw[:, 0] >= 0) & (raw[:, 0] <= cam.width - 1) & (raw[:, 1] >= 0) & (raw[:, 1] <= cam.height - 1)
    return uv[on]


def truth_event_pixels_lagged(truth, cam, t_k: int, lag_px: float, step_px: float = 0.5) -> np.ndarray:
    """:func:`truth_event_pixels`, each sample moved by ``lag_px`` against the image flow across its
    edge (the true camera motion over +-1 ms): a constant event lag."""
    types = np.asarray(truth.edge_types)
    sel = np.asarray(truth.edge_visible, bool) & ((types != "reflectivity") | np.asarray(truth.edge_also_albedo, bool))
    segs = np.asarray(truth.edges)[sel]
    K = cam.K

    def project(t, P):
        T = np.linalg.inv(truth.T_world_camera_at(int(t)))
        q = P @ T[:3, :3].T + T[:3, 3]
        return (K[:2, :2] @ (q[:, :2] / q[:, 2:]).T).T + K[:2, 2], q[:, 2]

    W, d3, _ = _sample_segments(segs, 0.01)  # world points every 1 cm, then thinned to ~step_px
    uv, z = project(t_k, W)
    front = z > 0.3
    W, d3, uv = W[front], d3[front], uv[front]
    tang = project(t_k, W + 0.01 * d3)[0] - uv
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    flow = (project(t_k + 1_000_000, W)[0] - project(t_k - 1_000_000, W)[0]) / 2e-3
    uv = uv - lag_px * np.sign(np.einsum("ij,ij->i", normal, flow))[:, None] * normal
    xn = (uv - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    raw = cam.normalized_to_pixels(xn)
    on = (raw[:, 0] >= 0) & (raw[:, 0] <= cam.width - 1) & (raw[:, 1] >= 0) & (raw[:, 1] <= cam.height - 1)
    uv = uv[on]
    # thin to about one sample per step_px (a grid of half steps)
    _, keep = np.unique(np.floor(uv / (0.5 * step_px)).astype(np.int64), axis=0, return_index=True)
    return uv[np.sort(keep)]


def true_lidar_pose(truth, t_k: int) -> np.ndarray:
    """``L_k = T_lidar0_lidark`` from the truth (world = lidar0)."""
    return np.asarray(truth.T_world_lidar_at(int(t_k)), np.float64)


def motions_at_true_omega(rec, motions, truth, cmax_cfg):
    """Each window's :class:`WindowMotion` with the true omega (and acceleration) at t_k, its sharp
    image's edge pixels recomputed from the events (the same configuration as the motion stage)."""
    from evlcal.service.cmax import ContrastMaximizer

    cm = ContrastMaximizer(rec.camera, cmax_cfg)
    out = []
    for mo in motions:
        ev = rec.events(int(mo.t0), int(mo.t1))
        w = np.asarray(truth.omega_at(int(mo.t_k)), np.float64)
        acc = None
        if mo.accel is not None:
            acc = (np.asarray(truth.omega_at(int(mo.t_k) + 1_000_000)) - np.asarray(truth.omega_at(int(mo.t_k) - 1_000_000))) / 2e-3
        n_in = len(cm.usable(ev))
        stride = max(1, math.ceil(n_in / cmax_cfg.image_max_events)) if cmax_cfg.image_max_events else 1
        sharp = cm.objective(ev, int(mo.t_k), stride=stride, accel=acc).image(w)
        out.append(replace(mo, omega=w, accel=acc, edges=cm.edge_pixels(sharp)))
    return out


@contextlib.contextmanager
def true_poses_patch(truth, pin: float = 1e4):
    """While active, every localisation of the calibrator (``calibrator._localise``) ends with the true
    L_k (its information times ``pin``, ok)."""
    import evlcal.service.calibrator as C

    orig = C._localise

    def patched(rec, smap, states, *a, **kw):
        orig(rec, smap, states, *a, **kw)
        for s in states:
            L = true_lidar_pose(truth, s.t_k)
            s.pose = replace(s.pose, T_lidar0_lidark=L.copy(), information=np.asarray(s.pose.information) * pin, ok=True)
            s.L = L.copy()

    C._localise = patched
    try:
        yield
    finally:
        C._localise = orig


DARK_SIDE_PX = -0.12
"""The ``dark_side`` ablation's offset (px): ``n.(u - c)`` at the truth fitted -0.08 to -0.19 px times p s."""


def polarity_images(rec, truth, motions, margin: int = 20):
    """Per window index: (count image, polarity-sum image), blurred (sigma 1 px), canvas of undistorted
    pixels offset by ``margin``; the events warped to t_k with the true camera rotation (per 0.2 ms)."""
    import cv2

    cam = rec.camera
    K = cam.K
    Wc, Hc = cam.width + 2 * margin, cam.height + 2 * margin
    out = {}
    for i, mo in enumerate(motions):
        ev = rec.events(int(mo.t0), int(mo.t1))
        b = np.concatenate([cam.event_normalized(ev.x, ev.y), np.ones((len(ev), 1))], axis=1)
        T_wc = truth.T_world_camera_at(int(mo.t_k))
        bins, inv = np.unique(ev.t // 200_000, return_inverse=True)
        R = np.stack([truth.T_world_camera_at(int(q) * 200_000 + 100_000)[:3, :3] for q in bins])
        Xk = np.einsum("nij,nj->ni", np.einsum("ji,njk->nik", T_wc[:3, :3], R)[inv], b)
        uk = (K[:2, :2] @ (Xk[:, :2] / Xk[:, 2:]).T).T + K[:2, 2] + margin
        x0, y0 = np.floor(uk[:, 0]).astype(int), np.floor(uk[:, 1]).astype(int)
        ax, ay = uk[:, 0] - x0, uk[:, 1] - y0
        ok = (x0 >= 0) & (x0 < Wc - 1) & (y0 >= 0) & (y0 < Hc - 1)
        img, imp = np.zeros(Hc * Wc), np.zeros(Hc * Wc)
        pw = ev.p.astype(np.float64)
        for dx, dy, w in ((0, 0, (1 - ax) * (1 - ay)), (1, 0, ax * (1 - ay)), (0, 1, (1 - ax) * ay), (1, 1, ax * ay)):
            idx = ((y0 + dy) * Wc + x0 + dx)[ok]
            img += np.bincount(idx, weights=w[ok], minlength=Hc * Wc)
            imp += np.bincount(idx, weights=(w * pw)[ok], minlength=Hc * Wc)
        out[i] = tuple(cv2.GaussianBlur(a.reshape(Hc, Wc).astype(np.float32), (7, 7), 1.0) for a in (img, imp))
    return out, margin


def truth_dark_side(sim, prepared, lag_px: float, pol=None, margin: int = 20) -> dict:
    """The recording's dark-side offset (px) fitted at the truth: true X, true L_k, the camera-seen true
    edge cloud, the CMax edge pixels (centroids moved by the true ``lag_px``), association gate 3 px;
    ``r = n.(u - c)`` fitted (Cauchy 1 px, IRLS) as ``a s + shift . n + dark (sign(p) s)``, ``s`` the flow
    sign, ``p`` the mean polarity at ``c`` (:func:`polarity_images`).  ``dark`` < 0: the event edges sit
    towards the dark side (``sign(p) s n`` points to the dark side).  Returns the coefficients and rows."""
    import cv2

    from evlcal.service.association import AssociationConfig, EventIndex, associate, camera_points, image_flow

    truth, rec = sim.truth, sim.recording
    cam, K = rec.camera, rec.camera.K
    X = np.asarray(truth.T_lidar_camera, np.float64)
    spacing = float(prepared.static.result.params.get("spacing_m", 0.02))
    cloud = truth_edge_cloud(truth, prepared.static.cloud.xyz, spacing, camera_seen_only=True)
    if pol is None:
        pol, margin = polarity_images(rec, truth, prepared.motions)
    cols, rr = [], []
    for i, mo in enumerate(prepared.motions):
        if mo.edges is None or len(mo.edges) < 10 or i not in pol:
            continue
        L = true_lidar_pose(truth, mo.t_k)
        a = associate(cloud.positions, cloud.direction, EventIndex(mo.edges.uv), K, cam.width, cam.height, L, X,
                      AssociationConfig(gate_px=3.0), occluders_lidar0=prepared.occluders, omega=mo.omega, lag_px=lag_px)
        if len(a) < 10:
            continue
        s = np.sign(np.einsum("ij,ij->i", a.n, image_flow(camera_points(cloud.positions[a.index], L, X),
                                                          truth.omega_at(int(mo.t_k)), K)))
        img, imp = pol[i]
        q = (a.c + margin).astype(np.float32)
        cnt = cv2.remap(img, q[:, 0:1].copy(), q[:, 1:2].copy(), cv2.INTER_LINEAR).ravel()
        p = cv2.remap(imp, q[:, 0:1].copy(), q[:, 1:2].copy(), cv2.INTER_LINEAR).ravel() / np.maximum(cnt, 1e-6)
        cols.append(np.c_[s, a.n, np.sign(p) * s])
        rr.append(a.residual)
    A, r = np.concatenate(cols), np.concatenate(rr)
    coef = np.zeros(A.shape[1])
    for _ in range(5):
        w = 1.0 / (1.0 + (r - A @ coef) ** 2)
        coef = np.linalg.solve(A.T @ (A * w[:, None]), (A * w[:, None]).T @ r)
    return {"dark_px": float(coef[3]), "lag_misfit_px": float(coef[0]), "shift_px": coef[1:3].tolist(), "rows": int(r.size)}


@contextlib.contextmanager
def dark_side_patch(pol, margin: int, delta_px: float):
    """While active, the calibrator's associations have their centroids moved by ``delta_px`` x
    sign(polarity at c) x sign(n . flow) along n (and their residuals recomputed)."""
    import cv2

    import evlcal.service.calibrator as C
    from evlcal.service.association import camera_points, image_flow

    orig = C.associate_windows

    def patched(states, edges, occluders, K, cam, X, gate, m, use_holdout, lag_px=0.0):
        out = orig(states, edges, occluders, K, cam, X, gate, m, use_holdout, lag_px=lag_px)
        by_k = {s.k: s for s in states}
        for k, a in out.items():
            if len(a) == 0 or k not in pol:
                continue
            s_ = by_k[k]
            img, imp = pol[k]
            q = (a.c + margin).astype(np.float32)
            cnt = cv2.remap(img, q[:, 0:1].copy(), q[:, 1:2].copy(), cv2.INTER_LINEAR).ravel()
            p = cv2.remap(imp, q[:, 0:1].copy(), q[:, 1:2].copy(), cv2.INTER_LINEAR).ravel() / np.maximum(cnt, 1e-6)
            pc = camera_points(edges.positions[a.index], s_.L, X)
            sg = np.sign(np.einsum("ij,ij->i", a.n, image_flow(pc, s_.motion.omega, K)))
            a.c = a.c + (delta_px * np.sign(p) * sg)[:, None] * a.n
            a.residual = np.einsum("ij,ij->i", a.n, a.u - a.c)
        return out

    C.associate_windows = patched
    try:
        yield
    finally:
        C.associate_windows = orig


@contextlib.contextmanager
def anchored_prior_patch():
    """While active, ``calibrator._solve_round`` builds each window's GICP prior (and initial value) at
    the window's GICP pose ``s.pose.T_lidar0_lidark`` instead of ``s.L`` (the previous round's solution);
    ``s.L`` is restored afterwards (the outer loop then overwrites it with the new solution)."""
    import evlcal.service.calibrator as C

    orig = C._solve_round

    def patched(states, assoc, K, X, cfg, staged, **kw):
        saved = [s.L for s in states]
        for s in states:
            if s.pose is not None and s.pose.ok and s.L is not None:
                s.L = np.asarray(s.pose.T_lidar0_lidark, np.float64).copy()
        try:
            return orig(states, assoc, K, X, cfg, staged, **kw)
        finally:
            for s, L in zip(states, saved):
                s.L = L

    C._solve_round = patched
    try:
        yield
    finally:
        C._solve_round = orig


# --------------------------------------------------------------------------- driver

def _cmax_config(cfg):
    from evlcal.service.cmax import CmaxConfig

    fit = int(min(cfg.cmax_max_events, cfg.cmax_fit_events))
    return CmaxConfig(max_events=fit, image_max_events=int(cfg.cmax_max_events), direct_newton=False, hessian_stride=2)


def run_one(sim, prepared, ablation: str, base_params: dict, lag_true: float | None) -> dict:
    from evlcal.service.calibrator import CalibrateParams, calibrate

    truth = sim.truth
    rec = sim.recording
    X_true = np.asarray(truth.T_lidar_camera, np.float64)
    params = dict(base_params)
    prep = prepared
    patch = contextlib.nullcontext()
    spacing = float(prepared.static.result.params.get("spacing_m", 0.02))
    true_start = dict(init=X_true.tolist(), motion_rotation=False, motion_translation=False, starts=1, doubt_restarts=0)
    if ablation in ("edges", "edges_cam", "all"):
        prep = replace(prep, edges=truth_edge_cloud(truth, prepared.static.cloud.xyz, spacing,
                                                    camera_seen_only=ablation != "edges"))
    if ablation in ("poses", "all"):
        patch = true_poses_patch(truth)
    if ablation in ("anchored", "anchored_pixels_lag"):
        patch = anchored_prior_patch()
    dark_fit = None
    if ablation in ("dark_side", "dark_side_truth"):
        pol, margin = polarity_images(rec, truth, prep.motions)
        delta = DARK_SIDE_PX
        if ablation == "dark_side_truth":
            dark_fit = truth_dark_side(sim, prep, float(lag_true), pol, margin)
            delta = dark_fit["dark_px"]
        patch = dark_side_patch(pol, margin, delta)
        params.update(workers=1)
    if ablation in ("pixels", "pixels_band", "pixels_lag", "anchored_pixels_lag", "all"):
        from evlcal.service.cmax import EdgePixels

        mos = []
        for mo in prep.motions:
            if ablation in ("pixels_lag", "anchored_pixels_lag"):
                uv = truth_event_pixels_lagged(truth, rec.camera, int(mo.t_k), float(lag_true))
            else:
                uv = truth_event_pixels(truth, rec.camera, int(mo.t_k))
            if ablation == "pixels_band":
                cells = np.unique(np.rint(uv[:, None, :] + np.array([[dx, dy] for dx in (-1, 0, 1) for dy in (-1, 0, 1)])[None])
                                  .reshape(-1, 2), axis=0)
                # keep the cells within 1 px of a sample (the 3x3 neighbourhood is a square)
                from evlcal.service.association import EventIndex

                _, dist = EventIndex(uv).knn(cells, 1)
                uv = cells[dist[:, 0] <= 1.0]
            mos.append(replace(mo, edges=EdgePixels(uv, np.ones(len(uv), np.float32))))
        prep = replace(prep, motions=mos)
        if ablation not in ("pixels_lag", "anchored_pixels_lag"):
            params.update(event_lag_px=0.0, estimate_event_lag=False)
    if ablation == "omega":
        prep = replace(prep, motions=motions_at_true_omega(rec, prep.motions, truth,
                                                           _cmax_config(CalibrateParams.from_dict(params))))
    if ablation in ("lag", "start_lag"):
        params.update(event_lag_px=float(lag_true), estimate_event_lag=False)
    if ablation in ("start_lag", "start", "all"):
        params.update(true_start)
    c0 = time.process_time()
    with patch:
        doc = calibrate(rec, params, prepared=prep).document
    cpu = time.process_time() - c0
    # the refinement's own end, even when the held-out check returned the start instead (from the true X
    # the start cannot be beaten: the question is where the refinement goes)
    best = min(doc["diagnostics"]["starts"], key=lambda c: np.inf if c["holdout_cost"] is None else c["holdout_cost"])
    e = _error(best["T_lidar_camera"], X_true)
    cl = np.asarray(doc["diagnostics"]["covariance"]["clustered_std"], np.float64)
    return {"ablation": ablation, "rot_deg": float(np.degrees(np.linalg.norm(e[:3]))), "trans_m": float(np.linalg.norm(e[3:])),
            "error_tangent": e.tolist(), "clustered_std": cl.tolist(),
            "marginal_std": doc["diagnostics"]["covariance"]["marginal_std"], "z_clustered": (e / cl).tolist(),
            "nees": float(e @ np.linalg.solve(np.asarray(doc["covariance"]), e)), "status": doc["status"], "holdout_ppre_px": doc["ppre_holdout_px"], "ppre_px": doc["ppre_px"],
            "event_lag_px": doc["diagnostics"].get("event_lag_px"), "edge_points": doc["edge_points"],
            "windows_used": doc["windows_used"], "cpu_s": cpu, "dark_fit": dark_fit,
            "dark_side_px": doc["diagnostics"].get("dark_side_px"),
            "rounds": len(doc["diagnostics"].get("rounds", []))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", default=["office:0", "office:1", "office:2", "office:3",
                                                  "lab:0", "lab:1", "lab:2", "lab:3"], help="scene:seed ...")
    ap.add_argument("--static", type=float, default=1.0, help="static stage, s")
    ap.add_argument("--motion", type=float, default=1.5, help="motion stage, s")
    ap.add_argument("--ablations", nargs="+", default=list(ABLATIONS), choices=ABLATIONS)
    ap.add_argument("--params", default="{}", help="CalibrateParams as JSON (every ablation)")
    ap.add_argument("--cache", default=None, help="simulation cache directory (default: the tests' for 1 s + 1.5 s, "
                                                  "else the benchmarks' /tmp/evlcal-bench-sim)")
    ap.add_argument("--json", help="append the rows here (JSON lines)")
    args = ap.parse_args()

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    from lag_truth import measured_event_lag

    from evlcal.clients.simulate.cache import cached_simulation
    from evlcal.service.calibrator import prepare

    cache = args.cache
    if cache is None:
        short = (args.static, args.motion) == (1.0, 1.5)
        cache = str(Path(__file__).resolve().parent.parent / ".pytest_cache/d/evlcal-sim") if short \
            else "/tmp/evlcal-bench-sim"
    base_params = json.loads(args.params)
    print(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {os.cpu_count()} cores; load "
          f"{os.getloadavg()[0]:.1f}; {args.static:g} s static + {args.motion:g} s motion, Avia; params {args.params}")
    print("| run | ablation | rot deg | trans cm | err/clustered rot x y z | trans x y z | status | held-out PPRE | lag px | CPU s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for run in args.runs:
        scene, seed = run.split(":")
        sim = cached_simulation(cache, scene=scene, seed=int(seed), static_s=args.static, motion_s=args.motion,
                                lidar="avia")
        prepared = prepare(sim.recording, base_params)
        lag_true = measured_event_lag(sim) if {"lag", "start_lag", "pixels_lag", "anchored_pixels_lag", "dark_side_truth"} \
            & set(args.ablations) \
            else None
        for ab in args.ablations:
            try:
                row = run_one(sim, prepared, ab, base_params, lag_true)
            except Exception as exc:  # noqa: BLE001 - report the ablation that failed and go on
                print(f"| {run} | {ab} | failed: {type(exc).__name__}: {exc} |", flush=True)
                continue
            row.update(run=run, lag_true_px=lag_true)
            rows.append(row)
            z = np.abs(row["z_clustered"])
            hp, lag = row["holdout_ppre_px"], row["event_lag_px"]
            print(f"| {run} | {ab} | {row['rot_deg']:.3f} | {100 * row['trans_m']:.2f} | "
                  f"{z[0]:.1f} {z[1]:.1f} {z[2]:.1f} | {z[3]:.1f} {z[4]:.1f} {z[5]:.1f} | {row['status']} | "
                  f"{'-' if hp is None else f'{hp:.3f}'} | {'-' if lag is None else f'{lag:.2f}'} | {row['cpu_s']:.1f} |",
                  flush=True)
            if row.get("dark_fit"):
                print(f"|   | (dark-side offset fitted at the truth: {row['dark_fit']['dark_px']:+.3f} px, "
                      f"{row['dark_fit']['rows']} rows) |", flush=True)
            if row.get("dark_side_px"):
                print(f"|   | (dark-side offset estimated: {row['dark_side_px']:+.3f} px) |", flush=True)
            if args.json:
                with open(args.json, "a") as f:
                    f.write(json.dumps(row) + "\n")
    summarise(rows)


def summarise(rows: list[dict]) -> None:
    """Per ablation: median rotation / translation error and the RMS of error / clustered std per axis."""
    print("| ablation | runs | median rot deg | median trans cm | RMS err/clustered rot x y z | trans x y z | all |")
    print("|---|---|---|---|---|---|---|")
    for ab in ABLATIONS:
        sel = [r for r in rows if r["ablation"] == ab]
        if not sel:
            continue
        z = np.array([r["z_clustered"] for r in sel])
        rms = np.sqrt(np.mean(z ** 2, axis=0))
        print(f"| {ab} | {len(sel)} | {np.median([r['rot_deg'] for r in sel]):.3f} | "
              f"{100 * np.median([r['trans_m'] for r in sel]):.2f} | {rms[0]:.1f} {rms[1]:.1f} {rms[2]:.1f} | "
              f"{rms[3]:.1f} {rms[4]:.1f} {rms[5]:.1f} | {np.sqrt(np.mean(z ** 2)):.1f} |")


if __name__ == "__main__":
    main()
