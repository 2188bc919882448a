"""Speed of the factor graph (factors/): run by hand, append the printed lines to RESULTS.md.

    .venv/bin/python benchmarks/bench_factors.py

Measures (synthetic line scene of tests/factor_scene.py, start 2 deg / 5 cm off):
* linearising one PointToEdgeFactor of N rows (robust Cauchy, Scalar reweighting; N = 80 is a
  window of the calibrator's 3 px rounds, ~3850 rows over 48 windows) and one HandEyeFactor;
* a batch solve (Levenberg-Marquardt + Marginals + observability) for K windows;
* iSAM2: mean time to add one window (update + 3 relinearisation updates).
"""

from __future__ import annotations

import os
import sys
import time

import gtsam
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from factor_scene import INTR, make_scene, perturb, pose_error  # noqa: E402

from evlcal.factors import (  # noqa: E402
    X_KEY,
    CalibrationGraph,
    GraphOptions,
    IncrementalCalibrationGraph,
    PointToEdgeFactor,
    lidar_key,
)


def _best(f, repeat=5):
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return min(ts)


def bench_linearize():
    rng = np.random.default_rng(0)
    for n in (80, 500, 2000, 10000):
        pc = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(1, 8, n)]
        X = gtsam.Pose3.Expmap(0.3 * rng.normal(size=6))
        L = gtsam.Pose3.Expmap(0.3 * rng.normal(size=6))
        P = np.array([L.compose(X).transformFrom(p) for p in pc])
        ang = rng.uniform(0, np.pi, n)
        f = PointToEdgeFactor(X_KEY, lidar_key(0), P, rng.uniform(0, 640, (n, 2)), np.c_[np.cos(ang), np.sin(ang)], INTR)
        v = gtsam.Values()
        v.insert(X_KEY, X)
        v.insert(lidar_key(0), L)
        t = _best(lambda: [f.factor.linearize(v) for _ in range(20)]) / 20
        print(f"point_to_edge linearize N={n}: {t * 1e3:.3f} ms")
    from evlcal.factors import HandEyeFactor, rotation_key

    X = gtsam.Pose3.Expmap(0.3 * rng.normal(size=6))
    L = gtsam.Pose3.Expmap(0.3 * rng.normal(size=6))
    R = gtsam.Rot3.Expmap(0.3 * rng.normal(size=3))
    f = HandEyeFactor(X_KEY, lidar_key(0), rotation_key(0), sigma_rad=2e-3)
    v = gtsam.Values()
    v.insert(X_KEY, X)
    v.insert(lidar_key(0), L)
    v.insert(rotation_key(0), R)
    t = _best(lambda: [f.factor.linearize(v) for _ in range(200)]) / 200
    print(f"hand_eye linearize: {t * 1e3:.3f} ms")


def bench_solve():
    for k, lines, per in ((10, 30, 12), (10, 100, 25), (40, 100, 25)):
        scene = make_scene(1, n_windows=k, n_lines=lines, pts_per_line=per)
        X0 = perturb(scene.X, np.random.default_rng(2), 2.0, 0.05)
        g = CalibrationGraph(INTR, GraphOptions(sigma_px=0.5))
        for w in scene.windows:
            g.add_window(w)
        npts = sum(len(w.points) for w in scene.windows)
        t = time.perf_counter()
        sol = g.solve(X0)
        _ = sol.observability  # Marginals + observability are computed on first read: timed as before
        dt = time.perf_counter() - t
        er, et, _ = pose_error(scene.X, sol.X)
        print(f"batch solve K={k} windows, {npts} rows: {dt * 1e3:.0f} ms ({sol.iterations} LM iterations, "
              f"error {er:.4f} deg / {et * 1e3:.2f} mm)")
        t = time.perf_counter()
        inc = IncrementalCalibrationGraph(INTR, X0, GraphOptions(sigma_px=0.5))
        for w in scene.windows:
            inc.add_window(w)
        dt = time.perf_counter() - t
        t = time.perf_counter()
        inc.covariance()
        dc = time.perf_counter() - t
        er, et, _ = pose_error(scene.X, inc.estimate())
        print(f"iSAM2 K={k}, {npts} rows: {dt / k * 1e3:.1f} ms per added window, marginal covariance "
              f"{dc * 1e3:.1f} ms (error {er:.4f} deg / {et * 1e3:.2f} mm)")


if __name__ == "__main__":
    bench_linearize()
    bench_solve()
