"""Whole ``evlcal calibrate`` time as a real-time factor (compute time / recording length).

The issue's benchmark: a simulated office, 3 s static + 4 s motion (Livox Avia-like LiDAR),
written as a native file, calibrated through the CLI entry point from the nominal; wall
time and process CPU time of the calibrate call (reading included; CPU of this process plus that of the helper
process, :mod:`evlcal.service.parallel`), the stage timings of the result, and the accuracy
against the simulator's truth.  The goal is a factor <= 1.0 on
2 cores.  The 1-minute load average is printed: on a shared machine it dominates.

    .venv/bin/python benchmarks/bench_calibrate.py [--static 3 --motion 4] [--append]
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import io
import json
import os
import platform
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--static", type=float, default=3.0, help="static stage (s)")
    ap.add_argument("--motion", type=float, default=4.0, help="motion stage (s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "evlcal-bench-sim"),
                    help="simulation cache directory")
    ap.add_argument("--append", action="store_true", help="append the result to benchmarks/RESULTS.md")
    args = ap.parse_args()

    from evlcal.clients.cli import main as cli
    from evlcal.clients.robustness import extrinsic_error
    from evlcal.clients.simulate.cache import cached_simulation
    from evlcal.service.io import write_native
    from evlcal.service.parallel import helper_cpu_s

    sim = cached_simulation(args.cache, scene="office", seed=args.seed, static_s=args.static, motion_s=args.motion,
                            lidar="avia")
    t0, t1 = sim.recording.time_range()
    length_s = (t1 - t0) / 1e9
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "office.h5"
        write_native(path, sim.recording)
        out = Path(d) / "result.json"
        load = os.getloadavg()[0]
        c0, w0, h0 = time.process_time(), time.perf_counter(), helper_cpu_s()
        with contextlib.redirect_stdout(io.StringIO()):
            rc = cli(["calibrate", str(path), "--out", str(out), "--quiet"])
        wall, cpu, cpu_h = time.perf_counter() - w0, time.process_time() - c0, helper_cpu_s() - h0
        load_end = os.getloadavg()[0]
        doc = json.loads(out.read_text())
    e = extrinsic_error(doc["T_lidar_camera"], sim.truth.T_lidar_camera)
    tm = doc["diagnostics"]["timings_s"]
    lines = [
        f"office seed {args.seed}, {args.static:g} s static + {args.motion:g} s motion (recording {length_s:.2f} s), "
        f"from the nominal; exit {rc}, status {doc['status']}",
        f"wall {wall:.1f} s -> real-time factor {wall / length_s:.2f}; CPU {cpu + cpu_h:.1f} s = this process "
        f"{cpu:.1f} + helper {cpu_h:.1f} (CPU / length {(cpu + cpu_h) / length_s:.2f}); 1-min load average at the "
        f"start {load:.1f}, at the end {load_end:.1f}",
        "stages (s, wall): " + ", ".join(f"{k[:-2] if k.endswith('_s') else k} {v:.1f}" for k, v in tm.items())
        + (" (relocalisation is part of estimation)" if "relocalisation_s" in tm else ""),
        "starts run: " + ", ".join(f"{s_['start']} ({s_.get('rounds', '?')} rounds)" for s_ in doc["diagnostics"]["starts"])
        + (f"; skipped: {', '.join(doc['diagnostics']['starts_skipped'])}" if doc["diagnostics"].get("starts_skipped") else ""),
        f"error vs truth: {e[0]:.3f} deg, {100 * e[1]:.2f} cm; ppre {doc['ppre_px']:.3f} px, held out "
        f"{doc['ppre_holdout_px'] if doc['ppre_holdout_px'] is None else round(doc['ppre_holdout_px'], 3)} px; "
        f"{doc['windows_used']} windows",
    ]
    text = "\n".join(lines)
    print(text)
    if args.append:
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        res = Path(__file__).with_name("RESULTS.md")
        with res.open("a") as f:
            f.write(f"\n## evlcal calibrate, whole (benchmarks/bench_calibrate.py) — {stamp}; 2 cores, 24 GiB, "
                    f"Debian 12, Python {platform.python_version()}\n\n```\n{text}\n```\n")


if __name__ == "__main__":
    main()
