"""``evlcal serve``: run the calibration service on a zenoh network until interrupted."""

from __future__ import annotations

import argparse

import signal
import sys
import threading


def load_engine(spec: str):
    """``package.module:function`` -> the callable (an alternative calibration engine)."""
    import importlib

    from evlcal.service.errors import ServiceError

    mod, _, func = spec.partition(":")
    if not mod or not func:
        raise ServiceError(f"--engine must be MODULE:FUNCTION, got {spec!r}")
    try:
        fn = getattr(importlib.import_module(mod), func)
    except (ImportError, AttributeError) as exc:
        raise ServiceError(f"--engine {spec!r}: {exc}") from None
    if not callable(fn):
        raise ServiceError(f"--engine {spec!r} is not callable")
    return fn


def run(args) -> int:
    from evlcal.clients.zenoh_config import config_from_args
    from evlcal.service.buffers import BufferLimits
    from evlcal.service.node import run_service

    # calibration jobs run in threads of this process: a short GIL switch interval keeps the
    # ingest threads and queryables responsive while a job computes (measured: bench_ingest --busy)
    sys.setswitchinterval(args.switch_interval_ms / 1000.0)
    import logging

    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    limits = BufferLimits(max_seconds=args.buffer_seconds, max_bytes=int(args.buffer_mb * 1024 ** 2))
    cfg = config_from_args(args)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    def ready(node) -> None:
        print(f"evlcal serve: ready, instance {node.instance}, serving {node.namespace}/"
              f"{{{','.join(node.rig_patterns)}}}, store {node.store.path}", file=sys.stderr, flush=True)

    engine = load_engine(args.engine) if args.engine else None
    run_service(cfg, stop, ready=ready, namespace=args.namespace, rigs=args.rigs, store=args.store,
                limits=limits, engine=engine, queue_bytes=int(args.queue_mb * 1024 ** 2),
                max_payload=int(args.max_packet_mb * 1024 ** 2), job_workers=args.jobs,
                queue_wait_s=args.queue_wait_s, job_process=args.job_process)
    print("evlcal serve: stopped", file=sys.stderr, flush=True)
    return 0


def register(sub) -> None:
    from evlcal.clients.zenoh_config import add_zenoh_args

    p = sub.add_parser("serve", help="run the calibration service over zenoh (docs/service.md)")
    add_zenoh_args(p)
    p.add_argument("--rigs", default="*", help="rig ids served: comma-separated globs (default: every rig)")
    p.add_argument("--store", default="evlcal-service.sqlite", help="SQLite file of jobs and results")
    p.add_argument("--buffer-seconds", type=float, default=120.0, help="per-rig buffer limit in data seconds")
    p.add_argument("--buffer-mb", type=float, default=2048.0, help="per-rig buffer limit in MiB")
    p.add_argument("--queue-mb", type=float, default=512.0, help="per-rig ingest queue limit in MiB")
    p.add_argument("--queue-wait-s", type=float, default=2.0,
                   help="how long a full ingest queue holds the sender back before dropping a packet")
    p.add_argument("--max-packet-mb", type=float, default=64.0, help="largest accepted packet payload in MiB")
    p.add_argument("--jobs", type=int, default=1, help="calibrations run at once")
    p.add_argument("--job-process", action=argparse.BooleanOptionalAction, default=True,
                   help="run each calibration job in a child process, so that it shares no GIL with ingest "
                        "(default; measured: a job in a thread took ingest from 12-43 to 8-26 M events/s)")
    p.add_argument("--switch-interval-ms", type=float, default=1.0,
                   help="Python GIL switch interval of the service process (default 1 ms; Python's is 5)")
    p.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"),
                   help="log to stderr from this level (info: every rejected packet, job start and end)")
    p.add_argument("--engine", metavar="MODULE:FUNCTION",
                   help="calibration engine (default: evlcal.service.calibrator.calibrate)")
    p.set_defaults(func=run)
