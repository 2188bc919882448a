"""Accuracy and honesty of the online refinement (issue 8: "online estimates ... converge").

    .venv/bin/python benchmarks/bench_online_accuracy.py [--steps 0.15 0.2 0.3 0.4 0.5] [--motion-s 3]

Steps an :class:`~evlcal.service.online.OnlineEstimator` directly (no zenoh) on the simulator's
office recording (Livox Avia-like, seed 0, 1 s static + ``--motion-s`` motion; cached like the
tests' recordings), as a worker that finds ``STEP`` seconds of new data at each step - one run
per value of ``--steps`` (a slower worker or a faster stream: fewer windows integrated).  It is
deterministic for a step size, unlike a replay at a rate through the service.  Per run: windows
integrated, the last estimate's error against the truth (deg, cm) and status, and over all
documents the number called ``ok`` and, of those, how many are not covered by their covariance
(NEES = e^T C^-1 e above 16.8, chi-square 6 DoF 99 %; e in the document's tangent
[Log(R_true^T R) rad, R_true^T (t - t_true) m]).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=float, nargs="+", default=[0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5])
    ap.add_argument("--motion-s", type=float, default=3.0)
    ap.add_argument("--start-s", type=float, default=1.2, help="data time of the first step, from the start")
    ap.add_argument("--cache", default=os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "d", "evlcal-sim"))
    a = ap.parse_args()

    import gtsam

    from evlcal.clients.simulate.cache import cached_simulation
    from evlcal.service.online import OnlineEstimator, preload
    from evlcal.service.recording import CroppedRecording

    sim = cached_simulation(a.cache, scene="office", seed=0, static_s=1.0, motion_s=a.motion_s, lidar="avia")
    rec, X_true = sim.recording, np.asarray(sim.truth.T_lidar_camera)
    preload()

    def error(doc):
        D = np.linalg.inv(X_true) @ np.asarray(doc["T_lidar_camera"], np.float64)
        return np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(D[:3, :3])), D[:3, 3]])

    lo, hi = rec.time_range()
    print(f"office seed 0, 1 s static + {a.motion_s} s motion; load average {os.getloadavg()[0]:.1f}")
    print("step_s  windows  last_rot_deg  last_trans_cm  last_status   ok_docs  ok_not_covered  max_ok_nees  restarts  wall_s")
    for step in a.steps:
        est = OnlineEstimator()
        docs, t, t0 = [], lo + int(a.start_s * 1e9), time.perf_counter()
        while True:
            final = t >= hi
            docs += est.step(CroppedRecording(rec, None, min(t, hi + 1)), final=final)
            if final:
                break
            t += int(step * 1e9)
        docs += est.flush()
        wall = time.perf_counter() - t0
        if not docs:
            print(f"{step:6.2f}  no estimate ({est.error})")
            continue
        nees = [float(e @ np.linalg.solve(np.asarray(d["covariance"]), e)) for d in docs for e in [error(d)]]
        ok = [n for d, n in zip(docs, nees) if d["status"] == "ok"]
        e = error(docs[-1])
        print(f"{step:6.2f}  {docs[-1]['windows_integrated']:7d}  {np.degrees(np.linalg.norm(e[:3])):12.3f}  "
              f"{100 * np.linalg.norm(e[3:]):13.2f}  {docs[-1]['status']:12s}  {len(ok):7d}  "
              f"{sum(n > 16.8 for n in ok):14d}  {max(ok) if ok else float('nan'):11.1f}  "
              f"{len(est.diag.get('restarts', [])):8d}  {wall:6.1f}")


if __name__ == "__main__":
    main()
