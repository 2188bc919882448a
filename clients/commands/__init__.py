"""Sub-commands of ``evlcal``: one ``cmd_<name>.py`` module each, with ``register(subparsers)``.

:func:`add_recording_args` and :func:`open_from_args` give every command that
reads a recording the same ``--camera``, ``--events-topic`` and ``--lidar-topic``.
"""

from __future__ import annotations

import argparse

__all__ = ["add_recording_args", "open_from_args"]


def add_recording_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="ROS 1/2 bag, DSEC-style events .h5 or evlcal native .h5")
    p.add_argument("--camera", metavar="FILE.yaml",
                   help="camera intrinsics (ROS camera_calibration or Kalibr camchain YAML) when the "
                        "recording has none, or to override them")
    p.add_argument("--events-topic", help="events topic (default: detected by message type)")
    p.add_argument("--lidar-topic", help="LiDAR topic (default: detected by message type)")


def open_from_args(args):
    from evlcal.service.io import open_recording

    return open_recording(args.recording, camera=args.camera, events_topic=args.events_topic,
                          lidar_topic=args.lidar_topic)
