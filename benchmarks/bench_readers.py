"""Reader speed: open, a 100 ms window, the whole file, streaming, and `inspect`, for the native
and the DSEC layouts on a synthetic 60 s / 20 M-event recording.  Run by hand:

    .venv/bin/python benchmarks/bench_readers.py [--events 20000000] [--seconds 60] [--dir /tmp]

Appends nothing by itself; copy the printed block into benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import h5py
import numpy as np

from evlcal.clients.inspect import describe
from evlcal.service.camera import CameraModel
from evlcal.service.io.dsec import DsecRecording
from evlcal.service.io.native import NativeRecording, NativeWriter
from evlcal.service.recording import EventArray

CAM = CameraModel(640, 480, 553.4, 553.6, 319.7, 237.5, "plumb_bob", (-0.0857, 0.1616, 0.0011, -0.0003))


def synth_chunks(n, seconds, seed=0, parts=20):
    rng = np.random.default_rng(seed)
    dur_us = int(seconds * 1e6)
    per = n // parts
    for i in range(parts):
        lo, hi = i * dur_us // parts, (i + 1) * dur_us // parts
        t = np.sort(rng.integers(lo, hi, per)).astype(np.int64)
        yield (rng.integers(0, 640, per).astype(np.uint16), rng.integers(0, 480, per).astype(np.uint16), t,
               rng.integers(0, 2, per).astype(np.uint8))


def write_files(d: Path, n, seconds):
    nat, dsec = d / "bench_native.h5", d / "bench_dsec.h5"
    t_off = 1_650_000_000_000_000
    with NativeWriter(nat, camera=CAM) as w, h5py.File(dsec, "w") as f:
        g = f.create_group("events")
        ds = {c: g.create_dataset(c, shape=(0,), maxshape=(None,), dtype=dt, chunks=(1 << 16,))
              for c, dt in (("x", "u2"), ("y", "u2"), ("t", "u4"), ("p", "u1"))}
        pos, ts = 0, []
        for x, y, t, p in synth_chunks(n, seconds):
            w.append_events(EventArray(x, y, (t + t_off) * 1000, p))
            for c, v in zip("xytp", (x, y, t.astype(np.uint32), p)):
                ds[c].resize(pos + len(v), axis=0)
                ds[c][pos:] = v
            pos += len(x)
            ts.append(t[:: max(1, len(t) // 100000)])
        f["t_offset"] = np.int64(t_off)
        tt = ds["t"]
        edges = 1000 * np.arange(int(tt[pos - 1]) // 1000 + 1)
        # index built in pieces from the file itself
        idx = np.empty(edges.size, np.uint64)
        step, k = 1 << 22, 0
        for i0 in range(0, pos, step):
            c = tt[i0:i0 + step].astype(np.int64)
            hi = int(np.searchsorted(edges, c[-1], side="right"))
            idx[k:hi] = i0 + np.searchsorted(c, edges[k:hi])
            k = hi
        idx[k:] = pos
        f["ms_to_idx"] = idx
    return nat, dsec


def timed(fn, repeat=1):
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def bench(name, opener, path):
    lines = []
    dt, rec = timed(lambda: opener(path))
    lines.append(f"{name}: open {dt * 1e3:.1f} ms ({rec.event_count} events, {os.path.getsize(path) / 1e6:.0f} MB)")
    lo, hi = rec.time_range()
    rng = np.random.default_rng(1)
    starts = rng.integers(lo, hi - 100_000_000, 20)
    t = time.perf_counter()
    n = sum(len(rec.events(int(s), int(s) + 100_000_000)) for s in starts)
    lines.append(f"  100 ms window: {(time.perf_counter() - t) / 20 * 1e3:.2f} ms each (mean {n // 20} events)")
    dt, ev = timed(lambda: rec.events())
    lines.append(f"  whole file: {dt:.2f} s ({len(ev) / dt / 1e6:.1f} M events/s)")
    del ev
    t = time.perf_counter()
    n = sum(len(c) for c in rec.iter_events(1_000_000_000))
    dt = time.perf_counter() - t
    lines.append(f"  iter_events(1 s): {dt:.2f} s ({n / dt / 1e6:.1f} M events/s)")
    dt, _ = timed(lambda: describe(rec))
    lines.append(f"  inspect (describe): {dt:.2f} s")
    rec.close()
    return lines


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--events", type=int, default=20_000_000)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--dir", default="/tmp")
    a = ap.parse_args()
    d = Path(a.dir)
    t = time.perf_counter()
    nat, dsec = write_files(d, a.events, a.seconds)
    print(f"wrote both files in {time.perf_counter() - t:.1f} s")
    out = bench("native", NativeRecording, nat) + bench("dsec", lambda p: DsecRecording(p, camera=CAM), dsec)
    print("\n".join(out))
    nat.unlink()
    dsec.unlink()


if __name__ == "__main__":
    main()
