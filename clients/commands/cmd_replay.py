"""``evlcal replay RECORDING --rig ID``: stream a recording to the service over zenoh."""

from __future__ import annotations

import json

from . import add_recording_args, open_from_args


def run(args) -> int:
    from evlcal.clients.replay import parse_rate, replay, wait_accepted
    from evlcal.clients.sdk import Rig
    from evlcal.clients.zenoh_config import open_session

    rate = parse_rate(args.rate)
    rec = open_from_args(args)
    session = open_session(args)
    try:
        rig = Rig(session, args.rig, namespace=args.namespace)
        try:
            if args.wait > 0:  # data sent before zenoh routes the service's subscription is lost
                rig.wait_for_service(args.wait)
            stats = replay(rec, rig, rate=rate, window_ms=args.window_ms, progress=not args.quiet)
            if args.wait > 0:  # before the session closes (what zenoh still queues then is lost)
                wait_accepted(rig, stats, timeout=args.confirm_s)
                stats["accepted"] = True
        finally:
            rig.close()
    finally:
        session.close()
    print(json.dumps(stats))
    return 0


def register(sub) -> None:
    from evlcal.clients.zenoh_config import add_zenoh_args

    p = sub.add_parser("replay", help="stream a recording to the service over zenoh, in time order")
    add_recording_args(p)
    p.add_argument("--rig", required=True, help="rig id to stream as")
    p.add_argument("--rate", default="1.0", help="speed relative to the data clock, or 'max' (default 1.0)")
    p.add_argument("--window-ms", type=float, default=20.0, help="data time per event packet (ms)")
    p.add_argument("--wait", type=float, default=10.0,
                   help="seconds to wait for a service subscribed to the rig (0: send at once, to anyone)")
    p.add_argument("--confirm-s", type=float, default=60.0,
                   help="with --wait: seconds to wait for the service to report it holds everything sent")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_zenoh_args(p)
    p.set_defaults(func=run)
