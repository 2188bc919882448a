"""DSEC / M3ED events HDF5 reader: files written here with h5py, read back and checked exactly."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from evlcal.service.camera import CameraModel
from evlcal.service.errors import ReaderError
from evlcal.service.io import detect_format, open_recording
from evlcal.service.io.dsec import DsecRecording
from readcount import CountingDataset

T_OFFSET_US = 1_650_000_000_123_456  # DSEC stores a large epoch offset in µs
W, H = 640, 480
CAM = CameraModel(W, H, 553.4, 553.6, 319.7, 237.5, "plumb_bob", (-0.0857, 0.1616, 0.0011, -0.0003))


def _events(n=200_000, dur_us=3_000_000, seed=0, width=W, height=H):
    rng = np.random.default_rng(seed)
    # uneven rate: a burst in the middle third, a gap of dur/10 (300 ms for 3 s), duplicate timestamps
    t = np.concatenate([rng.integers(0, dur_us // 3, n // 4), rng.integers(dur_us // 3, 2 * dur_us // 3, n // 2),
                        rng.integers(2 * dur_us // 3 + dur_us // 10, dur_us, n - n // 4 - n // 2)])
    t.sort()
    x = rng.integers(0, width, n).astype(np.uint16)
    y = rng.integers(0, height, n).astype(np.uint16)
    p = rng.integers(0, 2, n).astype(np.uint8)
    return x, y, t.astype(np.uint32), p


def _ms_index(t_us):
    """Ground truth index: entry k = first event with t >= k ms, one entry per ms up to the last event."""
    edges = 1000 * np.arange(int(t_us[-1]) // 1000 + 1, dtype=np.int64)
    return np.searchsorted(t_us.astype(np.int64), edges, side="left").astype(np.uint64)


def write_dsec(path, x, y, t, p, *, t_offset=T_OFFSET_US, index=True, compression=None, **ds_kw):
    with h5py.File(path, "w") as f:
        g = f.create_group("events")
        for name, arr in (("x", x), ("y", y), ("t", t), ("p", p)):
            g.create_dataset(name, data=arr, chunks=(min(len(arr), 1 << 14),) if len(arr) else None,
                             compression=compression, **ds_kw)
        if t_offset is not None:
            f.create_dataset("t_offset", data=np.int64(t_offset))
        if index:
            f.create_dataset("ms_to_idx", data=_ms_index(t))
    return path


def _truth(x, y, t, p, t_offset=T_OFFSET_US):
    return x, y, (t.astype(np.int64) + t_offset) * 1000, np.where(p > 0, 1, -1).astype(np.int8)


def _check_equal(ev, x, y, t, p):
    assert ev.x.dtype == np.uint16 and ev.y.dtype == np.uint16 and ev.t.dtype == np.int64 and ev.p.dtype == np.int8
    np.testing.assert_array_equal(ev.x, x)
    np.testing.assert_array_equal(ev.y, y)
    np.testing.assert_array_equal(ev.t, t)
    np.testing.assert_array_equal(ev.p, p)


@pytest.fixture(scope="module")
def dsec_file(tmp_path_factory):
    cols = _events()
    path = write_dsec(tmp_path_factory.mktemp("dsec") / "events.h5", *cols)
    return path, cols


def test_detect_and_open(dsec_file):
    path, cols = dsec_file
    assert detect_format(path) == "dsec"
    rec = open_recording(path, camera=CAM)
    assert isinstance(rec, DsecRecording) and rec.layout == "dsec"
    assert rec.event_count == len(cols[0])
    assert rec.scan_count == 0 and rec.point_count == 0 and len(rec.points()) == 0
    assert rec.camera == CAM
    assert rec.t_offset_us == T_OFFSET_US


def test_all_events_exact(dsec_file):
    path, cols = dsec_file
    x, y, t, p = _truth(*cols)
    with DsecRecording(path, camera=CAM) as rec:
        _check_equal(rec.events(), x, y, t, p)
        assert rec.time_range() == (int(t[0]), int(t[-1]))
        assert rec.report.dropped == {}


def test_windows_exact(dsec_file):
    path, cols = dsec_file
    x, y, t, p = _truth(*cols)
    rng = np.random.default_rng(5)
    with DsecRecording(path, camera=CAM) as rec:
        edges = [(int(t[0]), int(t[0]) + 1), (int(t[-1]), int(t[-1]) + 1), (int(t[0]) - 10**9, int(t[0]) + 5_000_000),
                 (int(t[-1]) - 7, int(t[-1]) + 10**9), (int(t[-1]) + 1, int(t[-1]) + 10)]
        # exact event times (duplicates included), ms boundaries, sub-µs offsets and random windows
        for k in rng.integers(0, len(t), 20):
            edges.append((int(t[k]), int(t[k]) + 100_000_000))
            edges.append((int(t[k]) + 1, int(t[k]) + 999))
        for ms in (0, 1, 999, 1000, 1999, 2300, 2999):
            e = (T_OFFSET_US + ms * 1000) * 1000
            edges.append((e, e + 1_000_000))
            edges.append((e - 1, e + 1))
        for a in rng.integers(int(t[0]) - 10**7, int(t[-1]) + 10**7, 30):
            edges.append((int(a), int(a) + int(rng.integers(1, 400_000_000))))
        for t0, t1 in edges:
            m = (t >= t0) & (t < t1)
            _check_equal(rec.events(t0, t1), x[m], y[m], t[m], p[m])


def test_iter_events_and_counts(dsec_file):
    path, cols = dsec_file
    x, y, t, p = _truth(*cols)
    with DsecRecording(path, camera=CAM) as rec:
        chunks = list(rec.iter_events(250_000_000))
        assert all(len(c) for c in chunks)
        _check_equal(type(chunks[0]).concatenate(chunks), x, y, t, p)
        for c in chunks:  # each chunk inside its own window
            assert (c.t[-1] - c.t[0]) < 250_000_000
        starts, counts = rec.event_counts(10_000_000)
        ref, _ = np.histogram(t, bins=np.append(starts, starts[-1] + 10_000_000))
        np.testing.assert_array_equal(counts, ref)
        assert counts.sum() == len(t)
        # the 300 ms gap is there
        assert (counts == 0).sum() >= 29


def test_window_reads_only_its_part(dsec_file):
    """A 100 ms window of a 3 s file reads a small fraction of the events (instrumented dataset reads)."""
    path, cols = dsec_file

    with DsecRecording(path, camera=CAM) as rec:
        log: list[int] = []
        rec._ev = {k: CountingDataset(v, log) for k, v in rec._ev.items()}
        t0 = (T_OFFSET_US + 1_500_000) * 1000
        ev = rec.events(t0, t0 + 100_000_000)
        assert len(ev) > 1000
        total = sum(log)
        # 4 columns of the window itself plus two bounded searches inside one millisecond each
        assert total <= 4 * len(ev) + 2 * 2000, (total, len(ev))
        assert max(log) <= len(ev) + 10


def test_no_camera_warns(dsec_file):
    path, cols = dsec_file
    with DsecRecording(path) as rec:
        assert rec.camera is None
        assert any("no camera" in w and "--camera" in w for w in rec.report.warnings)
        assert len(rec.events()) == len(cols[0])


def test_camera_from_yaml_path(dsec_file, tmp_path):
    path, _ = dsec_file
    y = tmp_path / "cam_to_cam.yaml"
    y.write_text("intrinsics:\n  cam0:\n    camera_matrix: [553.4, 553.6, 319.7, 237.5]\n"
                 "    distortion_coeffs: [-0.0857, 0.1616, 0.0011, -0.0003]\n    distortion_model: plumb_bob\n"
                 "    resolution: [640, 480]\n")
    assert open_recording(path, camera=str(y)).camera == CAM
    assert DsecRecording(path, camera=y).camera == CAM


def test_events_outside_sensor_dropped_and_counted_once(tmp_path):
    x, y, t, p = _events(n=20_000, dur_us=500_000, seed=2)
    x[::97] = W + 3          # outside in x
    y[5::101] = H            # outside in y
    outside = (x >= W) | (y >= H)
    path = write_dsec(tmp_path / "out.h5", x, y, t, p)
    tx, ty, tt, tp = _truth(x, y, t, p)
    with DsecRecording(path, camera=CAM) as rec:
        ev = rec.events()
        _check_equal(ev, tx[~outside], ty[~outside], tt[~outside], tp[~outside])
        assert rec.report.dropped == {"events_outside_sensor": int(outside.sum())}
        # reading again (whole, and in overlapping windows) does not count again
        rec.events()
        list(rec.iter_events(10_000_000))
        w0 = int(tt[100])
        rec.events(w0, w0 + 50_000_000)
        assert rec.report.dropped == {"events_outside_sensor": int(outside.sum())}
    # windows count only what they read
    with DsecRecording(path, camera=CAM) as rec:
        t0, t1 = int(tt[0]), int(tt[0]) + 100_000_000
        m = (tt >= t0) & (tt < t1)
        rec.events(t0, t1)
        assert rec.report.dropped["events_outside_sensor"] == int((outside & m).sum())


def test_backwards_time_is_warned(tmp_path):
    x, y, t, p = _events(n=5000, dur_us=200_000, seed=3)
    t = t.copy()
    j = 2500
    t[j] = t[j - 1] - 50  # one event goes back 50 µs
    path = write_dsec(tmp_path / "back.h5", x, y, t, p, index=False)
    with DsecRecording(path, camera=CAM) as rec:
        ev = rec.events()
        assert len(ev) == 5000
        msg = " ".join(rec.report.warnings)
        assert "back in time" in msg and f"index {j}" in msg
        assert f"t={int(t[j - 1])} then t={int(t[j])}" in msg
        assert "/events/t" in msg and str(path) in msg


def test_missing_index_is_rebuilt(tmp_path):
    x, y, t, p = _events(n=30_000, dur_us=800_000, seed=4)
    path = write_dsec(tmp_path / "noidx.h5", x, y, t, p, index=False)
    tx, ty, tt, tp = _truth(x, y, t, p)
    with DsecRecording(path, camera=CAM) as rec:
        assert any("index" in w for w in rec.report.warnings)
        np.testing.assert_array_equal(rec._ms, _ms_index(t).astype(np.int64))
        for t0 in (int(tt[0]), int(tt[7000]), int(tt[20000]) + 3):
            m = (tt >= t0) & (tt < t0 + 123_456_789)
            _check_equal(rec.events(t0, t0 + 123_456_789), tx[m], ty[m], tt[m], tp[m])


def test_missing_offset_is_zero_and_warned(tmp_path):
    x, y, t, p = _events(n=1000, dur_us=50_000, seed=1)
    path = write_dsec(tmp_path / "nooff.h5", x, y, t, p, t_offset=None)
    with DsecRecording(path, camera=CAM) as rec:
        assert rec.events().t[0] == int(t[0]) * 1000
        assert any("t_offset" in w for w in rec.report.warnings)


def _write_raw(path, datasets: dict):
    with h5py.File(path, "w") as f:
        for k, v in datasets.items():
            f.create_dataset(k, data=v)
    return path


def _cols(n=1000):
    x, y, t, p = _events(n=n, dur_us=20_000, seed=9)
    return {"events/x": x, "events/y": y, "events/t": t, "events/p": p, "t_offset": np.int64(0),
            "ms_to_idx": _ms_index(t)}


@pytest.mark.parametrize("mutate, needles", [
    (lambda d: d.pop("events/p"), ["missing dataset /events/p"]),
    (lambda d: d.update({"events/y": d["events/y"][:-3]}), ["/events/y has 997 values", "/events/t has 1000"]),
    (lambda d: d.update({"events/t": d["events/t"].astype(np.float64)}), ["/events/t", "float64"]),
    (lambda d: d.update({"events/x": d["events/x"].reshape(-1, 2)}), ["/events/x", "(500, 2)"]),
    (lambda d: d.update({"ms_to_idx": d["ms_to_idx"][::-1].copy()}), ["/ms_to_idx goes backwards"]),
    (lambda d: d.update({"ms_to_idx": d["ms_to_idx"] + np.uint64(5000)}), ["/ms_to_idx[0] = 5000", "outside"]),
    (lambda d: d.update({"ms_to_idx": np.minimum(d["ms_to_idx"] + np.uint64(40), np.uint64(1000))}),
     ["/ms_to_idx", "disagrees with /events/t"]),
])
def test_bad_files_raise_reader_error(tmp_path, mutate, needles):
    d = _cols()
    mutate(d)
    path = _write_raw(tmp_path / "bad.h5", d)
    with pytest.raises(ReaderError) as exc:
        DsecRecording(path)
    msg = str(exc.value)
    assert str(path) in msg
    for n in needles:
        assert n in msg, msg


def test_bad_polarity_raises_on_read(tmp_path):
    d = _cols()
    d["events/p"] = d["events/p"].copy()
    d["events/p"][17] = 7
    path = _write_raw(tmp_path / "pol.h5", d)
    with DsecRecording(path) as rec, pytest.raises(ReaderError, match=r"/events/p\[17\] = 7"):
        rec.events()


def test_not_events_hdf5(tmp_path):
    path = _write_raw(tmp_path / "other.h5", {"images/data": np.zeros((2, 4, 4), np.uint8)})
    assert detect_format(path) == "dsec"
    with pytest.raises(ReaderError, match=r"no events found.*top-level: images"):
        open_recording(path)
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    with pytest.raises(ReaderError, match="junk.h5: cannot open as HDF5"):
        DsecRecording(junk)


def test_unavailable_compression_filter(tmp_path, monkeypatch):
    x, y, t, p = _events(n=2000, dur_us=50_000)
    path = write_dsec(tmp_path / "gz.h5", x, y, t, p, compression="gzip")
    monkeypatch.setattr(h5py.h5z, "filter_avail", lambda code: False)
    with pytest.raises(ReaderError, match=r"/events/x is compressed with HDF5 filter id 1 .*hdf5plugin"):
        DsecRecording(path)


def test_compressed_file_reads_like_plain(tmp_path):
    x, y, t, p = _events(n=50_000, dur_us=1_000_000, seed=11)
    path = write_dsec(tmp_path / "lzf.h5", x, y, t, p, compression="lzf")
    with DsecRecording(path, camera=CAM) as rec:
        _check_equal(rec.events(), *_truth(x, y, t, p))


def test_blosc_compressed_dsec(tmp_path):
    """Real DSEC files are Blosc-compressed (hdf5plugin)."""
    import hdf5plugin

    x, y, t, p = _events(n=50_000, dur_us=1_000_000, seed=12)
    path = write_dsec(tmp_path / "blosc.h5", x, y, t, p, **hdf5plugin.Blosc(cname="zstd", clevel=5))
    with DsecRecording(path, camera=CAM) as rec:
        _check_equal(rec.events(), *_truth(x, y, t, p))


# ---- M3ED ------------------------------------------------------------------------------------------------------

M3ED_W, M3ED_H = 1280, 720


def write_m3ed(path, side_cols: dict, calib=True):
    with h5py.File(path, "w") as f:
        for side, (x, y, t, p) in side_cols.items():
            g = f.create_group(f"prophesee/{side}")
            g.create_dataset("x", data=x, dtype="u2", compression="lzf", chunks=(4000,))
            g.create_dataset("y", data=y, dtype="u2", compression="lzf", chunks=(4000,))
            g.create_dataset("t", data=t.astype(np.int64), dtype="i8", compression="lzf", chunks=(4000,))
            g.create_dataset("p", data=p.astype(np.int8), dtype="i1", compression="lzf", chunks=(4000,))
            # M3ED: one entry per whole ms strictly before the last event
            edges = 1000 * np.arange(int(t[-1]) // 1000, dtype=np.int64)
            g.create_dataset("ms_map_idx", data=np.searchsorted(t.astype(np.int64), edges).astype(np.uint64))
            if calib:
                c = g.create_group("calib")
                c["camera_model"] = "pinhole"
                c["distortion_model"] = "equidistant"
                c["distortion_coeffs"] = np.array([-0.05, 0.01, -0.002, 0.0003])
                c["intrinsics"] = np.array([1030.5, 1031.2, 640.3, 360.7]) + (0 if side == "left" else 10)
                c["resolution"] = np.array([M3ED_W, M3ED_H])
                c["T_to_prophesee_left"] = np.eye(4)
        f.create_group("ouster").create_dataset("ts_start", data=np.zeros(3, np.int64))
    return path


def test_m3ed_layout(tmp_path):
    left = _events(n=40_000, dur_us=1_200_000, seed=20, width=M3ED_W, height=M3ED_H)
    right = _events(n=30_000, dur_us=1_100_000, seed=21, width=M3ED_W, height=M3ED_H)
    path = write_m3ed(tmp_path / "car_data.h5", {"left": left, "right": right})
    assert detect_format(path) == "dsec"
    rec = open_recording(path)
    assert isinstance(rec, DsecRecording) and rec.layout == "m3ed" and rec.group == "prophesee/left"
    assert rec.camera == CameraModel(M3ED_W, M3ED_H, 1030.5, 1031.2, 640.3, 360.7, "equidistant",
                                     (-0.05, 0.01, -0.002, 0.0003))
    assert any("ouster" in w for w in rec.report.warnings)
    x, y, t, p = _truth(*left, t_offset=0)
    _check_equal(rec.events(), x, y, t, p)
    for t0 in (int(t[0]), int(t[1000]) + 1, 1_150_000_000, int(t[-1])):  # also past the index's last entry
        m = (t >= t0) & (t < t0 + 77_000_000)
        _check_equal(rec.events(t0, t0 + 77_000_000), x[m], y[m], t[m], p[m])
    r = DsecRecording(path, group="prophesee/right")
    assert r.camera.fx == 1040.5 and r.event_count == 30_000
    assert open_recording(path, events_topic="/prophesee/right").event_count == 30_000
    _check_equal(r.events(), *_truth(*right, t_offset=0))
    # an explicit camera overrides the file's calibration
    assert DsecRecording(path, camera=CAM).camera == CAM
    with pytest.raises(ReaderError, match=r"no group /prophesee/middle"):
        DsecRecording(path, group="prophesee/middle")


def test_empty_events_file(tmp_path):
    path = write_dsec(tmp_path / "empty.h5", np.zeros(0, np.uint16), np.zeros(0, np.uint16),
                      np.zeros(0, np.uint32), np.zeros(0, np.uint8), index=False)
    with DsecRecording(path, camera=CAM) as rec:
        assert rec.event_count == 0 and len(rec.events()) == 0 and len(rec.events(0, 10**19)) == 0
        assert list(rec.iter_events(10**6)) == []
        assert rec.summary()["time_range_ns"] is None


def test_wide_integer_columns_without_camera(tmp_path):
    """Exports with int32 pixels: values that do not fit uint16 raw pixels are dropped, not wrapped."""
    x, y, t, p = _events(n=1000, dur_us=10_000, seed=8)
    x32 = x.astype(np.int32)
    x32[10] = -1
    x32[20] = 70_000
    path = write_dsec(tmp_path / "wide.h5", x32, y.astype(np.int32), t.astype(np.int64), p.astype(np.int8))
    with DsecRecording(path) as rec:
        ev = rec.events()
        keep = np.ones(1000, bool)
        keep[[10, 20]] = False
        _check_equal(ev, *(c[keep] for c in _truth(x, y, t, p)))
        assert rec.report.dropped == {"events_outside_sensor": 2}


def test_negative_relative_times(tmp_path):
    """A generic layout may hold times before its offset: windows there are exact too."""
    x, y, t, p = _events(n=4000, dur_us=40_000, seed=13)
    t = t.astype(np.int64) - 20_000  # half the events before 0 µs
    path = write_dsec(tmp_path / "neg.h5", x, y, t, p, t_offset=1_000_000, index=False)
    # rebuilt index covers t >= 0 only; with int64 times the reader must not index it from the end
    with DsecRecording(path) as rec:
        tx, ty, tt, tp = _truth(x, y, t, p, t_offset=1_000_000)
        for t0 in (int(tt[0]), int(tt[100]) + 1, 1_000_000 * 1000 - 5_000_000, int(tt[3000])):
            m = (tt >= t0) & (tt < t0 + 7_000_000)
            _check_equal(rec.events(t0, t0 + 7_000_000), tx[m], ty[m], tt[m], tp[m])
