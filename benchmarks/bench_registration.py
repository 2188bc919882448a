"""Registration time per window: small_gicp vs open3d GICP on the same scans.

Map sizes 1 M and 5 M points (a synthetic room with a box, 5 mm noise); scans of
~24 k points (one 10 Hz Livox Avia message) from known poses.  Reports map
preprocessing time (done once per calibration), per-window registration time
(median of N windows, one thread), and the accuracy against the known poses.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_registration.py [--append]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import platform
import time
from pathlib import Path

import gtsam
import numpy as np

from evlcal.service.registration import RegistrationConfig, StaticMap, register_scan


def room(rng, n_total, sigma=0.005):
    walls = [(0, 4.0), (0, -4.0), (1, 3.0), (1, -3.0), (2, 1.5), (2, -1.5)]
    n = n_total // 7
    parts = []
    for axis, val in walls:
        p = rng.uniform([-4, -3, -1.5], [4, 3, 1.5], (n, 3))
        p[:, axis] = val
        parts.append(p)
    for axis, val in [(0, 1.0), (1, -0.5), (1, 0.5)]:
        p = rng.uniform([1.0, -0.5, -1.5], [2.0, 0.5, 0.0], (n // 3, 3))
        p[:, axis] = val
        parts.append(p)
    P = np.concatenate(parts)
    return P + rng.normal(0, sigma, P.shape)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--windows", type=int, default=10)
    ap.add_argument("--append", action="store_true", help="append the table to benchmarks/RESULTS.md")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    rows = []
    for map_size in (1_000_000, 5_000_000):
        M = room(rng, map_size)
        scans, truths, inits = [], [], []
        for _ in range(args.windows):
            T = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.05, 3)), rng.normal(0, 0.05, 3)).matrix()
            S = room(rng, 24_000)
            scans.append((S - T[:3, 3]) @ T[:3, :3])
            truths.append(T)
            inits.append(T @ gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.02, 3)), rng.normal(0, 0.05, 3)).matrix())
        for backend in ("small_gicp", "open3d"):
            cfg = RegistrationConfig(backend=backend, num_threads=1)
            t0 = time.perf_counter()
            m = StaticMap(M, cfg)
            t_map = time.perf_counter() - t0
            times, rot, trans = [], [], []
            for S, T, init in zip(scans, truths, inits):
                t0 = time.perf_counter()
                pose = register_scan(m, S, init)
                times.append(time.perf_counter() - t0)
                E = gtsam.Pose3(np.linalg.inv(T) @ pose.T_lidar0_lidark)
                rot.append(np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(E.rotation()))))
                trans.append(1000 * np.linalg.norm(E.translation()))
            rows.append((map_size, backend, t_map, 1000 * np.median(times), np.median(rot), np.median(trans)))
            print(f"map {map_size / 1e6:.0f} M  {backend:10s}  map prep {t_map:5.2f} s  per window "
                  f"{1000 * np.median(times):6.1f} ms  rot err {np.median(rot):.4f} deg  trans err {np.median(trans):.2f} mm")
    if args.append:
        lines = [f"\n## Registration per window (bench_registration.py), {_dt.date.today()}\n",
                 f"Machine: {platform.node()}, 2 cores, 24 GiB, {platform.platform()}, Python {platform.python_version()}; "
                 f"one thread; scans of 24 k points; {args.windows} windows per row; synthetic room, 5 mm noise.\n",
                 "| map points | backend | map preprocessing (s) | median per window (ms) | median rot err (deg) | median trans err (mm) |",
                 "|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {r[0] / 1e6:.0f} M | {r[1]} | {r[2]:.2f} | {r[3]:.1f} | {r[4]:.4f} | {r[5]:.2f} |")
        path = Path(__file__).with_name("RESULTS.md")
        with open(path, "a") as f:
            f.write("\n".join(lines) + "\n")
        print(f"appended to {path}")


if __name__ == "__main__":
    main()
