"""The motion stage (paper III-C): contrast maximisation per event window and the
camera's rotation track.  Times int64 ns; omega in the camera body frame, rad/s."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .errors import CalibrationError
from .recording import Recording

__all__ = ["run_motion_stage", "start_motion_stage", "finish_motion_stage", "MotionJob"]

_CHAINS = 2  # contrast maximisation runs in this many independent warm-started runs of windows
# the first run (solved in this process, which meanwhile extracts the static stage's edges and builds
# its map: ~1 s before it starts on its run) holds this share of the windows, the helper's run the rest:
# with halves the helper finished its run 0.8-1.2 s before this process (office 3 s + 4 s, load 5-6), with
# 0.4 0.6 s before (benchmarks/RESULTS.md, issue 7 sixth pass); bench_accuracy office/lab 0-1 with 0.45:
# median 0.068 deg / 0.47 cm, worst 0.081 / 0.62 (halves: 0.070 / 0.49, 0.083 / 0.63).  Fixed, so the runs
# (and the omegas) do not depend on the number of workers or the load
_FIRST_RUN_SHARE = 0.45


def _solve_run(cm, items, step=None) -> list:
    """Contrast maximisation of consecutive windows ``(events, t_k, t0, t1)``, each warm-started
    from the previous window's omega when that converged (else from the coarse initialisation).
    Returns every window's :class:`~evlcal.service.cmax.WindowMotion` (edge pixels included)."""
    out = []
    last = []  # (t_k ns, omega) of the last converged windows, newest last, while they run on
    for i, (ev, t_k, t0, t1) in enumerate(items):
        guess = None
        if last:
            guess = last[-1][1]
            if len(last) == 2:
                # hand-held motion is smooth: extrapolated linearly from the last two windows, the
                # warm start is close enough for the direct Newton refinement more often
                (ta, wa), (tb, wb) = last
                guess = wb + (wb - wa) * ((t_k - tb) / (tb - ta))
        res = cm.solve(ev, t_k, guess, t0=t0, t1=t1, with_edges=True)
        if res.converged and np.all(np.isfinite(res.omega)):
            last = (last + [(int(t_k), res.omega)])[-2:]
        else:
            last = []  # re-initialise the next window
        out.append(res)
        if step is not None:
            step(i)
    return out



def _remote_run(camera, cmax_cfg, items) -> list:
    """:func:`_solve_run` in a helper process (:mod:`.parallel`)."""
    from .cmax import ContrastMaximizer

    return _solve_run(ContrastMaximizer(camera, cmax_cfg), items)


def _remote_run_native(path: str, camera, cmax_cfg, windows) -> list:
    """:func:`_remote_run` on the events of ``windows`` ``(t_k, t0, t1)`` read here from the native
    file ``path`` (the same reads as the calling process's :meth:`Recording.events`; the file kept
    open, :func:`~.io.native.open_kept`); None when the file cannot be opened here (then the calling
    process solves the run, as without a helper)."""
    from .io.native import open_kept
    from .parallel import helper_state

    rec = open_kept(path, helper_state())
    if rec is None:
        return None
    return _remote_run(camera, cmax_cfg, [(rec.events(t0, t1), t_k, t0, t1) for t_k, t0, t1 in windows])


def _submit_runs(rec: Recording, cmax_cfg, runs: list, workers: int) -> list:
    """Send the runs to a helper process; ``[(executor, future), ...]`` ([] without a helper)."""
    from . import parallel

    exs = parallel.helpers(1) if workers > 1 and runs else []
    if not exs:
        return []
    from .io.native import native_path

    out = []
    path = native_path(rec)  # a native file: the helper reads the events itself
    for run in runs:
        if path is not None:  # the helper reads the events (office 3 s + 4 s: 0.12 s of h5 reads and
            # pipe writes of this process before its own share of the windows)
            f = parallel.submit(exs[0], _remote_run_native, path, rec.camera, cmax_cfg, run)
        else:
            f = parallel.submit(exs[0], _remote_run, rec.camera, cmax_cfg,
                                [(rec.events(t0, t1), t_k, t0, t1) for t_k, t0, t1 in run])
        if f is None:
            break
        out.append((exs[0], f))
    return out


def _collect(ex_fut):
    """A helper's run result, or None when the helper was lost (the caller solves it)."""
    from . import parallel

    try:
        return parallel.result(*ex_fut)
    except parallel.HelperLost:
        return None


def run_motion_stage(rec: Recording, cfg, t_static_end: int, progress: Callable[[float, str], None]):
    """Contrast maximisation on every motion window and the rotation track.

    ``cfg`` is a :class:`~evlcal.service.calibrator.CalibrateParams` (its fields
    ``motion_interval_ns``, ``window_duration_ns``, ``window_spacing_ns``,
    ``cmax_max_events``, ``cmax_fit_events``, ``max_windows`` and ``workers`` are read; with
    ``workers`` > 1 the second half of the windows is solved by a helper process, the same
    result). The motion interval is ``cfg.motion_interval_ns`` or, by default, from
    ``t_static_end`` (ns) to the end of the recording. Returns ``(plan, motions, track, R_abs,
    (m0, m1))``: the window plan, the converged :class:`CmaxResult` of at most
    ``max_windows`` windows (evenly spread), the :class:`RotationTrack` through all
    converged omegas (camera body frame, rad/s), ``R_abs[k] = R_cam(m0)_cam(t_k)`` and the
    interval in ns.  Raises :class:`CalibrationError` when fewer than four windows converge.
    :func:`start_motion_stage` + :func:`finish_motion_stage` do the same in two steps, so
    that other work (the static stage's edges) runs here while the helper solves its half."""
    return finish_motion_stage(start_motion_stage(rec, cfg, t_static_end), progress)


class MotionJob:
    """A started motion stage (:func:`start_motion_stage`): the plan, the runs of windows, the
    helper's futures."""

    def __init__(self, rec, cfg, plan, m0, m1, cmax_cfg, runs, futs):
        self.rec, self.cfg, self.plan, self.m0, self.m1 = rec, cfg, plan, m0, m1
        self.cmax_cfg, self.runs, self.futs = cmax_cfg, runs, futs

    def cancel(self) -> None:
        """Drop the helper's work not yet started (the caller gave up, e.g. on an error)."""
        for _ex, f in self.futs:
            f.cancel()


def start_motion_stage(rec: Recording, cfg, t_static_end: int) -> MotionJob:
    """Plan the windows and send the later runs to a helper process (when ``cfg.workers`` > 1)."""
    from .cmax import CmaxConfig
    from .event_polarity import POLARITY_EVENTS
    from .event_window import plan_windows

    if cfg.motion_interval_ns is not None:
        m0, m1 = (int(v) for v in cfg.motion_interval_ns)
    else:
        # the rig moves after the static stage: from its end to the end of the recording
        # (windows where the camera is still fail contrast maximisation and are dropped)
        m0, m1 = int(t_static_end), int(rec.time_range()[1]) + 1
    if cfg.window_duration_ns:
        plan = plan_windows(rec, m0, m1, mode="duration", duration_ns=int(cfg.window_duration_ns),
                            spacing_ns=cfg.window_spacing_ns)
    else:
        plan = plan_windows(rec, m0, m1, spacing_ns=cfg.window_spacing_ns)
    wins = list(plan.windows)  # all of them: the rotation track needs dense angular velocities
    # omega fitted on at most cmax_fit_events events, the sharp image (edge pixels) from up to
    # cmax_max_events; warm starts always refine a subsample first (the direct Newton attempt on
    # all events failed in 34 of 57 warm-started windows of office seed 0, 4 full evaluations
    # each; with it off and the warm start extrapolated CMax took 6.3 s CPU instead of 8.4)
    fit = int(min(cfg.cmax_max_events, getattr(cfg, "cmax_fit_events", cfg.cmax_max_events)))
    # the curvature (3 of ~7 evaluations on all events per window) from every 2nd event: CMax of the 81
    # windows of the office 3 s + 4 s 5.3-6.1 -> 4.7-4.9 s CPU, the same 78 windows converged, median
    # omega error against the truth 1.34 % either way (CmaxConfig.hessian_stride); every 4th: 5.1-6.0 ->
    # 4.8-5.6 s CPU (load 3-5), the same 78 converged, omegas within 0.004 rad/s of stride 2's, median
    # error 1.34 %, curvature shape 1.5 % (median; max 4.5 %) off stride 2's; only its shape is used
    # (estimation.omega_information) and it seeds the Newton steps
    # the edge pixels' polarity (the events' dark-side offset, event_polarity) is voted in the sharp image's
    # own warp, from at most POLARITY_EVENTS (25 k) of its events: the same values to the last bit as
    # event_polarity.edge_polarity of the solved windows, which took 0.36 s CPU after the motion stage (60 windows, office 3 s + 4 s)
    pol = bool(getattr(cfg, "joint", True) and getattr(cfg, "estimate_dark_side", False)
               and getattr(cfg, "estimate_event_lag", False))
    cmax_cfg = CmaxConfig(max_events=fit, image_max_events=int(cfg.cmax_max_events), direct_newton=False,
                          hessian_stride=4, polarity_events=POLARITY_EVENTS if pol else 0)
    # the windows in _CHAINS contiguous runs, each warm-started along itself (its first window
    # from the coarse initialisation): independent, so a helper process solves the later runs
    # while this one solves the first; the split does not depend on the number of workers
    n_ch = min(_CHAINS, max(1, len(wins)))
    bounds = np.linspace(0, len(wins), n_ch + 1).round().astype(int)
    if n_ch == 2:
        bounds[1] = int(round(_FIRST_RUN_SHARE * len(wins)))
    runs = [[(w.t_k, w.t0, w.t1) for w in wins[bounds[c]:bounds[c + 1]]] for c in range(len(bounds) - 1)]
    futs = _submit_runs(rec, cmax_cfg, runs[1:], int(getattr(cfg, "workers", 1)))
    return MotionJob(rec, cfg, plan, m0, m1, cmax_cfg, runs, futs)


def finish_motion_stage(job: MotionJob, progress: Callable[[float, str], None],
                        meanwhile: Callable[[], None] | None = None):
    """Solve the first run here, collect the helper's (or solve them here), build the track;
    returns what :func:`run_motion_stage` returns.  ``meanwhile()`` is called between this process's
    run and collecting the helper's (other work for this process while the helper may still solve)."""
    from .cmax import ContrastMaximizer
    from .registration import RotationTrack

    rec, cfg, m0, m1 = job.rec, job.cfg, job.m0, job.m1
    cm = ContrastMaximizer(rec.camera, job.cmax_cfg)
    n_all = sum(len(r) for r in job.runs)

    def step(i):
        progress(0.15 + 0.35 * (i + 1) / n_all, f"contrast maximisation {i + 1}/{n_all}")

    results = _solve_run(cm, [(rec.events(t0, t1), t_k, t0, t1) for t_k, t0, t1 in job.runs[0]], step) \
        if job.runs else []
    if meanwhile is not None:
        meanwhile()
    done = len(results)
    for c, run in enumerate(job.runs[1:], start=1):
        got = _collect(job.futs[c - 1]) if c - 1 < len(job.futs) else None
        if got is None:  # no helper (or it died): solve the run here, with the same result
            got = _solve_run(cm, [(rec.events(t0, t1), t_k, t0, t1) for t_k, t0, t1 in run])
        results.extend(got)
        done += len(run)
        step(done - 1)
    motions = [r for r in results if r.converged and np.all(np.isfinite(r.omega))]
    if len(motions) < 4:
        raise CalibrationError(f"contrast maximisation converged in only {len(motions)} of {n_all} motion "
                               f"windows over [{m0}, {m1}) ns; the motion stage is unusable")
    times = np.array([m.t_k for m in motions], np.int64)
    track = RotationTrack(times, np.array([m.omega for m in motions]))
    # the graph uses at most max_windows of them, evenly spread
    if len(motions) > cfg.max_windows:
        pick = np.unique(np.linspace(0, len(motions) - 1, cfg.max_windows).round().astype(int))
        motions = [motions[i] for i in pick]
        times = times[pick]
    # camera rotation relative to the static stage (the camera is still before m0)
    R_abs = track.relative(int(m0), times)
    return job.plan, motions, track, R_abs, (m0, m1)
