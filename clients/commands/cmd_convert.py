"""``evlcal convert IN OUT.h5``: any readable recording to the native HDF5 format."""

from __future__ import annotations

from pathlib import Path

from evlcal.service.errors import ReaderError

from . import add_recording_args, open_from_args


def run(args) -> int:
    from evlcal.service.io import write_native

    out = Path(args.output)
    if out.suffix not in (".h5", ".hdf5"):
        raise ReaderError(f"convert writes the native HDF5 format: output {str(out)!r} should end in .h5")
    rec = open_from_args(args)
    write_native(out, rec)
    print(f"wrote {out}: {rec.event_count} events, {rec.scan_count} scans, {rec.point_count} points")
    return 0


def register(sub) -> None:
    p = sub.add_parser("convert", help="convert a recording to evlcal's native HDF5 format")
    add_recording_args(p)
    p.add_argument("output", help="output .h5 path")
    p.set_defaults(func=run)
