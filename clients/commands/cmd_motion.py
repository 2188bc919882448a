"""``evlcal motion RECORDING --out motion.json [--preview DIR]``: angular velocity per event window.

Writes a JSON object ``{"schema": "evlcal.motion/1", "source", "camera", "windowing",
"cmax", "windows": [...]}``; each window is a dict with ``t_k``, ``t0``, ``t1`` (ns),
``omega`` (rad/s, camera frame, ``R_wc(t+dt) = R_wc(t) Exp(omega dt)``), ``objective``,
``curvature`` (3x3), ``n_events``, ``converged``, ``evaluations``, ``message``, ``accel``
(rad/s^2 assumed in the warp, or null).  Later stages add their own keys (e.g. LiDAR
poses) to the same per-window dicts.  Hot pixels (found in the static stage) are ignored
unless ``--keep-hot-pixels``.

LiDAR (unless ``--no-lidar`` or the recording has no LiDAR points): each window also gets
``"lidar"``: ``T_lidar0_lidark`` (4x4, the LiDAR at ``t_k`` in the frame of the static
stage), ``information`` (6x6, [rotation, translation], right perturbation), ``ok`` (the
success flag; ``reason`` says why not), ``fitness``, ``rmse_m``, ``num_points``,
``half_window_ns``; the document gets a top-level ``"lidar"`` summary with the extrinsic
used (``--extrinsic FILE``: a JSON with ``T_lidar_camera`` or a result.json; default the
paper's nominal extrinsic).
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
    X = None
    if not args.no_lidar:  # a bad --extrinsic fails before the long work
        from evlcal.clients.extrinsic_io import read_extrinsic

        X = read_extrinsic(args.extrinsic or "nominal")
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
    lidar_msg = "" if args.no_lidar else _add_lidar(doc, rec, results, X, args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1))
    if preview is not None:
        from evlcal.service.motion_preview import write_previews

        write_previews(rec, results, preview, cfg, pixel_mask=mask)
    n_ok = sum(r.converged for r in results)
    print(f"{len(results)} windows ({plan.reason}); {n_ok} converged{lidar_msg}; written to {out}")
    return 0


def _add_lidar(doc: dict, rec, results, X, args) -> str:
    """Per-window LiDAR poses into ``doc`` (see the module doc); returns a note for the summary line.
    A LiDAR-side failure (no static interval, ...) is reported in ``doc["lidar"]["error"]`` and
    on stderr; the angular velocities are still written."""
    import sys

    from evlcal.service.errors import EvlcalError
    from evlcal.service.motion_lidar import lidar_poses

    if rec.point_count == 0:
        doc["lidar"] = None
        return "; no LiDAR points, no LiDAR poses"
    try:
        poses, summary = lidar_poses(rec, results, X)
    except EvlcalError as exc:
        doc["lidar"] = {"error": str(exc), "T_lidar_camera": X.tolist()}
        print(f"evlcal motion: no LiDAR poses: {exc}", file=sys.stderr)
        return "; LiDAR poses failed (see stderr)"
    summary["extrinsic_source"] = str(args.extrinsic) if args.extrinsic else "nominal"
    doc["lidar"] = summary
    for w, p in zip(doc["windows"], poses):
        w["lidar"] = p
    return f"; LiDAR localised in {summary['windows_ok']} of {len(poses)}"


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
    p.add_argument("--extrinsic", metavar="FILE.json",
                   help="T_lidar_camera used to deskew the LiDAR (JSON with T_lidar_camera, or a result.json; "
                        "default: the nominal extrinsic)")
    p.add_argument("--no-lidar", action="store_true", help="angular velocities only, no LiDAR poses")
    p.set_defaults(func=run)
