"""Event polarity and the dark-side offset: the association moves centroids towards the bright side; on a simulator recording the polarity
finds the dark side the render shows, and the estimated offset agrees with the one measured
from the ground truth alone (true-rotation event image against the rendered intensity)."""

from __future__ import annotations

import numpy as np
import pytest

from evlcal.service.association import AssociationConfig, EventIndex, associate
from evlcal.service.event_polarity import dark_signs

LAB2 = dict(scene="lab", seed=2, static_s=1.0, motion_s=1.5, lidar="avia")
SIMULATIONS = {"sim_lab2": [LAB2]}  # pre-simulated (conftest); test_accuracy_seeds shares it


def test_dark_signs():
    np.testing.assert_array_equal(dark_signs(np.array([0.8, -0.5, 0.0, 0.3]), np.array([1.0, 1.0, -1.0, 0.0])),
                                  [1.0, -1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="shape"):
        dark_signs(np.zeros(3), np.zeros(4))


def test_associate_moves_centroids_by_the_dark_offset_towards_the_bright_side():
    """A vertical edge of event pixels at u = 160.0 (normal +-x), camera turning about +y (static points
    flow towards -x: s = sign(n . flow)), positive events: the edge moves with its bright side leading,
    so its dark side lies ahead, at -x.  dark_px = -0.2 must move the centroid 0.2 px to +x (away from
    the dark side); negative events put the dark side behind, at +x, and move it to -x."""
    K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    v = np.arange(100.0, 140.0, 0.5)
    px = np.stack([np.full_like(v, 160.0), v], axis=1)
    P = np.array([[0.0, 0.0, 3.0], [0.0, 0.05, 3.0]])  # camera = LiDAR frame; project at u = 160
    cfg = AssociationConfig(m=10, gate_px=3.0)
    omega = np.array([0.0, 1.0, 0.0])
    for pol, expect_u in ((1.0, 160.2), (-1.0, 159.8)):
        idx = EventIndex(px, np.full(len(px), pol))
        a = associate(P, None, idx, K, 320, 240, np.eye(4), np.eye(4), cfg, omega=omega, dark_px=-0.2)
        assert len(a) == 2
        np.testing.assert_allclose(a.polarity, pol)
        np.testing.assert_allclose(a.c[:, 0], expect_u, atol=1e-9)
        np.testing.assert_allclose(np.abs(a.residual), 0.2, atol=1e-9)
    # without polarity in the index (or dark_px 0) nothing moves
    a0 = associate(P, None, EventIndex(px), K, 320, 240, np.eye(4), np.eye(4), cfg, omega=omega, dark_px=-0.2)
    assert a0.polarity is None
    np.testing.assert_allclose(a0.c[:, 0], 160.0, atol=1e-9)


# ------------------------------------------------------------------ simulator truth

def _render_log_intensity(sim):
    """``f(T_world_camera, uv (N,2) undistorted px) -> log(I + dark)`` of the simulator's own render."""
    import cv2

    from evlcal.clients.simulate.render import CameraRenderer
    from evlcal.clients.simulate.simulator import simulate

    tr = sim.truth
    cam = sim.recording.camera
    world = simulate(tr.scene, int(tr.seed), static_s=0.01, motion_s=0.0, lidar=tr.lidar)  # the same scene
    rend = CameraRenderer(cam, world.scene, world.textures)
    dark = float(tr.noise["events"]["dark"])
    K = cam.K

    def log_i(T_wc, uv):
        img, _ = rend.render(T_wc)
        logI = np.log(img.astype(np.float64) + dark).astype(np.float32)
        raw = cam.normalized_to_pixels((uv - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])).astype(np.float32)
        return cv2.remap(logI, raw[:, 0:1].copy(), raw[:, 1:2].copy(), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE).ravel()

    return log_i


def _measured_dark_side(sim, log_i, n_windows=10, half_window_ns=10_000_000) -> float:
    """The dark-side offset (px) from the ground truth alone: every event of a window carried to its
    centre by the TRUE rotation (tests/lag_truth.py's ridge_profiles), the ridge located along the normal of
    each projected TRUE edge, and its offset fitted as ``-lag s - dark d`` with ``s`` the true flow
    sign and ``d`` = +1 where the RENDER is darker along +n."""
    from lag_truth import ridge_profiles

    cols, peaks = [], []
    for t_k, u, n, peak, strong, flow_n in ridge_profiles(sim, n_windows, half_window_ns):
        T_wc = sim.truth.T_world_camera_at(t_k)
        dL = log_i(T_wc, u + 2.0 * n) - log_i(T_wc, u - 2.0 * n)
        use = strong & (np.abs(flow_n) > 50.0) & (np.abs(peak) < 1.8) & (np.abs(dL) > 0.2)
        cols.append(np.c_[np.sign(flow_n[use]), -np.sign(dL[use]), np.ones(int(use.sum()))])
        peaks.append(peak[use])
    A, p = np.concatenate(cols), np.concatenate(peaks)
    coef = np.zeros(3)
    for _ in range(5):
        w = 1.0 / (1.0 + ((p - A @ coef) / 0.5) ** 2)
        coef = np.linalg.solve(A.T @ (A * w[:, None]), (A * w[:, None]).T @ p)
    return float(-coef[1])


@pytest.fixture(scope="module")
def office_dark_truth(sim_office):
    """``(log_i, dark offset px)`` of the shared office recording, from the ground truth alone."""
    log_i = _render_log_intensity(sim_office)
    return log_i, _measured_dark_side(sim_office, log_i)


@pytest.mark.e2e
def test_the_calibrator_estimates_the_dark_side_offset_the_truth_shows(sim_office, office_dark_truth):
    """``estimate_dark_side`` (on by default): the whole calibration from the nominal reports an
    offset near the one measured from the truth alone (measured: -0.123 against -0.102 px), a graph
    variable from the round where X settled well determined without it (``dark_side_allowed``), and
    stays accurate (measured 0.190 deg / 0.76 cm; without the offset 0.225 / 0.87)."""
    from evlcal.service.calibrator import calibrate

    doc = calibrate(sim_office.recording).document
    dark = doc["diagnostics"]["dark_side_px"]
    assert abs(dark - office_dark_truth[1]) < 0.06, (dark, office_dark_truth[1])
    assert [r["dark_side_allowed"] for r in doc["diagnostics"]["rounds"] if "dark_side_allowed" in r] == [True]
    E = np.linalg.inv(np.asarray(sim_office.truth.T_lidar_camera)) @ np.asarray(doc["T_lidar_camera"])
    rot = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
    assert doc["status"] == "ok" and rot < 0.3 and np.linalg.norm(E[:3, 3]) < 0.012, (rot, E[:3, 3])
    off = calibrate(sim_office.recording, {"estimate_dark_side": False}).document
    assert off["diagnostics"].get("dark_side_px", 0.0) == 0.0
    assert not any("dark_side_allowed" in r for r in off["diagnostics"]["rounds"])


@pytest.mark.e2e
def test_the_dark_side_estimate_agrees_with_the_simulator_truth(sim_office, office_dark_truth):
    """At the true extrinsic and LiDAR poses, with the true (camera-seen) edges as the edge cloud: the
    edge pixels' polarity (voted by the motion stage in contrast maximisation's own warp at the solved
    omega) finds the dark side the render shows, and the graph's estimate of lag and dark offset (X and
    the LiDAR poses held at the truth, re-associated with each estimate) ends near the offset measured
    from the truth alone."""
    from evlcal.factors import CalibrationGraph, Window
    from evlcal.service.calibrator import prepare
    from evlcal.service.event_lag import offset_design

    sim = sim_office
    rec, tr = sim.recording, sim.truth
    cam, K = rec.camera, rec.camera.K
    log_i, dark_truth = office_dark_truth
    assert -0.4 < dark_truth < -0.05  # the simulator's event edges really sit on the dark side

    prep = prepare(rec)
    X = np.asarray(tr.T_lidar_camera, np.float64)
    types = np.asarray(tr.edge_types)
    sel = np.asarray(tr.edge_visible, bool) & ((types != "reflectivity") | np.asarray(tr.edge_also_albedo, bool))
    segs = np.asarray(tr.edges)[sel]
    t = np.linspace(0.0, 1.0, 6)[None, :, None]
    pts = (segs[:, :1] * (1 - t) + segs[:, 1:] * t).reshape(-1, 3)  # 6 points per 10 cm piece
    dirs = np.repeat((segs[:, 1] - segs[:, 0]) / np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1, keepdims=True), 6, 0)
    windows = []
    for mo in prep.motions[::2]:
        if mo.edges is None or len(mo.edges) < 50:
            continue
        assert mo.edges.polarity is not None and mo.edges.polarity.shape == (len(mo.edges),)
        windows.append((mo, EventIndex(mo.edges.uv, mo.edges.polarity), np.asarray(tr.T_world_lidar_at(int(mo.t_k)), np.float64)))
    assert len(windows) >= 8
    cfg = AssociationConfig(gate_px=3.0)
    lag = dark = 0.0
    for _ in range(4):
        g = CalibrationGraph(K, edge_offset=(np.array([lag, dark]), np.array([1.0, 0.5])))
        agree, total = 0, 0
        for i, (mo, idx, L) in enumerate(windows):
            a = associate(pts, dirs, idx, K, cam.width, cam.height, L, X, cfg, occluders_lidar0=prep.occluders,
                          omega=mo.omega, lag_px=lag, dark_px=dark)
            if len(a) < 10:
                continue
            A = offset_design(a, dark=True)
            d = A[:, 1]
            # the render's dark side at the projected true edge: darker along +n -> +1
            dL = log_i(tr.T_world_camera_at(int(mo.t_k)), a.u + 2.0 * a.n) - log_i(tr.T_world_camera_at(int(mo.t_k)),
                                                                               a.u - 2.0 * a.n)
            strong = (np.abs(dL) > 0.2) & (d != 0)
            agree += int(np.sum(d[strong] == -np.sign(dL[strong])))
            total += int(strong.sum())
            # the centroids before the association's shift, the offsets as variables (L_k held: no information)
            g.add_window(Window(i, int(mo.t_k), pts[a.index], a.c - (A @ [lag, dark])[:, None] * a.n, a.n, L,
                                offset_design=A))
        sol = g.solve(X, x_prior=(X, 1e12 * np.eye(6)))  # X held at the truth
        step = float(np.max(np.abs(sol.edge_offset - [lag, dark])))
        lag, dark = (float(v) for v in sol.edge_offset)
    assert total > 1000 and agree / total > 0.95, (agree, total)
    assert abs(dark - dark_truth) < 0.06, (dark, dark_truth)
    assert step < 0.02, step


@pytest.fixture(scope="module")
def sim_lab2(request):
    from conftest import _cache_dir

    from evlcal.clients.simulate.cache import cached_simulation

    return cached_simulation(_cache_dir(request), **LAB2)


@pytest.mark.e2e
def test_no_dark_side_offset_where_the_extrinsic_is_ill_determined_without_it(sim_lab2):
    """The dark-side offset is estimated only where the lag-only solution would be ``ok``, and lab
    seed 2 (1 s + 1.5 s) ends with no overconfident ``ok`` against the simulator's truth.

    Lab seed 2 is ill-determined: lag-only, X ended ``ill_conditioned`` 0.270 deg / 2.34 cm off on
    the first machine; with the offset estimated from the first settled round it reached -0.17..-0.20 px
    (the truth: -0.03..-0.05), soaking up the misfit of the wrong X, and the covariance, which did not know
    it was estimated, said ``ok`` with the error 3.7 sigma off.  Which side of the gate the lag-only
    solution falls on hangs on the last bits and on the covariance (on an AMD EPYC, with the
    window-clustered covariance, it passed the gate, the offset went to -0.20 px and the doubt rule -
    held-out PPRE above 0.41 px through every restart - made the result ``ill_conditioned``; with the
    two-way covariance it does not pass, 0.267 deg / 2.31 cm, 0.316 / 2.92 once GICP stops at 4e-5
    rad), so the gate itself is checked with an accuracy demand the lag-only solution cannot meet
    (1 sigma 2 mm), and the outcome with the default demand by its honesty."""
    import gtsam

    from evlcal.service.calibrator import calibrate

    strict = calibrate(sim_lab2.recording, {"max_std_translation_m": 0.002}).document
    rounds = strict["diagnostics"]["rounds"]
    assert [r["dark_side_allowed"] for r in rounds if "dark_side_allowed" in r] == [False]
    assert strict["diagnostics"]["dark_side_px"] == 0.0
    assert all("dark_px" not in r.get("event_lag", {}) for r in rounds), rounds
    assert strict["status"] == "ill_conditioned"

    doc = calibrate(sim_lab2.recording).document
    E = np.linalg.inv(np.asarray(sim_lab2.truth.T_lidar_camera)) @ np.asarray(doc["T_lidar_camera"])
    e = np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(E[:3, :3])), E[:3, 3]])
    sd = np.concatenate([np.radians(doc["std_rotation_deg"]), doc["std_translation_m"]])
    assert doc["status"] != "ok" or np.all(np.abs(e) < 3.0 * sd), (doc["status"], e, sd)
