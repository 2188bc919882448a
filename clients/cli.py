"""The ``evlcal`` command: parse, call the library, print.  No logic lives here.

Exit status: 0 success, 2 bad input (any :class:`EvlcalError`), 3 calibration
result ill-conditioned (written all the same), 1 unexpected failure.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from evlcal.service.errors import EvlcalError

__all__ = ["main", "build_parser"]

EXIT_BAD_INPUT = 2


def _add_recording_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--camera", metavar="FILE.yaml",
                   help="camera intrinsics (ROS camera_calibration or Kalibr camchain YAML) when the "
                        "recording has none, or to override them")
    p.add_argument("--events-topic", help="events topic (default: detected by message type)")
    p.add_argument("--lidar-topic", help="LiDAR topic (default: detected by message type)")


def _open(args):
    from evlcal.service.io import open_recording

    return open_recording(args.recording, camera=args.camera, events_topic=args.events_topic,
                          lidar_topic=args.lidar_topic)


def cmd_inspect(args) -> int:
    from evlcal.clients.inspect import describe

    rec = _open(args)
    if args.json:
        print(json.dumps(rec.summary(), indent=2))
    else:
        print(describe(rec))
    return 0


def cmd_convert(args) -> int:
    from evlcal.service.io import write_native

    rec = _open(args)
    out = Path(args.output)
    if out.suffix not in (".h5", ".hdf5"):
        raise EvlcalError(f"convert writes the native HDF5 format: output {str(out)!r} should end in .h5")
    write_native(out, rec)
    print(f"wrote {out}: {rec.event_count} events, {rec.scan_count} scans, {rec.point_count} points")
    return 0


def cmd_demo(args) -> int:
    from evlcal.clients.demo import run_demo

    return run_demo(Path(args.workdir))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="evlcal", description="Target-free event camera + LiDAR extrinsic calibration.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("inspect", help="print what a recording holds")
    p.add_argument("recording", help="ROS 1/2 bag, DSEC-style events .h5 or evlcal native .h5")
    _add_recording_args(p)
    p.add_argument("--json", action="store_true", help="machine-readable summary")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("convert", help="convert a recording to evlcal's native HDF5 format")
    p.add_argument("recording")
    p.add_argument("output", help="output .h5 path")
    _add_recording_args(p)
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("demo", help="run the demonstration end to end on synthetic data")
    p.add_argument("--workdir", default="demo-output", help="where the demo writes its files")
    p.set_defaults(func=cmd_demo)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except EvlcalError as exc:
        print(f"evlcal {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"evlcal {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
