"""``evlcal robustness INPUT --trials 40 --rot-deg 3 --trans-m 0.2 [--truth T.json] --out DIR``.

The paper's protocol (:mod:`evlcal.clients.robustness`): calibrate from ``--trials`` starts
around the nominal (or ``--center FILE``) rotated by ``--rot-deg`` about a random axis and
translated by ``--trans-m`` in a random direction (``--seed``).  Writes ``DIR/trials.json``
(schema ``evlcal.robustness/1``: every start, result and error, and a summary) and
``DIR/robustness.png`` (initial values grey, converged values coloured; deviations from the
centre).  Prints the spread and, with ``--truth`` (any file ``--init`` accepts, e.g. the
simulator's ``*.truth.json``), how many trials end within ``--tol-deg`` / ``--tol-m`` of it.

Exit 0 when every trial produced a result (and, with a truth, all are within tolerance);
4 otherwise; 2 bad input.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from . import add_recording_args, open_from_args


def run(args) -> int:
    from tqdm import tqdm

    from evlcal.clients.extrinsic_io import read_extrinsic
    from evlcal.clients.params_io import params_from_args
    from evlcal.clients.report import robustness_figure, write_png
    from evlcal.clients.robustness import SCHEMA, perturbed_starts, run_trials, summarise
    from evlcal.service.errors import CalibrationError

    params = params_from_args(args)
    params.pop("init", None)
    center = read_extrinsic(args.center)
    truth = read_extrinsic(args.truth) if args.truth else None
    starts = perturbed_starts(center, args.trials, args.rot_deg, args.trans_m, args.seed)
    first, stop = 0, args.trials
    if args.trial_range:
        try:
            first, stop = (int(v) for v in args.trial_range.split(":"))
        except ValueError:
            raise CalibrationError(f"--trial-range {args.trial_range!r}: expected FIRST:STOP (e.g. 0:20)") from None
        if not 0 <= first < stop <= args.trials:
            raise CalibrationError(f"--trial-range {args.trial_range!r}: need 0 <= FIRST < STOP <= --trials "
                                   f"({args.trials})")
        starts = starts[first:stop]
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CalibrationError(f"output directory {out}: {exc.strerror}") from None
    rec = open_from_args(args)

    outer = tqdm(total=len(starts), desc="trials", file=sys.stderr, disable=args.quiet, position=0)
    inner = tqdm(total=1000, desc="trial 1", file=sys.stderr, disable=args.quiet, position=1, leave=False,
                 bar_format="{percentage:3.0f}%|{bar}| {desc}")
    state = {"i": 0}

    def progress(i: int, f: float, msg: str) -> None:
        if i != state["i"]:
            outer.update(i - state["i"])
            state["i"] = i
        inner.n = int(1000 * f)
        inner.set_description_str(f"trial {i + 1}: {msg}", refresh=True)

    try:
        trials = run_trials(rec, starts, params, center=center, truth=truth, tol_deg=args.tol_deg, tol_m=args.tol_m,
                            progress=progress)
        outer.update(len(starts) - state["i"])
        for t in trials:  # numbered as in the full seeded set
            t["trial"] += first
    finally:
        inner.close()
        outer.close()
    summary = summarise(trials, truth=truth, center=center, tol_deg=args.tol_deg, tol_m=args.tol_m)
    doc = {"schema": SCHEMA, "source": str(args.recording), "center": center.tolist(),
           "truth": None if truth is None else truth.tolist(), "rot_deg": args.rot_deg, "trans_m": args.trans_m,
           "seed": args.seed, "trial_range": [first, stop], "params": params,
           "deviation": "[roll, pitch, yaw] deg = Log(R R_center^T) (LiDAR frame); [x, y, z] m = t - t_center",
           "summary": summary, "trials": trials}
    (out / "trials.json").write_text(json.dumps(doc, indent=1))

    start_dev = np.array([t["start_deviation"] for t in trials])
    res_dev = np.array([t["result_deviation"] if t["result_deviation"] is not None else [np.nan] * 6
                        for t in trials])
    if truth is not None:
        ok = np.array([bool(t.get("within_tolerance")) for t in trials])
    else:
        ok = np.array([t["status"] in ("ok", "ill_conditioned") for t in trials])
    title = (f"{len(trials)} trials from {Path(str(args.recording)).name}: start {args.rot_deg:g} deg / "
             f"{args.trans_m:g} m off the centre (seed {args.seed})")
    if truth is not None:
        title += f"; {summary['within_tolerance']}/{len(trials)} within {args.tol_deg:g} deg / {args.tol_m:g} m of truth"
    fig = robustness_figure(start_dev, res_dev, truth_dev=None if truth is None else np.array(summary["truth_deviation"]),
                            converged=ok, title=title)
    write_png(out / "robustness.png", fig)

    print(f"{summary['with_result']}/{summary['trials']} trials gave a result "
          f"({', '.join(f'{k}: {v}' for k, v in summary['status_counts'].items())})")
    if summary["with_result"]:
        sd, rg = summary["result_deviation_std"], summary["result_deviation_range"]
        print(f"spread of the results (std): rotation [{sd[0]:.3f} {sd[1]:.3f} {sd[2]:.3f}] deg, translation "
              f"[{100 * sd[3]:.2f} {100 * sd[4]:.2f} {100 * sd[5]:.2f}] cm; range rotation "
              f"[{rg[0]:.3f} {rg[1]:.3f} {rg[2]:.3f}] deg, translation [{100 * rg[3]:.2f} {100 * rg[4]:.2f} "
              f"{100 * rg[5]:.2f}] cm; farthest from the median {summary['max_from_median_deg']:.3f} deg / "
              f"{100 * summary['max_from_median_m']:.2f} cm")
    if truth is not None:
        print(f"within {args.tol_deg:g} deg / {args.tol_m:g} m of the truth: {summary['within_tolerance']} of "
              f"{len(trials)}" + (f" (median error {summary['median_error_deg']:.3f} deg / "
                                  f"{100 * summary['median_error_m']:.2f} cm)" if summary["with_result"] else ""))
    if "trials_with_extra_starts" in summary:
        print(f"starts: {summary['trials_with_extra_starts']} trials ran more than one, "
              f"{summary['trials_with_restarts']} restarted from a doubtful best, {summary['doubtful']} still doubtful "
              f"at the end; CPU per trial median {summary['cpu_s_median']:.1f} s")
    print(f"written to {out / 'trials.json'} and {out / 'robustness.png'}")
    all_ok = summary["with_result"] == len(trials) and (truth is None or summary["within_tolerance"] == len(trials))
    return 0 if all_ok else 4


def register(sub) -> None:
    from evlcal.clients.params_io import add_params_args

    p = sub.add_parser("robustness", help="calibrate from many perturbed starts (the paper's robustness protocol)",
                       description="Calibrate from random starts around the nominal; trials.json and a Fig.-7-like "
                                   "PNG. Exit 0 when every trial converged (within tolerance of --truth if given), "
                                   "4 otherwise, 2 bad input.")
    add_recording_args(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (trials.json, robustness.png)")
    p.add_argument("--trials", type=int, default=40, help="number of trials (40)")
    p.add_argument("--rot-deg", type=float, default=3.0, help="start rotation error about a random axis, deg (3)")
    p.add_argument("--trans-m", type=float, default=0.2, help="start translation error in a random direction, m (0.2)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random starts (0)")
    p.add_argument("--trial-range", metavar="FIRST:STOP",
                   help="run only these of the --trials seeded starts (to split one protocol over processes)")
    p.add_argument("--center", default="nominal", metavar="FILE|nominal",
                   help="extrinsic the starts are drawn around (default: the nominal)")
    p.add_argument("--truth", metavar="FILE", help="true T_lidar_camera (e.g. a simulator *.truth.json)")
    p.add_argument("--tol-deg", type=float, default=0.2, help="tolerance against the truth, deg (0.2)")
    p.add_argument("--tol-m", type=float, default=0.02, help="tolerance against the truth, m (0.02)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_params_args(p)
    p.set_defaults(func=run)
