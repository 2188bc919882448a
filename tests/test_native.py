"""The native HDF5 format: write random recordings, read them back and compare every column exactly."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from evlcal.service.camera import CameraModel
from evlcal.service.errors import ReaderError, RecordingError
from evlcal.service.io import detect_format, native, open_recording
from evlcal.service.io.native import (FORMAT_NAME, FORMAT_VERSION, INDEX_STEP_NS, NativeRecording, NativeWriter,
                                      is_native, write_native)
from evlcal.service.recording import EventArray, LidarInfo, LidarPoints, MemoryRecording
from readcount import CountingDataset

CAM = CameraModel(346, 260, 255.3, 254.1, 172.4, 129.6, "plumb_bob", (-0.35, 0.15, 1.2e-3, -6e-4, -0.02))
LIDAR = LidarInfo(name="livox_avia", kind="solid_state", deskewable=True, fov_deg=(70.4, 77.2))
T0 = 1_700_000_000_000_000_000  # absolute ns, like a ROS stamp


def random_events(n, dur_ns, seed=0, t0=T0):
    rng = np.random.default_rng(seed)
    # uneven: dense second half, a 400 ms gap, and many duplicate timestamps
    a = rng.integers(0, dur_ns // 2, n // 3)
    b = rng.integers(dur_ns // 2 + 400_000_000, dur_ns, n - n // 3)
    t = np.sort(np.concatenate([a, b])) // 1000 * 1000 + t0  # µs resolution -> duplicates
    return EventArray(rng.integers(0, 346, n), rng.integers(0, 260, n), t,
                      np.where(rng.random(n) < 0.5, -1, 1).astype(np.int8))


def random_points(scans, dur_ns, seed=1, t0=T0):
    rng = np.random.default_rng(seed)
    parts, stamps = [], []
    period = dur_ns // scans
    for s in range(scans):
        m = int(rng.integers(500, 3000))
        ts = t0 + s * period + np.sort(rng.integers(0, period, m))
        xyz = rng.normal(0, 5, (m, 3)).astype(np.float32)
        parts.append(LidarPoints(xyz, rng.uniform(0, 255, m).astype(np.float32), ts, np.full(m, s, np.int32)))
        stamps.append(t0 + s * period + period)  # stamp at scan end, not its first point
    return LidarPoints.concatenate(parts), np.array(stamps, np.int64)


@pytest.fixture(scope="module")
def mem():
    dur = 5_000_000_000
    ev = random_events(300_000, dur)
    pts, stamps = random_points(50, dur)
    return MemoryRecording(ev, pts, camera=CAM, lidar=LIDAR, scan_stamps=stamps, source="unit-test")


@pytest.fixture(scope="module")
def native_file(mem, tmp_path_factory):
    path = tmp_path_factory.mktemp("native") / "rec.h5"
    write_native(path, mem, chunk_ns=333_333_333, extra={"note": "hello", "n": 3})
    return path


def _eq_events(a: EventArray, b: EventArray):
    for c in ("x", "y", "t", "p"):
        ca, cb = getattr(a, c), getattr(b, c)
        assert ca.dtype == cb.dtype, c
        np.testing.assert_array_equal(ca, cb, err_msg=c)


def _eq_points(a: LidarPoints, b: LidarPoints):
    for c in ("xyz", "reflectivity", "t", "scan"):
        ca, cb = getattr(a, c), getattr(b, c)
        assert ca.dtype == cb.dtype, c
        np.testing.assert_array_equal(ca, cb, err_msg=c)


def test_round_trip_every_column(mem, native_file):
    assert is_native(native_file) and detect_format(native_file) == "native"
    rec = open_recording(native_file)
    assert isinstance(rec, NativeRecording)
    assert rec.event_count == mem.event_count and rec.scan_count == 50 and rec.point_count == len(mem.all_points)
    _eq_events(rec.events(), mem.all_events)
    _eq_points(rec.points(), mem.all_points)
    assert rec.camera == CAM and rec.lidar == LIDAR
    assert rec.extra == {"note": "hello", "n": 3}
    assert "unit-test" in rec.source
    for k in ("start", "stop", "t_min", "t_max", "stamp"):
        np.testing.assert_array_equal(getattr(rec.scan_table, k), getattr(mem.scan_table, k), err_msg=k)
    assert rec.time_range() == mem.time_range()
    rec.close()


def test_event_windows_match_numpy_masks(mem, native_file):
    t = mem.all_events.t
    rng = np.random.default_rng(4)
    windows = [(None, None), (None, int(t[1000])), (int(t[-5]), None), (int(t[0]) - 1, int(t[0]) + 1),
               (int(t[-1]), int(t[-1]) + 1), (int(t[-1]) + 1, int(t[-1]) + 10**9), (T0 - 10**9, T0 - 1)]
    # exact event times, exact index (ms) edges, +-1 ns around them, and random windows of every size
    for k in rng.integers(0, len(t), 15):
        windows += [(int(t[k]), int(t[k]) + 1), (int(t[k]) + 1, int(t[k]) + 100_000_000)]
    for ms in (0, 1, 2, 999, 2500, 2600, 4999):
        e = int(t[0]) + ms * INDEX_STEP_NS
        windows += [(e, e + INDEX_STEP_NS), (e - 1, e + 1), (e + 1, e + 3 * INDEX_STEP_NS - 1)]
    for a in rng.integers(T0 - 10**8, T0 + 6 * 10**9, 30):
        windows.append((int(a), int(a) + int(rng.integers(1, 10**9))))
    with NativeRecording(native_file) as rec:
        for t0, t1 in windows:
            m = np.ones(len(t), bool)
            if t0 is not None:
                m &= t >= t0
            if t1 is not None:
                m &= t < t1
            _eq_events(rec.events(t0, t1), mem.all_events[m])


def test_point_windows_and_scans(mem, native_file):
    pts = mem.all_points
    rng = np.random.default_rng(8)
    with NativeRecording(native_file) as rec:
        for a in list(rng.integers(T0 - 10**8, T0 + 6 * 10**9, 20)) + [int(pts.t[0]), int(pts.t[-1])]:
            t0, t1 = int(a), int(a) + int(rng.integers(1, 2 * 10**9))
            m = (pts.t >= t0) & (pts.t < t1)
            _eq_points(rec.points(t0, t1), pts[m])
            # iter_scans gives whole scans overlapping the window, in order
            got = list(rec.iter_scans(t0, t1))
            want = np.unique(pts.scan[m])
            assert [int(s.scan[0]) for s in got] == want.tolist()
            for s in got:
                _eq_points(s, pts[pts.scan == s.scan[0]])
        all_scans = list(rec.iter_scans())
        assert len(all_scans) == 50
        _eq_points(LidarPoints.concatenate(all_scans), pts)


def test_iter_events_and_event_counts(mem, native_file):
    t = mem.all_events.t
    with NativeRecording(native_file) as rec:
        chunks = list(rec.iter_events(100_000_000))
        _eq_events(EventArray.concatenate(chunks), mem.all_events)
        assert all(len(c) and c.t[-1] - c.t[0] < 100_000_000 for c in chunks)
        # the 400 ms gap yields no chunk: fewer chunks than windows
        assert len(chunks) < (t[-1] - t[0]) // 100_000_000 + 1
        for bin_ns, t0, t1 in ((10_000_000, None, None), (1_000_000, int(t[0]) + 123, int(t[0]) + 2 * 10**9),
                               (333_333, int(t[-1]) - 10**8, int(t[-1]) + 1)):
            starts, counts = rec.event_counts(bin_ns, t0, t1)
            ref, _ = np.histogram(t, bins=np.append(starts, starts[-1] + bin_ns))
            np.testing.assert_array_equal(counts, ref)
            mem_starts, mem_counts = mem.event_counts(bin_ns, t0, t1)
            np.testing.assert_array_equal(starts, mem_starts)


def test_event_counts_read_the_times_in_chunks(mem, native_file, monkeypatch):
    """Many bins (more than the one-lookup-per-edge limit) are counted from the event times read
    in chunks: the same counts as a histogram of the times whatever the chunk size, including
    chunks smaller than a bin and bins straddling chunk joins."""
    from evlcal.service.recording import Recording

    t = mem.all_events.t
    with NativeRecording(native_file) as rec:
        for chunk in (997, 10_000, 1 << 21):
            monkeypatch.setattr(Recording, "_TIMES_CHUNK", chunk)
            for bin_ns, t0, t1 in ((100_000, None, None), (37_000, int(t[0]) - 5 * 10**6, int(t[0]) + 10**8)):
                starts, counts = rec.event_counts(bin_ns, t0, t1)
                assert len(counts) > Recording._LOOKUPS_MAX
                ref, _ = np.histogram(t, bins=np.append(starts, starts[-1] + bin_ns))
                if t1 is not None:  # the last bin ends at t1
                    ref[-1] = np.count_nonzero((t >= starts[-1]) & (t < t1))
                np.testing.assert_array_equal(counts, ref)
                np.testing.assert_array_equal(mem.event_counts(bin_ns, t0, t1)[1], counts)


def test_ms_index_at_chunk_boundaries(tmp_path, monkeypatch):
    """Chunks split exactly on, just before and just after ms edges, duplicates across chunk joins, and an
    index built in several passes (small build step) must all give the searchsorted ground truth."""
    monkeypatch.setattr(native, "_INDEX_BUILD_EVENTS", 1000)
    rng = np.random.default_rng(2)
    t = T0 + np.sort(np.concatenate([rng.integers(0, 30 * INDEX_STEP_NS, 9000),
                                     np.repeat(np.arange(5, 25) * INDEX_STEP_NS, 30),           # on the edges
                                     np.arange(5, 25) * INDEX_STEP_NS - 1]))                    # just before
    n = len(t)
    ev = EventArray(rng.integers(0, 346, n), rng.integers(0, 260, n), t, np.ones(n, np.int8))
    cuts = sorted(set([0, n] + [int(np.searchsorted(t, T0 + k * INDEX_STEP_NS)) for k in range(0, 30, 3)]
                      + [int(np.searchsorted(t, T0 + k * INDEX_STEP_NS)) + 1 for k in range(1, 30, 4)]
                      + list(rng.integers(0, n, 15))))
    path = tmp_path / "cuts.h5"
    with NativeWriter(path, camera=CAM) as w:
        for a, b in zip(cuts[:-1], cuts[1:]):
            w.append_events(ev[a:b])
    with h5py.File(path, "r") as f:
        idx = f["events/ms_to_idx"][:]
        t_first = f["events"].attrs["index_t0"]
        assert f["events"].attrs["index_step_ns"] == INDEX_STEP_NS
    assert t_first == t[0]
    edges = t[0] + INDEX_STEP_NS * np.arange(len(idx))
    np.testing.assert_array_equal(idx, np.searchsorted(t, edges, side="left"))
    assert idx[-1] == n and edges[-2] <= t[-1] < edges[-1]
    with NativeRecording(path) as rec:
        for e in edges:
            for t0 in (int(e) - 1, int(e), int(e) + 1):
                m = (t >= t0) & (t < t0 + INDEX_STEP_NS)
                _eq_events(rec.events(t0, t0 + INDEX_STEP_NS), ev[m])


def test_window_reads_only_its_part(tmp_path):
    """A 100 ms window of an 8 s file reads only that window (instrumented dataset reads)."""
    ev = random_events(400_000, 8_000_000_000, seed=5)
    path = tmp_path / "long.h5"
    write_native(path, MemoryRecording(ev, camera=CAM))

    with NativeRecording(path) as rec:
        log: list[int] = []
        rec._ev = {k: CountingDataset(v, log) for k, v in rec._ev.items()}
        t0 = T0 + 6_000_000_000
        got = rec.events(t0, t0 + 100_000_000)
        m = (ev.t >= t0) & (ev.t < t0 + 100_000_000)
        _eq_events(got, ev[m])
        per_ms = np.diff(np.searchsorted(ev.t, t0 + INDEX_STEP_NS * np.arange(-1, 102)))
        # the 4 window columns + at most one millisecond of times per boundary search
        assert sum(log) <= 4 * len(got) + 2 * per_ms.max(), (sum(log), len(got))
        assert sum(log) < len(ev) // 10


def test_empty_recording(tmp_path):
    path = write_native(tmp_path / "empty.h5", MemoryRecording(camera=None))
    with NativeRecording(path) as rec:
        assert rec.event_count == 0 and rec.scan_count == 0 and rec.point_count == 0
        assert len(rec.events()) == 0 and len(rec.events(0, 10**18)) == 0 and len(rec.points()) == 0
        assert list(rec.iter_events(10**6)) == [] and list(rec.iter_scans()) == []
        s, c = rec.event_counts(10**6)
        assert s.size == 0 and c.size == 0
        assert rec.camera is None
        with pytest.raises(RecordingError, match="no events and no LiDAR points"):
            rec.time_range()
        assert rec.summary()["time_range_ns"] is None


def test_points_only_and_events_only(tmp_path, mem):
    p = write_native(tmp_path / "lidar.h5", MemoryRecording(points=mem.all_points, lidar=LIDAR,
                                                             scan_stamps=mem.scan_table.stamp))
    with NativeRecording(p) as rec:
        assert rec.event_count == 0
        _eq_points(rec.points(), mem.all_points)
        assert rec.time_range() == (int(mem.all_points.t.min()), int(mem.all_points.t.max()))
    e = write_native(tmp_path / "ev.h5", MemoryRecording(mem.all_events[:5000], camera=CAM))
    with NativeRecording(e) as rec:
        assert rec.scan_count == 0 and len(rec.points(None, None)) == 0
        _eq_events(rec.events(), mem.all_events[:5000])


def test_events_going_back_in_time(tmp_path):
    path = tmp_path / "back.h5"
    ev = random_events(2000, 10**9, seed=3)
    w = NativeWriter(path, camera=CAM)
    w.append_events(ev[:1000])
    # a chunk starting before the previous chunk's last event
    with pytest.raises(ReaderError) as exc:
        w.append_events(ev[500:1500])
    msg = str(exc.value)
    assert str(path) in msg and f"t={ev.t[500]}" in msg and f"t={ev.t[999]}" in msg
    # a chunk unsorted inside
    bad = EventArray(ev.x[1000:1010], ev.y[1000:1010], ev.t[1000:1010][::-1], ev.p[1000:1010])
    with pytest.raises(ReaderError) as exc:
        w.append_events(bad)
    assert f"t={ev.t[1009]} then t={ev.t[1008]}" in str(exc.value)
    # nothing already written is lost
    w.append_events(ev[1000:])
    w.close()
    with NativeRecording(path) as rec:
        _eq_events(rec.events(), ev)


def test_truncated_and_foreign_files(tmp_path, native_file):
    data = native_file.read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ReaderError, match="cut.h5"):
        rec = open_recording(cut)
        rec.events()
    with pytest.raises(ReaderError, match="cut.h5: cannot open as HDF5"):
        NativeRecording(cut)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.create_dataset("foo", data=np.arange(3))
    assert not is_native(other)
    with pytest.raises(ReaderError, match=r"other.h5: not an evlcal native file \(format attribute None\)"):
        NativeRecording(other)
    txt = tmp_path / "notes.txt"
    txt.write_text("hello")
    with pytest.raises(ReaderError, match="notes.txt: unknown recording format"):
        open_recording(txt)
    with pytest.raises(ReaderError, match="nothing.h5: no such file"):
        open_recording(tmp_path / "nothing.h5")


def test_unclosed_or_damaged_native_files(tmp_path):
    p = tmp_path / "unclosed.h5"
    with h5py.File(p, "w") as f:  # what a writer that never reached close() leaves: no index, no scan table
        f.attrs["format"] = FORMAT_NAME
        f.attrs["version"] = FORMAT_VERSION
        for c, dt in (("x", "u2"), ("y", "u2"), ("t", "i8"), ("p", "i1")):
            f.create_dataset(f"events/{c}", data=np.zeros(4, dt))
        f.create_group("lidar")
    with pytest.raises(ReaderError, match=r"unclosed.h5: native file lacks /events/ms_to_idx \(and 9 more\)"):
        NativeRecording(p)
    newer = tmp_path / "newer.h5"
    write_native(newer, MemoryRecording(camera=CAM))
    with h5py.File(newer, "a") as f:
        f.attrs["version"] = FORMAT_VERSION + 1
    with pytest.raises(ReaderError, match=f"version {FORMAT_VERSION + 1} is newer"):
        NativeRecording(newer)
    badjson = tmp_path / "badjson.h5"
    write_native(badjson, MemoryRecording(camera=CAM))
    with h5py.File(badjson, "a") as f:
        f.attrs["lidar_json"] = "{not json"
    with pytest.raises(ReaderError, match="'lidar_json' is not valid JSON"):
        NativeRecording(badjson)


def test_layout_on_disk(native_file, mem):
    """The layout docs/native-format.md describes."""
    with h5py.File(native_file, "r") as f:
        assert f.attrs["format"] == "evlcal-native" and f.attrs["version"] == 1
        assert {"source", "camera_json", "lidar_json", "extra_json"} <= set(f.attrs)
        dtypes = {k: f["events"][k].dtype.str for k in ("x", "y", "t", "p")}
        assert dtypes == {"x": "<u2", "y": "<u2", "t": "<i8", "p": "|i1"}
        assert f["events/ms_to_idx"].dtype == np.int64
        assert f["lidar/xyz"].shape == (len(mem.all_points), 3) and f["lidar/xyz"].dtype == np.float32
        assert f["lidar/reflectivity"].dtype == np.float32 and f["lidar/scan"].dtype == np.int32
        assert set(f["lidar/scans"]) == {"start", "stop", "t_min", "t_max", "stamp"}
        assert f["events/t"].chunks == (1 << 18,) and f["events/t"].compression is None


def test_camera_override(native_file):
    other = CameraModel(346, 260, 300, 300, 173, 130)
    assert open_recording(native_file, camera=other).camera == other


def test_writer_stopped_by_an_error_marks_the_file_incomplete(tmp_path):
    ev = random_events(3000, 10**9, seed=6)
    path = tmp_path / "partial.h5"
    with pytest.raises(RuntimeError, match="source broke"):
        with NativeWriter(path, camera=CAM) as w:
            w.append_events(ev[:1000])
            raise RuntimeError("source broke")
    with NativeRecording(path) as rec:
        _eq_events(rec.events(), ev[:1000])
        assert any("incomplete" in m and "RuntimeError: source broke" in m for m in rec.report.warnings)
    # a normal close is not marked
    write_native(tmp_path / "full.h5", MemoryRecording(ev, camera=CAM))
    with NativeRecording(tmp_path / "full.h5") as rec:
        assert rec.report.warnings == []
