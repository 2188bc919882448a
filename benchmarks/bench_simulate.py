"""Simulator cost: wall time, CPU time and peak memory of the short test recording (1 s + 1.5 s)
and the full one (3 s static + 4 s motion), office scene, Livox Avia-like LiDAR.

Each case runs in a fresh subprocess so its peak RSS is its own.  Run by hand:

    .venv/bin/python benchmarks/bench_simulate.py [--append]   # --append writes benchmarks/RESULTS.md

Targets (issue 3): short < 20 s, full < 2 min and < 4 GB on 2 cores.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
from pathlib import Path

CASES = [
    ("short 1 s + 1.5 s office avia", dict(scene="office", seed=0, static_s=1.0, motion_s=1.5, lidar="avia")),
    ("full 3 s + 4 s office avia", dict(scene="office", seed=0, static_s=3.0, motion_s=4.0, lidar="avia")),
    ("full 3 s + 4 s office spinning32", dict(scene="office", seed=0, static_s=3.0, motion_s=4.0, lidar="spinning32")),
]

_CHILD = r"""
import json, resource, sys, time
from evlcal.clients.simulate import simulate
kw = json.loads(sys.argv[1])
w, c = time.perf_counter(), time.process_time()
sim = simulate(**kw)
wall, cpu = time.perf_counter() - w, time.process_time() - c
st = sim.truth.stats
print(json.dumps({"wall_s": wall, "cpu_s": cpu, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "events": st["events"], "points": st["points"], "renders": st["renders"], "keyframes": st["keyframes"],
                  "events_s": st["seconds_events"], "lidar_s": st["seconds_lidar"],
                  "crossings_p999_median": st["crossings_per_render_p999_median"],
                  "crossings_p999_p99": st["crossings_per_render_p999_p99"]}))
"""


def run_case(kw: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(kw)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--append", action="store_true", help="append the results to benchmarks/RESULTS.md")
    ap.add_argument("--only", type=int, nargs="*", help="indices of the cases to run")
    args = ap.parse_args()
    lines = []
    load = os.getloadavg()[0]
    for i, (name, kw) in enumerate(CASES):
        if args.only and i not in args.only:
            continue
        r = run_case(kw)
        line = (f"{name}: wall {r['wall_s']:.1f} s, CPU {r['cpu_s']:.1f} s, peak RSS {r['peak_rss_mb']:.0f} MB; "
                f"{r['events'] / 1e6:.2f} M events from {r['renders']} renders ({r['keyframes']} ray-cast keyframes), "
                f"{r['points'] / 1e6:.2f} M points; camera {r['events_s']:.1f} s, LiDAR {r['lidar_s']:.1f} s; "
                f"threshold crossings per render (99.9th pct of pixels) median {r['crossings_p999_median']:.2f}, "
                f"p99 {r['crossings_p999_p99']:.2f}")
        print(line, flush=True)
        lines.append(line)
    if args.append and lines:
        now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        res = Path(__file__).with_name("RESULTS.md")
        with res.open("a") as f:
            f.write(f"\n## simulator cost (benchmarks/bench_simulate.py) — {now}; 2 cores, 24 GiB, Debian 12, "
                    f"Python 3.11; load average at start {load:.1f} (shared machine)\n\n```\n")
            f.write("\n".join(lines) + "\n```\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
