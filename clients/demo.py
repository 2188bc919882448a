"""``evlcal demo``: the main job, end to end on synthetic data.

1. simulate a DAVIS346 + Livox Avia rig (static stage, then hand-held rotation) with
   exact ground truth, written as a native HDF5 recording and ``.truth.json``;
2. start the calibration service in this process (zenoh, loopback only);
3. replay the recording through zenoh at maximum speed, as a live rig would stream it;
4. ask the service to calibrate (from the paper's nominal start), wait for the result;
5. run the same engine offline on the same file, check that both agree, and write the
   report PNGs and ``result.json``;
6. print the result against the ground truth.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["run_demo"]


def _say(msg: str) -> None:
    print(msg, flush=True)


def _errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float, np.ndarray]:
    import gtsam

    E = np.linalg.inv(T_true) @ np.asarray(T_est)
    e = np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(E[:3, :3])), E[:3, 3]])
    return float(np.degrees(np.linalg.norm(e[:3]))), float(np.linalg.norm(e[3:])), e


def run_demo(workdir: Path, *, seed: int = 0, static_s: float = 1.0, motion_s: float = 1.5) -> int:
    from evlcal.clients.remote import calibrate_via_service
    from evlcal.clients.report import write_calibration_report
    from evlcal.clients.simulate import simulate_to_file
    from evlcal.clients.simulate.truth import Truth
    from evlcal.service.calibrator import calibrate, nominal_extrinsic
    from evlcal.service.io import open_recording

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()

    _say(f"[1/6] simulating the office scene (seed {seed}: {static_s} s static + {motion_s} s rotation)")
    t = time.perf_counter()
    path, truth_path = simulate_to_file(workdir / "office.h5", scene="office", seed=seed, static_s=static_s,
                                        motion_s=motion_s)
    truth = Truth.load(truth_path)
    rec = open_recording(path)
    _say(f"      {path}: {rec.event_count} events, {rec.scan_count} LiDAR scans ({time.perf_counter() - t:.0f} s)")

    _say("[2/6] starting the calibration service in-process (zenoh on 127.0.0.1)")
    _say("[3/6] replaying the recording through zenoh; [4/6] calibrating on the service")
    t = time.perf_counter()
    served, stats = calibrate_via_service(rec, progress=sys.stderr.isatty())
    doc = served.result
    _say(f"      streamed {stats['events']} events and {stats['scans']} scans; service answered "
         f"'{doc['status']}' ({time.perf_counter() - t:.0f} s)")

    _say("[5/6] the same engine offline on the same file, and the report")
    t = time.perf_counter()
    offline = calibrate(rec, None)
    same = np.allclose(offline.T_lidar_camera, np.asarray(doc["T_lidar_camera"]), atol=1e-9)
    _say(f"      served result {'equals' if same else 'DIFFERS FROM'} the offline result "
         f"({time.perf_counter() - t:.0f} s)")
    (workdir / "result.json").write_text(json.dumps(doc, indent=2))
    rep = write_calibration_report(rec, offline, workdir / "report")
    _say(f"      wrote {workdir / 'result.json'} and {len(rep.get('files', []))} report PNGs in {workdir / 'report'}")

    _say("[6/6] result against the ground truth")
    X_true = truth.T_lidar_camera
    r0, t0, _ = _errors(nominal_extrinsic(), X_true)
    r1, t1, e = _errors(doc["T_lidar_camera"], X_true)
    C = np.asarray(doc["covariance"])
    nees = float(e @ np.linalg.solve(C, e))
    np.set_printoptions(precision=4, suppress=True)
    _say(f"      start (nominal):  {r0:.3f} deg, {100 * t0:.2f} cm from the truth")
    _say(f"      calibrated:       {r1:.3f} deg, {100 * t1:.2f} cm from the truth   (status {doc['status']})")
    _say(f"      reported 1-sigma: rotation {np.round(doc['std_rotation_deg'], 3)} deg, "
         f"translation {np.round(100 * np.asarray(doc['std_translation_m']), 2)} cm; NEES {nees:.1f} (6 expected)")
    _say(f"      PPRE {doc['ppre_px']:.3f} px on the fit windows, {doc['ppre_holdout_px']:.3f} px held out; "
         f"{doc['windows_used']} windows, {doc['edge_points']} edge points")
    _say(f"      T_lidar_camera =\n{np.asarray(doc['T_lidar_camera'])}")
    _say(f"demo finished in {time.perf_counter() - t_all:.0f} s")
    return 0 if same and doc["status"] in ("ok", "ill_conditioned") else 1
