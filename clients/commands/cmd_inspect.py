"""``evlcal inspect PATH``: print what a recording holds."""

from __future__ import annotations

import json

from . import add_recording_args, open_from_args


def run(args) -> int:
    from evlcal.clients.inspect import describe

    rec = open_from_args(args)
    print(json.dumps(rec.summary(), indent=2) if args.json else describe(rec))
    return 0


def register(sub) -> None:
    p = sub.add_parser("inspect", help="print what a recording holds")
    add_recording_args(p)
    p.add_argument("--json", action="store_true", help="machine-readable summary")
    p.set_defaults(func=run)
