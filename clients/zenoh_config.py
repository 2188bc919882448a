"""One way for every command that talks zenoh to configure its session.

``--config FILE.json5`` takes any zenoh configuration (mode, endpoints, TLS,
access control).  Without it the session is zenoh's default **peer** mode
(multicast scouting on the local network, so a service and its clients on one
machine find each other with no router).  ``--connect`` / ``--listen`` add
endpoints and ``--mode`` overrides the mode on top of either.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import zenoh

from evlcal.service.errors import ServiceError

__all__ = ["add_zenoh_args", "make_config", "config_from_args", "open_session", "loopback_config"]

_MODES = ("peer", "client", "router")


def add_zenoh_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("zenoh")
    g.add_argument("--config", metavar="FILE.json5", help="zenoh configuration file (default: peer mode)")
    g.add_argument("--mode", choices=_MODES, help="zenoh mode, overriding the configuration")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable)")
    g.add_argument("--namespace", default="evlcal", help="key namespace of the service (default: evlcal)")


def make_config(config_file: str | Path | None = None, *, mode: str | None = None,
                connect: list[str] | None = None, listen: list[str] | None = None,
                multicast: bool | None = None) -> zenoh.Config:
    """A :class:`zenoh.Config` from an optional JSON5 file plus overrides."""
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ServiceError(f"zenoh config {path}: no such file")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise ServiceError(f"zenoh config {path}: {exc}") from None
    else:
        cfg = zenoh.Config()
    try:
        if mode is not None:
            if mode not in _MODES:
                raise ServiceError(f"zenoh mode {mode!r} is not one of {', '.join(_MODES)}")
            cfg.insert_json5("mode", json.dumps(mode))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if multicast is not None:
            cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    except ServiceError:
        raise
    except Exception as exc:
        raise ServiceError(f"zenoh configuration: {exc} (mode={mode!r}, connect={connect}, listen={listen})") from None
    return cfg


def loopback_config(*, listen: list[str] | None = None, connect: list[str] | None = None,
                    mode: str = "peer") -> zenoh.Config:
    """A config on 127.0.0.1 only, multicast scouting off (tests, benchmarks)."""
    return make_config(None, mode=mode, listen=listen, connect=connect, multicast=False)


def config_from_args(args) -> zenoh.Config:
    return make_config(getattr(args, "config", None), mode=getattr(args, "mode", None),
                       connect=getattr(args, "connect", None), listen=getattr(args, "listen", None))


def open_session(args_or_config) -> zenoh.Session:
    """Open a session from parsed args or a :class:`zenoh.Config`; close it in ``finally``."""
    cfg = args_or_config if isinstance(args_or_config, zenoh.Config) else config_from_args(args_or_config)
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        raise ServiceError(f"cannot open a zenoh session: {exc}") from None
