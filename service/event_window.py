"""Event windows over the motion stage: where contrast maximisation looks.

A window is a half-open time interval ``[t0, t1)`` (int64 ns) around its centre ``t_k``;
contrast maximisation assumes a constant angular velocity inside it.  Two policies:

* ``"duration"``: every window lasts ``duration_ns``;
* ``"count"``: every window holds about ``count`` events (``count/2`` on each side of
  ``t_k``, located from the recording's event-count index at ``bin_ns`` resolution), and
  its duration is capped at ``max_duration_ns``.

The default ``"auto"`` chooses from the median event rate ``r`` (events/s) over the
motion interval, with ``target_count`` (100 000) events per window:

* ``target_count / r`` between ``min_duration_ns`` (5 ms) and ``max_duration_ns`` (40 ms):
  ``"count"`` with ``target_count``.  The event rate of a rotating camera grows with its
  angular speed, so a fixed count is roughly a fixed image displacement per window: the
  windows shorten when the motion is fast (keeping the constant-velocity assumption valid)
  and the sharpness objective sees the same amount of data in every window;
* fewer events than that (the count would need > 40 ms): ``"duration"`` of
  ``max_duration_ns`` - longer windows would break the constant-velocity assumption;
* more (the count would fit in < 5 ms): ``"duration"`` of ``min_duration_ns``; the
  contrast maximiser subsamples the surplus.

Why 100 000 and 40 ms: on the simulator (DAVIS346, f ~ 230 px, hand-held rotation up to
3 rad/s, ~3 M events/s) the angular-velocity error is set by the image displacement within a
window: 30 000-event (~10 ms) windows gave a 3.5 % median error, 100 000-event (~32 ms) ones
1.3 %; beyond ~40 ms the angular acceleration of hand-held motion (up to ~30 rad/s^2 where
the motion reverses) makes a constant velocity a poor model and the error grows again.

Window centres are spaced ``spacing_ns`` apart (default 50 ms, 20 windows/s), the first
half a nominal window after the start of the interval; windows may overlap when the
spacing is shorter than the duration.  :func:`motion_interval` finds the motion stage
from the event rate when the caller does not know it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import MotionError
from .recording import EventArray, Recording

__all__ = ["EventWindow", "WindowPlan", "plan_windows", "window_events", "motion_interval", "hot_pixels"]

MS = 1_000_000


@dataclass(frozen=True)
class EventWindow:
    """One window: centre ``t_k`` and bounds ``[t0, t1)`` in ns, ``n_events`` (from the index)."""

    t_k: int
    t0: int
    t1: int
    n_events: int

    @property
    def duration_ns(self) -> int:
        return int(self.t1 - self.t0)

    def to_dict(self) -> dict:
        return {"t_k": int(self.t_k), "t0": int(self.t0), "t1": int(self.t1), "n_events": int(self.n_events)}


@dataclass
class WindowPlan:
    """The windows chosen over ``[t_start, t_end)`` and why.

    ``mode`` "duration" or "count"; ``duration_ns`` nominal duration; ``count`` events per
    window in count mode (else None); ``spacing_ns`` between centres; ``rate`` the median
    event rate (events/s) that the automatic choice used; ``reason`` one line.
    """

    mode: str
    duration_ns: int
    count: int | None
    spacing_ns: int
    rate: float
    t_start: int
    t_end: int
    reason: str
    windows: list[EventWindow] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.windows)

    def __iter__(self):
        return iter(self.windows)

    def to_dict(self) -> dict:
        return {"mode": self.mode, "duration_ns": int(self.duration_ns), "count": self.count,
                "spacing_ns": int(self.spacing_ns), "rate": float(self.rate),
                "t_start": int(self.t_start), "t_end": int(self.t_end), "reason": self.reason}


def _positive(name: str, value, minimum=1):
    if value is None:
        return None
    try:
        v = int(value)
    except (TypeError, ValueError):
        raise MotionError(f"window parameter {name} = {value!r} is not an integer") from None
    if v < minimum:
        raise MotionError(f"window parameter {name} = {value!r} must be >= {minimum}")
    return v


def plan_windows(recording: Recording, t_start: int | None = None, t_end: int | None = None, *,
                 mode: str = "auto", duration_ns: int | None = None, count: int | None = None,
                 spacing_ns: int | None = None, target_count: int = 100_000,
                 min_duration_ns: int = 5 * MS, max_duration_ns: int = 40 * MS,
                 bin_ns: int = MS // 2) -> WindowPlan:
    """Windows over ``[t_start, t_end)`` (default: :func:`motion_interval`), see module doc.

    ``mode`` "auto", "duration" (needs or defaults ``duration_ns`` to 20 ms) or "count"
    (needs or defaults ``count`` to ``target_count``).  Reads only the event index.
    """
    if mode not in ("auto", "duration", "count"):
        raise MotionError(f"window mode {mode!r} is not one of auto, duration, count")
    duration_ns = _positive("duration_ns", duration_ns)
    count = _positive("count", count, 100)
    spacing_ns = _positive("spacing_ns", spacing_ns) or 50 * MS
    target_count = _positive("target_count", target_count, 100)
    min_duration_ns = _positive("min_duration_ns", min_duration_ns)
    max_duration_ns = _positive("max_duration_ns", max_duration_ns)
    bin_ns = _positive("bin_ns", bin_ns)
    if min_duration_ns > max_duration_ns:
        raise MotionError(f"min_duration_ns {min_duration_ns} exceeds max_duration_ns {max_duration_ns}")
    if recording.event_count == 0:
        raise MotionError(f"recording {recording.source!r} holds no events: no motion windows")
    if t_start is None or t_end is None:
        m0, m1 = motion_interval(recording)
        t_start = m0 if t_start is None else int(t_start)
        t_end = m1 if t_end is None else int(t_end)
    t_start, t_end = int(t_start), int(t_end)
    if t_end <= t_start:
        raise MotionError(f"motion interval [{t_start}, {t_end}) ns is empty")

    edges_t, counts = recording.event_counts(bin_ns, t_start, t_end)
    span = t_end - t_start
    rate_bins = max(1, (5 * MS) // bin_ns)                       # median over 5 ms bins
    usable = (len(counts) // rate_bins) * rate_bins
    if usable:
        rate = float(np.median(counts[:usable].reshape(-1, rate_bins).sum(1))) / (rate_bins * bin_ns * 1e-9)
    else:
        rate = float(counts.sum()) / (span * 1e-9)
    if rate <= 0:
        raise MotionError(f"no events in the motion interval [{t_start}, {t_end}) ns")

    if mode == "auto":
        need = target_count / rate * 1e9
        if need < min_duration_ns:
            mode, duration_ns, count = "duration", min_duration_ns, None
            reason = (f"dense events ({rate:.3g}/s): {target_count} events fit in {need / MS:.2f} ms, "
                      f"so fixed {min_duration_ns / MS:g} ms windows")
        elif need > max_duration_ns:
            mode, duration_ns, count = "duration", max_duration_ns, None
            reason = (f"sparse events ({rate:.3g}/s): {target_count} events need {need / MS:.1f} ms, "
                      f"so fixed {max_duration_ns / MS:g} ms windows")
        else:
            mode, duration_ns, count = "count", int(need), target_count
            reason = f"event rate {rate:.3g}/s: fixed {target_count} events per window (~{need / MS:.1f} ms)"
    elif mode == "duration":
        duration_ns = duration_ns or 20 * MS
        count = None
        reason = f"fixed duration {duration_ns / MS:g} ms (requested)"
    else:
        count = count or target_count
        duration_ns = int(min(max_duration_ns, count / rate * 1e9))
        reason = f"fixed count {count} events (requested), nominal {duration_ns / MS:.1f} ms at {rate:.3g}/s"

    half = duration_ns // 2
    first, last = t_start + half, t_end - half
    if last < first:
        first = last = t_start + span // 2
    centres = np.arange(first, last + 1, spacing_ns, dtype=np.int64)
    # cumulative event count at bin edges (the index, not the events)
    cum_t = np.concatenate([edges_t, [edges_t[-1] + bin_ns]]) if len(edges_t) else np.array([t_start, t_end])
    cum_n = np.concatenate([[0], np.cumsum(counts)]).astype(np.float64) if len(counts) else np.zeros(2)
    cum_t = cum_t.astype(np.float64)
    if mode == "count":
        c_k = np.interp(centres, cum_t, cum_n)
        lo = _inverse(cum_n, cum_t, c_k - count / 2.0)
        hi = _inverse(cum_n, cum_t, c_k + count / 2.0)
        lo = np.maximum(np.maximum(lo, centres - max_duration_ns / 2), t_start)
        hi = np.minimum(np.minimum(hi, centres + max_duration_ns / 2), t_end)
    else:
        lo = np.maximum(centres - half, t_start).astype(np.float64)
        hi = np.minimum(centres - half + duration_ns, t_end).astype(np.float64)
    t0s = np.floor(lo).astype(np.int64)
    t1s = np.ceil(hi).astype(np.int64)
    n_est = np.rint(np.interp(t1s, cum_t, cum_n) - np.interp(t0s, cum_t, cum_n)).astype(np.int64)
    windows = [EventWindow(int(c), int(a), int(b), int(n)) for c, a, b, n in zip(centres, t0s, t1s, n_est) if b > a]
    return WindowPlan(mode, int(duration_ns), count, int(spacing_ns), rate, t_start, t_end, reason, windows)


def _inverse(cum_n: np.ndarray, cum_t: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Time at which the (non-decreasing) cumulative count reaches ``target``."""
    # make the count strictly increasing so the inverse interpolation is well defined
    strict = cum_n + np.arange(cum_n.shape[0]) * 1e-9
    return np.interp(target, strict, cum_t)


def window_events(recording: Recording, window: EventWindow) -> EventArray:
    """The events of ``window`` (``t0 <= t < t1``)."""
    return recording.events(window.t0, window.t1)


def motion_interval(recording: Recording, bin_ns: int = 10 * MS, rel_threshold: float = 0.05,
                    max_gap_ns: int = 200 * MS) -> tuple[int, int]:
    """The motion stage ``[t0, t1)`` ns from the event rate: bins of ``bin_ns`` whose count
    exceeds ``lo + rel_threshold (hi - lo)`` (``lo``, ``hi`` the 5th / 95th percentile bin
    counts: a still camera sees only noise, a rotating one its scene's edges), runs joined
    across dips of at most ``max_gap_ns`` (hand-held motion slows down where it reverses),
    and the longest joined run returned."""
    if not 0 < rel_threshold < 1:
        raise MotionError(f"rel_threshold = {rel_threshold!r} must lie in (0, 1)")
    starts, counts = recording.event_counts(int(bin_ns))
    if not len(counts) or counts.max() == 0:
        raise MotionError(f"recording {recording.source!r} holds no events: cannot find the motion stage")
    lo, hi = np.percentile(counts, [5, 95])
    above = counts > lo + rel_threshold * (hi - lo)
    padded = np.concatenate([[False], above, [False]])
    runs = np.flatnonzero(np.diff(padded.astype(np.int8))).reshape(-1, 2)     # [start, stop) bins
    if not len(runs):
        raise MotionError(f"recording {recording.source!r}: the event rate never rises above its floor "
                          f"({lo:.0f} events per {bin_ns / MS:g} ms): no motion stage")
    gap_bins = max(0, int(max_gap_ns // bin_ns))
    merged = [list(runs[0])]
    for a, b in runs[1:]:
        if a - merged[-1][1] <= gap_bins:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    merged = np.array(merged)
    j = int(np.argmax(merged[:, 1] - merged[:, 0]))
    a, b = merged[j]
    return int(starts[a]), int(starts[b - 1] + bin_ns)


def hot_pixels(recording: Recording, t0: int | None = None, t1: int | None = None, *, factor: float = 10.0,
               min_count: int = 20, max_events: int = 4_000_000) -> np.ndarray:
    """(height, width) bool mask of hot pixels: pixels whose event count over ``[t0, t1)``
    exceeds ``factor`` times the mean count of the pixels that fired at all, and
    ``min_count``.  Best run over the static stage (default: from the start of the recording
    to the start of :func:`motion_interval`, when that lasts at least 0.2 s; otherwise the
    motion interval), where a still camera sees only noise and hot pixels stand out by
    orders of magnitude.  At most ``max_events`` events are read (the first ones)."""
    cam = recording.camera
    if cam is None:
        raise MotionError(f"recording {recording.source!r} has no camera model: cannot map hot pixels")
    if t0 is None or t1 is None:
        lo, _ = recording.time_range()
        m0, m1 = motion_interval(recording)
        if m0 - lo >= 200 * MS:
            a, b = lo, m0
        else:
            a, b = m0, m1
        t0 = a if t0 is None else int(t0)
        t1 = b if t1 is None else int(t1)
    ev = recording.events(t0, t1)
    if len(ev) > max_events:
        ev = ev[:max_events]
    ok = ev.in_sensor(cam.width, cam.height)
    counts = np.bincount(ev.y[ok].astype(np.intp) * cam.width + ev.x[ok], minlength=cam.width * cam.height)
    active = counts[counts > 0]
    if not active.size:
        return np.zeros((cam.height, cam.width), bool)
    thr = max(float(min_count), factor * float(active.mean()))
    return (counts > thr).reshape(cam.height, cam.width)
