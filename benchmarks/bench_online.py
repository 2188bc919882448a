"""Latency of the online refinement: a window's last needed packet -> its published estimate.

    .venv/bin/python benchmarks/bench_online.py [--rate 1.0] [--motion-s 6] [--cache DIR] [--params JSON] [--hogs N]

Replays the simulator's office recording (Livox Avia-like, seed 0, 1 s static + ``--motion-s``
motion; cached like the tests' recordings) through an in-process service on 127.0.0.1 at
``--rate`` times real time and subscribes to ``<ns>/<rig>/estimate``.  For every estimate:

* the service latency (``docs/service.md``, the figure of the issue): the document's
  ``latency_s``, wall time from the receipt by the service (subscriber callback) of the
  window's last needed packet - the one after which both streams had reached the window's
  ``t_ns`` - to the estimate being published;
* end-to-end: receipt of the estimate by the client minus the wall time replay sent data
  time ``t_ns`` (``wall0 + (t_ns - t_first) / rate``; includes zenoh both ways and ingest);
* ``compute_s``: the worker step that produced it (start -> document ready);
* the error against the simulator's truth (of the first and last estimates), and how many of the
  estimates called ``ok`` are not covered by their covariance.

The first estimate is reported apart from the rest: the step after the one that integrated the
warm-up windows at once (that step holds its own estimate back, ``OnlineParams.warmup_silent``;
with ``--params '{"warmup_silent": false}'`` the first is the warm-up batch's).
Goal: < 1 s.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def _err(X, X_true):
    D = np.linalg.inv(X_true) @ np.asarray(X, np.float64)
    return (float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))),
            float(np.linalg.norm(D[:3, 3])))


def _nees(doc, X_true) -> float:
    """e^T C^-1 e, e = [Log(R_true^T R) rad, R_true^T (t - t_true) m] (the document's tangent)."""
    import gtsam

    D = np.linalg.inv(X_true) @ np.asarray(doc["T_lidar_camera"], np.float64)
    e = np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(D[:3, :3])), D[:3, 3]])
    return float(e @ np.linalg.solve(np.asarray(doc["covariance"]), e))


def _hog() -> None:
    while True:
        pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--motion-s", type=float, default=6.0)
    ap.add_argument("--cache", default=".pytest_cache/d/evlcal-sim")
    ap.add_argument("--params", default="{}", help="OnlineParams fields as JSON")
    ap.add_argument("--hogs", type=int, default=0,
                    help="busy-loop processes running during the replay (a loaded machine: 2 on 2 cores)")
    a = ap.parse_args()

    from evlcal.clients.remote import loopback_service
    from evlcal.clients.replay import replay
    from evlcal.clients.sdk import Rig
    from evlcal.clients.simulate.cache import cached_simulation

    sim = cached_simulation(a.cache, scene="office", seed=0, static_s=1.0, motion_s=a.motion_s, lidar="avia")
    rec, X_true = sim.recording, np.asarray(sim.truth.T_lidar_camera)
    lo = rec.time_range()[0]
    load0 = os.getloadavg()[0]
    rows = []
    import multiprocessing as mp

    hogs = [mp.get_context("spawn").Process(target=_hog, daemon=True) for _ in range(a.hogs)]
    for h in hogs:
        h.start()
    with loopback_service(online_params=json.loads(a.params)) as (node, cli):
        rig = Rig(cli, "bench")
        rig.wait_for_service()
        got = []
        sub = cli.declare_subscriber(rig.key("estimate"), lambda s: got.append((time.time(), s.payload.to_bytes())))
        wall0 = time.time()
        replay(rec, rig, rate=a.rate, progress=False)
        st = rig.wait_online_idle(timeout=120.0)  # until the online thread is idle and done
        sub.undeclare()
        est = node.rig("bench").online
        hist = list(est.history) if est is not None else []
        for now, data in got:
            d = json.loads(data)
            rows.append((d, now - (wall0 + (d["t_ns"] - lo) / 1e9 / a.rate)))
        rig.close()
    for h in hogs:
        h.terminate()
    load1 = os.getloadavg()[0]
    print(f"rate {a.rate}, motion {a.motion_s} s, params {a.params}, load average {load0:.1f} -> {load1:.1f}")
    if not rows:
        print("no estimate published:", st)
        return

    def stats(rs, name):
        if not rs:
            print(f"{name}: none")
            return
        svc = np.array([r[0]["latency_s"] for r in rs])
        e2e = np.array([r[1] for r in rs])
        own = np.array([r[0].get("compute_s", np.nan) for r in rs])
        print(f"{name}: {len(rs)} estimates; service latency median {np.median(svc):.2f} s, p95 "
              f"{np.percentile(svc, 95):.2f} s, max {svc.max():.2f} s; end-to-end median {np.median(e2e):.2f} s, "
              f"p95 {np.percentile(e2e, 95):.2f} s; compute_s median {np.nanmedian(own):.2f} s")

    for stage in ("warming_up", "integrating"):
        hs = [h for h in hist if h["stage"] == stage and h.get("new_windows")]
        if hs:
            parts = {k: np.median([h.get(k, 0.0) for h in hs]) for k in ("total", "cmax", "localise", "graph")}
            print(f"worker steps ending {stage}: {len(hs)}, median new windows {np.median([h['new_windows'] for h in hs]):.0f}, "
                  f"median s: " + ", ".join(f"{k} {v:.2f}" for k, v in parts.items())
                  + f"; max total {max(h['total'] for h in hs):.2f}")
    idle = [h for h in hist if not h.get("new_windows")]
    print(f"worker steps without a new window: {len(idle)}, {sum(h.get('total', 0.0) for h in idle):.2f} s in all")
    if os.environ.get("BENCH_ONLINE_STEPS"):
        for h in hist:
            print("   ", h)
    first, rest = rows[:1], rows[1:]
    d0, dl = rows[0][0], rows[-1][0]
    print(f"first estimate at data time {(d0['t_window_ns'] - lo) / 1e9:.2f} s (motion from 1.0 s), "
          f"{d0['windows_integrated']} windows; last: {dl['windows_integrated']} integrated, "
          f"{dl['windows_skipped']} left out; online status {st}")
    stats(first, "first estimate")
    stats(rest, "after it")
    stats(rows, "all")
    r0, t0 = _err(d0["T_lidar_camera"], X_true)
    r1, t1 = _err(dl["T_lidar_camera"], X_true)
    print(f"error first {r0:.3f} deg / {t0 * 100:.2f} cm, last {r1:.3f} deg / {t1 * 100:.2f} cm "
          f"(std {np.round(dl['std_rotation_deg'], 3)} deg, "
          f"{np.round(np.array(dl['std_translation_m']) * 100, 2)} cm), status {dl['status']}")
    ok = [_nees(r[0], X_true) for r in rows if r[0]["status"] == "ok"]
    print(f"estimates called ok: {len(ok)}; not covered by their covariance (NEES > 16.8, chi-square 6 DoF "
          f"99 %): {sum(n > 16.8 for n in ok)}; max NEES {max(ok) if ok else float('nan'):.1f}")
    if est is not None and est.diag.get("rebuilds"):
        print("rebuilds (windows, kept, moved cm, probe, s):",
              [(r["windows"], r["kept"], round(100 * r["moved_m"], 2), r["probe"] and r["probe"][:2], round(r["s"], 2))
               for r in est.diag["rebuilds"]])


if __name__ == "__main__":
    main()
