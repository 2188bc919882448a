"""Human-readable description of a recording (``evlcal inspect``)."""

from __future__ import annotations

import numpy as np

from evlcal.service.recording import Recording

__all__ = ["describe", "sparkline"]

_BARS = " ▁▂▃▄▅▆▇█"


def sparkline(values: np.ndarray) -> str:
    """One character per value, scaled to the maximum."""
    v = np.asarray(values, float)
    if not v.size or v.max() <= 0:
        return _BARS[0] * v.size
    idx = np.ceil(v / v.max() * (len(_BARS) - 1)).astype(int)
    return "".join(_BARS[i] for i in idx)


def _fmt_s(ns: int) -> str:
    return f"{ns / 1e9:.3f} s"


def describe(rec: Recording, bins: int = 60) -> str:
    lines = [f"source: {rec.source}"]
    for t in rec.report.topics:
        lines.append(f"  topic {t.get('name')}  [{t.get('type')}]  {t.get('count', '?')} {t.get('unit', 'messages')}")
    try:
        t0, t1 = rec.time_range()
        lines.append(f"time range: {t0} .. {t1} ns  ({_fmt_s(t1 - t0)})")
    except Exception as exc:  # noqa: BLE001 - an empty recording is described, not fatal
        lines.append(f"time range: none ({exc})")
        t0 = t1 = None
    lines.append(f"events: {rec.event_count}")
    if rec.event_count and t0 is not None:
        bin_ns = max(1_000_000, (t1 - t0 + bins) // bins)
        starts, counts = rec.event_counts(bin_ns, t0, t1 + 1)
        rate = counts / (bin_ns / 1e9)
        lines.append(f"  rate over time ({_fmt_s(bin_ns)} bins, max {rate.max() / 1e6:.2f} Mev/s, "
                     f"mean {rec.event_count / max(1e-9, (t1 - t0) / 1e9) / 1e6:.2f} Mev/s):")
        lines.append(f"  |{sparkline(rate)}|")
        # gaps: runs of >= 100 ms without events
        gap_bin = 10_000_000
        s2, c2 = rec.event_counts(gap_bin, t0, t1 + 1)
        empty = np.concatenate([[False], c2 == 0, [False]])
        d = np.diff(empty.astype(np.int8))
        run_starts, run_stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        for a, b in zip(run_starts, run_stops):
            if (b - a) * gap_bin >= 100_000_000:
                lines.append(f"  gap: no events for {_fmt_s((b - a) * gap_bin)} from {s2[a]} ns")
    lines.append(f"lidar: {rec.lidar.name} ({rec.lidar.kind}), deskewable={rec.lidar.deskewable}")
    lines.append(f"  scans: {rec.scan_count}, points: {rec.point_count}")
    if rec.scan_count:
        per = rec.scan_table.stop - rec.scan_table.start
        dur = (rec.scan_table.t_max - rec.scan_table.t_min) / 1e6
        lines.append(f"  points per scan: min {per.min()}, median {int(np.median(per))}, max {per.max()}; "
                     f"scan duration median {np.median(dur):.1f} ms")
        if rec.scan_count > 1:
            period = np.diff(rec.scan_table.stamp) / 1e6
            lines.append(f"  scan period median {np.median(period):.1f} ms")
            if np.any(period < 0):
                lines.append(f"  warning: {int(np.sum(period < 0))} scan stamps go back in time")
    cam = rec.camera
    if cam is None:
        lines.append("camera: none (give --camera FILE.yaml)")
    else:
        lines.append(f"camera: {cam.width}x{cam.height}, fx={cam.fx:.2f} fy={cam.fy:.2f} cx={cam.cx:.2f} "
                     f"cy={cam.cy:.2f}, {cam.distortion} {list(cam.coeffs)}")
    for reason, n in rec.report.dropped.items():
        lines.append(f"dropped: {n} ({reason})")
    for w in rec.report.warnings:
        lines.append(f"warning: {w}")
    return "\n".join(lines)
