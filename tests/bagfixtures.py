"""Helpers the bag tests use: small ground-truth recordings and hand-made bags.

Ground truth is always the arrays built here; the bags are written either with
:mod:`evlcal.service.io.rosbag_writer` or, for malformed inputs the writer
refuses to produce, message by message with rosbags writers and our codecs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evlcal.service.camera import CameraModel
from evlcal.service.io import rosmsgs as rm
from evlcal.service.recording import EventArray, LidarPoints, MemoryRecording

__all__ = ["T0", "CAMERA", "make_recording", "bag_path", "raw_bag"]

T0 = 1_700_000_000_123_456_789  # an absolute epoch time in ns, not a round number
CAMERA = CameraModel(640, 480, 510.5, 509.25, 321.5, 238.75, "plumb_bob", (-0.12, 0.03, 0.0005, -0.0008, 0.0))


def make_recording(n_events: int = 20_000, n_scans: int = 6, points_per_scan: int = 500, *, seed: int = 0,
                   camera: CameraModel | None = CAMERA, us_aligned: bool = False, duration_ns: int = 600_000_000,
                   scan_ns: int = 100_000_000, refl_max: int = 255) -> MemoryRecording:
    """Events uniform over ``duration_ns`` from T0, scans every ``scan_ns`` (stamp = scan start).

    Reflectivity values are integers so every layout stores them exactly.
    """
    rng = np.random.default_rng(seed)
    w, h = (camera.width, camera.height) if camera else (640, 480)
    t = T0 + np.sort(rng.integers(0, duration_ns, n_events))
    if us_aligned:
        t = t // 1000 * 1000
    ev = EventArray(rng.integers(0, w, n_events), rng.integers(0, h, n_events), t,
                    rng.choice(np.array([-1, 1], np.int8), n_events))
    scans, stamps = [], []
    for s in range(n_scans):
        stamp = T0 + s * scan_ns
        # a spinning-like pattern: 16 rings of elevation, random azimuth and range
        ring = rng.integers(0, 16, points_per_scan)
        elev = np.radians(-15 + 2.0 * ring)
        az = rng.uniform(-np.pi, np.pi, points_per_scan)
        r = rng.uniform(1.0, 30.0, points_per_scan)
        xyz = np.stack([r * np.cos(elev) * np.cos(az), r * np.cos(elev) * np.sin(az), r * np.sin(elev)], 1)
        pt_t = stamp + np.sort(rng.integers(0, scan_ns, points_per_scan))
        scans.append(LidarPoints(xyz.astype(np.float32), rng.integers(0, refl_max + 1, points_per_scan), pt_t, s))
        stamps.append(stamp)
    return MemoryRecording(ev, LidarPoints.concatenate(scans), camera=camera, scan_stamps=np.array(stamps))


def bag_path(tmp: Path, fmt: str, name: str = "rec") -> Path:
    return tmp / (f"{name}.bag" if fmt == "ros1" else f"{name}_{fmt}")


class raw_bag:
    """Write messages by hand: ``with raw_bag(path, fmt) as b: c = b.conn(topic, type); b.write(c, t, raw)``."""

    def __init__(self, path: Path, fmt: str):
        self.fmt = fmt
        self.cdr = fmt != "ros1"
        self.store = rm.typestore(1 if fmt == "ros1" else 2)
        if fmt == "ros1":
            from rosbags.rosbag1 import Writer

            self.w = Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            self.w = Writer(path, version=9,
                            storage_plugin=StoragePlugin.SQLITE3 if fmt == "sqlite3" else StoragePlugin.MCAP)

    def __enter__(self):
        self.w.open()
        return self

    def __exit__(self, *exc):
        self.w.close()

    def conn(self, topic: str, msgtype: str):
        return self.w.add_connection(topic, msgtype, typestore=self.store)

    def write(self, conn, t: int, raw: bytes) -> None:
        self.w.write(conn, int(t), raw)

    def serialize(self, msg, typename: str) -> bytes:
        if self.cdr:
            return bytes(self.store.serialize_cdr(msg, typename))
        return bytes(self.store.serialize_ros1(msg, typename))

    def header(self, stamp: int, frame_id: str = "f"):
        T = self.store.types["builtin_interfaces/msg/Time"]
        H = self.store.types["std_msgs/msg/Header"]
        sec, nsec = divmod(int(stamp), 1_000_000_000)
        kw = {"seq": 0} if self.fmt == "ros1" else {}
        return H(stamp=T(sec=sec, nanosec=nsec), frame_id=frame_id, **kw)

    def events(self, x, y, t, p, stamp: int, width: int = 640, height: int = 480) -> bytes:
        return rm.encode_event_array(x, y, t, p, stamp=stamp, width=width, height=height, cdr=self.cdr)

    def cloud(self, stamp: int, fields: list[tuple[str, int, int]], step: int, data: np.ndarray, n: int, *,
              height: int = 1, row_step: int | None = None, big_endian: bool = False) -> bytes:
        """A PointCloud2 of ``height`` rows of ``n`` points (``row_step`` bytes per row, default packed)."""
        PF = self.store.types["sensor_msgs/msg/PointField"]
        PC = self.store.types["sensor_msgs/msg/PointCloud2"]
        msg = PC(header=self.header(stamp), height=height, width=n,
                 fields=[PF(name=a, offset=o, datatype=d, count=1) for a, o, d in fields], is_bigendian=big_endian,
                 point_step=step, row_step=step * n if row_step is None else row_step,
                 data=np.asarray(data, np.uint8).reshape(-1), is_dense=True)
        return self.serialize(msg, "sensor_msgs/msg/PointCloud2")

    def camera_info(self, stamp: int, model: str, D, width: int = 640, height: int = 480) -> bytes:
        CI = self.store.types["sensor_msgs/msg/CameraInfo"]
        ROI = self.store.types["sensor_msgs/msg/RegionOfInterest"]
        names = ("D", "K", "R", "P") if self.fmt == "ros1" else ("d", "k", "r", "p")
        vals = (np.asarray(D, np.float64), np.array([500, 0, 320, 0, 500, 240, 0, 0, 1], np.float64),
                np.eye(3).reshape(-1), np.zeros(12))
        msg = CI(header=self.header(stamp), height=height, width=width, distortion_model=model, binning_x=0,
                 binning_y=0, roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
                 **dict(zip(names, vals)))
        return self.serialize(msg, "sensor_msgs/msg/CameraInfo")
