"""Edge extraction from the static cloud: virtual image, Canny, depth priority, lifting, P_e.

Scored against ground truth: the analytic room of ``edge_scene.py`` (exact segments,
first-echo effect at the box outline) and the simulator's true 3D edges.  The simulator
scores (``_sim_scores``) are given under the issue's tolerance (2 cm or 1.5 beam footprints)
and under a sampling-aware one that also allows half a sensor sampling cell across the edge
(a spinning LiDAR at rest cannot see between its rings); the rule is derived from the LiDAR
profile, the same for both profiles, and leaves the Avia's numbers unchanged.
"""

from __future__ import annotations

import numpy as np
import pytest

from edge_scene import (BOX_HI, BOX_LO, min_segment_distance, nearest_point_distance, sample_segments,
                        spinning_directions, static_points)
from evlcal.service.edges import (DEPTH_EDGE, REFLECTIVITY_EDGE, EdgeCloud, choose_image_model, extract_edges,
                                  read_edge_ply, render_edge_images, write_edge_ply)
from evlcal.service.errors import EdgeError
from evlcal.service.recording import LidarInfo


@pytest.fixture(scope="module")
def avia():
    xyz, refl, info, sc = static_points("avia", 1.0, seed=0)
    return xyz, refl, info, sc, extract_edges(xyz, refl, info)


@pytest.fixture(scope="module")
def spinning():
    xyz, refl, info, sc = static_points("spinning32", 1.0, seed=0)
    return xyz, refl, info, sc, extract_edges(xyz, refl, info)


def _tolerance(p, footprint_half_rad):
    """2 cm or 1.5 beam footprints (full divergence) at the point's range, whichever is larger."""
    return np.maximum(0.02, 1.5 * 2 * footprint_half_rad * np.linalg.norm(p, axis=1))


def _coverage(res, segs, tol_fn, step=0.01):
    """Fraction of the segments' length, inside the observed image, within tolerance of an edge point."""
    samp, _ = sample_segments(segs, step)
    u, v, ok = res.model.project(samp)
    ui = np.clip(np.rint(u).astype(int), 0, res.model.width - 1)
    vi = np.clip(np.rint(v).astype(int), 0, res.model.height - 1)
    ok &= res.depth[vi, ui] > 0
    samp = samp[ok]
    return float(np.mean(nearest_point_distance(samp, res.edges.positions) < tol_fn(samp))), len(samp)


# ---------------------------------------------------------------- analytic scene ----

def test_solid_state_edges_are_accurate_and_cover_the_true_edges(avia):
    xyz, refl, info, sc, res = avia
    assert res.model.kind == "pinhole"
    e = res.edges
    dist, _ = min_segment_distance(e.positions, sc.segments)
    ok = dist < _tolerance(e.positions, sc.footprint_rad)
    assert ok.mean() >= 0.9, f"precision {ok.mean():.3f}"
    for kind in ("depth", "reflectivity"):
        cov, n = _coverage(res, sc.segments[sc.kinds == kind], lambda p: _tolerance(p, sc.footprint_rad))
        assert n > 300
        assert cov >= 0.8, f"{kind} coverage {cov:.3f}"


def test_depth_edges_lie_on_the_near_side(avia):
    *_, sc, res = avia
    d = res.edges.of_type(DEPTH_EDGE)
    # the box outline is the only depth discontinuity: its points are on the box face (x = 3 m),
    # none on the wall behind it (x = 5 m)
    on_box = np.abs(d.positions[:, 0] - BOX_LO[0]) < 0.05
    assert len(d) > 100
    assert on_box.mean() >= 0.95
    inside = ((d.positions[:, 1] > BOX_LO[1] - 0.03) & (d.positions[:, 1] < BOX_HI[1] + 0.03) &
              (d.positions[:, 2] > BOX_LO[2] - 0.03) & (d.positions[:, 2] < BOX_HI[2] + 0.03))
    assert inside[on_box].mean() >= 0.97


def test_depth_priority_removes_the_first_echo_reflectivity_edges(avia):
    xyz, refl, info, sc, res_on = avia
    res_off = extract_edges(xyz, refl, info, depth_priority=False)
    outline = sc.segments[sc.kinds == "depth"]

    def refl_on_outline(res):
        r = res.edges.of_type(REFLECTIVITY_EDGE)
        d, _ = min_segment_distance(r.positions, outline)
        return int(np.sum(d < 0.04))

    on, off = refl_on_outline(res_on), refl_on_outline(res_off)
    assert on <= 3, on
    assert off >= 20 and off >= 5 * max(on, 1), (on, off)
    # the rule leaves the true reflectivity edges alone
    stripes = sc.segments[sc.kinds == "reflectivity"]
    tol = lambda p: _tolerance(p, sc.footprint_rad)  # noqa: E731
    assert _coverage(res_on, stripes, tol)[0] >= _coverage(res_off, stripes, tol)[0] - 0.02
    assert res_off.reflectivity_edges.sum() > res_on.reflectivity_edges.sum()
    assert np.array_equal(res_off.reflectivity_edges, res_off.reflectivity_edges_raw)


def test_projection_onto_the_local_edge_line_reduces_the_range_noise(avia):
    """Each point moved onto the line fitted to its edge neighbours lies nearer the true
    edge than the lifted pixel (measured: median 9.0 -> 5.8 mm, within 2 cm 87 -> 94 %)."""
    xyz, refl, info, sc, res = avia
    raw = extract_edges(xyz, refl, info, line_iterations=0)
    d_raw, _ = min_segment_distance(raw.edges.positions, sc.segments)
    d_new, _ = min_segment_distance(res.edges.positions, sc.segments)
    assert np.median(d_new) < 0.8 * np.median(d_raw), (np.median(d_new), np.median(d_raw))
    assert np.mean(d_new < 0.02) >= np.mean(d_raw < 0.02) + 0.04


def test_edge_directions_follow_the_true_edges(avia):
    *_, sc, res = avia
    e = res.edges
    dist, near = min_segment_distance(e.positions, sc.segments)
    seg = sc.segments[near]
    t = seg[:, 1] - seg[:, 0]
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(e.direction, axis=1), 1.0, atol=1e-6)
    ang = np.degrees(np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", t, e.direction)), 0, 1)))
    good = dist < 0.02
    assert np.median(ang[good]) < 10.0
    assert np.mean(ang[good] < 25.0) > 0.85


def test_edge_cloud_is_thinned_to_an_even_density(avia):
    *_, sc, res = avia
    sp = res.params["spacing_m"]
    e = res.edges.of_type(DEPTH_EDGE)
    # along the box outline (4.8 m) about one point per spacing, not one per pixel
    per_m = len(e) / (2 * ((BOX_HI[1] - BOX_LO[1]) + (BOX_HI[2] - BOX_LO[2])))
    assert 0.4 / sp < per_m < 1.6 / sp
    # neighbouring points are about one spacing apart (one kept per voxel, not clumps)
    P = e.positions
    D = np.linalg.norm(P[:, None] - P[None], axis=2) + np.eye(len(P)) * 1e9
    nn = D.min(1)
    assert 0.5 * sp < np.median(nn) < 1.5 * sp
    assert np.mean(nn < 0.2 * sp) < 0.05


def test_spinning_lidar_uses_a_spherical_image_with_one_ring_per_row(spinning):
    xyz, refl, info, sc, res = spinning
    m = res.model
    assert m.kind == "spherical"
    assert np.rad2deg(m.resolution_rad[1]) == pytest.approx(40.0 / 31, rel=0.03)     # ring spacing
    assert np.rad2deg(m.resolution_rad[0]) == pytest.approx(360.0 / 1024, rel=0.05)  # column spacing
    assert m.height == pytest.approx(32, abs=1)


def test_spinning_edges_lie_within_their_stated_localisation(spinning):
    """Between rings an edge can only be placed to half the ring gap: the cloud says so."""
    *_, sc, res = spinning
    e = res.edges
    dist, _ = min_segment_distance(e.positions, sc.segments)
    assert len(e) > 200
    assert np.mean(dist < e.localisation_m + 0.02) >= 0.8
    # edges crossed along the rings (vertical ones) are sharp: the box's sides
    side = (np.abs(e.positions[:, 0] - BOX_LO[0]) < 0.05) & (e.edge_type == DEPTH_EDGE) & \
           (np.minimum(np.abs(e.positions[:, 1] - BOX_LO[1]), np.abs(e.positions[:, 1] - BOX_HI[1])) < 0.1) & \
           (e.positions[:, 2] > BOX_LO[2] + 0.1) & (e.positions[:, 2] < BOX_HI[2] - 0.1)
    assert side.sum() >= 10
    assert np.mean(dist[side] < 0.02) >= 0.9


def test_spinning_ring_image_puts_every_firing_direction_on_its_own_pixel_centre(spinning):
    """One row per ring and one column per firing azimuth, each on a pixel centre (rings on
    the row boundaries were split between two rows by rounding, mixing rings in one row)."""
    m = spinning[4].model
    d = spinning_directions(1) * 5.0                  # 1024 azimuths x 32 rings, -25..+15 deg
    ring = np.arange(len(d)) % 32
    u, v, ok = m.project(d)
    assert ok.all()
    assert np.abs(v - np.rint(v)).max() < 0.05 and np.abs(u - np.rint(u)).max() < 0.05
    np.testing.assert_array_equal(np.rint(v), 31 - ring)     # top ring (+15 deg) in row 0
    assert len(np.unique(np.rint(v) * m.width + np.rint(u))) == len(d)


def _vertical(segs):
    t = segs[:, 1] - segs[:, 0]
    return np.abs(t[:, 2]) > 0.9 * np.linalg.norm(t, axis=1)


def test_spinning_creases_crossed_along_a_ring_are_the_intersection_of_their_walls(spinning):
    """The room's vertical corners (creases) seen by the spinning LiDAR: with the side-plane
    test on every edge point (or, with ``ring_crossings``, on every ring crossing) the points
    are where the two walls meet (measured 0.92 within 2 cm; 0.84 with the test on every point
    but no ring crossings), without either (and without the corner pairs, which place these
    corners too) mostly on the pixel beside the corner (0.11 when this test was written; 0.29 at
    the 2026-12-14 session start and now)."""
    xyz, refl, info, sc, res = spinning
    off = extract_edges(xyz, refl, info, crease_check=False, ring_crossings=False, ring_corner_pairs=False)
    share = {}
    for name, r in (("on", res), ("off", off)):
        d, near = min_segment_distance(r.edges.positions, sc.segments)
        corner = (sc.kinds[near] == "crease") & _vertical(sc.segments)[near]
        assert corner.sum() >= 100
        share[name] = float(np.mean(d[corner] < 0.02))
    assert share["on"] >= 0.75 and share["off"] <= 0.3, share
    assert res.params["creases_placed"] > 0


def test_spinning_edges_that_cross_the_rings_are_filled_between_them(spinning):
    """A vertical edge is sampled once per ring (1.3 deg apart): linked ring to ring and filled,
    the 2 cm coverage of the analytic room's vertical edges goes 0.27 -> 0.78 (measured; 0.20 ->
    0.57 before ring crossings) without losing precision."""
    xyz, refl, info, sc, res = spinning
    off = extract_edges(xyz, refl, info, bridge_rows=False)
    samp, _ = sample_segments(sc.segments[_vertical(sc.segments)], 0.01)
    u, v, ok = res.model.project(samp)
    samp = samp[ok & (v > 0) & (v < res.model.height - 1)]
    assert len(samp) > 1000
    cov = {name: float(np.mean(nearest_point_distance(samp, r.edges.positions) < 0.02))
           for name, r in (("on", res), ("off", off))}
    assert cov["on"] >= 0.5 and cov["off"] <= 0.3, cov
    prec = {name: float(np.mean(min_segment_distance(r.edges.positions, sc.segments)[0] < 0.02))
            for name, r in (("on", res), ("off", off))}
    assert prec["on"] >= prec["off"] - 0.02, prec
    assert res.params["bridged_points"] > 100


def test_spinning_ring_crossings_place_edges_that_cross_the_rings_to_a_column(spinning):
    """Where an edge crosses a ring the depth / reflectivity steps between two columns of that
    ring (0.35 deg apart), not between two rings (1.3 deg): with ``ring_crossings`` each crossing
    is placed half a column towards its partner along the ring and the crossings are bridged
    ring to ring.  Analytic room, measured with / without: vertical edges within 2 cm 0.78 /
    0.57 of their length, all points within 2 cm 0.78 / 0.75, within their stated localisation
    + 2 cm 0.996 / 0.984."""
    xyz, refl, info, sc, res = spinning
    off = extract_edges(xyz, refl, info, ring_crossings=False)
    samp, _ = sample_segments(sc.segments[_vertical(sc.segments)], 0.01)
    u, v, ok = res.model.project(samp)
    samp = samp[ok & (v > 0) & (v < res.model.height - 1)]
    score = {}
    for name, r in (("on", res), ("off", off)):
        d, _ = min_segment_distance(r.edges.positions, sc.segments)
        score[name] = (float(np.mean(nearest_point_distance(samp, r.edges.positions) < 0.02)),
                       float(np.mean(d < 0.02)), float(np.mean(d < r.edges.localisation_m + 0.02)))
    assert score["on"][0] >= 0.7 and score["on"][0] >= score["off"][0] + 0.1, score
    assert score["on"][1] >= score["off"][1] + 0.02, score
    assert score["on"][2] >= 0.95, score
    assert res.params["ring_image"] and res.params["ring_crossing_points"] > 100
    assert not off.params["ring_crossing_points"]


def test_spinning_corner_pairs_place_vertical_corners_from_the_lines_along_the_ring(spinning):
    """A vertical corner crossed along a ring: the lines of two columns on each face meet between
    two columns (``ring_corner_pairs``).  Analytic room, side-plane test and ring crossings off,
    measured with / without the corner pairs: the vertical corners' points within 2 cm 0.48 / 0.28,
    their length within 2 cm 0.61 / 0.28; with every other mechanism on, length 0.88 / 0.83 and the
    cloud's points within 2 cm 0.82 / 0.80."""
    xyz, refl, info, sc, res = spinning
    base = dict(crease_check=False, ring_crossings=False)
    runs = {"on": extract_edges(xyz, refl, info, **base), "off": extract_edges(xyz, refl, info, ring_corner_pairs=False,
                                                                              **base),
            "all_on": res, "all_off": extract_edges(xyz, refl, info, ring_corner_pairs=False)}
    vert = (sc.kinds == "crease") & _vertical(sc.segments)
    samp, _ = sample_segments(sc.segments[vert], 0.01)
    u, v, ok = res.model.project(samp)
    samp = samp[ok & (v > 0) & (v < res.model.height - 1)]
    assert len(samp) > 500
    share, cov, prec = {}, {}, {}
    for name, r in runs.items():
        d, near = min_segment_distance(r.edges.positions, sc.segments)
        corner = vert[near]
        share[name] = float(np.mean(d[corner] < 0.02))
        cov[name] = float(np.mean(nearest_point_distance(samp, r.edges.positions) < 0.02))
        prec[name] = float(np.mean(d < 0.02))
    assert share["on"] >= share["off"] + 0.1 and cov["on"] >= cov["off"] + 0.2, (share, cov)
    assert cov["all_on"] >= cov["all_off"] + 0.02 and prec["all_on"] >= prec["all_off"], (cov, prec)
    assert runs["on"].params["corner_pair_points"] >= 10 and not runs["off"].params["corner_pair_points"]


def test_spinning_column_creases_place_the_horizontal_corners_between_the_rings(spinning):
    """The analytic room's horizontal corners (floor-wall, ceiling-wall) make no step for Canny in
    a ring image, and the rings sample them 1.3 deg apart: the lines of each column's pixels on
    the two walls meet at the corner.  Measured with / without ``ring_column_creases``: the
    corners' length within 2 cm of a point 0.86 / 0.70, the cloud's points within 2 cm of a true
    segment 0.80 / 0.78."""
    xyz, refl, info, sc, res = spinning
    off = extract_edges(xyz, refl, info, ring_column_creases=False)
    t = sc.segments[:, 1] - sc.segments[:, 0]
    horiz = (sc.kinds == "crease") & (np.abs(t[:, 2]) < 0.1 * np.linalg.norm(t, axis=1))
    samp, _ = sample_segments(sc.segments[horiz], 0.01)
    u, v, ok = res.model.project(samp)
    samp = samp[ok & (v > 0) & (v < res.model.height - 1)]
    assert len(samp) > 1000
    cov = {name: float(np.mean(nearest_point_distance(samp, r.edges.positions) < 0.02))
           for name, r in (("on", res), ("off", off))}
    assert cov["on"] >= 0.8 and cov["on"] >= cov["off"] + 0.1, cov
    prec = {name: float(np.mean(min_segment_distance(r.edges.positions, sc.segments)[0] < 0.02))
            for name, r in (("on", res), ("off", off))}
    assert prec["on"] >= prec["off"] - 0.01, prec
    assert res.params["column_crease_points"] > 200 and not off.params["column_crease_points"]


# ---------------------------------------------------------------- image model -------

def test_image_model_choice_and_density_derived_resolution(avia):
    xyz, refl, info, sc, res = avia
    assert choose_image_model(xyz, LidarInfo(kind="solid_state")).kind == "pinhole"
    assert choose_image_model(xyz, LidarInfo(kind="spinning")).kind == "spherical"
    assert choose_image_model(xyz, LidarInfo(kind="unknown")).kind == "pinhole"     # 77 deg field of view
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert choose_image_model(d * 5.0, LidarInfo(kind="unknown")).kind == "spherical"   # all around
    # default resolution: about points_per_pixel points per observed pixel
    for ppp in (2.0, 4.0):
        m = choose_image_model(xyz, info, points_per_pixel=ppp)
        u, v, ok = m.project(xyz)
        pix = np.rint(v[ok]).astype(int) * m.width + np.rint(u[ok]).astype(int)
        per = len(pix) / len(np.unique(pix))
        assert 0.6 * ppp < per < 1.6 * ppp, (ppp, per)
    fine = choose_image_model(xyz, info, resolution_deg=0.1)
    assert np.rad2deg(fine.resolution_rad[0]) == pytest.approx(0.1, rel=1e-3)


@pytest.mark.parametrize("kind", ["solid_state", "spinning"])
def test_projection_and_pixel_rays_are_inverse(avia, kind):
    xyz = avia[0]
    m = choose_image_model(xyz, LidarInfo(kind=kind))
    sub = xyz[::97].astype(np.float64)
    u, v, ok = m.project(sub)
    assert ok.mean() > 0.99
    b = m.pixel_bearings(u[ok], v[ok])
    want = sub[ok] / np.linalg.norm(sub[ok], axis=1, keepdims=True)
    np.testing.assert_allclose(b, want, atol=2e-6)


def test_median_fill_with_a_large_kernel_runs_on_uint8(avia):
    xyz, refl, info, sc, _ = avia
    res = extract_edges(xyz, refl, info, fill_kernel=7)
    assert len(res.edges) > 500


@pytest.mark.parametrize("kwargs, match", [
    (dict(fill_kernel=4), "fill_kernel.*4"),
    (dict(priority_window=0), "priority_window.*0"),
    (dict(depth_edge_ratio=-1.0), "depth_edge_ratio.*-1"),
    (dict(resolution_deg=-0.2), "resolution_deg.*-0.2"),
    (dict(spacing_m=-0.01), "spacing_m.*-0.01"),
    (dict(line_iterations=-1), "line_iterations.*-1"),
    (dict(depth_edge_range="median"), "depth_edge_range.*median"),
])
def test_bad_parameters_are_clear_errors(avia, kwargs, match):
    xyz, refl, info, *_ = avia
    with pytest.raises(EdgeError, match=match):
        extract_edges(xyz[:20000], refl[:20000], info, **kwargs)


def test_bad_clouds_are_clear_errors():
    with pytest.raises(EdgeError, match=r"\(N, 3\).*\(10, 2\)"):
        extract_edges(np.zeros((10, 2)), np.zeros(10))
    with pytest.raises(EdgeError, match="reflectivity.*\\(5,\\)"):
        extract_edges(np.ones((200, 3)), np.zeros(5))
    xyz = np.full((300, 3), np.nan)
    xyz[:50] = 1.0
    with pytest.raises(EdgeError, match="50 valid points"):
        extract_edges(xyz, np.zeros(300))


# ---------------------------------------------------------------- outputs -----------

def test_ply_round_trip_and_open3d_reads_it(avia, tmp_path):
    res = avia[4]
    p = write_edge_ply(tmp_path / "e.ply", res.edges)
    back = read_edge_ply(p)
    np.testing.assert_allclose(back.positions, res.edges.positions, atol=1e-6)
    np.testing.assert_array_equal(back.edge_type, res.edges.edge_type)
    np.testing.assert_allclose(back.direction, res.edges.direction, atol=1e-6)
    np.testing.assert_allclose(back.localisation_m, res.edges.localisation_m, rtol=1e-6)
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(p))
    np.testing.assert_allclose(np.asarray(pc.points), res.edges.positions, atol=1e-6)
    assert pc.has_normals() and pc.has_colors()
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n")
    with pytest.raises(EdgeError, match="not an evlcal edge cloud"):
        read_edge_ply(tmp_path / "bad.ply")


def test_rendered_images_show_purple_depth_and_blue_reflectivity_edges(avia):
    res = avia[4]
    imgs = render_edge_images(res)
    assert set(imgs) == {"depth", "reflectivity", "edges"}
    e = imgs["edges"]
    assert e.shape[0] >= 800 or e.shape[1] >= 800
    purple = np.all(e == (230, 40, 170), axis=2)
    blue = np.all(e == (255, 120, 0), axis=2)
    f = e.shape[0] // res.depth.shape[0]
    assert purple.sum() == pytest.approx(res.depth_edges.sum() * f * f, rel=0.01)
    assert blue.sum() == pytest.approx((res.reflectivity_edges & ~res.depth_edges).sum() * f * f, rel=0.01)


def test_edge_cloud_fields_must_agree():
    with pytest.raises(EdgeError, match="edge_type.*2 rows, expected 3"):
        EdgeCloud(np.zeros((3, 3)), np.zeros(2, np.int8), np.zeros((3, 3)), np.zeros(3), np.zeros(3), np.zeros(3))


# ---------------------------------------------------------------- command -----------

def test_edges_command_writes_the_cloud_and_images(tmp_path, capsys):
    import json

    import cv2

    from edge_scene import make_scene
    from evlcal.clients.cli import main
    from evlcal.service.io import write_native

    sc = make_scene("avia", static_s=1.0, motion_s=0.4, seed=7)
    path = tmp_path / "rig.h5"
    write_native(path, sc.recording)
    out = tmp_path / "out"
    assert main(["edges", str(path), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "static interval (detected)" in text and "edge cloud:" in text
    for name in ("edges.ply", "depth.png", "reflectivity.png", "edges.png", "summary.json"):
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    iv = summary["static_interval"]
    t0, t1 = sc.static_interval_ns
    assert t0 <= iv["t0_ns"] < iv["t1_ns"] <= t1
    e = read_edge_ply(out / "edges.ply")
    assert len(e) == summary["edge_points"] > 500
    dist, _ = min_segment_distance(e.positions, sc.segments)
    assert np.mean(dist < _tolerance(e.positions, sc.footprint_rad)) >= 0.9
    img = cv2.imread(str(out / "edges.png"))
    assert np.any(np.all(img == (230, 40, 170), axis=2)) and np.any(np.all(img == (255, 120, 0), axis=2))
    # a user interval (seconds from the start) is used as given
    out2 = tmp_path / "out2"
    assert main(["edges", str(path), "--out", str(out2), "--interval", "0.2", "0.7", "--json"]) == 0
    s2 = json.loads(capsys.readouterr().out)
    assert s2["static_interval"]["source"] == "user"
    assert s2["static_interval"]["t0_s_from_start"] == pytest.approx(0.2, abs=1e-6)
    assert s2["static_interval"]["t1_s_from_start"] == pytest.approx(0.7, abs=1e-6)


def test_edges_command_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    from evlcal.clients.cli import main

    assert main(["edges", str(tmp_path / "missing.h5"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("evlcal edges: error:")


# ---------------------------------------------------------------- simulator ---------

_SIM_CACHE: dict = {}


@pytest.fixture(scope="module")
def sim_dir(request):
    """The simulations' disk cache (as in conftest.py: keyed by arguments and simulator source)."""
    import tempfile

    cache = getattr(request.config, "cache", None)
    return cache.mkdir("evlcal-sim") if cache is not None else tempfile.mkdtemp(prefix="evlcal-sim-")


def _static_kwargs(scene: str, lidar: str, static_s: float = 1.0) -> dict:
    return dict(scene=scene, seed=0, static_s=static_s, motion_s=0.0, lidar=lidar)


# pre-simulated (conftest): what the simulator tests below load through ``sim_dir``
SIMULATIONS = {"sim_dir": [_static_kwargs(sc, li) for sc in ("office", "lab") for li in ("avia", "spinning32")]
               + [_static_kwargs(sc, "avia", 3.0) for sc in ("office", "lab")]}


def _sim_static(scene: str, lidar: str, sim_dir, static_s: float = 1.0):
    """Static stage only of a simulated rig (seed 0); cached on disk and for the module."""
    key = (scene, lidar, static_s)
    if key not in _SIM_CACHE:
        from evlcal.clients.simulate import LIDAR_PROFILES
        from evlcal.clients.simulate.cache import cached_simulation
        from evlcal.service.static_stage import accumulate_static_cloud

        sim = cached_simulation(sim_dir, **_static_kwargs(scene, lidar, static_s))
        cloud = accumulate_static_cloud(sim.recording, sim.truth.static_interval_ns)
        div = np.deg2rad(LIDAR_PROFILES[lidar].divergence_deg)
        _SIM_CACHE[key] = (sim, cloud, div)
    return _SIM_CACHE[key]


def _sampling_cell_rad(lidar: str, static_s: float) -> tuple[float, float]:
    """The sensor's angular sampling cell (horizontal, vertical), radians, from its profile:
    spinning - one firing azimuth (360 deg / columns) by one ring (vertical field of view /
    (beams - 1)); solid state - the mean spacing of the static stage's points over the field
    of view, sqrt(fov_h fov_v / (rate static_s)), both ways."""
    from evlcal.clients.simulate import LIDAR_PROFILES

    p = LIDAR_PROFILES[lidar]
    if p.kind == "spinning":
        return np.deg2rad(360.0 / p.columns), np.deg2rad(p.fov_deg[1] / (p.beams - 1))
    a = np.deg2rad(np.sqrt(p.fov_deg[0] * p.fov_deg[1] / (p.rate_hz * static_s)))
    return a, a


def _cell_across(p, t, cell):
    """Angular width (radians), across the edge of tangent ``t`` seen at ``p``, of one sampling
    cell: |n_az| cell_az cos(el) + |n_el| cell_el, n the edge's normal in the (azimuth,
    elevation) image.  Horizontal edges: one ring gap; vertical edges: one column."""
    b = p / np.linalg.norm(p, axis=1, keepdims=True)
    e_az = np.cross([0.0, 0.0, 1.0], b)
    e_az /= np.maximum(np.linalg.norm(e_az, axis=1, keepdims=True), 1e-9)
    e_el = np.cross(b, e_az)
    ta, te = np.einsum("ij,ij->i", t, e_az), np.einsum("ij,ij->i", t, e_el)
    nrm = np.hypot(ta, te) + 1e-12
    cos_el = np.sqrt(np.maximum(1.0 - b[:, 2] ** 2, 0.0))
    return np.abs(te) / nrm * cell[0] * cos_el + np.abs(ta) / nrm * cell[1]


def _sim_scores(sim, res, lidar, static_s=1.0, sampling=False):
    """(precision, coverage) against the simulator's true LiDAR-visible edges.

    precision: share of the edge points within the tolerance of a true depth / reflectivity
    edge; coverage: share of the visible true edge length (sampled every 1 cm, samples that
    fall on the virtual image's data) within the tolerance of an edge point.  Tolerance at
    a point p (range r) with the true edge's tangent t there:

    * the issue's rule (``sampling=False``): max(2 cm, 1.5 beam footprints), a footprint
      being the full beam divergence times r;
    * with ``sampling=True`` also at least half the width across the edge of one sampling
      cell of the sensor (:func:`_cell_across`, cells from :func:`_sampling_cell_rad`) times
      r: a sensor at rest cannot tell where between two samples an edge lies.  Same rule for
      both profiles; for the Avia (1 s: 0.15 deg cells) it never exceeds the issue's 2 cm /
      footprint term, so its numbers are the same under both rules; for the spinning32 it
      is half a ring gap (1.45 deg) across horizontal edges, half a column (0.35 deg)
      across vertical ones.
    """
    from evlcal.clients.simulate import LIDAR_PROFILES

    truth = sim.truth
    div = np.deg2rad(LIDAR_PROFILES[lidar].divergence_deg)
    cell = _sampling_cell_rad(lidar, static_s)
    types = np.array(truth.edge_types)
    lid = np.isin(types, ["depth", "reflectivity"])        # "albedo" edges are invisible to a LiDAR

    def tol(p, segs):
        r = np.linalg.norm(p, axis=1)
        t = np.maximum(0.02, 1.5 * div * r)
        if sampling:
            tan = segs[:, 1] - segs[:, 0]
            tan /= np.linalg.norm(tan, axis=1, keepdims=True)
            t = np.maximum(t, 0.5 * _cell_across(p, tan, cell) * r)
        return t

    P = res.edges.positions
    segs = truth.edges[lid]
    dist, near = min_segment_distance(P, segs)
    precision = float(np.mean(dist < tol(P, segs[near])))
    vis = truth.edges[lid & truth.edge_visible]
    samp, idx = sample_segments(vis, 0.01)
    u, v, ok = res.model.project(samp)
    ui = np.clip(np.rint(u).astype(int), 0, res.model.width - 1)
    vi = np.clip(np.rint(v).astype(int), 0, res.model.height - 1)
    ok &= res.depth[vi, ui] > 0
    samp, idx = samp[ok], idx[ok]
    assert len(samp) > 1000
    coverage = float(np.mean(nearest_point_distance(samp, P) < tol(samp, vis[idx])))
    return precision, coverage


# Regression floors, seed 0, 1 s static stage (240 k Avia / 328 k spinning32 points), precision /
# coverage.  History: avia office 0.812 / 0.600 -> 0.857 / 0.571, lab 0.805 / 0.659 -> 0.884 / 0.645
# (cluster range, same-side plane fits, line projection); spinning32 office 0.412 / 0.180 ->
# 0.476 / 0.197 (issue rule).  2026-12-13, after the ring-image fixes (rings were split between
# rows), side-plane placement in sampling gaps, crease intersections (side planes > 30 deg
# apart meeting between the edge pixel and its partner) on every edge point and filling edges
# between rings, measured (issue rule | sampling rule):
#   avia       office 0.885 / 0.598 | same,   lab 0.905 / 0.669 | same
#   spinning32 office 0.649 / 0.315 | 0.850 / 0.504,   lab 0.594 / 0.269 | 0.788 / 0.426
# (a 3 s static stage does not help the spinning32: it fires the same directions every turn).
# 2026-12-13, ring crossings (an edge crossing a ring placed from the step along the ring, to
# half a column; crossings bridged up to 5 ring gaps; the line projection along the same column
# only; the depth-priority window +-1 ring), measured:
#   spinning32 office 0.715 / 0.398 | 0.912 / 0.596,   lab 0.676 / 0.369 | 0.852 / 0.519
# (Avia unchanged).  2026-12-14, column creases (the lines of a column's rows v-1, v and v+1, v+2
# meet between two rings: floor-wall, wall-ceiling and box-top corners, no Canny step), steep
# in-gap depth edges and those of the first / last ring dropped, crossing pairs bridged, creases
# between two columns of a ring (side planes), depth crossings 0.3 of a column out, measured:
#   spinning32 office 0.753 / 0.543 | 0.920 / 0.703,   lab 0.743 / 0.492 | 0.903 / 0.636
# (Avia bit-identical; 3 s static: office 0 0.761 / 0.547 | 0.918 / 0.698, office 1 0.782 / 0.570 |
# 0.938 / 0.723, lab 0 0.752 / 0.488 | 0.900 / 0.637, lab 1 0.738 / 0.475 | 0.905 / 0.636).
# 2026-12-14 (later), the first / last ring pairs not a jump by the slope test alone, single-ring
# creases (a surface seen by one ring: square corner on the other surface's column line), depth
# crossings' range along a receding near surface, in-gap reflectivity edges on their pixels'
# chord, corner pairs (two columns' lines each side along a ring), measured:
#   spinning32 office 0.764 / 0.566 | 0.928 / 0.729,   lab 0.750 / 0.551 | 0.906 / 0.705
# (Avia bit-identical; seeds 1-3, 1 s, office / lab: sampling rule 0.942 / 0.743, 0.920 / 0.703;
# 0.920 / 0.739, 0.928 / 0.735; 0.943 / 0.768, 0.927 / 0.738 - min 0.920 / 0.703, was 0.903 /
# 0.631; 3 s office 0 0.777 / 0.577 | 0.929 / 0.734, office 1 0.793 / 0.604 | 0.946 / 0.750).  Under
# the sampling rule the spinning32 now meets the issue's targets (90 % / 70 %) at 1 s in both
# presets - the floors below assert them; under the issue's own rule (2 cm: a ring gap is 6-15 cm
# at 2.5-6 m) neither preset meets either.  The Avia meets them with a 3 s static stage (test below).
_FLOORS = {"avia": {"issue": (0.87, 0.58), "sampling": (0.87, 0.58)},
           "spinning32": {"issue": (0.74, 0.54), "sampling": (0.90, 0.70)}}


@pytest.mark.e2e
@pytest.mark.parametrize("scene", ["office", "lab"])
@pytest.mark.parametrize("lidar", ["avia", "spinning32"])
def test_simulator_edges_against_true_edges(scene, lidar, sim_dir):
    sim, cloud, div = _sim_static(scene, lidar, sim_dir)
    res = extract_edges(cloud.xyz, cloud.reflectivity, cloud.lidar)
    assert res.model.kind == ("pinhole" if lidar == "avia" else "spherical")
    for rule in ("issue", "sampling"):
        precision, coverage = _sim_scores(sim, res, lidar, sampling=rule == "sampling")
        p_min, c_min = _FLOORS[lidar][rule]
        assert precision >= p_min, f"{scene}/{lidar} ({rule} rule) precision {precision:.3f}"
        assert coverage >= c_min, f"{scene}/{lidar} ({rule} rule) coverage {coverage:.3f}"


@pytest.mark.e2e
@pytest.mark.parametrize("scene", ["office", "lab"])
def test_simulator_avia_3s_static_stage_meets_the_issue_targets(scene, sim_dir):
    """Issue 4: >= 90 % of the edge points within 2 cm (or 1.5 footprints) of a true edge,
    >= 70 % of the visible true edge length covered - Avia, 3 s static stage (720 k points).
    Measured 2026-12-13, seed 0: office 0.905 / 0.724, lab 0.927 / 0.769 (the same under the
    sampling rule of :func:`_sim_scores`).  The spinning32 meets them under the sampling rule only
    (see _FLOORS)."""
    sim, cloud, _ = _sim_static(scene, "avia", sim_dir, static_s=3.0)
    res = extract_edges(cloud.xyz, cloud.reflectivity, cloud.lidar)
    for sampling in (False, True):
        precision, coverage = _sim_scores(sim, res, "avia", static_s=3.0, sampling=sampling)
        assert precision >= 0.90, f"{scene} precision {precision:.3f}"
        assert coverage >= 0.70, f"{scene} coverage {coverage:.3f}"


@pytest.mark.e2e
@pytest.mark.parametrize("lidar, most_on, least_off", [("avia", 5, 30), ("spinning32", 2, 6)])
def test_simulator_depth_priority_removes_first_echo_edges(sim_dir, lidar, most_on, least_off):
    """Reflectivity edges on the simulator's first-echo returns that are not true
    reflectivity edges: (almost) none with the rule, many without it.  The spinning32's ring
    image uses a 3 x 5 window (+-1 ring; measured office seed 0: 0 with it, 17 without; 9 without
    since the column creases and the dropped steep in-gap depth edges, which change the voxels of
    the final thinning: before it the spurious points are the same)."""
    sim, cloud, div = _sim_static("office", lidar, sim_dir)
    truth = sim.truth
    first_echo = sim.recording.all_points.xyz[truth.lidar_first_echo_idx]
    refl_true = truth.edges[np.array(truth.edge_types) == "reflectivity"]
    counts = {}
    for rule in (True, False):
        res = extract_edges(cloud.xyz, cloud.reflectivity, cloud.lidar, depth_priority=rule)
        r = res.edges.of_type(REFLECTIVITY_EDGE)
        on_echo = nearest_point_distance(r.positions, first_echo) < 0.03
        d, _ = min_segment_distance(r.positions, refl_true)
        counts[rule] = int(np.sum(on_echo & (d > np.maximum(0.02, 1.5 * div * np.linalg.norm(r.positions, axis=1)))))
    assert counts[True] <= most_on, counts
    assert counts[False] >= least_off, counts


@pytest.mark.e2e
@pytest.mark.parametrize("scene", ["office", "lab"])
def test_simulator_spinning_ring_image_placements_pay_their_way(scene, sim_dir):
    """Each of the later ring-image placements against the simulator's truth (spinning32, 1 s,
    seed 0, sampling rule), measured with / without, office | lab:

    * single-ring creases (a ceiling, floor or box top seen by one ring): coverage 0.729 / 0.713 |
      0.705 / 0.684;
    * in-gap reflectivity edges on their pixels' chord: precision 0.928 / 0.923 | 0.906 / 0.902;
    * depth crossings' range along the receding near surface: precision 0.928 / 0.922 | 0.906 / 0.901.
    """
    sim, cloud, _ = _sim_static(scene, "spinning32", sim_dir)

    def scores(**kw):
        res = extract_edges(cloud.xyz, cloud.reflectivity, cloud.lidar, **kw)
        return _sim_scores(sim, res, "spinning32", sampling=True), res

    (p_on, c_on), res = scores()
    assert res.params["single_crease_points"] > 30
    (p, c), off = scores(ring_single_creases=False)
    assert not off.params["single_crease_points"]
    assert c_on >= c + 0.01, (c_on, c)
    (p, c), _ = scores(ring_refl_chord=False)
    assert p_on > p, (p_on, p)
    (p, c), _ = scores(ring_depth_extrapolate=False)
    assert p_on > p, (p_on, p)
