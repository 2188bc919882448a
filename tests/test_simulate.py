"""Simulator physics tests: every check compares against the ground truth or physics, not shapes.

The shared recordings (``sim_office``, ``sim_spinning``) come from conftest.py.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from evlcal.clients.simulate import SCENES, Truth, simulate
from evlcal.clients.simulate.evimage import accumulate, project_world, warp_events
from evlcal.clients.simulate.geometry import make_pose, so3_exp, so3_log
from evlcal.clients.simulate.simulator import R_LIDAR_CAMERA_NOMINAL
from evlcal.service.errors import SimulationError


# ---- helpers ---------------------------------------------------------------------------------
def surface_distance(truth: Truth, P: np.ndarray, tol: float = 0.03, normals: bool = False):
    """Distance of world points (N,3) to the nearest scene rectangle listed in the truth
    (and, with ``normals``, that rectangle's unit normal)."""
    best = np.full(len(P), np.inf)
    nrm = np.zeros((len(P), 3))
    for q in truth.surfaces:
        o, u, v = (np.asarray(q[k]) for k in ("o", "u", "v"))
        n = np.cross(u, v)
        d = P - o
        s, r = d @ u, d @ v
        inside = (s >= -tol) & (s <= q["a"] + tol) & (r >= -tol) & (r <= q["b"] + tol)
        dist = np.abs(d @ n)
        better = inside & (dist < best)
        best = np.where(better, dist, best)
        nrm[better] = n
    return (best, nrm) if normals else best


def world_points(truth: Truth, pts) -> np.ndarray:
    T = truth.T_world_lidar_at(pts.t)
    return np.einsum("nij,nj->ni", T[:, :3, :3], pts.xyz.astype(np.float64)) + T[:, :3, 3]


def unflagged(truth: Truth, n: int) -> np.ndarray:
    m = np.ones(n, bool)
    m[truth.lidar_first_echo_idx] = False
    m[truth.lidar_mixed_idx] = False
    return m


def motion_window(sim, where: float, length_ns: int = 30_000_000):
    """Events around the fastest instant of the motion-stage stretch [where - 0.15, where + 0.15]."""
    tr = sim.truth
    m0, m1 = tr.motion_interval_ns
    lo, hi = m0 + (where - 0.15) * (m1 - m0), m0 + (where + 0.15) * (m1 - m0)
    sel = np.flatnonzero((tr.times_ns > lo + length_ns) & (tr.times_ns < hi - length_ns))
    i = sel[np.argmax(np.linalg.norm(tr.omega_camera[sel], axis=1))]
    t_ref = int(tr.times_ns[i])
    return sim.recording.events(t_ref - length_ns // 2, t_ref + length_ns // 2), t_ref


# ---- events ----------------------------------------------------------------------------------
def test_static_stage_is_noise_only_at_the_configured_rate(sim_office):
    tr = sim_office.truth
    s0, s1 = tr.static_interval_ns
    ev = sim_office.recording.events(s0, s1)
    rate = len(ev) / ((s1 - s0) * 1e-9)
    expected = tr.noise["expected_noise_rate_hz"]
    assert expected > 1000
    assert abs(rate - expected) < 0.05 * expected, (rate, expected)
    # hot pixels fire at their rate; the rest is spread over the sensor
    hot = {tuple(p) for p in tr.noise["hot_pixels_xy"]}
    is_hot = np.array([(int(x), int(y)) in hot for x, y in zip(ev.x[:20000], ev.y[:20000])])
    hot_expected = len(hot) * tr.noise["events"]["hot_rate_hz"] / expected
    assert abs(is_hot.mean() - hot_expected) < 0.03


def test_motion_produces_signal_events_far_above_noise(sim_office):
    tr = sim_office.truth
    m0, m1 = tr.motion_interval_ns
    half = (m1 - m0) // 2
    rate = len(sim_office.recording.events(m0 + half, m1)) / (half * 1e-9)
    assert rate > 20 * tr.noise["expected_noise_rate_hz"]
    ev = sim_office.recording.all_events
    assert ev.is_sorted()
    assert np.all(ev.t % 1000 == 0)  # DAVIS microsecond clock
    assert set(np.unique(ev.p)) == {-1, 1}


@pytest.mark.parametrize("where", [0.35, 0.6, 0.85])
def test_true_angular_velocity_warp_sharpens_the_event_image(sim_office, where):
    cam = sim_office.recording.camera
    tr = sim_office.truth
    ev, t_ref = motion_window(sim_office, where)
    assert len(ev) > 5000
    shape = (cam.height, cam.width)
    w = tr.omega_at(t_ref)
    var = {}
    for name, om in (("true", w), ("zero", 0 * w), ("negated", -w)):
        uv = warp_events(cam, ev.x, ev.y, ev.t, om, t_ref)
        var[name] = accumulate(uv, 1.0, shape).var()
    assert var["true"] > 1.3 * var["zero"], var
    assert var["true"] > 1.5 * var["negated"], var


def test_true_edges_land_on_event_edges_and_a_1_degree_error_is_visible(sim_office):
    cam = sim_office.recording.camera
    tr = sim_office.truth
    ev, t_ref = motion_window(sim_office, 0.6)
    uv = warp_events(cam, ev.x, ev.y, ev.t, tr.omega_at(t_ref), t_ref)
    img = accumulate(uv, 1.0, (cam.height, cam.width))
    mask = img >= np.percentile(img[img > 0], 70)
    dist = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
    types = np.asarray(tr.edge_types)
    seen = tr.edge_visible & ((types != "reflectivity") | tr.edge_also_albedo)
    segs = tr.edges[seen]
    a = np.linspace(0, 1, 9)[:, None, None]
    P = (segs[None, :, 0] * (1 - a) + segs[None, :, 1] * a).reshape(-1, 3)
    T_wl = tr.T_world_lidar_at(t_ref)

    def distances(T_lc):
        p, front = project_world(cam, T_wl @ T_lc, P)
        ok = front & (p[:, 0] > 5) & (p[:, 0] < cam.width - 6) & (p[:, 1] > 5) & (p[:, 1] < cam.height - 6)
        assert ok.sum() > 500
        return np.minimum(dist[np.round(p[ok, 1]).astype(int), np.round(p[ok, 0]).astype(int)], 10.0)

    d_true = distances(tr.T_lidar_camera)
    assert np.mean(d_true <= 1.0) > 0.8 and d_true.mean() < 1.0, d_true.mean()
    for axis in np.eye(3)[:2]:  # about the camera x and y axes: ~4 px shift
        d_err = distances(tr.T_lidar_camera @ make_pose(so3_exp(axis * np.deg2rad(1.0)), np.zeros(3)))
        assert d_err.mean() > d_true.mean() + 0.5, (d_true.mean(), d_err.mean())
        assert np.mean(d_err <= 1.0) < np.mean(d_true <= 1.0) - 0.2


def test_events_do_not_depend_on_the_render_rate():
    """ESIM interpolation: rendering 3x less often gives the same events (count and image)."""
    runs = {}
    for px in (0.4, 1.2):
        sim = simulate("office", seed=4, static_s=0.01, motion_s=0.3, px_per_render=px,
                       lidar_params={"rate_hz": 2000.0})
        ev = sim.recording.all_events
        ev = ev.time_slice(sim.truth.motion_interval_ns[0] + 150_000_000, None)
        runs[px] = (len(ev), np.bincount(ev.y.astype(np.int64) * 346 + ev.x, minlength=346 * 260),
                    sim.truth.stats["renders"])
    (n_fine, img_fine, r_fine), (n_coarse, img_coarse, r_coarse) = runs[0.4], runs[1.2]
    assert r_fine > 2.5 * r_coarse
    assert n_fine > 50_000
    assert abs(n_fine - n_coarse) < 0.02 * n_fine
    assert np.corrcoef(img_fine, img_coarse)[0, 1] > 0.98


# ---- LiDAR -----------------------------------------------------------------------------------
def test_static_lidar_points_lie_on_the_surfaces_within_the_range_noise(sim_office):
    tr = sim_office.truth
    rec = sim_office.recording
    s0, s1 = tr.static_interval_ns
    pts = rec.all_points
    st = pts.t < s1
    good = unflagged(tr, len(pts)) & st
    P = pts.xyz[good].astype(np.float64)
    d, n = surface_distance(tr, P, normals=True)
    sigma = tr.noise["lidar"]["range_sigma_m"]
    assert np.mean(d < 4 * sigma) > 0.995
    # the error along the beam is the configured range noise
    cos = np.abs(np.einsum("ij,ij->i", P / np.linalg.norm(P, axis=1, keepdims=True), n))
    along = (d / np.maximum(cos, 1e-3))[cos > 0.3]
    sigma_est = np.median(along) / 0.6745  # median |x| of a zero-mean Gaussian is 0.6745 sigma
    assert 0.85 * sigma < sigma_est < 1.15 * sigma, sigma_est
    # the points come at ~240 k/s over the Avia field of view
    assert abs(st.sum() / ((s1 - s0) * 1e-9) - 240_000) < 2_000
    az = np.degrees(np.arctan2(pts.xyz[st, 1], pts.xyz[st, 0]))
    el = np.degrees(np.arctan2(pts.xyz[st, 2], np.hypot(pts.xyz[st, 0], pts.xyz[st, 1])))
    assert 33 < np.percentile(np.abs(az), 99.9) < 37 and 36 < np.percentile(np.abs(el), 99.9) < 40


def test_moving_lidar_points_need_their_own_pose(sim_office):
    tr = sim_office.truth
    pts = sim_office.recording.all_points
    m0, m1 = tr.motion_interval_ns
    sel = unflagged(tr, len(pts)) & (pts.t >= m0 + (m1 - m0) // 2)
    mv = pts[np.flatnonzero(sel)[::5]]
    sigma = tr.noise["lidar"]["range_sigma_m"]
    d_own = surface_distance(tr, world_points(tr, mv))
    assert np.mean(d_own < 4 * sigma) > 0.99
    # one pose per scan (its first point's) is measurably wrong: the scans are motion-distorted
    table = sim_office.recording.scan_table
    first = table.t_min[np.searchsorted(table.stop, np.flatnonzero(sel)[::5], side="right")]
    T = tr.T_world_lidar_at(first)
    P = np.einsum("nij,nj->ni", T[:, :3, :3], mv.xyz.astype(np.float64)) + T[:, :3, 3]
    d_scan = surface_distance(tr, P)
    assert np.mean(d_scan < 4 * sigma) < 0.9


def test_first_echo_points_have_reduced_reflectivity(sim_office):
    tr = sim_office.truth
    pts = sim_office.recording.all_points
    s1 = tr.static_interval_ns[1]
    st = np.flatnonzero(pts.t < s1)
    fe = np.intersect1d(tr.lidar_first_echo_idx, st)
    assert len(fe) > 0.001 * len(st)
    # per 0.25 deg cell: the brightest unflagged reflectivity around (foreground and background)
    xyz = pts.xyz.astype(np.float64)
    u = np.round(np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0])) * 4).astype(int) + 200
    v = np.round(np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))) * 4).astype(int) + 200
    grid = np.zeros((400, 400), np.float32)
    ok = np.zeros(len(pts), bool)
    ok[st] = True
    ok &= unflagged(tr, len(pts))
    np.maximum.at(grid, (v[ok], u[ok]), pts.reflectivity[ok])
    neigh = cv2.dilate(grid, np.ones((5, 5), np.uint8))
    ratio_fe = pts.reflectivity[fe] / np.maximum(neigh[v[fe], u[fe]], 1)
    ctrl = np.flatnonzero(ok)[::50]
    ratio_ctrl = pts.reflectivity[ctrl] / np.maximum(neigh[v[ctrl], u[ctrl]], 1)
    assert np.median(ratio_fe) < np.median(ratio_ctrl) - 0.15, (np.median(ratio_fe), np.median(ratio_ctrl))


def test_spinning_profile_covers_360_degrees_on_the_surfaces(sim_spinning):
    tr = sim_spinning.truth
    rec = sim_spinning.recording
    assert rec.lidar.kind == "spinning"
    pts = rec.all_points
    good = unflagged(tr, len(pts))
    sub = pts[np.flatnonzero(good)[::7]]
    d = surface_distance(tr, world_points(tr, sub))
    assert np.mean(d < 4 * tr.noise["lidar"]["range_sigma_m"]) > 0.99
    az = np.degrees(np.arctan2(pts.xyz[:, 1], pts.xyz[:, 0]))
    hist = np.histogram(az, bins=36, range=(-180, 180))[0]
    assert hist.min() > 0.5 * hist.mean()
    el = np.degrees(np.arctan2(pts.xyz[:, 2], np.hypot(pts.xyz[:, 0], pts.xyz[:, 1])))
    assert len(np.unique(np.round(el, 1))) >= 32


# ---- truth -----------------------------------------------------------------------------------
def test_truth_trajectory_is_consistent(sim_office):
    tr = sim_office.truth
    assert np.all(np.diff(tr.times_ns) <= 1_000_000)  # >= 1 kHz
    m0, m1 = tr.motion_interval_ns
    ts = np.arange(m0 + 5_000_000, m1 - 5_000_000, 13_000_000)
    dt = 200_000
    R0 = tr.T_world_camera_at(ts - dt // 2)[:, :3, :3]
    R1 = tr.T_world_camera_at(ts + dt // 2)[:, :3, :3]
    w_num = so3_log(np.swapaxes(R0, 1, 2) @ R1) / (dt * 1e-9)
    w = tr.omega_at(ts)
    assert np.max(np.linalg.norm(w_num - w, axis=1)) < 0.02 * max(1.0, np.max(np.linalg.norm(w, axis=1)))
    peak = np.max(np.linalg.norm(tr.omega_camera, axis=1))
    assert 2.5 < peak <= 3.05
    # T_world_camera = T_world_lidar @ T_lidar_camera; the pivot is near, not at, the camera
    c = tr.T_world_camera_at(ts)[:, :3, 3]
    assert np.ptp(c, axis=0).max() > 0.005
    pivot = np.asarray(tr.trajectory["pivot_world"])
    assert 0.02 < np.linalg.norm(pivot - tr.T_lidar_camera[:3, 3]) < 0.1


def test_extrinsic_is_near_nominal_and_differs_per_seed(sim_office):
    tr = sim_office.truth
    ang = np.degrees(np.linalg.norm(so3_log(R_LIDAR_CAMERA_NOMINAL.T @ tr.T_lidar_camera[:3, :3])))
    assert 1.0 < ang < 5.0
    assert np.all(np.abs(tr.T_lidar_camera[:3, 3]) <= 0.06)
    other = simulate("office", seed=5, static_s=0.05, motion_s=0.0).truth
    assert not np.allclose(other.T_lidar_camera, tr.T_lidar_camera)
    assert tr.times_ns[0] > 1_600_000_000_000_000_000


def test_truth_json_round_trip_and_frames(tmp_path, sim_office):
    tr = sim_office.truth
    back = Truth.load(tr.save(tmp_path / "t.json"))
    np.testing.assert_array_equal(back.times_ns, tr.times_ns)
    np.testing.assert_array_equal(back.T_world_camera, tr.T_world_camera)
    np.testing.assert_array_equal(back.edges, tr.edges)
    np.testing.assert_array_equal(back.lidar_first_echo_idx, tr.lidar_first_echo_idx)
    assert back.edge_types == tr.edge_types and back.noise == tr.noise
    t_static = (tr.static_interval_ns[0] + tr.static_interval_ns[1]) // 2
    np.testing.assert_allclose(tr.T_world_lidar_at(t_static), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(tr.T_world_camera_at(t_static), tr.T_lidar_camera, atol=1e-12)
    assert {"depth", "reflectivity", "albedo"} <= set(tr.edge_types)
    assert (~tr.edge_also_albedo[np.asarray(tr.edge_types) == "reflectivity"]).any()
    with pytest.raises(SimulationError, match="format"):
        Truth.from_json('{"format": "other"}')


def test_deterministic_for_a_seed():
    a = simulate("lab", seed=7, static_s=0.05, motion_s=0.08)
    b = simulate("lab", seed=7, static_s=0.05, motion_s=0.08)
    ea, eb = a.recording.all_events, b.recording.all_events
    assert len(ea) > 1000
    for col in ("x", "y", "t", "p"):
        np.testing.assert_array_equal(getattr(ea, col), getattr(eb, col))
    np.testing.assert_array_equal(a.recording.all_points.xyz, b.recording.all_points.xyz)
    np.testing.assert_array_equal(a.recording.all_points.reflectivity, b.recording.all_points.reflectivity)
    np.testing.assert_array_equal(a.truth.T_world_camera, b.truth.T_world_camera)


def test_cache_warmed_in_parallel_holds_what_a_serial_simulation_gives(tmp_path):
    """warm_cache simulates the missing entries in two spawned processes; loading them gives the
    recordings simulate() gives in this process, and a second warm-up simulates nothing."""
    from evlcal.clients.simulate.cache import cached_simulation, entry_path, warm_cache

    runs = [dict(scene="lab", seed=7, static_s=0.05, motion_s=0.08), dict(scene="office", seed=3, static_s=0.05,
                                                                            motion_s=0.06)]
    made = warm_cache(tmp_path, runs + runs[:1], workers=2)
    assert sorted(made) == sorted(entry_path(tmp_path, **kw) for kw in runs)
    for kw in runs:
        cached, fresh = cached_simulation(tmp_path, **kw), simulate(**kw)
        ea, eb = cached.recording.all_events, fresh.recording.all_events
        assert len(ea) > 500
        for col in ("x", "y", "t", "p"):
            np.testing.assert_array_equal(getattr(ea, col), getattr(eb, col))
        np.testing.assert_array_equal(cached.recording.all_points.xyz, fresh.recording.all_points.xyz)
        np.testing.assert_array_equal(cached.truth.T_lidar_camera, fresh.truth.T_lidar_camera)
    assert warm_cache(tmp_path, runs, workers=2) == []


def test_bad_parameters_are_clear_errors():
    with pytest.raises(SimulationError, match="'nowhere'"):
        simulate("nowhere")
    with pytest.raises(SimulationError, match="static_s.*-1"):
        simulate("office", static_s=-1)
    with pytest.raises(SimulationError, match="'velodyne'"):
        simulate("office", lidar="velodyne")
    with pytest.raises(SimulationError, match="'beam_count'"):
        simulate("office", lidar="spinning32", lidar_params={"beam_count": 64})
    assert {"office", "corridor", "lab", "textureless"} <= set(SCENES)


# ---- CLI -------------------------------------------------------------------------------------
def test_cli_writes_recording_truth_and_previews(tmp_path):
    from evlcal.clients.cli import main
    from evlcal.service.io import detect_format, open_recording

    out = tmp_path / "rec.h5"
    prev = tmp_path / "prev"
    rc = main(["simulate", "--scene", "corridor", "--seed", "2", "--out", str(out), "--static-s", "0.1",
               "--motion-s", "0.1", "--preview", str(prev)])
    assert rc == 0
    truth = Truth.load(tmp_path / "rec.h5.truth.json")
    rec = open_recording(out)
    assert detect_format(out) == "native"
    assert rec.event_count > 1000 and rec.point_count > 40_000
    assert rec.camera.width == 346 and rec.camera.height == 260 and rec.camera.distortion == "plumb_bob"
    t0, t1 = rec.time_range()
    assert truth.static_interval_ns[0] <= t0 and t1 <= truth.motion_interval_ns[1]
    for name in ("events_raw.png", "events_compensated.png", "events_uncompensated.png",
                 "lidar_reflectivity.png", "edges_over_events.png"):
        img = cv2.imread(str(prev / name))
        assert img is not None and img.std() > 1, name
    bag = tmp_path / "rec.bag"
    assert main(["simulate", "--scene", "textureless", "--out", str(bag), "--static-s", "0.05", "--motion-s", "0.0"]) == 0
    assert detect_format(bag) == "rosbag1"
    assert main(["simulate", "--scene", "office", "--out", str(tmp_path / "x.h5"), "--static-s", "-2"]) == 2
