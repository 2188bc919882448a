"""``evlcal demo``: the main job, run end to end on synthetic data.

The demo grows with the project.  Each stage that is built runs; each that is
not yet built is printed as such - the demo never pretends.
"""

from __future__ import annotations

import sys
from pathlib import Path

__all__ = ["run_demo", "STAGES"]

# (name, built?) in pipeline order; flipped to True as the issues land.
STAGES = [
    ("write a small recording (native HDF5) and inspect it", True),
    ("simulate a DAVIS346 + Livox Avia rig with ground truth", False),
    ("serve: start the zenoh calibration service in-process", False),
    ("replay the recording through zenoh", False),
    ("calibrate: static edges, contrast maximisation, GICP, factor graph", False),
    ("report the result against the ground truth", False),
]


def _tiny_recording():
    import numpy as np

    from evlcal.service.camera import CameraModel
    from evlcal.service.recording import EventArray, LidarInfo, LidarPoints, MemoryRecording

    rng = np.random.default_rng(0)
    cam = CameraModel(346, 260, 250.0, 250.0, 173.0, 130.0, "plumb_bob", (-0.3, 0.1, 0.0, 0.0, 0.0))
    n = 100_000
    t = np.sort(rng.integers(0, 1_000_000_000, n)).astype(np.int64)
    ev = EventArray(rng.integers(0, 346, n), rng.integers(0, 260, n), t, rng.choice([-1, 1], n))
    scans = []
    for s in range(10):
        m = 2400
        scans.append(LidarPoints(rng.normal(0, 1, (m, 3)) + [5, 0, 0], rng.uniform(0, 255, m),
                                 s * 100_000_000 + np.sort(rng.integers(0, 100_000_000, m)), s))
    return MemoryRecording(ev, LidarPoints.concatenate(scans), camera=cam,
                           lidar=LidarInfo("synthetic", "solid_state"), source="demo: random events and points")


def run_demo(workdir: Path) -> int:
    from evlcal.clients.inspect import describe
    from evlcal.service.io import open_recording, write_native

    workdir.mkdir(parents=True, exist_ok=True)
    print("evlcal demo - stages:")
    for name, built in STAGES:
        print(f"  [{'built' if built else 'not built yet'}] {name}")
    print()
    path = workdir / "tiny.h5"
    write_native(path, _tiny_recording())
    print(f"wrote {path}; `evlcal inspect` says:")
    print(describe(open_recording(path)))
    missing = [n for n, b in STAGES if not b]
    if missing:
        print(f"\nnot built yet, so not run: {'; '.join(missing)}", file=sys.stderr)
    return 0
