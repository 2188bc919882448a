"""The motion stage (paper III-C): contrast maximisation per event window and the
camera's rotation track.  Times int64 ns; omega in the camera body frame, rad/s."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .errors import CalibrationError
from .recording import Recording

__all__ = ["run_motion_stage"]

_CHAINS = 2  # contrast maximisation runs in this many independent warm-started runs of windows


def _solve_run(cm, items, step=None) -> list:
    """Contrast maximisation of consecutive windows ``(events, t_k, t0, t1)``, each warm-started
    from the previous window's omega when that converged (else from the coarse initialisation).
    Returns every window's :class:`~evlcal.service.cmax.WindowMotion` (edge pixels included)."""
    out = []
    omega = None
    for i, (ev, t_k, t0, t1) in enumerate(items):
        res = cm.solve(ev, t_k, omega, t0=t0, t1=t1, with_edges=True)
        omega = res.omega if res.converged and np.all(np.isfinite(res.omega)) else None
        out.append(res)
        if step is not None:
            step(i)
    return out


def _remote_run(camera, cmax_cfg, items) -> list:
    """:func:`_solve_run` in a helper process (:mod:`.parallel`)."""
    from .cmax import ContrastMaximizer

    return _solve_run(ContrastMaximizer(camera, cmax_cfg), items)


def _submit_runs(rec: Recording, cmax_cfg, runs: list, workers: int) -> list:
    """Send the runs to a helper process; ``[(executor, future), ...]`` ([] without a helper)."""
    from . import parallel

    exs = parallel.helpers(1) if workers > 1 and runs else []
    if not exs:
        return []
    out = []
    for run in runs:
        items = [(rec.events(t0, t1), t_k, t0, t1) for t_k, t0, t1 in run]
        f = parallel.submit(exs[0], _remote_run, rec.camera, cmax_cfg, items)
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
    ``cmax_max_events``, ``max_windows`` and ``workers`` are read; with ``workers`` > 1 the
    second half of the windows is solved by a helper process, the same result). The motion interval is
    ``cfg.motion_interval_ns`` or, by default, from ``t_static_end`` (ns) to the end of
    the recording. Returns ``(plan, motions, track, R_abs, (m0, m1))``: the window plan,
    the converged :class:`CmaxResult` of at most ``max_windows`` windows (evenly
    spread), the :class:`RotationTrack` through all converged omegas (camera body
    frame, rad/s), ``R_abs[k] = R_cam(m0)_cam(t_k)`` and the interval in ns.
    Raises :class:`CalibrationError` when fewer than four windows converge."""
    from .cmax import CmaxConfig, ContrastMaximizer
    from .event_window import plan_windows
    from .registration import RotationTrack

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
    cmax_cfg = CmaxConfig(max_events=int(cfg.cmax_max_events))
    cm = ContrastMaximizer(rec.camera, cmax_cfg)
    # the windows in _CHAINS contiguous runs, each warm-started along itself (its first window
    # from the coarse initialisation): independent, so a helper process solves the later runs
    # while this one solves the first; the split does not depend on the number of workers
    bounds = np.linspace(0, len(wins), min(_CHAINS, max(1, len(wins))) + 1).round().astype(int)
    runs = [[(w.t_k, w.t0, w.t1) for w in wins[bounds[c]:bounds[c + 1]]] for c in range(len(bounds) - 1)]
    futs = _submit_runs(rec, cmax_cfg, runs[1:], int(getattr(cfg, "workers", 1)))
    n_all = len(wins)

    def step(i):
        progress(0.15 + 0.35 * (i + 1) / n_all, f"contrast maximisation {i + 1}/{n_all}")

    results = _solve_run(cm, [(rec.events(t0, t1), t_k, t0, t1) for t_k, t0, t1 in runs[0]], step)
    for c, run in enumerate(runs[1:], start=1):
        got = _collect(futs[c - 1]) if c - 1 < len(futs) else None
        if got is None:  # no helper (or it died): solve the run here, with the same result
            got = _solve_run(cm, [(rec.events(t0, t1), t_k, t0, t1) for t_k, t0, t1 in run])
        results.extend(got)
        step(bounds[c + 1] - 1)
    motions = [r for r in results if r.converged and np.all(np.isfinite(r.omega))]
    if len(motions) < 4:
        raise CalibrationError(f"contrast maximisation converged in only {len(motions)} of {len(wins)} motion "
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
    return plan, motions, track, R_abs, (m0, m1)
