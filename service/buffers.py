"""Per-rig bounded buffers: the service's "recording that grows".

A :class:`RigBuffer` receives decoded event packets and LiDAR scans of one rig
(in time order per stream), keeps them as immutable chunks, and enforces limits
in seconds (of data time) and bytes by dropping the oldest chunks first and
counting what it dropped.  :meth:`RigBuffer.snapshot` returns a
:class:`BufferedRecording` - a :class:`~evlcal.service.recording.Recording`
over the chunks held at that instant, which the engine can read while more
data arrives (chunks are never modified, only the buffer's list of them).

Acceptance rules (rejections raise :class:`~evlcal.service.errors.ServiceError`
with a ``reason`` the node counts):

* ``duplicate``: a packet whose (seq, first time, count) equals one of the last
  accepted packets of the same stream;
* ``backwards_time``: events starting before the last accepted event, or a scan
  whose stamp is older than the last accepted scan stamp.

Units: times int64 ns, sizes bytes.
"""

from __future__ import annotations

import threading
from collections import deque

import numpy as np

from .camera import CameraModel
from .errors import ServiceError
from .recording import EventArray, LidarInfo, LidarPoints, Recording, RecordingReport, ScanTable

__all__ = ["BufferLimits", "RigBuffer", "BufferedRecording", "Rejected"]

_DUP_MEMORY = 4096  # recent packet keys remembered per stream


class Rejected(ServiceError):
    """A packet the buffer refuses; ``reason`` is the counter key."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class BufferLimits:
    """``max_seconds`` of data time (newest minus oldest kept) and ``max_bytes`` of columns."""

    def __init__(self, max_seconds: float = 120.0, max_bytes: int = 2 * 1024 ** 3):
        if not max_seconds > 0:
            raise ServiceError(f"buffer limit max_seconds must be > 0, got {max_seconds!r}")
        if not int(max_bytes) > 0:
            raise ServiceError(f"buffer limit max_bytes must be > 0, got {max_bytes!r}")
        self.max_seconds = float(max_seconds)
        self.max_bytes = int(max_bytes)

    @property
    def max_ns(self) -> int:
        return int(self.max_seconds * 1e9)

    def to_dict(self) -> dict:
        return {"max_seconds": self.max_seconds, "max_bytes": self.max_bytes}


class _Stream:
    """Recent packet keys and the last accepted time of one stream."""

    def __init__(self):
        self.keys: set = set()
        self.order: deque = deque()
        self.last_t: int | None = None

    def seen(self, key) -> bool:
        return key in self.keys

    def remember(self, key) -> None:
        self.keys.add(key)
        self.order.append(key)
        if len(self.order) > _DUP_MEMORY:
            self.keys.discard(self.order.popleft())


class RigBuffer:
    """Bounded, thread-safe buffer of one rig's events, scans, camera and LiDAR info."""

    def __init__(self, rig: str, limits: BufferLimits | None = None):
        self.rig = rig
        self.limits = limits or BufferLimits()
        self._lock = threading.Lock()
        self.clear()

    def clear(self) -> None:
        """Forget all data, camera info and duplicate memory (``reset``)."""
        with getattr(self, "_lock", threading.Lock()):
            self._events: deque[EventArray] = deque()
            self._scans: deque[tuple[LidarPoints, int, int, int]] = deque()  # points, stamp, t_min, t_max
            self._bytes = 0
            self._n_events = 0
            self._n_points = 0
            self._ev_stream = _Stream()
            self._scan_stream = _Stream()
            self.camera: CameraModel | None = None
            self.lidar: LidarInfo | None = None
            self.dropped: dict[str, int] = {}
            self.accepted = {"event_packets": 0, "events": 0, "scans": 0, "points": 0}
            self.last_seq = {"events": None, "lidar": None}

    # ---- input -----------------------------------------------------------------------------
    def set_camera(self, camera: CameraModel, lidar: LidarInfo | None = None) -> None:
        with self._lock:
            self.camera = camera
            if lidar is not None:
                self.lidar = lidar

    def add_events(self, events: EventArray, seq: int = 0) -> None:
        """Append one packet of time-sorted events; raises :class:`Rejected`."""
        n = len(events)
        if not n:
            return
        key = (int(seq), int(events.t[0]), n)
        with self._lock:
            st = self._ev_stream
            if st.seen(key):
                raise Rejected("duplicate", f"rig {self.rig!r}: duplicate event packet seq={seq} "
                                            f"(t0={key[1]} ns, {n} events)")
            if st.last_t is not None and key[1] < st.last_t:
                raise Rejected("backwards_time", f"rig {self.rig!r}: event packet seq={seq} starts at t={key[1]} ns, "
                                                 f"before the last accepted event t={st.last_t} ns")
            st.remember(key)
            st.last_t = int(events.t[-1])
            self.last_seq["events"] = int(seq)
            self._events.append(events)
            self._bytes += events.nbytes
            self._n_events += n
            self.accepted["event_packets"] += 1
            self.accepted["events"] += n
            self._enforce()

    def add_scan(self, points: LidarPoints, stamp: int, seq: int = 0) -> None:
        """Append one LiDAR scan (message) with its stamp (ns); raises :class:`Rejected`."""
        sid = int(points.scan[0]) if len(points) else 0
        key = (int(seq), int(stamp), sid, len(points))
        with self._lock:
            st = self._scan_stream
            if st.seen(key):
                raise Rejected("duplicate", f"rig {self.rig!r}: duplicate scan packet seq={seq} "
                                            f"(scan {sid}, stamp {stamp} ns)")
            if st.last_t is not None and stamp < st.last_t:
                raise Rejected("backwards_time", f"rig {self.rig!r}: scan {sid} stamp {stamp} ns is before the "
                                                 f"last accepted scan stamp {st.last_t} ns")
            st.remember(key)
            st.last_t = int(stamp)
            self.last_seq["lidar"] = int(seq)
            if not len(points):
                return
            self._scans.append((points, int(stamp), int(points.t.min()), int(points.t.max())))
            self._bytes += points.nbytes
            self._n_points += len(points)
            self.accepted["scans"] += 1
            self.accepted["points"] += len(points)
            self._enforce()

    def count_drop(self, reason: str, n: int) -> None:
        with self._lock:
            self._drop(reason, n)

    def _drop(self, reason: str, n: int) -> None:
        if n:
            self.dropped[reason] = self.dropped.get(reason, 0) + int(n)

    def _enforce(self) -> None:
        """Drop oldest chunks beyond the limits (lock held)."""
        newest = max(self._ev_stream.last_t or -(1 << 62),
                     self._scans[-1][3] if self._scans else -(1 << 62))
        horizon = newest - self.limits.max_ns
        while self._events and int(self._events[0].t[-1]) < horizon:
            self._pop_events("events_age")
        while self._scans and self._scans[0][3] < horizon:
            self._pop_scan("scans_age")
        while self._bytes > self.limits.max_bytes and (self._events or self._scans):
            ev_t = int(self._events[0].t[0]) if self._events else None
            sc_t = self._scans[0][2] if self._scans else None
            if sc_t is None or (ev_t is not None and ev_t <= sc_t):
                self._pop_events("events_bytes")
            else:
                self._pop_scan("scans_bytes")

    def _pop_events(self, reason: str) -> None:
        ev = self._events.popleft()
        self._bytes -= ev.nbytes
        self._n_events -= len(ev)
        self._drop(reason, len(ev))

    def _pop_scan(self, reason: str) -> None:
        pts = self._scans.popleft()[0]
        self._bytes -= pts.nbytes
        self._n_points -= len(pts)
        self._drop(reason, 1)
        self._drop(reason.replace("scans", "points"), len(pts))

    # ---- output ----------------------------------------------------------------------------
    @property
    def nbytes(self) -> int:
        return self._bytes

    def snapshot(self) -> "BufferedRecording":
        """A :class:`Recording` of what is buffered now (no column is copied)."""
        with self._lock:
            report = RecordingReport(topics=[{"name": f"{self.rig}/events"}, {"name": f"{self.rig}/lidar"}],
                                     dropped=dict(self.dropped))
            return BufferedRecording(list(self._events), [(p, s) for p, s, _, _ in self._scans], camera=self.camera,
                                     lidar=self.lidar, source=f"zenoh:{self.rig}", report=report)

    def summary(self) -> dict:
        """Buffered counts and time ranges (what ``status`` reports)."""
        with self._lock:
            ev, sc = self._events, self._scans
            d = {
                "events": {"count": self._n_events, "chunks": len(ev),
                           "t0_ns": int(ev[0].t[0]) if ev else None, "t1_ns": int(ev[-1].t[-1]) if ev else None},
                "scans": {"count": len(sc), "points": self._n_points,
                          "t0_ns": sc[0][2] if sc else None, "t1_ns": sc[-1][3] if sc else None},
                "bytes": int(self._bytes),
                "limits": self.limits.to_dict(),
                "accepted": dict(self.accepted),
                "last_seq": dict(self.last_seq),
                "dropped": dict(self.dropped),
                "camera": self.camera.to_dict() if self.camera else None,
                "lidar": self.lidar.to_dict() if self.lidar else None,
            }
        return d


class BufferedRecording(Recording):
    """A frozen :class:`Recording` over lists of event chunks and scans (from :meth:`RigBuffer.snapshot`).

    Event chunks must be time-ordered (each sorted, each starting no earlier than the previous
    ended); scans are kept in arrival order, each its own row of the scan table.
    """

    def __init__(self, event_chunks: list[EventArray], scans: list[tuple[LidarPoints, int]], *,
                 camera: CameraModel | None = None, lidar: LidarInfo | None = None, source: str = "buffer",
                 report: RecordingReport | None = None):
        self._chunks = event_chunks
        counts = np.array([len(c) for c in event_chunks], np.int64)
        self._starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._last_t = np.array([int(c.t[-1]) for c in event_chunks], np.int64)
        self.event_count = int(self._starts[-1])
        self._scans = [p for p, _ in scans]
        sizes = np.array([len(p) for p in self._scans], np.int64)
        pstarts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._pstarts = pstarts
        self.scan_table = ScanTable(
            start=pstarts[:-1].copy(), stop=pstarts[1:].copy(),
            t_min=np.array([int(p.t.min()) for p in self._scans], np.int64),
            t_max=np.array([int(p.t.max()) for p in self._scans], np.int64),
            stamp=np.array([s for _, s in scans], np.int64))
        self.camera = camera
        self.lidar = lidar or LidarInfo()
        self.source = source
        self.report = report or RecordingReport()

    def _event_index(self, t: int) -> int:
        k = int(np.searchsorted(self._last_t, t, side="left"))
        if k >= len(self._chunks):
            return self.event_count
        return int(self._starts[k] + np.searchsorted(self._chunks[k].t, t, side="left"))

    def _read_events(self, i0: int, i1: int) -> EventArray:
        return EventArray.concatenate(self._slices(self._chunks, self._starts, i0, i1))

    def _read_points(self, i0: int, i1: int) -> LidarPoints:
        return LidarPoints.concatenate(self._slices(self._scans, self._pstarts, i0, i1))

    @staticmethod
    def _slices(chunks, starts, i0: int, i1: int) -> list:
        if i1 <= i0:
            return []
        k0 = int(np.searchsorted(starts, i0, side="right")) - 1
        k1 = int(np.searchsorted(starts, i1, side="left"))
        out = []
        for k in range(max(k0, 0), min(k1, len(chunks))):  # loop over chunks, not events
            a = max(i0 - int(starts[k]), 0)
            b = min(i1 - int(starts[k]), len(chunks[k]))
            if b > a:
                out.append(chunks[k][a:b])
        return out

    @property
    def all_events(self) -> EventArray:
        return self._read_events(0, self.event_count)

    @property
    def all_points(self) -> LidarPoints:
        return self._read_points(0, self.point_count)
