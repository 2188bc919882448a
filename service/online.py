"""Online refinement: iSAM2 estimates of ``T_lidar_camera`` as motion windows arrive.

    est = OnlineEstimator(params)
    for doc in est.step(buffer.snapshot()):   # call again whenever more data is buffered
        publish(doc)                          # evlcal.estimate/1

Stages (the batch calibrator's, :mod:`evlcal.service.calibrator`, run incrementally).  A
real online refiner cannot afford every window (0.3-0.5 s of work per 50 ms window on the
loaded 2-core test machine), so each step works on the NEWEST complete window and leaves
the others out (counted, ``windows_skipped``): every estimate is about fresh data and the
cost of a step does not grow with how far behind the worker was.

1. once the static stage is seen (``static_stage.find_static_interval`` succeeds, on the
   last ``static_search_s`` of data, and at least ``motion_lead_s`` of data follows it):
   the static cloud, edge cloud, registration map and the event-window duration, ONCE;
   failed attempts are at least 4x their own cost of data time apart;
2. the rotation track: contrast maximisation on every window (50 ms spacing) whose
   events and the LiDAR half window around its centre are buffered - for the windows
   only sampled for the track the quick solve (BFGS on ``track_events`` events, no
   curvature: 8-30 ms instead of 22-60 ms), chained from the previous omega; a step
   that finds more than ``max_track_windows`` new windows leaves every other older one
   out of the track (100 ms knots still follow hand-held motion, 150 ms do not);
3. per step the newest ``max_backlog`` (1) complete windows are localised: deskewed along
   the track, registered by GICP started from the last localised pose times the track's
   rotation since (the first one from the rotation since the static stage, so the track
   stays dense until then); the window before it is its deskew support;
4. warm-up, in steps: up to ``warmup_backlog`` windows per step, ``warmup_stride``
   windows apart (also across steps: a warm-up over a short burst of motion left the
   translation 4-5 cm off), until ``warmup_windows`` are localised; the hand-eye
   rotation from consecutive localised pairs at most ``pair_max_s`` apart (camera
   rotation between them along the track - local, so the quick track's drift does not
   enter - and the LiDAR's from the two GICP poses) once they turned about two axes
   (``min_axis_spread_deg``), the translation from the rotation pivot of the GICP
   poses; in that step the :class:`~evlcal.factors.graph.IncrementalCalibrationGraph`
   starts there with all warm-up windows at once, associated at 12 px then re-associated
   at 3 px until X stops moving (the batch calibrator's gates: the graph recovers a
   hand-eye start 1-2.7 deg off), and again from the hand-eye rotation with the given /
   nominal translation (``warmup_second_start``; the batch calibrator's two starts): the
   one that fits the warm-up windows better is kept (on 6 windows over a 1 s burst the
   pivot's batch ended 6.8 cm off where the nominal translation's ended 0.9 cm, and 6
   windows started AT the truth ended up to 9 cm off: :meth:`OnlineEstimator._warm_up_batch`);
   that step (~1 s, 2 s under load) holds its document
   back (``warmup_silent``): the next step's estimate, about a window completed just before
   it, is the first published (the held one only if no newer window comes: :meth:`flush`);
5. each later step: the newest window associated at the current estimate (3 px) and
   added (point-to-edge and GICP pose prior; the camera rotation with its hand-eye and
   rotation-between factors only next to an adjacent window: the between measurement is
   a two-omega trapezoid, wrong across left-out windows), the last
   ``reassociate_windows`` windows and the ``refresh_windows`` associated longest ago
   (``refresh_unsettled`` while the estimate has not settled) re-associated
   (``replace_association``), one document published;
6. rebuilds: once ``sweep_first`` windows are integrated (then ``sweep_factor`` times as
   many, ...), and when new windows fit badly, the graph is built again over every window
   from the current estimate and solved as the warm-up batch, then probed across the
   x-rotation / y-translation (and y-rotation / x-translation) valleys of the cost, the new
   candidates fitted without the edges of every third window; one is kept only when it fits
   those held-out windows better than the old graph (:meth:`OnlineEstimator._rebuild`;
   with ``rebuild`` False: sweeps, every window re-associated one gate of
   ``sweep_gates_px`` per step);
7. the document: the covariance is the larger (per direction) of iSAM2's marginal plus the
   systematic floor and the batch calibrator's window-clustered covariance at the last
   quality report, plus the spread of the last ``settle_windows`` estimates about the
   current one; the status is ``warming_up`` until ``ok_windows`` are integrated AND the
   estimate has settled (each of the last ``settle_windows`` estimates within
   ``settle_nees`` of the current one under that covariance) AND new windows fit it (each
   new window is scored at the current estimate before it is integrated: the predictive
   PPRE, median over the last 5 of those with 10 matches or more, at most
   ``doubt_predictive_ppre_px``; and their inlier fraction, the matches within
   ``sigma_px`` over the in-view edge points of the last 5 pooled, at least
   ``min_inlier_fraction``): the first estimates were measured 4-8 cm off while the
   marginal said 0.6-0.8 cm;
8. a warm-up whose new windows fit at more than ``restart_predictive_ppre_px`` (mean |d|
   over every match of the last 3, pooled), or, until the estimate first settled, match
   within ``sigma_px`` fewer than ``min_inlier_fraction`` of their in-view edge points
   (last 3 pooled: a warm-up 0.5-1 m off matched 0-13 points a window, its few windows
   with 10 matches fitted at 0.7-1.1 px) is dropped and done again on later windows
   (:meth:`OnlineEstimator._check_restart`).

Frames and units as the calibrator: ``X = T_lidar_camera``, ``L_k = T_lidar0_lidark``,
``R_k = R_cam0_camk``, int64 ns, rad inside, covariance [rot(3) rad, trans(3) m], right
perturbation.  ``compute_s`` in a document is wall time from the start of the
:meth:`OnlineEstimator.step` that published it to the document being ready; ``latency_s``
is the same here, and the service (``node.py``) replaces it by the wall time from the
receipt of the window's last needed packet to publication (``docs/service.md``).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .calibrator import CalibrateParams, nominal_extrinsic
from .estimation import (WindowState, associate_windows, json_safe, omega_information, pivot_from_motion,
                         rotation_angle_deg)
from .errors import CalibrationError, EvlcalError
from .parallel import single_threaded_blas
from .recording import Recording

__all__ = ["ESTIMATE_SCHEMA", "OnlineParams", "OnlineEstimator", "preload"]

ESTIMATE_SCHEMA = "evlcal.estimate/1"
_HALF_NS = 50_000_000  # LiDAR half window around a window centre (as the batch calibrator)
_SKIP, _TRACK, _SUPPORT, _TARGET = 0, 1, 2, 3  # roles of a new window (OnlineEstimator._roles)


def preload() -> None:
    """Import the heavy modules of the estimator (gtsam, open3d, small_gicp, OpenCV): ~1 s the
    first time, which would otherwise fall into the first steps."""
    import importlib

    for name in ("gtsam", "evlcal.factors.graph", "evlcal.service.cmax", "evlcal.service.edges",
                 "evlcal.service.registration", "evlcal.service.static_stage", "open3d", "small_gicp"):
        try:
            importlib.import_module(name)
        except ImportError:  # an optional backend
            pass


def _conjugate(X: np.ndarray, R_c: np.ndarray) -> np.ndarray:
    """LiDAR motion of a camera rotation about the camera centre: ``X [R_c 0; 0 1] X^-1``."""
    T = np.eye(4)
    T[:3, :3] = R_c
    return X @ T @ np.linalg.inv(X)


def _rotvec(R: np.ndarray) -> np.ndarray:
    """SO(3) log (rad) of a 3x3 rotation."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = float(np.arccos(c))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-9:
        return 0.5 * v
    return th / (2.0 * np.sin(th)) * v


@dataclass
class OnlineParams:
    """Settings of the online estimator (units in the names).

    ``init``: 4x4 start ``T_lidar_camera`` (default the nominal); ``warmup_windows``: localised
    windows before the hand-eye rotation / pivot and the first graph update; ``min_rotated_deg``:
    a window counts for the hand-eye rotation when the camera turned this far since the
    static stage; ``min_axis_spread_deg``: the hand-eye rotation waits until the turned windows'
    rotation vectors span a second axis by this much (second singular value, deg), or
    until ``3 * warmup_windows`` windows are localised; ``reassociate_windows``: recent windows
    re-associated after each new one; ``ok_windows``: windows integrated before the status may
    be "ok"; ``settle_windows`` / ``settle_nees``: and only once the estimate has settled: each
    of the previous ``settle_windows`` estimates within ``settle_nees`` (squared Mahalanobis
    distance under the current covariance) of the current one; after that it is
    "ill_conditioned" when the graph's observability report says so.
    ``max_backlog``: complete windows localised per step, newest first (the others are left
    out and counted; None: all of them, in order - the worker then falls behind on a slow
    machine); ``track_quick``: the track's windows (those only sampled for the rotation track)
    by the quick contrast maximisation (BFGS on a subsample of ``track_events`` events at full
    resolution, no curvature); ``window_events``: at most this many events (time-uniform
    stride, ``CmaxConfig.max_events``) for the full solve of the windows localised and their
    predecessor; ``max_track_windows``: with more new windows than this in a step (and a
    window localised before), every other older window is left out of the track;
    ``registration``: :class:`~evlcal.service.registration.RegistrationConfig` fields.
    """

    init: list | None = None
    window_spacing_ns: int = 50_000_000
    window_duration_ns: int | None = None
    motion_lead_s: float = 0.3
    warmup_windows: int = 6
    min_rotated_deg: float = 2.0
    min_axis_spread_deg: float = 6.0  # rotation about a second axis before the hand-eye rotation
    reassociate_windows: int = 3
    refresh_windows: int = 2  # and this many of the windows associated longest ago, each step
    refresh_unsettled: int = 8  # ... this many while the estimate has not settled (status warming_up)
    sweep_first: int | None = 10  # with this many windows integrated, every window re-associated at
    sweep_gates_px: tuple = (6.0, 3.0, 3.0)  # each of these gates in turn, one per step (instead of
    sweep_factor: float = 2.0  # the recent ones); again at sweep_factor times as many windows
    rebuild: bool = True  # a sweep rebuilds the graph over every window instead (see _rebuild)
    valley_probe_m: tuple = (0.025, 0.05)  # and probes across the valleys of the cost (see _probe_valley)
    valley_probe_gain_px: float = 0.02
    rebuild_holdout: int = 3  # rebuild candidates chosen on every 3rd window, fitted without its edges (see _rebuild)
    doubt_predictive_ppre_px: float = 0.7  # and whenever new windows fit this badly (median of 5, before integration)
    restart_predictive_ppre_px: float = 1.1  # a warm-up this wrong is dropped and done again (see _check_restart)
    min_inlier_fraction: float = 0.004  # ... or whose new windows match this few of their in-view edge points within sigma_px
    warmup_second_start: bool = True  # the warm-up batch also from the given/nominal translation; the better fit kept
    gates_px: tuple = (12.0, 3.0)  # warm-up batch gates (12 / 6 / 3 px: one short run ended 4.9 cm off instead of 1.1)
    gate_every: int = 1  # windows integrated per gate step
    ok_windows: int = 20  # with 10-16 windows the x-rotation / y-translation valley held settled estimates 4-5 cm off (NEES 13-23); they left it by 20-25
    settle_windows: int = 4  # status stays warming_up until the last this many estimates agree
    settle_nees: float = 4.0  # ... to within this squared Mahalanobis distance (2 sigma along one direction)
    sigma_px: float = 1.0
    hand_eye_sigma_rad: float = 2e-3
    association_m: int = 10
    extra_updates: int = 2
    retry_static_ns: int = 200_000_000  # data time between attempts at the static stage (at least 4x an attempt's cost)
    static_search_s: float | None = 10.0  # the static stage is looked for in the last this many seconds
    max_backlog: int | None = 1
    track_quick: bool = True
    window_quick: bool = True  # the localised windows and their support quick as well (edges from its image)
    track_events: int = 16_000
    window_events: int = 50_000
    warmup_backlog: int | None = 3  # the same during the warm-up (no document is published then)
    warmup_stride: int = 3  # windows between those localised in one warm-up step
    warmup_quick: bool = True  # False: during the warm-up every window's CMax in full, none thinned
    warmup_pairs: str = "relative"  # hand-eye pairs: "relative" (consecutive windows) or "absolute" (since the static stage)
    warmup_relocalise: bool = False  # re-localise the warm-up windows with the hand-eye extrinsic (a step of its own)
    warmup_updates: int = 4  # iSAM2 relinearisations per gate of the warm-up batch
    warmup_final_rounds: int = 5  # association rounds at the narrowest gate in that batch, at most (until X moves < 0.01 deg / 1 mm)
    quality_every_s: float = 2.0  # ppre_px / ill_conditioned / weak_directions recomputed at most this often
    warmup_silent: bool = True  # the step integrating the warm-up batch holds its document back (see step)
    pair_max_s: float = 0.6  # hand-eye rotation pairs: consecutive localised windows at most this far apart
    max_track_windows: int | None = 6  # more new windows in a step: every other older one left out
    max_between_dt_s: float = 0.075  # graph rotation-between factors only for adjacent windows
    track_keep_s: float = 2.0  # once integrating, the track keeps this much history (bounded cost)
    wait_track_support: bool = False  # localise a window only once CMax covers its LiDAR half window
    registration: dict = field(default_factory=dict)
    calib: CalibrateParams = field(default_factory=CalibrateParams)  # omega noise model


class OnlineEstimator:
    """Incremental calibration of one rig from its growing buffered recording (see module doc).

    Not thread-safe: one worker thread calls :meth:`step`.  ``stage`` is "waiting_static",
    "warming_up" or "integrating"; ``error`` the last problem (a string) when a step could not
    proceed (the estimator keeps its state and retries with more data).  ``skipped``: complete
    windows left out (track sample only); ``timings``: seconds of the last step per part.
    """

    def __init__(self, params: OnlineParams | dict | None = None):
        if isinstance(params, dict):
            params = OnlineParams(**params)
        self.p = params or OnlineParams()
        X0 = nominal_extrinsic() if self.p.init is None else np.asarray(self.p.init, np.float64).reshape(4, 4)
        self.X0 = X0
        self.X = X0.copy()
        self.stage = "waiting_static"
        self.error = ""
        self.static = self.edges = self.smap = self.occ = None
        self.m0 = None
        self.duration_ns = None
        self.motions: list = []  # converged CMax results (the track's samples), in time order
        self.track = None
        self._next_tk = None  # centre of the next window to run CMax on
        self._omega = None
        self.states: list[WindowState] = []  # localised windows (graph candidates)
        self._pending: list = []  # CMax results of windows to localise
        self._warm_ready = False  # hand-eye rotation found, warm-up windows re-localised
        self.graph = None
        self.integrated = 0
        self._gate_step = 0  # windows integrated, for the gate schedule
        self._assoc_step: dict = {}  # window index -> step of its last association
        self._quality = None  # (monotonic time, ppre_px, ill_conditioned, weak_directions) of the last report
        self._cov_quality = None  # the batch calibrator's covariance of X (clustered + floor) at that report
        self._recent: deque = deque(maxlen=max(1, int(self.p.settle_windows)))  # X of the last documents
        self._settled = False  # the last document's estimate had settled
        self._sweep: list = []  # gates of the re-association sweep over all windows still to run
        self._next_sweep = int(self.p.sweep_first or 0)  # windows integrated at the next sweep
        self._last_sweep = -10**9  # windows integrated when the last sweep began
        self._held = None  # the warm-up batch's document, held back (warmup_silent)
        self._rebuilt = False  # this step rebuilt the graph (its document is held back as the warm-up's)
        self._predictive: deque = deque(maxlen=5)  # PPRE (px) of the last new windows before their integration
        self._support: deque = deque(maxlen=5)  # (inliers within sigma_px, in-view points, matches, sum |d| px) of every one
        self._pivot_start = False  # this warm-up's translation start is the rotation pivot
        self.skipped = 0
        self.steps = 0
        self._tried_at = None
        self._retry_ns = int(self.p.retry_static_ns)
        self._static_wait = None  # data time before which the static stage is not tried again
        self._last_R = None  # (t_k, R_cam0_camk) of the last localised window (absolute rotation chain)
        self.timings: dict = {}
        self.history: deque = deque(maxlen=2000)  # per step: stage, documents, new windows, timings (s)
        self._last_new = 0
        self.diag: dict = {}

    # ------------------------------------------------------------------ stage 1
    def _prepare(self, rec: Recording) -> bool:
        from .edges import static_edges
        from .event_window import plan_windows
        from .registration import RegistrationConfig, StaticMap, map_points

        lo, hi = rec.time_range()
        search = int(self.p.static_search_s * 1e9) if self.p.static_search_s else None
        if search is not None and hi - lo > search:  # an attempt costs O(data): only the recent part
            from .recording import CroppedRecording

            part = CroppedRecording(rec, int(hi) - search, None)
        else:
            part = rec
        try:
            se = static_edges(part)
        except EvlcalError as exc:
            self.error = f"static stage not found yet: {exc}"
            return False
        if se.interval.t1_ns + self.p.motion_lead_s * 1e9 > hi:
            self.error = "static stage seen, waiting for the motion to start"
            self._static_wait = int(se.interval.t1_ns + self.p.motion_lead_s * 1e9)  # no attempt before
            return False
        edges = se.result.edges
        if len(edges) < 50:
            raise CalibrationError(f"only {len(edges)} edge points in the static cloud; the scene has too few edges")
        try:
            cfg = RegistrationConfig(**dict(self.p.registration))
        except TypeError as exc:
            raise CalibrationError(f"online parameter 'registration' = {self.p.registration!r}: {exc}") from None
        self.static, self.edges = se, edges
        self.smap = StaticMap(se.cloud.xyz, cfg)
        self.occ = map_points(self.smap)
        self.m0 = int(se.interval.t1_ns)
        if self.p.window_duration_ns:
            self.duration_ns = int(self.p.window_duration_ns)
        else:
            plan = plan_windows(rec, self.m0, int(hi), spacing_ns=self.p.window_spacing_ns)
            self.duration_ns = int(plan.duration_ns)
        self._next_tk = self.m0 + self.duration_ns // 2
        self.stage = "warming_up"
        self.diag["static_stage"] = {"interval_ns": [int(se.interval.t0_ns), int(se.interval.t1_ns)],
                                     "edge_points": int(len(edges)), "window_duration_ns": self.duration_ns}
        return True

    # ------------------------------------------------------------------ stage 2
    def _solvers(self, camera):
        from .cmax import CmaxConfig, ContrastMaximizer

        if not hasattr(self, "_cm_track"):
            self._cm_window = ContrastMaximizer(camera, CmaxConfig(max_events=int(self.p.window_events)))
            self._cm_track = (ContrastMaximizer(camera, CmaxConfig(coarse_events=int(self.p.track_events),
                                                                   subsample_scale=1))
                              if self.p.track_quick else self._cm_window)
        return self._cm_track, self._cm_window

    def _cmax_new(self, rec: Recording, end_ns: int) -> None:
        """CMax on every window whose events and LiDAR half window are buffered; the newest
        (``max_backlog``, or ``warmup_backlog`` while warming up) become pending (to be
        localised), the others are left out.  Those and the window just before them (the
        deskew's support) are solved in full, the others quickly (the track only)."""
        half = self.duration_ns // 2
        need = max(half, _HALF_NS)
        n_new = max(0, (int(end_ns) - need - int(self._next_tk)) // int(self.p.window_spacing_ns) + 1)
        self._last_new = n_new
        if n_new == 0:
            return
        track, window = self._solvers(rec.camera)
        role = self._roles(n_new)
        for i in range(n_new):
            t_k = int(self._next_tk)
            t0, t1 = t_k - half, t_k - half + self.duration_ns
            self._next_tk += self.p.window_spacing_ns
            target = role[i] == _TARGET
            if role[i] == _SKIP:  # behind the data: a thinner track here (a gap the deskew term knows)
                self.skipped += 1
                continue
            ev = rec.events(t0, t1)
            if len(ev) < 100:
                self._omega = None
                self.skipped += 1
                continue
            guess = self._omega
            if guess is not None and len(self.motions) >= 2:  # extrapolate (hand-held motion is smooth)
                a, b = self.motions[-2], self.motions[-1]
                dt = (b.t_k - a.t_k) * 1e-9
                if 0 < dt <= 0.25 and b.t_k == t_k - self.p.window_spacing_ns:
                    guess = b.omega + (b.omega - a.omega) * ((t_k - b.t_k) * 1e-9 / dt)
            warm_full = not self._integrating() and not self.p.warmup_quick
            if (role[i] == _TRACK or self.p.window_quick) and not warm_full:
                solver, quick = track, bool(self.p.track_quick)
            else:
                solver, quick = window, False
            res = solver.solve(ev, t_k, guess, t0=t0, t1=t1, with_edges=target, quick=quick)
            if not res.optimised and guess is not None:  # a failed warm start: once from the coarse grid
                res = solver.solve(ev, t_k, None, t0=t0, t1=t1, with_edges=target, quick=quick)
            if target and res.edges is None and res.converged:  # a quick solve stops before the image
                res.edges = window.edge_pixels(window.images(ev, t_k, res.omega)[1])
            if res.converged and np.all(np.isfinite(res.omega)):
                self._omega = res.omega
                self.motions.append(res)
                if target:
                    self._pending.append(res)
                else:
                    self.skipped += 1
            else:
                self._omega = None
                self.skipped += 1

    def _integrating(self) -> bool:
        """Integrating, or about to (the warm-up's hand-eye step is done): windows are then
        chosen and solved as when integrating."""
        return self.stage == "integrating" or self._warm_ready

    def _roles(self, n_new: int) -> np.ndarray:
        """Role of each of ``n_new`` new windows (oldest first): _TARGET (to localise: the newest
        ``max_backlog`` once integrating; while warming up ``warmup_backlog`` spread
        ``warmup_stride`` windows apart, for rotation about more axes), _SUPPORT (just before
        a target: solved in full for the deskew), _TRACK (the rotation track only) or _SKIP
        (with more than ``max_track_windows`` new windows, every other older one, which halves a
        late step's cost)."""
        role = np.full(n_new, _TRACK, np.int8)
        if self._integrating():
            backlog, stride = self.p.max_backlog, 1
        else:
            backlog, stride = self.p.warmup_backlog, max(1, int(self.p.warmup_stride))
            if sum(1 for st in self.states if st.pose is not None and st.pose.ok) >= self.p.warmup_windows:
                backlog = 1  # enough windows, waiting for rotation about a second axis: one per step
        if backlog is None:
            role[:] = _TARGET
            return role
        tg = np.arange(n_new - 1, -1, -stride)
        if not self._integrating() and self.states:
            # warm-up windows at least `stride` windows apart across steps too: a warm-up
            # over a short burst of motion left the translation 4-5 cm off
            first_new = int(self._next_tk)  # centre of the first new window
            gap = (first_new - int(self.states[-1].t_k)) // int(self.p.window_spacing_ns)
            tg = tg[tg + gap >= stride]
            if tg.size == 0:
                return role
        tg = tg[:max(1, int(backlog))]
        role[tg] = _TARGET
        sup = tg - 1
        sup = sup[(sup >= 0)]
        role[sup[role[sup] != _TARGET]] = _SUPPORT
        cap = self.p.max_track_windows
        # no thinning before a window is localised: its start is the rotation since the static stage
        chained = any(st.pose is not None and st.pose.ok for st in self.states)
        if (self._integrating() or self.p.warmup_quick) and cap is not None and chained and n_new > int(cap):
            # every other older window only: the spline through 100 ms knots still follows
            # hand-held motion (0.05 rad/s RMS on the simulator; 150 ms knots: 0.2 rad/s, and the
            # rotation since the last localised window, the next GICP start, is lost)
            first_kept = int(np.nonzero(role != _TRACK)[0].min())
            older = np.arange(first_kept)
            role[older[(first_kept - older) % 2 == 0]] = _SKIP
        return role

    def _grow_track(self) -> None:
        from .registration import RotationTrack

        if self.stage == "integrating" and self._last_R is not None and self.p.track_keep_s:
            # bounded history: the oldest time still needed is the last localised window
            t_keep = min(int(self._last_R[0]), int(self.motions[-1].t_k)) - int(self.p.track_keep_s * 1e9)
            i = next((j for j, m in enumerate(self.motions) if m.t_k >= t_keep), len(self.motions) - 1)
            del self.motions[:i]
        times = np.array([m.t_k for m in self.motions], np.int64)
        self.track = RotationTrack(times, np.array([m.omega for m in self.motions]))

    def _R_cam(self, t_k: int) -> np.ndarray:
        """R_cam0_camk: along the track from the static stage's end, or chained from the last
        localised window once the track's history is trimmed."""
        if self._last_R is None:
            return self.track.relative(self.m0, np.array([t_k]))[0]
        t_prev, R_prev = self._last_R
        return R_prev @ self.track.relative(int(t_prev), np.array([t_k]))[0]

    def _localise_pending(self, rec: Recording, final: bool) -> list[WindowState]:
        """Localise the pending windows (the track supports them past their LiDAR half window
        when ``wait_track_support``)."""
        from .registration import localise_window

        out = []
        last_t = int(self.motions[-1].t_k) if self.motions else None
        while self._pending:
            mo = self._pending[0]
            if self.p.wait_track_support and not final and (last_t is None or last_t < mo.t_k + _HALF_NS):
                break
            self._pending.pop(0)
            t_k = int(mo.t_k)
            R = self._R_cam(t_k)
            prev = next((s for s in reversed(self.states) if s.pose is not None and s.pose.ok), None)
            if prev is None:
                init = _conjugate(self.X, R)
            else:
                init = prev.L @ _conjugate(self.X, self.track.relative(prev.t_k, np.array([t_k]))[0])
            pose = localise_window(rec, self.smap, t_k, _HALF_NS, self.track, self.X, init)
            st = WindowState(len(self.states), t_k, mo, mo.edges.uv if mo.edges is not None else np.empty((0, 2)), R)
            st.pose, st.L = pose, pose.T_lidar0_lidark.copy()
            st.edge_positions = self.edges.positions
            self.states.append(st)
            self._last_R = (t_k, R)
            out.append(st)
        return out

    # ------------------------------------------------------------------ stage 4
    def _hand_eye(self, rec: Recording) -> bool:
        """Hand-eye rotation + pivot from the localised warm-up windows, which are then
        re-localised with it.  True when done (the graph starts in the next step)."""
        from evlcal.factors.rotation import hand_eye_rotation
        from .registration import localise_window

        ok = [s for s in self.states if s.pose.ok]
        if len(ok) < self.p.warmup_windows:
            self.error = f"warming up: {len(ok)} of {self.p.warmup_windows} windows localised"
            return False
        # rotation pairs: consecutive localised windows at most pair_max_s apart, the camera's
        # rotation between them along the track (locally: the track's drift since the static
        # stage does not enter), the LiDAR's from the two GICP poses
        RL, RC = [], []
        if self.p.warmup_pairs == "absolute":
            for a in ok:
                if rotation_angle_deg(a.R_cam) > self.p.min_rotated_deg:
                    RL.append(a.L[:3, :3])
                    RC.append(a.R_cam)
        for a, b in zip(ok, ok[1:]):
            if self.p.warmup_pairs == "relative" and 0 < (b.t_k - a.t_k) * 1e-9 <= self.p.pair_max_s:
                Rc = self.track.relative(int(a.t_k), np.array([int(b.t_k)]))[0]
                if rotation_angle_deg(Rc) > self.p.min_rotated_deg:
                    RL.append(a.L[:3, :3].T @ b.L[:3, :3])
                    RC.append(Rc)
        if len(RC) < 3:
            self.error = f"warming up: only {len(RC)} window pairs turned > {self.p.min_rotated_deg} deg"
            return False
        # the hand-eye rotation needs rotations about two axes at least: the second singular
        # value of the stacked camera rotation vectors (rad) measures the second axis
        sv = np.linalg.svd(np.array([_rotvec(r) for r in RC]), compute_uv=False)
        spread = float(np.degrees(sv[1])) if sv.size > 1 else 0.0
        self.diag["warmup_axis_spread_deg"] = spread
        if spread < self.p.min_axis_spread_deg and len(ok) < 3 * self.p.warmup_windows:
            self.error = (f"warming up: the camera turned about one axis only so far (second axis "
                          f"{spread:.2f} deg < {self.p.min_axis_spread_deg} deg)")
            return False
        X = self.X0.copy()
        try:
            X[:3, :3] = hand_eye_rotation(np.array(RL), np.array(RC))
        except (EvlcalError, ValueError) as exc:
            self.error = f"warming up: hand-eye rotation not determined yet ({exc})"
            return False
        self.diag["motion_rotation"] = {"pairs": len(RC), "moved_deg": rotation_angle_deg(self.X0[:3, :3].T @ X[:3, :3])}
        if self.p.warmup_relocalise:  # deskew again with the new extrinsic, from the current poses
            for s in self.states:
                init = s.L if s.pose.ok else _conjugate(X, s.R_cam)
                pose = localise_window(rec, self.smap, s.t_k, _HALF_NS, self.track, X, init)
                s.pose, s.L = pose, pose.T_lidar0_lidark.copy()
        c = pivot_from_motion(self.states)
        if c is None and self.p.init is None and len(ok) < 3 * self.p.warmup_windows:
            # the edges alone hardly move the translation from a wrong start (a run that started
            # without the pivot stayed 4.7 cm off): wait for rotation that determines it
            self.error = "warming up: the rotations do not determine the pivot (translation start) yet"
            return False
        self._pivot_start = c is not None and self.p.init is None
        if self._pivot_start:
            X[:3, 3] = c
            self.diag["motion_translation"] = {"pivot_lidar_m": c.tolist()}
        self.X = X
        self._warm_ready = True
        self.error = ""
        return True

    def _start_graph(self) -> None:
        from evlcal.factors.graph import GraphOptions, IncrementalCalibrationGraph

        # the between factor's measurement is a two-omega trapezoid, wrong over a gap of left-out
        # windows: only between adjacent windows
        opts = GraphOptions(sigma_px=self.p.sigma_px, hand_eye_sigma_rad=self.p.hand_eye_sigma_rad,
                            max_between_dt_s=self.p.max_between_dt_s)
        self.graph = IncrementalCalibrationGraph(self.cam.K, self.X, opts, extra_updates=self.p.extra_updates)
        self.stage = "integrating"

    # ------------------------------------------------------------------ stage 5
    def _gate(self) -> float:
        g = self.p.gates_px
        return float(g[min(self._gate_step // max(1, self.p.gate_every), len(g) - 1)])

    def _associate(self, states: list, gate: float | None = None) -> dict:
        return associate_windows(states, self.edges, self.occ, self.cam.K, self.cam, self.X,
                                 self._gate() if gate is None else float(gate), self.p.association_m,
                                 use_holdout=False)

    def _add(self, s: WindowState, gate: float | None = None, edges: bool = True) -> bool:
        """Associate window ``s`` at the current estimate and add it to the graph (no extra
        relinearisation; ``edges`` False: without its point-to-edge rows)."""
        from evlcal.factors.graph import Window

        if not s.pose.ok:
            return False
        a = self._associate([s], gate).get(s.k) if edges else None
        self._assoc_step[s.k] = self.steps
        if gate is None and edges and self.graph.windows:
            # before the window enters the graph (not in the warm-up batch, which adds its
            # windows at the widest gate): a held-out score of the current estimate, from windows
            # with 10 matches or more (good windows have 20-50 at 3 px; scoring those with fewer
            # as the gate restarted a good warm-up)
            if a is not None and len(a) >= 10:
                self._predictive.append(float(np.mean(np.abs(a.residual))))
            # and from every new window (none left out: a wrong estimate matches few points, and the
            # windows with fewer than 10 matches are just the ones the PPRE above cannot score): how
            # many of its in-view edge points match within sigma_px, its matches and their sum |d|
            if a is not None:
                in_view = int(a.counts.get("in_view", 0)) - int(a.counts.get("hidden", 0))
                r = np.abs(a.residual)
                self._support.append((int(np.count_nonzero(r < float(self.p.sigma_px))), max(in_view, 0),
                                      int(r.size), float(r.sum())))
        if a is None or len(a) < 10:
            pts, c, n = np.empty((0, 3)), np.empty((0, 2)), np.empty((0, 2))
        else:
            pts, c, n = s.edge_positions[a.index], a.c, a.n
        # the camera rotation (R_k, hand-eye and between factors) only next to the previous
        # window: across left-out windows nothing measures R_k, the hand-eye factor would be inert
        prev_t = self.graph._last_t if self.graph.windows else None
        adjacent = prev_t is not None and 0 < (s.t_k - prev_t) * 1e-9 <= self.p.max_between_dt_s
        rot = {}
        if (adjacent or self.p.max_backlog is None) and np.all(np.isfinite(s.motion.curvature)):
            rot = dict(omega=s.motion.omega, camera_rotation=s.R_cam,
                       omega_information=omega_information(s.motion, self.p.calib.omega_abs_sigma,
                                                           self.p.calib.omega_rel_sigma))
        extra, self.graph.extra_updates = self.graph.extra_updates, 0
        try:
            self.graph.add_window(Window(index=s.k, t_ns=s.t_k, points=pts, centroids=c, normals=n, lidar_pose=s.L,
                                         lidar_information=s.pose.information, **rot))
        finally:
            self.graph.extra_updates = extra
        self.integrated += 1
        self._gate_step += 1
        self.X = self.graph.estimate()
        return True

    def _inlier_fraction(self, n: int | None = None) -> float | None:
        """Support of the current estimate by the last ``n`` (default all kept, 5) new windows:
        their matches within ``sigma_px`` over their in-view edge points, pooled (None before any)."""
        last = list(self._support)[-n:] if n else list(self._support)
        in_view = sum(v[1] for v in last)
        return None if not last or in_view <= 0 else sum(v[0] for v in last) / in_view

    def _pooled_ppre(self, n: int) -> float | None:
        """Mean |d| (px) over every match of the last ``n`` new windows (None with fewer than 10)."""
        last = list(self._support)[-n:]
        m = sum(v[2] for v in last)
        return None if m < 10 else sum(v[3] for v in last) / m

    def _check_restart(self) -> bool:
        """Drop the graph and warm up again (from the nominal/given start, on new windows) when
        the new windows do not fit the estimate at all: the last 3 new windows' PPRE (mean |d|
        over all their matches, pooled: :meth:`_pooled_ppre`) above
        ``restart_predictive_ppre_px``, or, until the estimate has first settled,
        the last 3 new windows' inlier fraction (:meth:`_inlier_fraction`) below
        ``min_inlier_fraction``.  Measured: a warm-up hand-eye rotation 6 deg off (3-4 pairs
        over the first second of motion) gave 1.3-5 px, converged runs 0.38-0.9; but a wrong
        warm-up 0.5-1 m off matches only 0-13 points of a window (good ones 10-160), so the
        PPRE, scored on the windows with 10 matches or more, saw the few that happened to fit
        (0.7-1.1 px, office 1 s + 5 s: restarted only after 21 windows).  Over 3 windows (133
        triples of 23 converged runs): inlier fraction 0.0049-0.044 (median 0.021), pooled
        PPRE <= 0.94 px; the first 3 new windows of 8 wrong warm-ups: 0.0001-0.0056, the two
        above 0.004 at 0.79 / 1.10 px (restarted a window or two later; docs/service.md).
        Once settled, a stretch of few inliers (motion along the edges) only makes the
        estimate doubtful (:meth:`_document`).  The PPRE pooled, not the median of windows with 10
        matches or more: over the same triples of converged runs the pooled one reached 0.94-1.00
        px at most, the median 1.125 once (a good second warm-up, 0.2 deg / 0.8 cm, restarted)."""
        p3 = self._pooled_ppre(3) if len(self._support) >= 3 else None
        ppre_bad = p3 is not None and p3 > self.p.restart_predictive_ppre_px
        f3 = self._inlier_fraction(3) if len(self._support) >= 3 else None
        support_bad = not self._settled and f3 is not None and f3 < float(self.p.min_inlier_fraction)
        if not (ppre_bad or support_bad):
            return False
        self.diag.setdefault("restarts", []).append(
            {"windows_integrated": int(self.integrated),
             "ppre_predictive_px": float(np.median(self._predictive)) if self._predictive else None,
             "ppre_pooled_px": p3, "inlier_fraction": f3, "reason": "ppre" if ppre_bad else "inliers"})
        self.graph = None
        self._held = None  # a held document of the dropped graph is stale
        self.states = []
        self._warm_ready = False
        self.stage = "warming_up"
        self.X = self.X0.copy()
        self.integrated = 0
        self._gate_step = 0
        self._assoc_step = {}
        self._quality = self._cov_quality = None
        self._recent.clear()
        self._predictive.clear()
        self._support.clear()
        self._sweep = []
        self._next_sweep = int(self.p.sweep_first or 0)
        self._last_sweep = -10**9
        self._settled = False
        self.error = ("warming up again: the new windows did not fit the estimate (" +
                      (f"predictive PPRE above {self.p.restart_predictive_ppre_px} px)" if ppre_bad else
                       f"{100 * f3:.2f} % of their edge points matched within {self.p.sigma_px} px, below "
                       f"{100 * self.p.min_inlier_fraction:.2f} %)"))
        return True

    def _integrate(self, new: list) -> bool:
        """Add the windows ``new`` (in time order), re-associate the recent ones, update."""
        added = [s for s in new if self._add(s)]
        if not added or self._check_restart():
            return False
        inside = [w for w in self.states if w.k in self.graph.windows]
        doubtful = (self._doubt(min_windows=3) is not None
                    and self.integrated >= self._last_sweep + len(self.p.sweep_gates_px) + 3)
        if not self._sweep and self.p.sweep_first and (self.integrated >= self._next_sweep or doubtful):
            # every window again: with only the recent windows re-associated at 3 px the estimate
            # can sit in the x-rotation / y-translation valley (measured 5 cm off after 12
            # windows); a rebuild (or, with rebuild False, the sweep: the batch outer loop's
            # gates over every window, one round per step) gets it out
            self._last_sweep = self.integrated
            self.diag["sweeps"] = self.diag.get("sweeps", 0) + 1
            self._next_sweep = max(self._next_sweep + 1, int(np.ceil(self.integrated * float(self.p.sweep_factor))))
            if self.p.rebuild:
                self._rebuild(inside)
                return True
            self._sweep = [float(g) for g in self.p.sweep_gates_px]
        if self._sweep:
            g = self._sweep.pop(0)
            extra, self.graph.extra_updates = self.graph.extra_updates, 0
            try:
                self._reassociate(inside, self._associate(inside, g))
            finally:
                self.graph.extra_updates = extra
            self.graph.update(max(1, extra))
            self.X = self.graph.estimate()
            return True
        recent = inside[-self.p.reassociate_windows:]
        # and the windows associated longest ago (round robin): an association made at an
        # estimate since corrected otherwise holds X near where it was
        older = sorted((w for w in inside if w not in recent), key=lambda w: self._assoc_step.get(w.k, -1))
        n_old = self.p.refresh_windows if self._settled else self.p.refresh_unsettled
        recent = recent + older[:max(0, int(n_old))]
        assoc = self._associate(recent)
        extra, self.graph.extra_updates = self.graph.extra_updates, 0  # relinearise once after all swaps
        try:
            self._reassociate(recent, assoc)
        finally:
            self.graph.extra_updates = extra
        self.graph.update(max(1, extra))
        self.X = self.graph.estimate()
        return True

    def _fit_costs(self, states: list, Xs: list) -> np.ndarray:
        """Truncated point-to-edge cost (px) of each extrinsic of ``Xs`` on ``states`` at the
        narrowest gate g: the sum of |d| over its matches, plus g for each match it has fewer
        than the best-matched of ``Xs``, over that largest count (an estimate that fits fewer
        points pays for them; over the matches alone, losing points would look like a better
        fit)."""
        g = float(self.p.gates_px[-1])
        sums, counts = [], []
        for X in Xs:
            a = associate_windows(states, self.edges, self.occ, self.cam.K, self.cam, X, g, self.p.association_m,
                                  use_holdout=False)
            sums.append(float(sum(np.abs(v.residual).sum() for v in a.values())))
            counts.append(int(sum(len(v) for v in a.values())))
        n_ref = max(max(counts), 1)
        return (np.array(sums) + g * (n_ref - np.array(counts))) / n_ref

    def _solve_fresh(self, inside: list, X: np.ndarray, gates: tuple | None = None, held: frozenset = frozenset()
                     ) -> bool:
        """A new graph over ``inside`` from ``X``, solved as the warm-up batch (``gates`` or
        ``gates_px``; the windows of ``held`` without their point-to-edge rows); False when
        nothing could be added (the old graph is then gone too: the caller keeps a reference)."""
        self.X = np.asarray(X, np.float64).copy()
        self._start_graph()
        self.integrated = 0
        try:
            return self._integrate_warmup(inside, gates, held)
        except (EvlcalError, ValueError):
            return False

    def _rebuild(self, inside: list) -> None:
        """A fresh graph over every integrated window, started at the current estimate and solved
        as the warm-up batch (the batch calibrator's outer loop: ``gates_px``, then rounds at the
        narrowest gate until X stops moving), then probed across the valleys of the cost
        (:meth:`_probe_valley`; a better probe solved again, at the narrowest gate only: from
        a probe 2.5-5 cm across the valley, a 12 px first gate pulled the estimate back to
        2.8-2.9 cm, 3 px alone went to 1.3).  The new candidates are fitted without the
        point-to-edge rows of every ``rebuild_holdout``-th window (their GICP and rotation
        factors stay), and whatever fits those held-out windows best (:meth:`_fit_costs`) is
        kept, the old graph included (which has seen them: a newcomer must beat it on data it
        did not fit); a new one then gets the held-out windows' edges and is re-solved at the
        narrowest gate (:meth:`_refit`).  Chosen on the windows every candidate was fitted on
        (``rebuild_holdout`` 0) the cost told them apart wrongly: lab 0 3 s + 4 s, at 9 windows,
        the old graph (1.5 deg / 6.1 cm off) fitted them at 0.84 px, the truth at 0.86, the
        rebuilt one (0.09 deg / 0.14 cm) at 0.96, and the old one was kept, 6-7 cm off until the
        next rebuild; with every third window held out, those scored the old graph at 0.96 px,
        the one rebuilt without them at 0.76 (0.10 deg / 0.1 cm, kept), the truth at 0.70
        (benchmarks/RESULTS.md, 2026-12-25 13:05).  Its step's document is held back as the
        warm-up's (0.6-1.6 s of work for 10-20 windows at load 2).  Measured: iSAM2 graphs
        grown window by window sat 3.8-5.3 cm off in the x-rotation / y-translation valley
        from 10 to 25 windows in 2 of 14 replays at 0.12x under load, called ok."""
        old_graph, old_X, n_int, gate_step = self.graph, self.X.copy(), self.integrated, self._gate_step
        self._rebuilt = True
        t0 = time.monotonic()
        k = int(self.p.rebuild_holdout or 0)
        test = inside[k - 1::k] if k >= 2 else []
        if len(test) < 2:
            test = []
        held = frozenset(w.k for w in test)
        fit = [w for w in inside if w.k not in held]
        cands = [(old_graph, old_X, "old")]
        if self._solve_fresh(inside, old_X, held=held):
            cands.append((self.graph, self.X.copy(), "rebuilt"))
        costs = self._fit_costs(fit, [c[1] for c in cands])
        i = int(np.argmin(costs))
        probe = None
        if self.p.valley_probe_m:
            probe = self._probe_valley(fit, cands[i][1])
            if probe is not None and self._solve_fresh(inside, probe[0], tuple(self.p.gates_px[-1:]), held):
                cands.append((self.graph, self.X.copy(), "probe"))
                costs = self._fit_costs(fit, [c[1] for c in cands])
        fit_costs = costs
        if test:
            costs = self._fit_costs(test, [c[1] for c in cands])
        i = int(np.argmin(costs))
        self.graph, self.X = cands[i][0], cands[i][1]
        X_chosen = self.X.copy()
        if test and cands[i][2] != "old":
            try:  # the held-out windows' edges in, then every window at the narrowest gate until X stops moving
                self._refit(inside, float(self.p.gates_px[-1]))
            except (EvlcalError, ValueError):
                self.graph, self.X = old_graph, old_X
                cands[i] = (old_graph, old_X, "old")
        self.integrated, self._gate_step = n_int, gate_step
        D = np.linalg.inv(old_X) @ self.X
        self.diag.setdefault("rebuilds", []).append({
            "windows": len(inside), "kept": cands[i][2], "moved_deg": rotation_angle_deg(D[:3, :3]),
            "moved_m": float(np.linalg.norm(D[:3, 3])), "cost_px": {c[2]: float(v) for c, v in zip(cands, costs)},
            "cost_fitted_px": {c[2]: float(v) for c, v in zip(cands, fit_costs)},
            "candidates_m": {c[2]: float(np.linalg.norm(c[1][:3, 3] - old_X[:3, 3])) for c in cands},
            "held_out": sorted(int(w) for w in held),
            "refit_moved_m": float(np.linalg.norm(self.X[:3, 3] - X_chosen[:3, 3])),
            "probe": None if probe is None else list(probe[1:]), "s": time.monotonic() - t0})
        for w in inside:
            self._assoc_step[w.k] = self.steps

    def _refit(self, states: list, gate: float) -> None:
        """Every window of ``states`` re-associated at ``gate`` and the graph updated, up to
        1 + ``warmup_final_rounds`` times, until X moves < 0.01 deg / 1 mm."""
        self._reassociate_rounds(states, [gate] * (1 + max(0, int(self.p.warmup_final_rounds))), 0)

    def _reassociate_rounds(self, states: list, gates: list, converge_from: int) -> None:
        """``states`` re-associated at each gate of ``gates`` in turn, ``warmup_updates``
        relinearisations after each (no extra ones per swap); stops after a round of index
        ``converge_from`` or later that moved X less than 0.01 deg / 1 mm."""
        n_up = max(1, int(self.p.warmup_updates))
        extra, self.graph.extra_updates = self.graph.extra_updates, 0
        try:
            for r, g in enumerate(gates):
                X_before = self.X.copy()
                self._reassociate(states, self._associate(states, g))
                self.graph.update(n_up)
                self.X = self.graph.estimate()
                D = np.linalg.inv(X_before) @ self.X
                if r >= converge_from and rotation_angle_deg(D[:3, :3]) < 0.01 and np.linalg.norm(D[:3, 3]) < 1e-3:
                    break
        finally:
            self.graph.extra_updates = extra

    def _probe_valley(self, inside: list, X: np.ndarray) -> tuple | None:
        """A start across the valleys of the cost from ``X``, or None.  A
        rotation ``a`` about camera x moves the image of a point at depth Z as a translation
        ``a Z`` along camera y does, so the two trade along ``[1/d, 0, 0, 0, 1, 0]`` (tangent
        [rad, m]; d the edge cloud's median range) and rotation about y with translation along
        x along ``[0, -1/d, 0, 1, 0, 0]``; only the spread of depths tells them apart.  ``X`` is
        moved along each by each of ``valley_probe_m`` (both signs) and scored with it by
        :meth:`_fit_costs` (the scores in ``diag["last_probe_px"]``, X's first); the best probe
        when it fits better than X by ``valley_probe_gain_px``, as ``(X, direction, step_m,
        cost_px)``.  Measured: on the 22
        windows of a replay whose graph sat 5.3 cm off along the first (0.51 deg about x with
        5.0 cm along y: d = 5.7 m), a minimum of the re-associating iteration from there
        whatever the gates, the truth scored 0.53 px against 0.71; the graph's weakest
        direction was another (rotation about z)."""
        import gtsam

        d = max(float(np.median(np.linalg.norm(self.edges.positions, axis=1))), 0.5)
        dirs = {"y": np.array([1.0 / d, 0, 0, 0, 1.0, 0]), "x": np.array([0, -1.0 / d, 0, 1.0, 0, 0])}
        probes = [(name, sign * float(step)) for name in dirs for step in self.p.valley_probe_m for sign in (-1.0, 1.0)]
        Xs = [X @ gtsam.Pose3.Expmap(a * dirs[name]).matrix() for name, a in probes]
        costs = self._fit_costs(inside, [X] + Xs)  # X rescored with the probes: a common count
        j = int(np.argmin(costs[1:]))
        self.diag["last_probe_px"] = [round(float(c), 4) for c in costs]
        if costs[1 + j] > costs[0] - float(self.p.valley_probe_gain_px):
            return None
        return Xs[j], probes[j][0], probes[j][1], float(costs[1 + j])

    def _integrate_warmup(self, states: list, gates: tuple | None = None, held: frozenset = frozenset()) -> bool:
        """The warm-up windows at once: added with associations at the widest gate, then
        re-associated at each narrower gate of ``gates`` (default ``gates_px``) in turn and
        ``warmup_final_rounds`` more times at the narrowest (the batch calibrator's outer loop
        on a few windows), ``warmup_updates`` relinearisations per gate; the windows of
        ``held`` (indices) without point-to-edge rows."""
        gates = [float(g) for g in (self.p.gates_px if gates is None else gates)]
        added = [s for s in states if self._add(s, gates[0], edges=s.k not in held)]
        fitted = [s for s in added if s.k not in held]
        if not fitted:
            return False
        self.graph.update(max(1, int(self.p.warmup_updates)))
        self.X = self.graph.estimate()
        # converged once a round at the narrowest gate moves X little
        self._reassociate_rounds(fitted, gates[1:] + gates[-1:] * max(0, int(self.p.warmup_final_rounds)),
                                 len(gates) - 2)
        self._gate_step = len(gates) * max(1, self.p.gate_every)  # the narrowest gate from now on
        return True

    def _warm_up_batch(self, states: list) -> bool:
        """The warm-up batch (:meth:`_integrate_warmup`) from the hand-eye rotation and the
        pivot, and (``warmup_second_start``, when the pivot was used) again from the hand-eye
        rotation with the given/nominal translation, as the batch calibrator's two starts; the
        one that fits the warm-up windows better (:meth:`_fit_costs`) is kept
        (``diag["warmup_starts"]``).  Measured on the 6 warm-up windows of office 1 s + 1.5 s
        seed 0: from the pivot (5.8 cm off) the batch ended 6.8 cm off (fit 0.97 px), from
        the nominal translation 0.9 cm (0.78 px); on seeds 1-3 the pivot's fitted better and
        was kept.  The two fits are close on 6 windows, and which one wins can flip with the last
        bits (GICP's convergence threshold 2e-5 -> 4e-5 rad: office 0 kept the pivot, 6.2 cm off):
        the warm-up's estimate is `warming_up`, not a result.  ~0.2 s more, once per warm-up."""
        X_start = self.X.copy()
        if not self._integrate_warmup(states):
            return False
        if not (self.p.warmup_second_start and self._pivot_start):
            return True
        first = (self.graph, self.X.copy(), self.integrated, self._gate_step)
        X2 = X_start.copy()
        X2[:3, 3] = self.X0[:3, 3]
        rec = {"starts": ["pivot"]}
        if self._solve_fresh(states, X2):
            costs = self._fit_costs(states, [first[1], self.X])
            rec.update(starts=["pivot", "given"], cost_px=[round(float(c), 4) for c in costs])
            if costs[1] < costs[0]:
                rec["kept"] = "given"
                self.diag["warmup_starts"] = rec
                return True
        self.graph, self.X, self.integrated, self._gate_step = first
        rec["kept"] = "pivot"
        self.diag["warmup_starts"] = rec
        return True

    def _reassociate(self, recent: list, assoc: dict) -> None:
        for w in recent:
            self._assoc_step[w.k] = self.steps
            a = assoc.get(w.k)
            if a is None or len(a) < 10:
                self.graph.replace_association(w.k, np.empty((0, 3)), np.empty((0, 2)), np.empty((0, 2)))
            else:
                self.graph.replace_association(w.k, w.edge_positions[a.index], a.c, a.n)

    def _quality_report(self) -> tuple:
        """``(ppre_px, ill_conditioned, weak_directions)`` of the whole graph, recomputed at most
        every ``quality_every_s`` (its cost grows with the windows); with it the batch
        calibrator's covariance of X (window-clustered, never below the marginal, plus the
        systematic floor: :func:`~evlcal.service.covariance.extrinsic_covariance`)."""
        from .covariance import extrinsic_covariance

        now = time.monotonic()
        if self._quality is not None and now - self._quality[0] < float(self.p.quality_every_s):
            return self._quality[1:]
        try:
            sol = self.graph.solution()
        except (EvlcalError, ValueError, AttributeError):  # no edge rows yet
            return (None, False, [])
        self._quality = (now, float(sol.reprojection.ppre_px), bool(sol.observability.ill_conditioned),
                         sol.observability.to_dict().get("weak_directions", []))
        c = self.p.calib
        try:
            self._cov_quality = extrinsic_covariance(sol, c.systematic_floor_deg, c.systematic_floor_m)[0]
        except (EvlcalError, ValueError, np.linalg.LinAlgError):
            self._cov_quality = None
        return self._quality[1:]

    @staticmethod
    def _tangent(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Y as a right perturbation of X: [Log(R_X^T R_Y) rad, R_X^T (t_Y - t_X) m]."""
        return np.concatenate([_rotvec(X[:3, :3].T @ Y[:3, :3]), X[:3, :3].T @ (Y[:3, 3] - X[:3, 3])])

    def _covariance(self) -> tuple[np.ndarray, np.ndarray, float]:
        """``(covariance, marginal, settle_nees)`` of the current X.

        The statistical part is the larger (per direction) of iSAM2's marginal plus the
        systematic floor and the batch calibrator's covariance at the last quality report
        (window-clustered: residuals within a window are correlated; a few windows old, so
        larger, never smaller); to it is added the spread of the recent estimates about the
        current one (mean of d d^T over the last ``settle_windows`` documents, d the tangent
        from X to each): an estimate still moving is that much less certain (measured:
        the first estimates were 4-8 cm off with a marginal 1-sigma of 0.6-0.8 cm).
        ``settle_nees``: the largest d^T C^-1 d over those estimates under the statistical
        part C (inf with fewer than ``settle_windows`` of them)."""
        marg = np.asarray(self.graph.covariance(), np.float64)
        marg = 0.5 * (marg + marg.T)
        c = self.p.calib
        floor = np.diag(np.concatenate([np.full(3, np.radians(c.systematic_floor_deg) ** 2),
                                        np.full(3, c.systematic_floor_m ** 2)]))
        stat = marg + floor
        if self._cov_quality is not None:
            ev, V = np.linalg.eigh(stat)
            q = V.T @ self._cov_quality @ V
            stat = self._cov_quality + V @ np.diag(np.maximum(ev - np.diag(q), 0.0)) @ V.T
            stat = 0.5 * (stat + stat.T)
        D = np.array([self._tangent(self.X, Xj) for Xj in self._recent]).reshape(-1, 6)
        move = D.T @ D / len(D) if len(D) else np.zeros((6, 6))
        settle = np.inf
        if len(D) >= max(1, int(self.p.settle_windows)):
            settle = float(np.max(np.einsum("ij,ij->i", D, np.linalg.solve(stat, D.T).T)))
        return stat + move, marg, settle

    def _doubt(self, min_windows: int = 0) -> str | None:
        """Why new windows say the estimate is doubtful, or None: the median predictive PPRE of
        the last 5 above ``doubt_predictive_ppre_px``, or their inlier fraction below
        ``min_inlier_fraction`` (the edges do not support it); each only once it rests on at
        least ``min_windows`` new windows (the rebuild rule of :meth:`_integrate` asks 3)."""
        if len(self._predictive) >= max(1, min_windows) and \
                float(np.median(self._predictive)) > self.p.doubt_predictive_ppre_px:
            return (f"new windows fit badly: predictive PPRE {np.median(self._predictive):.2f} px > "
                    f"{self.p.doubt_predictive_ppre_px} px (a valley of the cost; the graph is rebuilt)")
        f = self._inlier_fraction()
        if len(self._support) >= min_windows and f is not None and f < float(self.p.min_inlier_fraction):
            return (f"new windows hardly match: {100 * f:.2f} % of their edge points within {self.p.sigma_px} px "
                    f"< {100 * self.p.min_inlier_fraction:.2f} %")
        return None

    def _document(self, s: WindowState, t_seen: float) -> dict:
        import gtsam

        cov, marg, settle = self._covariance()
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        ppre, ill, weak = self._quality_report()
        reason = ""
        if self.integrated < self.p.ok_windows:
            status, reason = "warming_up", f"{self.integrated} of {self.p.ok_windows} windows integrated"
        elif not settle <= float(self.p.settle_nees):
            status = "warming_up"
            reason = (f"not settled: the last {len(self._recent)} estimates differ from this one by up to "
                      f"{np.sqrt(settle):.1f} sigma" if np.isfinite(settle) else
                      f"not settled: {len(self._recent)} of {self.p.settle_windows} estimates to compare")
        elif (doubt := self._doubt()) is not None:
            status, reason = "warming_up", doubt
        elif ill:
            status, reason = "ill_conditioned", "weak directions: " + "; ".join(str(w.get("name", w)) for w in weak)
        else:
            status = "ok"
        self._settled = status != "warming_up"
        self._recent.append(self.X.copy())
        q = gtsam.Rot3(self.X[:3, :3]).toQuaternion()
        dt = time.monotonic() - t_seen
        return json_safe({
            "schema": ESTIMATE_SCHEMA,
            "T_lidar_camera": self.X.tolist(),
            "quaternion_wxyz": [q.w(), q.x(), q.y(), q.z()],
            "translation_m": [float(v) for v in self.X[:3, 3]],
            "covariance": cov.tolist(),
            "covariance_tangent": "[rotation(3) rad, translation(3) m], right perturbation X*Exp(d) (camera frame)",
            "std_rotation_deg": [float(v) for v in np.degrees(sd[:3])],
            "std_translation_m": [float(v) for v in sd[3:]],
            "marginal_std": [float(v) for v in np.sqrt(np.clip(np.diag(marg), 0.0, None))],
            "windows_integrated": int(self.integrated),
            "windows_skipped": int(self.skipped),
            "window": int(s.k),
            "t_ns": int(s.t_k + max(self.duration_ns // 2, _HALF_NS)),
            "t_window_ns": int(s.t_k),
            "gate_px": self._gate(),
            "ppre_px": ppre,
            "status": status,
            "status_reason": reason,
            "settle_sigma": float(np.sqrt(settle)) if np.isfinite(settle) else None,
            "ppre_predictive_px": float(np.median(self._predictive)) if self._predictive else None,
            "inlier_fraction_predictive": self._inlier_fraction(),
            "weak_directions": weak,
            "latency_s": dt,
            "compute_s": dt,
            "published_unix_s": time.time(),
        })

    # ------------------------------------------------------------------ driver
    @single_threaded_blas()  # numpy's BLAS threads only spin on these small products (parallel.py); same results
    def step(self, rec: Recording, *, final: bool = False) -> list[dict]:
        """Advance with the buffered ``rec`` (a snapshot); returns the new estimate documents
        (at most one per step, about the newest window integrated).  ``final``: no more data
        will come (localise the windows still waiting for track support)."""
        t_seen = time.monotonic()
        tm = {}
        self.cam = rec.camera
        if self.cam is None:
            self.error = "no camera_info yet"
            return []
        if self.stage == "waiting_static":
            hi = int(rec.time_range()[1]) if (rec.event_count or rec.scan_count) else None
            if hi is None or (self._tried_at is not None and hi - self._tried_at < self._retry_ns):
                return []
            if self._static_wait is not None and hi < self._static_wait:
                return []
            self._tried_at = hi
            ok = self._prepare(rec)
            tm["static"] = time.monotonic() - t_seen
            if not ok and self._static_wait is None:
                # nothing static found: at most a quarter of the worker's time on further
                # attempts (data time ~ wall time when live)
                self._retry_ns = max(int(self.p.retry_static_ns), int(4 * tm["static"] * 1e9))
            if not ok:
                return []
        self.steps += 1
        t = time.monotonic()
        self._cmax_new(rec, self._data_end(rec))
        tm["cmax"] = time.monotonic() - t
        if not self.motions:
            self.timings = tm
            return []
        self._grow_track()
        t = time.monotonic()
        new = self._localise_pending(rec, final)
        tm["localise"] = time.monotonic() - t
        docs = []
        t = time.monotonic()
        warm_start = self._rebuilt = False
        try:
            if self.stage == "warming_up":
                if not self._warm_ready:
                    self._hand_eye(rec)
                if self._warm_ready and (not self.p.warmup_relocalise or not new):
                    # the graph starts with every warm-up window (when they were re-localised
                    # in this step, in the next one: no step does both)
                    self._start_graph()
                    new = list(self.states)
                    warm_start = True
                else:
                    new = []
            if self.stage == "integrating" and new and (self._warm_up_batch(new) if warm_start else self._integrate(new)):
                doc = self._document(new[-1], t_seen)
                if (warm_start or self._rebuilt) and self.p.warmup_silent:
                    # the warm-up batch step (~1 s, 2 s under load) holds its estimate back: the
                    # next step's, about a window completed ~0.1 s before it, comes sooner after
                    # its data; the held one is published only if no new window comes
                    self._held = doc
                else:
                    docs.append(doc)
                    self._held = None
                self.error = ""
        except (EvlcalError, ValueError) as exc:  # ValueError: FactorInputError
            self.error = f"window {new[-1].k if new else '?'}: {exc}"
        if not docs and not warm_start and not self._rebuilt and not new:
            docs += self.flush()  # no newer window came: the held warm-up estimate after all
        tm["graph"] = time.monotonic() - t
        tm["total"] = time.monotonic() - t_seen
        self.timings = tm
        self.history.append({"stage": self.stage, "docs": len(docs), "new_windows": self._last_new,
                             "error": self.error[:80], **{k: round(v, 4) for k, v in tm.items()}})
        return docs

    @property
    def holding(self) -> bool:
        """A document is held back (see :meth:`flush`)."""
        return self._held is not None

    def flush(self) -> list[dict]:
        """The document held back by the warm-up batch step (``warmup_silent``) when no newer
        one followed it: call when the data has stopped (the service does after 0.5 s without
        new data).  Empty when nothing is held."""
        held, self._held = self._held, None
        return [] if held is None else [held]

    @staticmethod
    def _data_end(rec: Recording) -> int:
        """Latest time both streams have reached (ns): min(last event, last LiDAR point)."""
        st = rec.scan_table
        lidar_end = int(np.max(st.t_max)) if len(st.t_max) else int(rec.time_range()[0])
        eb = rec._event_time_bounds()
        ev_end = int(eb[1]) if eb else int(rec.time_range()[0])
        return min(lidar_end, ev_end)
