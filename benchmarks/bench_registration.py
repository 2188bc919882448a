"""Registration time per window: small_gicp vs open3d GICP on the same scans.

Map sizes 1 M and 5 M points (a synthetic room with a box, 5 mm noise); scans of
~24 k points (one 10 Hz Livox Avia message) from known poses.  Reports map
preprocessing time (done once per calibration), per-window registration time
(median of N windows, one thread), and the accuracy against the known poses.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_registration.py [--append]

``--sim``: the calibrator's localisation passes on a simulated recording (3 s static + 4 s motion,
Livox Avia; ``--scene``, ``--seed``) at the true extrinsic, with the calibrator's registration
settings: the rough pass (wide gate, VGICP, 20 cm scans, two chains from the CMax rotation track),
the refine pass from its poses (narrow gate, VGICP, 7 cm scans), a refine pass deskewed with an
extrinsic 0.3 deg / 1.9 cm off, and the first-order shift of its poses to the true one.  Prints
per pass: CPU ms per window (the minimum of ``--repeat`` runs: the machine is shared), windows ok,
median error against the simulator's LiDAR poses (deg / mm) and the pose NEES (6 for an exact
covariance).  One process (``workers`` 1).

    .venv/bin/python benchmarks/bench_registration.py --sim [--scene office --seed 0 --repeat 3]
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


def sim_passes(scene: str, seed: int, repeat: int) -> list[tuple]:
    """The calibrator's localisation passes (see the module doc); rows (pass, ms per window, ok,
    windows, median deg, median mm, NEES mean, NEES median)."""
    import tempfile

    from evlcal.clients.simulate.cache import cached_simulation
    from evlcal.service.calibrator import CalibrateParams, prepare
    from evlcal.service.registration import localise_windows, shift_for_deskew

    sim = cached_simulation(str(Path(tempfile.gettempdir()) / "evlcal-bench-sim"), scene=scene, seed=seed,
                            static_s=3.0, motion_s=4.0, lidar="avia")
    rec, truth = sim.recording, sim.truth
    prep = prepare(rec, CalibrateParams(workers=1))  # the calibrator's map (VGICP settings), track and windows
    smap, track = prep.smap, prep.track
    times = np.array([m.t_k for m in prep.motions], np.int64)
    t_ref, h = prep.motion_interval[0], 50_000_000
    X = truth.T_lidar_camera
    X_off = X @ gtsam.Pose3(gtsam.Rot3.Expmap(np.radians(0.3) * np.array([0.6, -0.8, 0.0])),
                            np.array([0.01, -0.015, 0.005])).matrix()

    def timed(f):
        best, out = np.inf, None
        for _ in range(max(1, repeat)):
            c = time.process_time()
            out = f()
            best = min(best, time.process_time() - c)
        return out, best

    def row(name, poses, cpu):
        rot, trans, nees = [], [], []
        for p in poses:
            if p.ok:
                e = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(truth.T_world_lidar_at(int(p.t_k))) @ p.T_lidar0_lidark))
                rot.append(np.degrees(np.linalg.norm(e[:3])))
                trans.append(1000 * np.linalg.norm(e[3:]))
                nees.append(float(e @ p.information @ e))
        return (name, 1000 * cpu / len(poses), len(rot), len(poses), float(np.median(rot)), float(np.median(trans)),
                float(np.mean(nees)), float(np.median(nees)))

    rows = []
    rough, c = timed(lambda: localise_windows(rec, smap, times, h, track, X, t_static_end=t_ref, passes="wide",
                                              scan_voxel_m=0.2, chains=2))
    rows.append(row("rough (wide, VGICP, 20 cm)", rough, c))
    init = [p.T_lidar0_lidark if p.ok else None for p in rough]
    ref, c = timed(lambda: localise_windows(rec, smap, times, h, track, X, t_static_end=t_ref, initial=init,
                                            passes_initial="refine"))
    rows.append(row("refine (narrow, VGICP, 7 cm)", ref, c))
    init = [p.T_lidar0_lidark if p.ok else None for p in ref]
    off, c = timed(lambda: localise_windows(rec, smap, times, h, track, X_off, t_static_end=t_ref, initial=init,
                                            passes_initial="refine"))
    rows.append(row("refine, deskew 0.3 deg / 1.9 cm off", off, c))
    sh, c = timed(lambda: shift_for_deskew(rec, smap, off, h, track, X_off, X))
    rows.append(row("first-order shift to the truth", sh, c))
    for r in rows:
        print(f"{r[0]:38s} {r[1]:6.1f} ms/window  ok {r[2]}/{r[3]}  {r[4]:.4f} deg {r[5]:.2f} mm  "
              f"NEES mean {r[6]:.2f} median {r[7]:.2f}")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--windows", type=int, default=10)
    ap.add_argument("--append", action="store_true", help="append the table to benchmarks/RESULTS.md")
    ap.add_argument("--sim", action="store_true", help="the calibrator's passes on a simulated recording")
    ap.add_argument("--scene", default="office")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    if args.sim:
        sim_passes(args.scene, args.seed, args.repeat)
        return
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
