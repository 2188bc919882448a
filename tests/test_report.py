"""Report PNGs: drawing on synthetic inputs (fast) and the `evlcal calibrate --report` output on the
simulated office (the calibrated projections lie nearer the event edges than the start's)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from evlcal.clients.report import (WindowView, edge_distance, histogram_figure, overlay_panel, project_visible,
                                   robustness_figure, window_figure)

K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])


def _view(edge_px, shape=(256, 336), u0=-8, v0=-8):
    img = np.zeros(shape, np.float32)
    c = np.rint(edge_px - [u0, v0]).astype(int)
    img[c[:, 1], c[:, 0]] = 5.0
    return WindowView(0, 0, False, img, u0, v0, np.eye(4), edge_px)


def test_edge_distance_is_the_distance_to_the_nearest_edge_pixel():
    rng = np.random.default_rng(0)
    edge_px = np.column_stack([rng.integers(0, 320, 300), rng.integers(0, 240, 300)]).astype(float)
    v = _view(edge_px)
    u = np.column_stack([rng.integers(0, 320, 500), rng.integers(0, 240, 500)]).astype(float)
    brute = np.sqrt(((u[:, None, :] - edge_px[None, :, :]) ** 2).sum(-1)).min(axis=1)
    np.testing.assert_allclose(edge_distance(v, u), brute, atol=0.05)


def test_project_visible_keeps_points_in_front_and_in_view():
    X = np.eye(4)  # camera = LiDAR frame here: points along +z are in front
    P = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0], [5.0, 0.0, 1.0], [0.2, -0.1, 4.0]])
    u, z, idx = project_visible(P, np.eye(4), X, K, 320, 240)
    np.testing.assert_array_equal(idx, [0, 3])
    np.testing.assert_allclose(u, [[160, 120], [170, 115]])
    np.testing.assert_allclose(z, [2.0, 4.0])
    # a wall of occluders at 1 m in front of the far point hides it, not the near one
    g = np.linspace(-0.05, 0.05, 21)
    wall = np.array([[0.05 + a, -0.025 + b, 1.0] for a in g for b in g])
    _, _, idx = project_visible(P, np.eye(4), X, K, 320, 240, occluders=wall)
    assert 3 not in idx


def test_overlay_draws_points_where_they_project():
    edge_px = np.array([[100.0, 100.0]])
    v = _view(edge_px)
    u = np.array([[50.0, 60.0], [200.0, 150.0]])
    img = overlay_panel(v, u, np.array([0.0, 1.0]), 0.0, 1.0, scale=2, title="t")
    strip = 28
    h, w = v.image.shape
    assert img.shape == (h * 2 + strip, w * 2, 3)
    for (x, y) in u:
        px = img[strip + int((y - v.v0) * 2 + 0.5), int((x - v.u0) * 2 + 0.5)]
        assert not (px[0] == px[1] == px[2]), px  # a coloured dot, not grey paper
    # far from any point the image is grey
    px = img[strip + 10, 10]
    assert px[0] == px[1] == px[2]


def test_window_figure_and_histogram_are_legible_sizes():
    v = _view(np.array([[100.0, 100.0], [101.0, 100.0]]))
    fig = window_figure(v, [(np.array([[50.0, 50.0]]), np.array([1.0]), "a"),
                            (np.array([[60.0, 50.0]]), np.array([2.0]), "b")], 0.0, 3.0, "depth (m)", header="h")
    assert fig.shape[0] > 500 and fig.shape[1] > 1300
    rng = np.random.default_rng(1)
    hist = histogram_figure([(rng.uniform(0, 12, 500), "before", (150, 150, 150)),
                             (rng.exponential(0.8, 500), "after", (200, 110, 20))], max_px=12.0, title="x")
    assert hist.shape == (520, 900, 3)
    # the "after" outline colour is drawn, and it is higher on the left (small errors) than on the right
    mask = np.all(hist == (200, 110, 20), axis=2)
    cols = np.flatnonzero(mask.any(axis=0))
    assert cols.size > 50
    top_left = np.flatnonzero(mask[:, 75:200].any(axis=1)).min()
    top_right = np.flatnonzero(mask[:, 600:860].any(axis=1)).min()
    assert top_left < top_right


def test_robustness_figure_marks_failures_red():
    start = np.zeros((3, 6))
    res = np.full((3, 6), 0.1)
    img = robustness_figure(start, res, converged=np.array([True, True, False]), truth_dev=np.full(6, 0.1))
    red = np.all(img == (40, 40, 220), axis=2).sum()
    orange = np.all(img == (0, 140, 255), axis=2).sum()
    assert red > 50 and orange > red  # two converged, one failed, in each of six panels (+ the legend)


# ----------------------------------------------------------------------------- the CLI's report

@pytest.fixture(scope="module")
def cli_run(sim_office_file, tmp_path_factory):
    from calib_run import calibrated_run

    return calibrated_run(sim_office_file, tmp_path_factory)


@pytest.mark.e2e
def test_report_pngs_exist_and_are_not_trivial(cli_run):
    d = cli_run.report_dir
    rep = json.loads((d / "report.json").read_text())
    assert len(rep["windows"]) == 3
    assert "reprojection_histogram.png" in rep["files"]
    for name in rep["files"]:
        img = cv2.imread(str(d / name))
        assert img is not None, name
        assert (d / name).stat().st_size > 20_000, name
        assert img.shape[0] >= 500 and img.shape[1] >= 900, (name, img.shape)
        # many distinct colours: an event image with coloured points, not a blank canvas
        packed = (img[..., 0].astype(np.int32) << 16) | (img[..., 1].astype(np.int32) << 8) | img[..., 2]
        assert len(np.unique(packed)) > 200, name
    assert any(w["holdout"] for w in rep["windows"])


@pytest.mark.e2e
def test_calibrated_points_lie_nearer_the_event_edges(cli_run):
    """Computed from the drawn points and the windows' edge event pixels (brute force), not by eye."""
    rep = json.loads((cli_run.report_dir / "report.json").read_text())
    before_all, after_all = [], []
    for w in rep["windows"]:
        E = np.asarray(w["edge_px"])
        for key, acc in (("u_before", before_all), ("u_after", after_all)):
            U = np.asarray(w[key])
            d = np.empty(len(U))
            for i in range(0, len(U), 256):  # chunks keep the (n, M) distance matrix small
                blk = U[i:i + 256]
                d[i:i + 256] = np.sqrt(((blk[:, None, :] - E[None, :, :]) ** 2).sum(-1)).min(axis=1)
            acc.append(d)
        assert np.mean(after_all[-1] <= 2.0) > np.mean(before_all[-1] <= 2.0), w["k"]
    b, a = np.concatenate(before_all), np.concatenate(after_all)
    assert np.median(a) < np.median(b)
    assert np.mean(a <= 2.0) > np.mean(b <= 2.0) + 0.05
    # and the histogram's numbers: the calibrated matches have the smaller mean error
    h = rep["histogram"]
    assert h["after"]["mean_px"] < h["before"]["mean_px"]
