"""``evlcal calibrate INPUT --out result.json [--init FILE|nominal] [--report DIR] [--remote RIG]``.

Runs :func:`evlcal.service.calibrator.calibrate` on any recording (or, with ``--remote RIG``,
asks a running service to calibrate what it has received for that rig), writes the result
document (``docs/result-schema.md``) and prints a short summary.  Progress bars on stderr.

Exit status: 0 ``ok``; 3 ``ill_conditioned`` (the scene does not constrain all six degrees
of freedom; result written all the same); 4 ``failed`` (the refinement was rejected by the
held-out check; the result holds the start extrinsic, written all the same); 2 bad input
(any EvlcalError, one line on stderr).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from . import add_recording_args, open_from_args

EXIT = {"ok": 0, "ill_conditioned": 3, "failed": 4}


def summary_lines(doc: dict) -> list[str]:
    """Human summary of a result document."""
    from evlcal.clients.extrinsic_io import rpy_deg

    T = np.asarray(doc["T_lidar_camera"], np.float64).reshape(4, 4)
    r = np.round(rpy_deg(T[:3, :3]), 3) + 0.0  # no "-0.000"
    t = T[:3, 3]
    sr = doc.get("std_rotation_deg") or [float("nan")] * 3
    st = doc.get("std_translation_m") or [float("nan")] * 3
    lines = [
        f"status: {doc.get('status')}",
        f"T_lidar_camera: rpy [{r[0]:+.3f} {r[1]:+.3f} {r[2]:+.3f}] deg (R = Rz(yaw) Ry(pitch) Rx(roll)), "
        f"translation [{t[0]:+.4f} {t[1]:+.4f} {t[2]:+.4f}] m",
        f"1-sigma: rotation [{sr[0]:.3f} {sr[1]:.3f} {sr[2]:.3f}] deg, translation "
        f"[{100 * st[0]:.2f} {100 * st[1]:.2f} {100 * st[2]:.2f}] cm (about camera x, y, z)",
    ]
    pp, ph = doc.get("ppre_px"), doc.get("ppre_holdout_px")
    lines.append(f"reprojection error (ppre): {pp:.3f} px on {doc.get('windows_used')} windows; held out: "
                 + (f"{ph:.3f} px on {doc.get('windows_holdout')} windows" if ph is not None else "n/a")
                 + f"; {doc.get('edge_points')} edge points; {doc.get('elapsed_s', float('nan')):.1f} s")
    diag = doc.get("diagnostics") or {}
    if diag.get("event_lag_px") is not None:
        # the event camera's own offsets, estimated with X (a real sensor's latency shows in the lag);
        # dark_side_px < 0 is an event edge on the dark side of the intensity edge
        dark = diag.get("dark_side_px") or 0.0
        lines.append(f"event edges: {diag['event_lag_px']:.2f} px behind the moving edge, "
                     + (f"{-dark:.2f} px towards its dark side" if dark else "dark side not estimated"))
    weak = (doc.get("observability") or {}).get("weak_directions") or []
    if weak:
        lines.append("weak directions: " + "; ".join(
            f"{w.get('name')} (1 sigma {w.get('rotation_deg', float('nan')):.3g} deg, "
            f"{w.get('translation_m', float('nan')):.3g} m)" for w in weak))
    else:
        lines.append("weak directions: none")
    if doc.get("status_reason"):
        lines.append(f"why {doc.get('status')}: {doc['status_reason']}")
    return lines


class _Bar:
    """tqdm bar on stderr fed by the engine's ``progress(fraction, message)``; nothing (and no tqdm
    import, ~0.06 s) when disabled (``--quiet``)."""

    def __init__(self, desc: str, enabled: bool):
        self.bar = None
        self.last = ""
        if not enabled:
            return
        from tqdm import tqdm

        # the stage message goes where tqdm puts {desc}: after the bar, so the bar does not move
        self.bar = tqdm(total=1000, desc="", file=sys.stderr, leave=True,
                        bar_format=desc + ": {percentage:3.0f}%|{bar}| {elapsed} {desc}")

    def __call__(self, fraction: float, message: str) -> None:
        if self.bar is None:
            return
        self.bar.n = int(round(1000 * fraction))
        if message != self.last:
            self.bar.set_description_str(message, refresh=False)
            self.last = message
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _write_json(path: Path, doc: dict) -> None:
    from evlcal.service.errors import CalibrationError

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, indent=1))
    except OSError as exc:
        raise CalibrationError(f"result file {path}: {exc.strerror or exc}") from None


def run(args) -> int:
    from evlcal.clients.extrinsic_io import read_extrinsic
    from evlcal.clients.params_io import params_from_args
    from evlcal.service.errors import CalibrationError

    params = params_from_args(args, validate=not args.remote)
    if args.init is not None:
        params["init"] = read_extrinsic(args.init).tolist()
    out = Path(args.out)
    if args.remote:
        if args.report:
            raise CalibrationError("--report needs the engine's intermediate data (sharp images, poses); "
                                   "it cannot be used with --remote")
        from evlcal.clients.extrinsic_io import rotation_log
        from evlcal.clients.remote import remote_calibrate

        if "init" in params:  # the service takes the start as [rx, ry, rz, tx, ty, tz] (rad, m)
            T0 = np.asarray(params.pop("init"), np.float64).reshape(4, 4)
            params["initial"] = [float(v) for v in np.concatenate([rotation_log(T0[:3, :3]), T0[:3, 3]])]
        res = remote_calibrate(args, params, timeout=args.timeout, progress=not args.quiet)
        doc = res.result
        if not doc or "T_lidar_camera" not in doc:
            raise CalibrationError(f"rig {args.remote!r} job {res.job_id}: the service returned no result document")
        doc = dict(doc)
        doc.setdefault("source", f"remote:{args.remote}")
        _write_json(out, doc)
    else:
        if args.recording is None:
            raise CalibrationError("calibrate needs an INPUT recording (or --remote RIG)")
        from evlcal.service import parallel
        from evlcal.service.calibrator import CalibrateParams, calibrate

        # the helper process starts (~0.5 s of Python start-up) while the recording is opened
        parallel.warm_up(max(0, int(CalibrateParams.from_dict(params).workers) - 1))
        rec = open_from_args(args)
        bar = _Bar("calibrate", not args.quiet)
        try:
            result = calibrate(rec, params, progress=bar)
        finally:
            bar.close()
        doc = dict(result.document)
        doc.setdefault("source", str(args.recording))
        _write_json(out, doc)
        if args.report:
            from evlcal.clients.report import write_calibration_report

            rep = write_calibration_report(rec, result, args.report, n_windows=args.report_windows)
            print(f"report: {len(rep['files'])} images in {rep['directory']}")
    for line in summary_lines(doc):
        print(line)
    print(f"written to {out}")
    return EXIT.get(doc.get("status"), 4)


def register(sub) -> None:
    from evlcal.clients.params_io import add_params_args
    from evlcal.clients.zenoh_config import add_zenoh_args

    p = sub.add_parser("calibrate", help="estimate T_lidar_camera from a recording (or a running service)",
                       description="Estimate the extrinsic T_lidar_camera. Exit 0 ok, 3 ill_conditioned, "
                                   "4 failed (start returned), 2 bad input.")
    add_recording_args(p)
    for a in p._actions:  # INPUT is optional with --remote
        if a.dest == "recording":
            a.nargs = "?"
            a.default = None
            a.help += " (not used with --remote)"
    p.add_argument("--out", required=True, metavar="result.json", help="result document (JSON)")
    p.add_argument("--init", metavar="FILE|nominal",
                   help="start extrinsic: JSON with T_lidar_camera (4x4; a result.json qualifies) or "
                        "quaternion_wxyz + translation_m, or 'nominal' (the default)")
    p.add_argument("--report", metavar="DIR", help="write report PNGs (projections before/after, error histogram)")
    p.add_argument("--report-windows", type=int, default=3, metavar="N", help="windows drawn in the report (3)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_params_args(p)
    g = p.add_argument_group("remote")
    g.add_argument("--remote", metavar="RIG", help="calibrate rig RIG on a running evlcal service instead")
    g.add_argument("--timeout", type=float, default=None, help="seconds to wait for the remote job (default: no limit)")
    add_zenoh_args(p)
    p.set_defaults(func=run)
