"""Latency of the online refinement: a window's last needed data -> its published estimate.

    .venv/bin/python benchmarks/bench_online.py [--rate 1.0] [--motion-s 1.5] [--cache DIR]

Replays the simulator's office recording (Livox Avia-like, seed 0, 1 s static + ``--motion-s``
motion; cached like the tests' ``sim_office``) through an in-process service on 127.0.0.1 at
``--rate`` times real time and subscribes to ``<ns>/<rig>/estimate``.  For every estimate:

* end-to-end latency = receipt wall time - the wall time replay sent the window's last
  needed data (centre + LiDAR half window, ``t_ns``), i.e. ``wall0 + (t_ns - t_first) / rate``;
* the document's own ``latency_s`` (worker step start -> document ready);
* the error against the simulator's truth.

Warm-up windows (integrated together once the hand-eye rotation is known) and steady-state
windows are reported separately.  Goal: < 1 s.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _err(X, X_true):
    D = np.linalg.inv(X_true) @ np.asarray(X, np.float64)
    return (float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))),
            float(np.linalg.norm(D[:3, 3])))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--motion-s", type=float, default=1.5)
    ap.add_argument("--cache", default=".pytest_cache/d/evlcal-sim")
    a = ap.parse_args()

    from evlcal.clients.remote import loopback_service
    from evlcal.clients.replay import replay
    from evlcal.clients.sdk import Rig
    from evlcal.clients.simulate.cache import cached_simulation

    sim = cached_simulation(a.cache, scene="office", seed=0, static_s=1.0, motion_s=a.motion_s, lidar="avia")
    rec, X_true = sim.recording, np.asarray(sim.truth.T_lidar_camera)
    lo = rec.time_range()[0]
    rows = []
    with loopback_service() as (node, cli):
        rig = Rig(cli, "bench")
        rig.wait_for_service()
        got = []
        sub = cli.declare_subscriber(rig.key("estimate"), lambda s: got.append((time.time(), s.payload.to_bytes())))
        wall0 = time.time()
        replay(rec, rig, rate=a.rate, progress=False)
        deadline, last, since = time.monotonic() + 120, -1, time.monotonic()
        while time.monotonic() < deadline:  # until the online thread is idle and done
            st = rig.status()["online"]
            if st["published"] != last or st["busy"]:
                last, since = st["published"], time.monotonic()
            elif time.monotonic() - since > 1.0:
                break
            time.sleep(0.2)
        sub.undeclare()
        import json

        for now, data in got:
            d = json.loads(data)
            rows.append((d, now - (wall0 + (d["t_ns"] - lo) / 1e9 / a.rate)))
        rig.close()
    if not rows:
        print("no estimate published:", st)
        return
    warm = [r for r in rows if r[0]["windows_integrated"] <= rows[0][0]["windows_integrated"] + 20
            and r[0]["windows_skipped"] == 0 and r[0]["status"] == "warming_up"]
    n_warm = len(warm)
    steady = rows[n_warm:]

    def stats(rs, name):
        if not rs:
            print(f"{name}: none")
            return
        e2e = np.array([r[1] for r in rs])
        own = np.array([r[0]["latency_s"] for r in rs])
        print(f"{name}: {len(rs)} estimates, end-to-end latency median {np.median(e2e):.2f} s, "
              f"max {e2e.max():.2f} s; in-document latency_s median {np.median(own):.2f} s, max {own.max():.2f} s")

    print(f"rate {a.rate}, motion {a.motion_s} s, {len(rows)} estimates, online status {st}")
    stats(warm, "warm-up")
    stats(steady, "steady")
    r0, t0 = _err(rows[0][0]["T_lidar_camera"], X_true)
    r1, t1 = _err(rows[-1][0]["T_lidar_camera"], X_true)
    print(f"error first {r0:.3f} deg / {t0 * 100:.2f} cm, last {r1:.3f} deg / {t1 * 100:.2f} cm "
          f"(std {np.round(rows[-1][0]['std_rotation_deg'], 3)} deg, "
          f"{np.round(np.array(rows[-1][0]['std_translation_m']) * 100, 2)} cm), status {rows[-1][0]['status']}")


if __name__ == "__main__":
    main()
