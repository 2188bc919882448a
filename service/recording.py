"""The recording model: the one in-memory shape every data source becomes.

A *recording* holds event-camera events, LiDAR points grouped into scans, the
camera model, and a description of where it came from.  ROS bags, HDF5 files,
zenoh streams and the simulator all produce a :class:`Recording`; every
processing stage consumes recordings and time windows of them.

Conventions (everywhere in evlcal):

* timestamps are ``int64`` nanoseconds (absolute, as the source gave them);
* event pixels ``x, y`` are raw (distorted) sensor pixels, ``uint16``;
  polarity ``p`` is ``int8`` in {-1, +1};
* LiDAR ``xyz`` is ``float32`` metres in the LiDAR sensor frame,
  ``reflectivity`` is ``float32`` in [0, 255], ``t`` is the per-point
  ``int64`` ns timestamp and ``scan`` the ``int32`` id of the message (scan)
  the point came in;
* time windows are half-open, ``[t0, t1)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Sequence

import numpy as np

from .camera import CameraModel
from .errors import RecordingError

__all__ = [
    "EventArray",
    "LidarPoints",
    "LidarInfo",
    "ScanTable",
    "RecordingReport",
    "Recording",
    "MemoryRecording",
    "CroppedRecording",
]


def _as_column(name: str, values, dtype, length: int | None = None) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim != 1:
        raise RecordingError(f"field {name!r} must be one-dimensional, got shape {arr.shape}")
    if length is not None and arr.shape[0] != length:
        raise RecordingError(f"field {name!r} has {arr.shape[0]} values, expected {length}")
    if arr.dtype != dtype:
        if np.issubdtype(dtype, np.integer) and arr.size:
            if not np.issubdtype(arr.dtype, np.integer) and not np.all(np.isfinite(arr)):
                raise RecordingError(f"field {name!r} holds non-finite values")
            info = np.iinfo(dtype)
            lo, hi = arr.min(), arr.max()
            if lo < info.min or hi > info.max:
                bad = lo if lo < info.min else hi
                raise RecordingError(f"field {name!r} holds {bad}, outside the {np.dtype(dtype).name} range "
                                     f"[{info.min}, {info.max}]")
        arr = arr.astype(dtype)
    return arr


class EventArray:
    """Columns of events: ``x, y`` (uint16 raw pixels), ``t`` (int64 ns), ``p`` (int8 +-1).

    Columns are plain numpy arrays of equal length.  Slicing by index or by time
    returns views where numpy allows it.
    """

    __slots__ = ("x", "y", "t", "p")

    def __init__(self, x, y, t, p):
        self.x = _as_column("x", x, np.uint16)
        n = self.x.shape[0]
        self.y = _as_column("y", y, np.uint16, n)
        self.t = _as_column("t", t, np.int64, n)
        p = np.asarray(p)
        if p.dtype == np.bool_:
            p = np.where(p, 1, -1).astype(np.int8)
        elif p.size:
            lo, hi = p.min(), p.max()
            if lo >= 0 and hi <= 1:  # 0/1 encoding (DSEC, Prophesee, dvs_msgs), whatever the dtype
                p = np.where(p > 0, 1, -1).astype(np.int8)
            elif lo < -1 or hi > 1 or np.any(p == 0):
                bad = p[(p != 1) & (p != -1)][0]
                raise RecordingError(f"field 'p' must hold -1/+1 (or 0/1), got {bad}")
        self.p = _as_column("p", p, np.int8, n)

    @classmethod
    def _trusted(cls, x: np.ndarray, y: np.ndarray, t: np.ndarray, p: np.ndarray) -> "EventArray":
        """Wrap columns already of the right dtypes and values (slices of a valid array): no checks."""
        ev = cls.__new__(cls)
        ev.x, ev.y, ev.t, ev.p = x, y, t, p
        return ev

    @classmethod
    def empty(cls) -> "EventArray":
        return cls(np.empty(0, np.uint16), np.empty(0, np.uint16), np.empty(0, np.int64), np.empty(0, np.int8))

    @classmethod
    def concatenate(cls, parts: Sequence["EventArray"]) -> "EventArray":
        parts = [q for q in parts if len(q)]
        if not parts:
            return cls.empty()
        if len(parts) == 1:
            return parts[0]
        return cls._trusted(
            np.concatenate([q.x for q in parts]),
            np.concatenate([q.y for q in parts]),
            np.concatenate([q.t for q in parts]),
            np.concatenate([q.p for q in parts]),
        )

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def __getitem__(self, idx) -> "EventArray":
        if isinstance(idx, (int, np.integer)):
            idx = slice(idx, idx + 1 if idx != -1 else None)
        return EventArray._trusted(self.x[idx], self.y[idx], self.t[idx], self.p[idx])

    def __repr__(self) -> str:
        if not len(self):
            return "EventArray(0 events)"
        return f"EventArray({len(self)} events, t=[{self.t[0]}, {self.t[-1]}] ns)"

    def time_slice(self, t0: int | None = None, t1: int | None = None) -> "EventArray":
        """Events with ``t0 <= t < t1``; ``t`` must be sorted (non-decreasing)."""
        i0 = 0 if t0 is None else int(np.searchsorted(self.t, t0, side="left"))
        i1 = len(self) if t1 is None else int(np.searchsorted(self.t, t1, side="left"))
        return self[i0:max(i0, i1)]

    def is_sorted(self) -> bool:
        return bool(len(self) < 2 or np.all(np.diff(self.t) >= 0))

    def in_sensor(self, width: int, height: int) -> np.ndarray:
        """Boolean mask of events inside a ``width x height`` sensor."""
        return (self.x < width) & (self.y < height)

    @property
    def nbytes(self) -> int:
        return int(self.x.nbytes + self.y.nbytes + self.t.nbytes + self.p.nbytes)


class LidarPoints:
    """Columns of LiDAR points: ``xyz`` (N,3) float32 m, ``reflectivity`` float32,
    ``t`` int64 ns per point, ``scan`` int32 scan id.  All in the LiDAR frame."""

    __slots__ = ("xyz", "reflectivity", "t", "scan")

    def __init__(self, xyz, reflectivity, t, scan):
        xyz = np.asarray(xyz)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise RecordingError(f"field 'xyz' must have shape (N, 3), got {xyz.shape}")
        self.xyz = xyz.astype(np.float32, copy=False)
        n = self.xyz.shape[0]
        self.reflectivity = _as_column("reflectivity", reflectivity, np.float32, n)
        self.t = _as_column("t", t, np.int64, n)
        scan = np.asarray(scan)
        if scan.ndim == 0:
            scan = np.full(n, int(scan), np.int32)
        self.scan = _as_column("scan", scan, np.int32, n)

    @classmethod
    def empty(cls) -> "LidarPoints":
        return cls(np.empty((0, 3), np.float32), np.empty(0, np.float32), np.empty(0, np.int64), np.empty(0, np.int32))

    @classmethod
    def concatenate(cls, parts: Sequence["LidarPoints"]) -> "LidarPoints":
        parts = [q for q in parts if len(q)]
        if not parts:
            return cls.empty()
        if len(parts) == 1:
            return parts[0]
        return cls(
            np.concatenate([q.xyz for q in parts]),
            np.concatenate([q.reflectivity for q in parts]),
            np.concatenate([q.t for q in parts]),
            np.concatenate([q.scan for q in parts]),
        )

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def __getitem__(self, idx) -> "LidarPoints":
        return LidarPoints(self.xyz[idx], self.reflectivity[idx], self.t[idx], self.scan[idx])

    def __repr__(self) -> str:
        return f"LidarPoints({len(self)} points, {len(np.unique(self.scan)) if len(self) else 0} scans)"

    def finite(self) -> np.ndarray:
        """Boolean mask of points whose coordinates and reflectivity are finite."""
        return np.all(np.isfinite(self.xyz), axis=1) & np.isfinite(self.reflectivity)

    def time_mask(self, t0: int | None, t1: int | None) -> np.ndarray:
        m = np.ones(len(self), bool)
        if t0 is not None:
            m &= self.t >= t0
        if t1 is not None:
            m &= self.t < t1
        return m

    @property
    def nbytes(self) -> int:
        return int(self.xyz.nbytes + self.reflectivity.nbytes + self.t.nbytes + self.scan.nbytes)


@dataclass(frozen=True)
class LidarInfo:
    """What is known about the LiDAR.

    ``kind`` is ``"solid_state"`` (Livox-like, pinhole virtual image) or
    ``"spinning"`` (Ouster/Velodyne-like, spherical virtual image) or
    ``"unknown"``.  ``deskewable`` is False when the source carries no per-point
    time (e.g. Livox driver v1 PointCloud2): such data cannot be motion-corrected.
    """

    name: str = "unknown"
    kind: str = "unknown"
    deskewable: bool = True
    fov_deg: tuple[float, float] | None = None  # horizontal, vertical

    def to_dict(self) -> dict:
        return {"name": self.name, "kind": self.kind, "deskewable": self.deskewable,
                "fov_deg": list(self.fov_deg) if self.fov_deg else None}

    @classmethod
    def from_dict(cls, d: dict) -> "LidarInfo":
        fov = d.get("fov_deg")
        return cls(name=str(d.get("name", "unknown")), kind=str(d.get("kind", "unknown")),
                   deskewable=bool(d.get("deskewable", True)), fov_deg=tuple(fov) if fov else None)


@dataclass
class ScanTable:
    """One row per LiDAR scan (message): index range into the point columns and times.

    ``start``/``stop`` index the recording's point columns; ``t_min``/``t_max`` are
    the earliest / latest per-point time; ``stamp`` the message stamp (ns).
    """

    start: np.ndarray
    stop: np.ndarray
    t_min: np.ndarray
    t_max: np.ndarray
    stamp: np.ndarray

    @classmethod
    def from_points(cls, points: LidarPoints, stamps: np.ndarray | None = None) -> "ScanTable":
        """Build the table from points stored scan after scan (scan ids contiguous)."""
        if not len(points):
            z = np.empty(0, np.int64)
            return cls(z, z.copy(), z.copy(), z.copy(), z.copy())
        change = np.flatnonzero(np.diff(points.scan)) + 1
        start = np.concatenate([[0], change]).astype(np.int64)
        stop = np.concatenate([change, [len(points)]]).astype(np.int64)
        t_min = np.minimum.reduceat(points.t, start)
        t_max = np.maximum.reduceat(points.t, start)
        if stamps is None:
            stamps = t_min
        return cls(start, stop, t_min.astype(np.int64), t_max.astype(np.int64), np.asarray(stamps, np.int64))

    def __len__(self) -> int:
        return int(self.start.shape[0])

    def overlapping(self, t0: int | None, t1: int | None) -> np.ndarray:
        """Indices of scans with any point time in ``[t0, t1)``."""
        m = np.ones(len(self), bool)
        if t0 is not None:
            m &= self.t_max >= t0
        if t1 is not None:
            m &= self.t_min < t1
        return np.flatnonzero(m)


@dataclass
class RecordingReport:
    """What a reader saw: topics, counts of dropped data and warnings.

    ``dropped`` maps a reason (``"nan_points"``, ``"events_outside_sensor"``, ...)
    to a count.  ``warnings`` are one-line human-readable messages.
    """

    topics: list[dict] = field(default_factory=list)
    dropped: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def drop(self, reason: str, count: int) -> None:
        if count:
            self.dropped[reason] = self.dropped.get(reason, 0) + int(count)

    def warn(self, message: str) -> None:
        if message not in self.warnings:
            self.warnings.append(message)

    def to_dict(self) -> dict:
        return {"topics": self.topics, "dropped": dict(self.dropped), "warnings": list(self.warnings)}


class Recording:
    """Abstract recording.  Subclasses implement the four primitives

    * ``_event_index(t)`` -> first event index with time >= t (events sorted by t),
    * ``_read_events(i0, i1)`` -> :class:`EventArray` of that index range,
    * ``_read_points(i0, i1)`` -> :class:`LidarPoints` of that index range,
    * attributes ``event_count``, ``scan_table`` (:class:`ScanTable`),

    and everything else (time windows, streaming iteration) is built on them,
    so a long recording never has to be loaded whole.
    """

    camera: CameraModel | None = None
    lidar: LidarInfo = LidarInfo()
    source: str = ""
    event_count: int = 0
    scan_table: ScanTable
    report: RecordingReport

    # ---- primitives -------------------------------------------------------------
    def _event_index(self, t: int) -> int:
        raise NotImplementedError

    def _read_events(self, i0: int, i1: int) -> EventArray:
        raise NotImplementedError

    def _read_points(self, i0: int, i1: int) -> LidarPoints:
        raise NotImplementedError

    def _event_time_bounds(self) -> tuple[int, int] | None:
        if not self.event_count:
            return None
        first = self._read_events(0, 1).t[0]
        last = self._read_events(self.event_count - 1, self.event_count).t[0]
        return int(first), int(last)

    # ---- derived -----------------------------------------------------------------
    @property
    def scan_count(self) -> int:
        return len(self.scan_table)

    @property
    def point_count(self) -> int:
        return int(self.scan_table.stop[-1]) if len(self.scan_table) else 0

    def time_range(self) -> tuple[int, int]:
        """``(t_first, t_last)`` in ns over events and LiDAR points."""
        lo, hi = [], []
        eb = self._event_time_bounds()
        if eb:
            lo.append(eb[0])
            hi.append(eb[1])
        if len(self.scan_table):
            lo.append(int(self.scan_table.t_min.min()))
            hi.append(int(self.scan_table.t_max.max()))
        if not lo:
            raise RecordingError(f"recording {self.source!r} holds no events and no LiDAR points")
        return min(lo), max(hi)

    def events(self, t0: int | None = None, t1: int | None = None) -> EventArray:
        """Events with ``t0 <= t < t1`` (None = open end)."""
        i0 = 0 if t0 is None else self._event_index(int(t0))
        i1 = self.event_count if t1 is None else self._event_index(int(t1))
        if i1 <= i0:
            return EventArray.empty()
        return self._read_events(i0, i1)

    def iter_events(self, window_ns: int, t0: int | None = None, t1: int | None = None) -> Iterator[EventArray]:
        """Consecutive event chunks of ``window_ns`` nanoseconds over ``[t0, t1)``."""
        if window_ns <= 0:
            raise RecordingError(f"window_ns must be positive, got {window_ns}")
        if not self.event_count:
            return
        lo, hi = self._event_time_bounds()
        start = lo if t0 is None else int(t0)
        stop = hi + 1 if t1 is None else int(t1)
        t = start
        while t < stop:
            chunk = self.events(t, min(t + window_ns, stop))
            if len(chunk):
                yield chunk
            t += window_ns

    def event_counts(self, bin_ns: int, t0: int | None = None, t1: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Event count per time bin: ``(bin_start_ns, counts)``.  Reads at most the event times."""
        if not self.event_count:
            return np.empty(0, np.int64), np.empty(0, np.int64)
        lo, hi = self._event_time_bounds()
        start = lo if t0 is None else int(t0)
        stop = hi + 1 if t1 is None else int(t1)
        if bin_ns <= 0:
            raise RecordingError(f"bin_ns must be positive, got {bin_ns}")
        edges = np.arange(start, stop + bin_ns, bin_ns, dtype=np.int64)
        # the last bin ends at ``stop`` (events at t >= t1 are not counted)
        idx = self._event_indices(np.minimum(edges, stop))
        return edges[:-1], np.diff(idx)

    _TIMES_CHUNK = 1 << 21  # events whose times _event_indices reads at a time (16 MB)
    _LOOKUPS_MAX = 512  # up to this many times, one lookup each (as fast as reading the times there)

    def _event_indices(self, ts: np.ndarray) -> np.ndarray:
        """``_event_index`` of each of the ascending times ``ts`` (ns): the event times between
        the first and the last are read in chunks of ``_TIMES_CHUNK`` and searched, instead of one
        lookup (one file read) per time.  Office 3 s + 4 s native file, 14 000 edges of 0.5 ms
        bins: 0.16 -> 0.04 s (700 edges of 10 ms: 0.03 s either way)."""
        ts = np.asarray(ts, np.int64)
        if ts.shape[0] <= self._LOOKUPS_MAX:
            return np.array([self._event_index(int(t)) for t in ts], np.int64)
        out = np.empty(ts.shape[0], np.int64)
        i0, i1 = self._event_index(int(ts[0])), self._event_index(int(ts[-1]))
        j, pos = 0, i0  # ts[:j] are done; the rest lie at index >= pos
        while pos < i1 and j < ts.shape[0]:
            t = self._read_event_times(pos, min(i1, pos + self._TIMES_CHUNK))
            k = np.searchsorted(t, ts[j:], side="left")
            n = int(np.searchsorted(k, t.shape[0], side="left"))  # k ascends: those inside this chunk
            out[j:j + n] = pos + k[:n]
            j, pos = j + n, pos + t.shape[0]
        out[j:] = i1
        return out

    def _read_event_times(self, i0: int, i1: int) -> np.ndarray:
        """Times (int64 ns) of the events ``[i0, i1)``; readers may read the time column alone."""
        return np.asarray(self._read_events(i0, i1).t, np.int64)

    def points(self, t0: int | None = None, t1: int | None = None) -> LidarPoints:
        """LiDAR points whose own timestamp lies in ``[t0, t1)``."""
        rows = self.scan_table.overlapping(t0, t1)
        if not rows.size:
            return LidarPoints.empty()
        pts = self._read_points(int(self.scan_table.start[rows[0]]), int(self.scan_table.stop[rows[-1]]))
        if t0 is None and t1 is None:
            return pts
        return pts[pts.time_mask(t0, t1)]

    def iter_scans(self, t0: int | None = None, t1: int | None = None) -> Iterator[LidarPoints]:
        """Whole scans (messages) overlapping ``[t0, t1)``, one at a time."""
        for r in self.scan_table.overlapping(t0, t1):
            yield self._read_points(int(self.scan_table.start[r]), int(self.scan_table.stop[r]))

    def close(self) -> None:
        """Release files the reader holds (nothing for in-memory recordings)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def summary(self) -> dict:
        """A JSON-able description (what ``evlcal inspect`` prints)."""
        d = {
            "source": self.source,
            "events": int(self.event_count),
            "scans": int(self.scan_count),
            "points": int(self.point_count),
            "camera": self.camera.to_dict() if self.camera else None,
            "lidar": self.lidar.to_dict(),
            "report": self.report.to_dict(),
        }
        try:
            d["time_range_ns"] = list(self.time_range())
        except RecordingError:
            d["time_range_ns"] = None
        return d


class MemoryRecording(Recording):
    """A recording held in memory (simulator output, zenoh buffers, tests).

    Events are sorted by time on construction if they are not already; points
    must be stored scan after scan (contiguous scan ids).
    """

    def __init__(self, events: EventArray | None = None, points: LidarPoints | None = None, *,
                 camera: CameraModel | None = None, lidar: LidarInfo | None = None,
                 scan_stamps: np.ndarray | None = None, source: str = "memory",
                 report: RecordingReport | None = None):
        events = events if events is not None else EventArray.empty()
        if not events.is_sorted():
            order = np.argsort(events.t, kind="stable")
            events = events[order]
        self._events = events
        self._points = points if points is not None else LidarPoints.empty()
        self.scan_table = ScanTable.from_points(self._points, scan_stamps)
        self.event_count = len(events)
        self.camera = camera
        self.lidar = lidar or LidarInfo()
        self.source = source
        self.report = report or RecordingReport()

    def _event_index(self, t: int) -> int:
        return int(np.searchsorted(self._events.t, t, side="left"))

    def _read_events(self, i0: int, i1: int) -> EventArray:
        return self._events[i0:i1]

    def _read_points(self, i0: int, i1: int) -> LidarPoints:
        return self._points[i0:i1]

    @property
    def all_events(self) -> EventArray:
        return self._events

    @property
    def all_points(self) -> LidarPoints:
        return self._points


class CroppedRecording(Recording):
    """A view of another recording restricted to ``[t0, t1)`` (events by index, scans
    overlapping the interval; :meth:`points` masks per-point times as usual)."""

    def __init__(self, base: Recording, t0: int | None = None, t1: int | None = None):
        lo, hi = base.time_range()
        self.t0 = lo if t0 is None else int(t0)
        self.t1 = hi + 1 if t1 is None else int(t1)
        if self.t1 <= self.t0:
            raise RecordingError(f"time range [{self.t0}, {self.t1}) ns is empty")
        self.base = base
        self._i0 = base._event_index(self.t0)
        self._i1 = base._event_index(self.t1)
        self.event_count = max(0, self._i1 - self._i0)
        rows = base.scan_table.overlapping(self.t0, self.t1)
        bt = base.scan_table
        self.scan_table = ScanTable(bt.start[rows], bt.stop[rows], np.maximum(bt.t_min[rows], self.t0),
                                    np.minimum(bt.t_max[rows], self.t1 - 1), bt.stamp[rows])
        self.camera, self.lidar, self.report = base.camera, base.lidar, base.report
        self.source = f"{base.source} [{self.t0}, {self.t1}) ns"

    @property
    def point_count(self) -> int:
        return int(np.sum(self.scan_table.stop - self.scan_table.start))

    def _event_index(self, t: int) -> int:
        return int(np.clip(self.base._event_index(t), self._i0, self._i1)) - self._i0

    def _read_events(self, i0: int, i1: int) -> EventArray:
        return self.base._read_events(i0 + self._i0, i1 + self._i0)

    def _read_points(self, i0: int, i1: int) -> LidarPoints:
        return self.base._read_points(i0, i1)

    def points(self, t0: int | None = None, t1: int | None = None) -> LidarPoints:
        t0 = self.t0 if t0 is None else max(int(t0), self.t0)
        t1 = self.t1 if t1 is None else min(int(t1), self.t1)
        return super().points(t0, t1)
