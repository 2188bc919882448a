"""Static stage: stationary-interval detection, user override, accumulation of P_s.

Ground truth comes from the analytic scene of ``edge_scene.py`` (the rig is still for
``static_s`` seconds, then yaws), whose still interval is known exactly.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from edge_scene import make_scene
from evlcal.service.errors import RecordingError
from evlcal.service.recording import (EventArray, LidarInfo, LidarPoints, MemoryRecording, Recording,
                                      RecordingReport, ScanTable)
from evlcal.service.static_stage import (StaticInterval, accumulate_static_cloud, detect_static_intervals,
                                         find_static_interval, scan_disagreement)


@pytest.fixture(scope="module")
def avia_scene():
    return make_scene("avia", static_s=1.0, motion_s=0.6, seed=1)


@pytest.fixture(scope="module")
def spinning_scene():
    return make_scene("spinning32", static_s=1.0, motion_s=0.6, seed=2)


def _assert_inside_truth(iv: StaticInterval, truth: tuple[int, int], min_fraction: float):
    t0, t1 = truth
    assert iv.t0_ns >= t0, f"interval starts {(t0 - iv.t0_ns) * 1e-9:.3f} s before the rig stood still"
    assert iv.t1_ns <= t1, f"interval ends {(iv.t1_ns - t1) * 1e-9:.3f} s after the motion began"
    assert iv.t1_ns - iv.t0_ns >= min_fraction * (t1 - t0)


@pytest.mark.parametrize("which", ["avia_scene", "spinning_scene"])
def test_detects_the_still_interval(which, request):
    sc = request.getfixturevalue(which)
    det = detect_static_intervals(sc.recording)
    assert len(det.intervals) == 1
    iv = det.intervals[0]
    _assert_inside_truth(iv, sc.static_interval_ns, 0.75)
    assert iv.source == "detected"
    # the interval's event rate is the noise rate (0.2 Hz/pixel), far below the moving rate
    assert iv.event_rate_hz == pytest.approx(0.2 * 346 * 260, rel=0.2)
    assert iv.moving_event_rate_hz > 50 * iv.event_rate_hz
    assert iv.scan_changed_fraction < 0.1
    # the motion's scans disagree with their predecessors
    t_move = sc.static_interval_ns[1]
    late = det.scan_t_mid_ns > t_move + 150_000_000
    assert np.all(det.scan_changed[late] > 0.15)


def test_events_alone_and_lidar_alone_each_find_it(avia_scene):
    truth = avia_scene.static_interval_ns
    ev = detect_static_intervals(avia_scene.recording, use_lidar=False).longest
    li = detect_static_intervals(avia_scene.recording, use_events=False).longest
    _assert_inside_truth(ev, truth, 0.85)
    _assert_inside_truth(li, truth, 0.7)


def test_lidar_only_recording_is_judged_by_scans():
    sc = make_scene("avia", static_s=1.0, motion_s=0.6, seed=3)
    p = sc.recording.all_points
    rec = MemoryRecording(None, p, lidar=sc.recording.lidar, source="lidar-only")
    det = detect_static_intervals(rec)
    assert any("no events" in w for w in det.warnings)
    _assert_inside_truth(det.longest, sc.static_interval_ns, 0.7)


def test_all_still_recording_is_one_interval_with_a_warning():
    sc = make_scene("avia", static_s=1.5, motion_s=0.0, seed=4, moving_rate_hz=0.0)
    det = detect_static_intervals(sc.recording)
    assert any("unimodal" in w for w in det.warnings)
    lo, hi = sc.recording.time_range()
    iv = det.longest
    assert iv.t1_ns - iv.t0_ns >= 0.8 * (hi - lo)


def test_all_moving_recording_has_no_interval_and_says_so():
    sc = make_scene("avia", static_s=0.0, motion_s=1.2, seed=5, yaw_rate=0.8)
    det = detect_static_intervals(sc.recording)
    assert det.intervals == []
    with pytest.raises(RecordingError, match="no static interval found"):
        find_static_interval(sc.recording)


def test_user_override_is_used_as_given(avia_scene):
    t0, t1 = avia_scene.static_interval_ns
    iv = find_static_interval(avia_scene.recording, (t0 + 100_000_000, t0 + 600_000_000))
    assert (iv.source, iv.t0_ns, iv.t1_ns) == ("user", t0 + 100_000_000, t0 + 600_000_000)
    assert iv.warnings == ()
    # an override reaching into the motion is used, with a warning
    iv2 = find_static_interval(avia_scene.recording, (t0 + 500_000_000, t1 + 500_000_000))
    assert iv2.source == "user" and iv2.t1_ns == t1 + 500_000_000
    assert any("looks like motion" in w for w in iv2.warnings)


@pytest.mark.parametrize("bad, match", [((5, 5), "empty"), ((10, 2), "empty"), ((0, 100), "outside"),
                                        (("a", 3), "must be")])
def test_bad_override_is_a_clear_error(avia_scene, bad, match):
    with pytest.raises(RecordingError, match=match):
        find_static_interval(avia_scene.recording, bad)


def test_bad_parameters_name_the_value(avia_scene):
    with pytest.raises(RecordingError, match="-5"):
        detect_static_intervals(avia_scene.recording, bin_ns=-5)
    with pytest.raises(RecordingError, match="1.5"):
        detect_static_intervals(avia_scene.recording, max_changed_fraction=1.5)


def test_scan_disagreement_is_zero_for_the_same_scene_and_large_after_a_turn():
    sc = make_scene("avia", static_s=0.3, motion_s=0.0, seed=6, moving_rate_hz=0.0)
    p = sc.recording.all_points
    a = p.xyz[p.scan == 0]
    b = p.xyz[p.scan == 1]
    assert scan_disagreement(a, b) < 0.08           # different rosette samples, same room
    c, s = np.cos(0.1), np.sin(0.1)                 # the rig turned by 5.7 deg
    b_turned = b @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    assert scan_disagreement(a, b_turned) > 0.2
    assert np.isnan(scan_disagreement(a[:5], b[:5]))


def test_accumulate_keeps_exactly_the_interval_points(avia_scene):
    rec = avia_scene.recording
    t0, t1 = avia_scene.static_interval_ns
    a, b = t0 + 123_456_789, t1 - 87_654_321
    cloud = accumulate_static_cloud(rec, (a, b))
    p = rec.all_points
    m = (p.t >= a) & (p.t < b)
    assert len(cloud) == int(m.sum())
    np.testing.assert_array_equal(cloud.xyz, p.xyz[m])
    np.testing.assert_array_equal(cloud.reflectivity, p.reflectivity[m])
    assert cloud.xyz.dtype == np.float32 and cloud.n_dropped == 0
    assert cloud.lidar.kind == "solid_state"


def test_accumulate_drops_invalid_points_and_counts_them():
    xyz = np.array([[1, 0, 0], [np.nan, 0, 0], [0, 0, 0], [2, 1, 0], [3, 0, 1]], np.float32)
    refl = np.array([10, 20, 30, np.inf, 50], np.float32)
    t = np.arange(5, dtype=np.int64) * 10
    rec = MemoryRecording(None, LidarPoints(xyz, refl, t, 0))
    cloud = accumulate_static_cloud(rec, (0, 100))
    np.testing.assert_array_equal(cloud.xyz, xyz[[0, 4]])
    assert cloud.n_dropped == 3


def test_accumulate_respects_max_points_with_an_even_subsample(avia_scene):
    t0, t1 = avia_scene.static_interval_ns
    cloud = accumulate_static_cloud(avia_scene.recording, (t0, t1), max_points=50_000)
    assert 48_000 <= len(cloud) <= 50_000
    # every scan contributes about equally (even density over time, not the first scans only)
    p = avia_scene.recording.all_points
    m = (p.t >= t0) & (p.t < t1)
    assert cloud.n_dropped == int(m.sum()) - len(cloud)
    x_all = p.xyz[m][:, 1]
    assert abs(np.median(cloud.xyz[:, 1]) - np.median(x_all)) < 0.05


def test_accumulate_errors_name_the_interval(avia_scene):
    lo, hi = avia_scene.recording.time_range()
    with pytest.raises(RecordingError, match=str(hi + 10)):
        accumulate_static_cloud(avia_scene.recording, (hi + 10, hi + 20))
    with pytest.raises(RecordingError, match="empty"):
        accumulate_static_cloud(avia_scene.recording, (lo + 10, lo + 10))


class _LazyScans(Recording):
    """100 scans of 100 000 points, generated when read (nothing held in memory)."""

    def __init__(self, n_scans=100, per_scan=100_000):
        self.per = per_scan
        start = np.arange(n_scans, dtype=np.int64) * per_scan
        t_min = start * 1000
        self.scan_table = ScanTable(start, start + per_scan, t_min, t_min + (per_scan - 1) * 1000, t_min)
        self.event_count = 0
        self.lidar = LidarInfo("lazy", "solid_state")
        self.source = "lazy"
        self.report = RecordingReport()

    def _read_points(self, i0, i1):
        rng = np.random.default_rng(i0)
        n = i1 - i0
        xyz = rng.normal(0, 1, (n, 3)).astype(np.float32) + np.float32(5)
        return LidarPoints(xyz, rng.uniform(0, 255, n).astype(np.float32),
                           np.arange(i0, i1, dtype=np.int64) * 1000, i0 // self.per)

    def _read_events(self, i0, i1):
        return EventArray.empty()

    def _event_index(self, t):
        return 0


def test_ten_million_points_accumulate_within_bounded_memory():
    rec = _LazyScans()
    tracemalloc.start()
    try:
        cloud = accumulate_static_cloud(rec, (0, 10**12))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(cloud) == 10_000_000
    assert cloud.nbytes == 160_000_000
    # the output plus a few scans' worth of temporaries, never a second full copy
    assert peak < cloud.nbytes + 40_000_000, f"peak {peak / 1e6:.0f} MB"
    # and a cap keeps it smaller still
    tracemalloc.start()
    try:
        small = accumulate_static_cloud(rec, (0, 10**12), max_points=2_000_000)
        _, peak2 = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert 1_990_000 <= len(small) <= 2_000_000
    assert peak2 < 32_000_000 + 40_000_000


@pytest.mark.e2e
def test_simulator_static_interval_is_found(sim_office):
    sim = sim_office  # the shared office recording (conftest): 1 s static, then 1.5 s of motion
    iv = find_static_interval(sim.recording)
    _assert_inside_truth(iv, sim.truth.static_interval_ns, 0.75)
    assert iv.moving_event_rate_hz > 10 * iv.event_rate_hz


@pytest.mark.e2e
def test_edges_extracted_in_the_helper_are_the_static_stage_edges(sim_office):
    """start_static_edges: the static cloud here, its edges in the helper process (workers 2) or here
    (workers 1, or workers 2 when this process takes them back before the helper is free); either way
    the edges of edges.static_edges on the found interval, and they lie on the simulator's true edges
    (most edge points within 2 cm of a true edge segment)."""
    from edge_scene import min_segment_distance

    import glob
    import os
    import tempfile
    import time

    from evlcal.service import parallel
    from evlcal.service.edges import static_edges
    from evlcal.service.static_stage import start_static_edges

    sim = sim_office
    iv = find_static_interval(sim.recording)
    ref = static_edges(sim.recording, found=iv)
    for workers in (2, 1):
        se = start_static_edges(sim.recording, iv, workers).result()
        assert se.interval == iv and len(se.cloud) == len(ref.cloud)
        np.testing.assert_array_equal(se.result.edges.positions, ref.result.edges.positions)
    exs = parallel.helpers(1)
    assert exs, "no helper process could be started"
    # whichever process is free first extracts them: the helper busy (a task queued before) -> here ...
    busy = exs[0].submit(time.sleep, 1.0)
    ej = start_static_edges(sim.recording, iv, 2)
    ej.take_here()
    assert ej.where == "here" and not busy.done()
    np.testing.assert_array_equal(ej.result().result.edges.positions, ref.result.edges.positions)
    # ... the helper free -> there (this process then does not take them)
    ej = start_static_edges(sim.recording, iv, 2)
    exs[0].submit(int, 0).result()  # the helper's queue has drained: it has extracted them
    ej.take_here()
    se2 = ej.result()
    assert ej.where == "helper"
    np.testing.assert_array_equal(se2.result.edges.positions, ref.result.edges.positions)
    mine = os.path.join(tempfile.gettempdir(), f"evlcal-claim-{os.getpid()}-*")
    for _ in range(50):  # the claims are released once the helper's tasks have run (a callback, just after)
        if not glob.glob(mine):
            break
        time.sleep(0.02)
    assert not glob.glob(mine)
    types = np.array(sim.truth.edge_types)
    segs = np.asarray(sim.truth.edges)[np.isin(types, ["depth", "reflectivity"])]  # LiDAR frame, LiDAR-visible
    d, _ = min_segment_distance(se.result.edges.positions, segs)
    assert len(d) > 500 and np.mean(d < 0.02) > 0.8, (len(d), np.mean(d < 0.02))
