"""Benchmark: a 5 M-point static cloud to edges (issue 4: < 5 s on one core).

The cloud is the analytic room of ``tests/edge_scene.py`` sampled by the Avia-like
rosette for ~21 s (5 M points, as a Livox Avia gives in a 20 s static stage), or with
``--lidar spinning32`` by the 32-ring spinning LiDAR (5 M points = 15 s, the same
directions every turn: a ring image).
Threads are limited to one (OpenCV and BLAS).  Prints the timing per step and
appends a line to ``benchmarks/RESULTS.md`` with ``--record``.

    .venv/bin/python benchmarks/bench_edges.py [--points 5000000] [--repeat 3] [--lidar avia] [--record]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

from edge_scene import avia_directions, cast, spinning_directions  # noqa: E402

from evlcal.service.edges import extract_edges  # noqa: E402
from evlcal.service.recording import LidarInfo  # noqa: E402


def make_cloud(n: int, seed: int = 0, lidar: str = "avia"):
    rng = np.random.default_rng(seed)
    xyz = np.empty((n, 3), np.float32)
    refl = np.empty(n, np.float32)
    step = 32768 * 16
    turn = spinning_directions(16) if lidar == "spinning32" else None
    for i in range(0, n, step):
        k = min(step, n - i)
        d = turn[:k] if turn is not None else avia_directions(k, t0_s=i / 240_000.0)
        p, r = cast(np.zeros(3), d, np.deg2rad(0.1), rng, range_sigma=0.02)
        xyz[i:i + k] = p
        refl[i:i + k] = r
    return xyz, refl


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=5_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--lidar", choices=["avia", "spinning32"], default="avia",
                    help="Avia-like rosette (pinhole image) or 32-ring spinning LiDAR (ring image)")
    ap.add_argument("--record", action="store_true", help="append the result to benchmarks/RESULTS.md")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    t = time.perf_counter()
    xyz, refl = make_cloud(a.points, lidar=a.lidar)
    print(f"cloud: {len(xyz)} points, made in {time.perf_counter() - t:.1f} s")
    info = (LidarInfo("avia_like", "solid_state", True, (70.4, 77.2)) if a.lidar == "avia" else
            LidarInfo("spinning32_like", "spinning", True, (360.0, 40.0)))
    times = []
    res = None
    for _ in range(a.repeat):
        t = time.perf_counter()
        res = extract_edges(xyz, refl, info)
        times.append(time.perf_counter() - t)
    best, med = min(times), float(np.median(times))
    m = res.model
    print(f"image {m.kind} {m.width}x{m.height}, {len(res.edges)} edge points {res.edges.counts()}")
    print("steps (last run): " + ", ".join(f"{k} {v:.2f}s" for k, v in res.timings_s.items()))
    print(f"extract_edges: best {best:.2f} s, median {med:.2f} s over {a.repeat} runs (target < 5 s)")
    if a.record:
        load = os.getloadavg()[0]
        stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        steps = ", ".join(f"{k} {v:.2f}" for k, v in res.timings_s.items())
        pattern = "Avia-like rosette" if a.lidar == "avia" else "32-ring spinning LiDAR"
        text = (f"\n## static cloud -> edges (benchmarks/bench_edges.py) — {stamp}; 2 cores, 24 GiB, Debian 12, "
                f"Python 3.11, opencv {cv2.__version__}, numpy {np.__version__}\n\n```\n"
                f"{len(xyz)} points (analytic room, {pattern}) -> {m.kind} {m.width}x{m.height} image, "
                f"{len(res.edges)} edge points\n"
                f"extract_edges, 1 thread: best {best:.2f} s, median {med:.2f} s over {a.repeat} runs "
                f"(target < 5 s); load average {load:.1f}\n"
                f"steps of the last run (s): {steps}\n```\n")
        with open(HERE / "RESULTS.md", "a") as fh:
            fh.write(text)
        print(f"appended to {HERE / 'RESULTS.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
