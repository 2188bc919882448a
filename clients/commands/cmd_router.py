"""``evlcal router``: a zenoh router in a Python process (when no ``zenohd`` is installed)."""

from __future__ import annotations

import signal
import sys
import threading


def run(args) -> int:
    from evlcal.clients.zenoh_config import make_config, open_session

    cfg = make_config(args.config, mode="router", connect=args.connect, listen=args.listen)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    session = open_session(cfg)
    try:
        print(f"evlcal router: ready, listening on {', '.join(args.listen) or 'the configured endpoints'}",
              file=sys.stderr, flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        session.close()
    return 0


def register(sub) -> None:
    p = sub.add_parser("router", help="run a zenoh router (for a service and clients on several machines)")
    p.add_argument("--config", metavar="FILE.json5", help="zenoh configuration file")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to connect to (repeatable)")
    p.set_defaults(func=run)
