"""The service from other commands: ``evlcal calibrate --remote ID`` and ``evlcal demo``.

* :func:`remote_calibrate` asks a running service (any zenoh configuration, from the shared
  ``--config``/``--connect`` options) to calibrate a rig and waits for the result.
* :func:`loopback_service` runs a service in this process on 127.0.0.1 (a free port, no
  multicast) with a client session connected to it - everything closed on exit.
* :func:`calibrate_via_service` streams a recording through such a service at maximum speed
  and calibrates it there: the same path a live rig takes, in one call.
"""

from __future__ import annotations

import contextlib
import socket
from typing import Iterator

import zenoh

from evlcal.service.node import Engine, ServiceNode
from evlcal.service.recording import Recording

from .replay import replay, wait_accepted
from .sdk import Result, Rig
from .zenoh_config import loopback_config, open_session

__all__ = ["remote_calibrate", "loopback_service", "calibrate_via_service", "free_port"]


def remote_calibrate(args, params: dict, *, timeout: float | None = None, progress: bool = True) -> Result:
    """Calibrate rig ``args.remote`` on a running service; ``args`` carries the zenoh options of
    :func:`~evlcal.clients.zenoh_config.add_zenoh_args`.  Raises CalibrationError if the job failed."""
    session = open_session(args)
    try:
        rig = Rig(session, args.remote, namespace=getattr(args, "namespace", "evlcal"))
        return rig.calibrate(timeout=timeout, progress=progress, **params)
    finally:
        session.close()


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    s = socket.socket()
    try:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
    finally:
        s.close()


@contextlib.contextmanager
def loopback_service(*, engine: Engine | None = None, store=":memory:", namespace: str = "evlcal",
                     **node_kwargs) -> Iterator[tuple[ServiceNode, zenoh.Session]]:
    """``(node, client_session)``: a service and a client session on 127.0.0.1, closed on exit."""
    port = free_port()
    srv = zenoh.open(loopback_config(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        cli = zenoh.open(loopback_config(connect=[f"tcp/127.0.0.1:{port}"]))
        try:
            with ServiceNode(srv, namespace=namespace, store=store, engine=engine, **node_kwargs) as node:
                yield node, cli
        finally:
            cli.close()
    finally:
        srv.close()


def calibrate_via_service(recording: Recording, params: dict | None = None, *, rig_id: str = "demo",
                          engine: Engine | None = None, progress: bool = True,
                          timeout: float | None = None) -> tuple[Result, dict]:
    """Replay ``recording`` through an in-process service at maximum speed, calibrate it there;
    returns ``(result, replay_stats)``.  Raises CalibrationError if the job failed."""
    with loopback_service(engine=engine) as (node, cli):
        rig = Rig(cli, rig_id)
        try:
            rig.wait_for_service()
            stats = replay(recording, rig, rate=None, progress=progress)
            wait_accepted(rig, stats, timeout=60)
            res = rig.calibrate(timeout=timeout, progress=progress, **(params or {}))
        finally:
            rig.close()
    return res, stats
