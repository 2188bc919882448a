"""Readers and writers of recordings.

:func:`open_recording` is the one entry point: it detects the format of a path
and returns a :class:`~evlcal.service.recording.Recording`.
"""

from __future__ import annotations

from pathlib import Path

from ..camera import CameraModel
from ..errors import ReaderError
from ..recording import Recording
from .native import NativeRecording, NativeWriter, is_native, write_native

__all__ = ["open_recording", "detect_format", "NativeRecording", "NativeWriter", "write_native"]


def detect_format(path: str | Path) -> str:
    """One of ``native``, ``dsec``, ``rosbag1``, ``rosbag2``; raises :class:`ReaderError` otherwise."""
    p = Path(path)
    if not p.exists():
        raise ReaderError(f"{p}: no such file or directory")
    if p.is_dir():
        if (p / "metadata.yaml").exists() or any(p.glob("*.db3")) or any(p.glob("*.mcap")):
            return "rosbag2"
        raise ReaderError(f"{p}: a directory, but not a ROS 2 bag (no metadata.yaml, *.db3 or *.mcap)")
    with open(p, "rb") as f:
        head = f.read(16)
    if head.startswith(b"#ROSBAG V2.0"):
        return "rosbag1"
    if head.startswith(b"\x89HDF\r\n\x1a\n"):
        return "native" if is_native(p) else "dsec"
    if head.startswith(b"\x89MCAP") or head.startswith(b"SQLite format 3"):
        return "rosbag2"
    raise ReaderError(f"{p}: unknown recording format (first bytes {head[:8]!r}); expected a ROS 1/2 bag, "
                      f"an evlcal native .h5 or a DSEC-style events .h5")


def _load_camera(camera) -> CameraModel | None:
    if camera is None or isinstance(camera, CameraModel):
        return camera
    from .camera_yaml import load_camera_yaml

    return load_camera_yaml(camera)


def open_recording(path: str | Path, *, camera: CameraModel | str | Path | None = None,
                   events_topic: str | None = None, lidar_topic: str | None = None) -> Recording:
    """Open any recording evlcal reads.

    ``camera`` (a :class:`CameraModel` or a ROS ``camera_calibration`` / Kalibr YAML
    path) overrides or supplies the intrinsics; ``events_topic``/``lidar_topic``
    override the topic auto-detection of bags; for a DSEC / M3ED HDF5 file ``events_topic``
    names the events group (e.g. ``/prophesee/right``).
    """
    fmt = detect_format(path)
    cam = _load_camera(camera)
    if fmt == "native":
        return NativeRecording(path, camera=cam)
    if fmt == "dsec":
        from .dsec import DsecRecording

        return DsecRecording(path, camera=cam, group=events_topic)  # e.g. prophesee/right of an M3ED file
    from .rosbag import BagRecording

    return BagRecording(path, camera=cam, events_topic=events_topic, lidar_topic=lidar_topic)
