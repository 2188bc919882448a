"""The two-way (windows x edge clusters) covariance of X against the truth of a synthetic scene.

The scene (tests/factor_scene.py) with every edge point misplaced in the static cloud by its own
fixed offset: the same error enters every window that matches the point, a bias shared across
windows.  The window-clustered sandwich assumes windows independent and is overconfident; the
two-way estimate (Cameron, Gelbach & Miller 2011) clusters the rows by edge point as well."""

from __future__ import annotations

import numpy as np
import pytest
from factor_scene import INTR, make_scene, perturb, pose_error

from evlcal.factors.errors import FactorInputError
from evlcal.factors.graph import (
    CalibrationGraph,
    GraphOptions,
    IncrementalCalibrationGraph,
    Window,
    clustered_covariance,
    edge_cluster_labels,
    multiway_covariance,
    score_influences,
)


def _misplaced(scene, sigma_m: float, rng):
    """The scene's windows with each distinct edge point moved by one offset (N(0, sigma_m^2) per
    axis) shared by every window: the associations were made at the true points."""
    keys = {}
    out = []
    for w in scene.windows:
        off = np.array([keys.setdefault(p.tobytes(), sigma_m * rng.normal(size=3)) for p in w.points])
        out.append(Window(w.index, w.t_ns, w.points + off, w.centroids, w.normals, w.lidar_pose,
                          w.lidar_information, w.omega, w.omega_information))
    return out


def _solve(windows, X0):
    g = CalibrationGraph(INTR, GraphOptions(sigma_px=0.5, loss="none"))
    for w in windows:
        g.add_window(w)
    return g.solve(X0)


def test_two_way_clustering_covers_an_edge_point_bias_that_window_clustering_misses():
    nees_w, nees_2 = [], []
    for seed in range(20, 32):
        rng = np.random.default_rng(seed + 1000)
        scene = make_scene(seed, n_windows=12, n_lines=25, pts_per_line=10, outlier_frac=0.0)
        sol = _solve(_misplaced(scene, 0.01, rng), perturb(scene.X, rng, 1.0, 0.02))
        _, _, xi = pose_error(scene.X, sol.X)
        cw = clustered_covariance(sol)
        c2 = clustered_covariance(sol, edge_clusters=edge_cluster_labels)
        nees_w.append(float(xi @ np.linalg.solve(cw, xi)))
        nees_2.append(float(xi @ np.linalg.solve(c2, xi)))
    # measured: mean NEES 206 window-clustered (median 121), 7.3 two-way (median 6.8; chi2(6): 6)
    assert np.mean(nees_w) > 30.0, nees_w
    assert 3.0 < np.mean(nees_2) < 12.0, nees_2


def _window_sandwich(sol):
    """The window-clustered sandwich written directly from the graph (the estimate before the
    two-way one, an independent reference): ``[H^-1 (sum_k s_k s_k^T) H^-1]_XX G / (G - 1)`` with
    ``s_k`` the summed whitened scores ``A^T b`` of window k's factors."""
    import gtsam

    from evlcal.factors.graph import X_KEY

    dim = {k: 3 if gtsam.Symbol(k).chr() == ord("r") else 6 for k in sol.values.keys()}
    keys = [X_KEY] + [k for k in sol.values.keys() if k != X_KEY]
    off = dict(zip(keys, np.cumsum([0] + [dim[k] for k in keys])[:-1]))
    n = sum(dim.values())
    H, scores = np.zeros((n, n)), {}
    for i in range(sol.graph.size()):
        f = sol.graph.at(i)
        A, b = f.linearize(sol.values).jacobian()
        cols = np.concatenate([np.arange(off[k], off[k] + dim[k]) for k in f.keys()])
        H[np.ix_(cols, cols)] += A.T @ A
        w = sol.factor_windows[i] if i < len(sol.factor_windows) else None
        if w is not None:
            scores.setdefault(w, np.zeros(n))[cols] += A.T @ b
    Hinv = np.linalg.inv(H)[:6]
    S = np.array([Hinv @ s for s in scores.values()])
    return S.T @ S * len(scores) / (len(scores) - 1.0)


def test_two_way_equals_window_clustering_without_shared_points():
    # each edge row its own cluster: V_edge and V_window&edge are the same sum, V = V_window
    scene = make_scene(5, n_windows=10, n_lines=20, pts_per_line=8, outlier_frac=0.0)
    sol = _solve(scene.windows, perturb(scene.X, np.random.default_rng(5), 1.0, 0.02))
    inf = score_influences(sol)
    cw = multiway_covariance(inf)
    np.testing.assert_allclose(multiway_covariance(inf, np.arange(inf.edge.shape[0])), cw,
                               atol=1e-12 * np.abs(cw).max())
    # the window term is the window-clustered sandwich of the whole graph (the influences add up)
    ref = _window_sandwich(sol)
    np.testing.assert_allclose(cw, ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())
    np.testing.assert_allclose(clustered_covariance(sol), cw, rtol=1e-9, atol=1e-15)
    # every edge row's point comes from the windows, in order
    assert inf.edge_points.shape == (sum(len(w.points) for w in scene.windows), 3)
    np.testing.assert_array_equal(inf.edge_points, np.concatenate([w.points for w in scene.windows]))
    with pytest.raises(FactorInputError, match="labels for"):
        multiway_covariance(inf, np.zeros(3, np.int64))


def _assert_rows_carry_their_points(inf, built):
    """Each window's edge rows carry the points its factor was built with (``built`` {k: (N,3)}),
    in row order, and the two-way labels group the rows of one edge point across windows."""
    assert sorted(np.unique(inf.edge_window).tolist()) == sorted(built)
    for k, P in built.items():
        np.testing.assert_array_equal(inf.edge_points[inf.edge_window == k], P)
    lab = edge_cluster_labels(inf.edge_points)
    allp = np.concatenate(list(built.values()))
    assert np.unique(lab).size == np.unique(allp, axis=0).shape[0]
    shared = 0
    for g in np.unique(lab):
        rows = lab == g
        assert (inf.edge_points[rows] == inf.edge_points[rows][0]).all()
        # one point per window at most (a window matches each edge point once)
        assert np.unique(inf.edge_window[rows]).size == rows.sum()
        shared += rows.sum() > 1
    return shared


def test_edge_rows_carry_the_points_their_factors_were_built_with():
    # two windows seeing the same lines: most edge points are matched in both
    scene = make_scene(7, n_windows=2, n_lines=12, pts_per_line=6, outlier_frac=0.0)
    w0, w1 = scene.windows
    n_common = len({p.tobytes() for p in w0.points} & {p.tobytes() for p in w1.points})
    assert n_common > 20, n_common
    X0 = perturb(scene.X, np.random.default_rng(7), 1.0, 0.02)
    # batch graph
    sol = _solve(scene.windows, X0)
    assert len(sol.factor_points) == sol.graph.size() == len(sol.factor_windows)
    edge_at = [i for i, p in enumerate(sol.factor_points) if p is not None]
    assert [sol.factor_windows[i] for i in edge_at] == [0, 1]
    assert [sol.graph.at(i).dim() for i in edge_at] == [len(w0.points), len(w1.points)]
    inf = score_influences(sol)
    assert _assert_rows_carry_their_points(inf, {0: w0.points, 1: w1.points}) == n_common
    # iSAM2 graph, window 1's association then replaced by a subset of its rows (the removed
    # factor's slot stays in iSAM2's graph, empty; the new factor comes after the others)
    inc = IncrementalCalibrationGraph(INTR, X0, GraphOptions(sigma_px=0.5, loss="none"))
    for w in scene.windows:
        inc.add_window(w)
    inf = score_influences(inc.solution())
    assert _assert_rows_carry_their_points(inf, {0: w0.points, 1: w1.points}) == n_common
    keep = np.arange(len(w1.points)) % 3 != 0
    inc.replace_association(1, w1.points[keep], w1.centroids[keep], w1.normals[keep])
    sol = inc.solution()
    assert sum(p is not None for p in sol.factor_points) == 2
    inf = score_influences(sol)
    shared = _assert_rows_carry_their_points(inf, {0: w0.points, 1: w1.points[keep]})
    assert 0 < shared < n_common


def test_edge_cluster_labels():
    P = np.array([[0.01, 0.0, 0.0], [0.01, 0.0, 0.0], [0.04, 0.0, 0.0], [0.26, 0.0, 0.0]])
    lab = edge_cluster_labels(P)
    assert lab[0] == lab[1] and len(set(lab.tolist())) == 3
    lab = edge_cluster_labels(P, 0.1)
    assert lab[0] == lab[1] == lab[2] != lab[3]
    with pytest.raises(FactorInputError):
        edge_cluster_labels(P, 0.0)
