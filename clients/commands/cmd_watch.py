"""``evlcal watch ID``: print the service's online estimates (and, with --status, the rig status)."""

from __future__ import annotations

import json


def run(args) -> int:
    from evlcal.clients.sdk import Rig
    from evlcal.clients.zenoh_config import open_session

    session = open_session(args)
    try:
        rig = Rig(session, args.rig, namespace=args.namespace)
        if args.status:
            print(json.dumps(rig.status(), indent=2))
            return 0
        for doc in rig.watch(timeout=args.timeout, count=args.count):
            print(json.dumps(doc), flush=True)
    finally:
        session.close()
    return 0


def register(sub) -> None:
    from evlcal.clients.zenoh_config import add_zenoh_args

    p = sub.add_parser("watch", help="print online estimates of a rig as the service publishes them")
    p.add_argument("rig", help="rig id")
    p.add_argument("--count", type=int, help="stop after this many estimates")
    p.add_argument("--timeout", type=float, help="stop when none arrives for this many seconds")
    p.add_argument("--status", action="store_true", help="print the rig's status document once and exit")
    add_zenoh_args(p)
    p.set_defaults(func=run)
