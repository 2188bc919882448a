"""``evlcal motion RECORDING --out motion.json [--preview DIR]``: angular velocity per event window.

Writes a JSON object ``{"schema": "evlcal.motion/1", "source", "camera", "windowing",
"cmax", "windows": [...]}``; each window is a dict with ``t_k``, ``t0``, ``t1`` (ns),
``omega`` (rad/s, camera frame, ``R_wc(t+dt) = R_wc(t) Exp(omega dt)``), ``objective``,
``curvature`` (3x3), ``n_events``, ``converged``, ``evaluations``, ``message``, ``accel``
(rad/s^2 assumed in the warp, or null).  Later stages add their own keys (e.g. LiDAR
poses) to the same per-window dicts.  Hot pixels (found in the static stage) are ignored
unless ``--keep-hot-pixels``.
"""

from __future__ import annotations

import json
from pathlib import Path

from . import add_recording_args, open_from_args

SCHEMA = "evlcal.motion/1"
MS = 1_000_000


def run(args) -> int:
    from evlcal.service.cmax import CmaxConfig, estimate_motion
    from evlcal.service.errors import MotionError
    from evlcal.service.event_window import hot_pixels, plan_windows

    rec = open_from_args(args)
    if rec.camera is None:
        raise MotionError(f"{args.recording}: the recording has no camera model; pass --camera FILE.yaml")
    t0 = None if args.t0 is None else int(args.t0)
    t1 = None if args.t1 is None else int(args.t1)
    plan = plan_windows(rec, t0, t1, mode=args.window_mode,
                        duration_ns=None if args.window_ms is None else int(args.window_ms * MS),
                        count=args.window_events,
                        spacing_ns=None if args.spacing_ms is None else int(args.spacing_ms * MS))
    if not len(plan):
        raise MotionError(f"{args.recording}: no event window fits in [{plan.t_start}, {plan.t_end}) ns")
    cfg = CmaxConfig(polarity=args.polarity, sigma_px=args.sigma)
    preview = Path(args.preview) if args.preview else None
    mask = None if args.keep_hot_pixels else hot_pixels(rec)
    results = estimate_motion(rec, plan, cfg, pixel_mask=mask, acceleration=not args.constant_velocity)
    doc = {
        "schema": SCHEMA,
        "source": str(args.recording),
        "camera": rec.camera.to_dict(),
        "convention": "omega: camera angular velocity in the camera frame, R_wc(t+dt) = R_wc(t) Exp(omega dt)",
        "windowing": plan.to_dict(),
        "cmax": {"sigma_px": cfg.sigma_px, "polarity": cfg.polarity,
                 "acceleration_pass": not args.constant_velocity,
                 "hot_pixels": [] if mask is None else [[int(x), int(y)] for y, x in zip(*mask.nonzero())]},
        "windows": [r.to_dict() for r in results],
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1))
    if preview is not None:
        from evlcal.service.motion_preview import write_previews

        write_previews(rec, results, preview, cfg, pixel_mask=mask)
    n_ok = sum(r.converged for r in results)
    print(f"{len(results)} windows ({plan.reason}); {n_ok} converged; written to {out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("motion", help="angular velocity per event window by contrast maximisation")
    add_recording_args(p)
    p.add_argument("--out", required=True, metavar="motion.json", help="output JSON")
    p.add_argument("--preview", metavar="DIR", help="write blurred vs sharp event image PNGs here")
    p.add_argument("--t0", type=int, help="start of the motion stage, ns (default: detected from the event rate)")
    p.add_argument("--t1", type=int, help="end of the motion stage, ns (default: detected)")
    p.add_argument("--window-mode", choices=("auto", "duration", "count"), default="auto",
                   help="window policy (default auto: from the event rate)")
    p.add_argument("--window-ms", type=float, help="window duration in duration mode (ms)")
    p.add_argument("--window-events", type=int, help="events per window in count mode")
    p.add_argument("--spacing-ms", type=float, help="spacing between window centres (ms, default 50)")
    p.add_argument("--sigma", type=float, default=1.0, help="Gaussian smoothing of the event image (px)")
    p.add_argument("--polarity", action="store_true", help="polarity-weighted image (Eq. 1) instead of counts")
    p.add_argument("--constant-velocity", action="store_true",
                   help="skip the second pass with the angular acceleration from neighbouring windows")
    p.add_argument("--keep-hot-pixels", action="store_true", help="do not mask hot pixels")
    p.set_defaults(func=run)
