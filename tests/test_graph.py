"""The calibration graph against a synthetic scene with known X, L_k and R_k
(tests/factor_scene.py: line segments, exact associations plus noise and outliers)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from factor_scene import INTR, Scene, make_scene, perturb, pose_error

from evlcal.factors import (
    X_KEY,
    CalibrationGraph,
    FactorInputError,
    GraphOptions,
    IncrementalCalibrationGraph,
    Window,
    clustered_covariance,
    describe_direction,
    evaluate_windows,
    lidar_key,
    observability_report,
    rotation_key,
    x_information,
)



def _graph(scene: Scene, **opts) -> CalibrationGraph:
    g = CalibrationGraph(INTR, GraphOptions(sigma_px=0.5, **opts))
    for w in scene.windows:
        g.add_window(w)
    return g


def test_batch_recovers_truth_from_2deg_5cm():
    scene = make_scene(1)
    X0 = perturb(scene.X, np.random.default_rng(7), 2.0, 0.05)
    e_rot0, e_tr0, _ = pose_error(scene.X, X0)
    assert e_rot0 > 1.9 and e_tr0 > 0.049
    sol = _graph(scene).solve(X0)
    e_rot, e_tr, xi = pose_error(scene.X, sol.X)
    assert e_rot < 0.05 and e_tr < 0.005, (e_rot, e_tr)
    # within 5 sigma of the reported covariance per axis
    sd = np.sqrt(np.diag(sol.covariance))
    assert np.all(np.abs(xi) < 5 * sd), (xi, sd)
    assert sol.covariance_from_marginals
    assert not sol.observability.ill_conditioned, sol.observability.summary()
    # the dense Schur complement of the whole Hessian is GTSAM's marginal information of X
    np.testing.assert_allclose(sol.observability.information @ sol.covariance, np.eye(6), atol=1e-6)
    graph, _, _ = _graph(scene).build(X0)
    dense = x_information(graph, sol.values)
    np.testing.assert_allclose(dense, sol.observability.information, rtol=1e-6, atol=1e-6 * np.abs(dense).max())
    # LiDAR poses and camera rotations are refined towards the truth
    for k in (0, 5, 9):
        Lk = gtsam.Pose3(sol.lidar_poses[k])
        assert np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(scene.L[k].rotation().between(Lk.rotation())))) < 0.1
        Rk = gtsam.Rot3(sol.camera_rotations[k])
        assert np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(scene.R[k].between(Rk)))) < 0.2
    # the reprojection statistics see the injected noise (0.5 px, mean |N(0, 0.5)| = 0.4) plus outliers
    assert sol.reprojection.n_points == sum(len(w.points) for w in scene.windows)
    assert 0.3 < sol.reprojection.median_px < 0.45
    assert sol.error_final < sol.error_initial
    assert all(v == 0 for v in sol.behind_camera.values())


def test_solution_marginals_computed_on_first_read_are_gtsams():
    """A batch solution's covariance is read lazily: when read it is GTSAM's marginal of X at the
    solution, and the errors are the graph's own (LM's, not recomputed: the same numbers)."""
    scene = make_scene(3)
    X0 = perturb(scene.X, np.random.default_rng(8), 1.0, 0.03)
    sol = _graph(scene).solve(X0)
    assert "covariance" not in sol.__dict__  # not computed yet
    ref = np.asarray(gtsam.Marginals(sol.graph, sol.values).marginalCovariance(X_KEY))
    np.testing.assert_allclose(sol.covariance, 0.5 * (ref + ref.T), rtol=1e-12, atol=0)
    assert sol.covariance_from_marginals and not sol.observability.ill_conditioned
    _, _, xi = pose_error(scene.X, sol.X)
    assert np.all(np.abs(xi) < 5 * np.sqrt(np.diag(sol.covariance)))
    assert sol.error_final == sol.graph.error(sol.values)
    graph, values, _ = _graph(scene).build(X0)
    assert sol.error_initial == graph.error(values)
    assert sol.to_dict()["status"] == "ok"


def test_nees_over_seeds_is_consistent():
    nees, rot_err = [], []
    for seed in range(10, 18):
        scene = make_scene(seed, n_windows=8, n_lines=25, pts_per_line=10)
        X0 = perturb(scene.X, np.random.default_rng(seed + 100), 2.0, 0.05)
        sol = _graph(scene).solve(X0)
        _, _, xi = pose_error(scene.X, sol.X)
        nees.append(float(xi @ np.linalg.solve(sol.covariance, xi)))
        rot_err.append(np.degrees(np.linalg.norm(xi[:3])))
    # mean of chi2(6) over 8 draws: 6 +- 1.2 (1 sigma); the loose band allows the robust
    # loss's conservative weights and a little bias
    assert 2.0 < np.mean(nees) < 12.0, nees
    assert max(rot_err) < 0.05, rot_err


def test_nees_without_outliers_and_plain_loss_is_chi2_6():
    # the Gaussian case: Marginals' covariance should match the spread of the estimate
    nees = []
    for seed in range(10, 26):
        scene = make_scene(seed, n_windows=8, n_lines=25, pts_per_line=10, outlier_frac=0.0)
        X0 = perturb(scene.X, np.random.default_rng(seed + 100), 2.0, 0.05)
        sol = _graph(scene, loss="none").solve(X0)
        _, _, xi = pose_error(scene.X, sol.X)
        nees.append(float(xi @ np.linalg.solve(sol.covariance, xi)))
    # mean of 16 chi2(6) draws: 6 +- 0.87 (1 sigma)
    assert 4.0 < np.mean(nees) < 8.5, nees


def test_outliers_matter_without_robust_loss():
    scene = make_scene(3, outlier_frac=0.15)
    X0 = perturb(scene.X, np.random.default_rng(3), 2.0, 0.05)
    robust = _graph(scene).solve(X0)
    plain = _graph(scene, loss="none").solve(X0)
    e_r, e_t, _ = pose_error(scene.X, robust.X)
    p_r, p_t, _ = pose_error(scene.X, plain.X)
    assert e_r < 0.05 and e_t < 0.005
    assert p_r + 100 * p_t > 2 * (e_r + 100 * e_t), ((e_r, e_t), (p_r, p_t))


def test_freeze_and_staged_solve():
    scene = make_scene(4)
    X0 = perturb(scene.X, np.random.default_rng(4), 5.0, 0.2)
    g = _graph(scene)
    rot_only = g.solve(X0, freeze="translation")
    np.testing.assert_allclose(rot_only.X.translation(), X0.translation(), atol=1e-5)
    assert pose_error(scene.X, rot_only.X)[0] < pose_error(scene.X, X0)[0]
    # translation alone, from the true rotation: recovers the translation, rotation untouched
    Xr = gtsam.Pose3(scene.X.rotation(), X0.translation())
    tr_only = g.solve(Xr, freeze="rotation")
    np.testing.assert_allclose(tr_only.X.rotation().matrix(), Xr.rotation().matrix(), atol=1e-5)
    assert pose_error(scene.X, tr_only.X)[1] < 0.01
    staged = g.solve_staged(X0)
    assert [s[0] for s in staged.stages] == ["rotation", "translation", "all"]
    e_rot, e_tr, _ = pose_error(scene.X, staged.X)
    assert e_rot < 0.05 and e_tr < 0.005, (e_rot, e_tr)


def test_isam2_matches_batch():
    scene = make_scene(5)
    X0 = perturb(scene.X, np.random.default_rng(5), 2.0, 0.05)
    # both carry the same default weak prior on X at X0
    inc = IncrementalCalibrationGraph(INTR, X0, GraphOptions(sigma_px=0.5))
    for w in scene.windows:
        inc.add_window(w)
    inc.update(5)
    batch = _graph(scene).solve(X0)
    d_rot, d_tr, _ = pose_error(batch.X, inc.estimate())
    assert d_rot < 1e-3 and d_tr < 1e-4, (d_rot, d_tr)
    np.testing.assert_allclose(inc.covariance(), batch.covariance, rtol=0.02, atol=1e-12)
    e_rot, e_tr, _ = pose_error(scene.X, inc.estimate())
    assert e_rot < 0.05 and e_tr < 0.005
    sol = inc.solution()
    assert not sol.observability.ill_conditioned
    # re-association: swapping a window's rows for the same rows leaves the answer in place
    w = scene.windows[3]
    inc.replace_association(3, w.points, w.centroids, w.normals)
    d_rot, d_tr, _ = pose_error(batch.X, inc.estimate())
    assert d_rot < 1e-3 and d_tr < 1e-4


def test_degenerate_parallel_edges_flagged_and_named():
    # all edges vertical in lidar0 and the rig only yaws about the vertical: sliding the
    # camera along the vertical (camera y, since camera y = -LiDAR z) changes no residual
    scene = make_scene(6, parallel=True, yaw_only=True)
    X0 = perturb(scene.X, np.random.default_rng(6), 1.0, 0.02)
    sol = _graph(scene).solve(X0)
    obs = sol.observability
    assert obs.ill_conditioned, obs.summary()
    weakest = obs.weak_directions[0]
    v_true = scene.X.rotation().matrix().T @ np.array([0.0, 0.0, 1.0])  # LiDAR vertical in the camera frame
    assert abs(weakest.vector[3:] @ v_true) > 0.95
    assert "translation along camera y" in obs.summary()
    assert [w.name for w in obs.weak_directions] == ["translation along camera y"]
    # the weak prior keeps the unconstrained direction near its start (no wandering off)
    assert pose_error(scene.X, sol.X)[1] < 0.03
    assert obs.std_translation_m[1] > 0.5  # about the prior sigma (1 m), honestly huge
    # the well-conditioned scene of the same size is not flagged
    good = _graph(make_scene(6)).solve(X0)
    assert not good.observability.ill_conditioned, good.observability.summary()


def test_degenerate_without_prior_falls_back_to_dense_information():
    scene = make_scene(6, parallel=True, yaw_only=True, n_windows=6)
    X0 = perturb(scene.X, np.random.default_rng(16), 1.0, 0.02)
    sol = _graph(scene, x_prior_sigmas=None).solve(X0)
    obs = sol.observability
    assert obs.ill_conditioned
    assert obs.weak_directions[0].name == "translation along camera y"
    # whether or not GTSAM's Marginals could factor the (near-)singular system, the weak
    # direction's variance is reported as enormous, never as a confident number
    assert obs.std_translation_m[1] > 1.0
    assert np.all(np.linalg.eigvalsh(sol.covariance) > 0)


def test_observability_rules_on_constructed_information():
    # geometry rule: one direction 1e5 times weaker than the rest (length scale 1 m)
    info = np.diag([1e6] * 5 + [10.0])
    rep = observability_report(info, np.linalg.inv(info), 1.0)
    assert rep.ill_conditioned and rep.condition_number == pytest.approx(1e5)
    assert [(w.name, w.reason) for w in rep.weak_directions] == [("translation along camera z", "geometry")]
    assert rep.weak_directions[0].translation_m == pytest.approx(10.0**-0.5)
    assert rep.weak_directions[0].rotation_deg == pytest.approx(0.0, abs=1e-9)
    # a milder 1e3 condition is not weak by geometry, but the 0.32 m std along camera z
    # still trips the absolute tolerance (0.1 m)
    info = np.diag([1e4] * 5 + [10.0])
    rep = observability_report(info, np.linalg.inv(info), 1.0)
    assert [(w.name, w.reason) for w in rep.weak_directions] == [("translation along camera z", "uncertainty")]
    # uncertainty rule only: isotropic but 1.7 deg rotation std, 3 cm translation std
    sr, st = np.radians(1.7), 0.03
    cov = np.diag([sr**2] * 3 + [st**2] * 3)
    rep = observability_report(np.linalg.inv(cov), cov, 1.0)
    assert rep.condition_number < 10
    assert sorted(w.name for w in rep.weak_directions if w.reason == "uncertainty") == [
        "rotation about camera x", "rotation about camera y", "rotation about camera z"]
    assert all(w.rotation_deg == pytest.approx(1.7) for w in rep.weak_directions)
    np.testing.assert_allclose(rep.std_rotation_deg, 1.7)
    np.testing.assert_allclose(rep.std_translation_m, 0.03)
    # comfortably constrained: nothing weak
    cov = np.diag([np.radians(0.05) ** 2] * 3 + [0.005**2] * 3)
    assert not observability_report(np.linalg.inv(cov), cov, 5.0).ill_conditioned


def test_describe_direction_words():
    assert describe_direction([0, 0, 0, 0, -1, 0]) == "translation along camera y"
    assert describe_direction([0.8, 0, 0, 0, 0.6, 0]) == "0.80 rotation about camera x + 0.60 translation along camera y"
    assert describe_direction([-0.8, 0, 0, 0, 0.6, 0]) == "0.80 rotation about camera x - 0.60 translation along camera y"


def test_bad_window_inputs_are_named():
    scene = make_scene(8, n_windows=2)
    w = scene.windows[0]
    with pytest.raises(FactorInputError, match="centroids"):
        Window(0, 0, w.points, w.centroids[:-1], w.normals, w.lidar_pose)
    with pytest.raises(FactorInputError, match="lidar_information.*positive definite"):
        Window(0, 0, w.points, w.centroids, w.normals, w.lidar_pose, lidar_information=-np.eye(6))
    with pytest.raises(FactorInputError, match="omega"):
        Window(0, 0, w.points, w.centroids, w.normals, w.lidar_pose, omega=np.zeros(3))
    bad = w.points.copy()
    bad[2, 1] = np.nan
    with pytest.raises(FactorInputError, match="points.*nan"):
        Window(0, 0, bad, w.centroids, w.normals, w.lidar_pose)
    with pytest.raises(FactorInputError, match="no windows"):
        CalibrationGraph(INTR).solve(scene.X)
    with pytest.raises(FactorInputError, match="freeze"):
        _graph(scene).solve(scene.X, freeze="scale")


def test_fixed_lidar_poses_without_information():
    # lidar_information=None holds L_k constant (factor on X alone), here at the truth
    scene = make_scene(9, n_windows=6)
    g = CalibrationGraph(INTR, GraphOptions(sigma_px=0.5))
    for w, L in zip(scene.windows, scene.L):
        g.add_window(Window(w.index, w.t_ns, w.points, w.centroids, w.normals, L.matrix(), None,
                            w.omega, w.omega_information))
    X0 = perturb(scene.X, np.random.default_rng(9), 2.0, 0.05)
    sol = g.solve(X0)
    graph, values, _ = g.build(X0)
    assert not values.exists(lidar_key(0)) and values.exists(rotation_key(0)) and values.exists(X_KEY)
    e_rot, e_tr, _ = pose_error(scene.X, sol.X)
    assert e_rot < 0.05 and e_tr < 0.005, (e_rot, e_tr)


def test_windows_without_associations_and_json_summary():
    import json

    scene = make_scene(12, n_windows=6)
    empty = scene.windows[2]
    g = CalibrationGraph(INTR, GraphOptions(sigma_px=0.5))
    for w in scene.windows:
        if w.index == 2:
            w = Window(2, w.t_ns, np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), w.lidar_pose,
                       w.lidar_information, w.omega, w.omega_information)
        g.add_window(w)
    X0 = perturb(scene.X, np.random.default_rng(12), 2.0, 0.05)
    sol = g.solve(X0)
    assert 2 not in sol.residuals and 2 in sol.lidar_poses and 2 in sol.camera_rotations
    e_rot, e_tr, _ = pose_error(scene.X, sol.X)
    assert e_rot < 0.05 and e_tr < 0.005
    d = json.loads(json.dumps(sol.to_dict()))
    np.testing.assert_allclose(np.array(d["T_lidar_camera"]), sol.T_lidar_camera)
    q = np.array(d["quaternion_wxyz"])
    assert abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(gtsam.Rot3.Quaternion(*q).matrix(), sol.T_lidar_camera[:3, :3], atol=1e-12)
    assert d["status"] == "ok" and d["windows_used"] == 6 and d["windows_with_edges"] == 5
    assert d["ppre_px"] == pytest.approx(sol.reprojection.ppre_px)
    # incremental: a window first added without rows, then given its association
    inc = IncrementalCalibrationGraph(INTR, X0, GraphOptions(sigma_px=0.5))
    for w in scene.windows:
        if w.index == 2:
            w = Window(2, w.t_ns, np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), w.lidar_pose,
                       w.lidar_information, w.omega, w.omega_information)
        inc.add_window(w)
    inc.replace_association(2, empty.points, empty.centroids, empty.normals)
    inc.update(3)
    full = _graph(scene).solve(X0)
    d_rot, d_tr, _ = pose_error(full.X, inc.estimate())
    assert d_rot < 1e-3 and d_tr < 1e-4, (d_rot, d_tr)


def test_motion_alone_recovers_extrinsic_rotation_and_flags_translation():
    # no edge rows at all: GICP rotations + CMax angular velocities through the hand-eye and
    # between factors determine R_X (AX = XB); the translation is left to the weak prior
    scene = make_scene(13, n_windows=10, omega_sigma=0.002)
    g = CalibrationGraph(INTR, GraphOptions(sigma_px=0.5, hand_eye_sigma_rad=2e-4))
    for w in scene.windows:
        g.add_window(Window(w.index, w.t_ns, np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), w.lidar_pose,
                            w.lidar_information, w.omega, w.omega_information))
    X0 = perturb(scene.X, np.random.default_rng(13), 3.0, 0.05)
    sol = g.solve(X0)
    e_rot, _, xi = pose_error(scene.X, sol.X)
    assert e_rot < 0.6, e_rot
    assert np.all(sol.observability.std_rotation_deg < 0.4)
    # consistent with its covariance (chi2(3) 99.9 % point: 16.3)
    assert xi[:3] @ np.linalg.solve(sol.covariance[:3, :3], xi[:3]) < 16.3
    np.testing.assert_allclose(sol.X.translation(), X0.translation(), atol=1e-6)
    obs = sol.observability
    assert obs.ill_conditioned
    # the three translation directions (any basis of them: the weak prior is isotropic)
    geo = [w for w in obs.weak_directions if w.reason == "geometry"]
    assert len(geo) == 3 and all("rotation" not in w.name for w in geo), [w.name for w in geo]
    assert np.linalg.matrix_rank(np.array([w.vector[3:] for w in geo]), tol=0.5) == 3
    assert all(w.translation_m > 0.5 for w in geo)


def test_camera_rotation_prior_anchors_the_rotation_chain():
    # anchoring R_0 to cam0 (known here: the scene's truth) adds absolute hand-eye information
    # and pins the chain's gauge
    scene = make_scene(13, n_windows=10, omega_sigma=0.002)
    X0 = perturb(scene.X, np.random.default_rng(13), 3.0, 0.05)
    sols = []
    for anchored in (False, True):
        g = CalibrationGraph(INTR, GraphOptions(sigma_px=0.5, hand_eye_sigma_rad=2e-4))
        for w in scene.windows:
            extra = {}
            if anchored and w.index == 0:
                extra = dict(camera_rotation=scene.R[0].matrix(), camera_rotation_information=np.eye(3) * 1e-4**-2)
            g.add_window(Window(w.index, w.t_ns, np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), w.lidar_pose,
                                w.lidar_information, w.omega, w.omega_information, **extra))
        sols.append(g.solve(X0))
    free, anchored = sols
    # (a modest gain here: R_0 is a 0.17 rad rotation, so it adds about one more axis pair)
    assert np.trace(anchored.covariance[:3, :3]) < 0.9 * np.trace(free.covariance[:3, :3])
    np.testing.assert_allclose(anchored.camera_rotations[0], scene.R[0].matrix(), atol=1e-3)
    _, _, xi = pose_error(scene.X, anchored.X)
    assert xi[:3] @ np.linalg.solve(anchored.covariance[:3, :3], xi[:3]) < 16.3
    with pytest.raises(FactorInputError, match="camera_rotation_information needs"):
        w = scene.windows[0]
        Window(0, 0, w.points, w.centroids, w.normals, w.lidar_pose, camera_rotation_information=np.eye(3))


def test_evaluate_windows_at_truth_and_held_out_ppre():
    from evlcal.factors import reprojection_stats

    scene = make_scene(14, n_windows=8, outlier_frac=0.0)
    fit, held = scene.windows[:6], scene.windows[6:]
    g = CalibrationGraph(INTR, GraphOptions(sigma_px=0.5))
    for w in fit:
        g.add_window(w)
    X0 = perturb(scene.X, np.random.default_rng(14), 2.0, 0.05)
    sol = g.solve(X0)
    # at the true X and true L_k the residuals are exactly the injected noise (sigma 0.5 px)
    truth = evaluate_windows(scene.windows, scene.X, INTR, lidar_poses={k: L for k, L in enumerate(scene.L)})
    d = np.concatenate([v[0] for v in truth.values()])
    assert 0.45 < np.std(d) < 0.55
    # held-out windows (their GICP poses): the solution beats the start, and is near the noise floor
    before = reprojection_stats(evaluate_windows(held, X0, INTR).values())
    after = reprojection_stats(evaluate_windows(held, sol.X, INTR).values())
    assert after.rmse_px < 0.2 * before.rmse_px
    assert after.rmse_px < 1.0


def test_isam2_unconstrained_first_window_is_a_clear_error():
    scene = make_scene(15, n_windows=2)
    w = scene.windows[0]
    inc = IncrementalCalibrationGraph(INTR, scene.X, GraphOptions(x_prior_sigmas=None))
    with pytest.raises(FactorInputError, match="iSAM2 failed while adding window 0: Indeterminate"):
        inc.add_window(Window(0, w.t_ns, np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), w.lidar_pose,
                              w.lidar_information, w.omega, w.omega_information))
    with pytest.raises(FactorInputError, match="no window added"):
        IncrementalCalibrationGraph(INTR, scene.X).estimate()


def test_clustered_covariance_survives_residuals_correlated_within_windows():
    # a 2 px bias shared by all rows of a window (random per window): Marginals, which
    # assumes independent rows, is overconfident; the window-clustered sandwich is not
    nees_m, nees_c = [], []
    for seed in range(10, 18):
        scene = make_scene(seed, n_windows=12, n_lines=25, pts_per_line=10, outlier_frac=0.0, window_bias_px=2.0)
        X0 = perturb(scene.X, np.random.default_rng(seed + 100), 2.0, 0.05)
        sol = _graph(scene, loss="none").solve(X0)
        _, _, xi = pose_error(scene.X, sol.X)
        nees_m.append(float(xi @ np.linalg.solve(sol.covariance, xi)))
        nees_c.append(float(xi @ np.linalg.solve(clustered_covariance(sol), xi)))
    assert np.mean(nees_m) > 30, nees_m
    # a 12-window estimate of a 6x6 covariance is itself noisy, which inflates NEES above 6
    assert 3.0 < np.mean(nees_c) < 16.0, nees_c
    # without correlation the two agree in size (within the clustered estimate's noise)
    scene = make_scene(10, n_windows=12, n_lines=25, pts_per_line=10, outlier_frac=0.0)
    sol = _graph(scene, loss="none").solve(perturb(scene.X, np.random.default_rng(1), 2.0, 0.05))
    ratio = np.trace(clustered_covariance(sol)[:3, :3]) / np.trace(sol.covariance[:3, :3])
    assert 0.3 < ratio < 3.0, ratio
    # incremental solutions carry their factor-to-window map too
    inc = IncrementalCalibrationGraph(INTR, scene.X, GraphOptions(sigma_px=0.5, loss="none"))
    for w in scene.windows:
        inc.add_window(w)
    inc.update(3)
    np.testing.assert_allclose(clustered_covariance(inc.solution()), clustered_covariance(sol), rtol=0.05,
                               atol=1e-3 * np.abs(clustered_covariance(sol)).max())


def _offset_scene(seed: int, o_true, n_windows: int = 10):
    """make_scene's windows with their event edges shifted by the edge offsets ``o_true`` (px):
    row i's centroid moved by ``a_i . o_true`` along its normal (a_i = [s, sign(p) s], the
    calibrator's lag and dark-side regressors, random here)."""
    from dataclasses import replace

    scene = make_scene(seed, n_windows=n_windows, outlier_frac=0.0)
    rng = np.random.default_rng(seed + 50)
    shifted = []
    for w in scene.windows:
        s = rng.choice([-1.0, 1.0], len(w.points))
        A = np.c_[s, rng.choice([-1.0, 1.0], len(w.points)) * s]
        shifted.append(replace(w, centroids=w.centroids - (A @ np.asarray(o_true))[:, None] * w.normals,
                               offset_design=A))
    return scene, shifted


def _without_offset(values):
    from evlcal.factors import EDGE_OFFSET_KEY

    v = gtsam.Values(values)
    v.erase(EDGE_OFFSET_KEY)
    return v


def test_edge_offsets_are_estimated_with_the_extrinsic():
    o_true = np.array([0.4, -0.25])
    scene, windows = _offset_scene(21, o_true)
    X0 = perturb(scene.X, np.random.default_rng(3), 1.0, 0.03)
    g = CalibrationGraph(INTR, GraphOptions(sigma_px=0.5), edge_offset=(np.zeros(2), np.array([1.0, 0.5])))
    for w in windows:
        g.add_window(w)
    sol = g.solve(X0)
    assert np.all(np.abs(sol.edge_offset - o_true) < 0.02), sol.edge_offset
    e_rot, e_tr, xi = pose_error(scene.X, sol.X)
    assert e_rot < 0.05 and e_tr < 0.005, (e_rot, e_tr)
    # the residuals of the solution include the offsets: the injected noise alone (0.5 px)
    assert 0.3 < sol.reprojection.median_px < 0.45
    truth = evaluate_windows(windows, scene.X, INTR, lidar_poses={k: L for k, L in enumerate(scene.L)},
                             edge_offset=o_true)
    assert 0.45 < np.std(np.concatenate([v[0] for v in truth.values()])) < 0.55
    # without them the unexplained shifts spread the residuals
    from dataclasses import replace

    g0 = CalibrationGraph(INTR, GraphOptions(sigma_px=0.5))
    for w in windows:
        g0.add_window(replace(w, offset_design=None))
    assert g0.solve(X0).reprojection.median_px > sol.reprojection.median_px + 0.05
    # the offsets are nuisance variables of X's covariance: X's information can only shrink with them
    # (the same rows, no robust weights: the Schur complement of a larger system)
    info = []
    for design in (True, False):
        gi = CalibrationGraph(INTR, GraphOptions(sigma_px=0.5, loss="none"),
                              edge_offset=(np.zeros(2), np.array([1.0, 0.5])))
        for w in windows:
            gi.add_window(w if design else replace(w, offset_design=None))
        graph, _, _ = gi.build(sol.X)
        info.append(x_information(graph, sol.values if design else _without_offset(sol.values)))
    assert np.all(np.linalg.eigvalsh(info[1] - info[0]) > -1e-9 * np.abs(info[1]).max())
    # the sandwich covariance runs over the offset variable too (it is in no window's cluster)
    cov = clustered_covariance(sol)
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) >= 0)


def test_edge_offset_inputs_are_checked():
    scene, windows = _offset_scene(22, [0.0, 0.0], n_windows=2)
    with pytest.raises(FactorInputError, match="no edge_offset"):
        CalibrationGraph(INTR).add_window(windows[0])
    with pytest.raises(FactorInputError, match="1 edge offsets"):
        CalibrationGraph(INTR, edge_offset=([0.0], [1.0])).add_window(windows[0])
    with pytest.raises(FactorInputError, match="positive sigmas"):
        CalibrationGraph(INTR, edge_offset=([0.0, 0.0], [1.0, 0.0]))
    with pytest.raises(FactorInputError, match="offset_design"):
        Window(0, 0, np.zeros((3, 3)) + 5, np.zeros((3, 2)), np.ones((3, 2)), gtsam.Pose3(), offset_design=np.zeros((2, 2)))
    with pytest.raises(FactorInputError, match="batch graphs only"):
        IncrementalCalibrationGraph(INTR, scene.X).add_window(windows[0])
    with pytest.raises(FactorInputError, match="edge_offset"):
        evaluate_windows(windows, scene.X, INTR)
