"""Bag reader speed on one core: ROS 1 bag (and optionally ROS 2 sqlite3 / mcap) against the native file.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_bag_readers.py [--events 10000000] [--seconds 20]
        [--packet-ms 10] [--ros2] [--lz4] [--append]

Writes a synthetic recording (uniform events over 640x480, Livox CustomMsg scans of 1000 points at
10 Hz) with ``write_ros1_bag`` (``dvs_msgs/EventArray``, one message per packet) and ``write_native``,
then times, per file: opening (for a bag: the one indexing pass over all messages), reading all
events with ``events()``, streaming with ``iter_events(1 s)``, a 100 ms window, and ``inspect``'s
``describe``.  Files are freshly written, so they are in the page cache.  ``--append`` adds a dated
section to benchmarks/RESULTS.md.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from evlcal.clients.inspect import describe  # noqa: E402
from evlcal.service.camera import CameraModel  # noqa: E402
from evlcal.service.io import open_recording, write_native  # noqa: E402
from evlcal.service.io.rosbag_writer import write_ros1_bag, write_ros2_bag  # noqa: E402
from evlcal.service.recording import EventArray, LidarPoints, MemoryRecording  # noqa: E402

CAM = CameraModel(640, 480, 553.4, 553.6, 319.7, 237.5, "plumb_bob", (-0.0857, 0.1616, 0.0011, -0.0003))
T0 = 1_700_000_000_000_000_000


def synth(n: int, seconds: float, seed: int = 0) -> MemoryRecording:
    rng = np.random.default_rng(seed)
    dur = int(seconds * 1e9)
    t = T0 + np.sort(rng.integers(0, dur, n))
    ev = EventArray(rng.integers(0, 640, n).astype(np.uint16), rng.integers(0, 480, n).astype(np.uint16), t,
                    rng.choice(np.array([-1, 1], np.int8), n))
    scans, stamps = [], []
    for s in range(int(seconds * 10)):
        st = T0 + s * 100_000_000
        m = 1000
        scans.append(LidarPoints(rng.uniform(-20, 20, (m, 3)).astype(np.float32), rng.integers(0, 256, m),
                                 st + np.sort(rng.integers(0, 100_000_000, m)), s))
        stamps.append(st)
    return MemoryRecording(ev, LidarPoints.concatenate(scans), camera=CAM, scan_stamps=np.array(stamps))


def bench(name: str, path: Path, truth: EventArray) -> list[str]:
    size = sum(f.stat().st_size for f in path.rglob("*")) if path.is_dir() else path.stat().st_size
    t = time.perf_counter()
    rec = open_recording(path)
    t_open = time.perf_counter() - t
    n = rec.event_count
    lines = [f"{name}: {size / 1e6:.0f} MB, open {t_open:.2f} s ({n / t_open / 1e6:.1f} M events/s indexed)"]
    t = time.perf_counter()
    ev = rec.events()
    dt = time.perf_counter() - t
    assert len(ev) == len(truth) and np.array_equal(ev.t, truth.t) and np.array_equal(ev.x, truth.x)
    lines.append(f"  events() all: {dt:.2f} s ({n / dt / 1e6:.1f} M events/s); open + all: "
                 f"{n / (dt + t_open) / 1e6:.1f} M events/s")
    del ev
    t = time.perf_counter()
    m = sum(len(c) for c in rec.iter_events(1_000_000_000))
    dt = time.perf_counter() - t
    lines.append(f"  iter_events(1 s): {dt:.2f} s ({m / dt / 1e6:.1f} M events/s)")
    lo, hi = rec.time_range()
    rng = np.random.default_rng(1)
    starts = rng.integers(lo, hi - 100_000_000, 20)
    t = time.perf_counter()
    k = sum(len(rec.events(int(s), int(s) + 100_000_000)) for s in starts)
    lines.append(f"  100 ms window: {(time.perf_counter() - t) / 20 * 1e3:.1f} ms each (mean {k // 20} events)")
    t = time.perf_counter()
    describe(rec)
    lines.append(f"  inspect (describe): {time.perf_counter() - t:.2f} s")
    if hasattr(rec, "close"):
        rec.close()
    return lines


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--events", type=int, default=10_000_000)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--packet-ms", type=float, default=10.0)
    ap.add_argument("--ros2", action="store_true", help="also ROS 2 sqlite3 and mcap bags")
    ap.add_argument("--lz4", action="store_true", help="also an lz4-compressed ROS 1 bag")
    ap.add_argument("--dir", default=None)
    ap.add_argument("--append", action="store_true")
    a = ap.parse_args()
    rec = synth(a.events, a.seconds)
    truth = rec.all_events
    packet_ns = int(a.packet_ms * 1e6)
    out = [f"{a.events} events over {a.seconds:g} s ({a.events / a.seconds / 1e6:.2f} M events/s of data), "
           f"dvs_msgs/EventArray packets of {a.packet_ms:g} ms "
           f"(~{int(a.events / a.seconds * a.packet_ms / 1000)} events each), "
           f"{rec.scan_count} Livox CustomMsg scans of 1000 points"]
    with tempfile.TemporaryDirectory(dir=a.dir) as d:
        d = Path(d)
        t = time.perf_counter()
        bag = write_ros1_bag(d / "bench.bag", rec, lidar_layout="livox_custom", event_packet_ns=packet_ns)
        out.append(f"write_ros1_bag: {time.perf_counter() - t:.1f} s")
        t = time.perf_counter()
        nat = write_native(d / "bench.h5", rec)
        out.append(f"write_native: {time.perf_counter() - t:.1f} s")
        files = [("native", nat), ("rosbag1", bag)]
        if a.lz4:
            t = time.perf_counter()
            p = write_ros1_bag(d / "bench_lz4.bag", rec, lidar_layout="livox_custom", event_packet_ns=packet_ns,
                               compression="lz4")
            out.append(f"write_ros1_bag(lz4): {time.perf_counter() - t:.1f} s")
            files.append(("rosbag1 lz4", p))
        if a.ros2:
            for storage in ("sqlite3", "mcap"):
                t = time.perf_counter()
                p = write_ros2_bag(d / f"bench_{storage}", rec, storage=storage, lidar_layout="livox_custom",
                                   event_packet_ns=packet_ns)
                out.append(f"write_ros2_bag({storage}): {time.perf_counter() - t:.1f} s")
                files.append((f"rosbag2 {storage}", p))
        del rec
        for name, p in files:
            out += bench(name, p, truth)
    text = "\n".join(out)
    print(text)
    if a.append:
        date = subprocess.run(["date", "-u", "+%Y-%m-%d %H:%M UTC"], capture_output=True, text=True).stdout.strip()
        machine = (f"{os.cpu_count()} cores, Debian 12, Python {platform.python_version()}, "
                   f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}; one process, single-threaded numpy")
        res = Path(__file__).with_name("RESULTS.md")
        with open(res, "a") as f:
            f.write(f"\n## bag readers (benchmarks/bench_bag_readers.py) — {date}; {machine}\n\n"
                    f"Command: `{' '.join(['OMP_NUM_THREADS=1', 'python'] + sys.argv)}`. "
                    "Goals: bag >= 5 M events/s, native >= 50 M events/s. Other engineers' jobs share the 2 cores.\n\n"
                    f"```\n{text}\n```\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
