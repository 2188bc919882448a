"""Replay any :class:`~evlcal.service.recording.Recording` to the service over zenoh.

Data goes out in the order a live rig would publish it: the camera info first,
then, window by window (``window_ms`` of data time), every LiDAR scan whose last
point lies before the window's end, then the window's events.  ``rate`` 1.0
paces publication to the data clock (2.0 = twice as fast); ``None`` (``max``)
sends as fast as the service accepts (BLOCK congestion control: nothing is lost
to speed).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from evlcal.service.errors import ServiceError
from evlcal.service.recording import Recording

from .sdk import Rig

__all__ = ["replay", "parse_rate", "wait_accepted"]


def wait_accepted(rig: Rig, stats: dict, timeout: float = 60.0) -> None:
    """Until the service reports that it holds everything :func:`replay` sent (``stats``), or
    raise :class:`ServiceError` when it rejected something or ``timeout`` (s) passed.  Call it
    before closing the session: a put() returns before zenoh has transmitted the message, and
    what is still queued when the session closes is lost."""
    deadline = time.monotonic() + timeout
    while True:
        st = rig.status()
        acc = st["buffer"]["accepted"]
        if acc["events"] >= stats["events"] and acc["scans"] >= stats["scans"]:
            return
        if st["rejected"] or time.monotonic() > deadline:
            raise ServiceError(f"rig {rig.rig_id!r}: the service accepted {acc['events']} of {stats['events']} events "
                               f"and {acc['scans']} of {stats['scans']} scans (rejected: {st['rejected']})")
        time.sleep(0.01)


def parse_rate(text: str | float | None) -> float | None:
    """``"max"`` -> None, else a positive float (``"1.0"``, ``2``)."""
    if text is None or (isinstance(text, str) and text.strip().lower() == "max"):
        return None
    try:
        r = float(text)
    except (TypeError, ValueError):
        raise ServiceError(f"--rate must be a positive number or 'max', got {text!r}") from None
    if not (r > 0 and np.isfinite(r)):
        raise ServiceError(f"--rate must be a positive number or 'max', got {text!r}")
    return r


def replay(recording: Recording, rig: Rig, *, rate: float | None = 1.0, window_ms: float = 20.0,
           t0: int | None = None, t1: int | None = None, progress: bool = True) -> dict:
    """Stream ``recording`` (optionally only ``[t0, t1)`` ns) to ``rig``; returns counts sent and
    the wall time.  ``rate`` None = maximum speed."""
    from tqdm import tqdm

    if window_ms <= 0:
        raise ServiceError(f"window_ms must be positive, got {window_ms}")
    lo, hi = recording.time_range()
    lo = lo if t0 is None else max(lo, int(t0))
    hi = hi + 1 if t1 is None else min(hi + 1, int(t1))
    win = int(window_ms * 1e6)
    stats = {"events": 0, "event_packets": 0, "scans": 0, "points": 0, "camera_info": 0}
    if recording.camera is not None:
        rig.send_camera_info(recording.camera, recording.lidar)
        stats["camera_info"] = 1
    table = recording.scan_table
    rows = table.overlapping(lo, hi)
    rows = rows[np.argsort(table.t_max[rows], kind="stable")]  # publication order: when the scan ended
    next_row = 0
    span_s = max(hi - lo, 1) / 1e9
    bar = tqdm(total=round(span_s, 3), file=sys.stderr, disable=not progress, unit="s", desc=f"replay {rig.rig_id}",
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/{total:.2f} s data [{elapsed}]")
    wall0 = time.monotonic()
    try:
        for a in range(lo, hi, win):  # one iteration per window, not per event
            b = min(a + win, hi)
            while next_row < len(rows) and table.t_max[rows[next_row]] < b:
                r = int(rows[next_row])
                pts = recording._read_points(int(table.start[r]), int(table.stop[r]))
                pts = pts[pts.time_mask(lo, hi)] if (t0 is not None or t1 is not None) else pts
                if len(pts):
                    rig.send_scan(pts, stamp=int(table.stamp[r]), scan_id=int(pts.scan[0]))
                    stats["scans"] += 1
                    stats["points"] += len(pts)
                next_row += 1
            ev = recording.events(a, b)
            if rate is not None:
                delay = wall0 + (b - lo) / 1e9 / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            if len(ev):
                stats["event_packets"] += rig.send_events(ev, *(recording.camera.width, recording.camera.height)
                                                          if recording.camera else (None, None))
                stats["events"] += len(ev)
            bar.n = round((b - lo) / 1e9, 3)
            bar.refresh()
    finally:
        bar.close()
    stats["wall_s"] = time.monotonic() - wall0
    return stats
