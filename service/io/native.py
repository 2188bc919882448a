"""evlcal's native single-file HDF5 recording format (``docs/native-format.md``).

Written by ``evlcal simulate`` and ``evlcal convert``; the fastest to read.
Events are stored as uncompressed, chunked column datasets with a
millisecond index, so a time window is found with two small reads and read
with one contiguous slice per column.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from ..camera import CameraModel
from ..errors import ReaderError
from ..recording import EventArray, LidarInfo, LidarPoints, Recording, RecordingReport, ScanTable

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "NativeWriter", "NativeRecording", "write_native", "is_native", "native_path", "open_kept"]

FORMAT_NAME = "evlcal-native"
FORMAT_VERSION = 1
INDEX_STEP_NS = 1_000_000  # one index entry per millisecond
_CHUNK = 1 << 18
_INDEX_BUILD_EVENTS = 1 << 22  # events read at a time while building the ms index in close()

_EVENT_COLUMNS = {"x": np.uint16, "y": np.uint16, "t": np.int64, "p": np.int8}
_POINT_COLUMNS = {"reflectivity": np.float32, "t": np.int64, "scan": np.int32}
_SCAN_COLUMNS = ("start", "stop", "t_min", "t_max", "stamp")


def is_native(path: str | Path) -> bool:
    """True when ``path`` is an HDF5 file in evlcal's native format."""
    try:
        with h5py.File(path, "r") as f:
            return f.attrs.get("format") == FORMAT_NAME
    except (OSError, ValueError):
        return False


class NativeWriter:
    """Streaming writer: append event chunks and LiDAR scans in time order, then ``close()``.

    Events must arrive sorted by time (across calls too); a chunk that goes back in
    time raises :class:`ReaderError` naming the timestamps, and nothing already
    written is lost.
    """

    def __init__(self, path: str | Path, *, camera: CameraModel | None, lidar: LidarInfo | None = None,
                 source: str = "", extra: dict | None = None):
        self.path = Path(path)
        self._f = h5py.File(self.path, "w")
        self._f.attrs["format"] = FORMAT_NAME
        self._f.attrs["version"] = FORMAT_VERSION
        self._f.attrs["source"] = source
        self._f.attrs["camera_json"] = json.dumps(camera.to_dict() if camera else None)
        self._f.attrs["lidar_json"] = json.dumps((lidar or LidarInfo()).to_dict())
        self._f.attrs["extra_json"] = json.dumps(extra or {})
        ev = self._f.create_group("events")
        for name, dt in _EVENT_COLUMNS.items():
            ev.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dt, chunks=(_CHUNK,))
        li = self._f.create_group("lidar")
        li.create_dataset("xyz", shape=(0, 3), maxshape=(None, 3), dtype=np.float32, chunks=(_CHUNK // 4, 3))
        for name, dt in _POINT_COLUMNS.items():
            li.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dt, chunks=(_CHUNK // 4,))
        self._n_events = 0
        self._n_points = 0
        self._last_t: int | None = None
        self._scans: dict[str, list[int]] = {k: [] for k in _SCAN_COLUMNS}
        self._closed = False

    @staticmethod
    def _append(ds, values, n0):
        n = values.shape[0]
        ds.resize(n0 + n, axis=0)
        ds[n0:n0 + n] = values

    def append_events(self, events: EventArray) -> None:
        if not len(events):
            return
        if not events.is_sorted():
            bad = int(np.flatnonzero(np.diff(events.t) < 0)[0])
            raise ReaderError(f"{self.path}: events go back in time inside a chunk: t={events.t[bad]} then "
                              f"t={events.t[bad + 1]} ns")
        if self._last_t is not None and events.t[0] < self._last_t:
            raise ReaderError(f"{self.path}: event chunk starts at t={events.t[0]} ns, before the previous "
                              f"chunk's last event t={self._last_t} ns")
        ev = self._f["events"]
        for name in _EVENT_COLUMNS:
            self._append(ev[name], getattr(events, name), self._n_events)
        self._n_events += len(events)
        self._last_t = int(events.t[-1])

    def append_scan(self, points: LidarPoints, stamp: int | None = None) -> None:
        """Append one scan; its points get the next scan id."""
        n = len(points)
        if not n:
            return
        sid = len(self._scans["start"])
        li = self._f["lidar"]
        self._append(li["xyz"], points.xyz, self._n_points)
        self._append(li["reflectivity"], points.reflectivity, self._n_points)
        self._append(li["t"], points.t, self._n_points)
        self._append(li["scan"], np.full(n, sid, np.int32), self._n_points)
        self._scans["start"].append(self._n_points)
        self._scans["stop"].append(self._n_points + n)
        self._scans["t_min"].append(int(points.t.min()))
        self._scans["t_max"].append(int(points.t.max()))
        self._scans["stamp"].append(int(points.t.min() if stamp is None else stamp))
        self._n_points += n

    def close(self) -> None:
        if self._closed:
            return
        ev = self._f["events"]
        t = ev["t"]
        if self._n_events:
            t0 = int(t[0])
            t_last = int(t[self._n_events - 1])
            edges = t0 + INDEX_STEP_NS * np.arange((t_last - t0) // INDEX_STEP_NS + 2, dtype=np.int64)
            idx = np.empty(edges.shape[0], np.int64)
            # searchsorted chunk by chunk so the index is built without loading all times at once
            step = _INDEX_BUILD_EVENTS
            pos = 0
            for i0 in range(0, self._n_events, step):
                tt = t[i0:i0 + step]
                hi = int(np.searchsorted(edges, tt[-1], side="right"))
                idx[pos:hi] = i0 + np.searchsorted(tt, edges[pos:hi], side="left")
                pos = hi
            idx[pos:] = self._n_events
            ev.attrs["index_t0"] = t0
        else:
            idx = np.zeros(1, np.int64)
            ev.attrs["index_t0"] = 0
        ev.attrs["index_step_ns"] = INDEX_STEP_NS
        ev.create_dataset("ms_to_idx", data=idx)
        sc = self._f["lidar"].create_group("scans")
        for k in _SCAN_COLUMNS:
            sc.create_dataset(k, data=np.asarray(self._scans[k], np.int64))
        self._f.close()
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None and not self._closed:
            # keep what was written (a valid file) but say it stops early; readers warn
            self._f.attrs["incomplete"] = f"{exc_type.__name__}: {exc}"[:500]
        self.close()


def write_native(path: str | Path, recording: Recording, *, chunk_ns: int = 1_000_000_000, extra: dict | None = None) -> Path:
    """Write any :class:`Recording` to the native format, streaming chunk by chunk."""
    with NativeWriter(path, camera=recording.camera, lidar=recording.lidar, source=recording.source,
                      extra=extra) as w:
        for chunk in recording.iter_events(chunk_ns):
            w.append_events(chunk)
        table = recording.scan_table
        for i, scan in enumerate(recording.iter_scans()):
            w.append_scan(scan, int(table.stamp[i]))
    return Path(path)


class NativeRecording(Recording):
    """Lazy reader of a native file: nothing but the indices is loaded up front."""

    def __init__(self, path: str | Path, camera: CameraModel | None = None):
        self.path = Path(path)
        try:
            self._f = h5py.File(self.path, "r")
        except (OSError, ValueError) as exc:
            raise ReaderError(f"{self.path}: cannot open as HDF5 ({exc})") from None
        try:
            self._init_from_file(camera)
        except BaseException:
            self._f.close()
            raise

    def _init_from_file(self, camera: CameraModel | None) -> None:
        a = self._f.attrs
        if a.get("format") != FORMAT_NAME:
            raise ReaderError(f"{self.path}: not an evlcal native file (format attribute {a.get('format')!r})")
        if int(a.get("version", -1)) > FORMAT_VERSION:
            raise ReaderError(f"{self.path}: native format version {a.get('version')} is newer than this "
                              f"evlcal reads ({FORMAT_VERSION})")
        required = ([f"events/{k}" for k in (*_EVENT_COLUMNS, "ms_to_idx")] + ["lidar/xyz"]
                    + [f"lidar/{k}" for k in _POINT_COLUMNS] + [f"lidar/scans/{k}" for k in _SCAN_COLUMNS])
        missing = [name for name in required if name not in self._f]
        if missing:
            raise ReaderError(f"{self.path}: native file lacks /{missing[0]}"
                              f"{f' (and {len(missing) - 1} more)' if len(missing) > 1 else ''} "
                              f"(truncated, or written by a writer that was not closed?)")
        try:
            self._ev = {k: self._f["events"][k] for k in _EVENT_COLUMNS}
            self._ms_to_idx = self._f["events"]["ms_to_idx"][:]
            self._index_t0 = int(self._f["events"].attrs["index_t0"])
            self._index_step = int(self._f["events"].attrs["index_step_ns"])
            li = self._f["lidar"]
            self._pt = {"xyz": li["xyz"], **{k: li[k] for k in _POINT_COLUMNS}}
            sc = li["scans"]
            self.scan_table = ScanTable(*(sc[k][:].astype(np.int64) for k in _SCAN_COLUMNS))
        except KeyError as exc:
            raise ReaderError(f"{self.path}: native file lacks {exc.args[0]!r} (truncated or not closed?)") from None
        cam = self._json_attr("camera_json", "null")
        self.camera = camera or (CameraModel.from_dict(cam) if cam else None)
        self.lidar = LidarInfo.from_dict(self._json_attr("lidar_json", "{}"))
        self.extra = self._json_attr("extra_json", "{}")
        self.source = f"{self.path} (native; {a.get('source', '')})"
        self.event_count = int(self._ev["t"].shape[0])
        self.report = RecordingReport(topics=[
            {"name": "/events", "type": "native", "count": self.event_count, "unit": "events"},
            {"name": "/lidar", "type": "native", "count": len(self.scan_table), "unit": "scans"}])
        if "incomplete" in a:
            self.report.warn(f"{self.path}: incomplete recording, the writer stopped on an error: {a['incomplete']}")

    def _json_attr(self, name: str, default: str):
        raw = self._f.attrs.get(name, default)
        try:
            return json.loads(raw)
        except (TypeError, ValueError):
            raise ReaderError(f"{self.path}: attribute {name!r} is not valid JSON: {str(raw)[:80]!r}") from None

    def close(self) -> None:
        self._f.close()


    def _event_time_bounds(self):
        if not self.event_count:
            return None
        return int(self._ev["t"][0]), int(self._ev["t"][self.event_count - 1])

    def _event_index(self, t: int) -> int:
        k = (t - self._index_t0) // self._index_step
        if t <= self._index_t0:
            return 0
        if k >= self._ms_to_idx.shape[0] - 1:
            return self.event_count
        lo, hi = int(self._ms_to_idx[k]), int(self._ms_to_idx[k + 1])
        if hi <= lo:
            return lo
        return lo + int(np.searchsorted(self._ev["t"][lo:hi], t, side="left"))

    def _read_events(self, i0: int, i1: int) -> EventArray:
        return EventArray(*(self._ev[k][i0:i1] for k in ("x", "y", "t", "p")))

    def _read_event_times(self, i0: int, i1: int) -> np.ndarray:
        return np.asarray(self._ev["t"][i0:i1], np.int64)

    def _read_points(self, i0: int, i1: int) -> LidarPoints:
        return LidarPoints(self._pt["xyz"][i0:i1], self._pt["reflectivity"][i0:i1], self._pt["t"][i0:i1],
                           self._pt["scan"][i0:i1])


def native_path(recording) -> str | None:
    """The file of ``recording`` when it is a native file read as it is (a :class:`NativeRecording`,
    not a cropped or wrapped view of one), else None: another process can then read the same data
    from the file itself (the helper processes of :mod:`evlcal.service.parallel`)."""
    return str(recording.path) if type(recording) is NativeRecording else None


def open_kept(path: str, keep: dict) -> NativeRecording | None:
    """The native file ``path`` opened once and kept in ``keep`` (a long-lived process's own dict, e.g.
    a helper's :func:`evlcal.service.parallel.helper_state`) while the file is unchanged (its size and
    modification time; a changed or different file closes the kept one); None when it cannot be opened.
    The helper processes read a calibration's events and LiDAR windows through it."""
    import os

    from ..errors import EvlcalError

    try:
        st = os.stat(path)
    except OSError:
        return None
    stamp = (str(path), st.st_size, st.st_mtime_ns)
    got = keep.get("native_file")
    if got is not None and got[0] == stamp:
        return got[1]
    if got is not None:
        got[1].close()
        keep.pop("native_file", None)
    try:
        rec = NativeRecording(path)
    except (OSError, EvlcalError):
        return None
    keep["native_file"] = (stamp, rec)
    return rec
