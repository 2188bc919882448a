"""Helpers of the zenoh transport tests: loopback sessions, synthetic data, a checksum engine.

Everything binds to 127.0.0.1 with multicast scouting off; sessions are closed in ``finally``.
"""

from __future__ import annotations

import contextlib
import hashlib
import time

import numpy as np
import zenoh

from evlcal.clients.zenoh_config import loopback_config
from evlcal.service.camera import CameraModel
from evlcal.service.recording import EventArray, LidarInfo, LidarPoints, MemoryRecording

CAMERA = CameraModel(346, 260, 250.0, 250.0, 173.0, 130.0, "plumb_bob", (-0.1, 0.02, 0.001, -0.001))
LIDAR = LidarInfo(name="test-avia", kind="solid_state", deskewable=True, fov_deg=(70.4, 77.2))


from evlcal.clients.remote import free_port  # noqa: E402  (one implementation, shared)


@contextlib.contextmanager
def session_pair(port: int | None = None):
    """(service session listening on a free loopback port, client session connected to it)."""
    port = port or free_port()
    a = zenoh.open(loopback_config(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        b = zenoh.open(loopback_config(connect=[f"tcp/127.0.0.1:{port}"]))
        try:
            yield a, b
        finally:
            b.close()
    finally:
        a.close()


def wait_until(pred, timeout: float = 10.0, period: float = 0.02):
    """Poll ``pred()`` until truthy (returned) or ``timeout`` seconds (AssertionError)."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        last = pred()
        if last:
            return last
        time.sleep(period)
    raise AssertionError(f"condition not met within {timeout} s (last value {last!r})")


def make_recording(seed: int = 0, seconds: float = 1.0, rate: float = 200_000.0, scan_hz: float = 10.0,
                   points_per_scan: int = 2000, t0: int = 1_700_000_000_000_000_000) -> MemoryRecording:
    """Random events and scans with known content (not a scene: the transport only moves bytes)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * rate)
    span = int(seconds * 1e9)
    ev = EventArray(rng.integers(0, CAMERA.width, n), rng.integers(0, CAMERA.height, n),
                    np.sort(rng.integers(0, span, n)) + t0, np.where(rng.random(n) < 0.5, 1, -1))
    parts, stamps = [], []
    period = int(1e9 / scan_hz)
    for k in range(int(seconds * scan_hz)):
        t = t0 + k * period + np.sort(rng.integers(0, period, points_per_scan))
        parts.append(LidarPoints(rng.normal(0, 5, (points_per_scan, 3)), rng.uniform(0, 255, points_per_scan),
                                 t, k))
        stamps.append(int(t[-1]))
    pts = LidarPoints.concatenate(parts)
    return MemoryRecording(ev, pts, camera=CAMERA, lidar=LIDAR, scan_stamps=np.array(stamps), source="test")


def digest(recording) -> dict:
    """Counts and SHA-256 of every column of a recording: equal digests = identical content."""
    ev = recording.events()
    pts = recording.points()

    def h(a) -> str:
        return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()

    return {"events": len(ev), "x": h(ev.x), "y": h(ev.y), "t": h(ev.t), "p": h(ev.p),
            "points": len(pts), "xyz": h(pts.xyz), "refl": h(pts.reflectivity), "pt": h(pts.t),
            "scan": h(pts.scan), "scans": int(recording.scan_count), "stamps": h(recording.scan_table.stamp),
            "camera": recording.camera.to_dict() if recording.camera else None,
            "lidar": recording.lidar.to_dict() if recording.lidar else None}


def digest_engine(recording, params, progress):
    """A test engine: reports what it was given, so the served result proves the data arrived intact."""
    progress(0.5, "hashing")
    out = digest(recording)
    out["params"] = params
    progress(1.0, "done")
    return out
