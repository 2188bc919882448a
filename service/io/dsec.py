"""Reader of event-camera HDF5 files in the DSEC and M3ED layouts (events only, no LiDAR).

Layouts (all times in the file are integer microseconds):

* **DSEC** ``events.h5``: ``/events/x``, ``/events/y`` (uint16 raw pixels), ``/events/t``
  (uint32 µs relative to ``/t_offset``), ``/events/p`` (uint8 0/1), root ``/t_offset``
  (int64 µs) and root ``/ms_to_idx`` (uint64; entry ``k`` is the index of the first
  event with ``t >= k`` ms).  Real DSEC files are Blosc-compressed: reading them
  needs the ``hdf5plugin`` package, which is imported when installed.
* **M3ED** ``*_data.h5``: ``/prophesee/left/{x, y, t, p}`` (uint16, uint16, int64 µs,
  int8 0/1) with ``/prophesee/left/ms_map_idx`` (same meaning as ``ms_to_idx``, no
  offset) and Kalibr-style intrinsics in ``/prophesee/left/calib`` (``intrinsics``,
  ``distortion_model``, ``distortion_coeffs``, ``resolution``), used when no camera is
  given.  ``group="prophesee/right"`` reads the right camera.  Its LiDAR (raw Ouster
  packets) is not decoded.

The reader is lazy: opening reads only the millisecond index; a time window costs
two index look-ups (a bounded binary search inside one millisecond) and one
contiguous slice per column.  Times become absolute int64 ns,
``(t_offset + t) * 1000``; polarity 0/1 becomes -1/+1.

Bad data: missing datasets, columns of different lengths, a non-monotonic index or
polarities other than 0/1 raise :class:`ReaderError` naming the file, dataset and
value.  Events outside the camera's sensor are dropped and counted in
``report.dropped["events_outside_sensor"]`` (counted once per event, as the events
are read); events going back in time are reported in ``report.warnings``.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from ..camera import CameraModel
from ..errors import CameraModelError, ReaderError
from ..recording import EventArray, LidarInfo, LidarPoints, Recording, RecordingReport, ScanTable

try:  # registers the Blosc / Zstd / LZ4 ... HDF5 filters DSEC files use
    import hdf5plugin  # noqa: F401
except ImportError:  # pragma: no cover - depends on the environment
    hdf5plugin = None

__all__ = ["DsecRecording", "LAYOUTS"]

LAYOUTS = ("dsec", "m3ed", "generic")
_COLUMNS = ("x", "y", "t", "p")
_FILTER_NAMES = {32001: "blosc", 32004: "lz4", 32008: "bitshuffle", 32015: "zstd", 32016: "blosc2",
                 32013: "zfp", 307: "bzip2"}
_SEARCH_READ = 1 << 16     # below this many candidates, one slice read and a searchsorted
_WARN_BACKWARDS = 3        # backwards-time warnings kept per file


class _Coverage:
    """Disjoint half-open index intervals already seen (so drops are counted once)."""

    def __init__(self):
        self._iv: list[list[int]] = []

    def claim(self, i0: int, i1: int) -> list[tuple[int, int]]:
        """Mark ``[i0, i1)`` seen; return its sub-ranges that were not seen before."""
        new, cur = [], i0
        for a, b in self._iv:
            if b <= cur or a >= i1:
                continue
            if a > cur:
                new.append((cur, a))
            cur = max(cur, b)
        if cur < i1:
            new.append((cur, i1))
        merged = []
        for a, b in sorted(self._iv + [[i0, i1]]):
            if merged and a <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        self._iv = merged
        return new


def _decode(v):
    if isinstance(v, np.ndarray) and v.shape == ():
        v = v[()]
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    return v


class DsecRecording(Recording):
    """Lazy events-only recording of a DSEC / M3ED events HDF5 file.

    ``camera`` (a :class:`CameraModel` or a camera YAML path) gives the intrinsics
    and the sensor size; without it an M3ED file's ``calib`` group is used, else the
    recording has no camera (a warning says so).  ``group`` picks the events group
    (default: ``events`` for DSEC, ``prophesee/left`` for M3ED).
    """

    def __init__(self, path: str | Path, camera: CameraModel | str | Path | None = None, *,
                 group: str | None = None):
        self.path = Path(path)
        self.report = RecordingReport()
        try:
            self._f = h5py.File(self.path, "r")
        except (OSError, ValueError) as exc:
            raise ReaderError(f"{self.path}: cannot open as HDF5 ({exc})") from None
        try:
            self._open(camera, group)
        except BaseException:
            self._f.close()
            raise

    # ---- opening -------------------------------------------------------------------------------------------
    def _where(self, name: str) -> str:
        return f"{self.path}: dataset /{name.lstrip('/')}"

    def _find_group(self, group: str | None) -> tuple[str, str]:
        f = self._f
        if group is not None:
            g = group.strip("/")
            if g not in f or not isinstance(f[g], h5py.Group):
                raise ReaderError(f"{self.path}: no group /{g} (top-level: {', '.join(f.keys())})")
            return g, ("dsec" if g == "events" else "m3ed" if g.startswith("prophesee/") else "generic")
        if "events" in f and isinstance(f["events"], h5py.Group):
            return "events", "dsec"
        for g in ("prophesee/left", "prophesee/right"):
            if g in f and isinstance(f[g], h5py.Group) and "t" in f[g]:
                return g, "m3ed"
        found: list[str] = []

        def visit(name, obj):
            if isinstance(obj, h5py.Group) and all(c in obj for c in _COLUMNS):
                found.append(name)

        f.visititems(visit)
        if found:
            self.report.warn(f"{self.path}: no /events or /prophesee/left group; reading events from /{found[0]}")
            return found[0], "generic"
        raise ReaderError(f"{self.path}: no events found: expected DSEC /events/{{x,y,t,p}} or M3ED "
                          f"/prophesee/left/{{x,y,t,p}} (top-level: {', '.join(f.keys()) or 'nothing'})")

    def _check_filters(self, name: str, ds: h5py.Dataset) -> None:
        plist = ds.id.get_create_plist()
        for i in range(plist.get_nfilters()):
            code = plist.get_filter(i)[0]
            if not h5py.h5z.filter_avail(code):
                label = _FILTER_NAMES.get(code, f"id {code}")
                raise ReaderError(f"{self._where(name)} is compressed with HDF5 filter {label} ({code}), which is not "
                                  f"available here: install it with 'pip install hdf5plugin'")

    def _open(self, camera, group) -> None:
        f = self._f
        g, layout = self._find_group(group)
        self.layout, self.group = layout, g
        cols = {}
        for c in _COLUMNS:
            name = f"{g}/{c}"
            if name not in f:
                raise ReaderError(f"{self.path}: missing dataset /{name} (group /{g} has: "
                                  f"{', '.join(f[g].keys()) or 'nothing'})")
            ds = f[name]
            if not isinstance(ds, h5py.Dataset) or ds.ndim != 1:
                shape = getattr(ds, "shape", "a group")
                raise ReaderError(f"{self._where(name)} must be one-dimensional, got {shape}")
            kind = ds.dtype.kind
            if kind not in "iub":
                raise ReaderError(f"{self._where(name)} must hold integers, got dtype {ds.dtype}")
            self._check_filters(name, ds)
            cols[c] = ds
        n = cols["t"].shape[0]
        for c in _COLUMNS:
            if cols[c].shape[0] != n:
                raise ReaderError(f"{self._where(f'{g}/{c}')} has {cols[c].shape[0]} values but /{g}/t has {n}")
        self._ev = cols
        self.event_count = int(n)

        # time offset (µs)
        self._t_offset = 0
        off_name = next((k for k in ("t_offset", f"{g}/t_offset") if k in f), None)
        if off_name is not None:
            try:
                self._t_offset = int(np.asarray(f[off_name][()]).reshape(-1)[0])
            except (TypeError, ValueError, IndexError):
                raise ReaderError(f"{self._where(off_name)} must be one integer (µs), got {f[off_name][()]!r}") from None
        elif layout == "dsec":
            self.report.warn(f"{self.path}: no /t_offset dataset; times taken as absolute microseconds")

        # millisecond index
        idx_name = next((k for k in ("ms_to_idx", f"{g}/ms_to_idx", f"{g}/ms_map_idx") if k in f), None)
        if idx_name is None:
            self.report.warn(f"{self.path}: no ms_to_idx / ms_map_idx index; built one by reading /{g}/t")
            self._ms = self._build_index()
            self._ms_name = "(built)"
        else:
            ds = f[idx_name]
            if not isinstance(ds, h5py.Dataset) or ds.ndim != 1 or ds.dtype.kind not in "iu":
                raise ReaderError(f"{self._where(idx_name)} must be a 1-D integer index, got "
                                  f"{getattr(ds, 'shape', 'a group')} {getattr(ds, 'dtype', '')}")
            ms = ds[:].astype(np.int64)
            self._ms_name = idx_name
            if ms.size and (ms[0] < 0 or ms[-1] > n):
                bad = int(np.flatnonzero((ms < 0) | (ms > n))[0])
                raise ReaderError(f"{self._where(idx_name)}[{bad}] = {ms[bad]} is outside the {n} events")
            dec = np.flatnonzero(np.diff(ms) < 0)
            if dec.size:
                k = int(dec[0])
                raise ReaderError(f"{self._where(idx_name)} goes backwards: [{k}] = {ms[k]}, [{k + 1}] = {ms[k + 1]}")
            self._ms = ms
        self._t_rel_first = int(cols["t"][0]) if n else 0
        self._t_rel_last = int(cols["t"][n - 1]) if n else 0
        if n and self._t_rel_last < self._t_rel_first:
            self.report.warn(f"{self._where(f'{g}/t')} goes back in time: first t={self._t_rel_first} µs, "
                             f"last t={self._t_rel_last} µs")
        if idx_name is not None:
            self._check_index_samples()

        # camera
        if camera is not None and not isinstance(camera, CameraModel):
            from .camera_yaml import load_camera_yaml

            camera = load_camera_yaml(camera)
        if camera is None and f"{g}/calib" in f:
            camera = self._camera_from_calib(f"{g}/calib")
        self.camera = camera
        if camera is None:
            self.report.warn(f"{self.path}: no camera intrinsics in the file; give --camera FILE.yaml "
                             f"(DSEC ships them in calibration/cam_to_cam.yaml); events are not checked "
                             f"against the sensor size")
        self._coverage = _Coverage()
        self._backwards_seen = 0

        self.lidar = LidarInfo()
        z = np.empty(0, np.int64)
        self.scan_table = ScanTable(z, z.copy(), z.copy(), z.copy(), z.copy())
        if "ouster" in f:
            self.report.warn(f"{self.path}: the /ouster LiDAR packets are not decoded; events only")
        self.source = f"{self.path} ({layout} events /{g})"
        self.report.topics = [{"name": f"/{g}", "type": layout, "count": self.event_count, "unit": "events"}]

    def _build_index(self) -> np.ndarray:
        t = self._ev["t"]
        n = self.event_count
        if not n:
            return np.zeros(1, np.int64)
        last = int(t[n - 1])
        edges = 1000 * np.arange(last // 1000 + 1, dtype=np.int64)
        out = np.empty(edges.shape[0], np.int64)
        pos, step = 0, 1 << 22
        for i0 in range(0, n, step):
            tt = t[i0:i0 + step].astype(np.int64)
            hi = int(np.searchsorted(edges, tt[-1], side="right"))
            out[pos:hi] = i0 + np.searchsorted(tt, edges[pos:hi], side="left")
            pos = max(pos, hi)
        out[pos:] = n
        return out

    def _check_index_samples(self, samples: int = 12) -> None:
        """Spot-check the index against the times at a few milliseconds (a few tiny reads)."""
        ms, n, t = self._ms, self.event_count, self._ev["t"]
        if not ms.size or not n:
            return
        for k in np.unique(np.linspace(0, ms.size - 1, min(samples, ms.size)).astype(np.int64)):
            i, edge = int(ms[k]), 1000 * int(k)
            after_ok = i >= n or int(t[i]) >= edge
            before_ok = i == 0 or int(t[i - 1]) < edge
            if not (after_ok and before_ok):
                ti = int(t[min(i, n - 1)])
                raise ReaderError(f"{self._where(self._ms_name)}[{k}] = {i} disagrees with /{self.group}/t "
                                  f"(t[{min(i, n - 1)}] = {ti} µs, expected the first event at >= {edge} µs)")

    def _camera_from_calib(self, name: str) -> CameraModel | None:
        c = self._f[name]
        try:
            intr = np.asarray(c["intrinsics"][()], float).ravel()
            res = np.asarray(c["resolution"][()]).ravel()
            model = str(_decode(c["distortion_model"][()])) if "distortion_model" in c else "none"
            coeffs = tuple(np.asarray(c["distortion_coeffs"][()], float).ravel()) if "distortion_coeffs" in c else ()
            if intr.size != 4 or res.size != 2:
                raise ReaderError(f"{self.path}: /{name}: intrinsics {intr.tolist()} / resolution {res.tolist()} "
                                  f"must have 4 / 2 values")
            return CameraModel(int(res[0]), int(res[1]), intr[0], intr[1], intr[2], intr[3], model, coeffs)
        except KeyError as exc:
            self.report.warn(f"{self.path}: /{name} lacks {exc.args[0]!r}; no camera from the file")
            return None
        except CameraModelError as exc:
            raise ReaderError(f"{self.path}: /{name}: {exc}") from None

    # ---- life cycle ----------------------------------------------------------------------------------------------
    def close(self) -> None:
        self._f.close()


    # ---- Recording primitives --------------------------------------------------------------------------------------
    @property
    def t_offset_us(self) -> int:
        """The file's time offset in microseconds (0 when it has none)."""
        return self._t_offset

    def _event_time_bounds(self):
        if not self.event_count:
            return None
        return (self._t_offset + self._t_rel_first) * 1000, (self._t_offset + self._t_rel_last) * 1000

    def _search(self, lo: int, hi: int, u: int) -> int:
        """First index in ``[lo, hi)`` with relative time >= ``u`` µs (``hi`` if none); t sorted there."""
        t = self._ev["t"]
        while hi - lo > _SEARCH_READ:
            mid = (lo + hi) // 2
            if int(t[mid]) < u:
                lo = mid + 1
            else:
                hi = mid
        if hi <= lo:
            return lo
        return lo + int(np.searchsorted(t[lo:hi].astype(np.int64), u, side="left"))

    def _event_index(self, t: int) -> int:
        n = self.event_count
        if not n:
            return 0
        u = -(-int(t) // 1000) - self._t_offset  # first relative µs time that is >= t ns
        if u <= self._t_rel_first:
            return 0
        if u > self._t_rel_last:
            return n
        ms = self._ms
        k = u // 1000
        if k < 0:  # negative relative times (only in generic layouts): before the index's first entry
            lo, hi = 0, (int(ms[0]) if ms.size else n)
        elif k < ms.size:
            lo = int(ms[k])
            hi = int(ms[k + 1]) if k + 1 < ms.size else n
        else:
            lo, hi = (int(ms[-1]) if ms.size else 0), n
        return self._search(lo, hi, u)

    def _read_events(self, i0: int, i1: int) -> EventArray:
        g = self.group
        x = self._ev["x"][i0:i1]
        y = self._ev["y"][i0:i1]
        t = self._ev["t"][i0:i1].astype(np.int64)
        p = self._ev["p"][i0:i1]
        if t.size > 1:
            back = np.flatnonzero(np.diff(t) < 0)
            if back.size and self._backwards_seen < _WARN_BACKWARDS:
                j = int(back[0])
                self._backwards_seen += 1
                self.report.warn(f"{self._where(f'{g}/t')} goes back in time at index {i0 + j + 1}: "
                                 f"t={t[j]} then t={t[j + 1]} µs ({back.size} such steps in events [{i0}, {i1}))")
        if p.dtype.kind != "b":
            bad = (p != 0) & (p != 1) & (p != -1)
            if bad.any():
                j = int(np.flatnonzero(bad)[0])
                raise ReaderError(f"{self._where(f'{g}/p')}[{i0 + j}] = {p[j]}: polarity must be 0 or 1")
        pol = np.where(p > 0, 1, -1).astype(np.int8)
        keep = None
        cam = self.camera
        if cam is not None:
            keep = (x >= 0) & (x < cam.width) & (y >= 0) & (y < cam.height)
        elif x.dtype.itemsize > 2 or y.dtype.itemsize > 2 or x.dtype.kind == "i" or y.dtype.kind == "i":
            keep = (x >= 0) & (x <= 65535) & (y >= 0) & (y <= 65535)  # what fits the uint16 raw-pixel columns
        if keep is not None and not keep.all():
            outside = ~keep
            dropped = sum(int(outside[a - i0:b - i0].sum()) for a, b in self._coverage.claim(i0, i1))
            self.report.drop("events_outside_sensor", dropped)
            x, y, t, pol = x[keep], y[keep], t[keep], pol[keep]
        t = (t + self._t_offset) * 1000
        return EventArray(x, y, t, pol)

    def _read_points(self, i0: int, i1: int) -> LidarPoints:
        return LidarPoints.empty()
