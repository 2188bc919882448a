"""The ``evlcal`` command: parse, call the library, print.  No logic lives here.

Sub-commands live one per module in :mod:`evlcal.clients.commands` (``cmd_*.py``),
each with ``register(subparsers)`` that adds its parser and sets ``func``; they
are discovered, so adding a command touches no shared file.

Exit status: 0 success, 2 bad input (any :class:`EvlcalError`), 3 calibration
result ill-conditioned (written all the same), 4 calibration failed (refinement
rejected by the held-out check; the start is written), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from evlcal.service.errors import EvlcalError

__all__ = ["main", "build_parser", "EXIT_BAD_INPUT"]

EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    from evlcal.clients import commands

    ap = argparse.ArgumentParser(prog="evlcal", description="Target-free event camera + LiDAR extrinsic calibration.")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    names = sorted(m.name for m in pkgutil.iter_modules(commands.__path__) if m.name.startswith("cmd_"))
    for name in names:
        importlib.import_module(f"{commands.__name__}.{name}").register(sub)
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
