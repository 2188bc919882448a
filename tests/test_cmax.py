"""Contrast maximisation and event windows against ground truth (synthetic rotations with a
known angular velocity, generated independently of the warp under test)."""

from __future__ import annotations

import json

import gtsam
import numpy as np
import pytest

from cmax_synth import SyntheticRotation, davis_camera
from conftest import OFFICE
from evlcal.clients.cli import main
from evlcal.service.cmax import (CmaxConfig, ContrastMaximizer, WindowObjective, estimate_motion,
                                 rotation_coefficients, warp_normalized)
from evlcal.service.errors import MotionError
from evlcal.service.event_window import hot_pixels, motion_interval, plan_windows, window_events
from evlcal.service.io import write_native
from evlcal.service.recording import EventArray, MemoryRecording

MS = 1_000_000
T_K = 1_000_000_000


@pytest.fixture(scope="module")
def cam():
    return davis_camera()


def _window(cam, omega, n=30_000, dt=20 * MS, seed=0, accel=0.0):
    sim = SyntheticRotation(cam, omega, accel=accel, t_ref=T_K, seed=seed)
    return sim, sim.events(T_K - dt // 2, T_K + dt // 2, n)


def _rel_err(w, truth, floor=1.0):
    return float(np.linalg.norm(np.asarray(w) - truth) / max(np.linalg.norm(truth), floor))


# ---- the warp --------------------------------------------------------------------------------

@pytest.mark.parametrize("scale", [0.05, 0.4, 3.0])   # series branch, series near its limit, closed form
def test_warp_is_the_rotation_exp(scale):
    rng = np.random.default_rng(1)
    xn = rng.uniform(-0.6, 0.6, (500, 2))
    tau = rng.uniform(-0.2, 0.2, 500)
    w = np.array([1.3, -0.7, 2.1]) * scale
    got = warp_normalized(xn, tau, w)
    b = np.concatenate([xn, np.ones((500, 1))], axis=1)
    ref = np.array([gtsam.Rot3.Expmap(w * t).matrix() @ v for t, v in zip(tau, b)])
    np.testing.assert_allclose(got, ref[:, :2] / ref[:, 2:], atol=1e-12)


def test_rotation_coefficients_match_closed_forms():
    t = np.array([1e-3, 0.05, 0.2, 0.49, 0.51, 1.0, 2.5])
    s = t * t
    for dtype, tol in ((np.float64, 1e-13), (np.float32, 2e-6)):
        for i in range(len(t)):
            a, b, c = rotation_coefficients(s[i:i + 1].astype(dtype), dtype)
            th = t[i]
            np.testing.assert_allclose(a, np.sin(th) / th, rtol=tol)
            np.testing.assert_allclose(b, 2 * np.sin(th / 2) ** 2 / th ** 2, rtol=tol)
            np.testing.assert_allclose(c, (th - np.sin(th)) / th ** 3, rtol=max(tol, 1e-8))  # reference cancels


def test_sign_convention_against_a_known_rotation(cam):
    """Camera with R_wc(t) = Exp(omega (t - t_k)): the warp of an event to t_k must land on
    the static point's projection at t_k, and the estimate must be +omega (not -omega)."""
    omega = np.array([0.8, -1.5, 0.6])
    rng = np.random.default_rng(3)
    Xw = np.concatenate([rng.uniform(-1, 1, (200, 2)), np.full((200, 1), 3.0)], axis=1)
    tau = rng.uniform(-0.01, 0.01, 200)
    R = [gtsam.Rot3.Expmap(omega * t).matrix() for t in tau]            # R_wc(t_i), R_wc(t_k) = I
    Xc_i = np.array([Ri.T @ X for Ri, X in zip(R, Xw)])
    warped = warp_normalized(Xc_i[:, :2] / Xc_i[:, 2:], tau, omega)
    np.testing.assert_allclose(warped, Xw[:, :2] / Xw[:, 2:], atol=1e-12)

    sim, ev = _window(cam, omega, seed=3)
    res = ContrastMaximizer(cam).solve(ev, T_K)
    assert res.converged, res.message
    assert _rel_err(res.omega, omega) < 0.02
    obj = ContrastMaximizer(cam).objective(ev, T_K)
    assert obj.value(omega) > 1.5 * obj.value(-omega)


# ---- the gradient ----------------------------------------------------------------------------

@pytest.mark.parametrize("polarity", [False, True])
def test_analytic_gradient_matches_finite_differences(cam, polarity):
    sim, ev = _window(cam, (1.2, -0.9, 0.7), n=6000, seed=4)
    solver = ContrastMaximizer(cam, CmaxConfig(polarity=polarity))
    obj = solver.objective(ev, T_K, dtype=np.float64)
    rng = np.random.default_rng(5)
    for w in (np.array([1.0, -0.6, 0.9]), rng.normal(0, 2, 3), np.array([14.0, -9.0, 30.0])):
        f, g = obj.value_and_grad(w)
        assert f == pytest.approx(obj.value(w), rel=1e-12)
        h = 1e-6                   # small enough that (almost) no event crosses a pixel cell
        fd = np.array([(obj.value(w + h * e) - obj.value(w - h * e)) / (2 * h) for e in np.eye(3)])
        assert np.linalg.norm(g - fd) <= 1e-4 * np.linalg.norm(fd), (g, fd)
    # the float32 fast path computes the same gradient up to single precision
    obj32 = solver.objective(ev, T_K)
    w = np.array([1.0, -0.6, 0.9])
    g64 = obj.value_and_grad(w)[1]
    assert np.linalg.norm(obj32.value_and_grad(w)[1] - g64) <= 2e-3 * np.linalg.norm(g64)


def test_gradient_at_pyramid_level_matches_finite_differences(cam):
    sim, ev = _window(cam, (0.5, 1.5, -0.4), n=5000, seed=6)
    solver = ContrastMaximizer(cam)
    xn, yn, tau, wt = solver.prepare(ev, T_K, dtype=np.float64)
    obj = WindowObjective(cam, solver.canvas, xn, yn, tau, wt, scale=4, sigma_px=1.0, dtype=np.float64)
    w = np.array([0.3, 1.0, 0.2])
    g = obj.value_and_grad(w)[1]
    h = 1e-6                       # small enough that (almost) no event crosses a pixel cell
    fd = np.array([(obj.value(w + h * e) - obj.value(w - h * e)) / (2 * h) for e in np.eye(3)])
    assert np.linalg.norm(g - fd) <= 1e-4 * np.linalg.norm(fd)


# ---- one window ------------------------------------------------------------------------------

@pytest.mark.parametrize("omega", [(0.5, -1.2, 0.3), (2.5, 1.5, -1.0), (-0.1, 0.05, 1.8), (4.0, -3.0, 0.5)])
def test_cold_start_recovers_omega(cam, omega):
    sim, ev = _window(cam, omega, seed=7)
    res = ContrastMaximizer(cam).solve(ev, T_K)
    assert res.converged, res.message
    assert _rel_err(res.omega, np.array(omega)) < 0.02
    assert res.n_events == len(ev)
    assert np.all(np.linalg.eigvalsh(res.curvature) < 0)


def test_warm_start_converges_to_the_same_answer(cam):
    omega = np.array([1.5, -0.5, 0.8])
    sim, ev = _window(cam, omega, seed=8)
    solver = ContrastMaximizer(cam)
    cold = solver.solve(ev, T_K)
    warm = solver.solve(ev, T_K, omega + np.array([0.3, -0.2, 0.25]))
    assert warm.converged and cold.converged
    assert _rel_err(warm.omega, omega) < 0.02
    assert np.linalg.norm(warm.omega - cold.omega) < 0.02
    assert warm.evaluations < cold.evaluations


@pytest.mark.parametrize("hessian_stride", [1, 2])
def test_curvature_matches_second_differences_of_the_objective(cam, hessian_stride):
    """The reported curvature against second differences of the objective on ALL events - also
    when it is taken on every 2nd event and scaled (CmaxConfig.hessian_stride; the calibrator uses 4)."""
    omega = np.array([1.0, 0.7, -0.5])
    sim, ev = _window(cam, omega, seed=9)
    solver = ContrastMaximizer(cam, CmaxConfig(hessian_stride=hessian_stride, hessian_min_events=10_000))
    res = solver.solve(ev, T_K)
    assert res.converged, res.message
    assert _rel_err(res.omega, omega) < 0.02
    obj = solver.objective(ev, T_K, dtype=np.float64)
    h = solver.config.hessian_step_px * solver._unit(obj)
    w = res.omega
    H = np.empty((3, 3))
    E = np.eye(3) * h
    for i in range(3):
        for j in range(3):
            H[i, j] = (obj.value(w + E[i] + E[j]) - obj.value(w + E[i] - E[j])
                       - obj.value(w - E[i] + E[j]) + obj.value(w - E[i] - E[j])) / (4 * h * h)
    assert np.linalg.norm(res.curvature - H) < 0.25 * np.linalg.norm(H)


def test_sharp_image_and_edge_pixels_lie_on_the_true_edges(cam):
    omega = np.array([1.8, -1.0, 0.4])
    sim, ev = _window(cam, omega, n=40_000, seed=10)
    solver = ContrastMaximizer(cam)
    res = solver.solve(ev, T_K, with_images=True, with_edges=True)
    assert res.sharp_image.shape == (solver.canvas.height, solver.canvas.width)
    # sharper than the unwarped image
    assert np.var(res.sharp_image) > 1.5 * np.var(res.blurred_image)
    dist = _distance_to(sim.edge_pixels_at(T_K), solver.canvas)
    edges = res.edges.uv
    assert len(res.edges) > 300
    d = dist(edges)                      # distance of each edge pixel to the true edges at t_k
    assert np.median(d) < 0.8
    assert np.mean(d < 2.0) > 0.9
    # edge pixels of the unwarped image lie farther from the edges at t_k
    assert np.median(dist(solver.edge_pixels(res.blurred_image).uv)) > np.median(d)


def test_edge_pixels_carry_the_mean_polarity_of_their_events(cam):
    """``polarity_events``: the solve votes the events' polarity in the sharp image's own warp.  Events
    are given polarity by construction: +1 left of the sensor's middle column, right of it -1 with
    probability 0.8 (mean -0.6).  Edge pixels well inside either half (judged at their raw pixel) carry
    that mean; the stand-alone event_polarity.edge_polarity reads the same from the same events."""
    from dataclasses import replace

    from evlcal.service.event_polarity import edge_polarity

    omega = np.array([1.8, -1.0, 0.4])
    sim, ev = _window(cam, omega, n=40_000, seed=10)
    rng = np.random.default_rng(3)
    right = ev.x >= cam.width // 2
    p = np.where(right & (rng.uniform(size=len(ev)) < 0.8), -1, 1).astype(ev.p.dtype)
    ev = EventArray(ev.x, ev.y, ev.t, p)
    cfg = CmaxConfig(polarity_events=25_000)  # 40 k events: every 2nd votes the polarity
    res = ContrastMaximizer(cam, cfg).solve(ev, T_K, with_edges=True)
    assert res.converged and len(res.edges) > 300
    pol = res.edges.polarity
    assert pol.shape == (len(res.edges),) and np.all(np.abs(pol) <= 1.0)
    K = cam.K
    raw_x = cam.normalized_to_pixels((res.edges.uv - K[:2, 2]) / [K[0, 0], K[1, 1]])[:, 0]
    left, far_right = raw_x < cam.width / 2 - 15, raw_x > cam.width / 2 + 15
    assert left.sum() > 50 and far_right.sum() > 50
    assert np.mean(pol[left]) > 0.97, np.mean(pol[left])
    assert abs(np.median(pol[far_right]) + 0.6) < 0.1, np.median(pol[far_right])
    alone = edge_polarity(cam, replace(cfg, polarity_events=0), ev, T_K, res.omega, res.edges.uv)
    assert np.mean(alone[left]) > 0.97 and abs(np.median(alone[far_right]) + 0.6) < 0.1
    # without polarity_events the edges carry none, and omega and the edges are the same
    plain = ContrastMaximizer(cam, CmaxConfig()).solve(ev, T_K, with_edges=True)
    assert plain.edges.polarity is None
    np.testing.assert_array_equal(plain.omega, res.omega)
    np.testing.assert_array_equal(plain.edges.uv, res.edges.uv)


def test_one_blas_thread_in_the_calibration_gives_the_same_window(cam):
    """parallel.single_threaded_blas: numpy's BLAS on one thread inside (restored after), the helper
    processes on one from their start; a window's solve does not change with it."""
    from evlcal.service import parallel

    if not parallel.blas_threads():
        pytest.fail("no OpenBLAS library found in this process (numpy's should be)")
    before = parallel.blas_threads()
    sim, ev = _window(cam, (1.0, 0.5, -0.3), n=30_000, seed=4)
    a = ContrastMaximizer(cam).solve(ev, T_K, (1.1, 0.4, -0.3))
    with parallel.single_threaded_blas():
        assert set(parallel.blas_threads()) == {1}
        with parallel.single_threaded_blas():
            assert set(parallel.blas_threads()) == {1}
        assert set(parallel.blas_threads()) == {1}
        b = ContrastMaximizer(cam).solve(ev, T_K, (1.1, 0.4, -0.3))
    assert parallel.blas_threads() == before
    np.testing.assert_array_equal(a.omega, b.omega)
    assert a.converged and _rel_err(a.omega, sim.omega_at(T_K)) < 0.02
    exs = parallel.helpers(1)
    if exs:
        # also the OpenBLAS that OpenCV's wheel bundles, loaded by a task after the helper started
        exs[0].submit(exec, "import cv2").result()
        assert set(exs[0].submit(parallel.blas_threads).result()) == {1}


def _distance_to(points: np.ndarray, canvas, up: int = 4):
    """Distance (undistorted px) from query pixels to the nearest of ``points``, via a
    distance transform on a ``up``-times finer grid of the canvas."""
    import cv2

    grid = np.full((canvas.height * up, canvas.width * up), 255, np.uint8)
    ij = np.rint((points - [canvas.u0, canvas.v0]) * up).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < grid.shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < grid.shape[0])
    grid[ij[ok, 1], ij[ok, 0]] = 0
    dt = cv2.distanceTransform(grid, cv2.DIST_L2, 5) / up

    def query(uv):
        q = np.clip(np.rint((uv - [canvas.u0, canvas.v0]) * up).astype(int), 0,
                    [grid.shape[1] - 1, grid.shape[0] - 1])
        return dt[q[:, 1], q[:, 0]]
    return query


def test_too_few_events_is_flagged_not_raised(cam):
    sim, ev = _window(cam, (1, 0, 0), n=100, seed=11)
    res = ContrastMaximizer(cam).solve(ev, T_K)
    assert not res.converged and "too few events" in res.message
    assert np.all(np.isnan(res.omega))


def test_bad_config_and_missing_camera_raise_motion_error():
    with pytest.raises(MotionError, match="sigma_px"):
        CmaxConfig(sigma_px=0)
    with pytest.raises(MotionError, match="camera"):
        ContrastMaximizer(None)


# ---- windows -------------------------------------------------------------------------------

def _recording(cam, rate, omega=(1.0, -2.0, 0.5), accel=3.0, seed=12, t1=1_400_000_000):
    sim = SyntheticRotation(cam, omega, accel=accel, t_ref=T_K, seed=seed)
    return sim, sim.recording(600_000_000, t1, rate=rate, static_until=T_K)


def test_motion_interval_found_from_the_event_rate(cam):
    sim, rec = _recording(cam, 1.5e6)
    t0, t1 = motion_interval(rec)
    assert abs(t0 - T_K) <= 10 * MS
    assert abs(t1 - 1_400_000_000) <= 10 * MS


def test_window_policies(cam):
    sim, rec = _recording(cam, 1.5e6)
    plan = plan_windows(rec, T_K, 1_400_000_000, target_count=30_000)      # auto -> count (20 ms)
    assert plan.mode == "count" and plan.count == 30_000
    counts = [len(window_events(rec, w)) for w in plan]
    assert np.all(np.abs(np.array(counts) - 30_000) < 1500)
    assert np.all(np.diff([w.t_k for w in plan]) == 50 * MS)
    assert all(w.t0 < w.t_k < w.t1 for w in plan)
    dur = plan_windows(rec, T_K, 1_400_000_000, mode="duration", duration_ns=10 * MS, spacing_ns=20 * MS)
    assert all(w.duration_ns == 10 * MS for w in dur)
    assert len(dur) == 20
    sparse = SyntheticRotation(cam, (1, 0, 0), t_ref=T_K, seed=2).recording(T_K, 1_300_000_000, rate=2e5)
    sp = plan_windows(sparse, T_K, 1_300_000_000)                          # 100 k would need 500 ms
    assert sp.mode == "duration" and sp.duration_ns == 40 * MS
    dense = SyntheticRotation(cam, (1, 0, 0), t_ref=T_K, seed=2).recording(T_K, 1_100_000_000, rate=8e6)
    de = plan_windows(dense, T_K, 1_100_000_000, target_count=30_000)     # 30 k fit in 3.75 ms
    assert de.mode == "duration" and de.duration_ns == 5 * MS
    with pytest.raises(MotionError, match="mode"):
        plan_windows(rec, T_K, 1_400_000_000, mode="fancy")
    with pytest.raises(MotionError, match="spacing_ns"):
        plan_windows(rec, T_K, 1_400_000_000, spacing_ns=0)
    with pytest.raises(MotionError, match="empty"):
        plan_windows(rec, 1_400_000_000, T_K)


def test_estimate_motion_tracks_a_changing_angular_velocity(cam):
    sim, rec = _recording(cam, 1.5e6)
    plan = plan_windows(rec)
    res = estimate_motion(rec, plan)
    errs = np.array([_rel_err(r.omega, sim.omega_at(r.t_k), floor=1.0) for r in res])
    assert len(res) >= 7 and all(r.converged for r in res)
    assert np.median(errs) < 0.02 and np.percentile(errs, 95) < 0.06
    # the second pass used the angular acceleration from the neighbours' quick (subsample)
    # estimates 100 ms apart: here axis * 3 rad/s^2, i.e. 0.3 rad/s between neighbours
    acc_true = sim.axis * sim.accel
    for r in res[1:-1]:
        assert "second pass" in r.message
        assert np.linalg.norm(r.accel - acc_true) < 0.25 * np.linalg.norm(acc_true)
    first = estimate_motion(rec, plan, acceleration=False)
    assert "coarse" in first[0].message and "warm" in first[1].message and first[1].accel is None
    errs1 = np.array([_rel_err(r.omega, sim.omega_at(r.t_k), floor=1.0) for r in first])
    assert np.median(errs1) < 0.02


def test_hot_pixels_found_in_the_static_stage_and_ignored(cam):
    sim, rec = _recording(cam, 1.0e6, t1=1_300_000_000)
    rng = np.random.default_rng(13)
    hot = np.stack([rng.integers(0, cam.width, 6), rng.integers(0, cam.height, 6)], axis=1)
    t_hot = np.arange(600_000_000, 1_300_000_000, 3_333_333)                  # 300 Hz each
    n = len(t_hot)
    extra = EventArray(np.repeat(hot[:, 0], n), np.repeat(hot[:, 1], n), np.tile(t_hot, len(hot)),
                       np.ones(n * len(hot)))
    rec2 = MemoryRecording(EventArray.concatenate([rec.all_events, extra]), camera=cam)
    mask = hot_pixels(rec2)
    ys, xs = np.nonzero(mask)
    assert sorted(zip(xs.tolist(), ys.tolist())) == sorted(map(tuple, hot.tolist()))
    assert not hot_pixels(rec).any()
    win = plan_windows(rec2, mode="duration", duration_ns=40 * MS).windows[2]
    ev = window_events(rec2, win)
    res_all = ContrastMaximizer(cam).solve(ev, win.t_k)
    res_mask = ContrastMaximizer(cam, pixel_mask=mask).solve(ev, win.t_k)
    assert res_all.n_events - res_mask.n_events == np.count_nonzero(mask[ev.y, ev.x])
    with pytest.raises(MotionError, match="pixel_mask"):
        ContrastMaximizer(cam, pixel_mask=np.zeros((10, 10), bool))


# ---- the command -----------------------------------------------------------------------------

def test_motion_command_writes_json_and_previews(cam, tmp_path, capsys):
    sim, rec = _recording(cam, 1.0e6, t1=1_250_000_000)
    path = write_native(tmp_path / "rec.h5", rec)
    out = tmp_path / "motion.json"
    assert main(["motion", str(path), "--out", str(out), "--preview", str(tmp_path / "png"),
                 "--spacing-ms", "60"]) == 0
    doc = json.loads(out.read_text())
    assert doc["schema"] == "evlcal.motion/1"
    wins = doc["windows"]
    assert len(wins) >= 3
    for w in wins:
        assert set(w) >= {"t_k", "omega", "objective", "curvature", "n_events", "converged"}
        assert np.array(w["curvature"]).shape == (3, 3)
        assert w["converged"]
        assert _rel_err(w["omega"], sim.omega_at(w["t_k"])) < 0.03
    pngs = sorted((tmp_path / "png").glob("*.png"))
    assert len(pngs) == len(wins)
    import cv2
    img = cv2.imread(str(pngs[0]))
    assert img.shape[1] > 2 * ContrastMaximizer(cam).canvas.width


def test_motion_command_bad_input_exits_2(cam, tmp_path, capsys):
    rec = MemoryRecording(EventArray.empty(), camera=cam)
    path = write_native(tmp_path / "empty.h5", rec)
    assert main(["motion", str(path), "--out", str(tmp_path / "m.json")]) == 2
    assert "no events" in capsys.readouterr().err


# ---- acceptance on the simulator ---------------------------------------------------------------

LAB1 = dict(scene="lab", seed=1, static_s=0.3, motion_s=1.5, lidar="avia")
SIMULATIONS = {"simulated": [OFFICE, LAB1]}  # pre-simulated (conftest); office-seed0 is conftest's sim_office


@pytest.fixture(scope="module", params=["office-seed0", "lab-seed1"])
def simulated(request):
    """The shared office recording (conftest ``sim_office``: seed 0, 1.0 s static + 1.5 s
    motion) and a lab one (seed 1, 0.3 s + 1.5 s), both disk-cached."""
    if request.param == "office-seed0":
        return request.getfixturevalue("sim_office")
    from evlcal.clients.simulate.cache import cached_simulation

    return cached_simulation(request.config.cache.mkdir("evlcal-sim"), **LAB1)


@pytest.mark.e2e
def test_angular_velocity_on_simulator_presets(simulated):
    """Issue 5 acceptance: against the true omega at t_k, median error < 2 % of |w| (or
    0.02 rad/s when |w| < 1 rad/s), 95th percentile < 6 %, over the windows reported as
    converged, which must be at least 80 % of them."""
    rec, truth = simulated.recording, simulated.truth
    mask = hot_pixels(rec)
    assert mask.sum() == len(truth.noise["hot_pixels_xy"])
    m0, m1 = motion_interval(rec)                                   # found from the event rate
    assert abs(m0 - truth.motion_interval_ns[0]) < 100 * MS and abs(m1 - truth.motion_interval_ns[1]) < 100 * MS
    plan = plan_windows(rec, *truth.motion_interval_ns)
    res = estimate_motion(rec, plan, pixel_mask=mask)
    err = []
    for r in res:
        w = truth.omega_at(r.t_k)
        e = float(np.linalg.norm(r.omega - w))
        if r.converged:
            err.append(e / np.linalg.norm(w) if np.linalg.norm(w) > 1.0 else e)
    err = np.array(err)
    assert len(err) >= 0.8 * len(res) and len(res) >= 25
    assert np.median(err) < 0.02
    assert np.percentile(err, 95) < 0.06


@pytest.mark.e2e
def test_helper_reads_a_native_files_events_itself_with_the_same_motion_stage(sim_office_file):
    """The motion stage on a native file: the helper process reads its windows' events from the file
    (nothing but the window times goes through the pipe) and the omegas, edge pixels and polarities
    are those of the stage run in this process alone (workers 1); a file the helper cannot open
    leaves its run to this process, with the same result."""
    from evlcal.service import motion_stage
    from evlcal.service.calibrator import CalibrateParams
    from evlcal.service.io import open_recording
    from evlcal.service.io.native import native_path
    from evlcal.service.static_stage import find_static_interval

    path, _truth = sim_office_file
    rec = open_recording(path)
    assert native_path(rec) == str(path)
    t1 = find_static_interval(rec).t1_ns

    def stage(workers):
        job = motion_stage.start_motion_stage(rec, CalibrateParams(workers=workers), t1)
        return job, motion_stage.finish_motion_stage(job, lambda f, m: None)[1]

    _, alone = stage(1)
    job, shared = stage(2)
    assert job.futs, "no helper process took the later run"
    assert len(shared) == len(alone) > 10
    for a, b in zip(alone, shared):
        assert a.t_k == b.t_k
        np.testing.assert_array_equal(a.omega, b.omega)
        np.testing.assert_array_equal(a.edges.uv, b.edges.uv)
        np.testing.assert_array_equal(a.edges.polarity, b.edges.polarity)
    assert motion_stage._remote_run_native(str(path) + ".missing", rec.camera, job.cmax_cfg, job.runs[1]) is None
