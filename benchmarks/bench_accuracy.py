"""Accuracy of `calibrate` over simulator seeds and presets (issue 7's accuracy and NEES criteria).

    python benchmarks/bench_accuracy.py --static 3 --motion 4 --runs office:0 office:1 lab:0 lab:1 [--baseline]
        [--lidar spinning32] [--params '{"starts": 1}']

For every run: the simulator's recording (cached), one calibration from the nominal, and its error
against the simulator's truth (rotation in deg, translation in cm, in X's tangent space [rot, trans],
right perturbation: the covariance's), status, held-out PPRE, estimated event lag (and in the JSON the
dark-side offset, when the calibration reports one: ``diagnostics.dark_side_px``) and NEES
(error^T Cov^-1 error, 6 DoF).  Prints one line per run and the medians / mean NEES.
``--baseline`` also calibrates every recording with ``joint=false`` (the paper's pipeline: edge
factors only, L_k fixed at the first GICP poses, no re-deskew; the same starts and outer loop) and
prints the paired comparison (issue 7: the joint graph should be more accurate).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _error(doc: dict, truth: np.ndarray) -> np.ndarray:
    import gtsam

    E = np.linalg.inv(truth) @ np.asarray(doc["T_lidar_camera"])
    return np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(E[:3, :3])), E[:3, 3]])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", default=["office:0", "office:1", "lab:0", "lab:1"], help="scene:seed ...")
    ap.add_argument("--static", type=float, default=3.0, help="static stage, s")
    ap.add_argument("--motion", type=float, default=4.0, help="motion stage, s")
    ap.add_argument("--params", default="{}", help="CalibrateParams as JSON")
    ap.add_argument("--lidar", default="avia", choices=["avia", "spinning32"], help="the simulator's LiDAR profile")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "evlcal-bench-sim"),
                    help="simulation cache directory")
    ap.add_argument("--baseline", action="store_true", help="also run joint=false (the paper's pipeline), paired")
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args()

    from evlcal.clients.simulate.cache import cached_simulation
    from evlcal.service.calibrator import calibrate

    rows = []
    print(f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {os.cpu_count()} cores; load {os.getloadavg()[0]:.1f}; "
          f"{args.static:g} s static + {args.motion:g} s motion, {args.lidar}; params {args.params}")
    print("| run | pipeline | rot deg | trans cm | status | held-out PPRE px | event lag px | NEES | CPU s |")
    print("|---|---|---|---|---|---|---|---|---|")
    pipelines = [("joint", {})] + ([("baseline", {"joint": False})] if args.baseline else [])
    for run in args.runs:
        scene, seed = run.split(":")
        sim = cached_simulation(args.cache, scene=scene, seed=int(seed), static_s=args.static, motion_s=args.motion,
                                lidar=args.lidar)
        for name, extra in pipelines:
            c0 = time.process_time()
            doc = calibrate(sim.recording, {**json.loads(args.params), **extra}).document
            cpu = time.process_time() - c0
            e = _error(doc, np.asarray(sim.truth.T_lidar_camera))
            nees = float(e @ np.linalg.solve(np.asarray(doc["covariance"]), e))
            row = {"run": run, "pipeline": name, "rot_deg": float(np.degrees(np.linalg.norm(e[:3]))),
                   "trans_m": float(np.linalg.norm(e[3:])), "error_tangent": e.tolist(),
                   "std_rotation_deg": doc["std_rotation_deg"], "std_translation_m": doc["std_translation_m"],
                   "status": doc["status"], "holdout_ppre_px": doc["ppre_holdout_px"],
                   "event_lag_px": doc["diagnostics"].get("event_lag_px"),
                   "dark_side_px": doc["diagnostics"].get("dark_side_px"), "nees": nees, "cpu_s": cpu}
            rows.append(row)
            lag, hp = row["event_lag_px"], row["holdout_ppre_px"]
            print(f"| {run} | {name} | {row['rot_deg']:.3f} | {100 * row['trans_m']:.2f} | {row['status']} | "
                  f"{'-' if hp is None else f'{hp:.3f}'} | {'-' if lag is None else f'{lag:.2f}'} | {nees:.1f} | "
                  f"{cpu:.1f} |", flush=True)
    for name, _ in pipelines:
        sel = [r for r in rows if r["pipeline"] == name]
        rot = np.array([r["rot_deg"] for r in sel])
        tr = np.array([r["trans_m"] for r in sel])
        print(f"{name}: median {np.median(rot):.3f} deg / {100 * np.median(tr):.2f} cm; max {rot.max():.3f} deg / "
              f"{100 * tr.max():.2f} cm; mean NEES {np.mean([r['nees'] for r in sel]):.1f} "
              f"(median {np.median([r['nees'] for r in sel]):.1f})")
    if args.baseline:
        j = [r for r in rows if r["pipeline"] == "joint"]
        b = [r for r in rows if r["pipeline"] == "baseline"]
        better_r = sum(x["rot_deg"] < y["rot_deg"] for x, y in zip(j, b))
        better_t = sum(x["trans_m"] < y["trans_m"] for x, y in zip(j, b))
        print(f"joint more accurate than the baseline on {better_r} of {len(j)} recordings in rotation, "
              f"{better_t} of {len(j)} in translation")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
