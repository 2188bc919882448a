"""``evlcal edges RECORDING --out DIR``: static interval, static cloud, 3D edge cloud.

Writes ``edges.ply`` (the edge cloud P_e, LiDAR frame) and ``depth.png``,
``reflectivity.png``, ``edges.png`` (purple depth edges, blue reflectivity edges)
into DIR, and ``summary.json`` with the interval found and the parameters used.
"""

from __future__ import annotations

import json
from pathlib import Path

from . import add_recording_args, open_from_args


def run(args) -> int:
    from evlcal.service.edges import save_edge_outputs, static_edges
    from evlcal.service.errors import RecordingError

    rec = open_from_args(args)
    interval = None
    if args.interval is not None:
        t_first, _ = rec.time_range()
        a, b = args.interval
        if not b > a:
            raise RecordingError(f"--interval {a} {b}: the end must be after the start (seconds from the start)")
        interval = (t_first + int(round(a * 1e9)), t_first + int(round(b * 1e9)))
    kw = {"depth_priority": not args.no_depth_priority}
    if args.resolution_deg is not None:
        kw["resolution_deg"] = tuple(args.resolution_deg) if len(args.resolution_deg) == 2 else args.resolution_deg[0]
    se = static_edges(rec, interval, max_points=args.max_points, **kw)
    paths = save_edge_outputs(se.result, args.out)
    summary = se.summary()
    t_first, _ = rec.time_range()
    iv = se.interval
    summary["static_interval"]["t0_s_from_start"] = (iv.t0_ns - t_first) * 1e-9
    summary["static_interval"]["t1_s_from_start"] = (iv.t1_ns - t_first) * 1e-9
    summary["files"] = {k: str(v) for k, v in paths.items()}
    (Path(args.out) / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    if args.json:
        print(json.dumps(summary, indent=2, default=float))
        return 0
    print(f"static interval ({iv.source}): {(iv.t0_ns - t_first) * 1e-9:.3f} .. {(iv.t1_ns - t_first) * 1e-9:.3f} s "
          f"from the start ({iv.duration_s:.2f} s, {iv.n_scans} scans)"
          + (f", event rate {iv.event_rate_hz:.4g} Hz" if iv.event_rate_hz is not None else ""))
    for w in iv.warnings:
        print(f"  warning: {w}")
    m = se.result.model
    res = ", ".join(f"{v:.3f}" for v in summary["image"]["resolution_deg"])
    print(f"static cloud: {len(se.cloud)} points; virtual image {m.kind} {m.width}x{m.height} ({res} deg/pixel)")
    c = se.result.edges.counts()
    print(f"edge cloud: {len(se.result.edges)} points ({c['depth']} depth, {c['reflectivity']} reflectivity)")
    for k, v in paths.items():
        print(f"wrote {v}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("edges", help="find the static interval and extract the 3D edge cloud (PLY + PNGs)")
    add_recording_args(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--interval", nargs=2, type=float, metavar=("T0", "T1"),
                   help="static interval in seconds from the start of the recording (default: detected)")
    p.add_argument("--resolution-deg", nargs="+", type=float, metavar="DEG",
                   help="virtual image resolution, one value or horizontal vertical (default: from point density)")
    p.add_argument("--max-points", type=int, default=10_000_000, help="cap on the static cloud (default 10 M)")
    p.add_argument("--no-depth-priority", action="store_true",
                   help="keep reflectivity edges next to depth edges (for comparison)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)
