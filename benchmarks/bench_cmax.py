"""Benchmark: contrast maximisation throughput (events/s/core) for one window of 30 k and
100 k events, against a plain baseline in the same run: the same objective (the same
WindowObjective, all events, full resolution) maximised by scipy's Nelder-Mead without
gradients, from the same warm start.

Single thread (OpenBLAS / OpenCV pinned to 1 thread); CPU time of this process
(``time.process_time``) per window, the best of ``--repeats`` runs of the same window (other
jobs on the shared machine inflate single runs), then the median over windows.  Windows
are synthetic (tests/cmax_synth.py: segments on a sphere, DAVIS346-like camera with
distortion, 10 % noise events, known omega).  ``--sim SCENE:SEED`` also runs the whole
motion stage on a simulated recording and reports its accuracy against the truth.

    .venv/bin/python benchmarks/bench_cmax.py [--windows 8] [--sim office:1 --sim lab:1] [--append]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from cmax_synth import SyntheticRotation, davis_camera  # noqa: E402

from evlcal.service.cmax import CmaxConfig, ContrastMaximizer  # noqa: E402

cv2.setNumThreads(1)
T_K = 1_000_000_000
MS = 1_000_000


def windows(n_events: int, count: int, seed: int, dt_ns: int = 20 * MS):
    rng = np.random.default_rng(seed)
    cam = davis_camera()
    out = []
    for k in range(count):
        w = rng.normal(0, 1.5, 3)
        w *= rng.uniform(0.8, 3.0) / np.linalg.norm(w)            # |w| in 0.8 .. 3 rad/s
        sim = SyntheticRotation(cam, w, t_ref=T_K, seed=seed * 100 + k)
        ev = sim.events(T_K - dt_ns // 2, T_K + dt_ns // 2, n_events)
        w0 = w + rng.normal(0, 0.15, 3)                           # "previous window" warm start
        out.append((cam, ev, w, w0))
    return out


def nelder_mead(solver: ContrastMaximizer, ev, w0):
    from scipy.optimize import minimize

    obj = solver.objective(ev, T_K)
    f0 = obj.value(w0)
    simplex = np.vstack([w0, w0 + np.diag([0.2, 0.2, 0.2])])
    res = minimize(lambda w: -obj.value(w) / f0, w0, method="Nelder-Mead",
                   options={"initial_simplex": simplex, "xatol": 1e-3, "fatol": 1e-7, "maxfev": 2000})
    return res.x, obj.evaluations


def _best(fn, repeats: int):
    best = None
    for _ in range(repeats):
        t = time.process_time()
        wall = time.perf_counter()
        out = fn()
        cpu, wl = time.process_time() - t, time.perf_counter() - wall
        if best is None or cpu < best[0]:
            best = (cpu, wl, out)
    return best


def run(n_events: int, count: int, seed: int, repeats: int = 3):
    rows = {"cmax": [], "nelder-mead": []}
    for cam, ev, w, w0 in windows(n_events, count, seed):
        solver = ContrastMaximizer(cam, CmaxConfig())
        solver.solve(ev[:2000], T_K, w0)                          # warm caches / LUT
        cpu, wall, r = _best(lambda: solver.solve(ev, T_K, w0), repeats)
        rows["cmax"].append((cpu, wall, r.evaluations, np.linalg.norm(r.omega - w) / np.linalg.norm(w), r.converged))
        cpu, wall, (wn, ne) = _best(lambda: nelder_mead(solver, ev, w0), repeats)
        rows["nelder-mead"].append((cpu, wall, ne, np.linalg.norm(wn - w) / np.linalg.norm(w), True))
    summary = {}
    for name, r in rows.items():
        a = np.array(r, dtype=float)
        cpu = a[:, 0]
        summary[name] = {"cpu_ms": 1e3 * np.median(cpu), "wall_ms": 1e3 * np.median(a[:, 1]),
                         "evals": float(np.median(a[:, 2])), "err_med": float(np.median(a[:, 3])),
                         "err_p95": float(np.percentile(a[:, 3], 95)), "conv": int(a[:, 4].sum()),
                         "mev_s": n_events / np.median(cpu) / 1e6}
    return summary


def run_sim(spec: str) -> str:
    """Whole motion stage on one simulated recording ``scene:seed``: accuracy and throughput."""
    from evlcal.clients.simulate.cache import cached_simulation
    from evlcal.service.cmax import estimate_motion
    from evlcal.service.event_window import hot_pixels, plan_windows

    scene, _, seed = spec.partition(":")
    cache = ROOT / ".pytest_cache" / "d" / "evlcal-sim"           # shared with the test fixtures
    cache.mkdir(parents=True, exist_ok=True)
    sim = cached_simulation(cache, scene=scene, seed=int(seed or 0), static_s=0.3, motion_s=1.5, lidar="avia")
    rec, truth = sim.recording, sim.truth
    mask = hot_pixels(rec)
    plan = plan_windows(rec, *truth.motion_interval_ns)
    rows = []
    for accel in (False, True):
        t = time.process_time()
        res = estimate_motion(rec, plan, pixel_mask=mask, acceleration=accel)
        cpu = time.process_time() - t
        err, err_all = [], []
        for r in res:
            w = truth.omega_at(r.t_k)
            e = float(np.linalg.norm(r.omega - w))
            e = e / np.linalg.norm(w) if np.linalg.norm(w) > 1.0 else e
            err_all.append(e)
            if r.converged:
                err.append(e)
        n_ev = sum(r.n_events for r in res)
        rows.append(f"| {scene} seed {seed or 0} | {'quick + full with accel' if accel else '1 pass, const. omega'} | "
                    f"{len(res)} | {len(err)} | {100 * np.median(err):.2f} % | {100 * np.percentile(err, 95):.2f} % | "
                    f"{100 * np.percentile(err_all, 95):.2f} % | {n_ev / cpu / 1e6:.2f} |")
        print(rows[-1], flush=True)
    return "\n".join(rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=8, help="windows per size (default 8)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3, help="runs per window, the fastest counts (default 3)")
    ap.add_argument("--append", action="store_true", help="append the table to benchmarks/RESULTS.md")
    ap.add_argument("--sim", action="append", metavar="SCENE:SEED",
                    help="also run the whole motion stage on this simulator preset (repeatable)")
    args = ap.parse_args()
    lines = []
    for n in (30_000, 100_000):
        s = run(n, args.windows, args.seed, args.repeats)
        c, b = s["cmax"], s["nelder-mead"]
        for name, v in s.items():
            lines.append(f"| {n // 1000} k | {name} | {v['cpu_ms']:.1f} | {v['wall_ms']:.1f} | {v['evals']:.0f} | "
                         f"{v['mev_s']:.2f} | {100 * v['err_med']:.2f} % | {100 * v['err_p95']:.2f} % |")
        lines.append(f"| {n // 1000} k | speed-up | {b['cpu_ms'] / c['cpu_ms']:.1f}x | | | | | |")
        print("\n".join(lines[-3:]), flush=True)
    load = os.getloadavg()[0]
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    text = (f"\n## Contrast maximisation, one window (bench_cmax.py, {date})\n\n"
            f"Machine: {os.cpu_count()} cores, 24 GiB, Debian 12, Python {platform.python_version()}, numpy {np.__version__}, "
            f"OpenCV {cv2.__version__}; single thread; load average {load:.1f} at the end of the run "
            f"(other jobs were running).  {args.windows} synthetic windows per size (20 ms, |w| 0.8-3 rad/s, "
            f"10 % noise), warm start = truth + N(0, 0.15 rad/s) per axis.  CPU time per window: best of "
            f"{args.repeats} runs, median over windows; "
            f"error = |w - w_true| / |w_true|.\n\n"
            "| window | method | CPU ms | wall ms | evaluations | M events/s/core | median error | p95 error |\n"
            "|---|---|---|---|---|---|---|---|\n" + "\n".join(lines) + "\n")
    if args.sim:
        text += ("\nWhole motion stage (`estimate_motion`, default windows: 100 k events / <= 40 ms, 50 ms apart, "
                 "hot pixels masked) on simulated recordings (static 0.3 s + motion 1.5 s, DAVIS346-like, "
                 "hand-held rotation up to 3 rad/s about a pivot 3-8 cm from the camera).  Error = |w - w_true(t_k)| "
                 "/ |w_true|, or absolute in rad/s when |w_true| < 1 rad/s.  Throughput = events in the windows "
                 "/ CPU s (both passes).\n\n"
                 "| recording | passes | windows | converged | median error (conv.) | p95 (conv.) | p95 (all) | "
                 "M events/s/core |\n|---|---|---|---|---|---|---|---|\n"
                 + "\n".join(run_sim(spec) for spec in args.sim) + "\n")
    print(text)
    if args.append:
        with open(ROOT / "benchmarks" / "RESULTS.md", "a") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
