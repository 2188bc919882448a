"""ROS 1 / ROS 2 bag reading and writing, checked field by field against the arrays written."""

from __future__ import annotations

import numpy as np
import pytest
from bagfixtures import CAMERA, T0, bag_path, make_recording, raw_bag

from evlcal.clients.cli import main
from evlcal.service.errors import ReaderError, RecordingError
from evlcal.service.io import detect_format, open_recording
from evlcal.service.io import rosmsgs as rm
from evlcal.service.io.native import NativeRecording
from evlcal.service.io.rosbag import BagRecording
from evlcal.service.io.rosbag_writer import write_ros1_bag, write_ros2_bag

FORMATS = ["ros1", "sqlite3", "mcap"]
EVENT_TYPES = ["dvs_msgs/msg/EventArray", "dv_ros_msgs/msg/EventArray", "prophesee_event_msgs/msg/EventArray",
               "event_camera_msgs/msg/EventPacket"]
LAYOUTS = ["livox_pointcloud2", "livox_custom", "livox_custom_v1", "ouster", "velodyne", "livox_v1_pointcloud2"]


def write(fmt, path, rec, **kw):
    if fmt == "ros1":
        return write_ros1_bag(path, rec, **kw)
    return write_ros2_bag(path, rec, storage=fmt, **kw)


@pytest.fixture(scope="module")
def rec():
    return make_recording()


def assert_events_equal(got, want):
    assert len(got) == len(want)
    np.testing.assert_array_equal(got.t, want.t)
    np.testing.assert_array_equal(got.x, want.x)
    np.testing.assert_array_equal(got.y, want.y)
    np.testing.assert_array_equal(got.p, want.p)
    assert got.t.dtype == np.int64 and got.x.dtype == np.uint16 and got.p.dtype == np.int8


# ---- codecs against rosbags' own serialiser ---------------------------------------------------
@pytest.mark.parametrize("ros", [1, 2])
@pytest.mark.parametrize("frame_id", ["", "a", "abc", "camera_0"])
@pytest.mark.parametrize("n", [0, 1, 2, 3, 9])
def test_event_array_codec_matches_rosbags(ros, frame_id, n):
    """Our packed / CDR layout (alignment depends on the frame_id length) is byte-identical to rosbags'."""
    store = rm.typestore(ros)
    Ev, Arr = store.types["dvs_msgs/msg/Event"], store.types["dvs_msgs/msg/EventArray"]
    T, H = store.types["builtin_interfaces/msg/Time"], store.types["std_msgs/msg/Header"]
    rng = np.random.default_rng(n)
    x, y = rng.integers(0, 640, n), rng.integers(0, 480, n)
    t = T0 + np.sort(rng.integers(0, 10**9, n))
    p = rng.choice([-1, 1], n)
    evs = [Ev(x=int(a), y=int(b), ts=T(sec=int(c // 10**9), nanosec=int(c % 10**9)), polarity=bool(d > 0))
           for a, b, c, d in zip(x, y, t, p)]
    hdr = H(stamp=T(sec=12, nanosec=34), frame_id=frame_id, **({"seq": 0} if ros == 1 else {}))
    msg = Arr(header=hdr, height=480, width=640, events=evs)
    ref = bytes(store.serialize_ros1(msg, "dvs_msgs/msg/EventArray") if ros == 1
                else store.serialize_cdr(msg, "dvs_msgs/msg/EventArray"))
    assert rm.encode_event_array(x, y, t, p, stamp=12_000_000_034, width=640, height=480, frame_id=frame_id,
                                 cdr=ros == 2) == ref
    head, X, Y, Tt, P = rm.decode_event_array(ref, ros == 2)
    assert (head.stamp, head.width, head.height, head.frame_id) == (12_000_000_034, 640, 480, frame_id)
    np.testing.assert_array_equal(X, x)
    np.testing.assert_array_equal(Y, y)
    np.testing.assert_array_equal(Tt, t)
    np.testing.assert_array_equal(P, p)


def test_cdr_big_endian_event_array():
    x, y, t, p = np.array([1, 300]), np.array([2, 400]), np.array([T0, T0 + 5]), np.array([1, -1])
    le = rm.encode_event_array(x, y, t, p, stamp=T0, width=640, height=480, cdr=True)
    # build the big-endian twin by hand: same layout, every primitive byte-swapped
    import struct
    be = bytearray(b"\x00\x00\x00\x00")
    be += struct.pack(">iI", T0 // 10**9, T0 % 10**9) + struct.pack(">I", 1) + b"\x00" + b"\x00" * 3
    be += struct.pack(">III", 480, 640, 2)
    for i in range(2):
        be += b"\x00" * ((-(len(be) - 4)) % 2)  # x aligned to 2
        be += struct.pack(">HH", int(x[i]), int(y[i]))
        be += b"\x00" * ((-(len(be) - 4)) % 4)
        be += struct.pack(">iIB", int(t[i] // 10**9), int(t[i] % 10**9), int(p[i] > 0))
    assert len(be) == len(le)
    head, X, Y, Tt, P = rm.decode_event_array(bytes(be), True)
    np.testing.assert_array_equal(Tt, t)
    np.testing.assert_array_equal(X, x)
    np.testing.assert_array_equal(P, p)


def test_mono_bit_layout():
    """mono: bit 63 polarity, 48-62 y, 32-47 x, 0-31 dt."""
    word = (1 << 63) | (479 << 48) | (639 << 32) | 123456
    payload = np.array([word, (5 << 48) | (7 << 32) | 9], "<u8").view(np.uint8)
    x, y, t, p = rm.decode_mono(payload, T0)
    np.testing.assert_array_equal(x, [639, 7])
    np.testing.assert_array_equal(y, [479, 5])
    np.testing.assert_array_equal(t, [T0 + 123456, T0 + 9])
    np.testing.assert_array_equal(p, [1, -1])


def test_evt3_words_and_vectors():
    """Hand-written EVT 3.0 words: TIME_HIGH, TIME_LOW, ADDR_Y, single and vector events."""
    W = lambda code, v: (code << 12) | v  # noqa: E731
    words = [W(0x2, 5),                        # CD before any time: skipped
             W(0x8, 5), W(0x6, 7), W(0x0, 100),
             W(0x2, (1 << 11) | 50),           # x=50 y=100 on
             W(0x3, 200),                      # vector base x=200, off
             W(0x4, 0b100000000101),           # 12-bit vector: 200, 202, 211
             W(0x5, 0b11),                     # 8-bit vector: 212, 213
             W(0x6, 8), W(0x2, 1)]             # x=1 at low=8
    x, y, t, p, st = rm.decode_evt3(np.array(words, "<u2").view(np.uint8))
    t_us = (5 << 12) | 7
    np.testing.assert_array_equal(x, [50, 200, 202, 211, 212, 213, 1])
    np.testing.assert_array_equal(y, [100] * 7)
    np.testing.assert_array_equal(t, [t_us * 1000] * 6 + [(t_us + 1) * 1000])
    np.testing.assert_array_equal(p, [1, -1, -1, -1, -1, -1, -1])
    assert st.valid and st.y == 100 and st.base_x == 220


def test_evt3_wraparound_and_packet_state():
    rng = np.random.default_rng(3)
    n = 3000
    t = (np.sort(rng.integers(0, 40_000_000, n)) + 10**6) * 1000  # 41 s in us: two 2^24 us wraps
    x, y, p = rng.integers(0, 1280, n), rng.integers(0, 720, n), rng.choice([-1, 1], n)
    w16 = rm.encode_evt3(x, y, t, p).view("<u2")
    cuts = np.sort(rng.choice(np.arange(1, w16.size), 25, replace=False))
    st, got = None, []
    for part in np.split(w16, cuts):  # packets cut anywhere, even between TIME_HIGH and TIME_LOW
        X, Y, Tt, P, st = rm.decode_evt3(part.copy().view(np.uint8), st)
        got.append((X, Y, Tt, P))
    np.testing.assert_array_equal(np.concatenate([g[2] for g in got]), t)
    np.testing.assert_array_equal(np.concatenate([g[0] for g in got]), x)
    np.testing.assert_array_equal(np.concatenate([g[3] for g in got]), p)


# ---- events through bags ----------------------------------------------------------------------
@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("etype", EVENT_TYPES)
def test_events_round_trip(tmp_path, rec, fmt, etype):
    path = write(fmt, bag_path(tmp_path, fmt), rec, events_type=etype, event_packet_ns=7_000_000)
    assert detect_format(path) == ("rosbag1" if fmt == "ros1" else "rosbag2")
    b = open_recording(path)
    assert isinstance(b, BagRecording)
    assert b.event_count == len(rec.all_events)
    assert_events_equal(b.events(), rec.all_events)
    assert b.camera == CAMERA
    roles = {t["role"]: t for t in b.report.topics}
    assert roles["events"]["name"] == "/dvs/events" and roles["events"]["type"] == etype
    assert roles["camera_info"]["name"] == "/dvs/camera_info"
    assert roles["events"]["count"] == len(list(rec.iter_events(7_000_000)))
    assert b.report.warnings == [] and b.report.dropped == {}


@pytest.mark.parametrize("fmt", ["ros1", "sqlite3"])
def test_event_packet_evt3_round_trip(tmp_path, fmt):
    rec = make_recording(us_aligned=True, seed=5)
    path = write(fmt, bag_path(tmp_path, fmt), rec, events_type="event_camera_msgs/msg/EventPacket",
                 event_encoding="evt3", event_packet_ns=20_000_000)
    b = BagRecording(path)
    assert_events_equal(b.events(), rec.all_events)
    t0, t1 = T0 + 111_000_000, T0 + 333_000_000
    assert_events_equal(b.events(t0, t1), rec.all_events.time_slice(t0, t1))


@pytest.mark.parametrize("fmt", FORMATS)
def test_streaming_windows_are_exact(tmp_path, rec, fmt):
    path = write(fmt, bag_path(tmp_path, fmt), rec, event_packet_ns=5_000_000)
    b = BagRecording(path)
    truth = rec.all_events
    decoded = []
    orig = b._st.iter_raw

    def counting(cid, k0=0, k1=None, what=""):
        for item in orig(cid, k0, k1, what):
            decoded.append(item[0])
            yield item

    b._st.iter_raw = counting
    t0, t1 = T0 + 123_456_789, T0 + 131_000_001
    assert_events_equal(b.events(t0, t1), truth.time_slice(t0, t1))
    # only the messages whose event times meet the 7.5 ms window are read (packets are 5 ms)
    assert 1 <= len(decoded) <= 3 and len(set(decoded)) == len(decoded)
    for a, c in [(None, T0 + 1), (T0 + 599_999_000, None), (T0 - 10, T0 + 10), (T0 + 10**10, T0 + 2 * 10**10)]:
        assert_events_equal(b.events(a, c), truth.time_slice(a, c))
    chunks = list(b.iter_events(50_000_000))
    assert_events_equal(type(truth).concatenate(chunks), truth)
    assert max(len(c) for c in chunks) < len(truth) / 5
    starts, counts = b.event_counts(10_000_000)
    ref_starts, ref_counts = rec.event_counts(10_000_000)
    np.testing.assert_array_equal(starts, ref_starts)
    np.testing.assert_array_equal(counts, ref_counts)
    # index primitives agree with the ground truth order
    for t in (T0, T0 + 77_777_777, T0 + 10**12):
        assert b._event_index(t) == int(np.searchsorted(truth.t, t))
    assert_events_equal(b._read_events(1000, 9000), truth[1000:9000])
    assert b.time_range() == rec.time_range()


# ---- LiDAR layouts ---------------------------------------------------------------------------
def expected_times(layout, rec):
    pts, tab = rec.all_points, rec.scan_table
    stamp = np.repeat(tab.stamp, tab.stop - tab.start)
    if layout == "livox_pointcloud2":  # float64 absolute ns
        return np.rint(pts.t.astype(np.float64)).astype(np.int64)
    if layout == "velodyne":  # float32 seconds after the stamp
        rel = ((pts.t - stamp) / 1e9).astype(np.float32).astype(np.float64)
        return stamp + np.rint(rel * 1e9).astype(np.int64)
    if layout == "livox_v1_pointcloud2":
        return stamp
    return pts.t


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("layout", LAYOUTS)
def test_lidar_round_trip(tmp_path, rec, fmt, layout):
    path = write(fmt, bag_path(tmp_path, fmt), rec, lidar_layout=layout)
    b = BagRecording(path)
    truth = rec.all_points
    got = b.points()
    assert len(got) == len(truth) and b.scan_count == rec.scan_count
    np.testing.assert_array_equal(got.xyz, truth.xyz)
    np.testing.assert_array_equal(got.reflectivity, truth.reflectivity)
    np.testing.assert_array_equal(got.t, expected_times(layout, rec))
    np.testing.assert_array_equal(got.scan, truth.scan)
    np.testing.assert_array_equal(b.scan_table.stamp, rec.scan_table.stamp)
    assert got.xyz.dtype == np.float32 and got.reflectivity.dtype == np.float32 and got.t.dtype == np.int64
    kind = "spinning" if layout in ("ouster", "velodyne") else "solid_state"
    assert b.lidar.kind == kind
    assert b.lidar.deskewable == (layout != "livox_v1_pointcloud2")
    cannot = [w for w in b.report.warnings if "cannot be deskewed" in w]
    assert bool(cannot) == (layout == "livox_v1_pointcloud2")
    # a window of points by their own time, and whole scans
    t0, t1 = T0 + 150_000_000, T0 + 260_000_000
    exp_t = expected_times(layout, rec)
    m = (exp_t >= t0) & (exp_t < t1)
    win = b.points(t0, t1)
    np.testing.assert_array_equal(win.xyz, truth.xyz[m])
    scans = list(b.iter_scans(t0, t1))
    assert [int(s.scan[0]) for s in scans] == sorted(set(truth.scan[m].tolist()))


def test_ouster_reflectivity_clipped_and_velodyne_time_units(tmp_path):
    rec = make_recording(refl_max=400, seed=2)
    b = BagRecording(write_ros1_bag(tmp_path / "o.bag", rec, lidar_layout="ouster"))
    np.testing.assert_array_equal(b.points().reflectivity, np.minimum(rec.all_points.reflectivity, 255))
    assert rec.all_points.reflectivity.max() > 255


def test_pointcloud2_timestamp_seconds_and_ns(tmp_path):
    """Float 'timestamp' is seconds or ns, whichever matches the header stamp."""
    n = 4
    t_ns = T0 + np.array([0, 1_000, 50_000_000, 99_999_000])
    fields = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("timestamp", 12, 8)]
    dt = np.dtype({"names": ["x", "y", "z", "timestamp"], "formats": ["<f4", "<f4", "<f4", "<f8"],
                   "offsets": [0, 4, 8, 12], "itemsize": 20})
    a_s, a_ns = np.zeros(n, dt), np.zeros(n, dt)
    for a in (a_s, a_ns):
        a["x"], a["y"], a["z"] = 1.0, 2.0, 3.0
    a_s["timestamp"] = t_ns / 1e9
    a_ns["timestamp"] = t_ns.astype(np.float64)
    path = tmp_path / "ts.bag"
    with raw_bag(path, "ros1") as w:
        c = w.conn("/hesai", "sensor_msgs/msg/PointCloud2")
        w.write(c, T0, w.cloud(T0, fields, 20, a_s.view(np.uint8), n))
        w.write(c, T0 + 1, w.cloud(T0, fields, 20, a_ns.view(np.uint8), n))
    b = BagRecording(path)
    pts = b.points()
    exp_s = np.rint((t_ns / 1e9) * 1e9).astype(np.int64)
    np.testing.assert_array_equal(pts.t[:n], exp_s)
    assert np.abs(pts.t[:n] - t_ns).max() < 1_000  # float64 seconds near 1.7e9 resolve ~0.24 us
    np.testing.assert_array_equal(pts.t[n:], np.rint(t_ns.astype(np.float64)).astype(np.int64))  # ns as float64
    assert b.lidar.kind == "unknown" and b.lidar.deskewable


# ---- bad input ---------------------------------------------------------------------------------
def test_named_topic_absent_lists_topics(tmp_path, rec):
    path = write_ros1_bag(tmp_path / "a.bag", rec)
    with pytest.raises(ReaderError) as e:
        BagRecording(path, events_topic="/davis/left/events")
    msg = str(e.value)
    assert "/davis/left/events" in msg and "/dvs/events" in msg and "/livox/lidar" in msg and "a.bag" in msg


def test_named_topic_of_unknown_type(tmp_path, rec):
    path = write_ros2_bag(tmp_path / "b", rec, storage="mcap")
    with pytest.raises(ReaderError) as e:
        BagRecording(path, lidar_topic="/dvs/camera_info")
    assert "sensor_msgs/msg/CameraInfo" in str(e.value) and "/dvs/camera_info" in str(e.value)


def test_truncated_ros1_bag(tmp_path, rec):
    path = write_ros1_bag(tmp_path / "t.bag", rec)
    data = path.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[:len(data) // 2])
    with pytest.raises(ReaderError) as e:
        BagRecording(cut)
    assert "cut.bag" in str(e.value)


@pytest.mark.parametrize("fmt", ["sqlite3", "mcap"])
def test_truncated_ros2_bag(tmp_path, rec, fmt):
    path = write_ros2_bag(tmp_path / "t2", rec, storage=fmt)
    f = next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
    data = f.read_bytes()
    f.write_bytes(data[:len(data) // 3])
    with pytest.raises(ReaderError) as e:
        BagRecording(path)
    assert "t2" in str(e.value)


@pytest.mark.parametrize("fmt", FORMATS)
def test_truncated_event_message(tmp_path, fmt):
    path = bag_path(tmp_path, fmt)
    with raw_bag(path, fmt) as w:
        c = w.conn("/dvs/events", "dvs_msgs/msg/EventArray")
        raw = w.events([1, 2, 3], [4, 5, 6], [T0, T0 + 1, T0 + 2], [1, 1, -1], T0)
        w.write(c, T0, raw[:-7])
    with pytest.raises(ReaderError) as e:
        BagRecording(path)
    s = str(e.value)
    assert "/dvs/events" in s and "'events'" in s and "3 events" in s


def test_pointcloud2_without_z(tmp_path):
    path = tmp_path / "noz.bag"
    with raw_bag(path, "ros1") as w:
        c = w.conn("/points", "sensor_msgs/msg/PointCloud2")
        w.write(c, T0, w.cloud(T0, [("x", 0, 7), ("y", 4, 7), ("intensity", 8, 7)], 12, np.zeros(24, np.uint8), 2))
    with pytest.raises(ReaderError) as e:
        BagRecording(path)
    s = str(e.value)
    assert "/points" in s and "lacks field(s) z" in s and "intensity" in s


@pytest.mark.parametrize("layout", ["livox_custom", "ouster"])
def test_nan_and_zero_points_dropped_and_counted(tmp_path, layout):
    rec = make_recording(seed=4)
    xyz = rec.all_points.xyz
    xyz[3] = np.nan
    xyz[10, 1] = np.inf
    xyz[20] = 0.0
    b = BagRecording(write_ros1_bag(tmp_path / "nan.bag", rec, lidar_layout=layout))
    keep = np.ones(len(xyz), bool)
    keep[[3, 10, 20]] = False
    got = b.points()
    np.testing.assert_array_equal(got.xyz, xyz[keep])
    np.testing.assert_array_equal(got.t, rec.all_points.t[keep])
    assert b.report.dropped == {"nan_points": 2, "zero_points": 1}
    assert b.point_count == keep.sum()


def test_events_outside_sensor_dropped_and_counted(tmp_path):
    rec = make_recording(seed=6)
    ev = rec.all_events
    ev.x[[5, 50, 500]] = [640, 700, 65535]
    ev.y[[7]] = 480
    b = BagRecording(write_ros2_bag(tmp_path / "oob", rec))
    keep = (ev.x < 640) & (ev.y < 480)
    assert_events_equal(b.events(), ev[keep])
    assert b.event_count == keep.sum() and b.report.dropped == {"events_outside_sensor": 4}


def test_sensor_size_from_messages_when_no_camera(tmp_path):
    path = tmp_path / "nocam.bag"
    with raw_bag(path, "ros1") as w:
        c = w.conn("/dvs/events", "dvs_msgs/msg/EventArray")
        w.write(c, T0, w.events([1, 345, 346], [0, 259, 10], [T0, T0 + 1, T0 + 2], [1, -1, 1], T0 + 2,
                                width=346, height=260))
    b = BagRecording(path)
    assert b.camera is None and any("no camera intrinsics" in s for s in b.report.warnings)
    np.testing.assert_array_equal(b.events().x, [1, 345])
    assert b.report.dropped == {"events_outside_sensor": 1}


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_backwards_timestamps_counted_warned_and_sorted(tmp_path, fmt):
    path = bag_path(tmp_path, fmt)
    m1 = ([1, 2, 3, 4], [1, 1, 1, 1], [T0 + 10, T0 + 30, T0 + 20, T0 + 40], [1, 1, -1, -1])  # one step back
    m2 = ([5, 6], [2, 2], [T0 + 35, T0 + 50], [1, -1])  # starts before m1's last event
    m3 = ([7], [3], [T0 + 1000], [1])
    with raw_bag(path, fmt) as w:
        c = w.conn("/dvs/events", "dvs_msgs/msg/EventArray")
        for i, m in enumerate((m1, m2, m3)):
            w.write(c, T0 + 100 * (i + 1), w.events(*m, stamp=max(m[2])))
    b = BagRecording(path)
    assert b.backwards_events == 2
    assert any("go backwards 2 times" in s and "largest step 10 ns" in s for s in b.report.warnings)
    t_all = np.concatenate([m1[2], m2[2], m3[2]])
    x_all = np.concatenate([m1[0], m2[0], m3[0]])
    order = np.argsort(t_all, kind="stable")
    ev = b.events()
    np.testing.assert_array_equal(ev.t, t_all[order])
    np.testing.assert_array_equal(ev.x, x_all[order])
    np.testing.assert_array_equal(b.events(T0 + 25, T0 + 45).t, [T0 + 30, T0 + 35, T0 + 40])
    assert b._event_index(T0 + 36) == 4  # 10, 20, 30, 35 come before
    np.testing.assert_array_equal(b._read_events(2, 6).t, t_all[order][2:6])


def test_camera_info_models(tmp_path):
    path = tmp_path / "ci.bag"
    with raw_bag(path, "ros1") as w:
        c = w.conn("/cam/camera_info", "sensor_msgs/msg/CameraInfo")
        w.write(c, T0, w.camera_info(T0, "equidistant", [0.1, -0.02, 0.003, -0.0004]))
    cam = BagRecording(path).camera
    assert (cam.distortion, cam.coeffs, cam.fx, cam.cx, cam.cy) == ("equidistant", (0.1, -0.02, 0.003, -0.0004),
                                                                    500.0, 320.0, 240.0)
    path2 = tmp_path / "rp.bag"
    with raw_bag(path2, "ros1") as w:
        c = w.conn("/cam/camera_info", "sensor_msgs/msg/CameraInfo")
        w.write(c, T0, w.camera_info(T0, "rational_polynomial", [0.1, 0.01, 0, 0, 0, 0.2, 0.01, 0]))
    with pytest.raises(ReaderError) as e:
        BagRecording(path2)
    assert "rational_polynomial" in str(e.value) and "/cam/camera_info" in str(e.value)
    # the camera argument overrides (and so avoids) the unsupported CameraInfo
    assert BagRecording(path2, camera=CAMERA).camera == CAMERA


def test_topic_autodetect_picks_largest_and_warns(tmp_path):
    path = tmp_path / "two.bag"
    with raw_bag(path, "ros1") as w:
        small = w.conn("/left/events", "dvs_msgs/msg/EventArray")
        big = w.conn("/right/events", "prophesee_event_msgs/msg/EventArray")
        w.write(small, T0, w.events([1], [1], [T0], [1], T0))
        for i in range(3):
            w.write(big, T0 + i, w.events([2], [2], [T0 + i], [1], T0 + i))
    b = BagRecording(path)
    assert b.event_count == 3
    assert any("several events topics" in s and "/right/events" in s for s in b.report.warnings)
    b2 = BagRecording(path, events_topic="/left/events")
    assert b2.event_count == 1


def test_writer_refuses_bad_arguments(tmp_path, rec):
    with pytest.raises(RecordingError):
        write_ros1_bag(tmp_path / "x.bag", rec, lidar_layout="hesai_xt32")
    with pytest.raises(RecordingError):
        write_ros2_bag(tmp_path / "y", rec, events_type="foo_msgs/msg/Events")
    write_ros1_bag(tmp_path / "z.bag", rec)
    with pytest.raises(RecordingError, match="exists"):
        write_ros1_bag(tmp_path / "z.bag", rec, overwrite=False)
    small = make_recording(n_events=10, seed=1)
    write_ros1_bag(tmp_path / "z.bag", small)  # replaced by default, like the native writer
    assert BagRecording(tmp_path / "z.bag").event_count == 10
    write_ros2_bag(tmp_path / "r2", rec)
    with pytest.raises(RecordingError, match="exists"):
        write_ros2_bag(tmp_path / "r2", small)
    write_ros2_bag(tmp_path / "r2", small, overwrite=True)
    assert BagRecording(tmp_path / "r2").event_count == 10
    (tmp_path / "notabag").mkdir()
    (tmp_path / "notabag" / "thesis.tex").write_text("precious")
    with pytest.raises(RecordingError, match="not a ROS 2 bag"):
        write_ros2_bag(tmp_path / "notabag", small, overwrite=True)
    assert (tmp_path / "notabag" / "thesis.tex").read_text() == "precious"


# ---- CLI ---------------------------------------------------------------------------------------
def test_cli_inspect_and_convert(tmp_path, rec, capsys):
    path = write_ros1_bag(tmp_path / "c.bag", rec, lidar_layout="livox_custom")
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert "/dvs/events" in out and "/livox/lidar" in out and f"events: {len(rec.all_events)}" in out
    assert main(["inspect", str(path), "--events-topic", "/nope"]) == 2
    err = capsys.readouterr().err
    assert "error" in err and "/nope" in err and "/dvs/events" in err and len(err.strip().splitlines()) == 1
    out_h5 = tmp_path / "c.h5"
    assert main(["convert", str(path), str(out_h5)]) == 0
    nat = NativeRecording(out_h5)
    assert_events_equal(nat.events(), rec.all_events)
    np.testing.assert_array_equal(nat.points().xyz, rec.all_points.xyz)
    np.testing.assert_array_equal(nat.points().t, rec.all_points.t)
    assert nat.camera == CAMERA and nat.lidar.kind == "solid_state"
    nat.close()
    assert main(["convert", str(path), str(tmp_path / "c.txt")]) == 2
    bad = tmp_path / "bad.bag"
    bad.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 100)
    assert main(["inspect", str(bad)]) == 2
    assert "bad.bag" in capsys.readouterr().err


# ---- containers --------------------------------------------------------------------------------
@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_storage_file_and_directory_without_metadata(tmp_path, rec, storage):
    path = write_ros2_bag(tmp_path / "r2", rec, storage=storage)
    f = next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
    assert_events_equal(open_recording(f).events(), rec.all_events)
    (path / "metadata.yaml").unlink()
    b = open_recording(path)
    assert_events_equal(b.events(), rec.all_events)
    assert b.scan_count == rec.scan_count


@pytest.mark.parametrize("compression", ["lz4", "bz2"])
def test_ros1_compressed_chunks(tmp_path, rec, compression):
    b = BagRecording(write_ros1_bag(tmp_path / "z.bag", rec, compression=compression, lidar_layout="livox_custom"))
    assert_events_equal(b.events(), rec.all_events)
    t0, t1 = T0 + 200_000_000, T0 + 210_000_000
    assert_events_equal(b.events(t0, t1), rec.all_events.time_slice(t0, t1))
    np.testing.assert_array_equal(b.points().t, rec.all_points.t)


def test_ros1_topic_with_several_connections(tmp_path):
    """Two publishers on one topic: the messages of both connections are merged in time order."""
    path = tmp_path / "multi.bag"
    with raw_bag(path, "ros1") as w:
        a = w.w.add_connection("/dvs/events", "dvs_msgs/msg/EventArray", typestore=w.store, callerid="/a")
        c = w.w.add_connection("/dvs/events", "dvs_msgs/msg/EventArray", typestore=w.store, callerid="/b")
        w.write(a, T0 + 10, w.events([1], [1], [T0 + 10], [1], T0 + 10))
        w.write(c, T0 + 20, w.events([2], [2], [T0 + 20], [1], T0 + 20))
        w.write(a, T0 + 30, w.events([3], [3], [T0 + 30], [-1], T0 + 30))
    b = BagRecording(path)
    assert b.event_count == 3 and b.report.topics[0]["count"] == 3
    np.testing.assert_array_equal(b.events().x, [1, 2, 3])
    np.testing.assert_array_equal(b.events(T0 + 15, T0 + 31).t, [T0 + 20, T0 + 30])


@pytest.mark.parametrize("big_endian", [False, True])
def test_organized_cloud_with_row_padding(tmp_path, big_endian):
    """An Ouster-like organised cloud: 2 rows x 3 points, 8 padding bytes after each row, ring field."""
    e = ">" if big_endian else "<"
    dt = np.dtype({"names": ["x", "y", "z", "t", "ring"], "formats": [e + "f4"] * 3 + [e + "u4", e + "u2"],
                   "offsets": [0, 4, 8, 12, 16], "itemsize": 20})
    pts = np.zeros((2, 3), dt)
    pts["x"] = np.arange(6).reshape(2, 3) + 1.5
    pts["y"], pts["z"] = -2.0, 0.25
    pts["t"] = np.arange(6).reshape(2, 3) * 1000
    pts["ring"] = [[0, 0, 0], [1, 1, 1]]
    rows = np.zeros((2, 68), np.uint8)
    rows[:, :60] = pts.view(np.uint8).reshape(2, 60)
    path = tmp_path / "org.bag"
    with raw_bag(path, "ros1") as w:
        c = w.conn("/os_cloud_node/points", "sensor_msgs/msg/PointCloud2")
        w.write(c, T0, w.cloud(T0, [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("t", 12, 6), ("ring", 16, 4)], 20,
                               rows, 3, height=2, row_step=68, big_endian=big_endian))
    b = BagRecording(path)
    got = b.points()
    np.testing.assert_array_equal(got.xyz[:, 0], np.arange(6) + 1.5)
    np.testing.assert_array_equal(got.t, T0 + np.arange(6) * 1000)
    assert b.lidar.kind == "spinning" and b.lidar.deskewable
    np.testing.assert_array_equal(got.reflectivity, np.zeros(6, np.float32))
    assert any("no 'reflectivity' or 'intensity' field" in s for s in b.report.warnings)


@pytest.mark.parametrize("fmt", ["ros1", "sqlite3"])
def test_bag_without_event_or_lidar_topics(tmp_path, fmt):
    path = bag_path(tmp_path, fmt)
    with raw_bag(path, fmt) as w:
        c = w.conn("/cam/camera_info", "sensor_msgs/msg/CameraInfo")
        w.write(c, T0, w.camera_info(T0, "plumb_bob", [0.1, 0, 0, 0, 0]))
    b = BagRecording(path)
    assert b.event_count == 0 and b.scan_count == 0 and b.camera.coeffs == (0.1, 0.0, 0.0, 0.0, 0.0)
    assert any("no event topic" in s for s in b.report.warnings)
    assert any("no LiDAR topic" in s for s in b.report.warnings)
    assert len(b.events()) == 0 and len(b.points()) == 0
    with pytest.raises(RecordingError, match="no events and no LiDAR points"):
        b.time_range()


def test_scan_stamps_going_backwards_are_counted(tmp_path):
    rec = make_recording(seed=8)
    path = tmp_path / "sb.bag"
    order = [0, 2, 1, 3, 5, 4]
    with raw_bag(path, "ros1") as w:
        c = w.conn("/livox/lidar", "livox_ros_driver2/msg/CustomMsg")
        tab = rec.scan_table
        for j, i in enumerate(order):  # received in this order
            s = rec.all_points[int(tab.start[i]):int(tab.stop[i])]
            raw = rm.encode_livox_custom(s.xyz, s.reflectivity, s.t, stamp=int(tab.stamp[i]),
                                         timebase=int(s.t.min()), cdr=False)
            w.write(c, T0 + 10 * j, raw)
    b = BagRecording(path)
    assert b.backwards_scans == 2 and any("scan stamps go backwards 2 times" in s for s in b.report.warnings)
    np.testing.assert_array_equal(b.scan_table.stamp, rec.scan_table.stamp[order])
    t0, t1 = T0 + 150_000_000, T0 + 250_000_000
    m = rec.all_points.time_mask(t0, t1)
    np.testing.assert_array_equal(np.sort(b.points(t0, t1).t), np.sort(rec.all_points.t[m]))


def test_ros1_file_order_differs_from_receive_order(tmp_path):
    """ROS 1 files may store messages out of receive-time order: the reader follows receive time."""
    rec = make_recording(seed=9, n_events=3000)
    path = tmp_path / "fo.bag"
    ev, tab = rec.all_events, rec.scan_table
    packets = [ev[i:i + 500] for i in range(0, len(ev), 500)]
    with raw_bag(path, "ros1") as w:
        ce = w.conn("/dvs/events", "dvs_msgs/msg/EventArray")
        cl = w.conn("/livox/lidar", "livox_ros_driver2/msg/CustomMsg")
        for j in [3, 0, 5, 1, 4, 2]:  # written shuffled, receive times in order
            pk = packets[j]
            w.write(ce, int(pk.t[-1]), w.events(pk.x, pk.y, pk.t, pk.p, int(pk.t[-1])))
            s = rec.all_points[int(tab.start[j]):int(tab.stop[j])]
            w.write(cl, int(s.t.max()), rm.encode_livox_custom(s.xyz, s.reflectivity, s.t, stamp=int(tab.stamp[j]),
                                                               timebase=int(s.t.min()), cdr=False))
    b = BagRecording(path)
    assert b.backwards_events == 0 and b.backwards_scans == 0 and b.report.warnings[1:] == []
    assert_events_equal(b.events(), ev)
    t0, t1 = int(ev.t[700]), int(ev.t[2600])
    assert_events_equal(b.events(t0, t1), ev.time_slice(t0, t1))
    np.testing.assert_array_equal(b.scan_table.stamp, tab.stamp)
    np.testing.assert_array_equal(b.points().t, rec.all_points.t)
    np.testing.assert_array_equal(b.points(t0, t1).xyz, rec.all_points.xyz[rec.all_points.time_mask(t0, t1)])
