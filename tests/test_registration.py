"""Deskew + GICP localisation against a static map (service/registration.py).

Ground truth here is geometric: a synthetic room whose walls are known, scans
taken from known poses, and rotations computed independently with GTSAM; the calibrator's
GICP passes against the simulator's LiDAR trajectory.
"""

import gtsam
import numpy as np
import pytest

from evlcal.service.errors import RegistrationError
from evlcal.service.recording import LidarPoints
from evlcal.service.registration import (RegistrationConfig, StaticMap, deskew, register_scan, so3_exp)


def _room(rng, n, sigma):
    """Points on the six walls of an 8 x 6 x 3 m room plus the faces of a box (non-degenerate)."""
    parts = []
    for axis, val in [(0, 4.0), (0, -4.0), (1, 3.0), (1, -3.0), (2, 1.5), (2, -1.5)]:
        p = rng.uniform([-4, -3, -1.5], [4, 3, 1.5], (n, 3))
        p[:, axis] = val
        parts.append(p)
    for axis, val in [(0, 1.0), (1, -0.5), (1, 0.5)]:
        p = rng.uniform([1.0, -0.5, -1.5], [2.0, 0.5, 0.0], (n // 4, 3))
        p[:, axis] = val
        parts.append(p)
    P = np.concatenate(parts)
    return P + rng.normal(0.0, sigma, P.shape)


def _pose(rng, rot_sigma, trans_sigma):
    T = np.eye(4)
    T[:3, :3] = gtsam.Rot3.Expmap(rng.normal(0, rot_sigma, 3)).matrix()
    T[:3, 3] = rng.normal(0, trans_sigma, 3)
    return T


def _error(T_est, T_true):
    E = gtsam.Pose3(np.linalg.inv(T_true) @ T_est)
    return np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(E.rotation()))), np.linalg.norm(E.translation())


@pytest.fixture(scope="module")
def room_maps():
    rng = np.random.default_rng(1)
    M = _room(rng, 60_000, 0.005)
    return {b: StaticMap(M, RegistrationConfig(backend=b)) for b in ("small_gicp", "open3d")}


def test_so3_exp_matches_gtsam():
    rng = np.random.default_rng(0)
    w = rng.normal(0, 1.0, (50, 3))
    w[0] = 0.0
    w[1] = 1e-12
    R = so3_exp(w)
    for wi, Ri in zip(w, R):
        np.testing.assert_allclose(Ri, gtsam.Rot3.Expmap(wi).matrix(), atol=1e-12)


def test_deskew_undoes_rotation_about_the_camera_centre():
    """Points measured while the camera rotates at omega about its own centre, with the
    LiDAR offset by the extrinsic, come back to where they were at t_k."""
    rng = np.random.default_rng(2)
    X = _pose(rng, 0.5, 0.2)  # T_lidar_camera with a real lever arm
    omega = np.array([0.8, -1.9, 1.2])  # rad/s, camera frame
    t_k = 1_700_000_000_000_000_000
    n = 2000
    P_k = rng.uniform(-5, 5, (n, 3))  # static points in the LiDAR frame at t_k
    dt_ns = rng.integers(-50_000_000, 50_000_000, n)
    meas = np.empty_like(P_k)
    for i in range(0, n, 97):  # independent construction with gtsam on a subsample
        # camera at t_j relative to camera at t_k: X_c(t_k) = Exp(omega dt) X_c(t_j)
        T_ck_cj = gtsam.Pose3(gtsam.Rot3.Expmap(omega * dt_ns[i] * 1e-9), np.zeros(3))
        T_lk_lj = gtsam.Pose3(X) * T_ck_cj * gtsam.Pose3(X).inverse()
        meas[i] = T_lk_lj.inverse().transformFrom(P_k[i])
    sel = np.arange(0, n, 97)
    pts = LidarPoints(meas[sel], np.zeros(sel.size), t_k + dt_ns[sel], 0)
    out = deskew(pts, t_k, omega, X)
    np.testing.assert_allclose(out, P_k[sel], atol=2e-5)  # float32 storage of xyz
    # and without deskew the same points are visibly off (the test can fail)
    assert np.max(np.linalg.norm(meas[sel] - P_k[sel], axis=1)) > 0.05


@pytest.mark.parametrize("backend", ["small_gicp", "open3d"])
def test_registration_recovers_known_pose(room_maps, backend):
    rng = np.random.default_rng(3)
    m = room_maps[backend]
    rot_err, trans_err = [], []
    for _ in range(5):
        S = _room(rng, 3000, 0.005)
        T = _pose(rng, 0.05, 0.05)  # T_lidar0_lidark
        S_k = (S - T[:3, 3]) @ T[:3, :3]  # the scan in the LiDAR frame at t_k
        init = T @ _pose(rng, 0.02, 0.05)
        pose = register_scan(m, S_k, init)
        assert pose.ok, pose.reason
        r, t = _error(pose.T_lidar0_lidark, T)
        rot_err.append(r)
        trans_err.append(t)
        assert pose.information.shape == (6, 6)
        assert np.all(np.linalg.eigvalsh(pose.information) > 0)
    assert np.median(rot_err) < 0.05 and np.median(trans_err) < 0.01, (rot_err, trans_err)


def test_registration_flags_a_wrong_basin(room_maps):
    """Started 1.5 m off in a room with symmetric walls, GICP falls into a wrong basin or
    gives a poor fit: either way the result must not be passed on as ok AND wrong."""
    rng = np.random.default_rng(4)
    m = room_maps["small_gicp"]
    S = _room(rng, 3000, 0.005)
    init = np.eye(4)
    init[:3, 3] = [1.5, 1.5, 0.0]
    pose = register_scan(m, S, init)
    r, t = _error(pose.T_lidar0_lidark, np.eye(4))
    assert (not pose.ok) or (t < 0.02 and r < 0.1)


def test_registration_flags_too_few_points_and_degenerate_geometry(room_maps):
    rng = np.random.default_rng(5)
    m = room_maps["small_gicp"]
    few = register_scan(m, _room(rng, 3, 0.0)[:20], np.eye(4))
    assert not few.ok and "points" in few.reason
    # a flat wall seen alone constrains only 3 of 6 DoF
    plane = rng.uniform([-4, -3, -1.5], [4, 3, 1.5], (40_000, 3))
    plane[:, 0] = 4.0
    plane_map = StaticMap(plane + rng.normal(0, 0.005, plane.shape), RegistrationConfig(backend="small_gicp"))
    scan = plane[:5000] + rng.normal(0, 0.005, (5000, 3))
    deg = register_scan(plane_map, scan, np.eye(4))
    assert not deg.ok and "degenerate" in deg.reason
    # the same number of points from the room (not degenerate) passes
    good = register_scan(m, _room(rng, 600, 0.005), np.eye(4))
    assert good.ok, good.reason


def test_rotation_track_integrates_a_varying_angular_velocity():
    from evlcal.service.registration import RotationTrack

    t0 = 1_700_000_000_000_000_000
    ts = t0 + np.arange(0, 200_000_001, 20_000_000)
    om = np.stack([np.linspace(0.5, 2.5, ts.size), np.linspace(-1.0, 1.0, ts.size), np.full(ts.size, 0.3)], 1)
    track = RotationTrack(ts, om)
    # reference: gtsam product of 20 000 tiny steps of the same linearly interpolated omega
    t_k, t_q = int(ts[3]), int(ts[8] + 7_000_000)
    n = 20_000
    grid = np.linspace(t_k, t_q, n + 1)
    R = gtsam.Rot3()
    for a, b in zip(grid[:-1], grid[1:]):
        w = np.array([np.interp(0.5 * (a + b), ts, om[:, i]) for i in range(3)])
        R = R * gtsam.Rot3.Expmap(w * (b - a) * 1e-9)
    got = track.relative(t_k, np.array([t_q]))[0]
    assert np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(got.T @ R.matrix())))) < 1e-3
    # constant omega reduces to Exp(omega dt) (the paper's model)
    c = RotationTrack.constant(t_k, [0.3, -2.0, 1.0]).relative(t_k, np.array([t_k + 40_000_000]))[0]
    np.testing.assert_allclose(c, gtsam.Rot3.Expmap(np.array([0.3, -2.0, 1.0]) * 0.04).matrix(), atol=1e-12)


def test_rotation_track_relative_does_not_depend_on_earlier_queries():
    """A grid rebuilt for a query outside the previous one must not mix origins: the
    relative rotation equals that of a fresh track and the constant-omega closed form."""
    from evlcal.service.registration import RotationTrack

    t0 = 1_700_000_000_000_000_000
    ts = t0 + np.arange(0, 500_000_001, 50_000_000)
    om = np.tile([0.4, -1.1, 0.7], (ts.size, 1))
    used = RotationTrack(ts, om)
    used.relative(int(ts[1]), np.array([ts[0] - 40_000_000]))  # grid starting before the samples
    t_k = int(ts[-1])
    q = np.array([t_k - 20_000_000, t_k + 30_000_000])  # past the last sample: the grid is rebuilt
    got = used.relative(t_k, q)
    fresh = RotationTrack(ts, om).relative(t_k, q)
    np.testing.assert_allclose(got, fresh, atol=1e-9)
    for Ri, tq in zip(got, q):
        ref = gtsam.Rot3.Expmap(np.array([0.4, -1.1, 0.7]) * (tq - t_k) * 1e-9).matrix()
        np.testing.assert_allclose(Ri, ref, atol=1e-9)


def test_rotation_track_knows_where_it_is_not_pinned_down():
    """Outside the samples: the distance to the end sample; in a gap left by a missing
    window: the distance to the nearest sample beyond half the usual spacing."""
    from evlcal.service.registration import RotationTrack

    ms = 1_000_000
    t0 = 1_700_000_000_000_000_000
    track = RotationTrack(t0 + np.array([0, 50, 100, 200, 250]) * ms, np.zeros((5, 3)))
    q = t0 + np.array([-10, 25, 100, 150, 130, 260]) * ms
    np.testing.assert_allclose(track.unsupported_s(q), [0.010, 0.0, 0.0, 0.025, 0.005, 0.010], atol=1e-12)


# ----------------------------------------------------------------------------- the calibrator's passes

@pytest.fixture(scope="module")
def office_windows(sim_office):
    """Static map, CMax rotation track and window centres of the shared simulated office."""
    from evlcal.service.cmax import estimate_motion
    from evlcal.service.event_window import plan_windows
    from evlcal.service.registration import RegistrationConfig, RotationTrack, StaticMap
    from evlcal.service.static_stage import accumulate_static_cloud, find_static_interval

    rec = sim_office.recording
    static = find_static_interval(rec)
    smap = StaticMap(accumulate_static_cloud(rec, static).xyz, RegistrationConfig())
    plan = plan_windows(rec, static.t1_ns, int(rec.time_range()[1]) + 1, spacing_ns=50_000_000)
    motions = [m for m in estimate_motion(rec, plan) if m.converged]
    track = RotationTrack(np.array([m.t_k for m in motions], np.int64), np.array([m.omega for m in motions]))
    return rec, smap, track, track.times_ns[::2].copy(), int(static.t1_ns), sim_office.truth


def _median_error(poses, truth):
    rows = [_error(p.T_lidar0_lidark, truth.T_world_lidar_at(int(p.t_k))) for p in poses if p.ok]
    return float(np.median([r[0] for r in rows])), float(np.median([r[1] for r in rows])), len(rows)


def test_rough_pass_then_narrow_gate_matches_the_full_registration_and_the_helper_changes_nothing(office_windows):
    """The calibrator's path: a rough pass (wide gate only, 10 cm voxels), then each window
    refined from it with the narrow gate alone - as close to the truth as both passes from
    the chained start; and the refinement shared with the helper process (workers=2) gives
    exactly the same poses."""
    from evlcal.service.registration import localise_windows

    rec, smap, track, times, t_static_end, truth = office_windows
    X = truth.T_lidar_camera
    h = 50_000_000
    full = localise_windows(rec, smap, times, h, track, X, t_static_end=t_static_end)
    rough = localise_windows(rec, smap, times, h, track, X, t_static_end=t_static_end, passes="wide",
                             scan_voxel_m=0.1)
    init = [p.T_lidar0_lidark if p.ok else None for p in rough]
    one = localise_windows(rec, smap, times, h, track, X, t_static_end=t_static_end, initial=init,
                           passes_initial="refine", workers=1)
    two = localise_windows(rec, smap, times, h, track, X, t_static_end=t_static_end, initial=init,
                           passes_initial="refine", workers=2)
    for a, b in zip(one, two):
        assert a.ok == b.ok and a.t_k == b.t_k
        np.testing.assert_array_equal(a.T_lidar0_lidark, b.T_lidar0_lidark)
        np.testing.assert_array_equal(a.information, b.information)
    e_full, e_one, e_rough = _median_error(full, truth), _median_error(one, truth), _median_error(rough, truth)
    assert e_one[2] >= e_full[2] - 1 and e_one[2] >= 0.9 * len(times)
    assert e_one[0] < 0.1 and e_one[1] < 0.01, e_one  # the per-window bound
    assert e_one[0] <= e_full[0] + 0.01 and e_one[1] <= e_full[1] + 0.001, (e_one, e_full)
    with pytest.raises(RegistrationError, match="passes 'fast'"):
        localise_windows(rec, smap, times[:1], h, track, X, passes="fast")


def test_first_order_redeskew_moves_the_poses_towards_a_full_re_registration(office_windows):
    """Poses refined with the scans deskewed under an extrinsic 2 deg / 9.5 cm off the truth, then
    carried to the true extrinsic's deskew to first order (shift_for_deskew, no GICP): nearer the
    simulator's LiDAR poses than before, and nearer the poses of a full re-deskew + GICP at the
    truth than the unshifted ones (a wrong sign or frame would move them away)."""
    from evlcal.service.registration import localise_windows, shift_for_deskew

    rec, smap, track, times, t_static_end, truth = office_windows
    X = truth.T_lidar_camera
    h = 50_000_000
    dX = gtsam.Pose3(gtsam.Rot3.Expmap(np.radians(2.0) * np.array([0.6, 0.8, 0.0])),
                     np.array([0.06, -0.05, 0.05])).matrix()
    X_a = X @ dX
    rough = localise_windows(rec, smap, times, h, track, X_a, t_static_end=t_static_end, passes="wide",
                             scan_voxel_m=0.15)
    init = [p.T_lidar0_lidark if p.ok else None for p in rough]
    at_a = localise_windows(rec, smap, times, h, track, X_a, t_static_end=t_static_end, initial=init,
                            passes_initial="refine")
    full = localise_windows(rec, smap, times, h, track, X, t_static_end=t_static_end,
                            initial=[p.T_lidar0_lidark if p.ok else None for p in at_a], passes_initial="refine")
    shifted = shift_for_deskew(rec, smap, at_a, h, track, X_a, X)
    assert [p.ok for p in shifted] == [p.ok for p in at_a]
    for a, s in zip(at_a, shifted):
        np.testing.assert_array_equal(a.information, s.information)

    def mean_error(poses):  # the mean: 13 windows make the median jumpy
        rows = [_error(p.T_lidar0_lidark, truth.T_world_lidar_at(int(p.t_k))) for p in poses if p.ok]
        return float(np.mean([r[0] for r in rows])), float(np.mean([r[1] for r in rows]))

    e_a, e_s = mean_error(at_a), mean_error(shifted)
    assert e_s[0] < e_a[0] - 0.005 and e_s[1] < e_a[1], (e_s, e_a)  # measured 0.056 vs 0.070 deg, 3.4 vs 3.6 mm

    def to_full(poses):
        rows = [_error(p.T_lidar0_lidark, f.T_lidar0_lidark) for p, f in zip(poses, full) if p.ok and f.ok]
        return float(np.median([r[0] for r in rows])), float(np.median([r[1] for r in rows]))

    d_a, d_s = to_full(at_a), to_full(shifted)
    # measured 0.016 vs 0.031 deg, 1.0 vs 1.2 mm; on an AMD EPYC (other last bits in GICP) 0.016 vs 0.032 deg,
    # 0.97 vs 1.06 mm: the rotation halves, the translation gains less (a wrong sign or frame would add ~0.5 deg
    # / several mm), so only its direction is asserted
    assert d_s[0] < 0.7 * d_a[0] and d_s[1] < d_a[1], (d_s, d_a)


def test_vgicp_refinement_is_as_close_to_the_truth_and_the_helper_changes_nothing(office_windows):
    """The calibrator's refine registration (VGICP against the map's 5 cm Gaussian voxels, scans on
    7 cm voxels) from the rough poses: as near the simulator's LiDAR poses as GICP on 5 cm scans,
    its covariance not overconfident, and the same poses with the helper process (workers=2)."""
    from evlcal.service.registration import localise_windows

    rec, smap, track, times, t_static_end, truth = office_windows
    X = truth.T_lidar_camera
    h = 50_000_000
    vmap = StaticMap(smap._xyz, RegistrationConfig(refine_registration_type="VGICP", scan_voxel_m=0.07))
    assert vmap._voxels is not None
    rough = localise_windows(rec, smap, times, h, track, X, t_static_end=t_static_end, passes="wide",
                             scan_voxel_m=0.15)
    init = [p.T_lidar0_lidark if p.ok else None for p in rough]
    gicp = localise_windows(rec, smap, times, h, track, X, t_static_end=t_static_end, initial=init,
                            passes_initial="refine")
    one = localise_windows(rec, vmap, times, h, track, X, t_static_end=t_static_end, initial=init,
                           passes_initial="refine", workers=1)
    two = localise_windows(rec, vmap, times, h, track, X, t_static_end=t_static_end, initial=init,
                           passes_initial="refine", workers=2)
    for a, b in zip(one, two):
        assert a.ok == b.ok
        np.testing.assert_array_equal(a.T_lidar0_lidark, b.T_lidar0_lidark)
        np.testing.assert_array_equal(a.information, b.information)
    e_g, e_v = _median_error(gicp, truth), _median_error(one, truth)
    assert e_v[2] >= e_g[2] - 1, (e_v, e_g)
    # measured: VGICP 0.030 deg / 1.9 mm, GICP 0.033 / 3.2 (13 windows); the rough poses are ~0.05 / 6
    assert e_v[0] <= e_g[0] + 0.005 and e_v[1] <= e_g[1] + 0.0005, (e_v, e_g)
    nees = []
    for p in one:
        if p.ok:
            Tt = truth.T_world_lidar_at(int(p.t_k))
            E = gtsam.Pose3(np.linalg.inv(Tt) @ p.T_lidar0_lidark)
            e = np.concatenate([gtsam.Rot3.Logmap(E.rotation()), E.translation()])
            nees.append(float(e @ p.information @ e))
    assert np.mean(nees) < 10.0, nees  # 6 for an exact covariance; measured 6.7 (GICP's 6.2)


def test_vgicp_rough_pass_is_as_close_to_the_truth(office_windows):
    """The joint calibrator's rough first pass (wide gate, 15 cm scan voxels, chained from the
    rotation track) with VGICP against 0.3 m Gaussian voxels of the map: every window that GICP
    localises, and as near the simulator's LiDAR poses."""
    from evlcal.service.registration import localise_windows

    rec, smap, track, times, t_static_end, truth = office_windows
    X = truth.T_lidar_camera
    wmap = StaticMap(smap._xyz, RegistrationConfig(wide_registration_type="VGICP"))
    assert wmap._wide_voxels is not None and wmap._voxels is None
    kw = dict(t_static_end=t_static_end, passes="wide", scan_voxel_m=0.15)
    e_g = _median_error(localise_windows(rec, smap, times, 50_000_000, track, X, **kw), truth)
    e_v = _median_error(localise_windows(rec, wmap, times, 50_000_000, track, X, **kw), truth)
    # measured: VGICP 13 of 13, 0.024 deg / 2.5 mm; GICP 12 of 13, 0.075 / 5.6
    assert e_v[2] >= e_g[2] and e_v[2] >= 0.9 * len(times), (e_v, e_g)
    assert e_v[0] <= e_g[0] + 0.005 and e_v[1] <= e_g[1] + 0.0005, (e_v, e_g)


def test_first_order_redeskew_shared_with_the_helper_gives_the_same_poses(office_windows):
    """shift_for_deskew with the windows shared with the helper process (workers=2) gives exactly
    the poses it gives alone, and moves them (from a deskew 1 deg / 5 cm off the truth to the truth's;
    a window not shifted would fail the second check)."""
    from evlcal.service.registration import localise_windows, shift_for_deskew

    rec, smap, track, times, t_static_end, truth = office_windows
    X = truth.T_lidar_camera
    h = 50_000_000
    X_a = X @ gtsam.Pose3(gtsam.Rot3.Expmap(np.radians(1.0) * np.array([0.0, 0.6, 0.8])),
                          np.array([0.03, 0.03, -0.03])).matrix()
    rough = localise_windows(rec, smap, times, h, track, X_a, t_static_end=t_static_end, passes="wide",
                             scan_voxel_m=0.15)
    one = shift_for_deskew(rec, smap, rough, h, track, X_a, X, workers=1)
    two = shift_for_deskew(rec, smap, rough, h, track, X_a, X, workers=2)
    assert sum(p.ok for p in rough) >= 0.9 * len(times)
    for r, a, b in zip(rough, one, two):
        assert a.ok == b.ok == r.ok and a.t_k == b.t_k == r.t_k
        np.testing.assert_array_equal(a.T_lidar0_lidark, b.T_lidar0_lidark)
        np.testing.assert_array_equal(a.information, b.information)
        if r.ok:
            assert _error(a.T_lidar0_lidark, r.T_lidar0_lidark)[1] > 1e-6


# ----------------------------------------------------------------------------- the cheaper localisation (issue 7)

@pytest.mark.parametrize("rate", [2.5, 40.0])  # rad/s: 2.5 mrad per 1 ms grid step (series), 40 mrad (closed form)
def test_deskew_along_a_track_undoes_the_rotation_independently_computed(rate):
    """deskew along a RotationTrack of several samples (the per-grid-step path) against GTSAM's own
    rotation for a constant angular velocity (every sample the same omega, so the rotation from
    t_j to t_k is exactly Exp(omega (t_k - t_j)) about the camera centre), points in time order
    and shuffled; and the same as the track's rotations as matrices (``relative``, one Exp per point)."""
    from evlcal.service.registration import RotationTrack

    rng = np.random.default_rng(5)
    X = _pose(rng, 0.5, 0.2)
    omega = rate * np.array([0.48, -0.6, 0.64])
    t_k = 1_700_000_000_000_000_000
    track = RotationTrack(t_k + np.arange(-200, 201, 50, dtype=np.int64) * 1_000_000, np.tile(omega, (9, 1)))
    n = 3000
    P_k = rng.uniform(-8, 8, (n, 3))
    dt_ns = np.sort(rng.integers(-50_000_000, 50_000_000, n))
    meas = np.empty_like(P_k)
    for i in range(n):
        T_ck_cj = gtsam.Pose3(gtsam.Rot3.Expmap(omega * dt_ns[i] * 1e-9), np.zeros(3))
        meas[i] = (gtsam.Pose3(X) * T_ck_cj * gtsam.Pose3(X).inverse()).inverse().transformFrom(P_k[i])
    pts = LidarPoints(meas.astype(np.float32), np.zeros(n), t_k + dt_ns, 0)
    out = deskew(pts, t_k, track, X)
    P32 = pts.xyz.astype(np.float64)  # what the deskew sees (float32 storage)
    exact = np.array([(gtsam.Pose3(X) * gtsam.Pose3(gtsam.Rot3.Expmap(omega * d * 1e-9), np.zeros(3))
                       * gtsam.Pose3(X).inverse()).transformFrom(p) for p, d in zip(P32, dt_ns)])
    np.testing.assert_allclose(out, exact, atol=1e-9)
    assert np.max(np.linalg.norm(P32 - exact, axis=1)) > 0.05  # the rotation is not negligible
    perm = rng.permutation(n)
    np.testing.assert_allclose(deskew(pts[perm], t_k, track, X), exact[perm], atol=1e-9)
    R_x, t_x = X[:3, :3], X[:3, 3]
    ref = np.einsum("nij,nj->ni", track.relative(t_k, pts.t), (P32 - t_x) @ R_x) @ R_x.T + t_x
    np.testing.assert_allclose(out, ref, atol=1e-12)
    np.testing.assert_allclose(track.rotate_relative(t_k, pts.t, P32), np.einsum("nij,nj->ni", track.relative(
        t_k, pts.t), P32), atol=1e-12)


def test_cluster_labels_partition_the_points_by_cell():
    """The covariance's cell clusters: the same partition as np.unique of the cell keys, for a
    compact cloud (dense count) and a sparse one spanning kilometres (the np.unique branch)."""
    from evlcal.service.registration import _cell_labels, _label_sums

    rng = np.random.default_rng(3)
    for q in (rng.uniform(-6, 6, (5000, 3)), np.concatenate([rng.uniform(-6, 6, (500, 3)),
                                                          rng.uniform(-3000, 3000, (500, 3))])):
        g, G = _cell_labels(q, 0.5)
        _, ref = np.unique(np.floor(q / 0.5).astype(np.int64), axis=0, return_inverse=True)
        ref = ref.reshape(-1)
        assert G == ref.max() + 1 and g.min() == 0 and g.max() == G - 1
        # one-to-one between the labellings
        pairs = np.unique(np.stack([g, ref], axis=1), axis=0)
        assert pairs.shape[0] == G
        V = rng.normal(size=(q.shape[0], 6))
        S = _label_sums(g, G, V)
        S_ref = np.zeros((G, 6))
        np.add.at(S_ref, ref, V)
        np.testing.assert_allclose(S[pairs[:, 0]], S_ref[pairs[:, 1]], atol=1e-12)


def test_lidar_windows_read_each_window_once_and_give_the_recordings_points(office_windows):
    """LidarWindows (the calibrator's passes share it): the same windows and half widths as
    window_points on the recording itself, each window read from the recording once however many
    passes ask, and the poses of a pass through it identical."""
    from evlcal.service.registration import LidarWindows, localise_windows, window_points

    rec, smap, track, times, t_static_end, truth = office_windows
    reads = []

    class Counting:  # the recording, counting its point reads
        def points(self, t0, t1):
            reads.append((t0, t1))
            return rec.points(t0, t1)

    lw = LidarWindows(Counting())
    h = 50_000_000
    for _ in range(3):
        for t in times[:5]:
            got, h_got = window_points(lw, int(t), h, smap.config)
            ref, h_ref = window_points(rec, int(t), h, smap.config)
            assert h_got == h_ref and len(got) == len(ref) > 0
            np.testing.assert_array_equal(got.xyz, ref.xyz)
            np.testing.assert_array_equal(got.t, ref.t)
    assert len(reads) == 5
    X = truth.T_lidar_camera
    a = localise_windows(rec, smap, times[:6], h, track, X, t_static_end=t_static_end, passes="wide", scan_voxel_m=0.2)
    b = localise_windows(lw, smap, times[:6], h, track, X, t_static_end=t_static_end, passes="wide", scan_voxel_m=0.2)
    for pa, pb in zip(a, b):
        np.testing.assert_array_equal(pa.T_lidar0_lidark, pb.T_lidar0_lidark)
    assert len(reads) == 6  # the sixth window only


def test_helper_reads_its_windows_from_a_native_file_with_the_same_poses(office_windows, sim_office_file):
    """Through a LidarWindows of a native file the helper process reads the windows it registers
    itself (only their times go through the pipe): the rough pass, the refine from it and the
    first-order shift give exactly the poses of this process alone (workers 1); a file the helper
    cannot open leaves those windows to this process, with the same poses."""
    from evlcal.service.io import open_recording
    from evlcal.service.registration import LidarWindows, localise_windows, shift_for_deskew

    _rec, smap, track, times, t_static_end, truth = office_windows
    lw = LidarWindows(open_recording(sim_office_file[0]))
    assert lw.path == str(sim_office_file[0])
    X, h = truth.T_lidar_camera, 50_000_000
    X_b = X @ gtsam.Pose3(gtsam.Rot3.Expmap([0.004, -0.003, 0.002]), [0.01, -0.01, 0.005]).matrix()

    def passes(workers):
        rough = localise_windows(lw, smap, times, h, track, X, t_static_end=t_static_end, passes="wide",
                                 scan_voxel_m=0.2, chains=2, workers=workers)
        init = [p.T_lidar0_lidark if p.ok else None for p in rough]
        ref = localise_windows(lw, smap, times, h, track, X, t_static_end=t_static_end, initial=init,
                               passes_initial="refine", workers=workers)
        return rough + ref + shift_for_deskew(lw, smap, ref, h, track, X, X_b, workers=workers)

    from evlcal.service import parallel

    one = passes(1)
    h0 = parallel.helper_cpu_s()
    two = passes(2)
    assert parallel.helper_cpu_s() - h0 > 0.1, "the helper process registered no window"
    lw.path = str(sim_office_file[0]) + ".gone"  # as if the helper could not open the file
    three = passes(2)
    assert sum(p.ok for p in one) >= 0.9 * len(one)
    for a, b, c in zip(one, two, three):
        assert a.ok == b.ok == c.ok and a.t_k == b.t_k == c.t_k
        np.testing.assert_array_equal(a.T_lidar0_lidark, b.T_lidar0_lidark)
        np.testing.assert_array_equal(a.information, b.information)
        np.testing.assert_array_equal(a.T_lidar0_lidark, c.T_lidar0_lidark)
