"""``evlcal demo``: simulate -> serve -> replay -> calibrate -> report, against the ground truth."""

from __future__ import annotations

from pathlib import Path


def run(args) -> int:
    from evlcal.clients.demo import run_demo

    return run_demo(Path(args.workdir), seed=args.seed, static_s=args.static_s, motion_s=args.motion_s)


def register(sub) -> None:
    p = sub.add_parser("demo", help="simulate a rig, serve, replay and calibrate it over zenoh, compare to the truth")
    p.add_argument("--workdir", default="demo-output", help="where the demo writes its files")
    p.add_argument("--seed", type=int, default=0, help="simulator seed")
    p.add_argument("--static-s", type=float, default=1.0, help="static stage length (s)")
    p.add_argument("--motion-s", type=float, default=1.5, help="motion stage length (s)")
    p.set_defaults(func=run)
