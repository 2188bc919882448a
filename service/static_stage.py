"""The static stage: find when the rig stood still, and accumulate the static cloud P_s.

Paper section III-B / Fig. 3: the rig is held still for a while (``t0 .. t1``) so the
LiDAR can build a dense cloud, then moved.  While still, an event camera sees
(almost) only noise, so its event rate is low; and consecutive LiDAR scans agree.
This module finds such intervals from the data, so the user does not type
timestamps, lets the user override the choice, and accumulates the LiDAR points of
the chosen interval into a :class:`StaticCloud`.

Detection, on a grid of time bins (``bin_ns``, default 50 ms):

* **events**: the event rate per bin, split in two classes by Otsu's threshold on
  ``log10(rate)``.  If the classes differ by at least ``rate_ratio`` (default 5x),
  bins of the low class are "still".  If the rate is unimodal, events cannot tell
  (the recording is all still or all moving) and the LiDAR decides alone.
* **LiDAR**: every scan is binned into a coarse azimuth/elevation grid
  (``cell_deg``, default 1 deg) holding the mean range per cell; two consecutive scans
  *agree* when at most ``max_changed_fraction`` of the cells both observe change range
  by more than ``max(change_tol_m, change_tol_rel * range)``.  A scan is still when it
  agrees with its predecessor (and, when the events cannot tell, with its successor
  too); a bin is still when every scan overlapping it is.
* a bin is static when both tests say so (a test without data abstains); runs of
  static bins, shrunk by ``margin_ns`` on both ends, at least ``min_duration_s`` long,
  are the static intervals.

Frames and units: timestamps are int64 ns, half-open ``[t0, t1)``; points stay in
the LiDAR frame (metres), which is also the static frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import RecordingError
from .recording import LidarInfo, Recording

__all__ = [
    "StaticInterval",
    "StaticDetection",
    "StaticCloud",
    "detect_static_intervals",
    "find_static_interval",
    "accumulate_static_cloud",
    "scan_disagreement",
    "start_static_edges",
    "EdgesJob",
]


@dataclass(frozen=True)
class StaticInterval:
    """A time interval ``[t0_ns, t1_ns)`` during which the rig stood still.

    ``source`` is ``"detected"`` or ``"user"``.  ``event_rate_hz`` is the mean event
    rate inside (None without events); ``moving_event_rate_hz`` the median rate of the
    bins judged moving (None if none); ``scan_changed_fraction`` the median changed-cell
    fraction between consecutive scans inside (None with fewer than two scans);
    ``n_scans`` the number of LiDAR scans overlapping the interval; ``warnings``
    one-line remarks (e.g. a user interval that does not look still).
    """

    t0_ns: int
    t1_ns: int
    source: str = "detected"
    event_rate_hz: float | None = None
    moving_event_rate_hz: float | None = None
    scan_changed_fraction: float | None = None
    n_scans: int = 0
    warnings: tuple[str, ...] = ()

    @property
    def duration_s(self) -> float:
        return (self.t1_ns - self.t0_ns) * 1e-9

    def to_dict(self) -> dict:
        return {"t0_ns": int(self.t0_ns), "t1_ns": int(self.t1_ns), "duration_s": self.duration_s,
                "source": self.source, "event_rate_hz": self.event_rate_hz,
                "moving_event_rate_hz": self.moving_event_rate_hz,
                "scan_changed_fraction": self.scan_changed_fraction, "n_scans": int(self.n_scans),
                "warnings": list(self.warnings)}


@dataclass
class StaticDetection:
    """Everything the detector looked at, for reports and plots.

    ``bin_start_ns`` (B,) bin starts; ``event_rate_hz`` (B,) events per second per bin
    (NaN where the bin lies outside the event stream); ``event_still`` / ``lidar_still``
    (B,) verdicts per bin (True where a test abstains); ``rate_threshold_hz`` the Otsu
    split (None when the rate is unimodal or absent); ``scan_t_mid_ns`` / ``scan_changed``
    per scan (NaN for the first); ``intervals`` the static intervals, in time order.
    """

    bin_ns: int
    bin_start_ns: np.ndarray
    event_rate_hz: np.ndarray
    event_still: np.ndarray
    lidar_still: np.ndarray
    rate_threshold_hz: float | None
    scan_t_mid_ns: np.ndarray
    scan_changed: np.ndarray
    intervals: list[StaticInterval] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def longest(self) -> StaticInterval | None:
        if not self.intervals:
            return None
        return max(self.intervals, key=lambda iv: iv.t1_ns - iv.t0_ns)


@dataclass
class StaticCloud:
    """The static cloud P_s: LiDAR points of a static interval, in the LiDAR frame.

    ``xyz`` (N,3) float32 metres; ``reflectivity`` (N,) float32 0-255;
    ``interval`` where it came from; ``lidar`` the sensor description;
    ``n_scans`` scans read; ``n_dropped`` points dropped (non-finite, too close, or
    subsampled away to respect ``max_points``).
    """

    xyz: np.ndarray
    reflectivity: np.ndarray
    interval: StaticInterval | None = None
    lidar: LidarInfo = LidarInfo()
    n_scans: int = 0
    n_dropped: int = 0

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def nbytes(self) -> int:
        return int(self.xyz.nbytes + self.reflectivity.nbytes)


# ---------------------------------------------------------------- scan agreement ----

_SCAN_MAX_POINTS = 30_000  # scan_disagreement compares at most this many points of each scan


def _cell_ranges(xyz: np.ndarray, cell_rad: float, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean range per occupied azimuth/elevation cell: ``(cell_ids sorted, mean_range)``."""
    if xyz.shape[0] > max_points:
        step = int(np.ceil(xyz.shape[0] / max_points))
        xyz = xyz[::step]
    xyz = xyz.astype(np.float64, copy=False)
    r = np.sqrt(np.einsum("ij,ij->i", xyz, xyz))
    ok = np.isfinite(r) & (r > 0.1)
    xyz, r = xyz[ok], r[ok]
    if not r.size:
        return np.empty(0, np.int64), np.empty(0)
    az = np.arctan2(xyz[:, 1], xyz[:, 0]) + np.pi                   # [0, 2 pi]
    el = np.arcsin(np.clip(xyz[:, 2] / r, -1.0, 1.0)) + np.pi / 2   # [0, pi]
    n_az = int(np.ceil(2 * np.pi / cell_rad))
    n_el = int(np.ceil(np.pi / cell_rad)) + 1
    cell = np.minimum((el / cell_rad).astype(np.int64), n_el - 1) * n_az + \
        np.minimum((az / cell_rad).astype(np.int64), n_az - 1)
    # counts and range sums on the dense grid (O(N), no sort; the sums in point order as np.unique's
    # inverse index summed them, so the means are the same to the last bit)
    cnt = np.bincount(cell, minlength=n_el * n_az)
    ids = np.flatnonzero(cnt)
    return ids, np.bincount(cell, weights=r, minlength=n_el * n_az)[ids] / cnt[ids]


def scan_disagreement(xyz_a: np.ndarray, xyz_b: np.ndarray, *, cell_deg: float = 1.0,
                      change_tol_m: float = 0.05, change_tol_rel: float = 0.02,
                      max_points: int = _SCAN_MAX_POINTS) -> float:
    """Fraction of commonly observed coarse cells whose mean range differs between two scans.

    Both scans are (N,3) points in the LiDAR frame (metres).  A cell of ``cell_deg``
    in azimuth and elevation *changes* when its mean range differs by more than
    ``max(change_tol_m, change_tol_rel * range)``.  Returns NaN when the scans share
    fewer than 20 cells (nothing to compare).
    """
    cell = np.deg2rad(cell_deg)
    return _cells_disagreement(_cell_ranges(np.asarray(xyz_a), cell, max_points),
                               _cell_ranges(np.asarray(xyz_b), cell, max_points), change_tol_m, change_tol_rel)


def _cells_disagreement(cells_a, cells_b, change_tol_m: float, change_tol_rel: float) -> float:
    """:func:`scan_disagreement` of two scans' :func:`_cell_ranges`."""
    (ia, ra), (ib, rb) = cells_a, cells_b
    common, pa, pb = np.intersect1d(ia, ib, assume_unique=True, return_indices=True)
    if common.size < 20:
        return float("nan")
    a, b = ra[pa], rb[pb]
    tol = np.maximum(change_tol_m, change_tol_rel * np.minimum(a, b))
    return float(np.mean(np.abs(a - b) > tol))


# ---------------------------------------------------------------- detection ---------

def _otsu_threshold(values: np.ndarray) -> float:
    """Otsu's threshold of a 1-D sample (maximises the between-class variance)."""
    v = np.sort(values)
    n = v.size
    csum = np.cumsum(v)
    k = np.arange(1, n)                      # class 0 = v[:k], class 1 = v[k:]
    m0 = csum[k - 1] / k
    m1 = (csum[-1] - csum[k - 1]) / (n - k)
    between = k * (n - k) * (m0 - m1) ** 2
    best = int(np.argmax(between))
    return float(0.5 * (v[best] + v[best + 1]))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop), ...]`` of the True runs of a boolean array (stop exclusive)."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def _event_sensor_pixels(rec: Recording) -> int:
    if rec.camera is not None:
        return int(rec.camera.width * rec.camera.height)
    return 0


def detect_static_intervals(rec: Recording, *, bin_ns: int = 50_000_000, min_duration_s: float = 0.5,
                            margin_ns: int | None = None, rate_ratio: float = 5.0,
                            cell_deg: float = 1.0, change_tol_m: float = 0.05, change_tol_rel: float = 0.02,
                            max_changed_fraction: float = 0.15, use_events: bool = True,
                            use_lidar: bool = True) -> StaticDetection:
    """Find the intervals during which the rig stood still (see the module doc).

    ``rec`` any :class:`Recording`; ``bin_ns`` the time grid (ns); ``min_duration_s``
    the shortest interval reported; ``margin_ns`` trimmed from both ends of every run
    (default one bin, so the first bin of motion is never inside).  Returns a
    :class:`StaticDetection`; its ``intervals`` may be empty.
    """
    if bin_ns <= 0:
        raise RecordingError(f"bin_ns must be positive, got {bin_ns}")
    if min_duration_s < 0:
        raise RecordingError(f"min_duration_s must be >= 0, got {min_duration_s}")
    if not (0.0 < max_changed_fraction < 1.0):
        raise RecordingError(f"max_changed_fraction must be in (0, 1), got {max_changed_fraction}")
    margin_ns = bin_ns if margin_ns is None else int(margin_ns)
    lo, hi = rec.time_range()
    n_bins = max(1, int(np.ceil((hi + 1 - lo) / bin_ns)))
    starts = lo + np.arange(n_bins, dtype=np.int64) * bin_ns
    warnings: list[str] = []

    # -- events
    rate = np.full(n_bins, np.nan)
    event_still = np.ones(n_bins, bool)
    threshold = None
    moving_rate = None
    if use_events and rec.event_count:
        _, counts = rec.event_counts(bin_ns, lo, int(starts[-1]) + bin_ns)
        e_lo, e_hi = rec._event_time_bounds()
        inside = (starts + bin_ns > e_lo) & (starts <= e_hi)
        rate[inside] = counts[:n_bins][inside] / (bin_ns * 1e-9)
        # bins partly outside the stream are not representative
        full = inside & (starts >= e_lo) & (starts + bin_ns <= e_hi + 1)
        use = full if full.sum() >= 4 else inside
        logr = np.log10(rate[use] + 1.0)
        if logr.size >= 4 and np.ptp(logr) > 0:
            thr = _otsu_threshold(logr)
            low, high = logr[logr <= thr], logr[logr > thr]
            if high.size and low.size and np.mean(high) - np.mean(low) >= np.log10(rate_ratio):
                threshold = float(10 ** thr - 1.0)
                event_still = ~(rate > threshold)       # NaN (outside the stream) abstains
                moving_rate = float(np.median(10 ** high - 1.0))
        if threshold is None:
            npx = _event_sensor_pixels(rec)
            per_px = f" ({np.nanmedian(rate) / npx:.3g} Hz per pixel)" if npx else ""
            warnings.append(f"event rate is unimodal (median {np.nanmedian(rate):.3g} Hz{per_px}): "
                            "events cannot tell still from moving, the LiDAR decides")
    elif use_events:
        warnings.append("recording holds no events: stillness judged from the LiDAR alone")

    # -- LiDAR
    lidar_still = np.ones(n_bins, bool)
    tab = rec.scan_table
    n_scans = len(tab)
    changed = np.full(n_scans, np.nan)
    if use_lidar and n_scans >= 2:
        # each scan's cells once (scan_disagreement of consecutive pairs made every scan's twice) and
        # counted without a sort: detect_static_intervals on the office 3 s + 4 s (70 scans) 0.31 -> 0.18 s
        # CPU (best of 3, load 3.3), the same changed fractions and interval to the last bit
        prev = None
        cell = np.deg2rad(cell_deg)
        for k, scan in enumerate(rec.iter_scans()):
            cells = _cell_ranges(scan.xyz[scan.finite()], cell, _SCAN_MAX_POINTS)
            if prev is not None:
                changed[k] = _cells_disagreement(prev, cells, change_tol_m, change_tol_rel)
            prev = cells
        agree = ~(changed > max_changed_fraction)            # NaN (nothing to compare) abstains
        # a scan is still when it agrees with the previous one (the first: with the next).
        # The scan in which motion begins may still look like its predecessor: when the
        # event rate guards the onset that is fine; when the LiDAR decides alone, a scan
        # must also agree with the next one.
        still_scan = agree.copy()
        still_scan[0] = agree[1]
        if threshold is None:
            still_scan &= np.concatenate([agree[1:], [True]])
        moving = np.flatnonzero(~still_scan)
        if moving.size:
            b0 = np.clip((tab.t_min[moving] - lo) // bin_ns, 0, n_bins - 1)
            b1 = np.clip((tab.t_max[moving] - lo) // bin_ns, 0, n_bins - 1)
            diff = np.zeros(n_bins + 1, np.int64)
            np.add.at(diff, b0, 1)
            np.add.at(diff, b1 + 1, -1)
            lidar_still = np.cumsum(diff[:-1]) == 0
    elif use_lidar:
        warnings.append(f"recording holds {n_scans} LiDAR scan(s): stillness judged from the events alone")
    if threshold is None and not (use_lidar and n_scans >= 2):
        warnings.append("neither a bimodal event rate nor two LiDAR scans: no static interval can be found")
        event_still[:] = False

    still = event_still & lidar_still
    intervals = []
    scan_mid = ((tab.t_min + tab.t_max) // 2).astype(np.int64) if n_scans else np.empty(0, np.int64)
    for b0, b1 in _runs(still):
        t0 = int(starts[b0]) + margin_ns
        t1 = min(int(starts[b1 - 1]) + bin_ns, hi + 1) - margin_ns
        if t1 - t0 < min_duration_s * 1e9 or t1 <= t0:
            continue
        intervals.append(_describe(rec, t0, t1, "detected", rate, starts, bin_ns, moving_rate,
                                   changed, scan_mid, ()))
    if not intervals:
        warnings.append("no static interval of at least %.2f s found" % min_duration_s)
    return StaticDetection(bin_ns=int(bin_ns), bin_start_ns=starts, event_rate_hz=rate,
                           event_still=event_still, lidar_still=lidar_still, rate_threshold_hz=threshold,
                           scan_t_mid_ns=scan_mid, scan_changed=changed, intervals=intervals,
                           warnings=warnings)


def _describe(rec, t0, t1, source, rate, starts, bin_ns, moving_rate, changed, scan_mid, warns) -> StaticInterval:
    inside = (starts >= t0) & (starts + bin_ns <= t1) & np.isfinite(rate)
    ev_rate = None
    if rec.event_count:
        n = len(rec.events(t0, t1)) if not inside.any() else None
        ev_rate = float(np.mean(rate[inside])) if n is None else n / ((t1 - t0) * 1e-9)
    scans = rec.scan_table.overlapping(t0, t1)
    ch = changed[scans[1:]] if scans.size > 1 else np.empty(0)
    ch = ch[np.isfinite(ch)]
    return StaticInterval(t0_ns=int(t0), t1_ns=int(t1), source=source, event_rate_hz=ev_rate,
                          moving_event_rate_hz=moving_rate,
                          scan_changed_fraction=float(np.median(ch)) if ch.size else None,
                          n_scans=int(scans.size), warnings=tuple(warns))


def find_static_interval(rec: Recording, override: tuple[int, int] | None = None,
                         **detect_kwargs) -> StaticInterval:
    """The static interval to use: the user's ``override`` ``(t0_ns, t1_ns)`` if given,
    else the longest detected one.

    An override is checked against the recording (inside its time range, non-empty,
    at least one LiDAR scan) and described with the same statistics; if the detector
    finds it not still, the returned interval carries a warning but is used as given.
    Raises :class:`RecordingError` when nothing static is found (the message says what
    the detector saw and how to override).
    """
    lo, hi = rec.time_range()
    if override is not None:
        try:
            t0, t1 = (int(v) for v in override)
        except (TypeError, ValueError):
            raise RecordingError(f"static interval override must be (t0_ns, t1_ns), got {override!r}") from None
        if t1 <= t0:
            raise RecordingError(f"static interval override [{t0}, {t1}) ns is empty (t1 <= t0)")
        if t1 <= lo or t0 > hi:
            raise RecordingError(f"static interval override [{t0}, {t1}) ns lies outside the recording "
                                 f"{rec.source!r} time range [{lo}, {hi}] ns")
        t0, t1 = max(t0, lo), min(t1, hi + 1)
        if not rec.scan_table.overlapping(t0, t1).size:
            raise RecordingError(f"static interval override [{t0}, {t1}) ns holds no LiDAR scan")
        det = detect_static_intervals(rec, **detect_kwargs)
        warns = []
        bins = (det.bin_start_ns >= t0) & (det.bin_start_ns + det.bin_ns <= t1)
        if bins.any():
            moving = ~(det.event_still[bins] & det.lidar_still[bins])
            if moving.mean() > 0.1:
                warns.append(f"{100 * moving.mean():.0f}% of the user's static interval looks like motion "
                             "(event rate or scan disagreement); using it as given")
        return _describe(rec, t0, t1, "user", det.event_rate_hz, det.bin_start_ns, det.bin_ns,
                         None, det.scan_changed, det.scan_t_mid_ns, warns)
    det = detect_static_intervals(rec, **detect_kwargs)
    best = det.longest
    if best is None:
        raise RecordingError(f"no static interval found in {rec.source!r} "
                             f"({'; '.join(det.warnings)}); give one explicitly (t0, t1)")
    return best


# ---------------------------------------------------------------- accumulation ------

def accumulate_static_cloud(rec: Recording, interval: StaticInterval | tuple[int, int], *,
                            max_points: int = 10_000_000, min_range_m: float = 0.1,
                            seed: int = 0) -> StaticCloud:
    """Accumulate the LiDAR points of ``interval`` into the static cloud P_s.

    Points are read scan by scan into preallocated float32 arrays (16 bytes per kept
    point; no list of scans is ever concatenated), keeping those whose own time lies
    in ``[t0, t1)``, whose coordinates are finite and whose range exceeds
    ``min_range_m`` (drivers report no-return as the origin).  If the interval holds
    more than ``max_points`` points, each scan is subsampled at the same random rate
    (``seed``) so the cloud keeps an even density and never exceeds ``max_points``.
    """
    if isinstance(interval, StaticInterval):
        t0, t1 = interval.t0_ns, interval.t1_ns
    else:
        t0, t1 = (int(v) for v in interval)
        interval = StaticInterval(t0, t1, source="user")
    if t1 <= t0:
        raise RecordingError(f"static interval [{t0}, {t1}) ns is empty")
    if max_points <= 0:
        raise RecordingError(f"max_points must be positive, got {max_points}")
    tab = rec.scan_table
    rows = tab.overlapping(t0, t1)
    if not rows.size:
        raise RecordingError(f"no LiDAR scan in the static interval [{t0}, {t1}) ns of {rec.source!r}")
    total = int(np.sum(tab.stop[rows] - tab.start[rows]))
    keep_rate = 1.0
    if total > max_points:
        # a hair under max_points / total so the random draw (sd ~ sqrt(n)) stays under the cap
        keep_rate = max_points / total * (1.0 - 4.0 / np.sqrt(max_points))
    cap = min(total, int(max_points))
    xyz = np.empty((cap, 3), np.float32)
    refl = np.empty(cap, np.float32)
    rng = np.random.default_rng(seed)
    n = 0
    dropped = 0
    min_r2 = float(min_range_m) ** 2
    for scan in rec.iter_scans(t0, t1):
        p = scan.xyz
        in_win = (scan.t >= t0) & (scan.t < t1)
        m = in_win & np.isfinite(p).all(axis=1) & np.isfinite(scan.reflectivity)
        m &= np.einsum("ij,ij->i", p, p) > min_r2
        if keep_rate < 1.0:
            m &= rng.random(m.shape[0]) < keep_rate
        idx = np.flatnonzero(m)[:cap - n]
        k = idx.size
        xyz[n:n + k] = p[idx]
        refl[n:n + k] = scan.reflectivity[idx]
        n += k
        dropped += int(in_win.sum()) - k
    if n == 0:
        raise RecordingError(f"the static interval [{t0}, {t1}) ns of {rec.source!r} holds no valid LiDAR point")
    # shrink without a second full-size copy when it is cheap; otherwise a view
    xyz_out = xyz[:n] if n > 0.9 * cap else xyz[:n].copy()
    refl_out = refl[:n] if n > 0.9 * cap else refl[:n].copy()
    return StaticCloud(xyz=xyz_out, reflectivity=refl_out, interval=interval, lidar=rec.lidar,
                       n_scans=int(rows.size), n_dropped=int(max(dropped, 0)))


# ---------------------------------------------------------------- edges, in the helper ----

class EdgesJob:
    """The static stage's edges under way (:func:`start_static_edges`): ``interval``, the static
    cloud ``cloud`` (here already) and the edge extraction, done by whichever process is free for
    it first: the helper after the work it was given before, or this process (:meth:`take_here`)."""

    def __init__(self, interval: StaticInterval, cloud: StaticCloud, ex=None, fut=None, claim=None):
        self.interval, self.cloud, self._ex, self._fut, self._claim = interval, cloud, ex, fut, claim
        self._res = self._exc = None
        self.where = None  # "here" or "helper" once known
        self._helper_done = False
        if fut is not None and claim is not None:
            fut.add_done_callback(self._done)

    def _done(self, _fut) -> None:
        """The helper has run (or skipped, or lost) the task: its claim file is no longer needed."""
        self._helper_done = True
        self._claim.release()

    def _extract_here(self) -> None:
        from .edges import extract_edges

        c = self.cloud
        try:
            self._res = extract_edges(c.xyz, c.reflectivity, c.lidar)
        except Exception as exc:  # noqa: BLE001 - raised by result(), after the caller's own work
            self._exc = exc
        self.where = "here"

    def take_here(self) -> None:
        """Extract the edges here now unless the helper has started on them (it then skips them):
        for this process's free time, e.g. after its own share of contrast maximisation while the
        helper still solves its share."""
        if self._res is not None or self._exc is not None or self._helper_done:
            return
        if self._fut is None or self._claim is None or self._claim.take():
            self._extract_here()

    def result(self):
        """The :class:`~evlcal.service.edges.StaticEdges` (what ``edges.static_edges(rec, found=interval)``
        gives); extracted here when there is no helper or it was lost.  Errors of the extraction itself
        (``EdgeError``) are raised here."""
        from . import parallel
        from .edges import StaticEdges

        if self._res is None and self._exc is None:
            res = None
            if self._fut is not None:
                try:
                    res = parallel.result(self._ex, self._fut)
                except parallel.HelperLost:
                    res = None
            if res is None:
                self._extract_here()
            else:
                self._res, self.where = res, "helper"
        if self._exc is not None:
            raise self._exc
        return StaticEdges(self.interval, self.cloud, self._res)

    def cancel(self) -> None:
        """Drop the helper's extraction when it has not started."""
        if self._fut is not None:
            self._fut.cancel()
            if self._claim is not None:
                self._claim.take()  # a queued task then skips it


def start_static_edges(rec: Recording, interval: StaticInterval, workers: int = 1, *,
                       max_points: int = 10_000_000) -> EdgesJob:
    """Accumulate the static cloud P_s of ``interval`` here and send the edge extraction
    (:func:`evlcal.service.edges.extract_edges`, default parameters) to the helper process when
    ``workers`` > 1 (:mod:`.parallel`): it runs there after the work sent before (the motion
    stage's contrast maximisation) unless this process takes it back first (:meth:`EdgesJob.take_here`,
    when it is free before the helper).  The result is that of :func:`evlcal.service.edges.static_edges`
    with ``found=interval`` (the same function on the same points, wherever it runs).

    Office 3 s + 4 s (696 k static points): the extraction takes 0.34-0.41 s CPU; sending the points
    costs ~4 ms (10 MB), the result ~3 MB."""
    from . import parallel
    from .edges import extract_edges

    cloud = accumulate_static_cloud(rec, interval, max_points=max_points)
    exs = parallel.helpers(1) if int(workers) > 1 else []
    if not exs:
        return EdgesJob(interval, cloud)
    claim = parallel.Claim()
    fut = parallel.submit(exs[0], parallel.run_claimed, claim, extract_edges, cloud.xyz, cloud.reflectivity,
                          cloud.lidar)
    if fut is None:
        return EdgesJob(interval, cloud)
    return EdgesJob(interval, cloud, exs[0], fut, claim)
