"""Point-to-edge association against exact synthetic geometry."""

import gtsam
import numpy as np

from evlcal.service.association import AssociationConfig, associate, camera_points, project_pinhole

K = np.array([[250.0, 0, 173.0], [0, 250.0, 130.0], [0, 0, 1]])
W, H = 346, 260


def _scene(rng, n_seg=30):
    """Line segments 3-6 m in front of a camera looking along LiDAR +x (nominal extrinsic)."""
    a = np.stack([rng.uniform(3, 6, n_seg), rng.uniform(-2, 2, n_seg), rng.uniform(-1.5, 1.5, n_seg)], 1)
    d = rng.normal(0, 1, (n_seg, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    s = np.linspace(0, 0.8, 80)
    pts = (a[:, None, :] + s[None, :, None] * d[:, None, :]).reshape(-1, 3)
    dirs = np.repeat(d, s.size, axis=0)
    return pts, dirs


def _nominal():
    X = np.eye(4)  # T_lidar_camera: camera z = lidar x, camera x = -lidar y, camera y = -lidar z
    X[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    X[:3, 3] = [0.05, -0.02, 0.03]
    return X


def _events_of(pts, L, X, rng, noise=0.3):
    u = project_pinhole(camera_points(pts, L, X), K)
    u = u + rng.normal(0, noise, u.shape)
    ok = (u[:, 0] > 0) & (u[:, 0] < W - 1) & (u[:, 1] > 0) & (u[:, 1] < H - 1)
    return u[ok]


def test_true_pose_gives_small_residuals_and_normals_across_the_edge():
    rng = np.random.default_rng(0)
    pts, dirs = _scene(rng)
    X, L = _nominal(), gtsam.Pose3(gtsam.Rot3.Expmap([0.05, -0.1, 0.02]), [0.1, 0, 0.05]).matrix()
    ev = _events_of(pts, L, X, rng)
    a = associate(pts[::4], dirs[::4], ev, K, W, H, L, X)
    assert len(a) > 0.5 * (pts.shape[0] // 4) * 0.5
    assert np.median(np.abs(a.residual)) < 0.3
    # the normal is perpendicular to the projected 3D edge direction
    p2 = project_pinhole(camera_points(pts[::4][a.index] + 0.05 * dirs[::4][a.index], L, X), K) - a.u
    p2 /= np.linalg.norm(p2, axis=1, keepdims=True)
    assert np.median(np.abs(np.einsum("ij,ij->i", p2, a.n))) < 0.05


def test_wrong_extrinsic_gives_larger_residuals():
    rng = np.random.default_rng(1)
    pts, dirs = _scene(rng)
    X, L = _nominal(), np.eye(4)
    ev = _events_of(pts, L, X, rng)
    X_bad = X @ gtsam.Pose3(gtsam.Rot3.Expmap(np.radians([0.5, 0.4, 0.0])), [0.0, 0.0, 0.0]).matrix()
    good = associate(pts, dirs, ev, K, W, H, L, X)
    bad = associate(pts, dirs, ev, K, W, H, L, X_bad)
    assert np.median(np.abs(bad.residual)) > 3 * np.median(np.abs(good.residual))


def test_hidden_points_are_culled_by_the_zbuffer():
    rng = np.random.default_rng(2)
    pts, dirs = _scene(rng)
    X, L = _nominal(), np.eye(4)
    ev = _events_of(pts, L, X, rng)
    # a dense wall at x = 2 m covering the left half of the view (lidar +y is camera -x)
    wall = np.stack([np.full(200_000, 2.0), rng.uniform(0.0, 3.0, 200_000), rng.uniform(-2, 2, 200_000)], 1)
    a_free = associate(pts, dirs, ev, K, W, H, L, X)
    a_occ = associate(pts, dirs, ev, K, W, H, L, X, occluders_lidar0=wall)
    hidden_truth = camera_points(pts, L, X)[:, 0] < camera_points(np.array([[2.0, 0.0, 0.0]]), L, X)[0, 0] - 0.1
    assert a_occ.counts["hidden"] > 0
    # nothing that is behind the wall survives, and points clearly in the open half do
    assert not np.any(hidden_truth[a_occ.index] & (pts[a_occ.index, 1] > 0.3))
    assert np.sum(pts[a_occ.index, 1] < -0.3) >= 0.9 * np.sum(pts[a_free.index, 1] < -0.3)


def test_direction_disagreement_is_rejected():
    rng = np.random.default_rng(3)
    pts, dirs = _scene(rng)
    X, L = _nominal(), np.eye(4)
    ev = _events_of(pts, L, X, rng)
    wrong = np.cross(dirs, np.array([1.0, 0, 0]))  # perpendicular-ish directions
    wrong /= np.maximum(np.linalg.norm(wrong, axis=1, keepdims=True), 1e-9)
    a = associate(pts, wrong, ev, K, W, H, L, X, AssociationConfig(max_angle_deg=20))
    b = associate(pts, dirs, ev, K, W, H, L, X, AssociationConfig(max_angle_deg=20))
    assert a.counts["direction_disagrees"] > 0.3 * b.counts["matched"]
    assert len(a) < 0.7 * len(b)


def test_event_lag_compensation_moves_centroids_along_the_flow():
    """Events that trail the edges by 0.5 px along the image motion: with lag_px=0.5 and the
    window's omega the residuals return to zero; without it they are biased by ~0.5 px."""
    from evlcal.service.association import image_flow

    rng = np.random.default_rng(4)
    pts, dirs = _scene(rng)
    X, L = _nominal(), np.eye(4)
    omega = np.array([0.2, 1.5, -0.3])  # rad/s, camera frame
    p_c = camera_points(pts, L, X)
    u = project_pinhole(p_c, K)
    f = image_flow(p_c, omega, K)
    u_lag = u - 0.5 * f / np.linalg.norm(f, axis=1, keepdims=True)  # trailing along the motion
    ok = (u_lag[:, 0] > 0) & (u_lag[:, 0] < W - 1) & (u_lag[:, 1] > 0) & (u_lag[:, 1] < H - 1)
    ev = u_lag[ok]
    plain = associate(pts, dirs, ev, K, W, H, L, X)
    comp = associate(pts, dirs, ev, K, W, H, L, X, omega=omega, lag_px=0.5)
    s_plain = np.sign(np.einsum("ij,ij->i", plain.n, f[plain.index])) * plain.residual
    assert np.median(s_plain) > 0.2  # biased along the flow
    assert np.median(np.abs(comp.residual)) < 0.5 * np.median(np.abs(plain.residual))


def test_box_count_never_undercounts_the_pixels_within_the_radius():
    """The kNN pre-filter (EventIndex.count_in_box) may only reject a point that truly has fewer
    than m edge pixels within the gate: brute-force counts, queries inside, on the rim of and far
    outside the pixels' extent, radii of the rounds' gates and the widened first gate."""
    from evlcal.service.association import EventIndex

    rng = np.random.default_rng(5)
    px = np.concatenate([rng.uniform([-3, -3], [W + 3, H + 3], (3000, 2)),
                         np.stack([np.linspace(10, 300, 600), 0.3 * np.linspace(10, 300, 600) + 40], 1)])
    idx = EventIndex(px)
    q = np.concatenate([rng.uniform([-60, -60], [W + 60, H + 60], (4000, 2)), px[:200] + rng.normal(0, 0.5, (200, 2))])
    for r in (3.0, 6.0, 12.0, 48.0):
        box = idx.count_in_box(q, r)
        within = (np.linalg.norm(q[:, None, :] - px[None, :, :], axis=2) <= r).sum(axis=1)
        assert np.all(box >= within)
        assert np.mean(box) < 2.0 * np.mean(within) + 1  # and it is a useful bound (box / disc area 4/pi)


def test_the_prefilter_keeps_every_association():
    """associate() with the box pre-filter gives what a kNN query of every in-view point gives."""
    from evlcal.service import association as A

    rng = np.random.default_rng(6)
    pts, dirs = _scene(rng)
    X, L = _nominal(), np.eye(4)
    ev = _events_of(pts, L, X, rng)
    X_off = X @ gtsam.Pose3(gtsam.Rot3.Expmap(np.radians([0.3, -0.2, 0.1])), [0.01, -0.02, 0.0]).matrix()
    for gate in (3.0, 8.0):
        cfg = AssociationConfig(gate_px=gate)
        a = associate(pts, dirs, A.EventIndex(ev), K, W, H, L, X_off, cfg)
        # the reference: the same association with a pre-filter that rejects nothing
        idx = A.EventIndex(ev)
        idx.count_in_box = lambda q, r: np.full(len(q), 10**9)
        b = associate(pts, dirs, idx, K, W, H, L, X_off, cfg)
        assert len(a) > 50
        np.testing.assert_array_equal(a.index, b.index)
        np.testing.assert_array_equal(a.residual, b.residual)
        assert a.counts == b.counts
