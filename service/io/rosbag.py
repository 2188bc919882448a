"""ROS 1 and ROS 2 (sqlite3, mcap) bags as a :class:`~evlcal.service.recording.Recording`.

Reading goes through :mod:`rosbags` for the containers only; message payloads
are decoded with numpy (:mod:`.rosmsgs`), never into per-event Python objects.

Topics
    With no topic named, the events topic is the connection of a known event
    type (``dvs_msgs``, ``dv_ros_msgs``, ``prophesee_event_msgs`` EventArray,
    ``event_camera_msgs/EventPacket``) with the most messages, the LiDAR topic
    likewise among ``sensor_msgs/PointCloud2`` and Livox ``CustomMsg``, the
    camera info the ``sensor_msgs/CameraInfo`` topic in the events topic's
    namespace (else the one with most messages).  ``report.topics`` lists every
    topic with its ``role``; several candidates give a warning.

Streaming and the time rule
    Opening the bag makes one pass over the event and LiDAR messages and keeps
    only a per-message index: bag receive time (to find the message again),
    number of events kept, and the smallest and largest *event* time.  A
    window ``[t0, t1)`` then reads exactly the messages whose event-time range
    ``[t_min, t_max]`` meets the window and keeps the events with
    ``t0 <= t < t1``: the rule is exact, it needs no margin and no assumption on
    how the receive time or header stamp relate to the event stamps (they can be
    on different clocks; the receive time is used only as a storage key).  The
    pass decodes at hundreds of M events/s, so it costs about the time needed to
    read the event bytes once; nothing else is kept in memory.

Event times
    ``EventArray``: each event's own ``ts`` (sec, nsec) -> int64 ns.
    ``EventPacket`` ``mono``: ``header.stamp + dt`` (the "best estimate of ROS
    time" of event_camera_msgs; our writer sets ``time_base = header.stamp``).
    ``evt3``: the sensor clock (microseconds) is mapped to ROS time with one
    constant offset, the first packet's header stamp minus the sensor time of
    its first event; decoder state is carried from packet to packet.

Point times (PointCloud2), by field name
    ``timestamp``: absolute; float fields are seconds or nanoseconds, whichever
    puts the first point closer to the header stamp (with a zero stamp: seconds
    below 1e12, nanoseconds above); integer fields are ns.  ``t`` or
    ``offset_time`` (integer): ns after the header stamp (Ouster, Livox).
    ``time`` (float): seconds after the header stamp (Velodyne; may be
    negative).  No time field (Livox driver v1): every point gets the header
    stamp, ``LidarInfo.deskewable`` is False and the report warns.
    Livox ``CustomMsg``: ``timebase + offset_time`` (ns).

Reflectivity
    The ``reflectivity`` field, else ``intensity``, as float32 clipped to
    [0, 255] without scaling.  uint16 fields (Ouster) are taken as they are:
    Ouster's calibrated reflectivity is already 0-255 (values above are
    retro-reflectors and are clipped), and a fixed scale would ruin it.  A cloud
    with neither field gets reflectivity 0 and a warning.

Bad data
    Non-finite points and points at exactly (0, 0, 0) (no return) are dropped and
    counted (``nan_points``, ``zero_points``); events outside the sensor
    (size from the camera model, else from the message) are dropped and counted
    (``events_outside_sensor``).  Event times that go backwards are counted in a
    warning (and in :attr:`BagRecording.backwards_events`); reads return
    events sorted by time (a stable sort of the messages that overlap).
    Truncated bags and messages, unknown message types on named topics and
    PointCloud2 without x/y/z raise :class:`ReaderError` naming the file,
    topic, field and value.
"""

from __future__ import annotations

import mmap
import struct
from collections import OrderedDict
from pathlib import Path
from typing import Iterator

import numpy as np

from ..camera import CameraModel
from ..errors import CameraModelError, ReaderError
from ..recording import EventArray, LidarInfo, LidarPoints, Recording, RecordingReport, ScanTable
from . import rosmsgs as rm

__all__ = ["BagRecording", "camera_from_camera_info", "pointcloud2_to_points"]

_PC2_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_LIVOX_NAMES = {"livox_ros_driver/msg/CustomMsg": "livox_ros_driver/CustomMsg",
                "livox_ros_driver2/msg/CustomMsg": "livox_ros_driver2/CustomMsg"}


# =============================================================================================
# storage access: raw message bytes by (connection, message number)
# =============================================================================================
class _Ros1Storage:
    """ROS 1 bag: message bytes straight from the file (mmap) or from a decompressed chunk."""

    cdr = False
    ros_version = 1

    def __init__(self, path: Path):
        from rosbags.rosbag1 import Reader
        from rosbags.rosbag1.reader import decompressors

        self.path = path
        self._reader = Reader(path)
        try:
            self._reader.open()
        except Exception as exc:  # rosbags raises its own error types; any failure here is a bad bag
            raise ReaderError(f"{path}: cannot read as a ROS 1 bag ({exc}); a truncated or unindexed bag "
                              f"can be repaired with 'rosbag reindex'") from None
        self._none = decompressors["none"]
        self._file = open(path, "rb")
        size = path.stat().st_size
        self._mm = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ) if size else None
        self._size = size
        self._chunk_pos = -1
        self._chunk: memoryview | bytes = b""
        # one logical connection per (topic, type): ROS 1 bags often hold several connections for a topic
        # (publisher restarts, several publishers); their messages are merged in time order as rosbags does
        groups: dict[tuple[str, str], list[int]] = {}
        defs: dict[tuple[str, str], str] = {}
        for c in self._reader.connections:
            key = (c.topic, rm.normalize_type(c.msgtype))
            groups.setdefault(key, []).append(c.id)
            defs.setdefault(key, c.msgdef.data)
        self.connections = []
        self._entries = {}
        for gid, (key, ids) in enumerate(groups.items()):
            rows = [(e.time, e.chunk_pos, e.offset) for cid in ids for e in self._reader.indexes.get(cid, ())]
            arr = np.array(rows, np.int64).reshape(-1, 3)
            arr = arr[np.lexsort((arr[:, 2], arr[:, 1], arr[:, 0]))]
            self._entries[gid] = arr
            self.connections.append({"id": gid, "topic": key[0], "type": key[1], "count": int(arr.shape[0]),
                                     "msgdef": defs[key]})

    def close(self) -> None:
        self._chunk = b""
        self._chunk_pos = -1
        if self._mm is not None:
            try:
                self._mm.close()
            except BufferError:  # a view is still alive (e.g. in a traceback); the GC unmaps it later
                pass
            self._mm = None
        self._file.close()
        try:
            self._reader.close()
        except Exception:  # noqa: BLE001 - closing a half-open reader is best effort
            pass

    def _raw(self, chunk_pos: int, offset: int, what: str):
        if chunk_pos != self._chunk_pos:
            ch = self._reader.chunks[chunk_pos]
            if ch.datapos + ch.datasize > self._size:
                raise ReaderError(f"{self.path}: {what}: chunk at byte {chunk_pos} ends at byte "
                                  f"{ch.datapos + ch.datasize}, after the end of the file ({self._size}): "
                                  f"the bag is truncated")
            if ch.decompressor is self._none:
                self._chunk = memoryview(self._mm)[ch.datapos:ch.datapos + ch.datasize]
            else:
                try:
                    self._chunk = memoryview(ch.decompressor(self._mm[ch.datapos:ch.datapos + ch.datasize]))
                except Exception as exc:  # noqa: BLE001 - a damaged compressed chunk
                    raise ReaderError(f"{self.path}: {what}: chunk at byte {chunk_pos} cannot be "
                                      f"decompressed ({exc})") from None
            self._chunk_pos = chunk_pos
        buf = self._chunk
        pos = offset
        while True:
            if pos + 4 > len(buf):
                raise ReaderError(f"{self.path}: {what}: record at chunk offset {pos} is cut off")
            (hlen,) = struct.unpack_from("<I", buf, pos)
            hdr = bytes(buf[pos + 4:pos + 4 + hlen])
            p2 = pos + 4 + hlen
            if p2 + 4 > len(buf):
                raise ReaderError(f"{self.path}: {what}: record at chunk offset {pos} is cut off")
            (dlen,) = struct.unpack_from("<I", buf, p2)
            op = _ros1_op(hdr)
            if op == 0x02:
                if p2 + 4 + dlen > len(buf):
                    raise ReaderError(f"{self.path}: {what}: message data of {dlen} bytes at chunk offset {p2} "
                                      f"runs past the chunk end: the bag is truncated")
                return buf[p2 + 4:p2 + 4 + dlen]
            if op != 0x07:
                raise ReaderError(f"{self.path}: {what}: expected a message record at chunk offset {pos}, "
                                  f"found op {op}")
            pos = p2 + 4 + dlen

    def times(self, cid: int) -> np.ndarray:
        return self._entries[cid][:, 0]

    def iter_raw(self, cid: int, k0: int = 0, k1: int | None = None, what: str = "") -> Iterator:
        ent = self._entries[cid]
        k1 = ent.shape[0] if k1 is None else k1
        for k in range(k0, k1):
            tm, cp, off = ent[k]
            yield k, int(tm), self._raw(int(cp), int(off), what)

    def iter_merged(self, cids, what: str = "") -> Iterator:
        """``(cid, k, time, raw)`` of several connections in receive-time order.

        For a bag recorded normally that is also file order, so each chunk is read once.
        """
        parts = []
        for cid in cids:
            ent = self._entries[cid]
            parts.append(np.column_stack([ent[:, 1], ent[:, 2], np.full(len(ent), cid), np.arange(len(ent)),
                                          ent[:, 0]]))
        if not parts:
            return
        allm = np.concatenate(parts)
        allm = allm[np.lexsort((allm[:, 1], allm[:, 0], allm[:, 4]))]
        for cp, off, cid, k, tm in allm.tolist():
            yield cid, k, tm, self._raw(cp, off, what)


def _ros1_op(hdr: bytes) -> int:
    i = 0
    while i + 4 <= len(hdr):
        (flen,) = struct.unpack_from("<I", hdr, i)
        field = hdr[i + 4:i + 4 + flen]
        if field.startswith(b"op="):
            return field[3]
        i += 4 + flen
    return -1


class _Ros2Storage:
    """ROS 2 bag (directory with metadata.yaml, or a single .db3 / .mcap file)."""

    cdr = True
    ros_version = 2

    def __init__(self, path: Path):
        from rosbags.rosbag2 import Reader

        target = path
        if path.is_dir() and not (path / "metadata.yaml").exists():
            files = sorted(path.glob("*.db3")) + sorted(path.glob("*.mcap"))
            if len(files) != 1:
                raise ReaderError(f"{path}: ROS 2 bag directory without metadata.yaml holds {len(files)} storage "
                                  f"files ({', '.join(f.name for f in files)}); expected exactly one")
            target = files[0]
        elif path.is_file() and path.suffix not in (".db3", ".mcap"):
            raise ReaderError(f"{path}: a ROS 2 storage file must be named *.db3 or *.mcap (suffix {path.suffix!r})")
        self.path = path
        try:
            self._reader = Reader(target)
            self._reader.open()
            conns = list(self._reader.connections)
        except Exception as exc:  # noqa: BLE001 - rosbags / sqlite / mcap errors all mean a bad bag
            raise ReaderError(f"{path}: cannot read as a ROS 2 bag ({type(exc).__name__}: {exc}); "
                              f"the bag may be truncated or not closed") from None
        self._conns = {c.id: c for c in conns}
        self.connections = [{"id": c.id, "topic": c.topic, "type": rm.normalize_type(c.msgtype),
                             "count": int(c.msgcount), "msgdef": c.msgdef.data} for c in conns]
        self._times: dict[int, np.ndarray] = {}

    def close(self) -> None:
        try:
            self._reader.close()
        except Exception:  # noqa: BLE001
            pass

    def _messages(self, conns, start=None, stop=None, what: str = ""):
        try:
            yield from self._reader.messages(connections=conns, start=start, stop=stop)
        except ReaderError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise ReaderError(f"{self.path}: {what}: reading messages failed ({type(exc).__name__}: {exc}); "
                              f"the bag may be truncated") from None

    def iter_merged(self, cids, what: str = "") -> Iterator:
        if not cids:  # rosbags reads every topic when given no connection
            return
        counters = {cid: 0 for cid in cids}
        times = {cid: [] for cid in cids}
        for conn, tm, raw in self._messages([self._conns[c] for c in cids], what=what):
            k = counters[conn.id]
            counters[conn.id] = k + 1
            times[conn.id].append(tm)
            yield conn.id, k, tm, raw
        for cid in cids:
            self._times[cid] = np.asarray(times[cid], np.int64)

    def times(self, cid: int) -> np.ndarray:
        return self._times[cid]

    def iter_raw(self, cid: int, k0: int = 0, k1: int | None = None, what: str = "") -> Iterator:
        tms = self._times[cid]
        k1 = tms.shape[0] if k1 is None else k1
        if k1 <= k0:
            return
        j0 = int(np.searchsorted(tms, tms[k0], side="left"))
        k = j0
        for _, tm, raw in self._messages([self._conns[cid]], int(tms[k0]), int(tms[k1 - 1]) + 1, what):
            if k >= k0:
                yield k, tm, raw
            k += 1
            if k >= k1:
                return


# =============================================================================================
# message decoding helpers
# =============================================================================================
def camera_from_camera_info(msg, what: str) -> CameraModel:
    """``sensor_msgs/CameraInfo`` (a rosbags message object) -> :class:`CameraModel`.

    ``plumb_bob`` (all-zero coefficients become ``none``) and ``equidistant``
    are read; ``rational_polynomial`` and others are refused with a clear error.
    """
    K = np.asarray(getattr(msg, "K", None) if hasattr(msg, "K") else msg.k, np.float64)
    D = [float(v) for v in (msg.D if hasattr(msg, "D") else msg.d)]
    model = str(msg.distortion_model).strip().lower()
    if model == "rational_polynomial":
        raise ReaderError(f"{what}: distortion_model 'rational_polynomial' ({len(D)} coefficients) is not "
                          f"supported; calibrate with plumb_bob or equidistant, or pass --camera FILE.yaml")
    if model in ("plumb_bob", "radtan", ""):
        if not any(D):
            model, D = "none", []
        elif len(D) > 5:
            if any(D[5:]):
                raise ReaderError(f"{what}: plumb_bob with {len(D)} coefficients {D} is rational_polynomial in "
                                  f"disguise; it is not supported")
            D = D[:5]
    elif model == "equidistant":
        D = D[:4] if len(D) >= 4 else D
    if int(msg.width) <= 0 or int(msg.height) <= 0:
        raise ReaderError(f"{what}: camera size {msg.width}x{msg.height} is not valid")
    try:
        return CameraModel(width=int(msg.width), height=int(msg.height), fx=K[0], fy=K[4], cx=K[2], cy=K[5],
                           distortion=model, coeffs=tuple(D))
    except CameraModelError as exc:
        raise ReaderError(f"{what}: field 'distortion_model' = {msg.distortion_model!r}: {exc}") from None


def _clouds_fields(msg) -> dict:
    return {f.name: (int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields}


def pointcloud2_to_points(msg, what: str):
    """Decode a ``sensor_msgs/PointCloud2`` (rosbags object).

    Returns ``(xyz float32 (N,3), reflectivity float32, t int64 ns, stamp ns, info)``
    where ``info`` is a dict (``fields``, ``time_field``, ``time_rule``,
    ``has_ring``, ``livox``).  Times follow the module rules.
    """
    stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
    fields = _clouds_fields(msg)
    missing = [c for c in ("x", "y", "z") if c not in fields]
    if missing:
        raise ReaderError(f"{what}: PointCloud2 lacks field(s) {', '.join(missing)} (fields are "
                          f"{', '.join(fields) or 'none'})")
    endian = ">" if msg.is_bigendian else "<"
    step = int(msg.point_step)
    n = int(msg.width) * int(msg.height)
    data = np.asarray(msg.data, np.uint8)
    row_step = int(msg.row_step)
    if step <= 0 and n:
        raise ReaderError(f"{what}: PointCloud2 field 'point_step' = {step} is not valid")
    if n and int(msg.height) > 1 and row_step != int(msg.width) * step:
        if data.size < row_step * int(msg.height):
            raise ReaderError(f"{what}: PointCloud2 data has {data.size} bytes, row_step {row_step} x height "
                              f"{msg.height} needs {row_step * int(msg.height)}")
        data = np.ascontiguousarray(data[:row_step * int(msg.height)].reshape(int(msg.height), row_step)
                                    [:, :int(msg.width) * step]).reshape(-1)
    if data.size < n * step:
        raise ReaderError(f"{what}: PointCloud2 field 'data' has {data.size} bytes, {n} points x point_step "
                          f"{step} need {n * step}")
    names, formats, offsets = [], [], []
    for name, (off, dt, cnt) in fields.items():
        if dt not in _PC2_DTYPES:
            raise ReaderError(f"{what}: PointCloud2 field {name!r} has unknown datatype {dt}")
        if off + np.dtype(_PC2_DTYPES[dt]).itemsize * max(cnt, 1) > step:
            raise ReaderError(f"{what}: PointCloud2 field {name!r} at offset {off} does not fit in point_step {step}")
        if cnt > 1:
            continue
        names.append(name)
        formats.append(np.dtype(endian + _PC2_DTYPES[dt]))
        offsets.append(off)
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    arr = np.frombuffer(data, dt, n) if n else np.empty(0, dt)
    xyz = np.empty((n, 3), np.float32)
    xyz[:, 0] = arr["x"]
    xyz[:, 1] = arr["y"]
    xyz[:, 2] = arr["z"]
    refl_name = "reflectivity" if "reflectivity" in names else ("intensity" if "intensity" in names else None)
    if refl_name:
        refl = np.clip(arr[refl_name].astype(np.float32), 0.0, 255.0)
    else:
        refl = np.zeros(n, np.float32)
    info = {"fields": list(fields), "has_ring": "ring" in fields, "livox": "tag" in fields and "line" in fields,
            "reflectivity_field": refl_name, "time_field": None, "time_rule": "header stamp (no per-point time)"}
    t = None
    if "timestamp" in names:
        col = arr["timestamp"]
        info["time_field"] = "timestamp"
        if np.issubdtype(col.dtype, np.integer):
            t = col.astype(np.int64)
            info["time_rule"] = "absolute ns (integer 'timestamp')"
        else:
            v = col.astype(np.float64)
            v0 = float(v[0]) if n else 0.0
            if stamp:
                secs = abs(v0 * 1e9 - stamp) < abs(v0 - stamp)
            else:
                secs = abs(v0) < 1e12
            t = np.rint(v * 1e9).astype(np.int64) if secs else np.rint(v).astype(np.int64)
            info["time_rule"] = f"absolute {'seconds' if secs else 'ns'} (float 'timestamp')"
    elif "t" in names or "offset_time" in names:
        name = "t" if "t" in names else "offset_time"
        col = arr[name]
        info["time_field"] = name
        if np.issubdtype(col.dtype, np.integer):
            t = col.astype(np.int64) + stamp
            info["time_rule"] = f"ns after header stamp (integer {name!r})"
        else:
            t = np.rint(col.astype(np.float64) * 1e9).astype(np.int64) + stamp
            info["time_rule"] = f"seconds after header stamp (float {name!r})"
    elif "time" in names:
        col = arr["time"]
        info["time_field"] = "time"
        if np.issubdtype(col.dtype, np.integer):
            t = col.astype(np.int64) + stamp
            info["time_rule"] = "ns after header stamp (integer 'time')"
        else:
            t = np.rint(col.astype(np.float64) * 1e9).astype(np.int64) + stamp
            info["time_rule"] = "seconds after header stamp (float 'time')"
    if t is None:
        t = np.full(n, stamp, np.int64)
    return xyz, refl, t, stamp, info


# =============================================================================================
# the recording
# =============================================================================================
class BagRecording(Recording):
    """A ROS 1 or ROS 2 bag read lazily: a per-message index up front, payloads decoded on demand.

    ``camera`` overrides the bag's ``CameraInfo``; ``events_topic`` /
    ``lidar_topic`` override the topic detection.  See the module documentation
    for the time rules, dropped-data counters and errors.
    """

    _CACHE = 4  # decoded event blocks kept

    def __init__(self, path: str | Path, camera: CameraModel | None = None, events_topic: str | None = None,
                 lidar_topic: str | None = None):
        self.path = Path(path)
        self._path_s = str(self.path)
        if not self.path.exists():
            raise ReaderError(f"{self.path}: no such file or directory")
        self.report = RecordingReport()
        self.backwards_events = 0
        self.backwards_scans = 0
        self._cache: OrderedDict = OrderedDict()
        if self.path.is_file():
            with open(self.path, "rb") as f:
                head = f.read(13)
            ros1 = head.startswith(b"#ROSBAG V2.0")
        else:
            ros1 = False
        self._st = _Ros1Storage(self.path) if ros1 else _Ros2Storage(self.path)
        try:
            self._open(camera, events_topic, lidar_topic)
        except BaseException:
            self._st.close()
            raise

    # ---- set-up ---------------------------------------------------------------------------
    def _what(self, topic: str) -> str:
        return f"{self._path_s}: topic {topic}"

    def _select(self, role: str, wanted: str | None, types: tuple[str, ...], option: str):
        conns = self._st.connections
        if wanted is not None:
            named = [c for c in conns if c["topic"] == wanted]
            if not named:
                listing = ", ".join(f"{c['topic']} [{c['type']}]" for c in conns) or "none"
                raise ReaderError(f"{self.path}: {role} topic {wanted!r} is not in the bag (topics: {listing})")
            ok = [c for c in named if c["type"] in types]
            if not ok:
                raise ReaderError(f"{self.path}: {role} topic {wanted!r} has message type {named[0]['type']!r}, "
                                  f"which evlcal cannot read as {role} (supported: {', '.join(types)})")
            return max(ok, key=lambda c: c["count"])
        cands = [c for c in conns if c["type"] in types]
        if not cands:
            return None
        best = max(cands, key=lambda c: c["count"])  # max keeps the first of equals
        others = sorted({c["topic"] for c in cands} - {best["topic"]})
        if others:
            self.report.warn(f"several {role} topics ({', '.join([best['topic']] + others)}); using {best['topic']} "
                             f"(most messages); choose another with {option}")
        return best

    def _open(self, camera, events_topic, lidar_topic) -> None:
        st = self._st
        ev = self._select("events", events_topic, rm.EVENT_TYPES, "--events-topic")
        li = self._select("lidar", lidar_topic, (rm.POINTCLOUD2_TYPE,) + rm.LIVOX_CUSTOM_TYPES, "--lidar-topic")
        ci = None
        infos = [c for c in st.connections if c["type"] == rm.CAMERA_INFO_TYPE]
        if infos:
            ns = ev["topic"].rsplit("/", 1)[0] if ev else None
            same = [c for c in infos if ns is not None and c["topic"].rsplit("/", 1)[0] == ns]
            ci = max(same or infos, key=lambda c: c["count"])
        self._ev, self._li, self._ci = ev, li, ci
        roles = {}
        for c, role in ((ev, "events"), (li, "lidar"), (ci, "camera_info")):
            if c is not None:
                roles[c["id"]] = role
        self.report.topics = [{"name": c["topic"], "type": c["type"], "count": c["count"],
                               "role": roles.get(c["id"], "unused")} for c in st.connections]
        self._store = rm.typestore(st.ros_version)
        # camera
        self.camera = camera
        if camera is None and ci is not None:
            self.camera = self._read_camera_info(ci)
        if self.camera is None:
            self.report.warn("no camera intrinsics: the bag has no sensor_msgs/CameraInfo and no --camera was given; "
                             "commands that need intrinsics will fail")
        elif camera is not None and ci is not None:
            self.report.warn(f"camera intrinsics from the --camera argument override the bag's {ci['topic']}")
        if ev is None:
            self.report.warn(f"no event topic in the bag (looked for {', '.join(rm.EVENT_TYPES)})")
        if li is None:
            self.report.warn(f"no LiDAR topic in the bag (looked for {rm.POINTCLOUD2_TYPE}, "
                             f"{', '.join(rm.LIVOX_CUSTOM_TYPES)})")
        self._index()
        parts = [f"{self.path} (ROS {st.ros_version} bag"]
        if ev:
            parts.append(f"; events {ev['topic']} [{ev['type']}]")
        if li:
            parts.append(f"; lidar {li['topic']} [{li['type']}]")
        self.source = "".join(parts) + ")"

    def _deserialize(self, raw, msgtype: str):
        try:
            if self._st.cdr:
                return self._store.deserialize_cdr(raw, msgtype)
            return self._store.deserialize_ros1(raw, msgtype)
        except Exception as exc:  # noqa: BLE001 - rosbags raises several error types for bad bytes
            raise ReaderError(f"{self.path}: cannot decode a {msgtype} message ({type(exc).__name__}: {exc}); "
                              f"the message is truncated or not of that type") from None

    def _read_camera_info(self, ci) -> CameraModel | None:
        for _, _, _, raw in self._st.iter_merged([ci["id"]], self._what(ci["topic"])):
            msg = self._deserialize(raw, rm.CAMERA_INFO_TYPE)
            return camera_from_camera_info(msg, self._what(ci["topic"]))
        return None

    # ---- the index pass ----------------------------------------------------------------------
    def _index(self) -> None:
        ev, li = self._ev, self._li
        cids = [c["id"] for c in (ev, li) if c is not None]
        n_ev = ev["count"] if ev else 0
        n_li = li["count"] if li else 0
        self._m_n = np.zeros(n_ev, np.int64)
        self._m_raw = np.zeros(n_ev, np.int64)
        self._m_tmin = np.zeros(n_ev, np.int64)
        self._m_tmax = np.zeros(n_ev, np.int64)
        self._m_first = np.zeros(n_ev, np.int64)  # first / last event time in stored order
        self._m_last = np.zeros(n_ev, np.int64)
        self._m_back = np.zeros(n_ev, np.int64)  # backward steps inside the message
        self._m_step = np.zeros(n_ev, np.int64)  # largest backward step inside the message
        self._evt3_states: dict[int, rm.Evt3State | None] = {}
        self._evt3_offset: int | None = None
        self._evt3_state = None
        self._ev_sensor: tuple[int, int] | None = (self.camera.width, self.camera.height) if self.camera else None
        self._ev_msg_size: tuple[int, int] | None = None
        self._ev_seen = 0
        self._largest_back = 0
        self._scan_rows: list[tuple[int, int, int, int, int]] = []  # (message k, kept, t_min, t_max, stamp)
        self._lidar_layout: dict | None = None
        self._lidar_rules: set[str] = set()
        ev_topic = ev["topic"] if ev else ""
        li_topic = li["topic"] if li else ""
        for cid, k, _, raw in self._st.iter_merged(cids, f"{self.path}"):
            if ev is not None and cid == ev["id"]:
                if k >= n_ev:
                    self._grow_events(k + 1)
                    n_ev = k + 1
                self._index_event_message(k, raw, ev_topic)
            else:
                pts, stamp = self._decode_scan(raw, li_topic, count=True)
                if len(pts):
                    self._scan_rows.append((k, len(pts), int(pts.t.min()), int(pts.t.max()), stamp))
        if ev is not None and self._ev_seen < n_ev:
            raise ReaderError(f"{self.path}: topic {ev_topic}: the bag index lists {n_ev} messages but only "
                              f"{self._ev_seen} could be read (truncated bag?)")
        if ev is not None and self._st.ros_version == 2 and n_ev > 1:
            tms = self._st.times(ev["id"])
            ties = int(np.count_nonzero(np.diff(tms) == 0))
            if ties:
                self.report.warn(f"topic {ev_topic}: {ties} messages share their receive time with the previous "
                                 f"one; window reads rely on the storage returning them in a stable order")
        if self._evt3_offset is not None:
            nz = self._m_n > 0
            self._m_tmin[nz] += self._evt3_offset
            self._m_tmax[nz] += self._evt3_offset
        self._finish_event_index()
        self._finish_scan_index(n_li)

    def _grow_events(self, n: int) -> None:
        for name in ("_m_n", "_m_raw", "_m_tmin", "_m_tmax", "_m_first", "_m_last", "_m_back", "_m_step"):
            a = getattr(self, name)
            setattr(self, name, np.concatenate([a, np.zeros(n - a.shape[0], np.int64)]))

    def _decode_events_raw(self, k: int, raw, topic: str):
        """Events of one message as (x, y, t, p) on the ROS clock (evt3: before the offset)."""
        what = f"{self._what(topic)} message {k}"
        mtype = self._ev["type"]
        if mtype in rm.EVENT_ARRAY_TYPES:
            head, x, y, t, p = rm.decode_event_array(raw, self._st.cdr, what)
        else:
            head, payload = rm.decode_event_packet(raw, self._st.cdr, what)
            enc = head.encoding.lower()
            if enc == "mono":
                x, y, t, p = rm.decode_mono(payload, head.stamp, head.is_bigendian, what)
            elif enc == "evt3":
                state = self._evt3_states.get(k) if k in self._evt3_states else self._evt3_state
                x, y, t, p, new_state = rm.decode_evt3(payload, state, what)
                if k not in self._evt3_states:
                    self._evt3_states[k] = state
                    self._evt3_state = new_state
                if self._evt3_offset is None and len(t):
                    self._evt3_offset = int(head.stamp) - int(t[0])
            else:
                raise ReaderError(f"{what}: EventPacket field 'encoding' = {head.encoding!r} is not supported "
                                  f"(supported: mono, evt3)")
        return head, x, y, t, p

    def _index_event_message(self, k: int, raw, topic: str) -> None:
        if self._ev["type"] in rm.EVENT_ARRAY_TYPES:  # times only; x, y stay views for the sensor check
            head, t, x, y = rm.decode_event_array_times(raw, self._st.cdr, f"{self._what(topic)} message {k}")
        else:
            head, x, y, t, _ = self._decode_events_raw(k, raw, topic)
        self._ev_seen += 1
        self._m_raw[k] = t.size
        if head.width and head.height:
            if self._ev_msg_size is None:
                self._ev_msg_size = (head.width, head.height)
                if self._ev_sensor is None:
                    self._ev_sensor = self._ev_msg_size
                elif self._ev_sensor != self._ev_msg_size:
                    self.report.warn(f"topic {topic}: messages say the sensor is {head.width}x{head.height}, the "
                                     f"camera model says {self._ev_sensor[0]}x{self._ev_sensor[1]}; using the camera")
        keep = self._sensor_mask(x, y)
        if keep is not None:
            self.report.drop("events_outside_sensor", int(keep.size - np.count_nonzero(keep)))
            t = t[keep]
        n = t.size
        self._m_n[k] = n
        if n:
            self._m_tmin[k] = t.min()
            self._m_tmax[k] = t.max()
            self._m_first[k] = t[0]
            self._m_last[k] = t[-1]
            d = np.diff(t)
            back = int(np.count_nonzero(d < 0))
            if back:
                self._m_back[k] = back
                self._m_step[k] = -int(d.min())

    def _sensor_mask(self, x, y):
        if self._ev_sensor is None:
            return None
        w, h = self._ev_sensor
        keep = (x < w) & (y < h)
        return None if keep.all() else keep

    def _finish_event_index(self) -> None:
        n = self._m_n
        self.event_count = int(n.sum())
        nz = np.flatnonzero(n > 0)
        self._nz = nz
        # backward steps in message order (bag receive time; ROS 1 files may store messages in another order):
        # inside messages, and from one message's last event to the next non-empty message's first
        cross = self._m_last[nz][:-1] - self._m_first[nz][1:]
        self.backwards_events = int(self._m_back.sum()) + int(np.count_nonzero(cross > 0))
        self._largest_back = max(int(self._m_step.max(initial=0)), int(cross.max(initial=0)))
        if self.backwards_events:
            self.report.warn(f"topic {self._ev['topic']}: event timestamps go backwards {self.backwards_events} times "
                             f"(largest step {self._largest_back} ns); events are returned sorted by time")
        # blocks: runs of messages (in time order) whose event-time ranges overlap; inside a block the
        # events are sorted together, between blocks times are monotone, so sorted positions are exact
        if nz.size:
            order = nz[np.argsort(self._m_tmin[nz], kind="stable")]
            runmax = np.maximum.accumulate(self._m_tmax[order])
            new = np.concatenate([[True], self._m_tmin[order][1:] >= runmax[:-1]])
            bstart = np.flatnonzero(new)
            self._order = order
            self._b_first = bstart  # positions into order
            self._b_stop = np.concatenate([bstart[1:], [order.size]])
            counts = n[order]
            cum = np.concatenate([[0], np.cumsum(counts)])
            self._b_i0 = cum[self._b_first]
            self._b_i1 = cum[self._b_stop]
            self._b_tmin = self._m_tmin[order][bstart]
            self._b_tmax = runmax[self._b_stop - 1]
        else:
            self._order = np.empty(0, np.int64)
            self._b_first = self._b_stop = self._b_i0 = self._b_i1 = self._b_tmin = self._b_tmax = np.empty(0, np.int64)

    def _decode_scan(self, raw, topic: str, count: bool) -> tuple[LidarPoints, int]:
        mtype = self._li["type"]
        what = self._what(topic)
        if mtype == rm.POINTCLOUD2_TYPE:
            msg = self._deserialize(raw, mtype)
            xyz, refl, t, stamp, info = pointcloud2_to_points(msg, what)
            if count and self._lidar_layout is None:
                self._lidar_layout = info
            if count:
                self._lidar_rules.add(info["time_rule"])
        else:
            head, xyz, refl8, _, _, t = rm.decode_livox_custom(raw, self._st.cdr, what)
            refl = refl8.astype(np.float32)
            stamp = head.stamp
            if count and self._lidar_layout is None:
                self._lidar_layout = {"livox": True, "has_ring": False, "time_field": "offset_time",
                                      "time_rule": "timebase + offset_time (ns)"}
        finite = np.isfinite(xyz).all(axis=1)
        zero = finite & ~xyz.any(axis=1)
        keep = finite & ~zero
        if count:
            self.report.drop("nan_points", int(np.count_nonzero(~finite)))
            self.report.drop("zero_points", int(np.count_nonzero(zero)))
        if not keep.all():
            xyz, refl, t = xyz[keep], refl[keep], t[keep]
        return LidarPoints(xyz, refl, t, np.zeros(len(t), np.int32)), stamp

    def _finish_scan_index(self, n_msgs: int) -> None:
        rows = self._scan_rows
        if rows:
            a = np.array(rows, np.int64)
            a = a[np.argsort(a[:, 0], kind="stable")]  # message (receive-time) order, not file order
            self.backwards_scans = int(np.count_nonzero(np.diff(a[:, 4]) < 0))
            self._s_msg = a[:, 0]
            kept = a[:, 1]
            stop = np.cumsum(kept)
            self.scan_table = ScanTable(stop - kept, stop, a[:, 2], a[:, 3], a[:, 4])
        else:
            self._s_msg = np.empty(0, np.int64)
            z = np.empty(0, np.int64)
            self.scan_table = ScanTable(z, z.copy(), z.copy(), z.copy(), z.copy())
        li = self._li
        if li is None:
            self.lidar = LidarInfo()
            return
        lay = self._lidar_layout or {}
        if li["type"] in rm.LIVOX_CUSTOM_TYPES or lay.get("livox"):
            kind = "solid_state"
        elif lay.get("has_ring"):
            kind = "spinning"
        else:
            kind = "unknown"
        deskewable = li["type"] in rm.LIVOX_CUSTOM_TYPES or lay.get("time_field") is not None
        name = _LIVOX_NAMES.get(li["type"], "PointCloud2" + (" (livox)" if lay.get("livox") else ""))
        self.lidar = LidarInfo(name=f"{name} {li['topic']}", kind=kind, deskewable=deskewable)
        if not deskewable and rows:
            self.report.warn(f"topic {li['topic']}: PointCloud2 without per-point time (fields "
                             f"{', '.join(lay.get('fields', []))}); every point gets its message stamp and the "
                             f"recording cannot be deskewed")
        if li["type"] == rm.POINTCLOUD2_TYPE and rows and lay.get("reflectivity_field") is None:
            self.report.warn(f"topic {li['topic']}: PointCloud2 has no 'reflectivity' or 'intensity' field; "
                             f"reflectivity is 0 for every point")
        if self.backwards_scans:
            self.report.warn(f"topic {li['topic']}: scan stamps go backwards {self.backwards_scans} times")
        if len(self._lidar_rules) > 1:
            self.report.warn(f"topic {li['topic']}: point time interpreted differently across messages: "
                             f"{'; '.join(sorted(self._lidar_rules))}")

    # ---- events ------------------------------------------------------------------------------
    def _message_events(self, k: int, raw) -> EventArray:
        head, x, y, t, p = self._decode_events_raw(k, raw, self._ev["topic"])
        if self._evt3_offset is not None:
            t = t + self._evt3_offset
        keep = self._sensor_mask(x, y)
        if keep is not None:
            x, y, t, p = x[keep], y[keep], t[keep], p[keep]
        return EventArray(x, y, t, p)

    def _read_messages(self, ks: np.ndarray) -> EventArray:
        """Events of messages ``ks`` (sorted message numbers), reading their span once, sorted by time.

        Event arrays without dropped events are decoded straight into preallocated columns; when the
        index found no backwards step, message order is time order and no sort (or check) is needed.
        """
        if not ks.size:
            return EventArray.empty()
        want = np.zeros(int(ks[-1]) - int(ks[0]) + 1, bool)
        want[ks - ks[0]] = True
        k0 = int(ks[0])
        total = int(self._m_n[ks].sum())
        x = np.empty(total, np.uint16)
        y = np.empty(total, np.uint16)
        t = np.empty(total, np.int64)
        p = np.empty(total, np.int8)
        direct = self._ev["type"] in rm.EVENT_ARRAY_TYPES
        what = self._what(self._ev["topic"])
        pos = 0
        for k, _, raw in self._st.iter_raw(self._ev["id"], k0, int(ks[-1]) + 1, what):
            if not want[k - k0]:
                continue
            n = int(self._m_n[k])
            if direct and n == self._m_raw[k]:
                got = rm.decode_event_array_into(raw, self._st.cdr, x[pos:pos + n], y[pos:pos + n],
                                                 t[pos:pos + n], p[pos:pos + n], f"{what} message {k}")
                if got != n:
                    raise ReaderError(f"{what} message {k}: {got} events, the index says {n} "
                                      f"(the bag changed since it was opened?)")
            else:
                ev = self._message_events(k, raw)
                if len(ev) != n:
                    raise ReaderError(f"{what} message {k}: {len(ev)} events, the index says {n} "
                                      f"(the bag changed since it was opened?)")
                x[pos:pos + n], y[pos:pos + n], t[pos:pos + n], p[pos:pos + n] = ev.x, ev.y, ev.t, ev.p
            pos += n
        ev = EventArray(x, y, t, p)
        if self.backwards_events:
            order = np.argsort(t, kind="stable")
            ev = ev[order]
        return ev

    def events(self, t0: int | None = None, t1: int | None = None) -> EventArray:
        """Events with ``t0 <= t < t1``: reads only the messages whose event times meet the window."""
        if not self.event_count:
            return EventArray.empty()
        m = self._m_n > 0
        if t0 is not None:
            m &= self._m_tmax >= int(t0)
        if t1 is not None:
            m &= self._m_tmin < int(t1)
        ks = np.flatnonzero(m)
        if not ks.size:
            return EventArray.empty()
        ev = self._read_messages(ks)
        if t0 is None and t1 is None:
            return ev
        return ev.time_slice(t0, t1)

    def _event_time_bounds(self):
        if not self.event_count:
            return None
        return int(self._b_tmin.min()), int(self._b_tmax.max())

    def _block(self, b: int) -> EventArray:
        if b in self._cache:
            self._cache.move_to_end(b)
            return self._cache[b]
        ks = np.sort(self._order[self._b_first[b]:self._b_stop[b]])
        ev = self._read_messages(ks)
        self._cache[b] = ev
        if len(self._cache) > self._CACHE:
            self._cache.popitem(last=False)
        return ev

    def _event_index(self, t: int) -> int:
        if not self._b_tmax.size:
            return 0
        b = int(np.searchsorted(self._b_tmax, t, side="left"))
        if b >= self._b_tmax.size:
            return self.event_count
        if t <= self._b_tmin[b]:
            return int(self._b_i0[b])
        return int(self._b_i0[b]) + int(np.searchsorted(self._block(b).t, t, side="left"))

    def _read_events(self, i0: int, i1: int) -> EventArray:
        if i1 <= i0:
            return EventArray.empty()
        b0 = int(np.searchsorted(self._b_i1, i0, side="right"))
        b1 = int(np.searchsorted(self._b_i0, i1, side="left"))
        parts = [self._block(b) for b in range(b0, b1)]
        ev = EventArray.concatenate(parts)
        off = i0 - int(self._b_i0[b0])
        return ev[off:off + (i1 - i0)]

    # ---- points ------------------------------------------------------------------------------
    def _read_points(self, i0: int, i1: int) -> LidarPoints:
        tab = self.scan_table
        r0 = int(np.searchsorted(tab.stop, i0, side="right"))
        r1 = int(np.searchsorted(tab.start, i1, side="left"))
        if r1 <= r0:
            return LidarPoints.empty()
        msgs = self._s_msg[r0:r1]
        row_of = {int(m): r0 + j for j, m in enumerate(msgs)}
        parts = []
        for k, _, raw in self._st.iter_raw(self._li["id"], int(msgs.min()), int(msgs.max()) + 1,
                                           self._what(self._li["topic"])):
            r = row_of.get(k)
            if r is None:
                continue
            pts, _ = self._decode_scan(raw, self._li["topic"], count=False)
            pts.scan[:] = r
            parts.append(pts)
        allp = LidarPoints.concatenate(parts)
        off = i0 - int(tab.start[r0])
        return allp[off:off + (i1 - i0)]

    def close(self) -> None:
        self._cache.clear()
        self._st.close()
