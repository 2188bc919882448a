"""Write a :class:`~evlcal.service.recording.Recording` as a ROS 1 bag or a ROS 2 bag (sqlite3 / mcap).

Used by the tests and by ``evlcal simulate --out x.bag``.  What is written:

* events: one message per ``event_packet_ns`` window of the recording
  (:meth:`Recording.iter_events`), of type ``events_type``:
  an ``EventArray`` (``dvs_msgs``, ``dv_ros_msgs``, ``prophesee_event_msgs``)
  stamped with its last event's time (as rpg_dvs_ros does), or an
  ``event_camera_msgs/EventPacket`` in the ``mono`` encoding (header stamp =
  ``time_base`` = first event time, ``dt`` in ns) or, with
  ``event_encoding="evt3"``, in EVT 3.0 (times floored to microseconds; header
  stamp = first event time floored to microseconds);
* the camera model, when the recording has one: one ``sensor_msgs/CameraInfo``
  at the start (``none`` is written as ``plumb_bob`` with zero coefficients);
* LiDAR: one message per scan, header stamp = the scan stamp, in
  ``lidar_layout``:

  - ``livox_pointcloud2`` (livox_ros_driver2 PointCloud2: x y z intensity
    float32, tag line uint8, timestamp float64 absolute ns; point_step 26),
  - ``livox_custom`` (``livox_ros_driver2/CustomMsg``) and ``livox_custom_v1``
    (``livox_ros_driver/CustomMsg``): timebase = the scan's first point time,
    offset_time uint32 ns, reflectivity uint8 (rounded, clipped to 0-255),
  - ``ouster``: x y z, intensity float32, ``t`` uint32 ns after the header
    stamp, reflectivity uint16, ring uint16, ambient uint16, range uint32 mm
    (point_step 48),
  - ``velodyne``: x y z, intensity float32, ring uint16, ``time`` float32 s
    after the header stamp (point_step 32),
  - ``livox_v1_pointcloud2``: x y z intensity float32, tag line uint8, no
    per-point time (point_step 18).

  ``ring`` is the rank of the point's elevation (rounded to 0.1 degree) in the scan.

Every message's bag receive time is the time of the last datum it carries
(last event, last point of the scan), so messages are written in the order a
recorder would have received them.
"""

from __future__ import annotations

import heapq
import shutil
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import RecordingError
from ..recording import Recording
from . import rosmsgs as rm

__all__ = ["write_ros1_bag", "write_ros2_bag", "LIDAR_LAYOUTS", "EVENT_ENCODINGS"]

LIDAR_LAYOUTS = ("livox_pointcloud2", "livox_custom", "livox_custom_v1", "ouster", "velodyne", "livox_v1_pointcloud2")
EVENT_ENCODINGS = ("mono", "evt3")

# PointField datatypes
_F4, _F8, _U1, _U2, _U4 = 7, 8, 2, 4, 6
_CLOUD_FIELDS = {
    "livox_pointcloud2": ([("x", 0, _F4), ("y", 4, _F4), ("z", 8, _F4), ("intensity", 12, _F4), ("tag", 16, _U1),
                           ("line", 17, _U1), ("timestamp", 18, _F8)], 26),
    "livox_v1_pointcloud2": ([("x", 0, _F4), ("y", 4, _F4), ("z", 8, _F4), ("intensity", 12, _F4), ("tag", 16, _U1),
                              ("line", 17, _U1)], 18),
    "ouster": ([("x", 0, _F4), ("y", 4, _F4), ("z", 8, _F4), ("intensity", 16, _F4), ("t", 20, _U4),
                ("reflectivity", 24, _U2), ("ring", 26, _U2), ("ambient", 28, _U2), ("range", 32, _U4)], 48),
    "velodyne": ([("x", 0, _F4), ("y", 4, _F4), ("z", 8, _F4), ("intensity", 16, _F4), ("ring", 20, _U2),
                  ("time", 24, _F4)], 32),
}
_NP = {_F4: "<f4", _F8: "<f8", _U1: "u1", _U2: "<u2", _U4: "<u4"}


def _check_args(events_type: str, lidar_layout: str, event_packet_ns: int, event_encoding: str) -> str:
    et = rm.normalize_type(events_type)
    if et not in rm.EVENT_TYPES:
        raise RecordingError(f"events_type {events_type!r} is not one of {', '.join(rm.EVENT_TYPES)}")
    if lidar_layout not in LIDAR_LAYOUTS:
        raise RecordingError(f"lidar_layout {lidar_layout!r} is not one of {', '.join(LIDAR_LAYOUTS)}")
    if event_encoding not in EVENT_ENCODINGS:
        raise RecordingError(f"event_encoding {event_encoding!r} is not one of {', '.join(EVENT_ENCODINGS)}")
    if not 0 < int(event_packet_ns) <= 4_000_000_000:
        raise RecordingError(f"event_packet_ns = {event_packet_ns} must be in (0, 4e9] ns")
    return et


def _rings(xyz: np.ndarray) -> np.ndarray:
    if not len(xyz):
        return np.zeros(0, np.uint16)
    elev = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    _, inv = np.unique(np.round(elev, 1), return_inverse=True)
    return np.minimum(inv, 65535).astype(np.uint16)


def _cloud_bytes(layout: str, pts, stamp: int, scan_no: int) -> tuple[np.ndarray, int, list]:
    fields, step = _CLOUD_FIELDS[layout]
    n = len(pts)
    dt = np.dtype({"names": [f[0] for f in fields], "formats": [_NP[f[2]] for f in fields],
                   "offsets": [f[1] for f in fields], "itemsize": step})
    arr = np.zeros(n, dt)
    xyz = pts.xyz
    arr["x"], arr["y"], arr["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    arr["intensity"] = pts.reflectivity
    rel = pts.t - int(stamp)
    if layout == "livox_pointcloud2":
        arr["timestamp"] = pts.t.astype(np.float64)
    elif layout == "ouster":
        if n and (rel.min() < 0 or rel.max() > 0xFFFFFFFF):
            raise RecordingError(f"ouster layout: scan {scan_no} has point times {rel.min()}..{rel.max()} ns after "
                                 f"its stamp {stamp}; the 't' field (uint32 ns) needs 0..4294967295")
        arr["t"] = rel
        arr["reflectivity"] = np.clip(np.rint(pts.reflectivity), 0, 65535)
        arr["ring"] = _rings(xyz)
        arr["range"] = np.rint(np.nan_to_num(np.linalg.norm(xyz, axis=1), posinf=0.0) * 1000.0)
    elif layout == "velodyne":
        arr["ring"] = _rings(xyz)
        arr["time"] = (rel / 1e9).astype(np.float32)
    return arr.view(np.uint8).reshape(-1), step, fields


class _Builder:
    """Serialises the messages of one recording for ROS 1 (packed) or ROS 2 (CDR)."""

    def __init__(self, ros_version: int, events_type: str, lidar_layout: str, event_encoding: str,
                 sensor: tuple[int, int]):
        self.cdr = ros_version == 2
        self.ros_version = ros_version
        self.store = rm.typestore(ros_version)
        self.events_type = events_type
        self.lidar_layout = lidar_layout
        self.event_encoding = event_encoding
        self.width, self.height = sensor
        self.seq = 0

    def lidar_type(self) -> str:
        if self.lidar_layout == "livox_custom":
            return "livox_ros_driver2/msg/CustomMsg"
        if self.lidar_layout == "livox_custom_v1":
            return "livox_ros_driver/msg/CustomMsg"
        return rm.POINTCLOUD2_TYPE

    def _serialize(self, msg, typename: str) -> bytes:
        if self.cdr:
            return bytes(self.store.serialize_cdr(msg, typename))
        return bytes(self.store.serialize_ros1(msg, typename))

    def _header(self, stamp: int, frame_id: str):
        T = self.store.types["builtin_interfaces/msg/Time"]
        H = self.store.types["std_msgs/msg/Header"]
        sec, nsec = divmod(int(stamp), 1_000_000_000)
        if self.ros_version == 1:
            return H(seq=self.seq, stamp=T(sec=sec, nanosec=nsec), frame_id=frame_id)
        return H(stamp=T(sec=sec, nanosec=nsec), frame_id=frame_id)

    def events(self, ev) -> tuple[int, bytes]:
        self.seq += 1
        if self.events_type in rm.EVENT_ARRAY_TYPES:
            stamp = int(ev.t[-1])
            raw = rm.encode_event_array(ev.x, ev.y, ev.t, ev.p, stamp=stamp, width=self.width, height=self.height,
                                        frame_id="camera", cdr=self.cdr, seq=self.seq)
            return stamp, raw
        if self.event_encoding == "mono":
            t_ref = int(ev.t[0])
            payload = rm.encode_mono(ev.x, ev.y, ev.t, ev.p, t_ref)
        else:
            t_ref = int(ev.t[0]) // 1000 * 1000
            payload = rm.encode_evt3(ev.x, ev.y, ev.t, ev.p)
        raw = rm.encode_event_packet(payload, stamp=t_ref, width=self.width, height=self.height,
                                     encoding=self.event_encoding, time_base=t_ref, frame_id="camera",
                                     cdr=self.cdr, seq=self.seq)
        return int(ev.t[-1]), raw

    def camera_info(self, cam, stamp: int) -> bytes:
        CI = self.store.types[rm.CAMERA_INFO_TYPE]
        if cam.distortion == "equidistant":
            model, D = "equidistant", list(cam.coeffs)
        else:
            model, D = "plumb_bob", list(cam.coeffs) if cam.coeffs else [0.0] * 5
        K = np.array([cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1], np.float64)
        R = np.eye(3).reshape(-1)
        P = np.array([cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1, 0], np.float64)
        ROI = self.store.types["sensor_msgs/msg/RegionOfInterest"]
        roi = ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        names = ("D", "K", "R", "P") if self.ros_version == 1 else ("d", "k", "r", "p")
        kw = dict(zip(names, (np.array(D, np.float64), K, R, P)))
        msg = CI(header=self._header(stamp, "camera"), height=cam.height, width=cam.width, distortion_model=model,
                 binning_x=0, binning_y=0, roi=roi, **kw)
        return self._serialize(msg, rm.CAMERA_INFO_TYPE)

    def scan(self, pts, stamp: int, scan_no: int) -> bytes:
        self.seq += 1
        if self.lidar_layout in ("livox_custom", "livox_custom_v1"):
            return rm.encode_livox_custom(pts.xyz, pts.reflectivity, pts.t, stamp=stamp,
                                          timebase=int(pts.t.min()) if len(pts) else stamp, cdr=self.cdr,
                                          seq=self.seq)
        data, step, fields = _cloud_bytes(self.lidar_layout, pts, stamp, scan_no)
        PF = self.store.types["sensor_msgs/msg/PointField"]
        PC = self.store.types[rm.POINTCLOUD2_TYPE]
        msg = PC(header=self._header(stamp, "lidar"), height=1, width=len(pts),
                 fields=[PF(name=n, offset=o, datatype=d, count=1) for n, o, d in fields],
                 is_bigendian=False, point_step=step, row_step=step * len(pts), data=data, is_dense=True)
        return self._serialize(msg, rm.POINTCLOUD2_TYPE)


def _messages(recording: Recording, b: _Builder, event_packet_ns: int, has_info: bool) -> Iterator:
    """(bag time, priority, sequence, role, raw bytes) in receive-time order."""
    def ev_stream():
        for i, chunk in enumerate(recording.iter_events(int(event_packet_ns))):
            tm, raw = b.events(chunk)
            yield tm, 1, i, "events", raw

    def li_stream():
        table = recording.scan_table
        for i, scan in enumerate(recording.iter_scans()):
            stamp = int(table.stamp[i])
            tm = max(stamp, int(table.t_max[i]))
            yield tm, 2, i, "lidar", b.scan(scan, stamp, i)

    streams = [ev_stream(), li_stream()]
    if has_info:
        try:
            t0 = recording.time_range()[0]
        except RecordingError:
            t0 = 0
        yield t0, 0, 0, "camera_info", b.camera_info(recording.camera, t0)
    yield from heapq.merge(*streams)


def _prepare(path, overwrite: bool) -> Path:
    """Clear ``path`` for writing: a file is replaced when ``overwrite``; a directory only when it holds
    nothing but ROS 2 bag files (metadata.yaml, *.db3, *.mcap and their .zstd), never anything else."""
    p = Path(path)
    if p.exists():
        if not overwrite:
            raise RecordingError(f"{p} exists; not overwriting (pass overwrite=True)")
        if p.is_dir():
            alien = [c.name for c in p.iterdir()
                     if c.name != "metadata.yaml" and not c.name.endswith((".db3", ".mcap", ".zstd"))]
            if alien:
                raise RecordingError(f"{p} is a directory that is not a ROS 2 bag (holds {', '.join(alien[:5])}); "
                                     f"refusing to replace it")
            shutil.rmtree(p)
        else:
            p.unlink()
    return p


def _sensor(recording: Recording) -> tuple[int, int]:
    cam = recording.camera
    return (cam.width, cam.height) if cam else (0, 0)


def _write_all(w, b, events_type, recording: Recording, events_topic: str, camera_info_topic: str,
               lidar_topic: str, event_packet_ns: int) -> None:
    """Open the rosbags writer ``w`` (ROS 1 or 2: the same calls), add the connections, write every
    message in time order, close it."""
    w.open()
    try:
        conns = {"events": w.add_connection(events_topic, events_type, typestore=b.store),
                 "lidar": w.add_connection(lidar_topic, b.lidar_type(), typestore=b.store)}
        if recording.camera is not None:
            conns["camera_info"] = w.add_connection(camera_info_topic, rm.CAMERA_INFO_TYPE, typestore=b.store)
        for tm, _, _, role, raw in _messages(recording, b, event_packet_ns, recording.camera is not None):
            w.write(conns[role], int(tm), raw)
    finally:
        w.close()


def write_ros1_bag(path, recording: Recording, *, events_topic: str = "/dvs/events",
                   camera_info_topic: str = "/dvs/camera_info", lidar_topic: str = "/livox/lidar",
                   events_type: str = "dvs_msgs/msg/EventArray", lidar_layout: str = "livox_pointcloud2",
                   event_packet_ns: int = 10_000_000, event_encoding: str = "mono", compression: str | None = None,
                   overwrite: bool = True) -> Path:
    """Write ``recording`` as a ROS 1 bag at ``path`` (see the module doc); returns the path.

    ``compression`` is None, ``"lz4"`` or ``"bz2"`` (chunk compression).  An existing file is
    replaced (as the native writer does) unless ``overwrite=False``.
    """
    from rosbags.rosbag1 import Writer

    et = _check_args(events_type, lidar_layout, event_packet_ns, event_encoding)
    p = _prepare(path, overwrite)
    b = _Builder(1, et, lidar_layout, event_encoding, _sensor(recording))
    w = Writer(p)
    if compression:
        w.set_compression({"lz4": Writer.CompressionFormat.LZ4, "bz2": Writer.CompressionFormat.BZ2}[compression])
    _write_all(w, b, et, recording, events_topic, camera_info_topic, lidar_topic, event_packet_ns)
    return p


def write_ros2_bag(path, recording: Recording, *, storage: str = "sqlite3", events_topic: str = "/dvs/events",
                   camera_info_topic: str = "/dvs/camera_info", lidar_topic: str = "/livox/lidar",
                   events_type: str = "dvs_msgs/msg/EventArray", lidar_layout: str = "livox_pointcloud2",
                   event_packet_ns: int = 10_000_000, event_encoding: str = "mono",
                   overwrite: bool = False) -> Path:
    """Write ``recording`` as a ROS 2 bag directory at ``path`` (``storage`` ``"sqlite3"`` or ``"mcap"``).

    An existing directory is an error unless ``overwrite=True`` (and then only a ROS 2 bag is replaced).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    if storage not in ("sqlite3", "mcap"):
        raise RecordingError(f"storage {storage!r} is not 'sqlite3' or 'mcap'")
    et = _check_args(events_type, lidar_layout, event_packet_ns, event_encoding)
    p = _prepare(path, overwrite)
    b = _Builder(2, et, lidar_layout, event_encoding, _sensor(recording))
    plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
    w = Writer(p, version=9, storage_plugin=plugin)
    _write_all(w, b, et, recording, events_topic, camera_info_topic, lidar_topic, event_packet_ns)
    return p
