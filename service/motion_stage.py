"""The motion stage (paper III-C): contrast maximisation per event window and the
camera's rotation track.  Times int64 ns; omega in the camera body frame, rad/s."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .errors import CalibrationError
from .recording import Recording

__all__ = ["run_motion_stage"]


def run_motion_stage(rec: Recording, cfg, t_static_end: int, progress: Callable[[float, str], None]):
    """Contrast maximisation on every motion window and the rotation track.

    ``cfg`` is a :class:`~evlcal.service.calibrator.CalibrateParams` (its fields
    ``motion_interval_ns``, ``window_duration_ns``, ``window_spacing_ns``,
    ``cmax_max_events`` and ``max_windows`` are read). The motion interval is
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
    cm = ContrastMaximizer(rec.camera, CmaxConfig(max_events=int(cfg.cmax_max_events)))
    motions = []
    omega = None
    for i, w in enumerate(wins):
        ev = rec.events(w.t0, w.t1)
        res = cm.solve(ev, w.t_k, omega, t0=w.t0, t1=w.t1, with_edges=True)
        if res.converged and np.all(np.isfinite(res.omega)):
            omega = res.omega
            motions.append(res)
        else:
            omega = None  # re-initialise the next window
        progress(0.15 + 0.35 * (i + 1) / len(wins), f"contrast maximisation {i + 1}/{len(wins)}")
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
