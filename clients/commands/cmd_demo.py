"""``evlcal demo``: the main job on synthetic data."""

from __future__ import annotations

from pathlib import Path


def run(args) -> int:
    from evlcal.clients.demo import run_demo

    return run_demo(Path(args.workdir))


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the demonstration end to end on synthetic data")
    p.add_argument("--workdir", default="demo-output", help="where the demo writes its files")
    p.set_defaults(func=run)
